"""Every key expression on the bus, in one place.

Layout: `cell/<cell_id>/<node>/<topic>`; one liveliness token per node at
`cell/<cell_id>/alive/<node>`; a driver's commands are queries on
`cell/<cell_id>/<node>/cmd`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from cellrt import messages as m
from cellrt.errors import BadInput

ROOT = "cell"
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")

# Nodes of a cell. Drivers are separate processes; runtime, recorder and operator are ours.
ARM = "arm"
VICON = "vicon"
GRIPPER = "gripper"
RUNTIME = "runtime"
RECORDER = "recorder"
OPERATOR = "operator"
DRIVERS = (ARM, VICON, GRIPPER)


# The largest sample a receiver accepts, by default and per topic: a sample over it is refused at
# the edge (cellrt.bus.session, before it is copied or decoded) and counted, so one huge message cannot
# take a node's memory. Our biggest messages (a job's metadata with its plan and cell file, a
# snapshot with every marker) are tens of kB.
MAX_BYTES = 1024 * 1024


@dataclass(frozen=True)
class Topic:
    node: str
    name: str
    type: type[m.Message]
    doc: str
    max_bytes: int = MAX_BYTES

    def key(self, cell_id: str) -> str:
        return f"{ROOT}/{check_cell_id(cell_id)}/{self.node}/{self.name}"


# Published state and events. Commands/replies are queries, see `command_key`.
ARM_STATE = Topic(ARM, "state", m.RobotState, "TCP pose, joints, TCP force, robot/safety mode")
ARM_TOOLPATH = Topic(ARM, "toolpath", m.Toolpath, "the toolpath the arm is executing")
VICON_FRAME = Topic(VICON, "frame", m.MarkerFrame, "raw labelled marker frames")
VICON_SNAPSHOT = Topic(VICON, "snapshot", m.Snapshot, "averaged snapshots after each cycle")
GRIPPER_STATE = Topic(GRIPPER, "state", m.GripperState, "which ends are held")
RUNTIME_TRANSITION = Topic(RUNTIME, "transition", m.StateTransition, "every state change of the cycle")
RUNTIME_PREDICTION = Topic(RUNTIME, "prediction", m.TwinPrediction, "the twin's next-shape prediction")
RUNTIME_RLS = Topic(RUNTIME, "rls", m.RlsUpdate, "RLS corrections of B")
RUNTIME_PLAN = Topic(RUNTIME, "plan", m.PlanResult, "MPC results")
RUNTIME_SNAPSHOT = Topic(RUNTIME, "measured", m.Snapshot, "the measurement the runtime used")
RUNTIME_CYCLE = Topic(RUNTIME, "cycle", m.CycleRecord, "one record per completed cycle")
RUNTIME_JOB = Topic(RUNTIME, "job", m.JobMetadata, "what the job runs with", max_bytes=8 * MAX_BYTES)
RUNTIME_JOB_END = Topic(RUNTIME, "job_end", m.JobEnd, "how the job ended")
RUNTIME_COMMAND = Topic(RUNTIME, "command", m.Command, "every command the runtime sent")
RUNTIME_REPLY = Topic(RUNTIME, "reply", m.Reply, "every reply the runtime got")
RUNTIME_OPERATOR = Topic(RUNTIME, "operator", m.OperatorEvent, "what the runtime did with each operator request or question")
RECORDER_STATS = Topic(RECORDER, "stats", m.RecorderStats, "what the recorder wrote and dropped")
OPERATOR_REQUEST = Topic(OPERATOR, "request", m.Operator, "pause / resume / abort")
# Faults are published by whichever node detects them, under its own name.
FAULT_NAME = "fault"
HEARTBEAT_NAME = "heartbeat"

TOPICS: tuple[Topic, ...] = tuple(v for v in globals().values() if isinstance(v, Topic))


def check_cell_id(cell_id: str) -> str:
    if not _ID.match(cell_id):
        raise BadInput("cell_id", f"{cell_id!r} is not a valid cell id (letters, digits, '_' or '-', max 64)")
    return cell_id


def check_node(node: str) -> str:
    if not re.match(r"^[a-z][a-z0-9_-]{0,31}$", node):
        raise BadInput("node", f"{node!r} is not a valid node name")
    return node


def cell_root(cell_id: str) -> str:
    """Everything of one cell: what the recorder subscribes to."""
    return f"{ROOT}/{check_cell_id(cell_id)}/**"


def fault_key(cell_id: str, node: str) -> str:
    return f"{ROOT}/{check_cell_id(cell_id)}/{check_node(node)}/{FAULT_NAME}"


def heartbeat_key(cell_id: str, node: str) -> str:
    return f"{ROOT}/{check_cell_id(cell_id)}/{check_node(node)}/{HEARTBEAT_NAME}"


def command_key(cell_id: str, node: str) -> str:
    return f"{ROOT}/{check_cell_id(cell_id)}/{check_node(node)}/cmd"


def alive_key(cell_id: str, node: str) -> str:
    return f"{ROOT}/{check_cell_id(cell_id)}/alive/{check_node(node)}"


def alive_root(cell_id: str) -> str:
    return f"{ROOT}/{check_cell_id(cell_id)}/alive/*"


def node_of_alive_key(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def max_bytes_for_key(key: str) -> int:
    """The size limit of samples on `key` (MAX_BYTES for keys not in the table)."""
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == ROOT:
        for t in TOPICS:
            if t.node == parts[2] and t.name == parts[3]:
                return t.max_bytes
    return MAX_BYTES


def type_for_key(key: str) -> type[m.Message] | None:
    """The message type a key carries, from the table (used when a sample has no type attachment)."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != ROOT:
        return None
    _, _, node, name = parts
    for t in TOPICS:
        if t.node == node and t.name == name:
            return t.type
    if name == FAULT_NAME:
        return m.Fault
    if name == HEARTBEAT_NAME:
        return m.Heartbeat
    return None

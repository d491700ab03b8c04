"""The protocol-level fake cell: the fake world, a fake UR controller and a fake Vicon server, and the
*real* drivers (drivers/run.py: ur_rtde and the Vicon SDK) talking to them, all as processes.

The SDKs fix their ports (30004/30003/29999 for the UR, 801 for the Vicon), so each fake listens on
its own loopback address 127.0.0.N (no root needed on Linux); N is drawn at random from 2..254 so
that cells (and tests) can run side by side. The drivers get a cell file written for these
addresses (`protocol_cell_file`), with a feed speed that makes a dry run quick (`speed` = 0) or a
multiple of the nominal 10 mm/s.
"""

from __future__ import annotations

import json
import random
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cellrt import launch, topics
from cellrt.bus.session import Bus
from cellrt.errors import CellrtError
from cellrt.launch import ProcessGroup
from fakes.cell import FakeCellConfig, bus_args, launcher_config

NOMINAL_FEED_MM_S = 10.0
FAST_FEED_MM_S = 240.0  # `speed` 0: a 120 mm pass in half a second
HOME_POSE = [0.40, -0.20, 0.30, 0.0, 3.141592653589793, 0.0]
FRAME = {"origin_m": HOME_POSE[:3], "y_axis": [0.0, 1.0, 0.0], "z_axis": [0.0, 0.0, 1.0]}
PINS = "0,1,0,1"  # reference out, free out, reference in, free in (as in the cell file below)


def free_loopback_host(exclude: set[str] | None = None, ports: tuple[int, ...] = (30004, 30003, 29999, 801)) -> str:
    """A random 127.0.0.N (N in 2..254) where none of the SDK ports is taken."""
    exclude = exclude or set()
    for _ in range(200):
        host = f"127.0.0.{random.randint(2, 254)}"
        if host in exclude:
            continue
        ok = True
        for port in ports:
            with socket.socket() as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    s.bind((host, port))
                except OSError:
                    ok = False
                    break
        if ok:
            return host
    raise CellrtError("no free loopback address 127.0.0.N for the protocol fakes")


def protocol_cell_file(ur_host: str, vicon_host: str, cell_id: str, feed_mm_s: float,
                       z_limits_mm: tuple[float, float] = (-60.0, 20.0), vicon_mode: str = "coupon", **arm: Any) -> str:
    """The cell file text for a protocol cell (the same schema as plans/cell.toml)."""
    # connect_timeout_s, servo_stale_s, watchdog_hz: the fake controller and the driver are Python
    # processes on a shared machine (ur_rtde's connect to a current PolyScope takes seconds there),
    # whose 2 ms stream often slips by a few ms and whose heartbeat can stall for 100 ms;
    # a real controller's does not. The tests of staleness and of the watchdog set their own.
    settings: dict[str, Any] = {"host": ur_host, "connect_timeout_s": 20.0, "call_timeout_s": 2.0,
                                "home_pose": HOME_POSE, "home_speed_m_s": 0.25, "stream_speed_mm_s": feed_mm_s,
                                "z_min_mm": z_limits_mm[0], "z_max_mm": z_limits_mm[1], "servo_stale_s": 0.05,
                                "watchdog_hz": 2.0}
    settings.update(arm)
    arm_lines = "".join(f"{k} = {json.dumps(v)}\n" for k, v in settings.items())
    return f"""# Written by fakes/protocol_cell.py for the protocol-level fakes on loopback.
[cell]
id = "{cell_id}"

[arm]
{arm_lines}
[arm.toolpath_frame]
origin_m = {json.dumps(FRAME["origin_m"])}
y_axis = {json.dumps(FRAME["y_axis"])}
z_axis = {json.dumps(FRAME["z_axis"])}

[gripper]
reference_output = 0
free_output = 1
reference_input = 0
free_input = 1
confirm_timeout_s = 2.0
connect_timeout_s = 20.0

[vicon]
host = "{vicon_host}"
mode = "{vicon_mode}"
subject = "coupon"
connect_timeout_s = 5.0
frame_timeout_s = 1.0
settle_s = 0.03
occlusion_retries = 3
"""


@dataclass
class ProtocolCellConfig(FakeCellConfig):
    """The fake cell's settings, plus where the real drivers run and which of them."""

    work_dir: Path | None = None
    drivers: tuple[str, ...] = topics.DRIVERS
    arm_options: dict[str, Any] = field(default_factory=dict)
    vicon_mode: str = "coupon"  # how the fake Tracker labels the markers (and the cell file says so)
    vicon_rate_hz: float = 100.0


@dataclass
class ProtocolCell:
    ur_host: str
    vicon_host: str
    cell_file: Path
    nodes: list[str]

    def control(self, device: str, command: str, timeout_s: float = 2.0) -> str:
        """One fault-injection command to the fake UR controller (`ur`) or Vicon server (`vicon`)."""
        host, port = (self.ur_host, 30010) if device == "ur" else (self.vicon_host, 30011)
        return control(host, port, command, timeout_s)


def control(host: str, port: int, command: str, timeout_s: float = 2.0) -> str:
    with socket.create_connection((host, port), timeout=timeout_s) as s:
        s.sendall((command + "\n").encode())
        return s.makefile().readline().strip()


def wait_listening(host: str, port: int, timeout_s: float, group: ProcessGroup | None = None) -> None:
    gone = None if group is None else (lambda: bool(group.dead()))
    if launch.wait_listening(host, port, timeout_s, gone=gone):
        return
    if group is not None and group.dead():
        dead = group.dead()[0]
        raise CellrtError(f"{dead.name} exited: {group.tail(dead)}")
    raise CellrtError(f"nothing listens on {host}:{port} after {timeout_s:.0f} s")


def start_fakes(group: ProcessGroup, cfg: ProtocolCellConfig, timeout_s: float = 30.0) -> ProtocolCell:
    """The world and the two protocol fakes, and a cell file for them; no drivers (`cellrt run` starts those)."""
    import tempfile

    ur_host = free_loopback_host()
    vicon_host = free_loopback_host({ur_host})
    work = cfg.work_dir or Path(tempfile.mkdtemp(prefix="cellrt-protocol-"))
    work.mkdir(parents=True, exist_ok=True)
    feed = FAST_FEED_MM_S if cfg.speed <= 0 else NOMINAL_FEED_MM_S * cfg.speed
    cell_path = work / "cell.toml"
    # The fake controller is a Python process sharing two cores with a whole cell, not a real-time
    # controller: the cell file's 0.25 s frozen-stream bound (and its 3 ms bound on the state a servoL
    # is sent on) would fault whole jobs on a busy machine.
    arm = {"stale_state_s": 1.0, "servo_stale_s": 1.0, **cfg.arm_options}
    cell_path.write_text(protocol_cell_file(ur_host, vicon_host, cfg.cell_id, feed, cfg.z_limits_mm, cfg.vicon_mode,
                                            **arm))
    common = ["--cell-id", cfg.cell_id]

    def bus(node: str) -> list[str]:
        return bus_args(cfg.cell_bus, cfg.endpoint, node)

    group.start("plant", ["-m", "fakes.run", "world", *bus("plant"), *common, "--params", json.dumps(cfg.params), "--seed",
                          str(cfg.seed), "--coupon", str(cfg.coupon),
                          *(["--state-file", str(cfg.state_file), "--job", cfg.job_id] if cfg.state_file else [])])
    group.start("ur-controller", ["-m", "fakes.ur_controller", "--host", ur_host, *bus("ur-controller"), *common,
                                  "--frame", json.dumps(FRAME), "--pins", PINS])
    group.start("vicon-server", ["-m", "fakes.vicon_server", "--host", vicon_host, *bus("vicon-server"), *common, "--mode", cfg.vicon_mode,
                                 "--rate", str(cfg.vicon_rate_hz)])
    with Bus(launcher_config(cfg.cell_bus, cfg.endpoint), cfg.cell_id, "launcher") as b:
        if b.wait_for({"plant"}, timeout_s):
            raise CellrtError(f"the fake world did not come up: {_tails(group)}")
    wait_listening(ur_host, 30004, timeout_s, group)
    wait_listening(vicon_host, 801, timeout_s, group)
    return ProtocolCell(ur_host, vicon_host, cell_path, ["plant", "ur-controller", "vicon-server"])


def start(group: ProcessGroup, cfg: ProtocolCellConfig, timeout_s: float = 30.0) -> ProtocolCell:
    """Start the world, the two protocol fakes and the real drivers; wait until every driver is alive."""
    cell = start_fakes(group, cfg, timeout_s)
    for node in cfg.drivers:
        group.start(node, ["-m", "drivers.run", node, *bus_args(cfg.cell_bus, cfg.endpoint, node), "--cell", str(cell.cell_file),
                           "--cell-id", cfg.cell_id])
    with Bus(launcher_config(cfg.cell_bus, cfg.endpoint), cfg.cell_id, "launcher") as b:
        missing = b.wait_for(set(cfg.drivers), timeout_s)
    if missing:
        raise CellrtError(f"protocol cell did not come up: {', '.join(sorted(missing))} not alive ({_tails(group)})")
    cell.nodes += list(cfg.drivers)
    return cell


def _tails(group: ProcessGroup) -> str:
    return "; ".join(f"{c.name}: {group.tail(c, 2)}" for c in group.dead()) or "no process exited"

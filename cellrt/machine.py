"""The forming cycle as a `transitions` state machine, declared as a table that can be drawn.

    idle -> preflight -> capture (initial) -> plan
         -> [home -> grip -> stream -> return -> release -> capture -> update -> plan]* -> done

`fault` (the safe stop) is reachable from every state, `aborted` from every
state but the terminal ones, and the operator's `pause` is honoured at one
defined point: after a plan, before the cycle's first motion (a cycle's motions
run as a unit; a strip half-wheeled is not a place to wait). `resume` then
continues with `home`.

Each working state has a timeout from the plan; its expiry triggers `fault`
(the runtime's on-enter-fault hook stops the arm). The machine is a
LockedMachine because timeouts fire on timer threads. The machine holds no job
data: the runtime does, so a job can be rebuilt from its log and re-entered.

States and triggers are `State` and `Trigger`, str-valued enums: a member is equal to (and is
written to the log as) its lower-case name, so logs carry the same strings they always did and an
old log's states compare equal to the members. The machine is given the plain strings (transitions
treats an Enum state by its member name), and the runtime fires a trigger through
`CycleModel.fire(Trigger.X)`, which a type checker can follow, rather than through the methods
transitions adds to the model at run time.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path
from typing import Any

from transitions.extensions import LockedMachine
from transitions.extensions.states import Timeout, add_state_features

from cellrt.errors import BadInput, CellrtError


class State(StrEnum):
    IDLE = "idle"
    PREFLIGHT = "preflight"
    CAPTURE = "capture"
    PLAN = "plan"
    HOME = "home"
    GRIP = "grip"
    STREAM = "stream"
    RETURN = "return"
    RELEASE = "release"
    UPDATE = "update"
    PAUSED = "paused"
    DONE = "done"
    FAULT = "fault"
    ABORTED = "aborted"


class Trigger(StrEnum):
    START = "start"
    PREFLIGHT_OK = "preflight_ok"
    CAPTURED_INITIAL = "captured_initial"
    PLANNED = "planned"
    FINISH = "finish"
    PAUSE = "pause"
    RESUME = "resume"
    HOMED = "homed"
    GRIPPED = "gripped"
    STREAMED = "streamed"
    RETURNED = "returned"
    RELEASED = "released"
    CAPTURED = "captured"
    UPDATED = "updated"
    REHOME = "rehome"
    REGRIPPED = "regripped"
    FAULT = "fault"
    ABORT = "abort"


S, T = State, Trigger
# Working states in cycle order; each has a timeout.
WORKING = (S.PREFLIGHT, S.CAPTURE, S.PLAN, S.HOME, S.GRIP, S.STREAM, S.RETURN, S.RELEASE, S.UPDATE)
TERMINAL = (S.DONE, S.FAULT, S.ABORTED)
STATES = (S.IDLE, *WORKING, S.PAUSED, *TERMINAL)
# The states every cycle after the initial capture must pass, in order.
CYCLE_STATES = (S.PLAN, S.HOME, S.GRIP, S.STREAM, S.RETURN, S.RELEASE, S.CAPTURE, S.UPDATE)

# trigger, source, dest — the whole sequence as data.
TRANSITIONS: tuple[tuple[Trigger, State | tuple[State, ...], State], ...] = (
    (T.START, S.IDLE, S.PREFLIGHT),
    (T.PREFLIGHT_OK, S.PREFLIGHT, S.CAPTURE),
    (T.CAPTURED_INITIAL, S.CAPTURE, S.PLAN),
    (T.PLANNED, S.PLAN, S.HOME),
    (T.FINISH, S.PLAN, S.DONE),
    (T.PAUSE, S.PLAN, S.PAUSED),
    (T.RESUME, S.PAUSED, S.HOME),
    (T.HOMED, S.HOME, S.GRIP),
    (T.GRIPPED, S.GRIP, S.STREAM),
    (T.STREAMED, S.STREAM, S.RETURN),
    (T.RETURNED, S.RETURN, S.RELEASE),
    (T.RELEASED, S.RELEASE, S.CAPTURE),
    (T.CAPTURED, S.CAPTURE, S.UPDATE),
    (T.UPDATED, S.UPDATE, S.PLAN),
    # Resuming an interrupted job: re-sync before any motion (home, re-grip, release, re-capture).
    (T.REHOME, S.PREFLIGHT, S.HOME),
    (T.REGRIPPED, S.GRIP, S.RELEASE),
    (T.FAULT, (S.IDLE, *WORKING, S.PAUSED), S.FAULT),
    (T.ABORT, (S.IDLE, *WORKING, S.PAUSED), S.ABORTED),
)
del S, T

DEFAULT_TIMEOUTS_S: dict[str, float] = {
    State.PREFLIGHT: 20.0,
    State.CAPTURE: 20.0,
    State.PLAN: 10.0,
    State.HOME: 60.0,
    State.GRIP: 10.0,
    State.STREAM: 180.0,
    State.RETURN: 180.0,
    State.RELEASE: 10.0,
    State.UPDATE: 10.0,
}


def _plain(states: State | tuple[State, ...]) -> str | list[str]:
    """What transitions is given: plain strings (it would name an Enum state by its member name)."""
    return states.value if isinstance(states, State) else [st.value for st in states]


@add_state_features(Timeout)
class _Machine(LockedMachine):
    def get_state(self, state: Any) -> Any:
        # transitions looks an Enum up by its member name ("PREFLIGHT"); our states are registered
        # under their values, so a State given here (set_state(State.PREFLIGHT)) is looked up by value.
        return super().get_state(state.value if isinstance(state, State) else state)


class CycleModel:
    """The model the machine drives; the runtime subclasses or hooks it."""

    state: str  # set by the machine: one of State's values
    machine: LockedMachine  # set by build()

    def __init__(self) -> None:
        self.timed_out: str = ""

    def fire(self, trigger: Trigger) -> None:
        """Take a transition (under the machine's lock, as the trigger methods transitions adds do);
        MachineError when the current state has no such transition."""
        self.machine.events[trigger.value].trigger(self)

    def on_state_timeout(self, event: Any = None) -> None:
        self.timed_out = self.state
        self.fire(Trigger.FAULT)


def build(
    model: CycleModel,
    timeouts_s: dict[str, float] | None = None,
    after_state_change: Callable[..., Any] | str | None = None,
    on_enter: dict[str, Callable[..., Any] | str] | None = None,
) -> LockedMachine:
    """A machine over `model` with one timeout per working state."""
    t = dict(DEFAULT_TIMEOUTS_S)
    t.update(timeouts_s or {})
    states: list[dict[str, Any]] = []
    for name in STATES:
        st: dict[str, Any] = {"name": name.value}
        if name in WORKING:
            st["timeout"] = float(t[name])
            st["on_timeout"] = "on_state_timeout"
        if on_enter and name in on_enter:
            st["on_enter"] = on_enter[name]
        states.append(st)
    machine = _Machine(
        model=model,
        states=states,
        transitions=[[trig.value, _plain(src), dst.value] for trig, src, dst in TRANSITIONS],
        initial=State.IDLE.value,
        auto_transitions=False,
        after_state_change=after_state_change,
        send_event=True,
        ignore_invalid_triggers=False,
    )
    model.machine = machine
    return machine


def check_sequence(states: list[str]) -> tuple[bool, str]:
    """Is a recorded sequence of entered states one the machine allows? (Used by `cellrt audit`.)"""
    allowed = {(src, dst) for _, srcs, dst in TRANSITIONS for src in ((srcs,) if isinstance(srcs, State) else srcs)}
    for a, b in zip(states, states[1:], strict=False):
        if (a, b) not in allowed:
            return False, f"{a} -> {b} is not a transition of the cycle"
    return True, ""


DIAGRAM_DOT = "docs/cycle.dot"  # the diagram's source as shipped; tests/test_machine.py keeps it current


def dot_source() -> str:
    """The diagram as graphviz DOT: top to bottom (so it fits a page's width), one edge per transition."""
    from transitions.extensions import GraphMachine

    class _Drawn:
        get_graph: Callable[[], Any]  # added by the GraphMachine

    model = _Drawn()
    # fault and abort leave every non-terminal state: one edge from a stand-in keeps the picture legible.
    anywhere = "any state"
    drawn = [[trig.value, src.value, dst.value] for trig, src, dst in TRANSITIONS if isinstance(src, State)]
    drawn += [[trig.value, anywhere, dst.value] for trig, src, dst in TRANSITIONS if not isinstance(src, State)]
    gm = GraphMachine(
        model=model,
        states=[*(st.value for st in STATES), anywhere],
        transitions=drawn,
        initial=State.IDLE.value,
        auto_transitions=False,
        graph_engine="graphviz",
        title="cellrt forming cycle",
        show_conditions=False,
    )
    gm.machine_attributes = dict(gm.machine_attributes, rankdir="TB", nodesep="0.25", ranksep="0.3",
                                 fontsize="12", size="10,14")
    return model.get_graph().source


def draw(path: str | Path) -> Path:
    """Render the diagram with graphviz (the `dot` program must be installed); a .png also gets its
    DOT source beside it (`cycle.dot` for `cycle.png`), which is what the docs' copy is checked by."""
    import subprocess

    if shutil.which("dot") is None:
        # transitions would silently write Mermaid text instead: refuse, say what is missing.
        raise CellrtError("graphviz's `dot` is not installed (Debian: apt-get install graphviz)")
    p = Path(path)
    fmt = p.suffix.lstrip(".") or "png"
    if fmt not in ("png", "svg", "pdf"):
        raise BadInput(str(p), "the diagram file must end in .png, .svg or .pdf")
    src = dot_source()
    r = subprocess.run(["dot", f"-T{fmt}", "-Gdpi=96", "-o", str(p)], input=src.encode(), capture_output=True,
                       timeout=60)
    if r.returncode != 0:
        raise CellrtError(f"dot failed: {r.stderr.decode(errors='replace').strip()[:300]}")
    if fmt == "png":
        p.with_suffix(".dot").write_text(src)
    return p

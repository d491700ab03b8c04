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
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from transitions.extensions import LockedMachine
from transitions.extensions.states import Timeout, add_state_features

from cellrt.errors import BadInput, CellrtError

# Working states in cycle order; each has a timeout.
WORKING = ("preflight", "capture", "plan", "home", "grip", "stream", "return", "release", "update")
TERMINAL = ("done", "fault", "aborted")
STATES = ("idle", *WORKING, "paused", *TERMINAL)
# The states every cycle after the initial capture must pass, in order.
CYCLE_STATES = ("plan", "home", "grip", "stream", "return", "release", "capture", "update")

# trigger, source, dest — the whole sequence as data.
TRANSITIONS: tuple[tuple[str, str | list[str], str], ...] = (
    ("start", "idle", "preflight"),
    ("preflight_ok", "preflight", "capture"),
    ("captured_initial", "capture", "plan"),
    ("planned", "plan", "home"),
    ("finish", "plan", "done"),
    ("pause", "plan", "paused"),
    ("resume", "paused", "home"),
    ("homed", "home", "grip"),
    ("gripped", "grip", "stream"),
    ("streamed", "stream", "return"),
    ("returned", "return", "release"),
    ("released", "release", "capture"),
    ("captured", "capture", "update"),
    ("updated", "update", "plan"),
    # Resuming an interrupted job: re-sync before any motion (home, re-grip, release, re-capture).
    ("rehome", "preflight", "home"),
    ("regripped", "grip", "release"),
    ("fault", ["idle", *WORKING, "paused"], "fault"),
    ("abort", ["idle", *WORKING, "paused"], "aborted"),
)

DEFAULT_TIMEOUTS_S: dict[str, float] = {
    "preflight": 20.0,
    "capture": 20.0,
    "plan": 10.0,
    "home": 60.0,
    "grip": 10.0,
    "stream": 180.0,
    "return": 180.0,
    "release": 10.0,
    "update": 10.0,
}


@add_state_features(Timeout)
class _Machine(LockedMachine):
    pass


class CycleModel:
    """The model the machine drives; the runtime subclasses or hooks it."""

    state: str

    def __init__(self) -> None:
        self.timed_out: str = ""

    def on_state_timeout(self, event: Any = None) -> None:
        self.timed_out = self.state
        self.fault()  # type: ignore[attr-defined]  # added by the machine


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
        st: dict[str, Any] = {"name": name}
        if name in WORKING:
            st["timeout"] = float(t[name])
            st["on_timeout"] = "on_state_timeout"
        if on_enter and name in on_enter:
            st["on_enter"] = on_enter[name]
        states.append(st)
    return _Machine(
        model=model,
        states=states,
        transitions=[list(tr) for tr in TRANSITIONS],
        initial="idle",
        auto_transitions=False,
        after_state_change=after_state_change,
        send_event=True,
        ignore_invalid_triggers=False,
    )


def check_sequence(states: list[str]) -> tuple[bool, str]:
    """Is a recorded sequence of entered states one the machine allows? (Used by `cellrt audit`.)"""
    allowed = {(src, dst) for _, srcs, dst in TRANSITIONS for src in ([srcs] if isinstance(srcs, str) else srcs)}
    for a, b in zip(states, states[1:], strict=False):
        if (a, b) not in allowed:
            return False, f"{a} -> {b} is not a transition of the cycle"
    return True, ""


DIAGRAM_DOT = "docs/cycle.dot"  # the diagram's source as shipped; tests/test_machine.py keeps it current


def dot_source() -> str:
    """The diagram as graphviz DOT: top to bottom (so it fits a page's width), one edge per transition."""
    from transitions.extensions import GraphMachine

    class _Drawn:
        pass

    model = _Drawn()
    # fault and abort leave every non-terminal state: one edge from a stand-in keeps the picture legible.
    anywhere = "any state"
    drawn = [list(tr) for tr in TRANSITIONS if not isinstance(tr[1], list)]
    drawn += [[tr[0], anywhere, tr[2]] for tr in TRANSITIONS if isinstance(tr[1], list)]
    gm = GraphMachine(
        model=model,
        states=[*STATES, anywhere],
        transitions=drawn,
        initial="idle",
        auto_transitions=False,
        graph_engine="graphviz",
        title="cellrt forming cycle",
        show_conditions=False,
    )
    gm.machine_attributes = dict(gm.machine_attributes, rankdir="TB", nodesep="0.25", ranksep="0.3",
                                 fontsize="12", size="10,14")
    return model.get_graph().source  # type: ignore[attr-defined]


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

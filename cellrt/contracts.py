"""The device contracts: which node answers which actions, with which arguments and results.

The runtime's clients (cellrt/clients.py) and every backend (fakes/backends.py,
drivers/ur.py, drivers/vicon.py, drivers/gripper.py) keep to these names, and the
arguments of every action are one msgspec Struct below. The driver node's front end
(drivers/node.py) refuses a command whose arguments do not convert, before any
backend sees it, and every backend, real or fake, reads its arguments through
`args_of`, so a real and a fake device cannot disagree on what they accept.

arm      home                        -> {"pose": [...], ...}            state: RobotState on arm/state
         run_toolpath  (toolpath)    -> {"points": int, "max_force_n": float, "duration_s": float, ...}
                        args: RunToolpathArgs (pass, force_limit_n)
vicon    capture       args: CaptureArgs (frames)
                                     -> {"snapshot": Snapshot as a dict, "attempts": int, ...}
                                                                        frames on vicon/frame
gripper  grip / release args: GripperArgs (end)
                                     -> {"reference_closed": bool, "free_closed": bool}
                                                                        state: GripperState on gripper/state
every    arm / disarm / ping / stop  (no arguments; stop is never refused)
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec
from msgspec import Meta, Struct

ARM_HOME = "home"
ARM_RUN_TOOLPATH = "run_toolpath"
VICON_CAPTURE = "capture"
GRIP = "grip"
RELEASE = "release"
STOP = "stop"
ARM_JOB = "arm"
DISARM_JOB = "disarm"
PING = "ping"

END_FREE = "free"
END_REFERENCE = "reference"
END_BOTH = "both"
ENDS = (END_FREE, END_REFERENCE, END_BOTH)

PASS_FORWARD = "forward"
PASS_RETURN = "return"

# The most frames one capture may average: 2 s at Tracker's 500 Hz. A cell file may lower it.
MAX_FRAMES = 1000
# No TCP force limit above this is a limit at all (a UR's own protective limit is far below).
MAX_FORCE_LIMIT_N = 5000.0


class BadArgs(ValueError):
    """A command's arguments break its action's contract; the node refuses the command with this reason."""


class Args(Struct, forbid_unknown_fields=True, kw_only=True, frozen=True):
    """Arguments of an action; unknown keys are an error, so a misspelt argument never falls back to a default."""


class NoArgs(Args):
    pass


class RunToolpathArgs(Args):
    # `pass` is a Python keyword: the field is pass_ here and "pass" on the wire.
    pass_: Literal["forward", "return"] = msgspec.field(default=PASS_FORWARD, name="pass")
    # None: the cell's own limit. The driver always takes the lower of this and the cell's.
    force_limit_n: Annotated[float, Meta(gt=0, le=MAX_FORCE_LIMIT_N)] | None = None


class CaptureArgs(Args):
    frames: Annotated[int, Meta(ge=1, le=MAX_FRAMES)] = 10


class GripperArgs(Args):
    end: Literal["free", "reference", "both"] = END_BOTH


ARGS: dict[str, type[Args]] = {
    ARM_HOME: NoArgs,
    ARM_RUN_TOOLPATH: RunToolpathArgs,
    VICON_CAPTURE: CaptureArgs,
    GRIP: GripperArgs,
    RELEASE: GripperArgs,
    STOP: NoArgs,
    ARM_JOB: NoArgs,
    DISARM_JOB: NoArgs,
    PING: NoArgs,
}


def parse(action: str, args: dict[str, Any]) -> Args:
    """The typed arguments of `action`, or BadArgs saying which argument is wrong and why.

    Strict: no string-to-number or bool-to-int coercion (True is not 1 frame); NaN fails every range."""
    kind = ARGS.get(action)
    if kind is None:
        raise BadArgs(f"no contract for action {action!r}")
    try:
        typed = msgspec.convert(args, kind, strict=True)
    except msgspec.ValidationError as e:
        raise BadArgs(f"bad arguments for {action}: {e}") from None
    return typed


def args_of(cmd: Any) -> Any:
    """The typed arguments of a cellrt.messages.Command (its `action` and `args`)."""
    return parse(cmd.action, cmd.args or {})


def to_wire(args: Args) -> dict[str, Any]:
    """The args dict a Command carries, with the wire names ("pass"), and nothing left at None."""
    return {k: v for k, v in msgspec.to_builtins(args).items() if v is not None}

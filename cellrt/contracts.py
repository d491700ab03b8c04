"""The device contracts: which node answers which actions, with which arguments and results.

The runtime's clients (cellrt/clients.py) and every backend (fakes/backends.py,
drivers/ur.py, drivers/vicon.py, drivers/gripper.py) keep to these names.

arm      home                        -> {}                              state: RobotState on arm/state
         run_toolpath  (toolpath)    -> {"points": int, "max_force_n": float, "duration_s": float}
                        args: passes ("forward_return"), force_limit_n
         stop                        (never refused; any node)
vicon    capture       args: frames  -> {"snapshot": Snapshot as a dict}  frames on vicon/frame
gripper  grip          args: end     -> {"reference_closed": bool, "free_closed": bool}
         release       args: end     -> same                            state: GripperState on gripper/state
every    arm / disarm / ping / stop
"""

from __future__ import annotations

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

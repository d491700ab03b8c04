"""drivers/gripper.py with the real RTDEIOInterface/RTDEReceiveInterface against fakes/ur_controller.py."""

from __future__ import annotations

import time

import pytest
import rtde_io  # noqa: F401 - these tests need the real library: a missing one must fail, not skip
from test_protocol_fakes import cell, fake_ur

from cellrt import messages as m
from cellrt.contracts import BadArgs
from drivers.gripper import UrGripper
from drivers.node import ActionError


def command(action: str, end: str) -> m.Command:
    return m.Command(job_id="j", seq=1, deadline_ns=time.time_ns() + 10**10, action=action, args={"end": end})


@pytest.mark.timeout(30)
def test_grip_and_release_are_confirmed_by_the_inputs():
    with fake_ur() as ur:
        g = UrGripper(None, cell(ur.host), None)
        try:
            assert g.grip(command("grip", "both")) == {"reference_closed": True, "free_closed": True}
            assert ur.status()["do"] == 0b11
            assert g.release(command("release", "free")) == {"reference_closed": True, "free_closed": False}
            assert ur.status()["do"] == 0b01
            st = g.state()
            assert st.reference_closed and not st.free_closed and st.ok
            with pytest.raises(BadArgs, match="Invalid enum value 'middle' - at `\\$.end`"):
                g.grip(command("grip", "middle"))
            # A gripper whose sensors do not follow is an error within the confirm deadline.
            ur("gripper_stuck")
            t0 = time.monotonic()
            with pytest.raises(ActionError, match="did not confirm free end closed within 2.0 s"):
                g.grip(command("grip", "free"))
            assert time.monotonic() - t0 < 3.0
        finally:
            g.close()

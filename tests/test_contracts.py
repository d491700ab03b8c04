"""One validation of every device command's arguments: the real and the fake backends behind the node's front end agree."""

from __future__ import annotations

import time

import pytest
from test_protocol_fakes import cell

from cellrt import contracts as c
from cellrt import messages as m
from drivers.gripper import UrGripper
from drivers.node import DriverNode
from drivers.ur import UrArm
from drivers.vicon import ViconBackend
from fakes.backends import FakeArm, FakeGripper, FakeVicon

CASES = [
    (c.VICON_CAPTURE, {"frames": True}, "Expected `int`, got `bool` - at `$.frames`"),
    (c.VICON_CAPTURE, {"frames": 0}, "Expected `int` >= 1 - at `$.frames`"),
    (c.VICON_CAPTURE, {"frames": c.MAX_FRAMES + 1}, f"Expected `int` <= {c.MAX_FRAMES} - at `$.frames`"),
    (c.VICON_CAPTURE, {"frames": "10"}, "Expected `int`, got `str`"),
    (c.VICON_CAPTURE, {"frame": 10}, "unknown field `frame`"),
    (c.ARM_RUN_TOOLPATH, {"pass": "sideways"}, "Invalid enum value 'sideways' - at `$.pass`"),
    (c.ARM_RUN_TOOLPATH, {"force_limit_n": float("nan")}, "at `$.force_limit_n`"),
    (c.ARM_RUN_TOOLPATH, {"force_limit_n": -1.0}, "Expected `float` > 0.0"),
    (c.ARM_HOME, {"speed": 1.0}, "unknown field `speed`"),
    (c.GRIP, {"end": "middle"}, "Invalid enum value 'middle' - at `$.end`"),
    (c.RELEASE, {"end": 1}, "Expected `str`, got `int`"),
]


def command(action: str, args: dict, seq: int) -> m.Command:
    return m.Command(job_id="j", seq=seq, deadline_ns=time.time_ns() + 10**10, action=action, args=args)


@pytest.fixture
def nodes():
    """A node front end over each real backend (not connected) and each fake backend (no world needed)."""
    cf = cell()
    real = [UrArm(None, cf, connect=False), ViconBackend(None, cf, connect=False), UrGripper(None, cf, connect=False)]
    node_of = {}
    for b in real:
        node = DriverNode(None, b)  # handle() needs no bus
        for action in b.actions():
            node_of.setdefault(action, []).append(node)
    for fake in (FakeArm(None, None, 0.0, (-60.0, 20.0)), FakeVicon(None, None, 0.0), FakeGripper(None, None, 0.0)):
        node = DriverNode(None, fake)
        fake.node = node
        for action in fake.actions():
            node_of[action].append(node)
    try:
        yield node_of
    finally:
        for b in real:
            b.close()


@pytest.mark.timeout(20)
@pytest.mark.parametrize(("action", "args", "reason"), CASES)
def test_real_and_fake_backends_refuse_the_same_arguments_the_same_way(nodes, action, args, reason):
    replies = []
    for seq, node in enumerate(nodes[action], start=2):
        node.handle(command(c.ARM_JOB, {}, seq - 1))
        replies.append(node.handle(command(action, args, seq)))
    assert len(replies) == 2  # one real, one fake
    assert {r.status for r in replies} == {"refused"}, replies
    assert replies[0].reason == replies[1].reason and reason in replies[0].reason, replies


def test_typed_arguments_round_trip_with_wire_names():
    a = c.RunToolpathArgs(pass_=c.PASS_RETURN, force_limit_n=250.0)
    assert c.to_wire(a) == {"pass": "return", "force_limit_n": 250.0}
    assert c.parse(c.ARM_RUN_TOOLPATH, c.to_wire(a)) == a
    assert c.parse(c.ARM_RUN_TOOLPATH, {}) == c.RunToolpathArgs()  # forward, the cell's own force limit
    assert c.parse(c.VICON_CAPTURE, {}).frames == 10
    assert c.parse(c.GRIP, {}).end == c.END_BOTH
    with pytest.raises(c.BadArgs, match="no contract for action 'dance'"):
        c.parse("dance", {})


@pytest.mark.timeout(20)
def test_every_backend_action_has_a_contract(nodes):
    assert set(nodes) == {c.ARM_HOME, c.ARM_RUN_TOOLPATH, c.VICON_CAPTURE, c.GRIP, c.RELEASE}
    assert all(action in c.ARGS and len(ns) == 2 for action, ns in nodes.items())

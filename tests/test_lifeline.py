"""The lifeline (cellrt/bus/lifeline.py): an ordered stop is told from a launcher's death by the
launcher's STOP, not by who the parent is, so a child that reads the end of its lifeline before the
kernel has reparented it (a dying launcher's files close first) still arms its backstop."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from cellrt.bus import lifeline

# A child whose shutdown hangs after its lifeline ended: only the backstop can end it.
CHILD = """
import sys, threading, time
from cellrt.bus import lifeline
ended = threading.Event()
lifeline.at_backstop(lambda: print("last rites", flush=True))
assert lifeline.watch(ended.set)
print("watching", flush=True)
ended.wait()
print("ended", flush=True)
time.sleep(60)
"""


def _start() -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL, start_new_session=True,
                         env=dict(os.environ, **lifeline.child_env(from_main_thread=False)))
    assert p.stdout.readline().strip() == b"watching"
    return p


@pytest.mark.timeout(60)
def test_a_lifeline_that_ends_without_stop_arms_the_backstop_though_the_parent_is_alive():
    # This process stays the child's parent: what the child sees in the window between a dying
    # launcher's files closing and its children being reparented.
    p = _start()
    try:
        p.stdin.close()
        assert p.stdout.readline().strip() == b"ended"
        t0 = time.monotonic()
        assert p.wait(timeout=lifeline.ORPHAN_EXIT_S + 15.0) == 3  # the backstop's os._exit(3)
        assert p.stdout.readline().strip() == b"last rites"  # what it must end of its own, first
        assert time.monotonic() - t0 >= lifeline.ORPHAN_EXIT_S - 0.5
    finally:
        p.kill()
        p.wait()


@pytest.mark.timeout(60)
def test_an_ordered_stop_leaves_the_child_its_own_shutdown():
    p = _start()
    try:
        lifeline.ask_to_stop(p.stdin)
        assert p.stdin.closed
        assert p.stdout.readline().strip() == b"ended"
        time.sleep(lifeline.ORPHAN_EXIT_S + 1.5)
        assert p.poll() is None  # no backstop: the launcher, alive, keeps its own deadlines
        p.kill()
        assert p.wait(timeout=15.0) == -9 and p.stdout.read() == b""  # and no last rites
    finally:
        p.kill()
        p.wait()


def test_asking_a_child_that_is_gone_to_stop_is_quiet():
    p = subprocess.Popen([sys.executable, "-c", "pass"], stdin=subprocess.PIPE, start_new_session=True)
    p.wait()
    lifeline.ask_to_stop(p.stdin)  # a broken pipe: nothing to ask, no error
    assert p.stdin.closed
    lifeline.ask_to_stop(p.stdin)  # asked twice (a group stopped again)
    lifeline.ask_to_stop(None)

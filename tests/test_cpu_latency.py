"""The CPU wake-latency request a node holds while its bus session is open (cellrt/bus/cpu_latency.py)."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import time

import procs
import pytest

from cellrt.bus import cpu_latency
from cellrt.bus.session import Bus, BusConfig
from cellrt.errors import BadInput

CELL = "cell1"


@pytest.fixture
def device(tmp_path, monkeypatch):
    """A stand-in for /dev/cpu_dma_latency: a file the request is written to."""
    f = tmp_path / "cpu_dma_latency"
    f.write_bytes(b"")
    monkeypatch.setattr(cpu_latency, "DEVICE", str(f))
    yield f
    assert cpu_latency.held() is None, "a test left the request held"


def _open_fds_to(path: str) -> int:
    n = 0
    for fd in os.listdir("/proc/self/fd"):
        try:
            n += os.readlink(f"/proc/self/fd/{fd}") == path
        except OSError:
            pass
    return n


def test_request_is_written_held_by_every_user_and_dropped_with_the_last(device):
    assert cpu_latency.acquire(50)
    assert struct.unpack("i", device.read_bytes()[-4:]) == (50,)
    assert cpu_latency.acquire(0)  # a stricter user tightens it
    assert struct.unpack("i", device.read_bytes()[-4:]) == (0,)
    assert cpu_latency.acquire(100)  # a looser one does not loosen it
    assert cpu_latency.held() == 0
    assert _open_fds_to(str(device)) == 1
    cpu_latency.release(50)
    cpu_latency.release(0)
    assert cpu_latency.held() == 0
    cpu_latency.release(100)
    assert cpu_latency.held() is None
    assert _open_fds_to(str(device)) == 0


def test_no_access_is_not_an_error(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(cpu_latency, "DEVICE", str(tmp_path / "missing" / "cpu_dma_latency"))
    monkeypatch.setattr(cpu_latency, "_warned", False)
    caplog.set_level("INFO", logger="cellrt.bus.cpu_latency")
    assert not cpu_latency.acquire(0)
    assert cpu_latency.held() is None
    cpu_latency.release(0)
    assert "no CPU wake-latency request" in caplog.text


def test_asking_for_nothing_holds_nothing(device):
    assert not cpu_latency.acquire(None)
    cpu_latency.release(None)
    assert cpu_latency.held() is None


def test_a_bus_session_holds_the_request_while_open(device, router):
    with Bus(BusConfig.client(router), CELL, "runtime"):
        assert cpu_latency.held() == 0
    assert cpu_latency.held() is None
    off = BusConfig.client(router)
    off.wake_latency_us = None
    with Bus(off, CELL, "runtime"):
        assert cpu_latency.held() is None


def test_the_environment_and_the_cell_file_set_it(monkeypatch):
    monkeypatch.setenv(cpu_latency.ENV, "off")
    assert BusConfig.client().wake_latency_us is None
    monkeypatch.setenv(cpu_latency.ENV, "20")
    assert BusConfig.client().wake_latency_us == 20
    assert BusConfig.from_dict({"cpu_wake_latency_us": None}).wake_latency_us is None
    assert BusConfig.from_dict({"cpu_wake_latency_us": 5}, role="router").wake_latency_us == 5
    monkeypatch.setenv(cpu_latency.ENV, "soon")
    with pytest.raises(BadInput, match=r"CELLRT_CPU_WAKE_LATENCY_US.*'soon'"):
        BusConfig.client()


def test_a_bad_environment_value_is_exit_2_one_line():
    env = dict(os.environ, **{cpu_latency.ENV: "-1"})
    p = subprocess.run(
        [sys.executable, "-m", "cellrt.cli", "record", "--bus", "tcp/127.0.0.1:1"],
        env=env, capture_output=True, text=True, timeout=60,
    )
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "CELLRT_CPU_WAKE_LATENCY_US" in lines[0], p.stderr


@pytest.mark.skipif(not os.access(cpu_latency.DEVICE, os.W_OK), reason="needs write access to /dev/cpu_dma_latency")
def test_the_real_device_is_held_by_a_router_process(bus_endpoint):
    """A `cellrt router` process keeps /dev/cpu_dma_latency open while it runs."""
    p = procs.start_router(bus_endpoint)
    try:
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:  # the request follows the session's opening
            fds = []
            for fd in os.listdir(f"/proc/{p.pid}/fd"):
                try:
                    fds.append(os.readlink(f"/proc/{p.pid}/fd/{fd}"))
                except OSError:
                    pass
            if cpu_latency.DEVICE in fds:
                break
            time.sleep(0.05)
        assert cpu_latency.DEVICE in fds
    finally:
        procs.stop(p)


def test_a_job_says_when_its_request_was_refused(tmp_path, monkeypatch, router):
    from cellrt import plan as planlib
    from cellrt.runtime import Runtime
    from cellrt.twin import twinfile

    plan = planlib.load(procs.ROOT / "plans" / "large-deformation.toml")
    twin = twinfile.load(plan.twin_path)
    lines: list[str] = []
    monkeypatch.setattr(cpu_latency, "DEVICE", str(tmp_path / "missing" / "cpu_dma_latency"))
    with Bus(BusConfig.client(router), plan.job.cell_id, "runtime") as bus:
        rt = Runtime(plan, twin, bus, progress=lines.append)
        rt._report_wake_request()
        assert len(lines) == 1 and "no CPU wake-latency request" in lines[0]
        lines.clear()
        bus.config.wake_latency_us = None  # turned off on purpose: nothing to report
        rt._report_wake_request()
        assert lines == []

"""Whole jobs through the real drivers and client libraries against the protocol-level fakes."""

from __future__ import annotations

import sys
import threading
import time

import procs
import pytest
import pyvicon_datastream  # noqa: F401 - the real SDKs are what these tests are about: missing must fail
import rtde_control  # noqa: F401

from cellrt.bus.session import Bus, BusConfig
from cellrt.dryrun import DryRunOptions, prepare
from cellrt.launch import ProcessGroup
from fakes.cell import start_router
from fakes.protocol_cell import ProtocolCellConfig, start

PLAN = "plans/large-deformation.toml"


@pytest.mark.timeout(90)
def test_a_whole_job_with_devices_protocol(tmp_path):
    log = tmp_path / "job.mcap"
    p = procs.cellrt("dry-run", PLAN, "--devices", "protocol", "--log", str(log), "--quiet")
    try:
        out, err = p.communicate(timeout=80)
    finally:
        procs.stop(p)
    text = out.decode() + err.decode()
    assert p.returncode == 0, text[-3000:]
    assert ": done" in text and "final max error" in text
    assert log.exists() and log.stat().st_size > 10_000


@pytest.mark.timeout(60)
def test_a_protective_stop_mid_pass_faults_the_job(tmp_path):
    from cellrt.runtime import Runtime

    prep = prepare(DryRunOptions(plan=PLAN))
    ep = procs.endpoint()
    with ProcessGroup(tmp_path) as group:
        start_router(group, ep)
        group.start_cellrt("recorder", "record", "--bus", ep, "--cell-id", "cell1", "--out", str(tmp_path / "j.mcap"))
        cell = start(group, ProtocolCellConfig(ep, "cell1", prep.plant, prep.seed, speed=1.0, work_dir=tmp_path))
        with Bus(BusConfig.client(ep), "cell1", "runtime") as bus:
            rt = Runtime(prep.plan, prep.twin, bus)
            box = {}
            th = threading.Thread(target=lambda: box.setdefault("r", rt.run()), daemon=True)
            th.start()
            # Wait until the first forward pass is under way (10 mm/s nominal feed), then stop the robot.
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                import json

                st = json.loads(cell.control("ur", "status"))
                if st["y_mm"] > 5.0:
                    break
                time.sleep(0.05)
            else:
                pytest.fail(f"the arm never started its pass: {st}")
            t0 = time.monotonic()
            cell.control("ur", "pstop")
            th.join(15)
            assert not th.is_alive(), "the job did not end after a protective stop"
            result = box["r"]
            assert result.outcome == "faulted" and "protective stop" in result.fault, result.fault
            assert time.monotonic() - t0 < 5.0
            assert rt.state == "fault"
        group.stop()
    print(f"job faulted: {result.fault}", file=sys.stderr)

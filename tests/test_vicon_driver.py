"""drivers/vicon.py with the real pyvicon-datastream SDK against fakes/vicon_server.py."""

from __future__ import annotations

import time

import numpy as np
import pytest
import pyvicon_datastream  # noqa: F401 - these tests need the real SDK: a missing one must fail, not skip
from test_protocol_fakes import cell, fake_vicon, free_loopback_host

from cellrt import geometry
from cellrt import messages as m
from drivers.node import ActionError
from drivers.vicon import ViconBackend, robust_average


def capture(frames: int = 10) -> m.Command:
    return m.Command(job_id="j", seq=1, deadline_ns=time.time_ns() + 10**10, action="capture", args={"frames": frames})


def test_robust_average_drops_outliers_and_reports_spread():
    rng = np.random.default_rng(0)
    pts = [np.array([1.0, 2.0, 3.0]) + rng.normal(0, 0.05, 3) for _ in range(9)] + [np.array([40.0, 2.0, 3.0])]
    mean, spread, rejected = robust_average({"T1L": pts}, outlier_mm=1.5)
    assert rejected == 1 and np.allclose(mean["T1L"], [1, 2, 3], atol=0.1) and 0 < spread["T1L"] < 0.2


@pytest.mark.timeout(30)
def test_snapshot_occlusion_retries_and_faults():
    with fake_vicon("--standalone-seed", "3") as vicon:
        v = ViconBackend(None, cell(vicon_host=vicon.host), connect=True)
        try:
            assert v.connect_s < 3.0
            res = v.capture(capture(10))
            snap = m.Snapshot(**res["snapshot"]) if isinstance(res["snapshot"], dict) else res["snapshot"]
            assert snap.frames == 10 and len(snap.deflection_mm) == 8
            assert max(abs(d) for d in snap.deflection_mm) < 3.0  # a fresh strip: flat within its bow and noise
            assert set(snap.spread_mm) == set(geometry.MARKER_LABELS) and max(snap.spread_mm.values()) < 0.5
            assert res["attempts"] == 1 and res["frame_numbers"][1] - res["frame_numbers"][0] >= 9
            # Occluded for a few frames: the capture retries and succeeds.
            vicon("occlude_for 25 T3L,T3R")
            res = v.capture(capture(10))
            assert res["attempts"] >= 2
            # Occluded for good: a fault naming the markers, after the retries, in bounded time.
            vicon("occlude T5R")
            t0 = time.monotonic()
            with pytest.raises(ActionError, match="markers occluded: T5R in all 4 tries"):
                v.capture(capture(10))
            assert time.monotonic() - t0 < 3.0
            vicon("clear")
            time.sleep(0.05)
            st = v.state()  # between captures the markers stream as state
            assert st is not None and len(st.markers) == len(geometry.MARKER_LABELS)
            # A server that drops the connection mid-job is an error, not a hang.
            vicon("drop")
            with pytest.raises(ActionError, match="closed the connection|sent no new frame"):
                v.capture(capture(5))
            v.close()
            v.connect()
            assert v.capture(capture(3))["attempts"] == 1
            # A server that stops sending frames is an error within the frame deadline.
            vicon("silent")
            t0 = time.monotonic()
            with pytest.raises(ActionError, match="sent no new frame within 1.0 s"):
                v.capture(capture(5))
            assert time.monotonic() - t0 < 4.0
        finally:
            v.close()


@pytest.mark.timeout(20)
def test_connect_errors_are_clear_and_fast():
    t0 = time.monotonic()
    with pytest.raises(ActionError, match=r"cannot reach the Vicon at 127\.0\.0\.\d+: ClientConnectionFailed"):
        ViconBackend(None, cell(vicon_host=free_loopback_host()))
    assert time.monotonic() - t0 < 2.0
    with fake_vicon() as vicon:
        vicon("silent")
        t0 = time.monotonic()
        with pytest.raises(ActionError, match="sent no new frame"):
            ViconBackend(None, cell(vicon_host=vicon.host))
        assert time.monotonic() - t0 < 8.0
    with fake_vicon("--subject", "other") as vicon:
        with pytest.raises(ActionError, match="does not stream subject 'coupon' \\(it streams: other\\)"):
            ViconBackend(None, cell(vicon_host=vicon.host))

"""drivers/vicon.py with the real pyvicon-datastream SDK against fakes/vicon_server.py."""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from contextlib import contextmanager

import numpy as np
import procs
import pytest
import pyvicon_datastream  # noqa: F401 - these tests need the real SDK: a missing one must fail, not skip
from test_protocol_fakes import FakeVicon, fake_vicon, free_loopback_host, wait_port

from cellrt import geometry
from cellrt import messages as m
from drivers import cellfile
from drivers.node import ActionError
from drivers.vicon import ViconBackend, robust_average, strip_speed
from fakes.protocol_cell import protocol_cell_file


def capture(frames: int = 10) -> m.Command:
    return m.Command(job_id="j", seq=1, deadline_ns=time.time_ns() + 10**10, action="capture", args={"frames": frames})


def vicon_cell(host: str, mode: str = "coupon", **vicon) -> cellfile.CellFile:
    cf = cellfile.loads(protocol_cell_file("127.0.0.1", host, "cell1", 240.0, vicon_mode=mode), "test cell")
    for k, v in vicon.items():
        setattr(cf.vicon, k, v)
    return cf


@contextmanager
def backend(vicon: FakeVicon, mode: str = "coupon", **settings):
    v = ViconBackend(None, vicon_cell(vicon.host, mode, **settings))
    try:
        yield v
    finally:
        v.close()


def test_robust_average_drops_outliers_and_reports_spread():
    rng = np.random.default_rng(0)
    pts = [np.array([1.0, 2.0, 3.0]) + rng.normal(0, 0.05, 3) for _ in range(9)] + [np.array([40.0, 2.0, 3.0])]
    mean, spread, rejected = robust_average({"T1L": pts}, outlier_mm=1.5)
    assert rejected == 1 and np.allclose(mean["T1L"], [1, 2, 3], atol=0.1) and 0 < spread["T1L"] < 0.2


def test_strip_speed_is_the_mean_velocity_with_its_noise():
    rng = np.random.default_rng(1)
    t = np.arange(10) / 100.0
    moving = {f"M{i}": [(tt, np.array([100.0 * tt, 0.0, 0.0]) + rng.normal(0, 0.2, 3)) for tt in t] for i in range(19)}
    speed, se, _, _ = strip_speed(moving)
    assert abs(speed - 100.0) < 5.0 and 0.1 < se < 2.0
    still = {k: [(tt, p - np.array([100.0 * tt, 0.0, 0.0])) for tt, p in v] for k, v in moving.items()}
    speed, se, _, _ = strip_speed(still)
    assert speed < 3 * se + 0.5


@pytest.mark.timeout(40)
def test_snapshot_one_edge_fallback_occlusion_retries_and_faults():
    with fake_vicon("--standalone-seed", "3") as vicon, backend(vicon) as v:
        assert v.connect_s < 3.0
        res = v.capture(capture(10))
        snap = m.Snapshot(**res["snapshot"])
        assert snap.frames == 10 and len(snap.deflection_mm) == 8
        assert max(abs(d) for d in snap.deflection_mm) < 3.0  # a fresh strip: flat within its bow and noise
        assert set(snap.spread_mm) == set(geometry.MARKER_LABELS) and max(snap.spread_mm.values()) < 0.5
        assert res["attempts"] == 1 and res["frame_numbers"][1] - res["frame_numbers"][0] >= 9
        assert res["single_edge"] == []
        # Occluded for a few frames: the capture retries and succeeds.
        vicon("occlude_for 25 T3L,T3R")
        assert v.capture(capture(10))["attempts"] >= 2
        # One edge occluded for good: measured on the other edge, and the reply names what was missing.
        vicon("occlude T5L")
        res = v.capture(capture(10))
        assert res["attempts"] == 1 and res["single_edge"] == ["T5L"]
        d_one = np.asarray(res["snapshot"]["deflection_mm"])
        assert np.max(np.abs(d_one - np.asarray(snap.deflection_mm))) < 1.0
        # Both edges of a pair: no midline there; a fault naming them, after the retries, in bounded time.
        vicon("occlude T5R")
        t0 = time.monotonic()
        with pytest.raises(ActionError, match="markers occluded: T5L, T5R in all 4 tries"):
            v.capture(capture(10))
        assert time.monotonic() - t0 < 5.0
        vicon("clear")
        time.sleep(0.05)
        st = v.state()  # between captures the markers stream as state
        assert st is not None and len(st.markers) == len(geometry.MARKER_LABELS)
        # A server that stops sending frames is an error within the frame deadline.
        vicon("silent")
        t0 = time.monotonic()
        with pytest.raises(ActionError, match="sent no new frame within 1.0 s"):
            v.capture(capture(5))
        assert time.monotonic() - t0 < 4.0


@pytest.mark.timeout(40)
def test_a_moving_strip_and_too_many_outliers_are_refused():
    with fake_vicon("--standalone-seed", "4") as vicon, backend(vicon, occlusion_retries=1) as v:
        vicon("move 100")
        with pytest.raises(ActionError, match=r"the strip moves at (9\d|1\d\d)\.\d ± \d+\.\d mm/s during the capture "
                                              r"\(limit 5.0 mm/s; fastest \w+ at"):
            v.capture(capture(20))
        vicon("move off")
        vicon("reflect 0.6")
        with pytest.raises(ActionError, match=r"\d+ of \d+ samples rejected as outliers \(\d+ % > 10 %\)"):
            v.capture(capture(20))
        vicon("reflect 0")
        res = v.capture(capture(20))
        assert res["rejected_fraction"] <= 0.1 and res["speed_mm_s"] < 5.0


@pytest.mark.timeout(40)
@pytest.mark.parametrize("rate", [100, 500])
def test_settle_is_a_time_at_the_servers_frame_rate_and_frames_are_waited_for(rate):
    with fake_vicon("--standalone-seed", "5", "--rate", str(rate)) as vicon, backend(vicon, settle_s=0.1) as v:
        assert v.rate_hz == pytest.approx(rate)
        before = json.loads(vicon("status"))
        res = v.capture(capture(10))
        after = json.loads(vicon("status"))
        assert res["settle_frames"] == math.ceil(0.1 * rate)  # 0.1 s, whatever the rate
        consumed = res["frame_numbers"][1] - res["frame_numbers"][0] + 1 + res["settle_frames"]
        # The SDK waits for the frames the server pushes: no request per frame.
        assert (after["requests"] - before["requests"]) / consumed <= 1.5


@pytest.mark.timeout(60)
def test_every_capture_mode_measures_the_same_strip():
    """Three ways to set up Tracker, one strip (the same seed): the same deflection."""
    results = {}
    for mode in ("coupon", "pairs", "unlabelled"):
        with fake_vicon("--standalone-seed", "6", "--mode", mode) as vicon, backend(vicon, mode) as v:
            res = v.capture(capture(20))
            assert res["mode"] == mode and res["single_edge"] == []
            results[mode] = np.asarray(res["snapshot"]["deflection_mm"])
            if mode == "unlabelled":
                again = v.capture(capture(20))  # named from the previous capture now
                assert np.max(np.abs(np.asarray(again["snapshot"]["deflection_mm"]) - results[mode])) < 0.5
    for mode in ("pairs", "unlabelled"):
        assert np.max(np.abs(results[mode] - results["coupon"])) < 0.5, results


@pytest.mark.timeout(40)
def test_a_whole_coupon_subject_that_loses_its_labels_when_bent():
    """Tracker's rigid whole-coupon subject fails on a bent strip: coupon mode cannot measure it, the
    unlabelled mode names the same markers by geometry."""
    with fake_vicon("--standalone-seed", "7", "--lose-labels-mm", "0.01") as vicon:
        with backend(vicon, occlusion_retries=0) as v:
            with pytest.raises(ActionError, match="markers occluded: T1L, T1R, T2L, T2R"):
                v.capture(capture(10))
        assert json.loads(vicon("status"))["labels_lost"] > 0
    with fake_vicon("--standalone-seed", "7", "--mode", "unlabelled") as vicon, backend(vicon, "unlabelled") as v:
        assert len(v.capture(capture(10))["snapshot"]["markers"]) == len(geometry.MARKER_LABELS)


@contextmanager
def vicon_on(host: str, seed: str = "8"):
    p = procs.spawn([sys.executable, "-m", "fakes.vicon_server", "--host", host, "--standalone-seed", seed])
    try:
        wait_port(host, 30011)
        yield FakeVicon(host)
    finally:
        procs.stop(p)


@pytest.mark.timeout(120)
def test_the_driver_reconnects_after_the_server_restarts():
    host = free_loopback_host()
    with vicon_on(host) as vicon:
        v = ViconBackend(None, vicon_cell(vicon.host, reconnect_timeout_s=30.0))  # a busy machine starts it slowly
    try:
        # The server is gone: the capture says so in bounded time.
        with pytest.raises(ActionError, match="closed the connection|sent no new frame|cannot reach the Vicon"):
            v.capture(capture(5))
        # It comes back while the next capture is retrying: that capture connects and measures.
        box: dict = {}
        th = threading.Thread(target=lambda: box.setdefault("r", _try(v.capture, capture(5))))
        th.start()
        time.sleep(1.0)
        with vicon_on(host):
            th.join(40)
            assert isinstance(box.get("r"), dict), box
            assert box["r"]["attempts"] == 1
    finally:
        v.close()


def _try(fn, *args):  # noqa: ANN001, ANN202
    try:
        return fn(*args)
    except Exception as e:
        return e


@pytest.mark.timeout(20)
def test_connect_errors_are_clear_and_fast():
    t0 = time.monotonic()
    with pytest.raises(ActionError, match=r"cannot reach the Vicon at 127\.0\.0\.\d+: ClientConnectionFailed"):
        ViconBackend(None, vicon_cell(free_loopback_host()))
    assert time.monotonic() - t0 < 2.0
    with fake_vicon() as vicon:
        vicon("silent")
        t0 = time.monotonic()
        with pytest.raises(ActionError, match="sent no new frame"):
            ViconBackend(None, vicon_cell(vicon.host))
        assert time.monotonic() - t0 < 8.0
    with fake_vicon("--subject", "other") as vicon:
        with pytest.raises(ActionError, match="does not stream subject 'coupon', which coupon mode needs "
                                              r"\(it streams: other\)"):
            ViconBackend(None, vicon_cell(vicon.host))
    with fake_vicon("--mode", "coupon") as vicon:
        with pytest.raises(ActionError, match="does not stream subject 'T1', which pairs mode needs"):
            ViconBackend(None, vicon_cell(vicon.host, "pairs"))

"""The Vicon backend on pyvicon-datastream 0.2.4 (Vicon DataStream SDK 1.11): averaged marker snapshots.

capture (args: frames = K): skip the cell file's settle frames (the released strip springs back and
rings), then take K new frames (frame numbers must advance: in ClientPull mode the SDK hands back the
latest frame, so a fast poll sees the same one twice), read every labelled marker of the subject
(T{i}L/T{i}R, G1..G3: cellrt/geometry.py), and per marker reject samples farther than `outlier_mm`
from its median, average the rest and report the spread (largest per-axis standard deviation).
A marker occluded in too many frames, or too spread out, makes the capture retry (`occlusion_retries`),
then fail naming the markers. The coupon frame (tracker 1 + the gripper/robot markers) and the edge-pair
average come from geometry.deflection_from_markers, exactly as the fake backend does, and the reply is
the same: {"snapshot": Snapshot as builtins, "attempts": n, ...}.

Every SDK result is checked: connect() returns ClientConnectionFailed (no exception) when nothing
listens, and a silent server connects fine but returns NoFrame after about a second per get_frame
(docs/libraries.md). connect() releases the GIL, so it runs in a thread we can stop waiting for; get_frame
holds the GIL for at most that second, so each capture is bounded by frame_timeout_s per frame.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from cellrt import contracts as c
from cellrt import geometry
from cellrt import messages as m
from cellrt.errors import BadInput
from drivers.cellfile import CellFile, ViconSection
from drivers.node import Action, ActionError, DriverNode, Refused

log = logging.getLogger("cellrt.driver.vicon")


def robust_average(samples: dict[str, list[np.ndarray]], outlier_mm: float) -> tuple[dict[str, np.ndarray],
                                                                                     dict[str, float], int]:
    """Per label: drop samples farther than outlier_mm from the median, mean and spread of the rest.

    Returns (mean, spread_mm, samples rejected). The median is robust to a minority of bad frames
    (a marker swapped for a reflection for a frame or two) where the mean is not."""
    mean: dict[str, np.ndarray] = {}
    spread: dict[str, float] = {}
    rejected = 0
    for label, pts in samples.items():
        p = np.asarray(pts, dtype=float)
        med = np.median(p, axis=0)
        keep = np.linalg.norm(p - med, axis=1) <= outlier_mm
        rejected += int(np.count_nonzero(~keep))
        kept = p[keep]
        mean[label] = kept.mean(axis=0)
        spread[label] = float(np.max(np.std(kept, axis=0))) if len(kept) > 1 else 0.0
    return mean, spread, rejected


class ViconBackend:
    """Vicon backend (contracts: capture; state MarkerFrame on vicon/frame)."""

    def __init__(self, node: DriverNode | None, cell: CellFile, connect: bool = True) -> None:
        self.node, self.cfg = node, cell.vicon
        self.client: Any = None
        self.connect_s = 0.0
        self.frame_number = 0
        self.last_frame: list[m.Marker] = []
        self.labels = list(geometry.DEFAULT_LAYOUT.labels)
        self._lock = threading.Lock()
        if connect:
            self.connect()

    # connection ------------------------------------------------------------------------------------

    def connect(self) -> float:
        try:
            from pyvicon_datastream import PyViconDatastream, Result, StreamMode
        except ImportError as e:
            raise ActionError(f"pyvicon-datastream is not installed ({e}): pip install '.[cell]' "
                              "(scripts/build-pyvicon.sh builds it offline)") from None
        cfg = self.cfg
        t0 = time.monotonic()
        client = PyViconDatastream()
        box: dict[str, Any] = {}
        # connect() releases the GIL: a thread we can stop waiting for keeps the deadline ours.
        th = threading.Thread(target=lambda: box.setdefault("r", client.connect(cfg.host)), daemon=True)
        th.start()
        th.join(cfg.connect_timeout_s)
        if th.is_alive():
            raise ActionError(f"the Vicon at {cfg.host} did not answer connect within {cfg.connect_timeout_s:.1f} s")
        r = box.get("r")
        if r != Result.Success:
            raise ActionError(f"cannot reach the Vicon at {cfg.host}: {getattr(r, 'name', r)} "
                              "(nothing listens on its port: wrong address or Vicon Tracker not running)")
        for what, res in (("enable marker data", client.enable_marker_data()),
                          ("set the stream mode", client.set_stream_mode(StreamMode.ClientPull))):
            if res != Result.Success:
                raise ActionError(f"the Vicon at {cfg.host} refused to {what}: {res.name}")
        self.client = client
        self._first_frame(t0)
        self.connect_s = time.monotonic() - t0
        log.info("connected to the Vicon at %s in %.2f s, subject %s", cfg.host, self.connect_s, cfg.subject)
        return self.connect_s

    def _first_frame(self, t0: float) -> None:
        """A connected Vicon that sends no frames, or not our subject, is an error now, not at the first capture."""
        cfg = self.cfg
        self._next_frame(max(cfg.frame_timeout_s, cfg.connect_timeout_s - (time.monotonic() - t0)))
        names = [self.client.get_subject_name(i) for i in range(self.client.get_subject_count())]
        if cfg.subject not in names:
            raise ActionError(f"the Vicon at {cfg.host} does not stream subject {cfg.subject!r} "
                              f"(it streams: {', '.join(n for n in names if n) or 'no subjects'})")
        markers = {self.client.get_marker_name(cfg.subject, i) for i in range(self.client.get_marker_count(cfg.subject))}
        missing = [k for k in self.labels if k not in markers]
        if missing:
            raise ActionError(f"subject {cfg.subject!r} on the Vicon has no markers {', '.join(missing)} "
                              f"(the cell needs {', '.join(self.labels)})")

    def _next_frame(self, timeout_s: float) -> int:
        """Wait for a frame newer than the last one; returns its number."""
        from pyvicon_datastream import Result

        deadline = time.monotonic() + timeout_s
        while True:
            r = self.client.get_frame()
            if r == Result.Success:
                n = int(self.client.get_frame_number())
                if n != self.frame_number:
                    self.frame_number = n
                    return n
            elif r == Result.NotConnected:
                raise ActionError(f"the Vicon at {self.cfg.host} closed the connection")
            if time.monotonic() > deadline:
                raise ActionError(f"the Vicon at {self.cfg.host} sent no new frame within {timeout_s:.1f} s "
                                  f"(last: {r.name}, frame {self.frame_number})")
            if self.node is not None and self.node.stop_requested.is_set():
                raise ActionError("stopped")
            time.sleep(0.001)  # a new frame comes at the camera's rate; do not spin on the latest one

    def _read(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for k in self.labels:
            p = self.client.get_marker_global_translation(self.cfg.subject, k)  # None when occluded
            if p is not None:
                out[k] = np.asarray(p, dtype=float)
        return out

    # actions -------------------------------------------------------------------------------------------

    def actions(self) -> dict[str, Action]:
        return {c.VICON_CAPTURE: self.capture}

    def capture(self, cmd: m.Command) -> dict[str, Any]:
        cfg: ViconSection = self.cfg
        k = c.args_of(cmd).frames
        if k > cfg.max_frames:  # the contract allows up to MAX_FRAMES; this cell file asks for fewer
            raise Refused(f"frames: this cell's Vicon averages at most {cfg.max_frames} frames (vicon.max_frames), got {k}")
        with self._lock:
            if self.client is None:
                self.connect()
            t0 = time.monotonic()
            problem = ""
            for attempt in range(1, cfg.occlusion_retries + 2):
                for _ in range(cfg.settle_frames):
                    self._next_frame(cfg.frame_timeout_s)
                samples: dict[str, list[np.ndarray]] = {}
                first = 0
                for i in range(k):
                    n = self._next_frame(cfg.frame_timeout_s)
                    first = first or n
                    frame = self._read()
                    for label, p in frame.items():
                        samples.setdefault(label, []).append(p)
                    if i == k - 1:
                        self.last_frame = [m.Marker(label=lb, position_mm=[float(v) for v in p]) for lb, p in frame.items()]
                mean, spread, rejected = robust_average(samples, cfg.outlier_mm)
                # A marker must be seen in at least half the frames (and once at least) to count.
                need = max(1, (k + 1) // 2)
                occluded = sorted(lb for lb in self.labels if len(samples.get(lb, ())) < need)
                wide = sorted(lb for lb, s in spread.items() if s > cfg.max_spread_mm)
                if not occluded and not wide:
                    break
                problem = (f"markers occluded: {', '.join(occluded)}" if occluded else "") + \
                          ("; " if occluded and wide else "") + \
                          (f"spread over {cfg.max_spread_mm} mm: {', '.join(wide)}" if wide else "")
                log.warning("capture attempt %d: %s", attempt, problem)
            else:
                raise ActionError(f"{problem} in all {cfg.occlusion_retries + 1} tries")
        markers = [m.Marker(label=lb, position_mm=[float(v) for v in p]) for lb, p in sorted(mean.items())]
        try:
            deflection, diag = geometry.deflection_from_markers(mean)
        except BadInput as e:
            raise ActionError(f"markers do not make a coupon frame: {e}") from None
        snap = m.Snapshot(deflection_mm=[float(v) for v in deflection], frames=k,
                          spread_mm={lb: round(v, 4) for lb, v in spread.items()}, markers=markers)
        return {"snapshot": m.to_builtins(snap), "attempts": attempt, "rejected": rejected,
                "frame_numbers": [first, self.frame_number], "duration_s": time.monotonic() - t0,
                "frame_rms_mm": diag["frame_rms_mm"]}

    def stop(self) -> None:
        pass  # nothing moves

    def state(self) -> m.MarkerFrame | None:
        """The labelled markers of the newest frame (between captures the node streams them at its rate)."""
        if self.client is not None and self._lock.acquire(blocking=False):
            try:
                from pyvicon_datastream import Result

                if self.client.get_frame() == Result.Success:
                    n = int(self.client.get_frame_number())
                    if n != self.frame_number:
                        self.frame_number = n
                        self.last_frame = [m.Marker(label=lb, position_mm=[float(v) for v in p])
                                           for lb, p in self._read().items()]
            except Exception as e:  # state is best effort; a capture reports the real error
                log.debug("state frame: %s", e)
            finally:
                self._lock.release()
        if not self.last_frame:
            return None
        return m.MarkerFrame(frame_number=self.frame_number, subject=self.cfg.subject, markers=self.last_frame)

    def close(self) -> None:
        client, self.client = self.client, None
        if client is not None:
            try:
                client.disconnect()
            except Exception as e:
                log.debug("disconnect: %s", e)

"""The Vicon backend on pyvicon-datastream 0.2.4 (Vicon DataStream SDK 1.11): averaged marker snapshots.

capture (args: contracts.CaptureArgs, frames = K):
1. settle: skip the frames of the cell file's settle_s at the server's own frame rate (the released
   strip springs back and rings; Tracker runs at 100 to 500 Hz, so a frame count would mean a
   different wait on every system);
2. take K new frames and name the markers the way the cell file's `mode` says Tracker is set up
   (docs/drivers.md): `coupon` (one subject for the whole strip), `pairs` (a small rigid subject per
   tracker pair, T1..T8, and one for the gripper), `unlabelled` (the gripper's subject; the strip's
   markers come unlabelled and get their names from the geometry: the nearest expected position,
   from the previous capture, else the flat layout placed by the gripper's markers);
3. per marker reject samples farther than `outlier_mm` from its median, average the rest, report the
   spread (largest per-axis standard deviation), and check the capture as a whole: the reference
   markers and at least one edge of every tracker pair seen, the spread, the fraction of samples
   rejected, and the strip's speed during the capture (the mean marker velocity: a moving strip is
   refused with its speed). A failed check retries (`occlusion_retries`), then fails naming it.
A tracker seen on one edge only is measured on that edge (cellrt/geometry.py) and the reply names the
missing marker. The reply: {"snapshot": Snapshot as builtins, "attempts": n, "single_edge": [...], ...}.

The SDK: ServerPush mode, so get_frame waits for the next frame the server pushes instead of asking
for one each call (ClientPull answers with the latest frame, the same one many times over a fast
poll). Every result is checked: connect() returns ClientConnectionFailed (no exception) when nothing
listens, a silent server connects but get_frame returns NoFrame after about a second, and a server
that went away returns NotConnected: the client is then dropped and the next capture (or the state
stream between captures) connects again, retrying with backoff, so a Tracker restart needs no driver
restart. connect() releases the GIL, so it runs in a thread we can stop waiting for.
"""

from __future__ import annotations

import logging
import math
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

LAYOUT = geometry.DEFAULT_LAYOUT
TRACKERS = geometry.tracker_labels(len(LAYOUT.tracker_y_mm))
GRIPPER = tuple(k for k, _ in LAYOUT.gripper_mm)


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
        kept = p[keep] if np.any(keep) else p
        mean[label] = kept.mean(axis=0)
        spread[label] = float(np.max(np.std(kept, axis=0))) if len(kept) > 1 else 0.0
    return mean, spread, rejected


def strip_speed(tracks: dict[str, list[tuple[float, np.ndarray]]]) -> tuple[float, float, str, float]:
    """(speed of the strip in mm/s, its standard error, fastest marker, its speed) from least squares.

    The strip's speed is that of the mean of the markers' velocities: one marker's velocity over a
    short capture carries the Vicon's noise divided by the capture's time span (10 frames at 500 Hz
    span 18 ms: about 10 mm/s per marker), the mean over 19 markers a quarter of it. The standard
    error (from the fits' residuals) says how much of the speed is noise."""
    vel: dict[str, np.ndarray] = {}
    var: list[float] = []
    for label, tr in tracks.items():
        if len(tr) < 3:
            continue
        t = np.array([x[0] for x in tr])
        p = np.stack([x[1] for x in tr])
        dt = t - t.mean()
        denom = float(dt @ dt)
        if denom <= 0:
            continue
        v = (dt @ (p - p.mean(axis=0))) / denom
        vel[label] = v
        resid = p - p.mean(axis=0) - np.outer(dt, v)
        var.append(float(np.sum(resid**2)) / (3 * max(len(tr) - 2, 1)) / denom)
    if not vel:
        return 0.0, 0.0, "", 0.0
    mean_v = np.mean(np.stack(list(vel.values())), axis=0)
    se = float(np.sqrt(np.sum(var))) / len(vel)
    fastest = max(vel, key=lambda k: float(np.linalg.norm(vel[k])))
    return float(np.linalg.norm(mean_v)), se, fastest, float(np.linalg.norm(vel[fastest]))


class ViconBackend:
    """Vicon backend (contracts: capture; state MarkerFrame on vicon/frame)."""

    def __init__(self, node: DriverNode | None, cell: CellFile, connect: bool = True) -> None:
        self.node, self.cfg = node, cell.vicon
        self.client: Any = None
        self.connect_s = 0.0
        self.frame_number = 0
        self.rate_hz = 0.0
        self.last_frame: list[m.Marker] = []
        self.labels = list(LAYOUT.labels)
        # unlabelled mode: where each strip marker was at the last capture (world mm)
        self.expected: dict[str, np.ndarray] = {}
        self._lock = threading.Lock()
        self._retry_at = 0.0  # the state stream's next reconnect attempt (monotonic)
        self._backoff_s = 0.1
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
        steps = [("enable marker data", client.enable_marker_data)]
        if cfg.mode == "unlabelled":
            steps.append(("enable unlabelled marker data", client.enable_unlabeled_marker_data))
        steps.append(("set the stream mode", lambda: client.set_stream_mode(StreamMode.ServerPush)))
        for what, step in steps:
            res = step()
            if res != Result.Success:
                raise ActionError(f"the Vicon at {cfg.host} refused to {what}: {res.name}")
        self.client = client
        try:
            self._first_frame(t0)
        except ActionError:
            self._drop()
            raise
        self.connect_s = time.monotonic() - t0
        self._backoff_s = 0.1
        log.info("connected to the Vicon at %s in %.2f s: %s mode, %.0f Hz", cfg.host, self.connect_s, cfg.mode,
                 self.rate_hz)
        return self.connect_s

    def _subjects(self) -> dict[str, list[str]]:
        """The subjects this mode expects Tracker to stream, with the markers each must have."""
        cfg = self.cfg
        if cfg.mode == "coupon":
            return {cfg.subject: list(self.labels)}
        if cfg.mode == "pairs":
            pairs = {f"T{i}": [f"T{i}L", f"T{i}R"] for i in range(1, len(LAYOUT.tracker_y_mm) + 1)}
            return {**pairs, cfg.gripper_subject: list(GRIPPER)}
        return {cfg.gripper_subject: list(GRIPPER)}

    def _first_frame(self, t0: float) -> None:
        """A connected Vicon that sends no frames, or not the subjects this mode needs, is an error now."""
        cfg = self.cfg
        self._next_frame(max(cfg.frame_timeout_s, cfg.connect_timeout_s - (time.monotonic() - t0)))
        rate = float(self.client.get_frame_rate() or 0.0)
        self.rate_hz = rate if math.isfinite(rate) and rate > 0 else 100.0
        names = [self.client.get_subject_name(i) for i in range(self.client.get_subject_count())]
        for subject, labels in self._subjects().items():
            if subject not in names:
                raise ActionError(f"the Vicon at {cfg.host} does not stream subject {subject!r}, which {cfg.mode} "
                                  f"mode needs (it streams: {', '.join(n for n in names if n) or 'no subjects'})")
            markers = {self.client.get_marker_name(subject, i) for i in range(self.client.get_marker_count(subject))}
            missing = [k for k in labels if k not in markers]
            if missing:
                raise ActionError(f"subject {subject!r} on the Vicon has no markers {', '.join(missing)} "
                                  f"(it needs {', '.join(labels)})")

    def _drop(self) -> None:
        client, self.client = self.client, None
        if client is not None:
            try:
                client.disconnect()
            except Exception as e:
                log.debug("disconnect: %s", e)

    def _ensure_connected(self) -> None:
        """Connect if there is no client, retrying with backoff for reconnect_timeout_s (a Tracker restart)."""
        if self.client is not None:
            return
        deadline = time.monotonic() + self.cfg.reconnect_timeout_s
        delay = 0.1
        while True:
            try:
                self.connect()
                return
            except ActionError as e:
                if time.monotonic() + delay > deadline:
                    raise ActionError(f"{e} (retried for {self.cfg.reconnect_timeout_s:.1f} s)") from None
            if self.node is not None and self.node.stop_requested.wait(delay):
                raise ActionError("stopped")
            if self.node is None:
                time.sleep(delay)
            delay = min(2 * delay, 1.0)

    def _next_frame(self, timeout_s: float) -> int:
        """Wait for a frame newer than the last one (the SDK waits for the server's push); returns its number."""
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
                self._drop()
                raise ActionError(f"the Vicon at {self.cfg.host} closed the connection (the next capture connects again)")
            if time.monotonic() > deadline:
                raise ActionError(f"the Vicon at {self.cfg.host} sent no new frame within {timeout_s:.1f} s "
                                  f"(last: {r.name}, frame {self.frame_number})")
            if self.node is not None and self.node.stop_requested.is_set():
                raise ActionError("stopped")

    def _marker(self, subject: str, label: str) -> np.ndarray | None:
        p = self.client.get_marker_global_translation(subject, label)  # None when occluded
        return None if p is None else np.asarray(p, dtype=float)

    def _read(self, expected: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """The named markers of the current frame. In unlabelled mode, `expected` (label -> world mm)
        names the unlabelled ones; the frame's own names then become the next frame's expectation."""
        out: dict[str, np.ndarray] = {}
        for subject, labels in self._subjects().items():
            for k in labels:
                p = self._marker(subject, k)
                if p is not None:
                    out[k] = p
        if self.cfg.mode == "unlabelled":
            n = int(self.client.get_unlabeled_marker_count())
            points = [self.client.get_unlabeled_marker_global_translation(i) for i in range(n)]
            points = [p for p in points if p is not None]
            if expected is None:
                expected = self._expected(out)
            if expected:
                out.update(geometry.assign_along_strip(points, expected, self.cfg.assign_gate_mm, LAYOUT))
        return out

    def _expected(self, gripper: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Where the strip's markers should be: the last capture's positions, else the flat layout placed
        by the gripper's markers (the first capture of a fresh strip)."""
        if self.expected:
            return dict(self.expected)
        try:
            return geometry.layout_in_world(gripper, LAYOUT)
        except BadInput:
            return {}

    # actions -------------------------------------------------------------------------------------------

    def actions(self) -> dict[str, Action]:
        return {c.VICON_CAPTURE: self.capture}

    def capture(self, cmd: m.Command) -> dict[str, Any]:
        cfg: ViconSection = self.cfg
        k = c.args_of(cmd).frames
        if k > cfg.max_frames:  # the contract allows up to MAX_FRAMES; this cell file asks for fewer
            raise Refused(f"frames: this cell's Vicon averages at most {cfg.max_frames} frames (vicon.max_frames), got {k}")
        with self._lock:
            self._ensure_connected()
            t0 = time.monotonic()
            problem = ""
            settle = math.ceil(cfg.settle_s * self.rate_hz)
            for attempt in range(1, cfg.occlusion_retries + 2):
                for _ in range(settle):
                    self._next_frame(cfg.frame_timeout_s)
                samples, tracks, first = self._collect(k)
                problem, result = self._judge(samples, tracks, k)
                if not problem:
                    break
                log.warning("capture attempt %d: %s", attempt, problem)
            else:
                raise ActionError(f"{problem} in all {cfg.occlusion_retries + 1} tries")
        mean, spread, rejected, deflection, diag = result
        single = geometry.missing_edges(mean)
        if single:
            log.warning("capture: one edge only at %s (missing %s)",
                        ", ".join(f"tracker {lb[1:-1]}" for lb in single), ", ".join(single))
        if cfg.mode == "unlabelled":
            self.expected = {lb: p for lb, p in mean.items() if lb in TRACKERS}
        markers = [m.Marker(label=lb, position_mm=[float(v) for v in p]) for lb, p in sorted(mean.items())]
        snap = m.Snapshot(deflection_mm=[float(v) for v in deflection], frames=k,
                          spread_mm={lb: round(v, 4) for lb, v in spread.items()}, markers=markers)
        total = sum(len(v) for v in samples.values())
        return {"snapshot": m.to_builtins(snap), "attempts": attempt, "rejected": rejected,
                "rejected_fraction": rejected / max(total, 1), "speed_mm_s": diag["speed_mm_s"],
                "single_edge": single, "mode": cfg.mode, "rate_hz": self.rate_hz, "settle_frames": settle,
                "frame_numbers": [first, self.frame_number], "duration_s": time.monotonic() - t0,
                "frame_rms_mm": diag["frame_rms_mm"]}

    def _collect(self, k: int) -> tuple[dict[str, list[np.ndarray]], dict[str, list[tuple[float, np.ndarray]]], int]:
        """k new frames: samples per marker, and (time, position) tracks for the strip's speed."""
        samples: dict[str, list[np.ndarray]] = {}
        tracks: dict[str, list[tuple[float, np.ndarray]]] = {}
        first = 0
        expected: dict[str, np.ndarray] | None = None
        for i in range(k):
            n = self._next_frame(self.cfg.frame_timeout_s)
            first = first or n
            frame = self._read(expected)
            if self.cfg.mode == "unlabelled":
                base = self._expected({g: frame[g] for g in GRIPPER if g in frame})
                expected = {**base, **{lb: p for lb, p in frame.items() if lb in TRACKERS}}
            t = n / self.rate_hz
            for label, p in frame.items():
                samples.setdefault(label, []).append(p)
                tracks.setdefault(label, []).append((t, p))
            if i == k - 1:
                self.last_frame = [m.Marker(label=lb, position_mm=[float(v) for v in p]) for lb, p in frame.items()]
        return samples, tracks, first

    def _judge(self, samples: dict[str, list[np.ndarray]], tracks: dict[str, list[tuple[float, np.ndarray]]],
               k: int) -> tuple[str, Any]:
        """'' and the measurement, or what makes this capture no snapshot."""
        cfg = self.cfg
        # A marker must be seen in at least half the frames (and once at least) to count.
        need = max(1, (k + 1) // 2)
        kept = {lb: pts for lb, pts in samples.items() if len(pts) >= need}
        mean, spread, rejected = robust_average(kept, cfg.outlier_mm)
        total = sum(len(v) for v in kept.values())
        gone = [lb for lb in geometry.FRAME_MARKERS if lb not in mean]
        for i in range(1, len(LAYOUT.tracker_y_mm) + 1):
            if f"T{i}L" not in mean and f"T{i}R" not in mean:
                gone += [f"T{i}L", f"T{i}R"]
        problems = []
        if gone:
            problems.append(f"markers occluded: {', '.join(sorted(set(gone)))}")
        wide = sorted(lb for lb, s in spread.items() if s > cfg.max_spread_mm)
        if wide:
            problems.append(f"spread over {cfg.max_spread_mm} mm: {', '.join(wide)}")
        if total and rejected / total > cfg.max_rejected_fraction:
            problems.append(f"{rejected} of {total} samples rejected as outliers "
                            f"({100 * rejected / total:.0f} % > {100 * cfg.max_rejected_fraction:.0f} %)")
        speed, se, fastest, fastest_v = strip_speed({lb: tracks[lb] for lb in kept})
        # Refused only when the speed is over the limit beyond its noise (two standard errors).
        if speed - 2.0 * se > cfg.max_speed_mm_s:
            problems.append(f"the strip moves at {speed:.1f} ± {se:.1f} mm/s during the capture (limit "
                            f"{cfg.max_speed_mm_s} mm/s; fastest {fastest} at {fastest_v:.1f} mm/s)")
        if problems:
            return "; ".join(problems), None
        try:
            deflection, diag = geometry.deflection_from_markers(mean)
        except BadInput as e:
            return f"markers do not make a coupon frame: {e}", None
        diag["speed_mm_s"] = speed
        return "", (mean, spread, rejected, deflection, diag)

    def stop(self) -> None:
        pass  # nothing moves

    def state(self) -> m.MarkerFrame | None:
        """The named markers of the newest frame (between captures the node streams them at its rate);
        with no connection, a reconnect attempt now and then (backoff up to 5 s)."""
        if self._lock.acquire(blocking=False):
            try:
                if self.client is None:
                    if time.monotonic() >= self._retry_at:
                        self._reconnect_for_state()
                else:
                    from pyvicon_datastream import Result

                    r = self.client.get_frame()
                    if r == Result.Success:
                        n = int(self.client.get_frame_number())
                        if n != self.frame_number:
                            self.frame_number = n
                            self.last_frame = [m.Marker(label=lb, position_mm=[float(v) for v in p])
                                               for lb, p in self._read().items()]
                    elif r == Result.NotConnected:
                        self._drop()
            except Exception as e:  # state is best effort; a capture reports the real error
                log.debug("state frame: %s", e)
            finally:
                self._lock.release()
        if not self.last_frame:
            return None
        subject = self.cfg.subject if self.cfg.mode == "coupon" else self.cfg.mode
        return m.MarkerFrame(frame_number=self.frame_number, subject=subject, markers=self.last_frame)

    def _reconnect_for_state(self) -> None:
        try:
            self.connect()
        except ActionError as e:
            self._retry_at = time.monotonic() + self._backoff_s
            self._backoff_s = min(2 * self._backoff_s, 5.0)
            log.debug("reconnect: %s", e)

    def close(self) -> None:
        self._drop()

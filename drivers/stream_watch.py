"""Is the robot state the servo loop acts on fresh and alive? Checked every cycle before a servoL goes out.

Two ways a stream can lie while the socket stays up:
- stale: the controller's timestamp stops advancing (a frozen state stream, a hung receive thread).
  Every servoL on such a state is sent blind: no fresh force, no fresh safety mode. The loop stops
  at the first cycle where the newest state is older than `stale_s`.
- stuck: the timestamp advances but a reading does not change at all. A real UR's TCP force is
  estimated from joint currents and its pose from encoders: while the TCP is commanded to move, no
  two consecutive readings are bit-identical for long. A force stuck at 0 N would otherwise pass
  every force limit. A reading identical across new states for `stuck_s` while the commanded TCP
  moved more than `move_mm` is a stuck sensor.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class StreamWatch:
    def __init__(self, stale_s: float, stuck_s: float, move_mm: float = 0.5) -> None:
        self.stale_s, self.stuck_s, self.move_mm = stale_s, stuck_s, move_mm
        self._stamp: float | None = None
        self._fresh_at = 0.0
        self._last: dict[str, tuple[float, ...]] = {}
        self._since: dict[str, tuple[float, np.ndarray]] = {}  # reading -> (when it stopped changing, commanded then)

    def update(self, now: float, stamp: float, force: Sequence[float], pose: Sequence[float],
               commanded_m: Sequence[float]) -> str:
        """The problem with the state seen at `now` (s, any monotonic clock), or ''."""
        if stamp != self._stamp:
            self._stamp, self._fresh_at = stamp, now
            cmd = np.asarray(commanded_m[:3], dtype=float)
            for name, reading in (("TCP force", force), ("TCP pose", pose)):
                value = tuple(float(v) for v in reading)
                if value != self._last.get(name):
                    self._last[name] = value
                    self._since.pop(name, None)
                    continue
                since, cmd0 = self._since.setdefault(name, (now, cmd))
                moved_mm = float(np.linalg.norm(cmd - cmd0)) * 1000.0
                if now - since > self.stuck_s and moved_mm > self.move_mm:
                    what = f"{np.linalg.norm(value[:3]):.1f} N" if name == "TCP force" else "one pose"
                    return (f"{name} reading stuck at {what} for {now - since:.2f} s while the TCP was commanded "
                            f"{moved_mm:.1f} mm (a stuck sensor or state)")
            return ""
        age = now - self._fresh_at
        if age > self.stale_s:
            return f"no fresh robot state for {age * 1e3:.1f} ms (limit {self.stale_s * 1e3:.1f} ms)"
        return ""

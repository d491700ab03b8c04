"""What a person watching a job sees: progress lines, operator events, and a live status line.

Three kinds of output, all on stderr:
- `say`: a progress line ("[  12.3s] cycle 2/6: max error ..."), kept;
- `event`: an operator request or decision, kept and marked (never a logger line);
- `live`: a transient status during a pass or a capture (percent of the pass, force). On a
  terminal it is redrawn in place (rich); otherwise only its milestones (every quarter of a pass)
  are printed as plain lines, so a log file stays readable.

`PassWatch` makes the live status from the bus: the arm's state stream during a pass (how far the
TCP has moved along the toolpath, the force it feels) and the Vicon's frames during a capture. It
decodes at most ten arm states a second, whatever the stream's rate.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable
from typing import IO, Any

from cellrt import messages as m
from cellrt import topics

LIVE_PERIOD_S = 0.1
MILESTONES = (25, 50, 75, 100)
MIN_SHOWN_S = 0.5  # a pass over sooner (a dry run at full speed) is not worth a line


class Display:
    """Progress output for one job; `close()` ends the live line."""

    def __init__(self, quiet: bool = False, stream: IO[str] | None = None, tty: bool | None = None,
                 t0: float | None = None) -> None:
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.t0 = time.monotonic() if t0 is None else t0
        self._lock = threading.Lock()
        self._live: Any = None  # rich.live.Live while a status is shown on a terminal
        self._console: Any = None

    def _stamp(self) -> str:
        return f"[{time.monotonic() - self.t0:6.1f}s]"

    def _console_(self) -> Any:
        if self._console is None:
            from rich.console import Console

            self._console = Console(file=self.stream, highlight=False, soft_wrap=True)
        return self._console

    def _print(self, line: str, style: str = "") -> None:
        with self._lock:
            if self.tty:
                self._console_().print(f"{self._stamp()} {line}", style=style or None, markup=False)
            else:
                self.stream.write(f"{self._stamp()} {line}\n")
                self.stream.flush()

    def say(self, line: str) -> None:
        if not self.quiet:
            self._print(line)

    def event(self, line: str) -> None:
        if not self.quiet:
            self._print(line, "bold yellow")

    def live(self, text: str, milestone: bool = False) -> None:
        """A transient status; `milestone` marks the ones worth a plain line when not on a terminal."""
        if self.quiet:
            return
        if not self.tty:
            if milestone:
                self._print(text)
            return
        with self._lock:
            from rich.text import Text

            if self._live is None:
                from rich.live import Live

                self._live = Live(Text(text), console=self._console_(), transient=True, refresh_per_second=8,
                                  redirect_stdout=False, redirect_stderr=False)
                self._live.start()
            else:
                self._live.update(Text(text, style="cyan"))

    def clear_live(self) -> None:
        with self._lock:
            if self._live is not None:
                self._live.stop()
                self._live = None

    def close(self) -> None:
        self.clear_live()


def pass_percent(start: list[float], now: list[float], length_mm: float) -> float:
    """How far along a pass the TCP is: its distance from where the pass began over the pass's chord
    (mm; poses in m). The arm's frame is the cell's business, distances are the same in any frame."""
    if length_mm <= 0:
        return 100.0
    d = math.dist(start[:3], now[:3]) * 1000.0
    return max(0.0, min(100.0, 100.0 * d / length_mm))


class PassWatch:
    """The live status of a job's passes and captures, from the arm's and the Vicon's streams."""

    def __init__(self, bus: Any, show: Callable[[str, bool], None], clock: Callable[[], float] = time.monotonic) -> None:
        self.show = show
        self.clock = clock
        self._lock = threading.Lock()
        self._what = ""  # "" (idle) | "pass" | "capture"
        self._label = ""
        self._length_mm = 0.0
        self._start: list[float] | None = None
        self._pct = 0.0
        self._force = 0.0
        self._peak = 0.0
        self._next_decode = 0.0
        self._milestone = 0
        self._frames = 0
        self._frames_wanted = 0
        self._t_start = 0.0
        self._ticker: threading.Thread | None = None
        self._stop_tick = threading.Event()
        bus.subscribe_raw(topics.ARM_STATE.key(bus.cell_id), self._on_arm)
        bus.subscribe_raw(topics.VICON_FRAME.key(bus.cell_id), self._on_frame)

    # --- what the runtime says it is doing ------------------------------------------------

    def begin_pass(self, cycle: int, direction: str, tp: m.Toolpath, limit_n: float) -> None:
        y, z = tp.y_mm, tp.z_mm
        with self._lock:
            self._what, self._label = "pass", f"cycle {cycle} {direction} pass"
            self._length_mm = math.hypot(y[-1] - y[0], z[-1] - z[0])
            self._start, self._pct, self._force, self._peak = None, 0.0, 0.0, 0.0
            self._milestone, self._next_decode = 0, 0.0
            self._limit = limit_n
            self._t_start = self.clock()

    def begin_capture(self, cycle: int, frames: int) -> None:
        with self._lock:
            self._what, self._label = "capture", f"cycle {cycle} capture"
            self._frames, self._frames_wanted = 0, frames
            self._t_start = self.clock()
        self._stop_tick.clear()
        self._ticker = threading.Thread(target=self._tick, name="capture-status", daemon=True)
        self._ticker.start()

    def end(self) -> None:
        """The pass or capture finished: its last milestone, then no status."""
        with self._lock:
            what, self._what = self._what, ""
            label, elapsed = self._label, self.clock() - self._t_start
            seen = self._start is not None
        self._stop_tick.set()
        if what == "pass" and seen and elapsed >= MIN_SHOWN_S:
            self.show(f"{label}: 100 %, peak force {self._peak:.0f} N, {elapsed:.1f} s", self._milestone < 100)
        elif what == "capture":
            self.show(f"{label}: {self._frames_wanted} frames averaged, {elapsed:.1f} s", False)

    # --- the streams ------------------------------------------------------------------------

    def _on_arm(self, r: Any) -> None:
        now = self.clock()
        if self._what != "pass" or now < self._next_decode:
            return  # between passes, and between two status updates, nothing is decoded
        self._next_decode = now + LIVE_PERIOD_S
        try:
            st = m.decode(r.payload, m.RobotState, where=r.key)
        except Exception:
            return  # the runtime's own subscribers report malformed states; the status just skips one
        force = math.hypot(*st.tcp_force[:3])
        with self._lock:
            if self._what != "pass":
                return
            if self._start is None:
                self._start = list(st.tcp_pose)
            self._pct = max(self._pct, pass_percent(self._start, st.tcp_pose, self._length_mm))
            self._force, self._peak = force, max(self._peak, force)
            reached = [p for p in MILESTONES if p <= self._pct and p > self._milestone]
            if reached:
                self._milestone = reached[-1]
            text = (f"{self._label}: {self._pct:3.0f} %, force {force:4.0f} N (peak {self._peak:.0f} N, "
                    f"limit {self._limit:.0f} N)")
        self.show(text, bool(reached))

    def _on_frame(self, r: Any) -> None:
        if self._what == "capture":
            self._frames += 1

    def _tick(self) -> None:
        while not self._stop_tick.wait(0.2):
            with self._lock:
                if self._what != "capture":
                    return
                text = (f"{self._label}: {self.clock() - self._t_start:.1f} s, {self._frames} Vicon frames seen "
                        f"(averaging {self._frames_wanted})")
            self.show(text, False)


def operator_line(ev: m.OperatorEvent) -> str:
    """An operator event as the progress output and the audit say it."""
    by = " by " + ev.who if ev.who else ""
    via = f" via {ev.via}" if ev.via else ""
    why = f": {ev.reason}" if ev.reason else ""
    if ev.action == "confirm":
        asked = f' (the question: "{ev.question}")' if ev.question else ""
        return f"operator: confirm -> {ev.outcome}{by}{via}{why}{asked}"
    return f"operator: {ev.action} -> {ev.outcome}{by}{via} (cycle {ev.cycle}, {ev.state or '?'}){why}"

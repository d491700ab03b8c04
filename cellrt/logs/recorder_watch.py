"""No motion without a working log: what the runtime checks of the recorder before every motion.

The recorder's liveliness token says it is there; its RecorderStats say it is *writing*: after each of
the runtime's state transitions it flushes the file and publishes `written_through_ns`, the stamp of
the newest transition in the log. Before a motion the runtime requires that the log holds its record
up to the previous state (normally long since true, so no wait on the hot path) and that the writer
has not failed. A recorder that hangs, whose disk is full or whose writer died keeps no job moving
for longer than `DEADLINE_S`; a writer failure it reports itself (a Fault) stops the job at once.
"""

from __future__ import annotations

import threading

from cellrt import messages as m
from cellrt import topics
from cellrt.bus.session import Bus
from cellrt.errors import JobFault

DEADLINE_S = 2.0  # the recorder flushes and answers within ms; seconds behind is a recorder that is not writing


class RecorderWatch:
    def __init__(self, bus: Bus) -> None:
        self._cond = threading.Condition()
        self.stats: m.RecorderStats | None = None
        bus.subscribe(topics.RECORDER_STATS, m.RecorderStats, self._on_stats)

    def _on_stats(self, msg: m.RecorderStats, key: str) -> None:
        with self._cond:
            if self.stats is None or msg.stamp_ns >= self.stats.stamp_ns:
                self.stats = msg
            self._cond.notify_all()

    def require(self, through_ns: int, before: str, deadline_s: float = DEADLINE_S) -> None:
        """Return once the log holds the runtime's record up to `through_ns`; JobFault if the recorder
        says it is not writing, or has not got that far within `deadline_s`."""
        def ok() -> bool:
            st = self.stats
            return st is not None and (not st.writing or st.written_through_ns >= through_ns)

        with self._cond:
            self._cond.wait_for(ok, timeout=deadline_s)
            st = self.stats
        if st is not None and not st.writing:
            raise JobFault(f"the recorder is not writing ({st.detail or 'its writer failed'}): no {before}")
        if st is None or st.written_through_ns < through_ns:
            behind = "no stats from it" if st is None else \
                f"its log ends {(through_ns - st.written_through_ns) / 1e6:.0f} ms of the job earlier"
            raise JobFault(f"the recorder has not written the job's record within {deadline_s:.1f} s ({behind}): "
                           f"no {before}")

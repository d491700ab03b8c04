"""Soak, small: consecutive jobs in one process without leaks; command round trips under CPU load.

`cellrt bench --only soak` runs the full size (20 jobs); this runs 1 warm-up + 5 jobs and the
1000 round trips (about 20 s).
"""

from __future__ import annotations

import pytest

from cellrt.benchmarks.soak import round_trips, soak_jobs


@pytest.mark.timeout(240)
def test_consecutive_jobs_leak_nothing(tmp_path):
    res = soak_jobs(5, tmp_path)
    # Every job runs to its end: 0 (tolerance met) or 3 (ran out or stopped without gain), never a fault.
    assert all(c in (0, 3) for c in res.codes), res.codes
    # One leaked file, thread or session per job would show as +5 here.
    assert res.figures["fd_growth"] <= 1, (res.before, res.after)
    assert res.figures["thread_growth"] <= 1, (res.before, res.after)
    assert res.figures["rss_growth_bytes"] < 20 * 2**20, (res.before, res.after)
    assert max(u.fds for u in res.per_job) - min(u.fds for u in res.per_job) <= 1, res.per_job
    assert res.temp_left == [], f"the jobs left temporary files behind: {res.temp_left}"
    logs = sorted(tmp_path.glob("soak-*.mcap"))
    assert len(logs) == 6  # the warm-up and the 5 jobs, each a closed log


@pytest.mark.timeout(120)
def test_round_trips_under_load_lose_nothing():
    rt = round_trips(1000, load=2)
    assert rt.lost == 0, rt.errors[:5]
    assert len(rt.times_ms) == 1000
    assert rt.p99_ms < 250.0, rt.p99_ms  # far inside the 2 s deadline

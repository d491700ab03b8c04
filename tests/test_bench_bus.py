"""The bus benchmark's floor: a round trip between three processes that use eclipse-zenoh alone.

The floor is the baseline `cellrt_overhead_x` divides by, so it must measure a real round trip
(every ping answered by the echo through the router) and leave no process behind.
"""

import math

import psutil

from cellrt.benchmarks import bus


def _bench_children() -> set[int]:
    me = psutil.Process()
    return {p.pid for p in me.children(recursive=True) if "cellrt.benchmarks.bus" in " ".join(p.cmdline())}


def test_bare_zenoh_floor_answers_every_ping_and_stops_its_processes():
    lines: list[str] = []
    rtts = bus._bare_rtt(lines.append, 30)
    assert len(rtts) == 30
    assert all(math.isfinite(x) and 0 < x < 2e6 for x in rtts)  # answered, within the 2 s wait
    assert any("eclipse-zenoh alone" in line for line in lines)
    assert _bench_children() == set()


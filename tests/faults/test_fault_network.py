"""The bus split between two hosts: the cell (router, recorder, fake cell) in one network
namespace, the runtime in another, joined by a veth pair (netsplit.py).

- An impaired link (5 % packet loss each way, 20 ms each way): the job completes, or faults
  cleanly (exit 1 with its cause; the recorder's log whole); never a crash. Measured: TCP
  retransmissions stall a command up to ~0.9 s at 5 % loss, close to the 1 s lease: a lossier
  link would see spurious "vanished" faults (a multi-host cell should raise lease_ms).
- The link cut mid-pass (veth down): the runtime sees the cell vanish within its lease (~1 s;
  budget 4 s), faults, exits 1. Nothing of the cell can be commanded from the runtime's side,
  and the runtime's fault and end cannot reach the recorder: the recorder's log (on the cell's
  side) holds the job up to the cut, with the CycleRecords of the finished cycles.

Needs root (network namespaces), iproute2 and nftables (scripts/setup-system.sh): without them
these tests fail and say so (CI runs as root). Both namespaces are always deleted.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

import netsplit
import procs
import pytest

from cellrt.benchmarks.fault_harness import MAX_CYCLES, fault_plan, read_log

CELL_EP = f"tcp/{netsplit.CELL_ADDR}:7447"
SPEED = "20"
CUT_BUDGET_S = 4.0


_pairs = itertools.count()


@pytest.fixture
def net():
    why = netsplit.need_root_and_tools()
    if why:
        pytest.fail(why)
    pair = netsplit.NetPair(f"{os.getpid()}{next(_pairs)}")  # unique among live processes (<= 15 chars)
    pair.up()
    try:
        yield pair
    finally:
        procs.stop_all()  # nothing may be left inside the namespaces
        pair.down()


def wait_line(p, needle: str, timeout: float, seen: list[str]) -> str:
    """Read p's stdout or stderr (both pipes) until a line containing `needle`."""
    sel = selectors.DefaultSelector()
    for f in (p.stdout, p.stderr):
        os.set_blocking(f.fileno(), False)
        sel.register(f, selectors.EVENT_READ)
    buf = {p.stdout: b"", p.stderr: b""}
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            for key, _ in sel.select(timeout=0.1):
                chunk = key.fileobj.read()
                if chunk:
                    buf[key.fileobj] += chunk
                    *lines, buf[key.fileobj] = buf[key.fileobj].split(b"\n")
                    for line in lines:
                        text = line.decode(errors="replace")
                        seen.append(text)
                        if needle in text:
                            return text
            if p.poll() is not None and not sel.select(timeout=0):
                break
    finally:
        sel.close()
        for f in (p.stdout, p.stderr):
            os.set_blocking(f.fileno(), True)
    raise AssertionError(f"never saw {needle!r}: {seen[-20:]}")


def start_cell(net: netsplit.NetPair, plan: Path, log: Path):
    seen: list[str] = []
    cell = procs.spawn(net.exec_args(net.cell, sys.executable, "-m", "cellrt.cli", "fake-cell", "up", "--bus", CELL_EP,
                                     "--plan", str(plan), "--speed", SPEED))
    wait_line(cell, "fake cell cell1 up", 30, seen)
    rec = procs.spawn(net.exec_args(net.cell, sys.executable, "-m", "cellrt.cli", "record", "--bus", CELL_EP,
                                    "--cell-id", "cell1", "--out", str(log)))
    wait_line(rec, "recording cell cell1", 20, seen)
    return cell, rec


def credentials(node: str) -> str:
    """`node`'s bus config of the fake cell on CELL_EP (its launcher made it: docs/security.md)."""
    from cellrt.bus import authority

    found = authority.find_config(node, "cell1", CELL_EP)
    assert found is not None, "the fake cell's credentials are not in the runtime directory"
    return str(found)


def start_runtime(net: netsplit.NetPair, plan: Path, ep: str, result: Path):
    return procs.spawn(net.exec_args(net.ctl, sys.executable, str(Path(netsplit.__file__)), "runtime", str(plan),
                                     "--bus", ep, "--bus-config", credentials("runtime"), "--result", str(result)))


def stop_cell(cell, rec) -> None:
    """SIGTERM the fake cell, then the recorder (which closes the log); both must exit 0."""
    ends = {}
    for name, p in (("fake-cell", cell), ("recorder", rec)):
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            procs.kill(p)
        text = (p.stdout.read() + p.stderr.read()).decode(errors="replace")
        ends[name] = (p.returncode, text[-1500:])
        procs.stop(p)
    assert all(code == 0 for code, _ in ends.values()), ends


@pytest.mark.timeout(120)
def test_job_over_a_lossy_slow_link(net, tmp_path):
    delay_ms = 20.0
    plan = fault_plan(tmp_path, replace={MAX_CYCLES: "max_cycles = 2"})
    log, result = tmp_path / "job.mcap", tmp_path / "result.json"
    netem = net.impair(loss_pct=5.0, delay_ms=delay_ms)
    cell, rec = start_cell(net, plan, log)
    ep = CELL_EP
    if not netem:  # this kernel has no netem: a relay in the runtime's namespace holds each chunk 20 ms
        relay = procs.spawn(net.exec_args(net.ctl, sys.executable, str(Path(netsplit.__file__)), "relay", "7447",
                                          netsplit.CELL_ADDR, "7447", str(delay_ms)))
        assert relay.stdout.readline().strip() == b"ready"
        ep = "tcp/127.0.0.1:7447"
    rt = start_runtime(net, plan, ep, result)
    code = rt.wait(timeout=90)
    err = rt.stderr.read().decode(errors="replace")
    stop_cell(cell, rec)
    assert code in (0, 1), err
    assert "Traceback" not in err, err
    out = json.loads(result.read_text())
    by, st = read_log(log)
    info = (code, out, err[-3000:])
    assert st is not None and st.complete, st
    records = [c["cycle"] for c in by["CycleRecord"]]
    assert records == list(range(len(records))), records
    end = by.get("JobEnd", [])
    if code == 0:
        assert out["outcome"] == "done", info
        assert [e["outcome"] for e in end] == ["done"], info
        assert records == [0, 1, 2]
    else:
        # A clean fault: the cause named, exit 1. A retransmission stall past the 1 s lease makes the
        # runtime's own link lapse, and then its fault and end may never reach the recorder.
        assert out["outcome"] == "faulted" and out["fault"], info
        assert all(e["outcome"] == "faulted" for e in end), info
    # The link really was impaired: packets were dropped, and every command waited out the delay
    # (a Reply is stamped by the driver, across the link from the runtime's Command: one way).
    assert net.dropped() > 0
    sent = {c["seq"]: c["stamp_ns"] for c in by["Command"]}
    one_way = [(r["stamp_ns"] - sent[r["seq"]]) / 1e6 for r in by["Reply"] if r["seq"] in sent]
    assert one_way and min(one_way) >= 0.9 * delay_ms, sorted(one_way)[:5]
    print(f"lossy link: exit {code} {out['fault']!r}, {net.dropped()} packets dropped, command to reply "
          f"{min(one_way):.0f}-{max(one_way):.0f} ms, netem {netem}")


@pytest.mark.timeout(120)
def test_link_cut_mid_pass(net, tmp_path):
    plan = fault_plan(tmp_path)
    log, result = tmp_path / "job.mcap", tmp_path / "result.json"
    cell, rec = start_cell(net, plan, log)
    # A probe on the cell's side of the link says when the first pass starts (--speed 20: 0.6 s).
    watch = procs.spawn(net.exec_args(net.cell, sys.executable, str(Path(netsplit.__file__)), "watch", CELL_EP,
                                      "stream", "1", credentials("viewer")))
    seen: list[str] = []
    wait_line(watch, "watching", 20, seen)
    rt = start_runtime(net, plan, CELL_EP, result)
    wait_line(watch, "entered", 40, seen)
    time.sleep(0.1)
    cut_ns = time.time_ns()
    net.cut()
    code = rt.wait(timeout=30)
    exited_s = (time.time_ns() - cut_ns) / 1e9
    err = rt.stderr.read().decode(errors="replace")
    stop_cell(cell, rec)
    assert code == 1, err
    assert "Traceback" not in err, err
    out = json.loads(result.read_text())
    assert out["outcome"] == "faulted", out
    assert re.search(r"(arm|vicon|gripper|recorder)", out["fault"]), out
    assert out["lost"], out
    detect_s = (min(t for _, t in out["lost"]) - cut_ns) / 1e9
    assert 0 <= detect_s <= CUT_BUDGET_S, (detect_s, out)
    assert exited_s <= CUT_BUDGET_S + 5.0, exited_s
    assert {n for n, _ in out["lost"]} >= {"arm", "vicon", "gripper", "recorder"}, out["lost"]
    # The cell's side: the log is whole up to the cut; the runtime's fault never crossed.
    by, st = read_log(log)
    assert st is not None and st.complete
    assert [c["cycle"] for c in by["CycleRecord"]] == [0]
    assert "JobEnd" not in by
    assert by["StateTransition"][-1]["dest"] in ("stream", "return"), by["StateTransition"][-1]
    print(f"link cut: runtime saw the cell vanish after {detect_s * 1e3:.0f} ms, exited after {exited_s:.1f} s; "
          f"fault: {out['fault']}")

"""The recorder as a separate process: everything in, everything out, and crash safety."""

import json
import signal
import subprocess
import sys
import time
from collections import Counter

import procs
import pytest
from samples import all_samples

from cellrt import messages as m
from cellrt.errors import BadInput
from cellrt.logs.logread import LogState, iter_log
from cellrt.logs.recorder import McapSink

CELL = "cell1"


def start_recorder(ep: str, out, flush: str = "0.5") -> subprocess.Popen:
    p = procs.cellrt("record", "--bus", ep, "--cell-id", CELL, "--out", str(out), "--flush-period", flush)
    deadline = time.monotonic() + 15
    from cellrt.bus.session import Bus, BusConfig

    with Bus(BusConfig.client(ep), CELL, "probe") as bus:
        missing = bus.wait_for({"recorder"}, max(0.1, deadline - time.monotonic()))
    assert not missing, p.stderr.read().decode() if p.poll() is not None else "recorder never became alive"
    return p


def run_peer(*args: str, timeout: float = 60) -> None:
    r = subprocess.run([sys.executable, "tests/peer.py", *args], cwd=procs.ROOT, capture_output=True, timeout=timeout)
    assert r.returncode == 0, r.stderr.decode()


def read(path):
    st = LogState(path=path)
    msgs = list(iter_log(path, st))
    return msgs, st


def test_every_type_in_and_out(router, tmp_path):
    out = tmp_path / "job.mcap"
    rec = start_recorder(router, out)
    n = 50
    run_peer("publish", router, str(n), "0")
    time.sleep(0.3)
    assert procs.stop(rec) == 0
    assert out.exists() and not (tmp_path / "job.mcap.part").exists()
    msgs, st = read(out)
    assert st.complete and not st.truncated
    samples = all_samples()
    by_type = Counter(x.type_name for x in msgs if x.topic.startswith(f"cell/{CELL}/test/"))
    assert by_type == {name: n for name in samples}
    for x in msgs:
        assert x.schema_encoding == "jsonschema"
    # Same bytes out as in, and they decode back to the same message.
    first = {}
    for x in msgs:
        if x.topic.startswith(f"cell/{CELL}/test/"):  # not the recorder's own stats
            first.setdefault(x.type_name, x)
    for name, msg in samples.items():
        back = m.decode(first[name].data, type(msg))
        assert back == msg
    # Sequence numbers per channel without gaps.
    seqs: dict[str, list[int]] = {}
    for x in msgs:
        seqs.setdefault(x.topic, []).append(x.sequence)
    for topic, s in seqs.items():
        assert s == list(range(len(s))), topic
    names = [name for name, _ in st.metadata]
    assert "recorder" in names and "recorder_end" in names and "job" in names
    assert any(a[0] == "plan.toml" for a in st.attachments)
    end = dict(st.metadata)["recorder_end"]
    assert end["dropped"] == "0"


def test_zero_loss_at_500hz(router, tmp_path):
    out = tmp_path / "stream.mcap"
    rec = start_recorder(router, out)
    run_peer("stream", router, "500", "2")
    time.sleep(0.3)
    procs.stop(rec)
    msgs, _ = read(out)
    seqs = [json.loads(x.data)["seq"] for x in msgs if x.type_name == "Heartbeat"]
    assert seqs == list(range(1000))


def test_sigkill_loses_at_most_one_second(router, tmp_path):
    out = tmp_path / "killed.mcap"
    rec = start_recorder(router, out, flush="0.5")
    streamer = procs.spawn([sys.executable, "tests/peer.py", "stream", router, "200", "30"])
    time.sleep(3.0)
    t_kill = time.time_ns()
    procs.kill(rec)
    procs.stop(streamer)
    part = tmp_path / "killed.mcap.part"
    assert part.exists() and not out.exists()
    msgs, st = read(part)
    assert st.truncated and not st.complete
    beats = [x for x in msgs if x.type_name == "Heartbeat"]
    assert len(beats) > 200, "nothing of the first seconds survived"
    seqs = [json.loads(x.data)["seq"] for x in beats]
    assert seqs == list(range(len(seqs))), "a gap inside the readable part"
    lost_s = (t_kill - beats[-1].log_time_ns) / 1e9
    assert 0 <= lost_s <= 1.0, lost_s


def test_sigterm_closes_and_renames(router, tmp_path):
    out = tmp_path / "term.mcap"
    rec = start_recorder(router, out)
    rec.send_signal(signal.SIGTERM)
    assert rec.wait(timeout=10) == 0
    assert out.exists() and not (tmp_path / "term.mcap.part").exists()
    _, st = read(out)
    assert st.complete


@pytest.mark.parametrize("cut", [0.3, 0.6, 0.9])
def test_truncated_file_reads_up_to_last_chunk(tmp_path, cut):
    path = tmp_path / "full.mcap"
    sink = McapSink(path, chunk_size=4096)
    hb = [m.Heartbeat(node="x", seq=i) for i in range(3000)]
    for i, h in enumerate(hb):
        sink.write("cell/c/x/heartbeat", "Heartbeat", m.encode(h), 1_000_000 + i)
    sink.close()
    data = path.read_bytes()
    cutf = tmp_path / "cut.mcap"
    cutf.write_bytes(data[: int(len(data) * cut)])
    msgs, st = read(cutf)
    assert st.truncated
    seqs = [json.loads(x.data)["seq"] for x in msgs]
    assert seqs == list(range(len(seqs)))
    assert 0 < len(seqs) < 3000


def test_not_an_mcap_is_bad_input(tmp_path):
    f = tmp_path / "x.mcap"
    f.write_text("hello")
    with pytest.raises(BadInput, match="not an MCAP file"):
        read(f)


@pytest.mark.timeout(120)
def test_a_100_mb_message_is_refused_at_the_edge_and_the_recorder_stays_small(router, tmp_path):
    import psutil
    import zenoh

    from cellrt.bus.session import Bus, BusConfig

    out = tmp_path / "big.mcap"
    rec = start_recorder(router, out)
    proc = psutil.Process(rec.pid)
    rss0 = proc.memory_info().rss
    peak = rss0
    big = b"x" * (100 * 1024 * 1024)
    with Bus(BusConfig.client(router), CELL, "bigpeer") as bus:
        time.sleep(0.3)
        for _ in range(5):
            bus.session.put(f"cell/{CELL}/test/huge", big, attachment=b"Heartbeat",
                            congestion_control=zenoh.CongestionControl.BLOCK)
            peak = max(peak, proc.memory_info().rss)
        bus.publish(f"cell/{CELL}/test/after", m.Heartbeat(node="x", seq=1))  # small ones still get through
        stats: list[m.RecorderStats] = []
        bus.subscribe(f"cell/{CELL}/recorder/stats", m.RecorderStats, lambda msg, key: stats.append(msg))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (stats and stats[-1].oversize >= 5):
            peak = max(peak, proc.memory_info().rss)
            time.sleep(0.2)
    assert procs.stop(rec) == 0
    msgs, st = read(out)
    assert st.complete
    assert not [x for x in msgs if x.topic.endswith("/test/huge")]
    assert [x for x in msgs if x.topic.endswith("/test/after")]
    end = dict(st.metadata)["recorder_end"]
    assert end["oversize"] == "5", end
    # Five 100 MB samples, if queued, would take the recorder to gigabytes; refused, at most one is in
    # flight in zenoh's reassembly at a time.
    assert peak - rss0 < 400 * 1024 * 1024, (rss0, peak)


def _queue_only_recorder(**limits):
    """A Recorder with its queue alone: no file, no writer thread."""
    from types import SimpleNamespace

    import cellrt.logs.recorder as recorder_mod
    from cellrt.logs.recorder import Recorder

    class NoSink:
        def __init__(self, *a, **k):
            pass

    real = recorder_mod.McapSink
    recorder_mod.McapSink = NoSink
    try:
        return Recorder(SimpleNamespace(cell_id=CELL), "unused.mcap", **limits)
    finally:
        recorder_mod.McapSink = real


def test_the_queue_is_bounded_in_bytes_as_well_as_samples():
    from cellrt.bus.session import Received

    rec = _queue_only_recorder(queue_max=1000, queue_max_bytes=10_000)
    for i in range(20):
        rec._on_sample(Received(key=f"cell/{CELL}/test/x", type_name="Heartbeat", payload=b"y" * 1000, recv_ns=i))
    assert rec.queue_depth == 10 and rec.counts.dropped == 10 and rec.counts.received == 20


def test_the_queue_is_bounded_in_samples():
    from cellrt.bus.session import Received

    rec = _queue_only_recorder(queue_max=5)
    for i in range(8):
        rec._on_sample(Received(f"cell/{CELL}/test/x", "Heartbeat", b"{}", i))
    assert rec.queue_depth == 5 and rec.counts.dropped == 3 and rec.counts.received == 8


def test_the_writer_takes_a_backlog_in_batches_and_loses_nothing(tmp_path):
    """A backlog several batches long (queued before the writer runs): every sample in the log, in order,
    with its channel's sequence numbers, and the queue's byte count back to zero."""
    from cellrt.bus.session import Received
    from cellrt.logs.recorder import _BATCH, Recorder

    class StubBus:  # no bus: the samples go straight to the recorder's callback
        cell_id = CELL
        oversize = 0

        def publish(self, key, msg):
            pass

        def close(self):
            pass

    n = 3 * _BATCH + 7
    rec = Recorder(StubBus(), tmp_path / "x.mcap")
    rec._opened()
    keys = [f"cell/{CELL}/test/a", f"cell/{CELL}/test/b"]
    for i in range(n):
        rec._on_sample(Received(keys[i % 2], "Heartbeat", m.encode(m.Heartbeat(node="t", seq=i, stamp_ns=10 + i)), 1000 + i))
    assert rec.queue_depth == n
    rec._queue.append(None)  # the end, as stop() marks it
    rec._drain()
    assert rec._error is None and rec.queue_depth == 0 and rec._queued_bytes == 0
    assert rec.counts.written == n and rec.counts.dropped == 0
    path = rec._closing()
    msgs, st = read(path)
    beats = [x for x in msgs if x.type_name == "Heartbeat"]
    assert [json.loads(x.data)["seq"] for x in beats] == list(range(n))
    assert [x.log_time_ns for x in beats] == [1000 + i for i in range(n)]
    assert [x.publish_time_ns for x in beats] == [10 + i for i in range(n)]  # the publisher's stamp_ns
    for k in keys:
        assert [x.sequence for x in beats if x.topic == k] == list(range(len([x for x in beats if x.topic == k])))
    assert dict(st.metadata)["recorder_end"]["written"] == str(n)

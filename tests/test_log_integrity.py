"""A log proves what happened: damaged bytes are found (CRCs), a log that tells another story than
one job's runtime fails the audit, and `cellrt resume` refuses such a log.

The logs are real dry runs (tests/test_audit_support.py) damaged or edited here.
"""

from __future__ import annotations

import io
import random
import struct
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest
from mcap.opcode import Opcode
from test_audit_support import ROOT, dry_run_log, run_cli

from cellrt import messages as m
from cellrt import resume
from cellrt.errors import BadInput
from cellrt.logs import audit
from cellrt.logs.logread import LogState, _Guarded, _records, iter_log, read_attachment
from cellrt.logs.recorder import McapSink


@pytest.fixture(scope="module")
def log() -> Path:
    return dry_run_log()


def layout(path: Path) -> list[tuple[int, int, int]]:
    """(offset, opcode, body length) of every top-level record."""
    st = LogState(path=path)
    with open(path, "rb") as f:
        return [(off, op, len(body)) for off, op, body in _records(_Guarded(f, path.stat().st_size), st)]


def damaged(src: Path, dst: Path, edit) -> Path:
    data = bytearray(src.read_bytes())
    edit(data)
    dst.write_bytes(bytes(data))
    return dst


def _chunk_records_at(path: Path, offset: int):
    """The chunk at `offset` as a reader without CRC checks sees it: its header fields and its
    decompressed records, or the error that stops the read."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk

    data = path.read_bytes()
    (length,) = struct.unpack_from("<Q", data, offset + 1)
    try:
        chunk = Chunk.read(ReadDataStream(io.BytesIO(data[offset + 9: offset + 9 + length])))
        head = (chunk.message_start_time, chunk.message_end_time, chunk.uncompressed_size, chunk.uncompressed_crc)
        return head, [repr(r) for r in breakup_chunk(chunk, validate_crc=False)]
    except Exception as e:  # any failure to read is a change the reader sees
        return type(e).__name__


def test_every_single_bit_flip_in_the_data_section_is_found(log, tmp_path):
    recs = layout(log)
    data_end = next(off for off, op, _ in recs if op == Opcode.DATA_END)
    chunks = [(off, n) for off, op, n in recs if op == Opcode.CHUNK]
    rng = random.Random(13)
    # Half of the flips inside chunk payloads (where messages live), half anywhere before DataEnd.
    spots = [off + 9 + rng.randrange(n) for off, n in rng.choices(chunks, k=20)]
    spots += [rng.randrange(8, data_end) for _ in range(20)]
    for pos in spots:
        bad = damaged(log, tmp_path / "flip.mcap", lambda d, pos=pos: d.__setitem__(pos, d[pos] ^ (1 << rng.randrange(8))))
        s, _ = audit.audit(bad)
        assert not s["integrity_ok"] and not s["complete"] and not s["crc_ok"], (pos, s["problems"])
        assert audit.verdict(s).startswith("DAMAGED"), audit.verdict(s)
        inside = [off for off, n in chunks if off + 9 <= pos < off + 9 + n]
        if inside and _chunk_records_at(bad, inside[0]) != _chunk_records_at(log, inside[0]):
            # A flip that changed the chunk's records names the chunk by its offset and time range,
            # and none of it is used. (A flip the decoder never reads, such as an unused bit of the
            # zstd frame header, changes no record: the data section's CRC above is what finds it.)
            f = next(f for f in s["crc_failures"] if f["record"] == "Chunk")
            assert f["offset"] == inside[0] and f["start_ns"] <= f["end_ns"], f
    # Without the CRC checks a flip inside a message goes unnoticed: the checks are what finds it.
    off, n = chunks[len(chunks) // 2]
    clean = {(x.topic, x.sequence): x.data for x in iter_log(log)}
    changed = 0
    for _ in range(30):
        pos = off + 9 + rng.randrange(n)
        bad = damaged(log, tmp_path / "flip.mcap", lambda d, pos=pos: d.__setitem__(pos, d[pos] ^ 1))
        st = LogState(path=bad)
        try:
            got = {(x.topic, x.sequence): x.data for x in iter_log(bad, st, validate_crcs=False)}
        except Exception:
            continue
        changed += any(clean.get(k) not in (None, v) for k, v in got.items())
    assert changed > 0


def test_a_flip_in_a_chunk_header_names_that_chunk(log, tmp_path):
    """The chunk's CRC covers its records, not its header: a flipped start or end time or a flipped
    uncompressed size still names the chunk (its offset and its messages' time range)."""
    recs = layout(log)
    chunks = [(off, n) for off, op, n in recs if op == Opcode.CHUNK]
    off, _ = chunks[len(chunks) // 2]
    # Header fields after the record's opcode and length (9 bytes): start (8), end (8), size (8).
    for field, first in (("start", 9), ("end", 17), ("uncompressed size", 25)):
        for bit in (0, 13, 40):
            pos = off + first + bit // 8
            bad = damaged(log, tmp_path / "flip.mcap", lambda d, pos=pos, bit=bit: d.__setitem__(pos, d[pos] ^ (1 << bit % 8)))
            s, _ = audit.audit(bad)
            assert not s["integrity_ok"] and not s["complete"], (field, bit)
            fails = [f for f in s["crc_failures"] if f["record"] == "Chunk"]
            assert fails and fails[0]["offset"] == off and fails[0]["start_ns"] <= fails[0]["end_ns"], (field, bit, s["problems"])


def test_zeroed_chunks_and_a_zeroed_twin_are_found(log, tmp_path, capsys):
    recs = layout(log)
    chunk_off, chunk_len = max(((off, n) for off, op, n in recs if op == Opcode.CHUNK), key=lambda r: r[1])
    bad = damaged(log, tmp_path / "zero-chunk.mcap",
                  lambda d: d.__setitem__(slice(chunk_off + 40, chunk_off + 9 + chunk_len), bytes(chunk_len - 31)))
    code, out, _ = run_cli(["audit", bad], capsys)
    assert code == 1 and "DAMAGED" in out and f"chunk at byte {chunk_off}" in out, out

    twin_off, twin_len = max(((off, n) for off, op, n in recs if op == Opcode.ATTACHMENT), key=lambda r: r[1])
    assert read_attachment(log, "twin.npz") is not None
    bad = damaged(log, tmp_path / "zero-twin.mcap",
                  lambda d: d.__setitem__(slice(twin_off + 1000, twin_off + 1000 + 65536), bytes(65536)))
    s, _ = audit.audit(bad)
    assert not s["integrity_ok"]
    assert [f["name"] for f in s["crc_failures"] if f["record"] == "Attachment"] == ["twin.npz"]
    assert read_attachment(bad, "twin.npz") is None  # replay never loads a damaged twin
    assert "twin.npz" not in [a["name"] for a in s["attachments"]]

    # A zeroed region where record headers must be: the rest is unreadable, and it is not a cut-off.
    mid = next(off for off, op, _ in recs if op == Opcode.METADATA and off > chunk_off)
    bad = damaged(log, tmp_path / "zero-header.mcap", lambda d: d.__setitem__(slice(mid, mid + 4096), bytes(4096)))
    s, _ = audit.audit(bad)
    assert not s["integrity_ok"] and f"byte {mid}" in s["problems"][0], s["problems"]


def _copy_with(src: Path, dst: Path, extra: list[tuple[str, str, bytes]] | None = None, edit=None,
               metadata_edit=None) -> Path:
    """The log re-recorded with McapSink: messages through `edit` (None drops one), then `extra`
    messages appended (key, type name, payload), metadata through `metadata_edit`."""
    st = LogState(path=src)
    msgs = list(iter_log(src, st))
    dst.unlink(missing_ok=True)  # the sink never writes over a log: each case replaces the last one's
    sink = McapSink(dst)
    for x in msgs:
        data = edit(x) if edit else x.data
        if data is not None:
            sink.write(x.topic, x.type_name, data, x.log_time_ns, x.publish_time_ns)
    t = msgs[-1].log_time_ns
    for i, (key, type_name, payload) in enumerate(extra or []):
        sink.write(key, type_name, payload, t + 1000 * (i + 1))
    for name, data in st.metadata:
        data = metadata_edit(name, dict(data)) if metadata_edit else data
        sink.add_metadata(name, data)
    sink.close()
    return dst


def _job(log: Path) -> m.JobMetadata:
    return next(m.decode(x.data, m.JobMetadata) for x in iter_log(log) if x.type_name == "JobMetadata")


def test_a_log_that_tells_another_story_than_one_jobs_runtime_fails(log, tmp_path):
    job = _job(log)
    key = f"cell/{job.cell_id}/runtime"
    s, _ = audit.audit(_copy_with(log, tmp_path / "same.mcap"))
    assert s["integrity_ok"], s["problems"]  # the re-recorded log itself is fine

    cases = {
        "a second JobEnd": ([(f"{key}/job_end", "JobEnd", m.encode(m.JobEnd(job_id=job.job_id, outcome="aborted",
                                                                           cycles=6)))], "2 JobEnd records"),
        "a second JobMetadata": ([(f"{key}/job", "JobMetadata", m.encode(job))], "2 JobMetadata records"),
        "a runtime message of another job": (
            [(f"{key}/transition", "StateTransition", m.encode(m.StateTransition(
                job_id="forged", cycle=6, source="done", dest="done", trigger="x")))], "another job"),
    }
    for name, (extra, expect) in cases.items():
        s, _ = audit.audit(_copy_with(log, tmp_path / "x.mcap", extra=extra))
        assert not s["integrity_ok"] and any(expect in p for p in s["problems"]), (name, s["problems"])

    def end_edit(**changes):
        def edit(x):
            if x.type_name != "JobEnd":
                return x.data
            d = msgspec.json.decode(x.data)
            d.update(changes)
            return msgspec.json.encode(d)
        return edit

    ran = next(m.decode(x.data, m.JobEnd) for x in iter_log(log) if x.type_name == "JobEnd").cycles
    wrong = ran - 1  # a count the cycle records do not support, whatever the job's length
    for changes, expect in (({"cycles": wrong}, f"counts {wrong} cycles"), ({"outcome": "aborted"}, "machine ended in 'done'"),
                            ({"final_max_error_mm": 0.01}, "final error")):
        s, _ = audit.audit(_copy_with(log, tmp_path / "x.mcap", edit=end_edit(**changes)))
        assert any(expect in p for p in s["problems"]), (changes, s["problems"])

    # An operator's abort before the end, yet a JobEnd that says done.
    abort = m.Operator(action="abort", job_id=job.job_id, stamp_ns=1)
    first_plan = next(x for x in iter_log(log) if x.type_name == "PlanResult")
    sink_path = tmp_path / "abort.mcap"
    st = LogState(path=log)
    sink = McapSink(sink_path)
    for x in iter_log(log, st):
        sink.write(x.topic, x.type_name, x.data, x.log_time_ns, x.publish_time_ns)
        if (x.topic, x.sequence) == (first_plan.topic, first_plan.sequence):
            sink.write(f"cell/{job.cell_id}/operator/request", "Operator", m.encode(abort), x.log_time_ns + 1)
    for name, data in st.metadata:
        sink.add_metadata(name, data)
    sink.close()
    s, _ = audit.audit(sink_path)
    assert any("asked to abort" in p for p in s["problems"]), s["problems"]

    # The recorder's own counts must add up.
    def counts(name, data):
        if name == "recorder_end":
            data["received"] = str(int(data["written"]) + 5)
        return data

    s, _ = audit.audit(_copy_with(log, tmp_path / "x.mcap", metadata_edit=counts))
    assert any("do not add up" in p for p in s["problems"]), s["problems"]


def test_resume_refuses_a_log_that_fails_the_checks(log, tmp_path):
    # A finished job whose last chunk (with its JobEnd) is damaged: without the CRC checks it
    # would look interrupted, and resume would move the arm again.
    import io

    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    end_ns = next(x.log_time_ns for x in iter_log(log) if x.type_name == "JobEnd")
    data = log.read_bytes()
    chunks = [(off, n) for off, op, n in layout(log) if op == Opcode.CHUNK]

    def holds_end(off: int, n: int) -> bool:
        c = Chunk.read(ReadDataStream(io.BytesIO(data[off + 9:off + 9 + n])))
        return c.message_start_time <= end_ns <= c.message_end_time

    off, n = next((off, n) for off, n in chunks if holds_end(off, n))
    pos = off + 9 + n - 8  # inside the chunk's compressed records
    bad = damaged(log, tmp_path / "finished-but-damaged.mcap", lambda d: d.__setitem__(pos, d[pos] ^ 0x10))
    with pytest.raises(BadInput, match="fails its integrity checks"):
        resume.read(bad)
    point = resume.read(bad, accept_integrity_problems=True)  # told otherwise: the caller's decision
    assert point.job.job_id == _job(log).job_id
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", "resume", str(bad), "--log", str(tmp_path / "r.mcap")],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "fails its integrity checks" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "r.mcap").exists()

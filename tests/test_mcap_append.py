"""The recorder's message appender writes exactly what mcap's Writer.add_message writes."""

import io
import random

import mcap
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from cellrt.logs.mcap_append import CHECKED_VERSION, MessageAppender


def _write(fast: bool, seed: int, chunk_size: int) -> bytes:
    rnd = random.Random(seed)
    out = io.BytesIO()
    w = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_data_crcs=True)
    w.start(profile="", library="test")
    appender = MessageAppender(w)
    assert appender.fast  # the comparison is worth nothing if the appender fell back to add_message
    add = appender.add if fast else w.add_message
    sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
    channels = [w.register_channel(topic="a", message_encoding="json", schema_id=sid)]
    seq = {}
    t = 1_000_000
    for i in range(3000):
        if i in (7, 900, 2200):  # a channel registered mid-chunk goes into the chunk's records too
            channels.append(w.register_channel(topic=f"t{i}", message_encoding="json", schema_id=sid))
        cid = rnd.choice(channels)
        t += rnd.randint(-500, 2000)  # log times out of order now and then
        if i % 700 == 2:
            t -= 5000  # below the file's and the open chunk's first message: their start times move
        data = bytes(rnd.getrandbits(8) for _ in range(rnd.choice((0, 1, 30, 200, 5000))))
        add(cid, t, data, t - rnd.randint(0, 100), seq.get(cid, 0))
        seq[cid] = seq.get(cid, 0) + 1
        if i % 700 == 0:
            w.flush()  # the recorder's periodic chunk close
        if i == 1500:
            w.add_metadata("m", {"k": "v"})
            w.add_attachment(create_time=t, log_time=t, name="a.txt", media_type="text/plain", data=b"x" * 100)
    w.finish()
    return out.getvalue()


def test_the_installed_mcap_is_the_version_the_appender_was_checked_against():
    # An mcap upgrade must be checked again (the appender follows that version's internals): this
    # fails until CHECKED_VERSION names the new version and the comparisons below pass with it.
    assert mcap.__version__ == CHECKED_VERSION
    w = Writer(io.BytesIO())
    w.start()
    assert MessageAppender(w).fast


def test_the_appender_writes_the_bytes_add_message_writes():
    for seed, chunk_size in ((1, 64 * 1024), (2, 1024), (3, 1)):
        fast, reference = _write(True, seed, chunk_size), _write(False, seed, chunk_size)
        assert len(reference) > 10_000
        assert fast == reference, (seed, chunk_size)
    # and what it wrote reads back, indexes and summary included
    reader = make_reader(io.BytesIO(fast))
    assert reader.get_summary().statistics.message_count == 3000
    assert sum(1 for _ in reader.iter_messages()) == 3000


def test_a_writer_without_chunks_goes_through_add_message():
    out = io.BytesIO()
    w = Writer(out, use_chunking=False)
    w.start()
    appender = MessageAppender(w)
    assert not appender.fast
    sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
    cid = w.register_channel(topic="a", message_encoding="json", schema_id=sid)
    appender.add(cid, 5, b"{}", 4, 0)
    w.finish()
    (_, _, msg), = make_reader(io.BytesIO(out.getvalue())).iter_messages()
    assert (msg.log_time, msg.publish_time, msg.data) == (5, 4, b"{}")

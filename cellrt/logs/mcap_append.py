"""Messages into an mcap Writer's open chunk at a fraction of `Writer.add_message`'s cost.

`Writer.add_message` (mcap 1.6.0, pure Python) builds a Message record object and packs each field
through a chain of small method calls: about 9 us per message, the largest single cost of the
recorder's writer thread. `MessageAppender.add` appends exactly the bytes and index entries that
add_message would (the record, the chunk's message index, the chunk's and the file's time range and
counts) through the writer's own chunk builder and statistics, then lets the writer close the chunk
when it is full, as add_message does.

That reaches into the writer's internals, so it is used only with the mcap version it was checked
against (CHECKED_VERSION, the one pyproject.toml pins); any other version, or a writer without
chunks, goes through add_message. tests/test_mcap_append.py writes the same messages both ways and
requires byte-identical files, and fails when the installed mcap is not the checked one.
"""

from __future__ import annotations

import struct
from typing import Any

import mcap
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

CHECKED_VERSION = "1.6.0"

# A Message record: opcode, record length, channel id, sequence, log time, publish time, then the data.
_HEAD = struct.Struct("<BQHIQQ")
_OPCODE = int(Opcode.MESSAGE)
_FIELDS = 2 + 4 + 8 + 8


class MessageAppender:
    def __init__(self, writer: Writer) -> None:
        self._writer = writer
        chunk = getattr(writer, "_Writer__chunk_builder", None)
        self.fast = getattr(mcap, "__version__", "") == CHECKED_VERSION and chunk is not None
        if self.fast:
            self._stats: Any = writer._Writer__statistics  # type: ignore[attr-defined]
            self._chunk: Any = chunk
            self._chunk_size: int = writer._Writer__chunk_size  # type: ignore[attr-defined]
            self._close_if_full = writer._Writer__maybe_finalize_chunk  # type: ignore[attr-defined]

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        if not self.fast:
            self._writer.add_message(channel_id, log_time, data, publish_time, sequence)
            return
        st = self._stats  # the file's statistics, as add_message keeps them
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        cb = self._chunk  # the open chunk, as ChunkBuilder.add_message keeps it
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        index = cb.message_indices.get(channel_id)
        if index is None:
            index = cb.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        buf = cb.record_writer._buffer  # looked up each time: closing a chunk gives the builder a new one
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_HEAD.pack(_OPCODE, _FIELDS + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        if buf.tell() > self._chunk_size:
            self._close_if_full()

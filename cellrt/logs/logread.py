"""Read a cellrt MCAP log in one streaming pass, whole or cut off.

A log cut off by a crash (a `.mcap.part`, or a file whose end was lost) has no
summary section; a seeking reader gives up on it. We stream the records in file
order instead: every closed chunk is read, and the first incomplete record marks
the log as truncated. Memory stays bounded whatever the file's size.

Integrity: every chunk's CRC (of its uncompressed records), every attachment's
CRC and, when the file was closed, the data section's CRC (which also covers the
metadata records, which have no CRC of their own) are checked. A chunk or an
attachment that fails is reported with its file offset (and the chunk's time
range) and none of its records are used: a damaged chunk never counts as whole,
nor does the message it would have carried. A chunk's CRC covers its records only,
not its own header; so the header is checked against what it describes (the
uncompressed size, the first and last message times), and a header that
disagrees makes the chunk damaged too, named like a CRC failure.

Nothing read from a log is executed: payloads are JSON decoded into typed
messages (cellrt.messages) or left as bytes.

What is not a log is refused in bounded time: only regular files are opened
(a FIFO named *.mcap would block a reader forever; it is opened non-blocking and
refused), a symlink loop is one line, and the streaming pass never trusts a
length: no record may claim more than the file still holds, and a long run of
zero bytes (a sparse file, or a region the recorder never wrote) ends the
readable part instead of being walked through nine bytes at a time.
"""

from __future__ import annotations

import errno
import io
import os
import stat
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, get_chunk_data_stream

from cellrt.errors import BadInput

MCAP_MAGIC = b"\x89MCAP0\r\n"
# A record longer than this is a damaged length field, not a record (the recorder's chunks are
# ~64 KiB, a twin attachment < 5 MB).
MAX_RECORD_BYTES = 1 << 30


@dataclass(frozen=True)
class LogMessage:
    topic: str
    type_name: str
    schema_name: str
    schema_encoding: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int


@dataclass(frozen=True)
class CrcFailure:
    """A record whose CRC does not match what was written: its content is not used."""

    record: str  # Chunk | Attachment | DataEnd
    offset: int  # the record's first byte in the file
    detail: str
    start_ns: int | None = None  # a chunk's message time range
    end_ns: int | None = None
    name: str = ""  # an attachment's name

    def describe(self) -> str:
        where = f"{self.record.lower()} at byte {self.offset}"
        if self.name:
            where += f" ({self.name!r})"
        if self.start_ns is not None and self.end_ns is not None:
            where += f", messages logged {self.start_ns} to {self.end_ns} ns"
        return f"CRC failure: {where}: {self.detail}"


@dataclass
class LogState:
    """What the pass has learnt besides the messages (filled in while iterating)."""

    path: Path
    truncated: bool = False
    truncation_reason: str = ""
    complete: bool = False  # saw the footer: the writer closed the file cleanly
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    attachments: list[tuple[str, str, int]] = field(default_factory=list)  # name, media type, size
    channels: dict[int, Channel] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)
    messages: int = 0
    crc_failures: list[CrcFailure] = field(default_factory=list)
    unknown_channel_messages: int = 0  # messages whose channel was in a damaged chunk
    validate_crcs: bool = True

    @property
    def crc_ok(self) -> bool:
        return not self.crc_failures


ZERO_RUN_LIMIT = 64 * 1024  # the recorder writes compressed chunks and records: 64 KiB of zeros is no log


def open_regular(path: str | Path) -> BinaryIO:
    """Open a log for reading, only if it is a regular file (after symlinks); one BadInput line otherwise."""
    p = Path(path)
    try:
        # O_NONBLOCK: opening a FIFO for reading would wait for a writer, forever.
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise BadInput(str(p), "log file not found") from None
    except IsADirectoryError:
        raise BadInput(str(p), "is a directory, expected an MCAP log") from None
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise BadInput(str(p), "a symlink loop, not a log file") from None
        raise BadInput(str(p), f"cannot open the log: {e.strerror or e}") from None
    try:
        mode = os.fstat(fd).st_mode
        if stat.S_ISDIR(mode):
            raise BadInput(str(p), "is a directory, expected an MCAP log")
        if not stat.S_ISREG(mode):
            kind = "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "a device"
            raise BadInput(str(p), f"is {kind}, not a log file")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def check_mcap(path: str | Path) -> Path:
    p = Path(path)
    with open_regular(p) as f:
        head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            raise BadInput(str(p), "not an MCAP file (bad magic bytes)")
        size = os.fstat(f.fileno()).st_size
        if _has_holes(f.fileno(), size):
            raise BadInput(str(p), "a sparse file (it has holes): not a log the recorder wrote")
    return p


def _has_holes(fd: int, size: int) -> bool:
    """The recorder writes its files sequentially, so a log never has holes; a file made by truncate()
    or a seek past its end has (where the file system can tell: SEEK_HOLE)."""
    if size == 0 or not hasattr(os, "SEEK_HOLE"):
        return False
    try:
        return os.lseek(fd, 0, os.SEEK_HOLE) < size
    except OSError:
        return False
    finally:
        os.lseek(fd, 0, os.SEEK_SET)


class _ZerosError(EOFError):
    pass


class _Guarded:
    """The file as the streaming reader sees it: no read past the end it claims, no endless zeros."""

    def __init__(self, f: BinaryIO, size: int) -> None:
        self._f, self._left, self._zeros = f, size, 0

    @property
    def left(self) -> int:
        return self._left

    def read(self, n: int = -1) -> bytes:
        if n is None or n < 0:
            n = self._left
        if n > self._left:
            raise EOFError(f"a record claims {n} bytes, the file has {self._left} left")
        data = self._f.read(n)
        self._left -= len(data)
        if data and not data.strip(b"\0"):
            self._zeros += len(data)
            if self._zeros > ZERO_RUN_LIMIT:
                raise _ZerosError(f"{self._zeros} bytes of zeros: the rest of the file was never written")
        elif data:
            self._zeros = len(data) - len(data.rstrip(b"\0"))
        return data


class _Truncated(Exception):
    pass


class _Damaged(Exception):
    """Bytes where a record header must be that no writer makes: the file is damaged here, and
    nothing after it can be found (the record lengths chain the file together)."""

    def __init__(self, offset: int, detail: str) -> None:
        super().__init__(detail)
        self.offset = offset


_KNOWN_OPCODES = frozenset(int(o) for o in Opcode)


def _read_exact(f: _Guarded, n: int) -> bytes:
    try:
        data = f.read(n)
    except _ZerosError:
        raise
    except EOFError as e:  # a length that claims more than the file still holds: cut off there
        raise _Truncated(str(e)) from None
    if len(data) != n:
        raise _Truncated(f"the file ends inside a record ({len(data)} of {n} bytes)")
    return data


def _records(f: _Guarded, st: LogState) -> Iterator[tuple[int, int, bytes]]:
    """(offset, opcode, body) of each top-level record, with the running data-section CRC checked
    at DataEnd (the CRC covers every byte from the magic up to DataEnd's opcode)."""
    offset = len(MCAP_MAGIC)
    if _read_exact(f, offset) != MCAP_MAGIC:
        raise _Damaged(0, "bad magic bytes")
    crc = zlib.crc32(MCAP_MAGIC) if st.validate_crcs else 0
    while True:
        if f.left == 0:
            raise _Truncated("no footer: the writer never closed the file")
        if f.left < 9:
            raise _Truncated("the file ends inside a record header")
        head = _read_exact(f, 9)
        opcode, length = struct.unpack("<BQ", head)
        if opcode not in _KNOWN_OPCODES:
            raise _Damaged(offset, f"no MCAP record starts here (opcode {opcode:#04x})")
        if length > MAX_RECORD_BYTES:
            raise _Damaged(offset, f"a record claims {length} bytes")
        body = _read_exact(f, length)
        if opcode == Opcode.DATA_END and st.validate_crcs:
            (want,) = struct.unpack("<I", body[:4]) if len(body) >= 4 else (0,)
            if want != 0 and want != crc:
                st.crc_failures.append(CrcFailure(
                    "DataEnd", offset, f"the data section's CRC is {crc:#010x}, the file says {want:#010x} "
                    "(a damaged record outside the chunks, e.g. a metadata record)"))
        elif st.validate_crcs:
            crc = zlib.crc32(body, zlib.crc32(head, crc))
        yield offset, opcode, body
        offset += 9 + length
        if opcode == Opcode.FOOTER:
            return


def iter_log(path: str | Path, state: LogState | None = None, validate_crcs: bool = True) -> Iterator[LogMessage]:
    """Yield every message that is in a complete chunk whose CRC holds; mark `state.truncated` if
    the file is cut off and record each CRC failure in `state.crc_failures`."""
    p = check_mcap(path)
    st = state if state is not None else LogState(path=p)
    st.validate_crcs = validate_crcs
    seen = 0
    with open_regular(p) as raw:
        f = _Guarded(raw, os.fstat(raw.fileno()).st_size)
        try:
            for offset, opcode, body in _records(f, st):
                seen += 1
                try:
                    yield from _record(st, offset, opcode, body)
                except (McapError, EOFError, ValueError, struct.error, IndexError, KeyError, UnicodeDecodeError,
                        OverflowError, MemoryError) as e:
                    # A record that does not parse is damaged: outside a chunk nothing else says so.
                    st.crc_failures.append(CrcFailure(_name(opcode), offset, f"unreadable: {type(e).__name__}: {e}"))
        except _ZerosError as e:
            if seen <= 1:  # nothing but zeros after the magic (and a header): no log at all
                raise BadInput(str(p), f"not a log ({e})") from None
            st.truncated = True
            st.truncation_reason = f"EOFError: {e}"
        except _Truncated as e:
            st.truncated = True
            st.truncation_reason = str(e)
        except _Damaged as e:
            st.crc_failures.append(CrcFailure("Record", e.offset, f"{e}: the rest of the file cannot be read"))
            st.truncated = True
            st.truncation_reason = f"damaged at byte {e.offset}: {e}"
        except OSError as e:
            st.truncated = True
            st.truncation_reason = f"{type(e).__name__}: {e}"
    if not st.complete and not st.truncated:
        st.truncated = True
        st.truncation_reason = "no footer: the writer never closed the file"


def _name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.title().replace("_", "")
    except ValueError:
        return f"record {opcode:#04x}"


class _BadChunkHeader(Exception):
    """A chunk whose records are whole (CRC) but whose header says something else about them."""

    def __init__(self, detail: str, start_ns: int, end_ns: int) -> None:
        super().__init__(detail)
        self.start_ns, self.end_ns = start_ns, end_ns


def _chunk_records(chunk: Chunk, validate: bool) -> list[Channel | Message | Schema]:
    """The chunk's records; with `validate`, its CRC checked and its header held to its records
    (the CRC does not cover the header: a flipped time or size would pass it)."""
    stream, length = get_chunk_data_stream(chunk, validate_crc=validate)
    records: list[Channel | Message | Schema] = []
    while stream.count < length:
        opcode, rlen = stream.read1(), stream.read8()
        if opcode == Opcode.CHANNEL:
            records.append(Channel.read(stream))
        elif opcode == Opcode.MESSAGE:
            records.append(Message.read(stream, rlen))
        elif opcode == Opcode.SCHEMA:
            records.append(Schema.read(stream))
        else:  # a record kind this reader does not use
            stream.read(rlen)
    if not validate:
        return records
    times = [r.log_time for r in records if isinstance(r, Message)]
    first, last = (min(times), max(times)) if times else (chunk.message_start_time, chunk.message_end_time)
    if length != chunk.uncompressed_size:
        raise _BadChunkHeader(f"its header says {chunk.uncompressed_size} bytes uncompressed, it holds {length}",
                              first, last)
    if times and (chunk.message_start_time, chunk.message_end_time) != (first, last):
        raise _BadChunkHeader(f"its header's time range [{chunk.message_start_time}, {chunk.message_end_time}] "
                              f"is not its messages' [{first}, {last}]", first, last)
    return records


def _record(st: LogState, offset: int, opcode: int, body: bytes) -> Iterator[LogMessage]:
    if opcode == Opcode.CHUNK:
        try:
            chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
        except Exception as e:  # a damaged length in the header (mcap raises what Python raises)
            start, end = struct.unpack_from("<QQ", body) if len(body) >= 16 else (None, None)
            st.crc_failures.append(CrcFailure("Chunk", offset, f"its header does not parse: {type(e).__name__}: {e}",
                                              start, end))
            return
        try:
            records = _chunk_records(chunk, st.validate_crcs)
        except CRCValidationError as e:
            st.crc_failures.append(CrcFailure("Chunk", offset, str(e), chunk.message_start_time, chunk.message_end_time))
            return
        except _BadChunkHeader as e:
            st.crc_failures.append(CrcFailure("Chunk", offset, str(e), e.start_ns, e.end_ns))
            return
        except Exception as e:  # zstd refuses damaged compressed data before any CRC is computed
            st.crc_failures.append(CrcFailure("Chunk", offset, f"does not decompress: {type(e).__name__}: {e}",
                                              chunk.message_start_time, chunk.message_end_time))
            return
        for rec in records:
            if isinstance(rec, Message):
                ch = st.channels.get(rec.channel_id)
                if ch is None:
                    st.unknown_channel_messages += 1
                    continue
                sc = st.schemas.get(ch.schema_id)
                st.messages += 1
                yield LogMessage(
                    topic=ch.topic,
                    type_name=ch.metadata.get("cellrt_type", ""),
                    schema_name=sc.name if sc else "",
                    schema_encoding=sc.encoding if sc else "",
                    data=rec.data,
                    log_time_ns=rec.log_time,
                    publish_time_ns=rec.publish_time,
                    sequence=rec.sequence,
                )
            elif isinstance(rec, Channel):
                st.channels[rec.id] = rec
            elif isinstance(rec, Schema):
                st.schemas[rec.id] = rec
    elif opcode == Opcode.METADATA:
        rec = Metadata.read(ReadDataStream(io.BytesIO(body)))
        st.metadata.append((rec.name, dict(rec.metadata)))
    elif opcode == Opcode.ATTACHMENT:
        rec = Attachment.read(ReadDataStream(io.BytesIO(body)))
        (want,) = struct.unpack("<I", body[-4:])
        got = zlib.crc32(body[:-4])
        if st.validate_crcs and want != 0 and want != got:
            st.crc_failures.append(CrcFailure("Attachment", offset, f"CRC is {got:#010x}, the file says {want:#010x}",
                                              name=rec.name))
            return
        st.attachments.append((rec.name, rec.media_type, len(rec.data)))
    elif opcode == Opcode.CHANNEL:  # outside chunks (not what our writer does, but valid MCAP)
        rec = Channel.read(ReadDataStream(io.BytesIO(body)))
        st.channels[rec.id] = rec
    elif opcode == Opcode.SCHEMA:
        rec = Schema.read(ReadDataStream(io.BytesIO(body)))
        st.schemas[rec.id] = rec
    elif opcode == Opcode.DATA_END:
        DataEnd.read(ReadDataStream(io.BytesIO(body)))
    elif opcode == Opcode.FOOTER:
        Footer.read(ReadDataStream(io.BytesIO(body)))
        st.complete = True


def read_attachment(path: str | Path, name: str) -> bytes | None:
    """The first attachment called `name` whose CRC holds, or None (streaming; cut-off logs too)."""
    p = check_mcap(path)
    st = LogState(path=p)
    with open_regular(p) as raw:
        f = _Guarded(raw, os.fstat(raw.fileno()).st_size)
        try:
            for _offset, opcode, body in _records(f, st):
                if opcode != Opcode.ATTACHMENT:
                    continue
                rec = Attachment.read(ReadDataStream(io.BytesIO(body)))
                (want,) = struct.unpack("<I", body[-4:])
                if rec.name == name and (want == 0 or want == zlib.crc32(body[:-4])):
                    return rec.data
        except (_Truncated, _Damaged, EOFError, OSError, McapError, ValueError, struct.error):
            return None
    return None

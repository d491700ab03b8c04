"""Read a cellrt MCAP log in one streaming pass, whole or cut off.

A log cut off by a crash (a `.mcap.part`, or a file whose end was lost) has no
summary section; a seeking reader gives up on it. We stream the records in file
order instead: every closed chunk is read, and the first incomplete record marks
the log as truncated. Memory stays bounded whatever the file's size.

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
import os
import stat
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from cellrt.errors import BadInput

MCAP_MAGIC = b"\x89MCAP0\r\n"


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


def iter_log(path: str | Path, state: LogState | None = None) -> Iterator[LogMessage]:
    """Yield every message that is in a complete chunk; mark `state.truncated` if the file is cut off."""
    p = check_mcap(path)
    st = state if state is not None else LogState(path=p)
    with open_regular(p) as f:
        size = os.fstat(f.fileno()).st_size
        reader = StreamReader(_Guarded(f, size), skip_magic=False, record_size_limit=max(1, size))  # type: ignore[arg-type]
        it = reader.records
        seen = 0
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except _ZerosError as e:
                if not seen:  # nothing but zeros after the magic: no log at all
                    raise BadInput(str(p), f"not a log ({e})") from None
                st.truncated = True
                st.truncation_reason = f"EOFError: {e}"
                break
            except (McapError, EOFError, ValueError, OSError, IndexError, KeyError) as e:
                st.truncated = True
                st.truncation_reason = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                break
            except Exception as e:  # zstd and struct errors on a torn chunk end the readable part too
                st.truncated = True
                st.truncation_reason = f"{type(e).__name__}: {e}"
                break
            seen += 1
            if isinstance(rec, Message):
                ch = st.channels.get(rec.channel_id)
                if ch is None:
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
            elif isinstance(rec, Metadata):
                st.metadata.append((rec.name, dict(rec.metadata)))
            elif isinstance(rec, Attachment):
                st.attachments.append((rec.name, rec.media_type, len(rec.data)))
            elif isinstance(rec, DataEnd):
                pass
            elif isinstance(rec, Footer):
                st.complete = True
    if not st.complete and not st.truncated:
        st.truncated = True
        st.truncation_reason = "no footer: the writer never closed the file"


def read_attachment(path: str | Path, name: str) -> bytes | None:
    """The first attachment called `name`, or None (streaming; works on cut-off logs too)."""
    p = check_mcap(path)
    with open_regular(p) as f:
        size = os.fstat(f.fileno()).st_size
        try:
            for rec in StreamReader(_Guarded(f, size), record_size_limit=max(1, size)).records:  # type: ignore[arg-type]
                if isinstance(rec, Attachment) and rec.name == name:
                    return rec.data
        except Exception:
            return None
    return None

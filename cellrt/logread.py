"""Read a cellrt MCAP log in one streaming pass, whole or cut off.

A log cut off by a crash (a `.mcap.part`, or a file whose end was lost) has no
summary section; a seeking reader gives up on it. We stream the records in file
order instead: every closed chunk is read, and the first incomplete record marks
the log as truncated. Memory stays bounded whatever the file's size.

Nothing read from a log is executed: payloads are JSON decoded into typed
messages (cellrt.messages) or left as bytes.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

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


def check_mcap(path: str | Path) -> Path:
    p = Path(path)
    try:
        with open(p, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except FileNotFoundError:
        raise BadInput(str(p), "log file not found") from None
    except IsADirectoryError:
        raise BadInput(str(p), "is a directory, expected an MCAP log") from None
    if head != MCAP_MAGIC:
        raise BadInput(str(p), "not an MCAP file (bad magic bytes)")
    return p


def iter_log(path: str | Path, state: LogState | None = None) -> Iterator[LogMessage]:
    """Yield every message that is in a complete chunk; mark `state.truncated` if the file is cut off."""
    p = check_mcap(path)
    st = state if state is not None else LogState(path=p)
    with open(p, "rb") as f:
        reader = StreamReader(f, skip_magic=False)
        it = reader.records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except (McapError, EOFError, ValueError, OSError, IndexError, KeyError) as e:
                st.truncated = True
                st.truncation_reason = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                break
            except Exception as e:  # zstd and struct errors on a torn chunk end the readable part too
                st.truncated = True
                st.truncation_reason = f"{type(e).__name__}: {e}"
                break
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
    with open(p, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Attachment) and rec.name == name:
                    return rec.data
        except Exception:
            return None
    return None

"""The recorder: everything on `cell/<cell_id>/**` into one MCAP file per job, crash-safe.

- One channel per key expression; every channel has a `jsonschema` schema taken
  from the message type named in the sample's attachment (or the topic table), so
  Foxglove and other MCAP tools read the log. Payloads are written exactly as they
  arrived (JSON), which keeps the write path cheap.
- The file is `<name>.mcap.part` while open and is renamed to `<name>.mcap` on a
  clean close, so a `.part` left behind always means "cut off".
- Small zstd chunks, and the open chunk is closed at least every `flush_period_s`
  (0.5 s): a SIGKILL loses at most that much, because a reader that streams the
  file (NonSeekingReader) still reads every closed chunk.
- The zenoh callback only appends to a bounded queue; a writer thread drains it.
  Publishers are never blocked; a full queue drops the sample, counts it, logs it
  loudly, and the counts are published (RecorderStats) and stored in the log.
- Job metadata (software version, plan, cell file, twin hash) and one record per
  completed cycle are also written as MCAP metadata records; the plan and cell
  file are attached.
- The recorder holds its own liveliness token, so a job can refuse to move
  without it.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from cellrt import __version__, topics
from cellrt import messages as m
from cellrt.bus import Bus, Received

log = logging.getLogger("cellrt.recorder")

PART_SUFFIX = ".part"
_GENERIC_SCHEMA = json.dumps({"type": "object", "title": "unknown", "description": "a payload of unknown type"})


# Types that get a Foxglove view (cellrt.export.FoxgloveMapper) or attach the twin (JobMetadata).
_FOXGLOVE_TYPES = frozenset({"MarkerFrame", "StateTransition", "Fault", "RlsUpdate", "JobEnd", "Snapshot", "JobMetadata"})


def part_path(path: Path) -> Path:
    return path.with_name(path.name + PART_SUFFIX)


class McapSink:
    """Writes samples into one MCAP file: a channel per key, a jsonschema per message type."""

    def __init__(self, path: str | Path, chunk_size: int = 64 * 1024, flush_period_s: float = 0.5) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.part = part_path(self.path)
        self._file = open(self.part, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"cellrt {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._seq: dict[int, int] = {}
        self.flush_period_s = flush_period_s
        self._last_flush = time.monotonic()
        self.written = 0
        self.closed = False

    def _schema_id(self, type_name: str) -> int:
        sid = self._schemas.get(type_name)
        if sid is None:
            cls = m.MESSAGE_TYPES.get(type_name)
            data = json.dumps(m.json_schema(cls)) if cls is not None else _GENERIC_SCHEMA
            sid = self._writer.register_schema(
                name=f"cellrt.{type_name}" if cls else "cellrt.Unknown", encoding="jsonschema", data=data.encode()
            )
            self._schemas[type_name] = sid
        return sid

    def channel_id(self, key: str, type_name: str) -> int:
        cid = self._channels.get((key, type_name))
        if cid is None:
            cid = self._writer.register_channel(
                topic=key,
                message_encoding="json",
                schema_id=self._schema_id(type_name),
                metadata={"cellrt_type": type_name},
            )
            self._channels[(key, type_name)] = cid
        return cid

    def write(self, key: str, type_name: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        cid = self.channel_id(key, type_name)
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._writer.add_message(
            channel_id=cid,
            log_time=log_time_ns,
            data=payload,
            publish_time=publish_time_ns if publish_time_ns is not None else log_time_ns,
            sequence=seq,
        )
        self.written += 1
        self.maybe_flush()

    def maybe_flush(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_flush >= self.flush_period_s:
            # Closing the chunk bounds what a kill can lose to one flush period.
            self._writer.flush()
            self._last_flush = now

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def add_attachment(self, name: str, data: bytes, media_type: str = "text/plain") -> None:
        now = time.time_ns()
        self._writer.add_attachment(create_time=now, log_time=now, name=name, media_type=media_type, data=data)

    def close(self) -> Path:
        """Finish the file (summary, indexes) and give it its final name."""
        if self.closed:
            return self.path
        self.closed = True
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self.part, self.path)
        return self.path


@dataclass
class RecorderCounts:
    received: int = 0
    written: int = 0
    dropped: int = 0


class Recorder:
    """Subscribes to a cell and writes what it hears into a McapSink on its own thread."""

    def __init__(
        self,
        bus: Bus,
        path: str | Path,
        queue_max: int = 200_000,
        chunk_size: int = 64 * 1024,
        flush_period_s: float = 0.5,
        stats_period_s: float = 1.0,
    ) -> None:
        self.bus = bus
        self.sink = McapSink(path, chunk_size=chunk_size, flush_period_s=flush_period_s)
        self.counts = RecorderCounts()
        self._queue: queue.Queue[Received | None] = queue.Queue(maxsize=queue_max)
        self._stats_period_s = stats_period_s
        self._thread = threading.Thread(target=self._drain, name="recorder-writer", daemon=True)
        self._stats_key = topics.RECORDER_STATS.key(bus.cell_id)
        self._drop_logged = 0.0
        self._error: BaseException | None = None

    def start(self) -> Recorder:
        self.sink.add_metadata(
            "recorder", {"software_version": __version__, "cell_id": self.bus.cell_id, "started_ns": str(time.time_ns())}
        )
        self._thread.start()
        self.bus.subscribe_raw(topics.cell_root(self.bus.cell_id), self._on_sample)
        self.bus.declare_alive()
        return self

    def _on_sample(self, r: Received) -> None:
        self.counts.received += 1
        try:
            self._queue.put_nowait(r)
        except queue.Full:
            self.counts.dropped += 1
            now = time.monotonic()
            if now - self._drop_logged > 1.0:
                self._drop_logged = now
                log.error("recorder queue full: %d samples dropped so far", self.counts.dropped)

    def _handle_special(self, r: Received) -> None:
        """Job metadata and completed cycles also become MCAP metadata records (and attachments)."""
        if r.type_name == "JobMetadata":
            job = _decoded(r, m.JobMetadata)
            if job is None:
                return
            # mcap writes metadata straight to the file, ahead of the chunk still open: close that
            # chunk first so the file order is the order things happened.
            self.sink.maybe_flush(force=True)
            self.sink.add_metadata(
                "job",
                {
                    "job_id": job.job_id,
                    "name": job.name,
                    "cell_id": job.cell_id,
                    "software_version": job.software_version,
                    "twin_hash": job.twin_hash,
                    "twin_path": job.twin_path,
                    "resumed_from": job.resumed_from,
                    "plan_toml": job.plan_toml,
                    "cell_file": job.cell_file,
                },
            )
            if job.plan_toml:
                self.sink.add_attachment("plan.toml", job.plan_toml.encode(), "application/toml")
            if job.cell_file:
                self.sink.add_attachment("cell.toml", job.cell_file.encode(), "application/toml")
        elif r.type_name == "CycleRecord":
            rec = _decoded(r, m.CycleRecord)
            if rec is None:
                return
            # Flush first (the cycle's messages precede its record on disk), then the record itself
            # goes straight to the file: a finished cycle is on disk before the next motion.
            self.sink.maybe_flush(force=True)
            self.sink.add_metadata(f"cycle-{rec.cycle}", {"job_id": rec.job_id, "record": r.payload.decode()})
            # add_metadata leaves the record in the file object's buffer (~8 KiB): flush it out too, or a
            # SIGKILL before the next periodic flush loses it (tests/faults/test_fault_recorder.py).
            self.sink.maybe_flush(force=True)

    def _drain(self) -> None:
        next_stats = time.monotonic() + self._stats_period_s
        try:
            while True:
                try:
                    r = self._queue.get(timeout=0.05)
                except queue.Empty:
                    r = False  # type: ignore[assignment]
                if r is None:
                    break
                if r:
                    self.sink.write(r.key, r.type_name or self._type_of(r.key), r.payload, r.recv_ns, _stamp(r))
                    self.counts.written += 1
                    if r.type_name in ("JobMetadata", "CycleRecord"):
                        self._handle_special(r)
                    self._foxglove_extras(r)
                else:
                    self.sink.maybe_flush()
                if time.monotonic() >= next_stats:
                    next_stats = time.monotonic() + self._stats_period_s
                    self._publish_stats()
        except BaseException as e:  # a full disk must not go unnoticed: stop being alive
            self._error = e
            log.exception("recorder writer failed")

    # --- Foxglove extras (the mapping lives in cellrt.export; kept apart from the write path above) ---

    def _foxglove_extras(self, r: Received) -> None:
        """foxglove.Log / foxglove.SceneUpdate channels beside the bus channels, and the twin file attached."""
        if r.type_name not in _FOXGLOVE_TYPES:  # the hot path: most samples have no Foxglove view
            return
        try:
            from cellrt import export

            mapper = getattr(self, "_fox_mapper", None)
            if mapper is None:
                mapper = self._fox_mapper = export.FoxgloveMapper()
            type_name = r.type_name
            if type_name == "JobMetadata" and not getattr(self, "_twin_attached", False):
                self._twin_attached = export.attach_twin(self.sink, r.payload)
            for fm in mapper.map(r.key, type_name, r.payload, r.recv_ns):
                if fm.schema_name not in self.sink._schemas:
                    self.sink._schemas[fm.schema_name] = self.sink._writer.register_schema(
                        name=fm.schema_name, encoding="jsonschema",
                        data=json.dumps(export.FOXGLOVE_SCHEMAS[fm.schema_name]).encode(),
                    )
                self.sink.write(fm.topic, fm.schema_name, fm.data, r.recv_ns, _stamp(r))
        except Exception as e:  # a view of the data must never cost the data itself
            log.warning("foxglove extras for %s failed: %s", r.key, e)

    def _type_of(self, key: str) -> str:
        cls = topics.type_for_key(key)
        return cls.__name__ if cls else "Unknown"

    def _publish_stats(self) -> None:
        c = self.counts
        try:
            self.bus.publish(
                self._stats_key,
                m.RecorderStats(received=c.received, written=c.written, dropped=c.dropped, queue_depth=self._queue.qsize()),
            )
        except Exception as e:
            log.debug("could not publish recorder stats: %s", e)

    @property
    def healthy(self) -> bool:
        return self._error is None and self._thread.is_alive()

    def stop(self, timeout_s: float = 10.0) -> Path:
        """Stop listening, write what is queued, close the file under its final name."""
        self.bus.close()  # no more samples arrive after this
        self._queue.put(None)
        self._thread.join(timeout=timeout_s)
        c = self.counts
        self.sink.add_metadata(
            "recorder_end", {"received": str(c.received), "written": str(c.written), "dropped": str(c.dropped)}
        )
        if c.dropped:
            log.error("recorder dropped %d of %d samples", c.dropped, c.received)
        return self.sink.close()


def _decoded(r: Received, cls: type[m.Message]) -> Any:
    """The typed message, or None (logged) when it is malformed: its bytes are in the log regardless."""
    try:
        return m.decode(r.payload, cls, where=r.key)
    except Exception as e:
        log.error("bad %s on %s: %s", cls.__name__, r.key, e)
        return None


def _stamp(r: Received) -> int:
    """The publisher's stamp_ns as the MCAP publish time, when the payload has one near the front."""
    head = r.payload[:40]
    i = head.find(b'"stamp_ns":')
    if i < 0:
        return r.recv_ns
    j = i + len(b'"stamp_ns":')
    k = head.find(b",", j)
    try:
        return int(head[j:k] if k > j else head[j:].rstrip(b"}"))
    except ValueError:  # not a stamp we wrote: the arrival time will do
        return r.recv_ns


def default_log_path(name: str, log_dir: str | Path = "logs") -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(log_dir) / f"{name}-{stamp}.mcap"

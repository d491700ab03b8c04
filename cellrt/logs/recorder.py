"""The recorder: everything on `cell/<cell_id>/**` into one MCAP file per job, crash-safe.

- One channel per key expression; every channel has a `jsonschema` schema taken
  from the message type named in the sample's attachment (or the topic table), so
  Foxglove and other MCAP tools read the log. Payloads are written exactly as they
  arrived (JSON), which keeps the write path cheap.
- The file is `<name>.mcap.part` while open and is renamed to `<name>.mcap` on a
  clean close, so a `.part` left behind always means "cut off". Both are created
  exclusively: a log is never written over, and two recorders never share a file.
- Small zstd chunks, and the open chunk is closed at least every `flush_period_s`
  (0.5 s): a SIGKILL loses at most that much, because a reader that streams the
  file (NonSeekingReader) still reads every closed chunk.
- The zenoh callback only appends to a queue bounded in samples and in bytes; a
  writer thread drains it. Publishers are never blocked; a full queue drops the
  sample, counts it, logs it loudly, and the counts are published (RecorderStats)
  and stored in the log. A sample over its topic's size limit never gets this far
  (cellrt.bus.session refuses it at the edge and counts it).
- Job metadata (software version, plan, cell file, twin hash) and one record per
  completed cycle are also written as MCAP metadata records; the plan and cell
  file are attached, from the bytes the runtime published.
- No path read from the bus is ever opened: the twin file is attached only when the
  launcher named it on the recorder's command line (`--twin`), read before the bus is
  joined, and only if its hash is the one the job's metadata names. With `--job-id`, only
  that job's metadata becomes the log's job record (another job's are written as the
  bytes they were, and that is all).
- The log is created 0600 (its directory 0700 when the recorder makes it): a log holds
  the plan, the cell file and the twin.
- The recorder holds its own liveliness token, so a job can refuse to move
  without it, and the token means "writing": when the writer fails (disk full, an
  I/O error, memory) the token is withdrawn and a Fault says why. After each of the
  runtime's state transitions the file is flushed and RecorderStats says how far
  the log goes (`written_through_ns`): the runtime checks that before every motion.
- With `split_dir` (a campaign: many jobs, one recorder) each job gets its own
  log: a JobMetadata for a new job id closes the current file and opens
  `<split_dir>/<job id>.mcap` (a job id that is no plain name is refused, and
  a name already taken gets `.r1`, `.r2`, ...: a resumed job keeps its id).
  The path comes from the recorder's own folder; the bus only names the job.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import json
import logging
import os
import re
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from cellrt import __version__, topics
from cellrt import messages as m
from cellrt.bus.session import Bus, Received
from cellrt.logs.mcap_append import MessageAppender

log = logging.getLogger("cellrt.logs.recorder")

PART_SUFFIX = ".part"
LOG_FILE_MODE = 0o600
_GENERIC_SCHEMA = json.dumps({"type": "object", "title": "unknown", "description": "a payload of unknown type"})


# Types that get a Foxglove view (cellrt.logs.foxglove.FoxgloveMapper) or attach the twin (JobMetadata).
_FOXGLOVE_TYPES = frozenset({"MarkerFrame", "StateTransition", "Fault", "RlsUpdate", "JobEnd", "Snapshot", "JobMetadata",
                             "OperatorEvent"})
# Types whose samples do more than become a message in the log (metadata records, attachments, views).
_SLOW_TYPES = _FOXGLOVE_TYPES | {"CycleRecord"}
# Samples the writer takes per look at the clock: a few ms of writing, well inside the flush period.
_BATCH = 256


# A job id that may name a file: no separators, no leading dot (cellrt.plan's Name, longer).
JOB_LOG_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


def part_path(path: Path) -> Path:
    return path.with_name(path.name + PART_SUFFIX)


def fresh_log_path(folder: Path, stem: str) -> Path:
    """`stem.mcap` in folder, or `stem.r1.mcap`, `stem.r2.mcap`, ... if that log (or its .part) exists."""
    for n in range(10_000):
        p = folder / (f"{stem}.mcap" if n == 0 else f"{stem}.r{n}.mcap")
        if not p.exists() and not part_path(p).exists():
            return p
    raise OSError(f"no free log name for {stem} in {folder}")


class McapSink:
    """Writes samples into one MCAP file: a channel per key, a jsonschema per message type."""

    def __init__(self, path: str | Path, chunk_size: int = 64 * 1024, flush_period_s: float = 0.5) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        self.part = part_path(self.path)
        # One job, one log: never write over a log (finished or cut off). O_EXCL creates exclusively, so two
        # recorders given one name cannot share the file either; 0600 from the first byte (not chmod
        # afterwards): the log holds the plan, cell file and twin.
        if self.path.exists() or self.path.is_symlink():
            raise FileExistsError(errno.EEXIST, "a log of that name exists", str(self.path))
        fd = os.open(self.part, os.O_WRONLY | os.O_CREAT | os.O_EXCL, LOG_FILE_MODE)
        self._file = os.fdopen(fd, "wb")
        # Data-section CRC on: the metadata records (job, cycles, the recorder's counts) have no CRC
        # of their own, and a closed log must prove every byte of them (cellrt/logs/logread.py).
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                              enable_data_crcs=True)
        self._writer.start(profile="", library=f"cellrt {__version__}")
        self._append = MessageAppender(self._writer).add  # add_message's bytes, at a fraction of its cost
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        # Per (key, type): [channel id, next sequence number], so a message costs one dict lookup.
        self._lanes: dict[tuple[str, str], list[int]] = {}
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
        self.add(key, type_name, payload, log_time_ns, log_time_ns if publish_time_ns is None else publish_time_ns)
        self.maybe_flush()

    def add(self, key: str, type_name: str, payload: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """`write` without the flush-period check: the recorder's writer checks the clock once per
        batch of samples instead (cellrt.logs.recorder.Recorder._drain)."""
        lane = self._lanes.get((key, type_name))
        if lane is None:
            lane = self._lanes[(key, type_name)] = [self.channel_id(key, type_name), 0]
        seq = lane[1]
        lane[1] = seq + 1
        self._append(lane[0], log_time_ns, payload, publish_time_ns, seq)
        self.written += 1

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

    def abandon(self) -> None:
        """Stop writing after a failure: close the file as it is, under its `.part` name."""
        self.closed = True
        with contextlib.suppress(OSError, ValueError):
            self._file.close()

    def discard(self) -> None:
        """Close and remove a file that holds nothing yet."""
        self.closed = True
        self._file.close()
        self.part.unlink(missing_ok=True)

    def close(self) -> Path:
        """Finish the file (summary, indexes) and give it its final name."""
        if self.closed:
            return self.path
        self.closed = True
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        _rename_exclusive(self.part, self.path)
        return self.path


def _rename_exclusive(src: Path, dst: Path) -> None:
    """Give the finished log its name without replacing a file of that name (a link fails if it exists)."""
    try:
        os.link(src, dst)
    except FileExistsError:
        raise FileExistsError(errno.EEXIST, f"a log appeared under this name while recording; this one stays {src}",
                              str(dst)) from None
    except OSError:  # a file system without hard links: check, then rename
        if dst.exists():
            raise FileExistsError(errno.EEXIST, f"a log appeared under this name; this one stays {src}", str(dst)) from None
        os.rename(src, dst)
        return
    os.unlink(src)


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
        queue_max_bytes: int = 256 * 1024 * 1024,
        chunk_size: int = 64 * 1024,
        flush_period_s: float = 0.5,
        stats_period_s: float = 1.0,
        twin: str | Path | None = None,
        job_id: str = "",
        split_dir: str | Path | None = None,
    ) -> None:
        self.bus = bus
        self.job_id = job_id
        self._job_seen = False
        # Read now, before the bus is joined: nothing that arrives later can choose what is attached.
        self._twin = _read_twin(Path(twin)) if twin else None
        self.sink = McapSink(path, chunk_size=chunk_size, flush_period_s=flush_period_s)
        self.sink_chunk_size = chunk_size
        self.counts = RecorderCounts()
        self.split_dir = Path(split_dir) if split_dir is not None else None
        self._job_id = ""  # the job the current file belongs to (split mode)
        self._sink_start = RecorderCounts()  # the counts when the current file was opened
        self._taken = 0  # samples the writer has taken off the queue, all files together
        self.logs: list[Path] = []  # files closed so far (split mode)
        # The queue between the zenoh callback and the writer: a deque (append and popleft are atomic and
        # cost no lock), bounded here in samples and bytes; the writer is woken only when it waits idle.
        self._queue: collections.deque[Received | None] = collections.deque()
        self._queue_max = queue_max
        self._wake = threading.Event()
        self._writer_idle = False
        self._stats_period_s = stats_period_s
        self._thread = threading.Thread(target=self._drain, name="recorder-writer", daemon=True)
        self._stats_key = topics.RECORDER_STATS.key(bus.cell_id)
        self._drop_logged = 0.0
        self._error: BaseException | None = None
        self._queue_max_bytes = queue_max_bytes
        self._queued_bytes = 0  # bytes in the queue: the callback adds, the writer takes off per batch
        self._bytes_lock = threading.Lock()
        self._token: Any = None
        self._written_through_ns = 0
        self._runtime_transition = topics.RUNTIME_TRANSITION.key(bus.cell_id)

    def _opened(self) -> None:
        self.sink.add_metadata(
            "recorder", {"software_version": __version__, "cell_id": self.bus.cell_id, "started_ns": str(time.time_ns())}
        )
        self.sink.maybe_flush(force=True)  # a log directory that cannot take even this is found before the token

    def _closing(self, oversize: int = 0, upto: RecorderCounts | None = None) -> Path:
        """The counts of the current file into it, then close it. `upto`: the counts where the next
        file begins (split mode); the last file takes everything received since it opened, also what
        the writer never took off the queue (then received > written + dropped says so)."""
        s0 = self._sink_start
        c = upto or RecorderCounts(self.counts.received, self.counts.written, self.counts.dropped)
        received, written, dropped = c.received - s0.received, c.written - s0.written, c.dropped - s0.dropped
        self.sink.add_metadata(
            "recorder_end", {"received": str(received), "written": str(written), "dropped": str(dropped),
                             "oversize": str(oversize)}
        )
        if dropped:
            log.error("recorder dropped %d of %d samples", dropped, received)
        return self.sink.close()

    def _rotate(self, r: Received) -> None:
        """Split mode: a new job's metadata closes the current file and opens the job's own."""
        job = _decoded(r, m.JobMetadata)
        if job is None or job.job_id == self._job_id:
            return
        if not JOB_LOG_NAME.match(job.job_id) or ".." in job.job_id:
            log.error("job id %r cannot name a log file: its records stay in %s", job.job_id, self.sink.part)
            return
        assert self.split_dir is not None
        path = fresh_log_path(self.split_dir, job.job_id)
        # Where this job's file begins: every sample the writer took before this one, and every drop
        # so far, belong to the files before (samples still queued behind this one are the new job's).
        boundary = RecorderCounts(self._taken + self.counts.dropped, self.counts.written, self.counts.dropped)
        self.logs.append(self._closing(upto=boundary))
        self._sink_start = boundary
        self.sink = McapSink(path, chunk_size=self.sink_chunk_size, flush_period_s=self.sink.flush_period_s)
        self._job_id = job.job_id
        self._job_seen = False  # each part's log gets its own job record
        self._fox_mapper = None
        self._opened()
        self._warm_up()
        log.info("job %s: recording into %s", job.job_id, self.sink.part)

    def start(self) -> Recorder:
        self._opened()
        self._warm_up()
        self._thread.start()
        self.bus.subscribe_raw(topics.cell_root(self.bus.cell_id), self._on_sample)
        self._token = self.bus.declare_alive()
        return self

    def _warm_up(self) -> None:
        """Load what the Foxglove view needs now (numpy, the geometry) rather than on the writer thread at a
        job's first capture, where it held the log a second behind the job on a loaded machine."""
        try:
            from cellrt import geometry  # noqa: F401
            from cellrt.logs import foxglove

            self._fox_mapper = foxglove.FoxgloveMapper()
        except Exception as e:  # the view is optional; the data is not
            log.warning("no Foxglove view: %s", e)

    @property
    def queue_depth(self) -> int:
        """Samples received and not yet taken by the writer."""
        return len(self._queue)

    def _on_sample(self, r: Received) -> None:
        # The zenoh thread's whole share of a sample: count it, queue it (or drop it when the queue is
        # full in samples or bytes), and wake the writer only if it is waiting for work.
        self.counts.received += 1
        size = len(r.payload)
        with self._bytes_lock:
            room = len(self._queue) < self._queue_max and self._queued_bytes + size <= self._queue_max_bytes
            if room:
                self._queued_bytes += size
                self._queue.append(r)
        if not room:
            self.counts.dropped += 1
            now = time.monotonic()
            if now - self._drop_logged > 1.0:
                self._drop_logged = now
                log.error("recorder queue full: %d samples dropped so far", self.counts.dropped)
        elif self._writer_idle:
            self._wake.set()

    def _take(self, idle_wait_s: float) -> Received | None | bool:
        """The next queued sample, None at the end, or False when none came within `idle_wait_s`."""
        q = self._queue
        if not q:
            # Idle flag first, then look again: a sample appended after the look sees the flag and wakes us.
            self._writer_idle = True
            self._wake.clear()
            if not q:
                self._wake.wait(idle_wait_s)
            self._writer_idle = False
            if not q:
                return False
        return q.popleft()

    def _handle_special(self, r: Received) -> None:
        """Job metadata and completed cycles also become MCAP metadata records (and attachments)."""
        if r.type_name == "JobMetadata":
            job = _decoded(r, m.JobMetadata)
            if job is None:
                return
            if self.job_id and job.job_id != self.job_id:
                log.error("JobMetadata of job %r on %s: this recorder records job %r; kept as bytes only",
                          job.job_id, r.key, self.job_id)
                return
            if self._job_seen:
                log.error("a second JobMetadata (job %r) on %s: kept as bytes only", job.job_id, r.key)
                return
            self._job_seen = True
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
                    # A campaign part's campaign id, part and coupon travel here (cellrt/campaign.py).
                    "options": json.dumps(job.options, sort_keys=True),
                },
            )
            if job.plan_toml:
                self.sink.add_attachment("plan.toml", job.plan_toml.encode(), "application/toml")
            if job.cell_file:
                self.sink.add_attachment("cell.toml", job.cell_file.encode(), "application/toml")
            self._attach_twin(job)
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
        q = self._queue
        try:
            while True:
                r = self._take(0.05)
                if r is None:
                    break
                if r is False:
                    self.sink.maybe_flush()
                else:
                    # A batch: up to _BATCH samples already queued, with the clock, the flush period and
                    # the byte count looked at once per batch rather than once per sample.
                    nbytes = n = 0
                    end = False
                    while True:
                        nbytes += len(r.payload)
                        self._write_one(r)
                        n += 1
                        if n >= _BATCH or not q:
                            break
                        r = q.popleft()
                        if r is None:
                            end = True
                            break
                    with self._bytes_lock:
                        self._queued_bytes -= nbytes
                    self.sink.maybe_flush()
                    if end:
                        break
                if time.monotonic() >= next_stats:
                    next_stats = time.monotonic() + self._stats_period_s
                    self._publish_stats()
        except BaseException as e:  # a full disk must not go unnoticed: stop being alive, say why
            self._error = e
            log.exception("recorder writer failed")
            self._writer_failed(e)

    def _write_one(self, r: Received) -> None:
        """One sample into the log; the few kinds that do more (job metadata, cycle records, the runtime's
        transitions, the Foxglove views) take the slow path after it."""
        type_name = r.type_name
        slow = type_name in _SLOW_TYPES or r.key == self._runtime_transition
        if slow and self.split_dir is not None and type_name == "JobMetadata":
            self._rotate(r)
        self._taken += 1
        self.sink.add(r.key, type_name or self._type_of(r.key), r.payload, r.recv_ns, _stamp(r))
        self.counts.written += 1
        if not slow:
            return
        if type_name in ("JobMetadata", "CycleRecord"):
            self._handle_special(r)
        self._foxglove_extras(r)
        if r.key == self._runtime_transition:
            # The job's record up to this transition is in the file (the OS has it): say so at once.
            self.sink.maybe_flush(force=True)
            self._written_through_ns = max(self._written_through_ns, _stamp(r))
            self._publish_stats()

    def _writer_failed(self, e: BaseException) -> None:
        """Nothing reaches the log any more: withdraw the token (no job may move on it) and say why."""
        why = f"the log writer failed ({type(e).__name__}: {e}); nothing is being recorded to {self.sink.part}"
        with contextlib.suppress(Exception):  # the reason first, so the job's fault says it
            self.bus.publish(topics.fault_key(self.bus.cell_id, topics.RECORDER),
                             m.Fault(node=topics.RECORDER, cause="writer_failed", detail=why))
        self._publish_stats(why)
        token, self._token = self._token, None
        if token is not None:
            with contextlib.suppress(Exception):
                token.undeclare()

    # --- Foxglove extras (the mapping lives in cellrt.logs.foxglove; kept apart from the write path above) ---

    def _foxglove_extras(self, r: Received) -> None:
        """foxglove.Log / foxglove.SceneUpdate channels beside the bus channels, and the twin file attached."""
        if r.type_name not in _FOXGLOVE_TYPES:  # the hot path: most samples have no Foxglove view
            return
        try:
            from cellrt.logs import foxglove

            mapper = getattr(self, "_fox_mapper", None)
            if mapper is None:
                mapper = self._fox_mapper = foxglove.FoxgloveMapper()
            type_name = r.type_name
            for fm in mapper.map(r.key, type_name, r.payload, r.recv_ns):
                if fm.schema_name not in self.sink._schemas:
                    self.sink._schemas[fm.schema_name] = self.sink._writer.register_schema(
                        name=fm.schema_name, encoding="jsonschema",
                        data=json.dumps(foxglove.FOXGLOVE_SCHEMAS[fm.schema_name]).encode(),
                    )
                self.sink.write(fm.topic, fm.schema_name, fm.data, r.recv_ns, _stamp(r))
        except (OSError, MemoryError):  # the file itself failed: that is the writer failing
            raise
        except Exception as e:  # a view of the data must never cost the data itself
            log.warning("foxglove extras for %s failed: %s", r.key, e)

    def _attach_twin(self, job: m.JobMetadata) -> None:
        if self._twin is None:
            return
        data, content_hash = self._twin
        if job.twin_hash != content_hash:
            log.error("the job's twin (hash %s) is not the twin this recorder was given (%s): not attached",
                      job.twin_hash[:12], content_hash[:12])
            return
        from cellrt.twin.twinfile import TWIN_ATTACHMENT

        # The writer puts an attachment straight into the file, ahead of the open chunk: close that
        # chunk first, so the job's first messages are on disk before the ~1 MB of twin.
        self.sink.maybe_flush(force=True)
        self.sink.add_attachment(TWIN_ATTACHMENT, data, "application/x-npz")

    def _type_of(self, key: str) -> str:
        cls = topics.type_for_key(key)
        return cls.__name__ if cls else "Unknown"

    def _publish_stats(self, failure: str = "") -> None:
        c = self.counts
        try:
            self.bus.publish(
                self._stats_key,
                m.RecorderStats(received=c.received, written=c.written, dropped=c.dropped, queue_depth=len(self._queue),
                                writing=self.healthy and not failure, written_through_ns=self._written_through_ns,
                                oversize=self.bus.oversize, detail=failure),
            )
        except Exception as e:
            log.debug("could not publish recorder stats: %s", e)

    @property
    def healthy(self) -> bool:
        return self._error is None and (self._thread.is_alive() or not self._thread.ident)

    def stop(self, timeout_s: float = 10.0) -> Path:
        """Stop listening, write what is queued, close the file under its final name."""
        oversize = self.bus.oversize
        self.bus.close()  # no more samples arrive after this
        self._queue.append(None)
        self._wake.set()
        self._thread.join(timeout=timeout_s)
        if self._error is not None:
            # The writer failed: finishing the file would fail the same way. Keep what is on disk (a cut-off
            # `.part`, readable up to its last chunk) and say so; no traceback in close.
            self.sink.abandon()
            return self.sink.part
        return self._closing(oversize)


def _read_twin(path: Path) -> tuple[bytes, str] | None:
    """The twin file's bytes and content hash, or None when it is too large to attach (the log then
    names it by hash only). A twin that does not load is the launcher's bad input."""
    from cellrt.twin import twinfile
    from cellrt.twin.twinfile import TWIN_ATTACH_MAX_BYTES

    content_hash = twinfile.file_hash(path)
    data = path.read_bytes()
    if len(data) >= TWIN_ATTACH_MAX_BYTES:
        log.info("twin file %s is %d bytes: not attached", path, len(data))
        return None
    return data, content_hash


def _decoded(r: Received, cls: type[m.Message]) -> Any:
    """The typed message, or None (logged) when it is malformed: its bytes are in the log regardless."""
    try:
        return m.decode(r.payload, cls, where=r.key)
    except Exception as e:
        log.error("bad %s on %s: %s", cls.__name__, r.key, e)
        return None


def _stamp(r: Received) -> int:
    """The publisher's stamp_ns as the MCAP publish time, when the payload has one near the front."""
    p = r.payload
    i = p.find(b'"stamp_ns":', 0, _STAMP_HEAD)  # searched in place: no copy of the head per sample
    if i < 0:
        return r.recv_ns
    j = i + len(b'"stamp_ns":')
    k = p.find(b",", j, _STAMP_HEAD)
    try:
        return int(p[j:k] if k > j else p[j:_STAMP_HEAD].rstrip(b"}"))
    except ValueError:  # not a stamp we wrote: the arrival time will do
        return r.recv_ns


_STAMP_HEAD = 40  # how far into a payload stamp_ns is looked for (messages put it first)


def new_job_id(name: str, now: float | None = None) -> str:
    """`<name>-<local time to the second>-<6 hex>`: unique even for jobs started in the same second."""
    t = time.time() if now is None else now
    return f"{name}-{time.strftime('%Y%m%d-%H%M%S', time.localtime(t))}-{uuid.uuid4().hex[:6]}"


def job_identity(name: str, log_dir: str | Path = "logs") -> tuple[str, Path]:
    """A new job's id and its default log, from one clock reading: the log is named after the job."""
    job_id = new_job_id(name)
    return job_id, Path(log_dir) / f"{job_id}.mcap"


def default_log_path(name: str, log_dir: str | Path = "logs") -> Path:
    """A log name of its own (a recorder started by hand, a resumed job): time and a random suffix."""
    return Path(log_dir) / f"{new_job_id(name)}.mcap"

"""Shared by the audit/report/replay/export tests: real dry-run logs (made once per session) and
a log rewriter for tampering. No tests here."""

from __future__ import annotations

import atexit
import functools
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import msgspec
from mcap.writer import CompressionType, Writer

from cellrt.logs.logread import LogMessage, LogState, iter_log

ROOT = Path(__file__).resolve().parent.parent
PLAN = "plans/large-deformation.toml"
_DIR = Path(tempfile.mkdtemp(prefix="cellrt-test-audit-"))
atexit.register(shutil.rmtree, _DIR, True)


def run_cli(argv, capsys) -> tuple[int, str, str]:
    """`cellrt ARGV...` in this process: (exit code, stdout, stderr)."""
    from cellrt import cli

    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@functools.cache
def dry_run_log(*extra: str) -> Path:
    """A real dry run's log (one per set of extra arguments, shared by every module of the session)."""
    out = _DIR / ("job" + "".join(a.strip("-").replace("-", "_") for a in extra) + ".mcap")
    r = subprocess.run(
        [sys.executable, "-m", "cellrt.cli", "dry-run", PLAN, "--log", str(out), "--quiet", *extra],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert out.exists(), f"dry-run made no log (exit {r.returncode}): {r.stderr[-2000:]}"
    return out


Edit = Callable[[LogMessage], bytes | None]  # new payload, or None to drop the message


def rewrite(src: Path, dst: Path, edit: Edit, keep_sequence: bool = True) -> Path:
    """A copy of a log written with the mcap Writer: every message through `edit`, metadata and
    attachments as they were (sequence numbers kept, so a dropped message leaves a gap)."""
    from mcap.records import Attachment
    from mcap.stream_reader import StreamReader

    st = LogState(path=src)
    msgs = list(iter_log(src, st))
    with open(dst, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="cellrt tests")
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in st.schemas.items()}
        chan_ids = {}
        for c in st.channels.values():
            chan_ids[(c.topic, c.metadata.get("cellrt_type", ""))] = w.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), dict(c.metadata))
        seq: dict[int, int] = {}
        for msg in msgs:
            data = edit(msg)
            if data is None:
                continue
            cid = chan_ids[(msg.topic, msg.type_name)]
            s = msg.sequence if keep_sequence else seq.get(cid, 0)
            seq[cid] = s + 1
            w.add_message(cid, msg.log_time_ns, data, msg.publish_time_ns, s)
        for name, data in st.metadata:
            w.add_metadata(name, data)
        with open(src, "rb") as g:
            for rec in StreamReader(g).records:
                if isinstance(rec, Attachment):
                    w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
        w.finish()
    return dst


def edit_json(msg: LogMessage, **changes) -> bytes:
    d = msgspec.json.decode(msg.data)
    d.update(changes)
    return msgspec.json.encode(d)


def advertised(host: str, port: int, quiet_s: float = 0.5, timeout_s: float = 10.0) -> list[dict]:
    """The channels a Foxglove WebSocket server advertises (a minimal RFC 6455 client, text frames only)."""
    import base64
    import json
    import os
    import socket
    import time

    key = base64.b64encode(os.urandom(16)).decode()
    s = socket.create_connection((host, port), timeout=timeout_s)
    try:
        s.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                   f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                   "Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n").encode())
        buf = b""
        while b"\r\n\r\n" not in buf:
            buf += s.recv(4096)
        head, buf = buf.split(b"\r\n\r\n", 1)
        assert b" 101 " in head.split(b"\r\n")[0], head
        channels: list[dict] = []
        deadline = time.monotonic() + timeout_s
        s.settimeout(quiet_s)

        def need(n: int) -> bytes:
            nonlocal buf
            while len(buf) < n:
                chunk = s.recv(65536)
                if not chunk:
                    raise ConnectionError("server closed")
                buf += chunk
            out, buf = buf[:n], buf[n:]
            return out

        while time.monotonic() < deadline:
            try:
                b0, b1 = need(2)
            except TimeoutError:
                if channels:
                    break
                continue
            n = b1 & 0x7F
            if n == 126:
                n = int.from_bytes(need(2), "big")
            elif n == 127:
                n = int.from_bytes(need(8), "big")
            payload = need(n)
            if b0 & 0x0F == 1:
                msg = json.loads(payload)
                if msg.get("op") == "advertise":
                    channels += msg["channels"]
            elif b0 & 0x0F == 8:
                break
        return channels
    finally:
        s.close()

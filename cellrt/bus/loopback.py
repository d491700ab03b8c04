"""An in-process bus: the `Bus` with zenoh's transport swapped for a loopback hub.

Why: the runtime's fault, abort, pause and resume paths deserve tests that run in a fraction of
a second and never race a 2-core machine's scheduler. Only the transport is replaced (the
mock-backend idea of ophyd-async): `LoopbackBus` is a `Bus` whose session is a `LoopbackSession`,
so everything the runtime, the drivers and the recorder rely on in `Bus` itself (typed encoding
and decoding, malformed messages refused at the edge, reply checks, deadlines, liveliness
watching) runs unchanged. What zenoh does and the hub mimics:

- key expressions with `*` (one chunk) and `**` (any number of chunks);
- each subscriber gets its samples in publication order on a thread of its own (zenoh calls back
  on its own threads, so a callback never runs on the publisher's stack);
- a query goes to every matching queryable; the get ends when all of them have dropped their
  query or its timeout passes, and then the handler's drop callback runs;
- liveliness tokens with PUT on declare and DELETE on undeclare or session close, `history=True`
  subscribers told the tokens already present, and `liveliness().get`.

Not modelled: leases, links, congestion, authentication and access control. Tests of those run on
the real bus (tests marked `realtime`).
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import zenoh

from cellrt.bus.session import Bus, BusConfig


def key_matches(pattern: str, key: str) -> bool:
    """Whether the concrete `key` is in the key expression `pattern` (`*` one chunk, `**` any)."""

    def match(p: list[str], k: list[str]) -> bool:
        if not p:
            return not k
        if p[0] == "**":
            return any(match(p[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (p[0] == "*" or p[0] == k[0]) and match(p[1:], k[1:])

    return match(pattern.split("/"), key.split("/"))


class _Bytes:
    """What zenoh's ZBytes offers the Bus: `to_bytes()` and its length."""

    def __init__(self, data: bytes) -> None:
        self._data = bytes(data)

    def to_bytes(self) -> bytes:
        return self._data

    def __len__(self) -> int:
        return len(self._data)


def _zbytes(data: Any) -> _Bytes | None:
    if data is None:
        return None
    if isinstance(data, _Bytes):
        return data
    if isinstance(data, str):
        return _Bytes(data.encode())
    return _Bytes(bytes(data))


class Sample:
    """What zenoh's Sample offers the Bus: key, payload, attachment, kind."""

    def __init__(self, key_expr: str, payload: _Bytes, attachment: _Bytes | None,
                 kind: zenoh.SampleKind = zenoh.SampleKind.PUT) -> None:
        self.key_expr, self.payload, self.attachment, self.kind = key_expr, payload, attachment, kind


@dataclass
class _ReplyErr:
    payload: _Bytes


@dataclass
class Reply:
    ok: Sample | None
    err: _ReplyErr | None = None
    replier_id: str | None = None  # the answering session, as zenoh names it


class _Delivery:
    """One subscriber's callback, fed in order from its own thread."""

    def __init__(self, name: str, callback: Callable[[Any], None]) -> None:
        self._callback = callback
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=f"loopback-{name}", daemon=True)
        self._thread.start()

    def push(self, item: Any) -> None:
        self._queue.put(item)

    def close(self) -> None:
        self._queue.put(_STOP)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            try:
                self._callback(item)
            except Exception:  # zenoh prints and swallows a callback's exception: so do we
                import logging

                logging.getLogger("cellrt.bus.loopback").exception("callback failed")


_STOP = object()


class Query:
    """A query as a queryable sees it; replies go straight to the asking get."""

    def __init__(self, key: str, payload: _Bytes | None, attachment: _Bytes | None, get: _PendingGet,
                 replier: str) -> None:
        self.key_expr = key
        self._replier = replier
        self.payload = payload
        self.attachment = attachment
        self._get = get
        self._dropped = False

    def reply(self, key: str, payload: Any, *, encoding: Any = None, attachment: Any = None) -> None:
        self._get.deliver(Reply(ok=Sample(str(key), _zbytes(payload), _zbytes(attachment)),  # type: ignore[arg-type]
                                replier_id=self._replier))

    def reply_err(self, payload: Any, *, encoding: Any = None) -> None:
        self._get.deliver(Reply(ok=None, err=_ReplyErr(_zbytes(payload)), replier_id=self._replier))  # type: ignore[arg-type]

    def drop(self) -> None:
        if not self._dropped:
            self._dropped = True
            self._get.answered()


class _PendingGet:
    """One session.get in flight: counts the queryables still to answer, ends once."""

    def __init__(self, handler: Any, waiting: int, timeout_s: float) -> None:
        self._on_reply = getattr(handler, "callback", handler)
        self._on_done = getattr(handler, "drop", None)
        self._lock = threading.Lock()
        self._waiting = waiting
        self._ended = False
        self._timer = threading.Timer(timeout_s, self.end)
        self._timer.daemon = True
        self._timer.start()
        if waiting == 0:
            self.end()

    def deliver(self, reply: Reply) -> None:
        with self._lock:
            if self._ended:
                return
        self._on_reply(reply)

    def answered(self) -> None:
        with self._lock:
            self._waiting -= 1
            last = self._waiting <= 0
        if last:
            self.end()

    def end(self) -> None:
        with self._lock:
            if self._ended:
                return
            self._ended = True
        self._timer.cancel()
        if self._on_done is not None:
            self._on_done()


class _Declared:
    """A subscriber, queryable, publisher or token: `undeclare()` removes it from the hub."""

    def __init__(self, undeclare: Callable[[], None]) -> None:
        self._undeclare = undeclare
        self._done = False

    def undeclare(self) -> None:
        if not self._done:
            self._done = True
            self._undeclare()


class LoopbackHub:
    """The in-process network: every LoopbackSession on it sees every other one."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._ids = itertools.count()
        self._subs: dict[int, tuple[str, _Delivery]] = {}
        self._queryables: dict[int, tuple[str, Callable[[Query], None], str]] = {}
        self._tokens: dict[int, str] = {}
        self._alive_subs: dict[int, tuple[str, _Delivery]] = {}
        self.puts = 0

    def session(self) -> LoopbackSession:
        return LoopbackSession(self, f"loopback-{next(self._ids)}")

    # --- data ---------------------------------------------------------------------

    def put(self, key: str, payload: Any, attachment: Any) -> None:
        sample = Sample(key, _zbytes(payload), _zbytes(attachment))  # type: ignore[arg-type]
        with self._lock:
            self.puts += 1
            targets = [d for pattern, d in self._subs.values() if key_matches(pattern, key)]
        for d in targets:
            d.push(sample)

    def subscribe(self, key: str, callback: Callable[[Sample], None]) -> _Declared:
        i = next(self._ids)
        d = _Delivery(key, callback)
        with self._lock:
            self._subs[i] = (key, d)

        def undeclare() -> None:
            with self._lock:
                self._subs.pop(i, None)
            d.close()

        return _Declared(undeclare)

    def queryable(self, key: str, callback: Callable[[Query], None], owner: str) -> _Declared:
        i = next(self._ids)
        with self._lock:
            self._queryables[i] = (key, callback, owner)

        def undeclare() -> None:
            with self._lock:
                self._queryables.pop(i, None)

        return _Declared(undeclare)

    def get(self, key: str, handler: Any, payload: Any, attachment: Any, timeout_s: float) -> None:
        with self._lock:
            targets = [(cb, owner) for pattern, cb, owner in self._queryables.values()
                       if key_matches(pattern, key) or key_matches(key, pattern)]
        pending = _PendingGet(handler, len(targets), timeout_s)
        for cb, owner in targets:
            q = Query(key, _zbytes(payload), _zbytes(attachment), pending, owner)
            # Each queryable hears the query on a thread of its own, as with zenoh's receive threads.
            threading.Thread(target=cb, args=(q,), name="loopback-query", daemon=True).start()

    # --- liveliness -----------------------------------------------------------------

    def declare_token(self, key: str) -> _Declared:
        i = next(self._ids)
        with self._lock:
            self._tokens[i] = key
            targets = [d for pattern, d in self._alive_subs.values() if key_matches(pattern, key)]
        for d in targets:
            d.push(Sample(key, _Bytes(b""), None, zenoh.SampleKind.PUT))

        def undeclare() -> None:
            with self._lock:
                gone = self._tokens.pop(i, None)
                still = gone is not None and gone in self._tokens.values()
                subs = [d for pattern, d in self._alive_subs.values() if gone and key_matches(pattern, gone)]
            if gone is not None and not still:
                for d in subs:
                    d.push(Sample(gone, _Bytes(b""), None, zenoh.SampleKind.DELETE))

        return _Declared(undeclare)

    def tokens(self, pattern: str) -> list[str]:
        with self._lock:
            return sorted({k for k in self._tokens.values() if key_matches(pattern, k)})

    def watch_tokens(self, key: str, callback: Callable[[Sample], None], history: bool) -> _Declared:
        i = next(self._ids)
        d = _Delivery(f"alive-{key}", callback)
        with self._lock:
            self._alive_subs[i] = (key, d)
            present = self.tokens(key) if history else []
        for k in present:
            d.push(Sample(k, _Bytes(b""), None, zenoh.SampleKind.PUT))

        def undeclare() -> None:
            with self._lock:
                self._alive_subs.pop(i, None)
            d.close()

        return _Declared(undeclare)


class _Publisher(_Declared):
    def __init__(self, hub: LoopbackHub, key: str) -> None:
        super().__init__(lambda: None)
        self._hub, self._key = hub, key

    def put(self, payload: Any, *, attachment: Any = None, encoding: Any = None) -> None:
        self._hub.put(self._key, payload, attachment)


class _Liveliness:
    def __init__(self, session: LoopbackSession) -> None:
        self._s = session

    def declare_token(self, key: str) -> _Declared:
        return self._s._track(self._s.hub.declare_token(str(key)))

    def get(self, key: str, timeout: float = 1.0) -> Iterator[Reply]:
        return iter([Reply(ok=Sample(k, _Bytes(b""), None)) for k in self._s.hub.tokens(str(key))])

    def declare_subscriber(self, key: str, callback: Callable[[Sample], None], history: bool = False) -> _Declared:
        return self._s._track(self._s.hub.watch_tokens(str(key), callback, history))


class LoopbackSession:
    """The subset of zenoh.Session that `Bus` uses, on a LoopbackHub."""

    def __init__(self, hub: LoopbackHub, session_id: str) -> None:
        self.hub = hub
        self.session_id = session_id
        self._declared: list[_Declared] = []
        self._lock = threading.Lock()
        self._closed = False

    def _track(self, d: _Declared) -> _Declared:
        with self._lock:
            self._declared.append(d)
        return d

    def declare_publisher(self, key: str, **_: Any) -> _Publisher:
        return self._track(_Publisher(self.hub, str(key)))  # type: ignore[return-value]

    def declare_subscriber(self, key: str, callback: Callable[[Sample], None], **_: Any) -> _Declared:
        return self._track(self.hub.subscribe(str(key), callback))

    def declare_queryable(self, key: str, callback: Callable[[Query], None], **_: Any) -> _Declared:
        return self._track(self.hub.queryable(str(key), callback, self.session_id))

    def put(self, key: str, payload: Any, *, attachment: Any = None, **_: Any) -> None:
        self.hub.put(str(key), payload, attachment)

    def get(self, key: str, handler: Any, *, payload: Any = None, attachment: Any = None, timeout: float = 10.0,
            **_: Any) -> None:
        self.hub.get(str(key), handler, payload, attachment, timeout)

    def liveliness(self) -> _Liveliness:
        return _Liveliness(self)

    def is_closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Like a process leaving the network: its tokens vanish, its subscriptions end."""
        with self._lock:
            declared, self._declared = self._declared, []
            self._closed = True
        for d in reversed(declared):
            d.undeclare()


class LoopbackBus(Bus):
    """A `Bus` on a LoopbackHub instead of a zenoh router; everything above the transport is Bus's."""

    def __init__(self, hub: LoopbackHub, cell_id: str, node: str) -> None:
        # No CPU wake-latency request: nothing here crosses a process.
        super().__init__(BusConfig.client("tcp/127.0.0.1:1", wake_latency_us=None), cell_id, node)
        self.hub = hub

    def open(self) -> LoopbackBus:
        self._session = self.hub.session()  # type: ignore[assignment]
        return self

    def crash(self) -> None:
        """The node dies without closing anything: its tokens and subscriptions vanish at once."""
        session, self._session = self._session, None
        if session is not None:
            session.close()


def wait_until(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.005) -> bool:
    """Poll `predicate` until it holds or `timeout_s` passes (for tests on the loopback bus)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()

"""The cell's bus: zenoh sessions, typed publish/subscribe, commands with deadlines, liveliness.

Topology: one *router* session listens (by default on tcp/127.0.0.1:7447, loopback
only) and every node (runtime, drivers, recorder, operator) connects to it as a
*client*. Peers in zenoh 1.x do not forward for each other, and we turn off
multicast and gossip scouting so nothing is discovered, or exposed, beyond the
endpoints named in the config. Failing to reach the router is an error, never a
silently empty session.

Messages travel as JSON (cellrt.messages) with the message type's name in the
sample's attachment, so the recorder writes them with their JSON Schema and a
receiver decodes them with their type (and refuses a malformed one).

Every session is closed: zenoh keeps a process alive forever if a session with a
callback is left open at exit, so `Bus` is a context manager, closing is
idempotent and an atexit hook closes any session still open.
"""

from __future__ import annotations

import atexit
import logging
import signal
import threading
import time
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, NamedTuple

import zenoh

from cellrt import messages as m
from cellrt import topics
from cellrt.bus import cpu_latency

# A Bus opens from a BusConfig: both are the bus's interface, imported from here (cellrt/bus/config.py
# holds the config's parsing and checks).
from cellrt.bus.config import BusConfig as BusConfig
from cellrt.bus.config import default_endpoint as default_endpoint
from cellrt.errors import BadInput, BusError

log = logging.getLogger("cellrt.bus.session")

JSON = zenoh.Encoding.APPLICATION_JSON

_open_sessions: weakref.WeakSet[Bus] = weakref.WeakSet()


class Received(NamedTuple):
    """One sample as it arrived: key, the type name it claimed, raw JSON payload, times.

    A NamedTuple: immutable, and about six times cheaper to make than a frozen dataclass; one is made
    per sample on zenoh's receive thread, the recorder's hot path."""

    key: str
    type_name: str
    payload: bytes
    recv_ns: int


_LIMITS_CACHED = 4096  # keys whose size limit a subscriber remembers


class Bus:
    """One node's session on the cell's bus."""

    def __init__(self, config: BusConfig, cell_id: str, node: str) -> None:
        self.cell_id = topics.check_cell_id(cell_id)
        self.node = topics.check_node(node)
        self.config = config
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[Any] = []
        self._lock = threading.Lock()
        self._wake: int | None = None
        self.decode_errors = 0
        self.oversize = 0  # samples refused for exceeding their topic's size limit
        self._oversize_logged = 0.0

    # --- lifecycle ---------------------------------------------------------------

    def open(self) -> Bus:
        try:
            self._session = zenoh.open(self.config.to_zenoh(self.node))
        except zenoh.ZError as e:
            first = str(e).split(" at ")[0]
            where = ", ".join(self.config.connect or self.config.listen)
            raise BusError(f"cannot open the bus ({self.config.mode} at {where}): {first}") from None
        self._wake = self.config.wake_latency_us
        cpu_latency.acquire(self._wake)
        _open_sessions.add(self)
        return self

    def close(self) -> None:
        with self._lock:
            session, self._session = self._session, None
            declared, self._declared = self._declared, []
            self._publishers.clear()
        if session is None:
            return
        cpu_latency.release(self._wake)
        for obj in reversed(declared):
            try:
                obj.undeclare()
            except Exception:  # already gone with a dead session: closing must still finish
                pass
        try:
            session.close()
        except Exception as e:
            log.debug("closing session: %s", e)

    def __enter__(self) -> Bus:
        return self.open() if self._session is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise BusError(f"the bus session of {self.node} is not open")
        return self._session

    def _keep(self, obj: Any) -> Any:
        with self._lock:
            self._declared.append(obj)
        return obj

    def key(self, topic: topics.Topic) -> str:
        return topic.key(self.cell_id)

    # --- publish / subscribe -------------------------------------------------------

    def publish(self, key: str | topics.Topic, msg: m.Message) -> None:
        k = self.key(key) if isinstance(key, topics.Topic) else key
        payload = m.encode(msg)
        pub = self._publishers.get(k)
        if pub is None:
            # BLOCK, not zenoh's default DROP: a burst must not silently lose log records. It only
            # waits when the network queue is full; the recorder's own queue never pushes back.
            pub = self._publishers[k] = self._keep(
                self.session.declare_publisher(k, encoding=JSON, congestion_control=zenoh.CongestionControl.BLOCK)
            )
        pub.put(payload, attachment=type(msg).__name__.encode())

    def subscribe_raw(self, key: str, callback: Callable[[Received], None]) -> zenoh.Subscriber:
        """Every sample under `key`, undecoded (the recorder wants the bytes as they came)."""

        limits: dict[str, int] = {}  # size limit per key seen: a table scan once per key, not per sample

        def on_sample(sample: zenoh.Sample) -> None:
            k = str(sample.key_expr)
            limit = limits.get(k)
            if limit is None:
                limit = topics.max_bytes_for_key(k)
                if len(limits) < _LIMITS_CACHED:  # bounded: a flood of new keys must not grow it without end
                    limits[k] = limit
            payload = sample.payload  # each access of sample.payload makes a new wrapper: one for both uses
            size = len(payload)
            if size > limit:  # refused before it is copied or decoded: one huge sample cannot take our memory
                self.oversize += 1
                now = time.monotonic()
                if now - self._oversize_logged > 1.0:
                    self._oversize_logged = now
                    log.error("refused a %d-byte sample on %s (limit %d bytes); %d refused so far", size, k, limit,
                              self.oversize)
                return
            att = sample.attachment
            try:
                callback(Received(k, att.to_bytes().decode(errors="replace") if att is not None else "",
                                  payload.to_bytes(), time.time_ns()))
            except Exception:  # zenoh would print and swallow it; log it with our name instead
                log.exception("subscriber callback on %s failed", key)

        return self._keep(self.session.declare_subscriber(key, on_sample))

    def subscribe(
        self,
        key: str | topics.Topic,
        cls: type[m.Message],
        callback: Callable[[m.Message, str], None],
    ) -> zenoh.Subscriber:
        """Typed messages under `key`; a malformed one is counted and logged, never delivered."""
        k = self.key(key) if isinstance(key, topics.Topic) else key

        def on_raw(r: Received) -> None:
            try:
                msg = m.decode(r.payload, cls, where=r.key)
            except BadInput as e:
                self.decode_errors += 1
                log.warning("dropped a malformed message: %s", e)
                return
            callback(msg, r.key)

        return self.subscribe_raw(k, on_raw)

    # --- commands ------------------------------------------------------------------

    def request(
        self,
        node: str,
        cmd: m.Command,
        timeout_s: float | None = None,
        cancel: threading.Event | None = None,
    ) -> m.Reply:
        """Send a command to a node and wait for its reply, at most until the command's deadline.

        `cancel` ends the wait early (the runtime sets it on a fault, so it never waits out
        a long motion's deadline on a device that has died).
        """
        key = topics.command_key(self.cell_id, node)
        if timeout_s is None:
            timeout_s = max(0.001, (cmd.deadline_ns - time.time_ns()) / 1e9)
        finished = threading.Event()
        replies: list[zenoh.Reply] = []

        # Every reply, unconsolidated, and the wait lasts until the query ends (every queryable on
        # the key has answered or the timeout passed): a second responder on a command key is an
        # impostor or a misconfiguration, never something to pick from (zenoh's default
        # consolidation would keep whichever reply came last).
        self.session.get(
            key,
            zenoh.handlers.Callback(replies.append, finished.set),
            payload=m.encode(cmd),
            attachment=b"Command",
            encoding=JSON,
            timeout=timeout_s,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        t0 = time.monotonic()
        limit = t0 + timeout_s + 1.0  # zenoh ends the query at timeout_s; this is a backstop
        while not finished.wait(0.02 if cancel is not None else 0.25):
            if cancel is not None and cancel.is_set():
                raise BusError(f"gave up waiting for {node} to {cmd.action!r}: cancelled")
            if time.monotonic() > limit:
                break
        got = list(replies)
        answers = [r for r in got if r.ok is not None]
        if len(answers) > 1:
            who = ", ".join(_replier(r) for r in answers)
            raise BusError(f"{len(answers)} replies from {node} to {cmd.action!r} (responders {who}): "
                           f"more than one process answers on {key}")
        errors = [r.err.payload.to_bytes().decode(errors="replace") for r in got if r.ok is None]
        if answers:
            reply = answers[0]
            if str(reply.ok.key_expr) != key:
                raise BadInput(f"reply from {node}", f"answers on {reply.ok.key_expr}, asked on {key}")
            rep = m.decode(reply.ok.payload.to_bytes(), m.Reply, where=f"reply from {node}")
            if rep.job_id != cmd.job_id or rep.seq != cmd.seq:
                raise BadInput(f"reply from {node}", f"answers job {rep.job_id} #{rep.seq}, asked {cmd.job_id} #{cmd.seq}")
            return rep
        detail = f": {errors[0]}" if errors else ""
        waited = time.monotonic() - t0
        if waited < timeout_s - 0.05:
            raise BusError(f"no reply from {node} to {cmd.action!r}: the query ended after {waited:.2f} s (is {node} running?){detail}")
        raise BusError(f"no reply from {node} to {cmd.action!r} within {timeout_s:.2f} s{detail}")

    def serve(self, node: str, handler: Callable[[m.Command], m.Reply | None], *, threaded: bool = True) -> Any:
        """Answer commands sent to `node`.

        The handler gets a validated Command and returns its Reply. With
        `threaded`, each command is handled on its own thread so a long motion
        does not block zenoh's receive thread (and a `stop` can arrive meanwhile).
        A malformed command is answered `refused` with the reason.
        """
        key = topics.command_key(self.cell_id, node)

        def answer(query: zenoh.Query, reply: m.Reply) -> None:
            try:
                query.reply(key, m.encode(reply), encoding=JSON, attachment=b"Reply")
            finally:
                query.drop()

        def handle(query: zenoh.Query) -> None:
            payload = query.payload
            try:
                cmd = m.decode(payload.to_bytes() if payload is not None else b"", m.Command, where=key)
            except BadInput as e:
                answer(query, m.Reply(job_id="?", seq=0, status="refused", reason=str(e)))
                return
            try:
                rep = handler(cmd)
            except Exception as e:  # a handler bug must still answer, or the caller waits out its deadline
                log.exception("command %s failed", cmd.action)
                rep = m.Reply(job_id=cmd.job_id, seq=cmd.seq, status="failed", reason=f"{type(e).__name__}: {e}")
            if rep is not None:
                answer(query, rep)

        def on_query(query: zenoh.Query) -> None:
            if threaded:
                threading.Thread(target=handle, args=(query,), name=f"cmd-{node}", daemon=True).start()
            else:
                handle(query)

        return self._keep(self.session.declare_queryable(key, on_query))

    # --- liveliness ------------------------------------------------------------------

    def declare_alive(self) -> zenoh.LivelinessToken:
        return self._keep(self.session.liveliness().declare_token(topics.alive_key(self.cell_id, self.node)))

    def alive_nodes(self, timeout_s: float = 0.5) -> set[str]:
        replies = self.session.liveliness().get(topics.alive_root(self.cell_id), timeout=timeout_s)
        return {topics.node_of_alive_key(str(r.ok.key_expr)) for r in replies if r.ok is not None}

    def watch_alive(self, callback: Callable[[str, bool], None]) -> zenoh.Subscriber:
        """Call back (node, alive) when a node's token appears or vanishes (present ones reported first)."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(topics.node_of_alive_key(str(sample.key_expr)), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback failed")

        sub = self.session.liveliness().declare_subscriber(topics.alive_root(self.cell_id), on_sample, history=True)
        return self._keep(sub)

    def wait_for(self, nodes: set[str] | list[str], timeout_s: float) -> set[str]:
        """Wait until every node in `nodes` is alive; returns the ones still missing at the timeout."""
        want = set(nodes)
        deadline = time.monotonic() + timeout_s
        while True:
            missing = want - self.alive_nodes(timeout_s=0.3)
            if not missing or time.monotonic() >= deadline:
                return missing
            time.sleep(0.05)


    def wait_gone(self, nodes: set[str] | list[str], timeout_s: float) -> set[str]:
        """Wait until none of `nodes` is alive; returns the ones still alive at the timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = set(nodes) & self.alive_nodes(timeout_s=0.2)
            if not left or time.monotonic() >= deadline:
                return left
            time.sleep(0.05)


class LivenessWatch:
    """Tracks which nodes are alive and fires a callback when one that must stay alive vanishes."""

    def __init__(self, bus: Bus, on_lost: Callable[[str], None] | None = None) -> None:
        self.alive: set[str] = set()
        self.lost: list[tuple[str, int]] = []
        self._cond = threading.Condition()
        self._on_lost = on_lost
        bus.watch_alive(self._changed)

    def _changed(self, node: str, alive: bool) -> None:
        with self._cond:
            if alive:
                self.alive.add(node)
            else:
                self.alive.discard(node)
                self.lost.append((node, time.time_ns()))
            self._cond.notify_all()
        if not alive and self._on_lost is not None:
            self._on_lost(node)

    def wait(self, predicate: Callable[[set[str]], bool], timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.alive), timeout=timeout_s)


def _replier(reply: zenoh.Reply) -> str:
    """Who answered: the zenoh session id of the replying process (the router knows its identity)."""
    rid = getattr(reply, "replier_id", None)
    return f"session {rid}" if rid is not None else "an unidentified session"


def _close_all() -> None:
    for bus in list(_open_sessions):
        bus.close()


atexit.register(_close_all)


@contextmanager
def terminate_on_signals() -> Iterator[threading.Event]:
    """Turn SIGTERM/SIGINT/SIGHUP, and the end of the launcher's lifeline (cellrt/bus/lifeline.py: the
    launcher asks us to stop, or died), into a set Event so a node's main loop ends and closes its session."""
    from cellrt.bus import lifeline

    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
    lifeline.watch(stop.set)
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def run_router(endpoint: str, stop: threading.Event, config: BusConfig | None = None) -> None:
    """The cell's hub: a zenoh router that forwards between the nodes, until `stop` is set."""
    cfg = config or BusConfig.router(endpoint)
    with Bus(cfg, "router", "router") as bus:
        log.info("bus router listening on %s", ", ".join(cfg.listen))
        stop.wait()
        # Stopped while nodes are still on the bus (the launcher died and every child is stopping at
        # once): they need the hub to finish (a driver's last states reach the recorder through it).
        deadline = time.monotonic() + ROUTER_LINGER_S
        while time.monotonic() < deadline:
            try:
                replies = list(bus.session.liveliness().get(f"{topics.ROOT}/*/alive/*", timeout=0.2))
            except Exception:
                break
            if not any(r.ok is not None for r in replies):
                break
            time.sleep(0.05)


ROUTER_LINGER_S = 1.8  # below the lifeline's backstop (cellrt/bus/lifeline.py: ORPHAN_EXIT_S)

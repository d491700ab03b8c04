"""`cellrt live`: the cell's bus in Foxglove, live, and with `--operator` the operator's buttons.

Every bus sample goes to a Foxglove WebSocket channel with the log's topic and schema (so one
layout, docs/foxglove-layout.json, works on the live bridge and on a log file alike), plus the
Foxglove extras of cellrt/logs/foxglove.py (the strip in 3D against its target, a readable log).

With `--operator` the bridge also joins the bus as the operator (with the operator's credentials:
only a bridge that holds the operator's role can ask anything of the job) and offers
four Foxglove WebSocket services: `cellrt/pause`, `cellrt/resume`, `cellrt/abort` and
`cellrt/confirm`. A call is a JSON request (`reason`, optional `job_id`, `who`, and for confirm
`answer`); it becomes one `Operator` request on the bus, marked `via: foxglove`, exactly what
`cellrt ctl` sends. What the runtime did with it comes back as an `OperatorEvent`, on its own
channel and in the log panel. Nothing a client sends is executed or opened: the payload is decoded
into a typed request of bounded size, or refused.
"""

from __future__ import annotations

import contextlib
import json
import sys
import threading
from typing import TYPE_CHECKING, Annotated, Any

import msgspec
from msgspec import Meta

from cellrt import messages as m
from cellrt import topics
from cellrt.errors import BadInput, CellrtError
from cellrt.logs.foxglove import ChannelSpec, FoxgloveMapper, channel_spec

if TYPE_CHECKING:
    import argparse

SERVICE_PREFIX = "cellrt/"
ACTIONS = ("pause", "resume", "abort", "confirm")
MAX_REQUEST_BYTES = 4096


class ServiceCall(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """What a Foxglove client may send to an operator service."""

    reason: Annotated[str, Meta(max_length=500)] = ""
    job_id: Annotated[str, Meta(max_length=128)] = ""
    who: Annotated[str, Meta(max_length=128)] = ""
    answer: bool | None = None  # confirm only: yes or no to the runtime's question


_call_decoder = msgspec.json.Decoder(ServiceCall)

REQUEST_SCHEMA: dict[str, Any] = {
    "title": "cellrt.OperatorCall", "type": "object", "additionalProperties": False,
    "properties": {
        "reason": {"type": "string", "maxLength": 500, "description": "recorded with the request"},
        "job_id": {"type": "string", "description": "only this job (default: the job on the cell)"},
        "who": {"type": "string", "description": "the operator's name, for the record"},
        "answer": {"type": "boolean", "description": "confirm: the answer to the runtime's question"},
    },
}
RESPONSE_SCHEMA: dict[str, Any] = {
    "title": "cellrt.OperatorCallResult", "type": "object",
    "properties": {"sent": {"type": "string"}, "cell_id": {"type": "string"}, "job_id": {"type": "string"}},
    "required": ["sent", "cell_id"],
}


def operator_request(action: str, payload: bytes, client: str) -> m.Operator:
    """A service call's payload -> the Operator request it stands for; BadInput when malformed."""
    if action not in ACTIONS:
        raise BadInput("service", f"unknown operator service {action!r}")
    if len(payload) > MAX_REQUEST_BYTES:
        raise BadInput(f"{SERVICE_PREFIX}{action}", f"request of {len(payload)} bytes (at most {MAX_REQUEST_BYTES})")
    try:
        call = _call_decoder.decode(payload or b"{}")
    except (msgspec.ValidationError, msgspec.DecodeError) as e:
        raise BadInput(f"{SERVICE_PREFIX}{action}", f"invalid request: {e}") from None
    if action == "confirm" and call.answer is None:
        raise BadInput(f"{SERVICE_PREFIX}confirm", "needs an answer: {\"answer\": true} or false")
    if action != "confirm" and call.answer is not None:
        raise BadInput(f"{SERVICE_PREFIX}{action}", "takes no answer (only confirm does)")
    return m.Operator(action=action, job_id=call.job_id, reason=call.reason, who=call.who or client, via="foxglove",
                      answer=call.answer)


class LiveBridge:
    """Bus samples -> Foxglove channels: the log's channels and schemas, plus the extras."""

    def __init__(self, foxglove: Any, context: Any = None) -> None:
        self._fg = foxglove
        self._context = context
        self._channels: dict[tuple[str, str], Any] = {}
        self._lock = threading.Lock()
        self.mapper = FoxgloveMapper()
        self.forwarded = 0

    def _channel(self, spec: ChannelSpec) -> Any:
        with self._lock:  # samples arrive on zenoh's threads
            ch = self._channels.get((spec.topic, spec.schema_name))
            if ch is None:
                schema = self._fg.Schema(name=spec.schema_name, encoding="jsonschema", data=spec.schema)
                ch = self._fg.Channel(spec.topic, schema=schema, message_encoding=spec.message_encoding,
                                      context=self._context)
                self._channels[(spec.topic, spec.schema_name)] = ch
            return ch

    def on_sample(self, r: Any) -> None:
        type_name = r.type_name or getattr(topics.type_for_key(r.key), "__name__", "Unknown")
        self._channel(channel_spec(r.key, type_name)).log(r.payload, log_time=r.recv_ns)
        for fm in self.mapper.map(r.key, type_name, r.payload, r.recv_ns):
            self._channel(channel_spec(fm.topic, fm.schema_name)).log(fm.data, log_time=r.recv_ns)
        self.forwarded += 1


def operator_services(foxglove: Any, bus: Any, cell_id: str) -> list[Any]:
    """The four operator services; each call publishes one Operator request on the bus."""
    schema = foxglove.ServiceSchema(
        "cellrt.OperatorCall",
        request=foxglove.MessageSchema(encoding="json", schema=foxglove.Schema(
            name="cellrt.OperatorCall", encoding="jsonschema", data=json.dumps(REQUEST_SCHEMA).encode())),
        response=foxglove.MessageSchema(encoding="json", schema=foxglove.Schema(
            name="cellrt.OperatorCallResult", encoding="jsonschema", data=json.dumps(RESPONSE_SCHEMA).encode())),
    )

    # Who is on the bus, kept current by the liveliness tokens: a call checks it without a query.
    alive: set[str] = set()

    def on_alive(node: str, up: bool) -> None:
        (alive.add if up else alive.discard)(node)

    bus.watch_alive(on_alive)

    def handler_for(action: str):
        def handle(req: Any) -> bytes:
            # An exception here is sent to the client as the call's error message (one line).
            msg = operator_request(action, bytes(req.payload), f"foxglove client {req.client_id}")
            if topics.RUNTIME not in alive:
                raise CellrtError(f"no job is running on cell {cell_id}")
            bus.publish(topics.OPERATOR_REQUEST, msg)
            sys.stderr.write(f"cellrt live: {action} sent for {msg.who}" + (f": {msg.reason}" if msg.reason else "")
                             + "\n")
            return json.dumps({"sent": action, "cell_id": cell_id, "job_id": msg.job_id}).encode()

        return handle

    return [foxglove.Service(f"{SERVICE_PREFIX}{a}", schema=schema, handler=handler_for(a)) for a in ACTIONS]


def live(args: argparse.Namespace) -> int:
    """`cellrt live`: serve the cell's bus to Foxglove until Ctrl-C / SIGTERM."""
    try:
        import foxglove
    except ImportError:
        raise CellrtError("needs foxglove-sdk, which is not installed: pip install 'cellrt[live]'") from None
    from cellrt.bus.session import Bus, terminate_on_signals
    from cellrt.cli.bus_commands import bus_config

    if not 0 <= args.port <= 65535:
        raise BadInput("--port", f"{args.port} is not a port number")
    operator = bool(getattr(args, "operator", False))
    # Two identities on a secured bus (the cell's runtime directory or --bus-config): the viewer
    # hears the cell and may say nothing; the operator may only ask (operator/request) and see who
    # is alive. With --operator the bridge holds both sessions, each with its own credentials.
    config = bus_config(args, node="viewer")
    config.to_zenoh("live")  # a config it cannot honour is bad input before anything is served
    op_config = bus_config(args, node=topics.OPERATOR) if operator else None
    if op_config is not None:
        op_config.to_zenoh(topics.OPERATOR)
    bridge = LiveBridge(foxglove)
    with terminate_on_signals() as stop, Bus(config, args.cell_id, "live") as bus, \
            (Bus(op_config, args.cell_id, topics.OPERATOR) if op_config is not None else contextlib.nullcontext()) as op:
        kw: dict[str, Any] = {}
        if op is not None:
            kw = {"capabilities": [foxglove.Capability.Services], "supported_encodings": ["json"],
                  "services": operator_services(foxglove, op, args.cell_id)}
        try:
            server = foxglove.start_server(name=f"cellrt {args.cell_id}", host=args.host, port=args.port, **kw)
        except Exception as e:  # the SDK raises its own error types (address in use, bad host)
            raise CellrtError(f"cannot serve on {args.host}:{args.port}: {e}") from None
        try:
            bus.subscribe_raw(topics.cell_root(args.cell_id), bridge.on_sample)
            sys.stderr.write(f"cellrt live: serving cell {args.cell_id} on ws://{args.host}:{server.port} "
                             + ("with the operator services pause, resume, abort, confirm " if operator else "")
                             + "(open it in Foxglove: Open connection > Foxglove WebSocket)\n")
            sys.stderr.flush()
            stop.wait()
        finally:
            server.stop()
    sys.stderr.write(f"cellrt live: stopped after {bridge.forwarded} samples\n")
    return 0

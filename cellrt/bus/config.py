"""How a node joins the cell's bus: `BusConfig` (endpoints, extra zenoh settings, the CPU wake
request) from a command line, a cell file or defaults, checked before any session opens.

A typo in an endpoint, a TLS setting on a plain tcp/ endpoint or a certificate that is not there
is bad input naming the file and the key (exit 2), never a session that fails to open later or,
worse, opens without the protection that was asked for. `cellrt.bus.session.Bus` opens a session from it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from cellrt.bus import cpu_latency
from cellrt.errors import BadInput

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENDPOINT_ENV = "CELLRT_BUS"
def default_endpoint() -> str:
    return os.environ.get(ENDPOINT_ENV, DEFAULT_ENDPOINT)


@dataclass
class BusConfig:
    """What a node needs to join the cell's bus.

    `zenoh` holds extra zenoh settings (JSON5 paths -> values) for multi-host cells:
    TLS endpoints, certificates, access control. They are applied last. A `{node}` in a
    string value becomes the node's name when its session opens, so one cell file can
    name every node's own certificate (docs/security.md).
    """

    mode: str = "client"  # "client" for nodes, "router" for the hub
    connect: list[str] = field(default_factory=lambda: [default_endpoint()])
    listen: list[str] = field(default_factory=list)
    lease_ms: int = 1000
    connect_timeout_ms: int = 3000
    zenoh: dict[str, Any] = field(default_factory=dict)
    # The CPU wake-up latency (us) requested while the session is open; None asks for nothing
    # (cellrt/bus/cpu_latency.py says why a bus round trip depends on it).
    wake_latency_us: int | None = field(default_factory=cpu_latency.default_request)
    source: str = ""  # the cell file this came from: every error about it names the file

    @classmethod
    def router(cls, endpoint: str | None = None, **kw: Any) -> BusConfig:
        return cls(mode="router", connect=[], listen=[endpoint or default_endpoint()], **kw)

    @classmethod
    def client(cls, endpoint: str | None = None, **kw: Any) -> BusConfig:
        return cls(mode="client", connect=[endpoint or default_endpoint()], **kw)

    @classmethod
    def given(cls, endpoint: str | None, path: str | Path | None, role: str = "client") -> BusConfig:
        """What a process's `--bus ENDPOINT` / `--bus-config FILE` say; the file wins (its
        endpoint, credentials and rules are the cell's, and nothing of it is dropped)."""
        if path:
            return cls.from_file(path, role=role)
        return cls.router(endpoint) if role == "router" else cls.client(endpoint)

    @classmethod
    def from_file(cls, path: str | Path, role: str = "client") -> BusConfig:
        """A cell config file (JSON5): {router: "tcp/host:port", listen, lease_ms, connect_timeout_ms,
        zenoh: {...}, zenoh_router: {...}, zenoh_client: {...}}; relative certificate paths are
        relative to the file."""
        import json5

        p = Path(path)
        try:
            text = p.read_text()
            try:  # the launcher writes plain JSON: parse it fast; a person's file is JSON5
                raw = json.loads(text)
            except ValueError:
                raw = json5.loads(text)
        except FileNotFoundError:
            raise BadInput(str(p), "bus config file not found") from None
        except ValueError as e:
            raise BadInput(str(p), f"not valid JSON5: {e}") from None
        # A directory or an unreadable file, and nesting deep enough to exhaust the parser's
        # recursion, are bad input like any other (tests/bad_inputs), not a traceback.
        except OSError as e:
            raise BadInput(str(p), f"cannot read the bus config: {e.strerror or e}") from None
        except RecursionError:
            raise BadInput(str(p), "not valid JSON5: nested too deeply") from None
        return cls.from_dict(raw, role=role, where=str(p), base_dir=p.parent)

    @classmethod
    def from_dict(
        cls, raw: Any, role: str = "client", where: str = "bus config", base_dir: Path | None = None
    ) -> BusConfig:
        if not isinstance(raw, dict):
            raise BadInput(where, "expected an object at the top level")
        known = {
            "router",
            "listen",
            "lease_ms",
            "connect_timeout_ms",
            "cpu_wake_latency_us",
            "zenoh",
            "zenoh_router",
            "zenoh_client",
        }
        unknown = sorted(set(raw) - known)
        if unknown:
            raise BadInput(where, f"unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
        router = raw.get("router", DEFAULT_ENDPOINT)
        if not isinstance(router, str) or "/" not in router:
            raise BadInput(f"{where}: router", f"expected an endpoint like 'tcp/127.0.0.1:7447', got {router!r}")
        _check_endpoint(router, f"{where}: router")
        listen = raw.get("listen", [router])
        if not isinstance(listen, list) or not all(isinstance(x, str) for x in listen):
            raise BadInput(f"{where}: listen", "expected a list of endpoint strings")
        if role == "router" and not listen:  # a router with nowhere to listen cannot start
            raise BadInput(f"{where}: listen", "the router needs at least one endpoint to listen on")
        for i, ep in enumerate(listen):
            _check_endpoint(ep, f"{where}: listen[{i}]", listen=True)
        for key in ("lease_ms", "connect_timeout_ms"):
            v = raw.get(key, 1000 if key == "lease_ms" else 3000)
            if not isinstance(v, int) or isinstance(v, bool) or not 100 <= v <= 60_000:
                raise BadInput(f"{where}: {key}", f"expected an integer from 100 to 60000 (ms), got {v!r}")
        wake = raw["cpu_wake_latency_us"] if "cpu_wake_latency_us" in raw else cpu_latency.default_request()
        if wake is not None and (not isinstance(wake, int) or isinstance(wake, bool) or not 0 <= wake <= 10_000):
            raise BadInput(
                f"{where}: cpu_wake_latency_us", f"expected an integer from 0 to 10000 (us) or null, got {wake!r}"
            )
        # `zenoh` applies to every role; `zenoh_router` / `zenoh_client` only to that role (the
        # router's access_control must not be applied by the nodes, nor their certificates by it).
        extra: dict[str, Any] = {}
        for key in ("zenoh", f"zenoh_{'router' if role == 'router' else 'client'}"):
            part = raw.get(key, {})
            if not isinstance(part, dict):
                raise BadInput(f"{where}: {key}", "expected an object of zenoh settings (JSON5 paths -> values)")
            for path, value in part.items():
                extra[path] = _resolve_file(value, path, base_dir)
        _check_honoured(extra, listen if role == "router" else [router], where)
        common = dict(
            lease_ms=raw.get("lease_ms", 1000),
            connect_timeout_ms=raw.get("connect_timeout_ms", 3000),
            zenoh=extra,
            wake_latency_us=wake,
            source=where,
        )
        if role == "router":
            return cls(mode="router", connect=[], listen=listen, **common)
        return cls(mode="client", connect=[router], **common)

    def to_zenoh(self, node: str = "") -> zenoh.Config:
        where = self.source or "bus config"
        c = zenoh.Config()
        settings: dict[str, Any] = {
            "mode": self.mode,
            "scouting/multicast/enabled": False,
            "scouting/gossip/enabled": False,
            "transport/link/tx/lease": self.lease_ms,
            # Declare the link dead after lease/keep_alive silent intervals; 4 is zenoh's default ratio.
            "transport/link/tx/keep_alive": 4,
            "listen/endpoints": self.listen,
            "connect/endpoints": self.connect,
        }
        if self.mode == "client":
            settings["connect/timeout_ms"] = self.connect_timeout_ms
            settings["connect/exit_on_failure"] = True
        for key, value in self.zenoh.items():
            if isinstance(value, str) and "{node}" in value:
                value = value.replace("{node}", node or self.mode)
            # Name the missing certificate and its key here: zenoh itself only says it cannot open.
            if _is_file_key(key) and isinstance(value, str) and not Path(value).is_file():
                raise BadInput(f"{where}: zenoh.{key}", f"no such file: {value}")
            settings[key] = value
        for key, value in settings.items():
            try:
                c.insert_json5(key, json.dumps(value))
            except Exception as e:  # zenoh raises its own ZError with a long Rust message
                # Name the file and key the operator wrote, and drop zenoh's Rust source location.
                first = str(e).splitlines()[0].split(" at /")[0]
                name = f"zenoh.{key}" if key in self.zenoh else key
                raise BadInput(f"{where}: {name}", f"zenoh refused {value!r}: {first}") from None
        return c


def _check_honoured(extra: dict[str, Any], endpoints: list[str], where: str) -> None:
    """Settings the endpoints would silently ignore are bad input, never a quiet downgrade: TLS
    settings on a tcp/ endpoint, a user without a password."""
    tls = sorted(k for k in extra if k.startswith("transport/link/tls/"))
    plain = [ep for ep in endpoints if not ep.startswith(("tls/", "quic/"))]
    if tls and plain:
        raise BadInput(f"{where}: zenoh.{tls[0]}", f"TLS is configured but {plain[0]!r} is not a tls/ endpoint: "
                       "it would run without TLS")
    auth = "transport/auth/usrpwd/"
    if (auth + "user" in extra) != (auth + "password" in extra):
        raise BadInput(f"{where}: zenoh.{auth}user", "a user needs a password and a password a user")


# Zenoh settings whose value is a file (certificates, keys, password dictionaries).
_FILE_SUFFIXES = ("_certificate", "_private_key", "dictionary_file", "known_keys_file", "_key_file")
_PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws")


def _is_file_key(path: str) -> bool:
    return path.rsplit("/", 1)[-1].endswith(_FILE_SUFFIXES)


def _resolve_file(value: Any, path: str, base_dir: Path | None) -> Any:
    """A relative certificate path in a cell file is relative to that file, not to the cwd."""
    if base_dir is None or not _is_file_key(path) or not isinstance(value, str) or not value:
        return value
    p = Path(value)
    return value if p.is_absolute() else str(base_dir / p)


def _check_endpoint(ep: str, where: str, listen: bool = False) -> None:
    """`proto/host:port` (zenoh's own ?metadata / #config suffixes allowed): a typo is bad input,
    not a bus that fails to open (exit 1) with a message that names neither file nor key."""
    proto, _, rest = ep.partition("/")
    if proto == "unixsock-stream" and rest:
        return
    address = rest.split("?", 1)[0].split("#", 1)[0]
    host, _, port = address.rpartition(":")
    ok_port = port.isdigit() and (0 if listen else 1) <= int(port) <= 65535
    if proto not in _PROTOCOLS or not host or not ok_port:
        raise BadInput(
            where,
            f"expected an endpoint like 'tcp/127.0.0.1:7447' (protocols: {', '.join(_PROTOCOLS)}, "
            f"unixsock-stream), got {ep!r}",
        )

"""Socket helpers the protocol-level fakes share (the fake UR controller and the fake Vicon server)."""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Callable


def recv_exact(sock: socket.socket, n: int) -> bytes | None:
    """Exactly n bytes, or None when the peer closed or the socket failed."""
    buf = bytearray()
    while len(buf) < n:
        try:
            chunk = sock.recv(n - len(buf))
        except OSError:
            return None
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


def close_socket(sock: socket.socket) -> None:
    """Shut a client's socket down both ways and close it; a peer already gone is no error."""
    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_RDWR)
    with contextlib.suppress(OSError):
        sock.close()


def accept_loop(listener: socket.socket, stop: threading.Event, handler: Callable[[socket.socket, object], None]) -> None:
    """Accept until the listener closes or `stop` is set; each client gets its own thread."""
    while not stop.is_set():
        try:
            conn, peer = listener.accept()
        except OSError:
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        threading.Thread(target=handler, args=(conn, peer), daemon=True).start()


def serve_until(stop: threading.Event, server, host: str) -> None:
    """Start `server`, tell the parent `ready HOST` on stdout, serve until `stop`, then close it."""
    server.start()
    print(f"ready {host}", flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        server.close()


def serve_control_lines(sock: socket.socket, control: Callable[[str], str]) -> None:
    """The fault-injection port: one command per line in, one reply per line out."""
    with sock, sock.makefile("rwb", buffering=0) as f:
        for raw in f:
            try:
                reply = control(raw.decode().strip())
            except Exception as e:
                reply = f"error {e}"
            f.write((reply + "\n").encode())

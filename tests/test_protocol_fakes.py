"""The protocol-level fakes on the wire, and the helpers the driver tests use to start them (always stopped)."""

from __future__ import annotations

import json
import socket
import struct
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

import procs
import pytest

from cellrt import launch
from drivers import cellfile
from fakes.protocol_cell import FRAME, PINS, free_loopback_host, protocol_cell_file  # noqa: F401


def wait_port(host: str, port: int, timeout: float = 30.0) -> None:
    if not launch.wait_listening(host, port, timeout):
        raise TimeoutError(f"nothing listens on {host}:{port}")


def control(host: str, port: int, command: str) -> str:
    with socket.create_connection((host, port), timeout=2.0) as s:
        s.sendall((command + "\n").encode())
        return s.makefile().readline().strip()


class FakeUr:
    def __init__(self, host: str) -> None:
        self.host = host

    def __call__(self, command: str) -> str:
        return control(self.host, 30010, command)

    def status(self) -> dict:
        return json.loads(self("status"))


class FakeVicon:
    def __init__(self, host: str) -> None:
        self.host = host

    def __call__(self, command: str) -> str:
        return control(self.host, 30011, command)


@contextmanager
def fake_ur(*extra: str) -> Iterator[FakeUr]:
    host = free_loopback_host()
    p = procs.spawn([sys.executable, "-m", "fakes.ur_controller", "--host", host, "--frame", json.dumps(FRAME),
                     "--pins", PINS, *extra])
    try:
        wait_port(host, 30010)
        yield FakeUr(host)
    finally:
        procs.stop(p)


@contextmanager
def fake_vicon(*extra: str) -> Iterator[FakeVicon]:
    host = free_loopback_host()
    p = procs.spawn([sys.executable, "-m", "fakes.vicon_server", "--host", host, *extra])
    try:
        wait_port(host, 30011)
        yield FakeVicon(host)
    finally:
        procs.stop(p)


def cell(ur_host: str = "127.0.0.1", vicon_host: str = "127.0.0.1", feed_mm_s: float = 240.0, **arm) -> cellfile.CellFile:
    return cellfile.loads(protocol_cell_file(ur_host, vicon_host, "cell1", feed_mm_s, **arm), "test cell")


# --- the fakes themselves, on the wire -----------------------------------------------------------


def _rtde(sock: socket.socket, cmd: int, payload: bytes = b"") -> tuple[int, bytes]:
    sock.sendall(struct.pack(">HB", 3 + len(payload), cmd) + payload)
    size, got = struct.unpack(">HB", sock.recv(3, socket.MSG_WAITALL))
    return got, sock.recv(size - 3, socket.MSG_WAITALL) if size > 3 else b""


@pytest.mark.timeout(20)
def test_fake_ur_speaks_rtde():
    with fake_ur() as ur, socket.create_connection((ur.host, 30004), timeout=2) as s:
        assert _rtde(s, 86, struct.pack(">H", 2)) == (86, b"\x01")
        cmd, body = _rtde(s, 118)
        assert cmd == 118 and struct.unpack(">IIII", body)[:2] == (5, 23)  # a current PolyScope 5
        cmd, body = _rtde(s, 79, struct.pack(">d", 500.0) + b"timestamp,actual_TCP_pose,robot_mode,nonsense,")
        assert cmd == 79 and body[1:] == b"DOUBLE,VECTOR6D,INT32,NOT_FOUND"
        cmd, body = _rtde(s, 79, struct.pack(">d", 500.0) + b"timestamp,actual_TCP_pose,")
        assert body[0] == 2 and body[1:] == b"DOUBLE,VECTOR6D"
        assert _rtde(s, 83) == (83, b"\x01")
        size, cmd = struct.unpack(">HB", s.recv(3, socket.MSG_WAITALL))
        data = s.recv(size - 3, socket.MSG_WAITALL)
        assert cmd == 85 and data[0] == 2 and len(data) == 1 + 8 + 48
        assert ur.status()["runtime_state"] == 1  # no control script uploaded yet


@pytest.mark.timeout(20)
def test_fake_vicon_speaks_first_and_answers_frame_requests():
    with fake_vicon() as vicon, socket.create_connection((vicon.host, 801), timeout=2) as s:
        enum, length = struct.unpack("<II", s.recv(8, socket.MSG_WAITALL))
        body = s.recv(length, socket.MSG_WAITALL)
        assert enum == 0x1A2B0001 and struct.unpack_from("<II", body)[0] == 100001
        time.sleep(0.05)
        req = struct.pack("<II", 100002, 1) + b"\x00"
        s.sendall(struct.pack("<II", 0x1A2B0001, len(req)) + req)
        enum, length = struct.unpack("<II", s.recv(8, socket.MSG_WAITALL))
        body = s.recv(length, socket.MSG_WAITALL)
        kinds, i = [], 0
        while i < len(body):
            k, n = struct.unpack_from("<II", body, i)
            kinds.append(k)
            i += 8 + n
        assert kinds == [1, 2, 5, 6, 7]  # StreamInfo, SubjectInfo, FrameInfo, LabeledRecons, UnlabeledRecons

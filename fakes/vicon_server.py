"""A fake Vicon DataStream server on loopback, so the real SDK (pyvicon-datastream) runs against it.

    python -m fakes.vicon_server --host 127.0.0.8 [--bus EP --cell-id ID | --standalone-seed N] [--rate 100]

The wire (docs/libraries.md, and the SDK's ViconCGStream* / CGStreamReaderWriter sources in the sdist):
TCP port 801, little-endian, nested blocks [uint32 enum][uint32 length][body]; a packet is one
block of enum Objects (0x1a2b0001) holding object blocks. Strings and vectors are a uint32 count
then the items; fixed arrays are the items alone. The server speaks first: an ObjectEnums packet
(the object kinds it can send). The client asks with RequestFrame (bool streaming: false = pull one
frame, true = push every frame) or RequestNextFrame; everything else it sends (ObjectEnums, Filter,
Ping, ...) needs no answer here. A frame packet carries StreamInfo (frame period in 135 MHz ticks),
SubjectInfo (the subject's marker names and ids), FrameInfo (frame id) and LabeledRecons (subject id,
marker id, radius, position mm, covariance, trajectory id) for every marker that is not occluded:
an occluded marker is simply absent, which the SDK reports as occluded.

Frames come from the fake world at `--rate` Hz (its `frames` action through fakes.world.PlantLink,
one frame per period), so what the camera sees is the strip the arm formed.

Subjects (`--mode`, as the cell file's vicon.mode says Tracker is set up): `coupon` (the whole strip as
one subject), `pairs` (subjects T1..T8 of two markers each and `gripper`), `unlabelled` (the `gripper`
subject; the strip's markers in UnlabeledRecons, shuffled every frame). `--lose-labels-mm X`: in coupon
mode, the strip's labels are lost (its markers come unlabelled) while it bends more than X mm from flat,
as Tracker's rigid subject fit fails on a strongly bent strip.

Control port (default 30011), one command per line: `occlude T3L,T3R` (until `clear`), `occlude_for N
T3L,..` (the next N frames), `unlabel T5L,..` (sent unlabelled until `clear`), `lose_labels MM|off`,
`move V|off` (the strip moves along x at V mm/s), `reflect P|0` (a fraction P of marker samples are
reflections 20 mm off), `clear`, `silent` / `silent off` (accept clients, send them nothing),
`drop` (close every client), `status` (one JSON line, with the frame requests received and frames sent).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import socket
import struct
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from fakes.wire import accept_loop, close_socket, recv_exact, serve_control_lines, serve_until

log = logging.getLogger("cellrt.fake.vicon")

PORT = 801
CONTROL_PORT = 30011
OBJECTS = 0x1A2B0001
OBJECT_ENUMS, REQUEST_FRAME, REQUEST_NEXT_FRAME = 100001, 100002, 100008
STREAM_INFO, SUBJECT_INFO, FRAME_INFO, LABELED_RECONS, UNLABELED_RECONS = 1, 2, 5, 6, 7
TICKS_PER_S = 135_000_000
MODES = ("coupon", "pairs", "unlabelled")  # drivers/cellfile.py ViconSection.mode
GRIPPER_SUBJECT = "gripper"


def subjects_for(mode: str, subject: str, labels: list[str]) -> list[tuple[str, list[str]]]:
    """The subjects Tracker streams for a capture mode: (name, marker labels), in subject-id order.

    coupon: the whole strip as one subject; pairs: one small rigid subject per tracker pair (T1..T8)
    and one for the gripper; unlabelled: only the gripper is a subject, the strip's markers come
    unlabelled."""
    grip = [k for k in labels if k.startswith("G")]
    if mode == "coupon":
        return [(subject, labels)]
    if mode == "pairs":
        pairs = sorted({k[:-1] for k in labels if k.startswith("T")}, key=lambda t: int(t[1:]))
        return [(t, [f"{t}L", f"{t}R"]) for t in pairs] + [(GRIPPER_SUBJECT, grip)]
    if mode == "unlabelled":
        return [(GRIPPER_SUBJECT, grip)]
    raise ValueError(f"unknown subject mode {mode!r} (one of {', '.join(MODES)})")


def block(enum: int, body: bytes) -> bytes:
    return struct.pack("<II", enum, len(body)) + body


def string(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def object_enums() -> bytes:
    enums = sorted([STREAM_INFO, SUBJECT_INFO, FRAME_INFO, LABELED_RECONS, UNLABELED_RECONS])
    return block(OBJECTS, block(OBJECT_ENUMS, struct.pack("<I", len(enums)) + b"".join(struct.pack("<I", e) for e in enums)))


def frame_packet(frame_id: int, rate_hz: float, subjects: list[tuple[str, list[str]]],
                 markers: dict[str, tuple[float, float, float]],
                 unlabelled: Sequence[tuple[float, float, float]] = ()) -> bytes:
    """One frame: each subject's markers (subject ids = index + 1, marker ids = index + 1), the positions
    of the labelled markers seen, and the unlabelled ones (no name, no subject)."""
    body = block(STREAM_INFO, struct.pack("<q", int(TICKS_PER_S / rate_hz)))
    recons = []
    for sid, (name, labels) in enumerate(subjects, start=1):
        info = struct.pack("<I", sid) + string(name)
        info += struct.pack("<I", 0)  # no segments: a marker-only subject
        info += struct.pack("<I", len(labels)) + b"".join(struct.pack("<I", i + 1) + string(k) for i, k in enumerate(labels))
        info += struct.pack("<I", 0)  # no attachments
        body += block(SUBJECT_INFO, info)
        for i, k in enumerate(labels):
            if k in markers:
                x, y, z = markers[k]
                recons.append(struct.pack("<IId3d9dI", sid, i + 1, 7.0, x, y, z, *([0.0] * 9), 100 * sid + i + 1))
    body += block(FRAME_INFO, struct.pack("<I", frame_id))
    body += block(LABELED_RECONS, struct.pack("<I", len(recons)) + b"".join(recons))
    free = [struct.pack("<d3d9dI", 7.0, *xyz, *([0.0] * 9), 1000 + j) for j, xyz in enumerate(unlabelled)]
    body += block(UNLABELED_RECONS, struct.pack("<I", len(free)) + b"".join(free))
    return block(OBJECTS, body)


def bent_beyond(seen: dict[str, tuple[float, float, float]], limit_mm: float) -> bool:
    """Would Tracker's rigid whole-coupon subject fail to fit? True when a tracker marker is more than
    limit_mm from where the flat strip, placed by the reference markers, puts it."""
    import numpy as np

    from cellrt import geometry

    try:
        t = geometry.coupon_frame(seen)
    except Exception:  # reference markers missing: no fit at all
        return True
    for k, xyz in seen.items():
        if k.startswith("T"):
            local = geometry.to_coupon(t, np.asarray(xyz, dtype=float))
            if float(np.linalg.norm(local - geometry.DEFAULT_LAYOUT.nominal(k))) > limit_mm:
                return True
    return False


class Client:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.streaming = False
        self.want_next = False
        self.lock = threading.Lock()
        self.alive = True

    def send(self, data: bytes) -> None:
        try:
            with self.lock:
                self.sock.sendall(data)
        except OSError:
            self.close()

    def close(self) -> None:
        self.alive = False
        close_socket(self.sock)


class ViconServer:
    def __init__(self, host: str, source: Any, subject: str = "coupon", rate_hz: float = 100.0,
                 control_port: int = CONTROL_PORT, mode: str = "coupon", lose_labels_mm: float | None = None,
                 seed: int = 0) -> None:
        import random

        if not 1.0 <= rate_hz <= 2000.0:
            raise ValueError(f"rate must be 1..2000 Hz, got {rate_hz}")
        self.host, self.source, self.subject, self.rate_hz = host, source, subject, rate_hz
        self.control_port = control_port
        self.mode = mode
        subjects_for(mode, subject, [])  # an unknown mode fails here, not in the camera thread
        # The whole-coupon subject loses its labels when the strip bends more than this from flat (mm).
        self.lose_labels_mm = lose_labels_mm
        self.labels_lost = 0  # frames sent with the strip's labels lost
        self.unlabel: set[str] = set()  # markers sent unlabelled (Tracker lost their labels)
        self.rng = random.Random(seed)
        self.drift_mm_s = 0.0  # the whole strip moving along world x at this speed (`move`)
        self.drift_t0 = 0.0
        self.reflect_p = 0.0  # each marker sample swapped for a reflection 20 mm off with this probability
        self.requests = 0  # RequestFrame / RequestNextFrame received, all clients
        self.frames_sent = 0
        self.labels: list[str] = []
        self.latest = b""
        self.frame_id = 0
        self.occluded: set[str] = set()
        self.occlude_for: dict[str, int] = {}
        self.silent = False
        self.clients: list[Client] = []
        self.cond = threading.Condition()
        self.stop = threading.Event()
        self.listeners: list[socket.socket] = []
        self.errors = 0

    def start(self) -> None:
        for port, handler in ((PORT, self._client), (self.control_port, self._control_client)):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((self.host, port))
            s.listen(8)
            self.listeners.append(s)
            threading.Thread(target=self._accept, args=(s, handler), daemon=True).start()
        threading.Thread(target=self._produce, name="camera", daemon=True).start()
        log.info("fake Vicon on %s:%d at %.0f Hz (control %d)", self.host, PORT, self.rate_hz, self.control_port)

    def close(self) -> None:
        self.stop.set()
        for s in self.listeners:
            with contextlib.suppress(OSError):
                s.close()
        for c in list(self.clients):
            c.close()

    def _accept(self, s: socket.socket, handler: Any) -> None:
        accept_loop(s, self.stop, lambda conn, _peer: handler(conn))

    # the camera --------------------------------------------------------------------------------

    def _produce(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self.stop.is_set():
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
            if next_t < time.monotonic() - 0.5:
                next_t = time.monotonic()
            try:
                frame = self.source.frame()  # [(label, (x, y, z), occluded), ...]
            except Exception as e:  # the world may be starting or gone: no frame this period
                self.errors += 1
                if self.errors in (1, 100):
                    log.warning("no frame from the world: %s", e)
                continue
            if not self.labels:
                self.labels = [k for k, _, _ in frame]
            seen = {}
            shift = self.drift_mm_s * (time.monotonic() - self.drift_t0) if self.drift_mm_s else 0.0
            for label, xyz, occ in frame:
                if occ or label in self.occluded:
                    continue
                if self.occlude_for.get(label, 0) > 0:
                    self.occlude_for[label] -= 1
                    continue
                x, y, z = (float(v) for v in xyz)
                if self.reflect_p and self.rng.random() < self.reflect_p:
                    z += 20.0
                seen[label] = (x + shift, y, z)
            subjects = subjects_for(self.mode, self.subject, self.labels)
            labelled = {k for _, labels in subjects for k in labels}
            lost = set(self.unlabel)
            if self.mode == "coupon" and self.lose_labels_mm is not None and bent_beyond(seen, self.lose_labels_mm):
                lost |= {k for k in seen if k.startswith("T")}
                self.labels_lost += 1
            free = [xyz for k, xyz in seen.items() if k not in labelled or k in lost]
            self.rng.shuffle(free)  # unlabelled markers come in no particular order
            named = {k: xyz for k, xyz in seen.items() if k in labelled and k not in lost}
            with self.cond:
                self.frame_id += 1
                self.latest = frame_packet(self.frame_id, self.rate_hz, subjects, named, free)
                self.cond.notify_all()
            if not self.silent:
                for c in list(self.clients):
                    if c.streaming or c.want_next:
                        c.want_next = False
                        c.send(self.latest)
                        self.frames_sent += 1

    # clients ----------------------------------------------------------------------------------

    def _client(self, sock: socket.socket) -> None:
        client = Client(sock)
        self.clients.append(client)
        try:
            client.send(object_enums())
            while client.alive and not self.stop.is_set():
                head = recv_exact(sock, 8)
                if head is None:
                    return
                enum, length = struct.unpack("<II", head)
                body = recv_exact(sock, length) if length else b""
                if body is None or enum != OBJECTS:
                    return
                self._requests(client, body)
        finally:
            client.close()
            if client in self.clients:
                self.clients.remove(client)

    def _requests(self, client: Client, body: bytes) -> None:
        i = 0
        while i + 8 <= len(body):
            enum, length = struct.unpack_from("<II", body, i)
            payload = body[i + 8:i + 8 + length]
            i += 8 + length
            if self.silent:
                continue
            if enum in (REQUEST_FRAME, REQUEST_NEXT_FRAME):
                self.requests += 1
            if enum == REQUEST_FRAME:
                client.streaming = bool(payload[0]) if payload else False
                with self.cond:
                    latest = self.latest
                if latest:
                    client.send(latest)
                else:
                    client.want_next = True
            elif enum == REQUEST_NEXT_FRAME:
                client.want_next = True

    def _control_client(self, sock: socket.socket) -> None:
        serve_control_lines(sock, self.control)

    def control(self, line: str) -> str:
        word, _, arg = line.partition(" ")
        if word == "occlude":
            self.occluded |= {k for k in arg.split(",") if k}
        elif word == "occlude_for":
            n, _, labels = arg.partition(" ")
            for k in labels.split(","):
                if k:
                    self.occlude_for[k] = int(n)
        elif word == "clear":
            self.occluded.clear()
            self.occlude_for.clear()
            self.unlabel.clear()
        elif word == "unlabel":  # `unlabel T5L,T6R`: Tracker streams these markers without their labels
            self.unlabel |= {k for k in arg.split(",") if k}
        elif word == "move":  # `move 100`: the whole strip moves along x at 100 mm/s; `move off`
            self.drift_mm_s, self.drift_t0 = (0.0 if arg == "off" else float(arg)), time.monotonic()
        elif word == "reflect":  # `reflect 0.5`: that fraction of marker samples are reflections 20 mm off
            self.reflect_p = float(arg)
        elif word == "lose_labels":  # `lose_labels MM` / `lose_labels off`: see bent_beyond
            self.lose_labels_mm = None if arg == "off" else float(arg)
        elif word == "silent":
            self.silent = arg != "off"
        elif word == "drop":
            for c in list(self.clients):
                c.close()
        elif word == "status":
            return json.dumps({"frame_id": self.frame_id, "clients": len(self.clients), "labels": len(self.labels),
                               "occluded": sorted(self.occluded), "errors": self.errors, "mode": self.mode,
                               "rate_hz": self.rate_hz, "requests": self.requests, "frames_sent": self.frames_sent,
                               "labels_lost": self.labels_lost})
        else:
            return f"error unknown command {word!r}"
        return "ok"




class WorldSource:
    """Frames from the fake world over the bus (the strip the arm formed)."""

    def __init__(self, bus: Any) -> None:
        from fakes.world import PlantLink

        self.link = PlantLink(bus, "vicon-server")

    def frame(self) -> list[tuple[str, Any, bool]]:
        return [tuple(x) for x in self.link.call("frames", timeout_s=1.0, frames=1)["frames"][0]]


class PlantSource:
    """Frames from a plant of our own (no world): for the SDK tests and the benchmark."""

    def __init__(self, seed: int) -> None:
        import numpy as np

        from fakes.plant import Plant

        self.plant = Plant(seed=seed)
        self.rng = np.random.default_rng(seed)

    def frame(self) -> list[tuple[str, Any, bool]]:
        return [(k, xyz, occ) for k, xyz, occ in self.plant.markers(self.rng)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fakes.vicon_server")
    p.add_argument("--host", required=True, help="loopback address to serve on, e.g. 127.0.0.8")
    p.add_argument("--control-port", type=int, default=CONTROL_PORT)
    p.add_argument("--bus", help="router endpoint: frames from the fake world")
    p.add_argument("--bus-config", metavar="FILE", help="the cell\'s bus config for this process")
    p.add_argument("--cell-id", default="cell1")
    p.add_argument("--standalone-seed", type=int, default=0, help="without --bus: a plant of our own with this seed")
    p.add_argument("--subject", default="coupon")
    p.add_argument("--rate", type=float, default=100.0, help="camera frame rate (Hz): Tracker runs 100-500")
    p.add_argument("--mode", choices=MODES, default="coupon", help="how Tracker labels the markers")
    p.add_argument("--lose-labels-mm", type=float, default=None,
                   help="coupon mode: the strip's labels are lost while it bends more than this from flat")
    a = p.parse_args(argv)
    from cellrt.bus.session import Bus, BusConfig, terminate_on_signals
    from cellrt.log import setup_logging

    setup_logging()
    with terminate_on_signals() as stop, contextlib.ExitStack() as stack:
        if a.bus or a.bus_config:
            source: Any = WorldSource(stack.enter_context(Bus(BusConfig.given(a.bus, a.bus_config), a.cell_id, "vicon-server")))
        else:
            source = PlantSource(a.standalone_seed)
        serve_until(stop, ViconServer(a.host, source, a.subject, a.rate, a.control_port, a.mode, a.lose_labels_mm),
                    a.host)
    return 0


if __name__ == "__main__":
    logging.captureWarnings(True)
    sys.exit(main())

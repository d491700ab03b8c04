"""The whole fake cell in one process, on a loopback bus: world, fake drivers and the recorder as threads.

For fast tests of the runtime's decisions and fault paths (and anything else that needs a cell but
not real processes): the same World, DriverNode front ends, fake backends and Recorder as
`fakes/cell.py` starts as processes, on a `cellrt.bus.loopback.LoopbackHub` instead of zenoh. A node
can be crashed (its tokens vanish, as with a SIGKILL) to inject a fault.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from cellrt import topics
from cellrt.bus.loopback import LoopbackBus, LoopbackHub
from cellrt.logs.recorder import Recorder
from fakes.plant import PlantParams
from fakes.run import fake_node
from fakes.world import World, serve


class InProcessCell:
    """Start with `with InProcessCell(...) as cell:`; `cell.bus("runtime")` gives the runtime's bus."""

    def __init__(
        self,
        cell_id: str,
        params: dict[str, Any] | None = None,
        seed: int = 0,
        z_limits_mm: tuple[float, float] = (-60.0, 20.0),
        log_path: Path | None = None,
        speed: float = 0.0,
    ) -> None:
        self.cell_id = cell_id
        self.hub = LoopbackHub()
        self.world = World(PlantParams.from_dict(dict(params or {}), "[fake]"), seed)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.buses: dict[str, LoopbackBus] = {}
        self.nodes: dict[str, Any] = {}
        self._z_limits = z_limits_mm
        self._speed = speed
        self._log_path = log_path
        self.recorder: Recorder | None = None

    def bus(self, node: str) -> LoopbackBus:
        b = self.buses[node] = LoopbackBus(self.hub, self.cell_id, node).open()
        return b

    def _run(self, name: str, target: Any, *args: Any) -> None:
        t = threading.Thread(target=target, args=args, name=f"cell-{name}", daemon=True)
        t.start()
        self._threads.append(t)

    def start(self) -> InProcessCell:
        if self._log_path is not None:
            self.recorder = Recorder(self.bus(topics.RECORDER), self._log_path).start()
        self._run("plant", serve, self.bus("plant"), self.world, self._stop)
        for kind in topics.DRIVERS:
            node = self.nodes[kind] = fake_node(kind, self.bus(kind), self._speed, self._z_limits)
            self._run(kind, node.serve_forever, self._stop)
        return self

    def crash(self, node: str) -> None:
        """`node` dies at once: its liveliness token and queryable vanish (a SIGKILL, not a clean stop)."""
        self.buses[node].crash()

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        if self.recorder is not None:
            self.recorder.stop()
        for b in self.buses.values():
            b.close()

    def __enter__(self) -> InProcessCell:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

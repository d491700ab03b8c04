"""The fake world: the one process that owns the surrogate plant.

The physical world couples the robot and the camera through the strip: the arm
forms it, the gripper holds or frees it, the Vicon sees it. In the fake cell the
strip lives here, and the fake drivers reach it over the bus (queries on
`cell/<id>/plant/cmd`), just as the real drivers reach the real strip only
through their devices. So each fake driver is still its own process that can be
killed or hung on its own.

Plant actions: `form` (toolpath -> one forward+return cycle), `frames` (K marker
frames), `hold` (which ends the gripper holds), `new_coupon`, `state`.
These are not device contracts; only the fake backends use them.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

import numpy as np

from cellrt import messages as m
from cellrt.bus.session import Bus
from cellrt.clients import Commander
from fakes.plant import Plant, PlantParams

log = logging.getLogger("cellrt.fake.world")

NODE = "plant"
# The wheel pinches the strip: a roughly constant normal force, plus the strip's bending stiffness.
PINCH_FORCE_N = 150.0
BEND_STIFFNESS_N_PER_MM = 0.8


OWNER_KEY = "job_id"  # the job whose strip a state file holds


class World:
    """The strip. With a `state_file` it persists like a real strip does: a world that is
    restarted (after a crash of the job, for `cellrt resume`) picks up the strip where it was.

    The strip's state belongs to its job (`job_id`, stored with it): a resume of that job continues
    it; any other job starts from a fresh coupon, whatever a file of that name holds. (A campaign
    that forms several parts in one job swaps coupons with `new_coupon`, which persists too.)"""

    def __init__(self, params: PlantParams, seed: int, coupon: int = 0, state_file: Path | None = None,
                 job_id: str = "") -> None:
        self.params = params
        self.seed = seed
        self.state_file = state_file
        self.job_id = job_id
        self._lock = threading.Lock()
        self._new(coupon)
        if state_file is not None and state_file.exists():
            with np.load(state_file, allow_pickle=False) as d:
                state = dict(d)
            owner = str(state.pop(OWNER_KEY, ""))
            if owner and owner == job_id:
                self.plant.load_state(state)
                log.info("strip of job %s restored from %s at cycle %d", job_id, state_file, self.plant.cycle)
            else:
                log.warning("%s holds the strip of job %s, not of job %s: a fresh coupon", state_file,
                            owner or "(unknown)", job_id or "(unknown)")

    def _new(self, coupon: int) -> None:
        self.coupon = coupon
        self.plant = Plant(self.params, seed=self.seed, coupon=coupon)
        self.reference_closed = False
        self.free_closed = False
        self._captures: dict[int, int] = {}

    def _rng(self) -> np.random.Generator:
        """Measurement noise keyed by (cycle, capture within the cycle), never by history: the
        strip does not care how often it was looked at, and a re-sync capture after a restart sees
        exactly what the first capture of that cycle saw (deterministic resume of dry runs)."""
        cycle = self.plant.cycle
        n = self._captures.get(cycle, 0)
        self._captures[cycle] = n + 1
        return np.random.default_rng([self.seed, self.coupon, cycle, n, 0x51C0])

    def _persist(self) -> None:
        if self.state_file is None:
            return
        tmp = self.state_file.with_name(self.state_file.name + ".tmp.npz")
        np.savez(tmp, **self.plant.state(), **{OWNER_KEY: np.array(self.job_id)})
        tmp.replace(self.state_file)

    def handle(self, cmd: m.Command) -> m.Reply:
        with self._lock:
            try:
                result = self._do(cmd)
            except (ValueError, KeyError) as e:
                return m.Reply(job_id=cmd.job_id, seq=cmd.seq, status="refused", reason=str(e))
        return m.Reply(job_id=cmd.job_id, seq=cmd.seq, status="done", result=result)

    def _do(self, cmd: m.Command) -> dict[str, Any]:
        if cmd.action == "form":
            if cmd.toolpath is None:
                raise ValueError("form needs a toolpath")
            z = np.asarray(cmd.toolpath.z_mm, dtype=float)
            self.plant.run_cycle(z)
            self._persist()
            peak = float(np.max(np.abs(z)))
            return {"cycle": self.plant.cycle, "max_force_n": PINCH_FORCE_N + BEND_STIFFNESS_N_PER_MM * peak}
        if cmd.action == "frames":
            k = int(cmd.args.get("frames", 1))
            if not 1 <= k <= 1000:
                raise ValueError(f"frames must be 1..1000, got {k}")
            out = []
            rng = self._rng()
            for _ in range(k):
                out.append([[label, [float(v) for v in xyz], occ] for label, xyz, occ in self.plant.markers(rng)])
            return {"frames": out}
        if cmd.action == "hold":
            self.reference_closed = bool(cmd.args.get("reference", self.reference_closed))
            self.free_closed = bool(cmd.args.get("free", self.free_closed))
            return {"reference_closed": self.reference_closed, "free_closed": self.free_closed}
        if cmd.action == "new_coupon":
            self._new(int(cmd.args.get("coupon", self.coupon + 1)))
            self._persist()
            return {"coupon": self.coupon}
        if cmd.action == "state":
            return {"cycle": self.plant.cycle, "coupon": self.coupon, "deflection_mm": self.plant.deflection_mm().tolist()}
        raise KeyError(f"unknown plant action {cmd.action!r}")


def serve(bus: Bus, world: World, stop: threading.Event) -> None:
    bus.serve(NODE, world.handle, threaded=False)
    bus.declare_alive()
    log.info("fake world up: coupon %d, seed %d", world.coupon, world.seed)
    while not stop.wait(0.2):
        pass


class PlantLink:
    """What a fake backend uses to reach the world: numbered commands with deadlines."""

    def __init__(self, bus: Bus, owner: str) -> None:
        self.bus = bus
        self._commands = Commander(bus, f"fake-{owner}")

    def call(self, action: str, timeout_s: float = 5.0, toolpath: m.Toolpath | None = None, **args: Any) -> dict[str, Any]:
        cmd = self._commands.command(action, timeout_s, toolpath, **args)
        rep = self.bus.request(NODE, cmd, timeout_s=timeout_s)
        if not rep.ok:
            raise RuntimeError(f"plant {action}: {rep.reason}")
        return rep.result


class ArmCoupling:
    """The world's `form` and `hold` for a protocol-level fake (the fake UR controller): a pass the
    TCP followed (z at the 20 grid points) forms the strip, the gripper's outputs hold it."""

    def __init__(self, bus: Bus, owner: str) -> None:
        self.link = PlantLink(bus, owner)

    def form(self, z_mm: list[float]) -> None:
        from cellrt.twin.chebyshev import y_grid

        tp = m.Toolpath(job_id="fake-ur", cycle=0, y_mm=y_grid().tolist(), z_mm=z_mm)
        res = self.link.call("form", toolpath=tp)
        log.info("world formed cycle %s", res.get("cycle"))

    def hold(self, reference: bool, free: bool) -> None:
        self.link.call("hold", reference=reference, free=free)

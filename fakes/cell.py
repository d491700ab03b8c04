"""The whole fake cell as processes: the world (plant owner) and the fake arm, Vicon and gripper drivers."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cellrt import topics
from cellrt.bus.session import Bus, BusConfig
from cellrt.errors import CellrtError
from cellrt.launch import ProcessGroup, start_router

NODES = ("plant", *topics.DRIVERS)


@dataclass
class FakeCellConfig:
    endpoint: str
    cell_id: str = "cell1"
    params: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    coupon: int = 0
    speed: float = 0.0
    z_limits_mm: tuple[float, float] = (-60.0, 20.0)
    state_file: Path | None = None  # the world persists the strip here (resume)
    job_id: str = ""  # the job the strip belongs to
    # How each process joins the bus (cellrt.bus.cellbus.CellBus); None: plain --bus endpoint.
    cell_bus: Any = None


def bus_args(cell_bus: Any, endpoint: str, node: str) -> list[str]:
    return cell_bus.args(node) if cell_bus is not None else ["--bus", endpoint]


def launcher_config(cell_bus: Any, endpoint: str) -> BusConfig:
    return cell_bus.config("launcher") if cell_bus is not None else BusConfig.client(endpoint)


def start(group: ProcessGroup, cfg: FakeCellConfig, timeout_s: float = 20.0) -> list[str]:
    """Start the four processes and wait until each holds its liveliness token."""
    common = ["--cell-id", cfg.cell_id, "--speed", str(cfg.speed)]

    def bus(node: str) -> list[str]:
        return bus_args(cfg.cell_bus, cfg.endpoint, node)

    group.start(
        "plant",
        ["-m", "fakes.run", "world", *bus("plant"), *common, "--params", json.dumps(cfg.params), "--seed", str(cfg.seed),
         "--coupon", str(cfg.coupon), *(["--state-file", str(cfg.state_file), "--job", cfg.job_id] if cfg.state_file else [])],
    )
    zlim = ["--z-min", str(cfg.z_limits_mm[0]), "--z-max", str(cfg.z_limits_mm[1])]
    group.start("arm", ["-m", "fakes.run", "arm", *bus("arm"), *common, *zlim])
    group.start("vicon", ["-m", "fakes.run", "vicon", *bus("vicon"), *common])
    group.start("gripper", ["-m", "fakes.run", "gripper", *bus("gripper"), *common])
    with Bus(launcher_config(cfg.cell_bus, cfg.endpoint), cfg.cell_id, "launcher") as b:
        missing = b.wait_for(set(NODES), timeout_s)
    if missing:
        dead = {c.name: group.tail(c) for c in group.dead()}
        detail = "; ".join(f"{k}: {v}" for k, v in dead.items() if v)
        raise CellrtError(f"fake cell did not come up: {', '.join(sorted(missing))} not alive" + (f" ({detail})" if detail else ""))
    return list(NODES)


def up(endpoint: str | None, cell_id: str, plan_path: str | None, seed: int, speed: float, log_dir: Path,
       bus_config: str | None = None) -> int:
    """`cellrt fake-cell up`: a router and the fake cell, until Ctrl-C. On the default bus the
    credentials are made now (`cellrt ctl` and `cellrt live` find them); with `bus_config`
    every process joins as that cell file says."""
    from cellrt.bus.cellbus import CellBus
    from cellrt.bus.session import terminate_on_signals
    from cellrt.launch import ProcessGroup

    params: dict[str, Any] = {}
    z_limits = (-60.0, 20.0)
    if plan_path:
        from cellrt.plan import load

        plan = load(plan_path)
        params, cell_id = dict(plan.fake), plan.job.cell_id
        params.pop("speed", None)
        # Check the plant parameters here, before anything starts: otherwise a bad [fake] table
        # starts the router and the drivers and only then kills the plant process.
        from fakes.plant import PlantParams

        PlantParams.from_dict(params, f"{plan.path}: fake")
    from cellrt import jobfile

    t0 = time.monotonic()
    try:
        with CellBus.open(cell_id, endpoint, bus_config) as cell_bus, terminate_on_signals() as stop, \
                ProcessGroup(log_dir) as group, jobfile.registered(
                    cell_bus.connect_endpoint, cell_id, "", kind="fake-cell",
                    credentials_dir=str(cell_bus.credentials.dir) if cell_bus.credentials is not None else None,
                    bus_config=str(bus_config) if bus_config else None):
            start_router(group, cell_bus.endpoint, cell_bus=cell_bus)
            start(group, FakeCellConfig(cell_bus.connect_endpoint, cell_id, params, seed, 0, speed, z_limits,
                                        cell_bus=cell_bus))
            how = f"cell file {bus_config}" if bus_config else f"credentials in {cell_bus.credentials.dir}"
            print(f"fake cell {cell_id} up on {cell_bus.endpoint} ({how}; Ctrl-C to stop)", flush=True)
            while not stop.wait(0.5):
                dead = group.dead()
                if dead:
                    raise CellrtError(f"{dead[0].name} exited: {group.tail(dead[0])}")
    finally:
        # Said after the processes are gone (the group has stopped them), whatever ended it.
        print(f"fake cell {cell_id} stopped after {time.monotonic() - t0:.0f} s; its processes have exited", flush=True)
    return 0

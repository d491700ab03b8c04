"""The main of each fake-cell process: `python -m fakes.run NODE --bus EP --cell-id ID ...`."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from cellrt import topics
from cellrt.bus.session import Bus, BusConfig, terminate_on_signals
from cellrt.errors import CellrtError
from cellrt.log import setup_logging
from drivers.node import DriverNode, make_node


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fakes.run")
    p.add_argument("node", choices=["world", "arm", "vicon", "gripper"])
    p.add_argument("--bus", help="router endpoint (plain, unauthenticated)")
    p.add_argument("--bus-config", metavar="FILE", help="the cell's bus config for this node (credentials, TLS)")
    p.add_argument("--cell-id", default="cell1")
    p.add_argument("--speed", type=float, default=0.0)
    p.add_argument("--params", default="{}", help="plant parameters as JSON (world)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--coupon", type=int, default=0)
    p.add_argument("--z-min", type=float, default=-60.0)
    p.add_argument("--z-max", type=float, default=20.0)
    p.add_argument("--state-file", help="world: persist the strip here after every cycle, and resume from it")
    p.add_argument("--job", default="", help="world: the job the strip belongs to (a state file of another job is not used)")
    a = p.parse_args(argv)
    setup_logging()
    node = "plant" if a.node == "world" else a.node
    bus = Bus(_bus_config(p, a), a.cell_id, node)
    if a.node == "world":
        from fakes.plant import PlantParams
        from fakes.world import World, serve

        params = PlantParams.from_dict(json.loads(a.params), "[fake]")
        with terminate_on_signals() as stop, bus:
            state = Path(a.state_file) if a.state_file else None
            serve(bus, World(params, a.seed, a.coupon, state, a.job), stop)
        return 0
    with terminate_on_signals() as stop, bus:
        fake_node(a.node, bus, a.speed, (a.z_min, a.z_max)).serve_forever(stop)
    return 0


def fake_node(kind: str, bus: Bus, speed: float, z_limits_mm: tuple[float, float]) -> DriverNode:
    """The fake arm, Vicon or gripper driver node on `bus` (a process's own, or an in-process loopback)."""
    from fakes.backends import FakeArm, FakeGripper, FakeVicon

    if kind == "arm":
        return make_node(bus, lambda n: FakeArm(n, bus, speed, z_limits_mm), state_topic=topics.ARM_STATE,
                         state_period_s=0.02)
    if kind == "vicon":
        return make_node(bus, lambda n: FakeVicon(n, bus, speed), state_topic=topics.VICON_FRAME, state_period_s=0.1)
    if kind == "gripper":
        return make_node(bus, lambda n: FakeGripper(n, bus, speed), state_topic=topics.GRIPPER_STATE, state_period_s=0.1)
    raise ValueError(f"no fake driver {kind!r}")


def _bus_config(p: argparse.ArgumentParser, a: argparse.Namespace) -> BusConfig:
    if not (a.bus or a.bus_config):
        p.error("one of --bus or --bus-config is required")
    try:
        cfg = BusConfig.given(a.bus, a.bus_config)
        cfg.to_zenoh("plant" if a.node == "world" else a.node)  # every setting checked now, before the process touches its device
        return cfg
    except CellrtError as e:  # one line, exit 2: nothing of this node starts on a config it cannot honour
        sys.stderr.write(f"{p.prog}: error: {e}\n")
        sys.exit(e.exit_code)


if __name__ == "__main__":
    logging.captureWarnings(True)
    sys.exit(main())

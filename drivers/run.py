"""The main of each real driver process: `python -m drivers.run arm|vicon|gripper --bus EP --cell FILE`.

Like fakes/run.py, but the backends talk to the real devices (or the protocol-level fakes) through
the vendors' libraries, configured by the cell file. A driver connects to its device before it joins
the bus: a device that cannot be reached ends the process at once with one line saying why (exit 1;
a bad cell file is exit 2), so whoever started it (`cellrt run`, `cellrt dry-run --devices protocol`)
reports that line instead of waiting for a node that will never come up.
"""

from __future__ import annotations

import argparse
import logging
import sys

from cellrt import topics
from cellrt.bus.session import Bus, BusConfig
from cellrt.errors import CellrtError
from cellrt.log import setup_logging
from drivers.node import ActionError, run_node

NODES = ("arm", "vicon", "gripper")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="drivers.run")
    p.add_argument("node", choices=NODES)
    p.add_argument("--bus", help="router endpoint (plain, unauthenticated)")
    p.add_argument("--bus-config", metavar="FILE", help="the cell's bus config for this node (credentials, TLS)")
    p.add_argument("--cell", required=True, help="the cell file (plans/cell.toml)")
    p.add_argument("--cell-id", help="overrides the cell file's [cell] id")
    a = p.parse_args(argv)
    setup_logging()
    from drivers import cellfile

    try:
        cell = cellfile.load(a.cell)
    except CellrtError as e:
        sys.stderr.write(f"drivers.run {a.node}: error: {e}\n")
        return e.exit_code
    cell_id = a.cell_id or cell.cell.id
    bus = Bus(_bus_config(p, a), cell_id, a.node)

    def publish_fault(msg) -> None:  # noqa: ANN001 - a cellrt.messages.Fault
        bus.publish(topics.fault_key(cell_id, a.node), msg)

    backend = None
    try:
        # Connect before joining the bus: a node that is alive can be commanded.
        if a.node == "arm":
            from drivers.ur import UrArm

            backend = UrArm(None, cell, publish_fault)
            kw = {"state_topic": topics.ARM_STATE, "state_period_s": 0.02}
        elif a.node == "gripper":
            from drivers.gripper import UrGripper

            backend = UrGripper(None, cell, publish_fault)
            kw = {"state_topic": topics.GRIPPER_STATE, "state_period_s": 0.1}
        else:
            from drivers.vicon import ViconBackend

            backend = ViconBackend(None, cell)
            kw = {"state_topic": topics.VICON_FRAME, "state_period_s": 0.1}
    except (ActionError, CellrtError) as e:
        sys.stderr.write(f"drivers.run {a.node}: error: {e}\n")
        if backend is not None:
            backend.close()
        return 1
    print(f"{a.node}: connected in {backend.connect_s:.2f} s", flush=True)

    def make(node):  # noqa: ANN001, ANN202 - the DriverNode, once it exists
        backend.node = node
        return backend

    try:
        return run_node(bus, make, **kw)
    except CellrtError as e:
        sys.stderr.write(f"drivers.run {a.node}: error: {e}\n")
        backend.close()
        return e.exit_code


def _bus_config(p: argparse.ArgumentParser, a: argparse.Namespace) -> BusConfig:
    if not (a.bus or a.bus_config):
        p.error("one of --bus or --bus-config is required")
    try:
        cfg = BusConfig.given(a.bus, a.bus_config)
        cfg.to_zenoh(a.node)  # every setting checked now, before the process touches its device
        return cfg
    except CellrtError as e:  # one line, exit 2: nothing of this node starts on a config it cannot honour
        sys.stderr.write(f"{p.prog}: error: {e}\n")
        sys.exit(e.exit_code)


if __name__ == "__main__":
    logging.captureWarnings(True)
    sys.exit(main())

"""What `cellrt run` checks of the cell before a job or a campaign moves anything: the plan fits the
cell file, and every real driver, started from the cell file, is alive on the bus (or the first one
that exited says why)."""

from __future__ import annotations

import time

from cellrt.errors import BadInput, CellrtError


def check_cell(plan, cell) -> None:  # noqa: ANN001 - cellrt.plan.Plan, drivers.cellfile.CellFile
    if plan.job.cell_id != cell.cell.id:
        raise BadInput(f"{cell.path}: cell.id", f"is {cell.cell.id!r}, the plan {plan.path} runs on {plan.job.cell_id!r}")
    e, a = plan.envelope, cell.arm
    if e.z_min_mm < a.z_min_mm or e.z_max_mm > a.z_max_mm:
        raise BadInput(f"{plan.path}: envelope", f"[{e.z_min_mm}, {e.z_max_mm}] mm is wider than the arm's limits "
                       f"[{a.z_min_mm}, {a.z_max_mm}] mm in {cell.path}: the arm would refuse what the planner makes")


def wait_for_drivers(group, cell_bus, cell_id: str, timeout_s: float) -> None:  # noqa: ANN001
    """Every driver alive on the bus, or the first one that exited, with its own reason. `cell_bus`
    (cellrt.bus.cellbus.CellBus) gives the launcher's own credentials: the bus admits no anonymous client."""
    from cellrt import topics
    from cellrt.bus.session import Bus

    with Bus(cell_bus.config("launcher"), cell_id, "launcher") as bus:
        deadline = time.monotonic() + timeout_s
        while True:
            for child in group.dead():
                if child.name in (*topics.DRIVERS, "recorder"):
                    raise CellrtError(f"preflight: {child.name}: {_reason(group, child)}")
            # The recorder too: the job's metadata, its first message, must not go past a recorder still starting.
            missing = {*topics.DRIVERS, topics.RECORDER} - bus.alive_nodes(timeout_s=0.3)
            if not missing:
                return
            if time.monotonic() > deadline:
                raise CellrtError(f"preflight: {', '.join(sorted(missing))} did not come up within {timeout_s:.0f} s")
            time.sleep(0.1)


def _reason(group, child) -> str:  # noqa: ANN001
    """The driver's own error line (drivers/run.py writes one), else the tail of its output."""
    text = child.log_path.read_text(errors="replace") if child.log_path and child.log_path.exists() else ""
    for line in reversed(text.strip().splitlines()):
        if ": error: " in line:
            return line.split(": error: ", 1)[1]
    return group.tail(child, 3) or f"exited with {child.proc.returncode}"


def start_drivers(group, cell_bus, cell_id: str, cell, cell_path: str, say) -> None:  # noqa: ANN001
    """The real drivers (drivers/run.py), one process per device, from the cell file; back once every
    one of them and the recorder is alive on the bus. Each connects to its device before it joins the
    bus, within the cell file's deadlines."""
    from cellrt import topics

    for node in topics.DRIVERS:
        group.start(node, ["-m", "drivers.run", node, *cell_bus.args(node), "--cell", str(cell_path), "--cell-id", cell_id])
    say(f"preflight: connecting to the arm at {cell.arm.host}, the gripper at {cell.gripper_host}, the Vicon at {cell.vicon.host}")
    connect_s = max(cell.arm.connect_timeout_s, cell.gripper.connect_timeout_s,
                    cell.vicon.connect_timeout_s + cell.vicon.frame_timeout_s)
    wait_for_drivers(group, cell_bus, cell_id, connect_s + 15.0)

"""Run a campaign: `cellrt dry-run plans/doe.toml` (the fake cell), `cellrt run plans/doe.toml --cell FILE`
(the cell), `cellrt resume FOLDER` (either, continued).

One router, one recorder (a new log per part: `cellrt record --split-jobs`), one set of drivers (and
on the fake cell one world) for the whole campaign; each part is its own runtime job on its own bus
session (cellrt/sequence.py). Restarting the processes per part would cost about two seconds a part;
the paper's 80 parts then could not run in five minutes.

Part after part, in plan order. Between parts a fresh coupon: the fake world swaps one in (coupon k
has its own material scatter and measurement noise), on the cell the operator loads one and
confirms. A coupon that is not flat is refused (its part is `refused`; the campaign goes on); any
other fault of a part stops the campaign (the cell is in doubt), to be resumed once resolved.

Resume (`cellrt resume FOLDER`): whole parts are never repeated; the campaign starts again at the
part the manifest leaves `running`/`faulted`/`aborted`. That part continues from its log by the
runtime's re-sync, or (`--fresh-coupon`) starts again on a fresh coupon, its earlier logs kept
apart as abandoned.
"""

from __future__ import annotations

import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cellrt import campaign as cp
from cellrt import plan as planlib
from cellrt.errors import BadInput, CellrtError

# Let a part's last records reach the recorder before its bus session closes (the recorder keeps
# running between parts, so a short wait is enough there; the campaign's end waits longer).
BETWEEN_PARTS_S = 0.05
AT_END_S = 0.3


@dataclass
class CampaignOptions:
    plan: str = ""
    folder: str | None = None  # default logs/<campaign id>/
    campaign_id: str | None = None
    parts: int | None = None  # run only the plan's first N parts
    seed: int | None = None
    speed: float = 0.0
    endpoint: str | None = None  # the router's endpoint (the cell: a router that runs already)
    bus_config: str | None = None  # a cell file (TLS, mTLS, ACL); default: a loopback bus with fresh credentials
    quiet: bool = False
    log_dir: str = "logs"
    devices: str = "fake"  # fake | protocol (fake world, real drivers) | cell
    cell: str | None = None  # the cell file (devices = cell)
    operator_coupons: bool = False  # ask the operator for each coupon (always so on the cell)
    resume: str | None = None  # a campaign folder to continue
    fresh_coupon: bool = False  # resume: the interrupted part starts again on a fresh coupon
    accept_mismatch: bool = False
    loaded_plan: planlib.Plan | None = None  # the plan, when the caller has read it already


@dataclass
class _Setup:
    plan: planlib.Plan
    man: cp.Manifest
    folder: Path
    cell: Any = None  # drivers.cellfile.CellFile


def _prepare(opts: CampaignOptions) -> _Setup:
    """Every input checked before anything starts (bad input: exit 2, nothing moves)."""
    from fakes.plant import PlantParams

    if opts.resume:
        folder = Path(opts.resume)
        man = cp.read_manifest(folder)
        text = cp.read_plan_text(folder, man)
        plan = planlib.loads(text, str(folder / cp.PLAN))
        plan.text, plan.path = text, man.plan_path
        if man.devices == "cell" and not opts.cell:
            raise BadInput("--cell", f"campaign {man.campaign_id} runs on the cell: give its cell file")
        opts.devices = man.devices if not opts.cell else "cell"
    else:
        plan = opts.loaded_plan or planlib.load(opts.plan)
        if plan.job.kind != "sequence":
            raise BadInput(f"{plan.path}: job.kind", "a campaign runs a sequence plan")
        n = len(plan.sequence) if opts.parts is None else opts.parts
        if not 1 <= n <= len(plan.sequence):
            raise BadInput("--parts", f"must be 1..{len(plan.sequence)} (the plan's parts), got {n}")
        if [p.part for p in plan.sequence[:n]] != list(range(n)):
            raise BadInput(f"{plan.path}: sequence", "parts must be numbered 0, 1, 2, ... in order")
        fake = dict(plan.fake)
        seed = opts.seed if opts.seed is not None else fake.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            where = "--seed" if opts.seed is not None else f"{plan.path}: fake.seed"
            raise BadInput(where, f"expected an integer >= 0, got {seed!r}")
        cid = opts.campaign_id or cp.new_campaign_id(plan.job.name)
        from cellrt.logs.recorder import JOB_LOG_NAME

        if not JOB_LOG_NAME.match(cid) or len(cid) > 100:
            raise BadInput("--campaign-id", f"{cid!r} must be a plain name (letters, digits, _ . -; at most 100)")
        folder = Path(opts.folder) if opts.folder else Path(opts.log_dir) / cid
        if (folder / cp.MANIFEST).exists():
            raise BadInput(str(folder), "holds a campaign already: `cellrt resume` it, or choose another folder")
        man = cp.Manifest(
            campaign_id=cid, plan_name=plan.job.name, plan_path=str(plan.path), plan_sha256=cp.plan_hash(plan.text),
            parts=n, devices="cell" if opts.cell else opts.devices, seed=seed, speed=opts.speed,
            created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), next_coupon=n,
        )
    fake = dict(plan.fake)
    fake.pop("seed", None)
    PlantParams.from_dict(fake, f"{plan.path}: fake")
    cell = None
    if opts.cell:
        from cellrt.cell_preflight import check_cell
        from drivers import cellfile

        cell = cellfile.load(opts.cell)
        check_cell(plan, cell)
    return _Setup(plan, man, folder, cell)


def _next_part(man: cp.Manifest) -> int:
    finished = {e.part for e in man.entries if e.outcome in ("done", "refused")}
    return next((k for k in range(man.parts) if k not in finished), man.parts)


def run_campaign(opts: CampaignOptions) -> tuple[int, cp.Manifest, Path]:
    from cellrt.cell_preflight import start_drivers
    from cellrt.dryrun import start_fakes
    from cellrt.logs.recorder import fresh_log_path
    from cellrt.orchestration import Launch, job_processes, wait_recorder

    t0 = time.monotonic()
    s = _prepare(opts)
    plan, man, folder = s.plan, s.man, s.folder
    say = (lambda line: None) if opts.quiet else (lambda line: sys.stderr.write(f"[{time.monotonic() - t0:6.1f}s] {line}\n"))
    first = _next_part(man)
    if first >= man.parts:
        raise BadInput(str(folder), f"campaign {man.campaign_id} has no part left to run ({man.parts} finished)")
    cell_id = plan.job.cell_id
    folder.mkdir(parents=True, exist_ok=True)
    if not opts.resume:
        cp.write_atomic(folder, cp.PLAN, plan.text.encode())
    cp.write_manifest(folder, man)
    interrupted = man.entry(first)
    point = None
    if interrupted is not None and not opts.fresh_coupon:
        point = _resume_point(folder, interrupted, say)
    if interrupted is not None and point is None:  # starts again on a fresh coupon: earlier logs kept apart
        interrupted.abandoned += [n for n in cp.part_logs(folder, interrupted.job_id) if n not in interrupted.abandoned]
        interrupted.logs, interrupted.coupon = [], man.next_coupon
        man.next_coupon += 1
        interrupted.outcome, interrupted.detail = "running", ""
    strip = folder / cp.STRIP
    if point is None:  # the first part to run takes a fresh coupon: the old strip leaves the (fake) cell
        strip.unlink(missing_ok=True)
    cell_bus, joined, bus_file = _cell_bus(opts, s, cell_id)
    coupon0 = interrupted.coupon if interrupted is not None else first
    setup_log = fresh_log_path(folder, f"recorder-{time.strftime('%Y%m%d-%H%M%S')}")

    def devices(group, child_logs: Path, recorder) -> str:  # noqa: ANN001
        if s.cell is not None:
            start_drivers(group, cell_bus, cell_id, s.cell, opts.cell, say)
            return s.cell.text
        # The fake strip belongs to the campaign: a resumed campaign's world continues it.
        text = start_fakes(group, cell_bus, cell_id, man.devices, _plant(plan), man.seed, coupon0, opts.speed,
                           (plan.envelope.z_min_mm, plan.envelope.z_max_mm), strip, man.campaign_id, child_logs)
        wait_recorder(group, recorder, cell_bus.config("launcher"), cell_id)
        return text

    # No --job-id: this recorder records every part, each into its own log (--split-jobs). `cellrt ctl`
    # (confirm a coupon, pause, abort) finds the campaign's current part from the job file.
    launch = Launch(cell_bus, cell_id, plan.job.name, "campaign", setup_log, devices, ["--split-jobs", str(folder)],
                    bus_file=bus_file, with_router=not joined, registered_log=str(folder), temp_prefix="cellrt-campaign-")
    with job_processes(launch) as running:
        say(f"campaign {man.campaign_id}: {man.devices} cell up on {cell_bus.connect_endpoint}; parts {first + 1}..{man.parts} "
            f"of {man.parts} into {folder}")
        code = _parts(s, opts, cell_bus, first, point, say, running.entry)
    _close_logs(folder, man)
    cp.write_manifest(folder, man)
    return code, man, folder


def _cell_bus(opts: CampaignOptions, s: _Setup, cell_id: str):  # noqa: ANN202 - (CellBus, joined, bus file)
    """How every process of the campaign joins the bus (cellrt.bus.cellbus.CellBus), as `cellrt run` and
    `cellrt dry-run` do it: on the cell, its cell file's bus config, or the running router that
    --bus names; on the fake cell, a bus of its own with fresh credentials, on which the runtime
    may also ask the fake world for a fresh coupon (cellrt.bus.authority.fake_campaign_roles)."""
    from cellrt.bus.authority import fake_campaign_roles
    from cellrt.bus.cellbus import CellBus

    if s.cell is not None:
        bus_file = opts.bus_config or s.cell.bus_config
        joined = opts.endpoint is not None and bus_file is None
        cell_bus = CellBus.join(cell_id, opts.endpoint) if joined else CellBus.open(cell_id, opts.endpoint, bus_file)
        return cell_bus, joined, bus_file
    roles = None if opts.bus_config else fake_campaign_roles()
    return CellBus.open(cell_id, opts.endpoint, opts.bus_config, roles), False, opts.bus_config


def _plant(plan: planlib.Plan) -> dict:
    fake = dict(plan.fake)
    fake.pop("seed", None)
    return fake


def _close_logs(folder: Path, man: cp.Manifest) -> None:
    """The recorder has closed every log by now: record the names it gave them (during the campaign
    it may lag behind the parts, so an entry written at a part's end can miss a log)."""
    for e in man.entries:
        e.logs = cp.logs_of(folder, e)


def _resume_point(folder: Path, e: cp.PartEntry, say):  # noqa: ANN001
    """The interrupted part's state from its last log, or None when it must start again (nothing usable)."""
    from cellrt import resume

    names = cp.logs_of(folder, e)
    if not names:
        say(f"part {e.part}: no log: it starts again")
        return None
    e.logs = names
    try:
        return resume.read(cp.log_path(folder, names[-1]))
    except BadInput as err:
        if "no completed initial capture" in err.problem:  # nothing was recorded, nothing moved
            say(f"part {e.part}: interrupted before its initial capture: it starts again")
            return None
        raise


class _Eta:
    """Cycles left x the mean cycle time so far in this run (parts include their setup)."""

    def __init__(self, cycles_left: int) -> None:
        self.t0 = time.monotonic()
        self.left0 = cycles_left
        self.done = 0

    def text(self, extra_done: int = 0) -> str:
        done = self.done + extra_done
        if done <= 0:
            return "ETA -"
        per = (time.monotonic() - self.t0) / done
        rem = max(0.0, (self.left0 - done) * per)
        return f"ETA {int(rem // 60)}:{int(rem % 60):02d}"


def _parts(s: _Setup, opts: CampaignOptions, cell_bus, first: int, point, say, entry) -> int:  # noqa: ANN001
    from cellrt.dryrun import OperatorConfirm
    from cellrt.sequence import PartInfo, SequenceRuntime, fake_coupon_loader, operator_coupon_loader

    plan, man, folder = s.plan, s.man, s.folder
    operator = s.cell is not None or opts.operator_coupons
    loader = operator_coupon_loader(sys.stdin.isatty()) if operator else fake_coupon_loader
    n_cycles = [len(plan.sequence[k].toolpaths_mm) for k in range(man.parts)]
    eta = _Eta(sum(n_cycles[first:]) - (point.cycle if point is not None else 0))
    cell_text = s.cell.text if s.cell is not None else ""
    options = {"devices": man.devices, "seed": man.seed, "speed": opts.speed, "strip_state": cp.STRIP}
    for k in range(first, man.parts):
        e = man.entry(k)
        if e is None:
            e = cp.PartEntry(part=k, coupon=k, job_id=f"{man.campaign_id}-part{k:03d}")
            man.entries.append(e)
        resume_pt = point if k == first else None
        fresh = resume_pt is None
        e.outcome, e.detail = "running", ""
        cp.write_manifest(folder, man)
        entry.update(job_id=e.job_id)
        info = PartInfo(man.campaign_id, k, man.parts, e.coupon, fresh_coupon=fresh)
        t_part = time.monotonic()
        rt, interrupted, starts = _run_part(
            cell_bus, plan.job.cell_id, say, eta, k == man.parts - 1,
            lambda bus, progress, _info=info, _e=e, _pt=resume_pt: SequenceRuntime(
                plan, bus, _info, loader, progress=progress, job_id=_e.job_id, options=options, resume=_pt,
                confirm=OperatorConfirm(opts.accept_mismatch), cell_file=cell_text),
        )
        result = rt.result
        eta.done += len(starts)
        e.logs = cp.logs_of(folder, e)
        e.wall_s = round(e.wall_s + time.monotonic() - t_part, 4)
        e.cycles = max(0, len(result.cycles) - 1)
        gaps = [b - a for a, b in zip(starts, starts[1:], strict=False)]
        e.cycle_ms_median = round(1e3 * statistics.median(gaps), 3) if gaps else 0.0
        if interrupted:
            e.outcome, e.detail = "running", "interrupted"
            cp.write_manifest(folder, man)
            return 130
        refused = result.outcome == "faulted" and rt.coupon_refused
        e.outcome = "refused" if refused else result.outcome  # type: ignore[assignment]
        e.detail = result.fault
        cp.write_manifest(folder, man)
        say(f"part {k + 1}/{man.parts} (coupon {e.coupon}): {e.outcome}" + (f" ({e.detail})" if e.detail else "")
            + f" in {time.monotonic() - t_part:.1f} s")
        if e.outcome not in ("done", "refused"):
            say(f"campaign stopped at part {k + 1}/{man.parts}: `cellrt resume {folder}` continues it")
            return 1
    return 0


def _run_part(cell_bus, cell_id: str, say, eta: _Eta, last: bool, make) -> tuple[Any, bool, list[float]]:  # noqa: ANN001
    """One part on its own bus session, as the runtime: (the runtime, whether Ctrl-C interrupted it,
    cycle start times)."""
    from cellrt.bus.session import Bus

    starts: list[float] = []

    def progress(line: str) -> None:
        say(f"{line}  [{eta.text(len(starts))}]" if ", cycle " in line else line)

    interrupted = False
    with Bus(cell_bus.config("runtime"), cell_id, "runtime") as bus:
        rt = make(bus, progress)
        rt.cycle_started = lambda j: starts.append(time.monotonic())
        try:
            rt.run()
        except KeyboardInterrupt:
            interrupted = True
            say("interrupted: arm stopped, closing the log")
        time.sleep(AT_END_S if interrupted or last else BETWEEN_PARTS_S)
    return rt, interrupted, starts


def main(opts: CampaignOptions) -> int:
    """Run (or resume) a campaign; the summary comes from the manifest (`cellrt audit FOLDER` reads
    every log: a few seconds for the 80 parts, not spent here)."""
    t0 = time.monotonic()
    code, man, folder = run_campaign(opts)
    n = {k: sum(1 for e in man.entries if e.outcome == k) for k in ("done", "refused", "faulted", "aborted")}
    missing = [e for e in man.entries if e.outcome == "done" and not e.logs]
    out = sys.stdout
    out.write(f"campaign {man.campaign_id}: {n['done']} of {man.parts} parts done, {n['refused']} refused, "
              f"{n['faulted'] + n['aborted']} faulted, {man.parts - n['done'] - n['refused']} left; "
              f"wall {time.monotonic() - t0:.1f} s\n")
    out.write(f"folder: {folder} (`cellrt audit {folder}`, `cellrt train {folder} --out TWIN`)\n")
    out.flush()
    if missing:
        raise CellrtError(f"part {missing[0].part} finished but the recorder left no log for it in {folder}")
    return code

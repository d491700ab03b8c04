"""Campaigns: a sequence plan (the paper's DOE) run part after part, each part its own job and log.

A campaign folder holds one MCAP log per part (named after the part's job id
`<campaign id>-part<k>`; a resumed part adds `.r1`, `.r2`, ...), the log of what
the recorder heard before the first part (`recorder-*.mcap`), the fake strip's
state (`strip.npz`, dry runs), the plan as it was when the campaign started
(`plan.toml`: a resume never re-reads a plan file that may have changed; its
hash is in the manifest) and `manifest.json`: how the campaign runs (devices,
seed, speed) and one entry per part started, written atomically (temporary
file, fsync, rename) before each part starts and after it ends. So an
interruption leaves an entry `running` naming the part to resume.

Entry outcomes: `done` (all the part's cycles recorded), `refused` (the coupon's
initial capture was not flat: nothing moved), `faulted`, `aborted`, `running`
(interrupted, or running now). Only `done` parts are training data.

File names in a manifest are bare names inside the folder (checked when read):
a manifest names logs, it never points anywhere else.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from pathlib import Path
from typing import Any, Literal

import msgspec

from cellrt.errors import BadInput

SCHEMA = "cellrt.campaign/1"
MANIFEST = "manifest.json"
PLAN = "plan.toml"  # the campaign's plan, as it was when the campaign started
STRIP = "strip.npz"
_LOG_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,160}\.mcap$")
Outcome = Literal["running", "done", "refused", "faulted", "aborted"]


class PartEntry(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    part: int  # index into the plan's [[sequence]]
    coupon: int
    job_id: str
    logs: list[str] = []  # the part's logs in order (a resumed part has more than one)
    abandoned: list[str] = []  # logs of an attempt restarted on a fresh coupon (kept, not training data)
    outcome: Outcome = "running"
    detail: str = ""
    cycles: int = 0  # forming cycles recorded
    wall_s: float = 0.0
    cycle_ms_median: float = 0.0  # one open-loop cycle through the runtime, plan to plan


class Manifest(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    schema: str = SCHEMA
    campaign_id: str
    plan_name: str
    plan_path: str
    plan_sha256: str  # of plan.toml in the folder (a resume refuses a plan that changed)
    parts: int  # the campaign runs the plan's first `parts` parts
    devices: str  # fake | protocol | cell
    seed: int = 0
    speed: float = 0.0
    created_utc: str = ""
    next_coupon: int = 0  # a restarted part takes the next coupon no part has used
    entries: list[PartEntry] = []

    def entry(self, part: int) -> PartEntry | None:
        for e in self.entries:
            if e.part == part:
                return e
        return None


def plan_hash(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def write_manifest(folder: Path, man: Manifest) -> Path:
    return write_atomic(folder, MANIFEST, msgspec.json.format(msgspec.json.encode(man), indent=1))


def read_plan_text(folder: Path, man: Manifest) -> str:
    path = folder / PLAN
    try:
        text = path.read_text()
    except (FileNotFoundError, UnicodeDecodeError) as e:
        raise BadInput(str(path), f"cannot read the campaign's plan: {e}") from None
    if plan_hash(text) != man.plan_sha256:
        raise BadInput(str(path), f"has changed since the campaign started (the manifest says sha256 {man.plan_sha256[:12]})")
    return text


def write_atomic(folder: Path, name: str, data: bytes) -> Path:
    """A reader (or a crash) sees the old file or the new one, never half of one."""
    path = folder / name
    tmp = folder / f".{name}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dfd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dfd)  # the rename itself survives a power cut
    finally:
        os.close(dfd)
    return path


def read_manifest(folder: str | Path) -> Manifest:
    folder = Path(folder)
    path = folder / MANIFEST
    if not folder.is_dir():
        raise BadInput(str(folder), "not a campaign folder (no such directory)")
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise BadInput(str(folder), f"not a campaign folder (no {MANIFEST})") from None
    try:
        man = msgspec.json.decode(raw, type=Manifest)
    except msgspec.ValidationError as e:
        raise BadInput(str(path), f"not a campaign manifest: {e}") from None
    except msgspec.DecodeError as e:
        raise BadInput(str(path), f"not valid JSON: {e}") from None
    if man.schema != SCHEMA:
        raise BadInput(f"{path}: schema", f"is {man.schema!r}, expected {SCHEMA!r}")
    for e in man.entries:
        for name in (*e.logs, *e.abandoned):
            if not _LOG_NAME.match(name) or ".." in name:
                raise BadInput(f"{path}: part {e.part}", f"log name {name!r} is not a plain file name in the folder")
    return man


def log_path(folder: Path, name: str) -> Path:
    """A manifest's log in the folder: the closed `.mcap`, else the `.mcap.part` a crash leaves."""
    p = folder / name
    part = p.with_name(p.name + ".part")
    return p if p.exists() or not part.exists() else part


def logs_of(folder: Path, e: PartEntry) -> list[str]:
    """A part's logs as the folder holds them: the recorder writes asynchronously, so a log may
    appear after the manifest entry was written; the recorder's names are the ground truth."""
    return [n for n in part_logs(folder, e.job_id) if n not in e.abandoned]


def part_logs(folder: Path, job_id: str) -> list[str]:
    """The logs the recorder opened for a job in the folder (cellrt.logs.recorder.fresh_log_path's names)."""
    names = set()
    for p in folder.iterdir():
        n = p.name.removesuffix(".part")
        if n == f"{job_id}.mcap" or re.fullmatch(re.escape(job_id) + r"\.r\d+\.mcap", n):
            names.add(n)
    return sorted(names, key=lambda n: (0, 0) if n == f"{job_id}.mcap" else (1, int(n.split(".r")[-1][:-5])))


# --- training data --------------------------------------------------------------------------


def dataset(folder: str | Path):
    """The `done` parts of a campaign as one training set, in part order (cellrt.twin.dataset)."""
    from cellrt.logs.training_set import dataset_from_parts, part_from_logs

    folder = Path(folder)
    man = read_manifest(folder)
    done = sorted((e for e in man.entries if e.outcome == "done"), key=lambda e: e.part)
    if not done:
        raise BadInput(str(folder), f"no finished part in the campaign ({len(man.entries)} started of {man.parts})")
    for e in done:
        if not logs_of(folder, e):
            raise BadInput(str(folder), f"part {e.part} is done but none of its logs ({e.job_id}.mcap) is in the folder")
    parts = [part_from_logs([log_path(folder, n) for n in logs_of(folder, e)], f"{man.campaign_id}#part{e.part}")
             for e in done]
    return dataset_from_parts(parts, str(folder), strict=True)


# --- the summary (`cellrt audit FOLDER`) ----------------------------------------------------


def summary(folder: str | Path) -> dict[str, Any]:
    """Parts done, refused, faulted, interrupted and never started; each log checked by `cellrt audit`."""
    from cellrt.logs import audit

    folder = Path(folder)
    man = read_manifest(folder)
    rows: list[dict[str, Any]] = []
    problems: list[str] = []
    for e in sorted(man.entries, key=lambda e: e.part):
        logs = []
        names = list(dict.fromkeys([*e.logs, *logs_of(folder, e)]))
        if e.outcome == "done" and not names:
            problems.append(f"part {e.part}: done, but no log of it is in the folder")
        for i, name in enumerate(names):
            p = log_path(folder, name)
            if not p.exists():
                problems.append(f"part {e.part}: log {name} is missing")
                logs.append({"file": name, "present": False})
                continue
            s, _ = audit.audit(p)
            bad = _log_problems(s, superseded=i < len(names) - 1)
            logs.append({"file": p.name, "present": True, "outcome": s["outcome"], "truncated": s["truncated"],
                         "integrity_ok": not bad, "problems": bad, "cycles": len(s["cycles"])})
            problems += [f"part {e.part}: {p.name}: {b}" for b in bad]
        last = logs[-1] if logs else None
        if e.outcome == "done" and (last is None or last.get("outcome") != "done"):
            problems.append(f"part {e.part}: the manifest says done, its last log says {last and last.get('outcome')}")
        rows.append({"part": e.part, "coupon": e.coupon, "job_id": e.job_id, "outcome": e.outcome, "detail": e.detail,
                     "cycles": e.cycles, "wall_s": e.wall_s, "logs": logs, "abandoned": list(e.abandoned)})
    started = {e.part for e in man.entries}
    by = {k: [r["part"] for r in rows if r["outcome"] == k] for k in ("done", "refused", "faulted", "aborted", "running")}
    return {
        "folder": str(folder),
        "campaign_id": man.campaign_id,
        "plan": {"name": man.plan_name, "path": man.plan_path, "sha256": man.plan_sha256},
        "devices": man.devices,
        "seed": man.seed,
        "parts_planned": man.parts,
        "parts_done": by["done"],
        "parts_refused": by["refused"],
        "parts_faulted": by["faulted"],
        "parts_aborted": by["aborted"],
        "parts_interrupted": by["running"],
        "parts_missing": [k for k in range(man.parts) if k not in started],
        "wall_s": round(sum(r["wall_s"] for r in rows), 3),
        "integrity_ok": not problems,
        "problems": problems,
        "parts": rows,
    }


def _log_problems(s: dict[str, Any], superseded: bool) -> list[str]:
    """A part log's audit problems, less the two that an interrupted and resumed part must show: the
    interrupted log has no job end (the resume supersedes it), and the resumed log's cycles continue
    the interrupted one's numbering after a re-sync (home, grip, release, capture), which `cellrt
    audit` of one log reads as a broken initial capture. The machine's own transitions are still checked."""
    out = []
    resumed = bool(s["job"] and s["job"]["resumed_from"])
    for p in s["problems"]:
        if superseded and "the job's end is not in it" in p:
            continue
        if resumed and p in s["state_problems"] and (p.startswith("the initial capture") or "did not pass every state" in p):
            continue
        out.append(p)
    return out


def format_summary(s: dict[str, Any]) -> str:
    def ks(xs: list[int]) -> str:
        return ", ".join(str(x) for x in xs) if xs else "-"

    lines = [
        f"campaign  {s['campaign_id']}  ({s['folder']}; {s['devices']} cell, seed {s['seed']})",
        f"plan      {s['plan']['name']} ({s['plan']['path']}, sha256 {s['plan']['sha256'][:12]})",
        f"parts     {len(s['parts_done'])} of {s['parts_planned']} done; refused {len(s['parts_refused'])}, "
        f"faulted {len(s['parts_faulted'])}, aborted {len(s['parts_aborted'])}, "
        f"interrupted {len(s['parts_interrupted'])}, missing {len(s['parts_missing'])}",
        f"refused   {ks(s['parts_refused'])}",
        f"faulted   {ks(s['parts_faulted'] + s['parts_aborted'])}",
        f"interrupted {ks(s['parts_interrupted'])}",
        f"missing   {ks(s['parts_missing'])}",
        f"wall      {s['wall_s']:.1f} s in parts",
    ]
    for r in s["parts"]:
        if r["outcome"] != "done":
            lines.append(f"  part {r['part']:>3} coupon {r['coupon']:>3}: {r['outcome']} ({r['detail'] or '-'}) "
                         f"logs {', '.join(x['file'] for x in r['logs']) or '-'}")
    lines += [f"problem   {p}" for p in s["problems"]]
    lines.append(f"verdict   {'OK' if s['integrity_ok'] else 'FAILED'}")
    return "\n".join(lines) + "\n"


def new_campaign_id(name: str) -> str:
    import uuid

    return f"{name}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"


def describe(man: Manifest) -> dict[str, Any]:
    return json.loads(msgspec.json.encode(man))

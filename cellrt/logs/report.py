"""`cellrt audit LOG --report DIR`: one self-contained HTML page with the paper's figures.

Figures (matplotlib, Agg): deflection per cycle against the target (the paper's Fig. 7a),
the toolpaths per cycle (7b), measured vs predicted per cycle (7c), the change of B at
each RLS update as heatmaps (Fig. 10), errors per cycle, a state timeline and the MPC's
solve times. Each is written as a PNG in DIR and embedded in DIR/index.html as a base64
data URI, so the page opens anywhere on its own. Every string from the log is HTML-escaped
and the page carries a content security policy that allows no script at all.
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cellrt.errors import BadInput
from cellrt.logs.audit import format_text, operator_text, verdict
from cellrt.logs.joblog import JobLog
from cellrt.verdict import describe


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _tracker_y() -> list[float]:
    from cellrt.geometry import TRACKER_Y_MM

    return list(TRACKER_Y_MM)


def _colors(n: int) -> list[Any]:
    """One clearly different colour per cycle: a qualitative palette (a sequential map made
    neighbouring cycles near-identical), the 20-colour one past 10 cycles."""
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _legend(ax: Any, **kw: Any) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def fig_deflection(s: dict[str, Any], plt) -> Any:
    """Fig. 7a: the measured midline after each cycle, and the target."""
    fig, ax = plt.subplots(figsize=(7, 4.2))
    y = _tracker_y()
    if s["initial"]:
        ax.plot(y, s["initial"]["measured_mm"], "o-", color="0.6", lw=1, ms=3, label="cycle 0 (initial)")
    for c, col in zip(s["cycles"], _colors(len(s["cycles"])), strict=True):
        ax.plot(y, c["measured_mm"], "o-", color=col, lw=1.5, ms=4, label=f"cycle {c['index']}")
    if s["plan"] and s["plan"]["target_mm"]:
        ax.plot(y, s["plan"]["target_mm"], "k--", lw=2, label="target")
    ax.set_xlabel("distance from the gripper along the strip (mm)")
    ax.set_ylabel("deflection (mm)")
    ax.set_title("Deflection per cycle against the target (cf. paper Fig. 7a)")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=8, ncol=2)
    return fig


def fig_toolpaths(s: dict[str, Any], plt) -> Any:
    """Fig. 7b: the applied toolpath of each cycle, inside the envelope."""
    from cellrt.twin.chebyshev import y_grid

    fig, ax = plt.subplots(figsize=(7, 4.2))
    y = y_grid()
    for c, col in zip(s["cycles"], _colors(len(s["cycles"])), strict=True):
        if c["toolpath_mm"]:
            ax.plot(y, c["toolpath_mm"], "o-", color=col, ms=3, label=f"cycle {c['index']}")
    if s["plan"]:
        lo, hi = s["plan"]["envelope_mm"]
        ax.axhline(lo, color="r", ls=":", lw=1, label="envelope")
        ax.axhline(hi, color="r", ls=":", lw=1)
    ax.set_xlabel("y along the toolpath (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_title("Toolpath per cycle (cf. paper Fig. 7b)")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=8, ncol=2)
    return fig


def fig_predicted(s: dict[str, Any], plt) -> Any:
    """Fig. 7c: measured vs the twin's prediction, one panel per cycle."""
    cycles = s["cycles"]
    n = max(1, len(cycles))
    cols = min(3, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.8 * rows), squeeze=False, sharey=True,
                             layout="constrained")
    y = _tracker_y()
    for i, ax in enumerate(axes.flat):
        if i >= len(cycles):
            ax.set_visible(False)
            continue
        c = cycles[i]
        ax.plot(y, c["measured_mm"], "o-", color="C0", ms=3, label="measured")
        if c["predicted_mm"]:
            ax.plot(y, c["predicted_mm"], "s--", color="C1", ms=3, label="predicted")
        err = c["prediction_error_mm"]
        ax.set_title(f"cycle {c['index']}" + ("" if err is None else f": max |x - pred| {err:.2f} mm"), fontsize=9)
        ax.grid(alpha=0.3)
        if i == 0:
            _legend(ax, fontsize=7)
    fig.suptitle("Measured vs predicted per cycle (cf. paper Fig. 7c)")
    fig.supxlabel("distance from the gripper (mm)", fontsize=9)
    fig.supylabel("deflection (mm)", fontsize=9)
    return fig


def fig_delta_b(log: JobLog, plt) -> Any:
    """Fig. 10: delta B (d_z x p) at each RLS update; the last rows are the PCA states."""
    import numpy as np

    ups = [u for _, u in sorted(log.rls.items())]
    if not ups:
        fig, ax = plt.subplots(figsize=(7, 1.6))
        ax.text(0.5, 0.5, "no RLS update in this log: B was never changed", ha="center", va="center")
        ax.set_axis_off()
        return fig
    from matplotlib.colors import SymLogNorm

    mats = [np.asarray(u.delta_b, dtype=float) for u in ups]
    vmax = max(float(np.max(np.abs(d))) for d in mats) or 1.0
    # A few rows change by orders of magnitude more than the rest: on a linear scale every other
    # cell is white. Linear within 1 % of the largest change, logarithmic beyond.
    norm = SymLogNorm(linthresh=vmax * 1e-2, vmin=-vmax, vmax=vmax, base=10)
    fig, axes = plt.subplots(1, len(mats), figsize=(max(4.0, 1.9 * len(mats)) + 1, 5.2), squeeze=False,
                             sharey=True, layout="constrained")
    im = None
    for ax, d, u in zip(axes.flat, mats, ups, strict=True):
        im = ax.imshow(d, aspect="auto", cmap="RdBu_r", norm=norm, interpolation="nearest")
        ax.set_xticks(range(d.shape[1]), [f"T{j}" for j in range(d.shape[1])], fontsize=8)
        ax.set_title(f"cycle {u.cycle}\n{u.trigger.replace('_', ' ')}", fontsize=9)
    axes.flat[0].set_ylabel("row of B (observables, then the PCA states)")
    fig.colorbar(im, ax=list(axes.flat), shrink=0.8, label="change of B (symmetric log scale)")
    fig.suptitle("Change of B at each RLS update (cf. paper Fig. 10)")
    return fig


def fig_errors(s: dict[str, Any], plt) -> Any:
    fig, ax = plt.subplots(figsize=(7, 3.4))
    rows = ([{"index": 0, "max_error_mm": s["initial"]["max_error_mm"], "prediction_error_mm": None}]
            if s["initial"] else []) + s["cycles"]
    ax.plot([r["index"] for r in rows], [r["max_error_mm"] for r in rows], "o-", label="max |measured - target|")
    pe = [(r["index"], r["prediction_error_mm"]) for r in rows if r["prediction_error_mm"] is not None]
    if pe:
        ax.plot(*zip(*pe, strict=True), "s--", label="max |measured - predicted|")
    for c in s["cycles"]:
        if c["rls_updated"]:
            ax.axvline(c["index"], color="0.8", lw=6, zorder=0)
    tol = s.get("tolerance_mm") or (s["plan"] or {}).get("tolerance_mm")
    if tol:
        ax.axhline(tol, color="g", ls=":", lw=1.5, label=f"tolerance {tol:g} mm")
    # Errors are never negative: a linear axis from 0, every cycle from 0 on shown.
    ax.set_ylim(bottom=0)
    if rows:
        ax.set_xlim(rows[0]["index"] - 0.4, rows[-1]["index"] + 0.4)
        ax.set_xticks([r["index"] for r in rows])
    ax.set_xlabel("cycle (grey band: RLS update)")
    ax.set_ylabel("mm")
    ax.set_title("Errors per cycle")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=8)
    return fig


def fig_timeline(log: JobLog, plt) -> Any:
    """Each state entered, as a bar from its entry to the next transition."""
    trs = log.transitions
    fig, ax = plt.subplots(figsize=(9, 3.6))
    if not trs:
        ax.text(0.5, 0.5, "no state transitions in this log", ha="center", va="center")
        ax.set_axis_off()
        return fig
    t0 = trs[0].stamp_ns - int(trs[0].elapsed_ms * 1e6)
    order: list[str] = []
    for t in trs:
        for st in (t.source, t.dest):
            if st not in order:
                order.append(st)
    end_ns = log.last_ns if log.last_ns is not None else trs[-1].stamp_ns
    spans: dict[str, list[tuple[float, float]]] = {}
    starts = [(trs[0].source, t0)] + [(t.dest, t.stamp_ns) for t in trs]
    for (st, a), nxt in zip(starts, [t.stamp_ns for t in trs] + [max(end_ns, trs[-1].stamp_ns)], strict=True):
        spans.setdefault(st, []).append(((a - t0) / 1e9, max(nxt - a, 0) / 1e9))
    cols = {st: f"C{i % 10}" for i, st in enumerate(order)}
    for i, st in enumerate(order):
        ax.broken_barh(spans.get(st, []), (i - 0.4, 0.8), color=cols[st])
    ax.set_yticks(range(len(order)), order, fontsize=8)
    ax.invert_yaxis()
    # Operator events (purple) and faults (red) as marked instants over every state.
    marks = [((e.stamp_ns - t0) / 1e9, f"{e.action} {e.outcome}", "purple") for e in log.operator_events]
    marks += [((f.stamp_ns - t0) / 1e9, f"fault: {f.node}", "red") for f in log.faults]
    for i, (x, text, col) in enumerate(sorted(marks)):
        ax.axvline(x, color=col, lw=1.2, ls="--")
        ax.annotate(text, (x, 1.0), xycoords=("data", "axes fraction"), xytext=(2, -10 - 10 * (i % 3)),
                    textcoords="offset points", fontsize=7, color=col)
    ax.set_xlabel("time since the job started (s)" + ("; purple: operator, red: fault" if marks else ""))
    ax.set_title("State timeline", pad=14 if marks else 6)
    ax.grid(axis="x", alpha=0.3)
    return fig


def fig_solve(s: dict[str, Any], log: JobLog, plt) -> Any:
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ks = [c["index"] for c in s["cycles"]]
    ms = [c["solve_ms"] for c in s["cycles"]]
    planned = {k: p for k, p in log.plans.items() if k not in ks}
    ax.bar(ks, ms, color="C2", label="solve (applied plan)")
    if planned:
        ax.bar(list(planned), [p.solve_ms for p in planned.values()], color="0.7", label="solve (cycle not finished)")
    for k, v in zip(ks, ms, strict=True):
        it = log.plans[k].iterations if k in log.plans else None
        ax.text(k, v, f"{v:.1f}" + (f"\n{it} it" if it is not None else ""), ha="center", va="bottom", fontsize=7)
    top = max([*ms, *(p.solve_ms for p in planned.values()), 0.0])
    if top > 0:
        ax.set_ylim(0, top * 1.35)  # room for the two-line labels below the title and the legend
    if ks:
        ax.set_xticks(sorted(set(ks) | set(planned)))
    ax.set_xlabel("cycle")
    ax.set_ylabel("MPC solve (ms)")
    ax.set_title("MPC solve time per cycle")
    ax.grid(axis="y", alpha=0.3)
    if ks or planned:
        _legend(ax, fontsize=8)
    return fig


FIGURES: tuple[tuple[str, str, Callable[[dict[str, Any], JobLog, Any], Any]], ...] = (
    ("deflection.png", "Deflection per cycle vs target (Fig. 7a)", lambda s, lg, plt: fig_deflection(s, plt)),
    ("toolpaths.png", "Toolpaths per cycle (Fig. 7b)", lambda s, lg, plt: fig_toolpaths(s, plt)),
    ("predicted.png", "Measured vs predicted (Fig. 7c)", lambda s, lg, plt: fig_predicted(s, plt)),
    ("delta_b.png", "Change of B at each RLS update (Fig. 10)", lambda s, lg, plt: fig_delta_b(lg, plt)),
    ("errors.png", "Errors per cycle", lambda s, lg, plt: fig_errors(s, plt)),
    ("timeline.png", "State timeline", lambda s, lg, plt: fig_timeline(lg, plt)),
    ("solve_times.png", "MPC solve times", lambda s, lg, plt: fig_solve(s, lg, plt)),
)

# The banner's colour by verdict (met green, not met amber, faulted red, aborted purple, unknown grey).
VERDICT_COLOURS = {"met": "#2e7d32", "not_met": "#e68a00", "faulted": "#c62828", "aborted": "#6a1b9a", "none": "#757575"}

_CSS = """
body{font-family:system-ui,sans-serif;margin:24px;color:#222;background:#fafafa;max-width:1100px}
h1{font-size:22px} h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:13px} td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#eee} td.l{text-align:left}
.ok{background:#d9f2d9;border:1px solid #6c6;padding:8px} .bad{background:#f8d7d7;border:1px solid #c66;padding:8px}
.warn{background:#fff3cd;border:1px solid #cb6;padding:8px}
.verdict{font-size:20px;font-weight:bold;padding:12px;margin:8px 0;border-radius:4px;color:#fff}
%VERDICTS%
.integrity{margin:8px 0}
img{max-width:100%;border:1px solid #ddd;background:#fff;margin:6px 0} pre{font-size:12px;background:#fff;padding:8px;overflow:auto}
""".replace("%VERDICTS%", " ".join(f".v-{k}{{background:{c}}}" for k, c in VERDICT_COLOURS.items()))


def _e(v: Any) -> str:
    return html.escape(str(v), quote=True)


def _f(v: float | None, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def _cycles_table(s: dict[str, Any]) -> str:
    head = "<tr><th>cycle</th><th>max |x-r| mm</th><th>max |x-pred| mm</th><th>RLS</th><th>solve ms</th><th>status</th></tr>"
    rows = []
    if s["initial"]:
        rows.append(f"<tr><td>0</td><td>{s['initial']['max_error_mm']:.2f}</td><td>-</td><td>-</td><td>-</td><td>-</td></tr>")
    for c in s["cycles"]:
        rls = _e(c["rls_trigger"] or "yes") if c["rls_updated"] else ""
        rows.append(f"<tr><td>{c['index']}</td><td>{c['max_error_mm']:.2f}</td><td>{_f(c['prediction_error_mm'])}</td>"
                    f"<td class=l>{rls}</td><td>{c['solve_ms']:.2f}</td><td class=l>{_e(c['solve_status'] or '-')}</td></tr>")
    return f"<table>{head}{''.join(rows)}</table>"


def _utc(ns: int | None) -> str:
    import datetime as dt

    if not ns:
        return "-"
    return dt.datetime.fromtimestamp(ns / 1e9, dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _facts(s: dict[str, Any]) -> str:
    job, plan = s["job"] or {}, s["plan"] or {}
    tol = s.get("tolerance_mm")
    facts = [
        ("log", s["file"]), ("job", job.get("job_id", "-")), ("started", _utc(job.get("started_ns"))),
        ("plan", plan.get("name", "-")), ("plan file", job.get("plan_path") or "- (not recorded)"),
        ("plan sha256", job.get("plan_sha256") or "-"),
        ("tolerance", "-" if tol is None else f"{tol:g} mm in at most {plan.get('max_cycles', '?')} cycles"),
        ("seed", "-" if job.get("seed") is None else str(job["seed"])),
        ("cell", job.get("cell_id", "-")), ("software", f"cellrt {job.get('software_version', '?')}"),
        ("twin", f"{job.get('twin_path', '-')} (sha256 {job.get('twin_hash', '-') or '-'})"),
        ("adaptation", "-" if job.get("adapt") is None else ("on" if job["adapt"] else "off")),
        ("outcome", s["outcome"] or "(no end record)"), ("final max |x - r|", f"{_f(s['final_max_error_mm'])} mm"),
        ("verdict", describe(s.get("verdict"), s["final_max_error_mm"], tol)),
        ("faults", str(len(s["faults"]))),
        ("recorder", "-" if s["recorder"] is None else
         f"received {s['recorder']['received']}, written {s['recorder']['written']}, dropped {s['recorder']['dropped']}"),
    ]
    return "<table>" + "".join(f"<tr><th>{_e(k)}</th><td class=l>{_e(v)}</td></tr>" for k, v in facts) + "</table>"


def _page(s: dict[str, Any], images: list[tuple[str, str, str]]) -> str:
    cls = "bad" if not s["integrity_ok"] else ("warn" if s["truncated"] or not s["complete"] else "ok")
    problems = "".join(f"<li>{_e(p)}</li>" for p in s["problems"])
    faults = "".join(f"<li>{_e(f['severity'])} from {_e(f['node'])} in {_e(f['state'] or '?')}: {_e(f['cause'])}"
                     f"{(' (' + _e(f['detail']) + ')') if f['detail'] else ''}</li>" for f in s["faults"])
    figs = "".join(f"<h2>{_e(title)}</h2><img alt='{_e(title)}' src='data:image/png;base64,{data}'>"
                   for _, title, data in images)
    v = s.get("verdict")
    banner = (f"<div class='verdict v-{_e(v or 'none')}' id='verdict'>"
              f"{_e(describe(v, s['final_max_error_mm'], s.get('tolerance_mm')))}</div>")
    ops = "".join(f"<li>{_e(_utc(e['stamp_ns']))}: {_e(operator_text(e))}</li>" for e in s.get("operator_events", []))
    title = f"cellrt audit: {(s['job'] or {}).get('job_id', s['file'])}"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="default-src 'none'; img-src data:; style-src 'unsafe-inline'">
<title>{_e(title)}</title><style>{_CSS}</style></head><body>
<h1>{_e(title)}</h1>
{banner}
<div class="{cls} integrity" id="integrity">log: <b>{_e(verdict(s))}</b>{f'<ul>{problems}</ul>' if problems else ''}</div>
<h2>Job</h2>{_facts(s)}
<h2>Cycles</h2>{_cycles_table(s)}
{f'<h2>Faults</h2><ul>{faults}</ul>' if faults else ''}
<h2>Operator events</h2>{f'<ul>{ops}</ul>' if ops else '<p>none: no pause, resume, abort or question</p>'}
{figs}
<h2>Summary as text</h2><pre>{_e(format_text(s))}</pre>
</body></html>
"""


def write_report(summary: dict[str, Any], log: JobLog, out_dir: str | Path) -> Path:
    """Write the PNGs and index.html into out_dir; returns the page's path."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise BadInput(str(out), f"cannot create the report directory ({e.strerror or e})") from None
    if not out.is_dir():
        raise BadInput(str(out), "is not a directory")
    plt = _plt()
    images: list[tuple[str, str, str]] = []
    for name, title, make in FIGURES:
        fig = make(summary, log, plt)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
        plt.close(fig)
        png = buf.getvalue()
        (out / name).write_bytes(png)
        images.append((name, title, base64.b64encode(png).decode("ascii")))
    index = out / "index.html"
    index.write_text(_page(summary, images), encoding="utf-8")
    return index

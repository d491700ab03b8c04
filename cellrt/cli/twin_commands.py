"""`cellrt train` and `cellrt twin show|export`.

Registering imports nothing heavy; the handlers import numpy/rich (and, for
training, torch) only when they run.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def register(sub) -> None:
    p = sub.add_parser("train", help="train a digital twin (PCA + Chebyshev + deep Koopman) from experiments")
    p.add_argument(
        "data",
        nargs="+",
        metavar="DATA",
        help="training data: MCAP job logs, or NPZ files with X (parts x (N+1) x 8 mm) and U (parts x N x 20 mm)",
    )
    p.add_argument(
        "--out", required=True, metavar="TWIN", help="twin file to write (conventionally *.twin.npz)"
    )
    p.add_argument(
        "--config", metavar="FILE", help="training config (.toml or .json); defaults are the paper's"
    )
    p.add_argument(
        "--replicates",
        type=int,
        default=1,
        metavar="N",
        help="repeated shuffled splits (the paper: 15); replicate 0 is saved",
    )
    p.add_argument(
        "--seed", type=int, default=None, metavar="N", help="overrides the config's seed (split and weights)"
    )
    p.add_argument("--reproducible", action="store_true",
                   help="leave the creation time and the training's timings out of the header: the same data, "
                   "config and software give the same file, bit for bit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler="cellrt.cli.twin_commands:train_main")

    t = sub.add_parser("twin", help="inspect or export a twin file")
    tsub = t.add_subparsers(dest="twin_command", metavar="ACTION", required=True)
    s = tsub.add_parser("show", help="metrics, shapes and provenance of a twin")
    s.add_argument("twin", metavar="TWIN")
    s.add_argument("--json", action="store_true", help="one JSON object on stdout")
    s.set_defaults(handler="cellrt.cli.twin_commands:show_main")
    e = tsub.add_parser("export", help="write A, B, PCA, Chebyshev basis and weights as a plain npz")
    e.add_argument("twin", metavar="TWIN")
    e.add_argument("--npz", required=True, metavar="FILE")
    e.set_defaults(handler="cellrt.cli.twin_commands:export_main")


# --- train -------------------------------------------------------------------------


def train_main(args) -> int:
    import msgspec

    from cellrt.errors import BadInput
    from cellrt.logs import training_set
    from cellrt.twin import train, twinfile

    cfg = train.load_config(args.config)
    if args.seed is not None:
        cfg = msgspec.structs.replace(cfg, seed=args.seed)
    if args.replicates < 1:
        raise BadInput("--replicates", f"must be >= 1, got {args.replicates}")
    out = Path(args.out)
    if out.is_dir():
        raise BadInput(
            str(out), "is a directory; --out names the twin file to write (e.g. plans/twins/default.twin.npz)"
        )
    from cellrt import campaign

    data = training_set.load(args.data, folder=campaign.dataset)
    try:
        train.check_sizes(data, cfg)
    except BadInput as e:  # it says "DATA": name the file(s) the parts came from instead
        raise BadInput(" + ".join(args.data), e.problem) from None

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    err = Console(stderr=True)
    progress = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[loss]}"),
        TimeElapsedColumn(),
        console=err,
        disable=args.quiet,
        transient=False,
    )
    tasks: dict[int, Any] = {}

    def on_epoch(rep: int, epoch: int, info: dict[str, float]) -> None:
        if rep not in tasks:
            for prev in tasks.values():
                progress.update(prev, completed=cfg.epochs)
            tasks[rep] = progress.add_task(
                f"replicate {rep + 1}/{args.replicates}", total=cfg.epochs, loss=""
            )
        progress.update(tasks[rep], completed=epoch + 1, loss=f"loss {info.get('loss', float('nan')):.4g}")

    with progress:
        run = train.train(data, cfg, args.replicates, on_epoch)
        for t in tasks.values():
            progress.update(t, completed=cfg.epochs)
    header = train.reproducible(run.header) if args.reproducible else run.header
    try:
        digest = twinfile.save(out, run.saved.twin, header, run.extras)
    except OSError as e:
        raise BadInput(str(out), f"cannot write the twin file ({e.strerror or e})") from None
    print_report(run, args.out, digest)
    return 0


def print_report(run, out: str, digest: str) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console(file=sys.stdout, width=110)
    m = run.saved.metrics
    t = Table(title="validation (replicate 1, the saved twin)")
    t.add_column("tracker", justify="right")
    t.add_column("one-step MAE mm", justify="right")
    t.add_column("multi-step MAE mm", justify="right")
    t.add_column("DMDc one-step MAE mm", justify="right")
    for i, (a, b, c) in enumerate(
        zip(
            m["val_one_step_mae_per_tracker_mm"],
            m["val_multi_step_mae_per_tracker_mm"],
            m["dmdc_val_one_step_mae_per_tracker_mm"],
            strict=True,
        )
    ):
        t.add_row(str(i + 1), f"{a:.3f}", f"{b:.3f}", f"{c:.3f}")
    t.add_row(
        "all",
        f"{m['val_one_step_mae_mm']:.3f}",
        f"{m['val_multi_step_mae_mm']:.3f}",
        f"{m['dmdc_val_one_step_mae_mm']:.3f}",
    )
    con.print(t)
    info = run.saved.fit_info
    con.print(
        f"spectral radius of A {m['spectral_radius']:.4f} (DMDc {m['dmdc_spectral_radius']:.4f})"
        f"{'  [A projected: never stable at a check]' if m['stability_projected'] else ''}; "
        f"DMDc multi-step MAE {m['dmdc_val_multi_step_mae_mm']:.3f} mm; "
        f"tip one-step errors within 5 mm: {100 * m['tip_within_5mm_frac']:.1f} %; "
        f"PCA variance explained {100 * m['pca_variance_explained']:.3f} %"
    )
    con.print(
        f"best epoch {info['best_epoch']} of {info['epochs_run']} run; {info['total_s']:.1f} s training "
        f"({info['per_epoch_ms']:.1f} ms/epoch)"
    )
    reps = run.header["metrics"].get("replicates")
    if reps:
        r = Table(title=f"{reps['count']} shuffled splits: validation MAE distribution (mm)")
        for col in ("", "mean", "median", "min", "max", "std"):
            r.add_column(col, justify="right")
        for key, label in (
            ("val_one_step_mae_mm", "deep one-step"),
            ("val_multi_step_mae_mm", "deep multi-step"),
            ("dmdc_val_one_step_mae_mm", "DMDc one-step"),
            ("spectral_radius", "spectral radius"),
        ):
            s = reps[key]
            r.add_row(label, *(f"{s[k]:.4f}" for k in ("mean", "median", "min", "max", "std")))
        con.print(r)
    con.print(f"wrote {out} (sha256 {digest[:16]}...)")


# --- twin show / export ------------------------------------------------------------


def show_dict(path: str) -> dict[str, Any]:
    from cellrt.twin import twinfile

    twin = twinfile.load(path)
    h = twin.header
    m = h.get("metrics", {})
    keys = (
        "val_one_step_mae_mm",
        "val_multi_step_mae_mm",
        "dmdc_val_one_step_mae_mm",
        "dmdc_val_multi_step_mae_mm",
        "tip_within_5mm_frac",
        "pca_variance_explained",
        "val_one_step_mae_per_tracker_mm",
        "stability_projected",
        "replicates",
    )
    out: dict[str, Any] = {k: m.get(k) for k in keys if k in m}
    out["spectral_radius"] = (
        twin.spectral_radius
    )  # recomputed from the verified A, not trusted from the header
    out.update(
        file=str(path),
        hash=h["content_sha256"],
        format=h.get("format"),
        format_version=h.get("version"),
        software_version=h.get("software_version"),
        created_utc=h.get("created_utc") or ("reproducible build" if h.get("reproducible") else "unknown"),
        data_hash=h.get("data_hash"),
        data=h.get("data"),
        arch=h.get("arch"),
        config=h.get("config"),
        training=h.get("training"),
    )
    return out


def show_main(args) -> int:
    d = show_dict(args.twin)
    if args.json:
        sys.stdout.write(json.dumps(d) + "\n")
        return 0
    a = d["arch"]
    lines = [
        f"twin {d['file']}  (format {d['format']} v{d['format_version']}, cellrt {d['software_version']}, {d['created_utc']})",
        f"  hash {d['hash']}",
        f"  data {d['data_hash']}  ({d['data']['parts']} parts x {d['data']['cycles']} cycles)",
        f"  arch r={a['r']} p={a['p']} n_obs={a['n_obs']} d_z={a['d_z']} enc {a['hidden_enc']} dec {a['hidden_dec']} {a['activation']}",
        f"  spectral radius {d['spectral_radius']:.4f}",
    ]
    for k in (
        "val_one_step_mae_mm",
        "val_multi_step_mae_mm",
        "dmdc_val_one_step_mae_mm",
        "tip_within_5mm_frac",
        "pca_variance_explained",
    ):
        if d.get(k) is not None:
            lines.append(f"  {k:<28} {d[k]:.4f}")
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


def export_main(args) -> int:
    from cellrt.twin import twinfile

    twin, extras = twinfile.load_with_extras(args.twin)
    twinfile.export_plain(twin, args.npz, extras)
    sys.stderr.write(f"wrote {args.npz}\n")
    return 0

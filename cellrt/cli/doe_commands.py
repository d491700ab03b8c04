"""`cellrt doe`: the paper's design of experiments as a plan, or simulated on the surrogate plant."""

from __future__ import annotations

import argparse
import sys

# Defaults under logs/ (ignored by git): a design made with another seed must never overwrite the
# shipped plans/doe.toml by accident; `--out plans/doe.toml` regenerates it on purpose.
DEFAULT_PLAN = "logs/doe-seed{seed}.toml"
DEFAULT_NPZ = "doe.npz"


def register(sub) -> None:
    p = sub.add_parser(
        "doe",
        help="write the design of experiments as a plan (or --simulate it on the fake plant)",
        description="20 base toolpaths (16 down, 4 up) combined 6 at a time by Latin hypercube "
        "sampling into 80 sequences. Without --simulate: a TOML plan (default logs/doe-seed<SEED>.toml; "
        "the shipped plans/doe.toml is seed 0). "
        "With --simulate: run every sequence on its own coupon of the surrogate plant and "
        "write the training set as NPZ (X: parts x 7 x 8 mm, U: parts x 6 x 20 mm).",
    )
    p.add_argument(
        "--out",
        metavar="FILE",
        help=f"output file (default {DEFAULT_PLAN.replace('{seed}', '<SEED>')}, or {DEFAULT_NPZ} with --simulate)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the design and, with --simulate, of the plant (overrides a [fake] seed)",
    )
    p.add_argument("--parts", type=int, help="number of sequences (default 80; coverage: 160)")
    p.add_argument("--design", choices=("paper", "coverage"), default="paper",
                   help="paper: the paper's single-mode curves (default); coverage: the toolpaths the "
                   "forming planner makes, every Chebyshev term across its box (cellrt/doe.py)")
    p.add_argument("--simulate", action="store_true", help="run the design on the surrogate plant, write NPZ")
    p.add_argument("--frames", type=int, default=10, help="Vicon frames averaged per snapshot (--simulate)")
    p.add_argument(
        "--fake", metavar="TOML", help="take PlantParams from this file's [fake] table (--simulate)"
    )
    p.set_defaults(handler="cellrt.cli.doe_commands:main")


def _plant_params(path: str | None):
    import tomllib

    from cellrt.errors import BadInput
    from fakes.plant import PlantParams

    if not path:
        return PlantParams()
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except OSError as e:
        raise BadInput(path, f"cannot read: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise BadInput(path, f"not valid TOML: {e}") from None
    return PlantParams.from_dict(doc.get("fake", {}), f"{path} [fake]")


def main(args: argparse.Namespace) -> int:
    from cellrt import doe
    from cellrt.errors import BadInput

    coverage = args.design == "coverage"
    parts = args.parts if args.parts is not None else (doe.COVERAGE_PARTS if coverage else doe.N_PARTS)
    if parts < 1:
        raise BadInput("--parts", f"must be >= 1, got {parts}")
    if args.seed < 0:
        raise BadInput("--seed", f"must be >= 0, got {args.seed}")
    d = doe.coverage_design(args.seed, parts) if coverage else doe.design(args.seed, parts)
    if not args.simulate:
        if args.fake:
            raise BadInput("--fake", "only meaningful with --simulate")
        path = doe.write_plan(d, args.out or DEFAULT_PLAN.format(seed=args.seed))
        sys.stderr.write(f"cellrt doe: wrote {path} ({d.parts} sequences x {d.cycles} cycles)\n")
        return 0
    out = args.out or DEFAULT_NPZ
    if not out.endswith(".npz"):
        raise BadInput("--out", f"--simulate writes an .npz file, got {out!r}")
    params = _plant_params(args.fake)
    arrays = doe.simulate(d, params.replace(seed=args.seed), frames=args.frames)
    path = doe.save_npz(arrays, out)
    tip = arrays["X"][:, -1, -1]
    sys.stderr.write(
        f"cellrt doe: wrote {path} ({d.parts} parts x {d.cycles} cycles; tip after the last cycle "
        f"median {float(sorted(tip)[len(tip) // 2]):.1f} mm, range {tip.min():.1f}..{tip.max():.1f} mm)\n"
    )
    return 0

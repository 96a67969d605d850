"""``python -m model.eval --checkpoints checkpoints/ --split val --out results/ [--quick]``

Regenerates the paper's tables on this project's data (see ``model/eval/run.py``): OUT/README.md (each
claim and whether this run reproduces it), tables.md, results.json, DriveLM-format predictions and
plots/*.png. A missing val split is generated (``python -m model.data.world --out data/val --split val``:
4 scenes of 5 s). ``--quick`` runs every table on a tiny generated split (cached in --data-cache) with one
or two questions per table: a smoke test of the wiring, not a result.

Exit status: 0 done, 2 bad arguments or data.
"""

from __future__ import annotations

import os

# Passive OpenMP waits: spinning threads starve each other on a shared CPU (see model/train/__main__.py).
# Read once when torch loads its OpenMP runtime, so this must precede ``import torch``.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import dataclasses
import sys
from pathlib import Path

from model.data.sample import DataError
from model.eval.options import Caps, EvalOptions
from model.eval.run import EvalError, Progress, default_data_cache, ensure_split, quick_data, run_evaluation

TRAIN_SCENES = 12  # scripts/train_shipped.sh's default


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m model.eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--checkpoints", type=Path, default=Path("checkpoints"), help="holds baseline/, distilled/"
    )
    parser.add_argument("--ablations", type=Path, default=Path("runs/ablations"), help="the ablation runs")
    parser.add_argument("--split", default="val", help="evaluation split name (default val)")
    parser.add_argument("--data", type=Path, help="its dataroot (default data/SPLIT)")
    parser.add_argument(
        "--train-data", type=Path, default=Path("data/train"), help="baselines are fitted here"
    )
    parser.add_argument("--out", type=Path, required=True, help="results folder (replaced atomically)")
    parser.add_argument("--quick", action="store_true", help="tiny generated split, 1-2 questions per table")
    parser.add_argument("--data-cache", type=Path, help="where --quick keeps its generated splits")
    defaults = Caps()
    for field in dataclasses.fields(Caps):
        if field.type in ("int", "int | None"):
            parser.add_argument(
                f"--{field.name.replace('_', '-')}",
                type=int,
                help=f"default {getattr(defaults, field.name)} (None: no cap); --quick sets its own",
            )
    parser.add_argument("--no-meteor", action="store_true", help="skip METEOR (~15 s of JVM per model)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    caps = Caps.quick() if args.quick else Caps()
    overrides = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(Caps)
        if f.type in ("int", "int | None") and getattr(args, f.name, None) is not None
    }
    caps = dataclasses.replace(caps, **overrides, **({"meteor": False} if args.no_meteor else {}))
    progress = Progress()
    try:
        if args.quick:
            data, train = quick_data(args.data_cache or default_data_cache(), progress)
        else:
            data = args.data or Path("data") / args.split
            train = args.train_data
            if args.split == "val":
                ensure_split(data, "val", None, progress)
            ensure_split(train, "train", TRAIN_SCENES, progress)
        options = EvalOptions(
            checkpoints=args.checkpoints,
            ablations=args.ablations,
            split=args.split,
            data=data,
            train_data=train,
            out=args.out,
            quick=args.quick,
            caps=caps,
        )
        run_evaluation(options, "python -m model.eval " + " ".join(sys.argv[1:] if argv is None else argv))
    except (DataError, EvalError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``python -m model.data.world --out DIR --split {demo,train,val} [--scenes N] [--seed S] ...``

Generates one split of the demo world as a nuScenes-format dataset with DriveLM and Ego3D questions
(see ``model/data/world/generate.py``). Unset options take the split's defaults (demo: 2 scenes,
seed 0; train: 8 scenes, seed 1000; val: 4 scenes of 5 s, seed 2000; scale 0.5, 20 s scenes).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from model.data.world.generate import (
    DEFAULT_SCALE,
    DEFAULT_SCENES,
    SPLIT_SECONDS,
    DEFAULT_SEED,
    SPLITS,
    default_config,
    generate_split,
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.data.world", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="dataroot to write into (created if missing)")
    parser.add_argument("--split", choices=SPLITS, required=True)
    parser.add_argument("--scenes", type=int, help=f"number of scenes (default {DEFAULT_SCENES})")
    parser.add_argument("--seed", type=int, help=f"split seed (default {DEFAULT_SEED})")
    parser.add_argument(
        "--scale", type=float, help=f"camera size as a fraction of 1600x900 (default {DEFAULT_SCALE})"
    )
    parser.add_argument("--seconds", type=float, help=f"scene length in seconds (default {SPLIT_SECONDS})")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--overwrite", action="store_true", help="replace the split if it exists")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    try:
        config = default_config(
            args.split,
            scenes=args.scenes,
            seed=args.seed,
            scale=args.scale,
            seconds=args.seconds,
            workers=args.workers,
        )
    except ValueError as e:
        parser.error(str(e))
    start = time.perf_counter()
    try:
        generate_split(args.out, config, overwrite=args.overwrite, progress=not args.quiet)
    except FileExistsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if not args.quiet:
        elapsed = time.perf_counter() - start
        print(f"wrote {config.version} ({config.scenes} scenes) to {args.out} in {elapsed:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``python scripts/keep_modules.py SRC DST MODULE...``: DST gets the checkpoint at SRC with only the named
modules (and SRC's run.json, so the model card of what is trained from DST lists SRC's stages first).

The init of a stage that trains the other modules anew, as the experiments under results/experiments/
use it: align from the shipped baseline's encoder and head alone. Exit status: 0 done, 2 bad input."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from model.lm.checkpoint import CheckpointError, save_module_subset
from model.train.loop import RUN_FILE


def main(argv: list[str]) -> int:
    if len(argv) < 3:
        print(__doc__.split("\n\n")[0], file=sys.stderr)
        return 2
    source, target, names = Path(argv[0]), Path(argv[1]), argv[2:]
    try:
        save_module_subset(source, target, names)
    except (CheckpointError, FileExistsError) as e:
        print(f"keep_modules: {e}", file=sys.stderr)
        return 2
    if (source / RUN_FILE).is_file():
        shutil.copy(source / RUN_FILE, target / RUN_FILE)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

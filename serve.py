"""BEVLM Viewer entry point. The viewer itself (issue 5) is not built yet: for now this prepares the
demo world the viewer will open and says so."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataroot", type=Path, default=Path("data/demo"), help="nuScenes-format dataset")
    args = parser.parse_args(argv)
    from model.data.world.generate import ensure_demo

    root = ensure_demo(args.dataroot)
    print(f"demo world ready at {root}")
    print("the interactive viewer is not built yet (issue 5); nothing to serve.")
    return 0


if __name__ == "__main__":
    sys.exit(main())

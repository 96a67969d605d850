"""Scores a nuScenes detection submission with nuscenes-devkit's own DetectionEval; run with the devkit's
venv (.venv-devkit). Prints the metrics summary as one JSON object.

usage: devkit_detection.py DATAROOT VERSION SPLIT RESULT_JSON OUTPUT_DIR
SPLIT is a predefined nuScenes split or one named in DATAROOT/VERSION/splits.json.
"""

from __future__ import annotations

import contextlib
import io
import json
import sys


def main(argv: list[str]) -> int:
    if len(argv) != 5:
        print(__doc__, file=sys.stderr)
        return 2
    dataroot, version, split, result_path, output_dir = argv
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval
    from nuscenes.nuscenes import NuScenes

    # The devkit prints progress to stdout; keep stdout for the one JSON object.
    with contextlib.redirect_stdout(io.StringIO()):
        nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
        evaluation = DetectionEval(
            nusc,
            config_factory("detection_cvpr_2019"),
            result_path=result_path,
            eval_set=split,
            output_dir=output_dir,
            verbose=False,
        )
        summary = evaluation.main(plot_examples=0, render_curves=False)
    summary["samples"] = len(evaluation.sample_tokens)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""The shipped pipeline's learning curve: nuScenes detection mAP / NDS (nuscenes-devkit, as
``python -m model.eval.detection`` scores it) of every snapshot a run kept (``loop.snapshot_every``) and
of its final artifact, against the training seconds the pipeline had spent by then; plus each run's
end-of-stage val figures (``val.json``: yes/no accuracy for the QA stages). Prints one JSON object.

    python scripts/learning_curve.py runs/detect runs/align runs/distill --val data/val \\
        --out checkpoints/distilled/learning_curve.json [--png checkpoints/distilled/learning_curve.png]

Runs are given in pipeline order: each one's seconds start where the previous run's ended. An artifact
carries the encoder and detection head it was trained on (align's: detect's, frozen), so every point has
a detection score; one that carries none gets null.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.assemble import ModelLoadError, load_detector  # noqa: E402
from model.config import ConfigError  # noqa: E402
from model.data.sample import DataError  # noqa: E402
from model.data.split import TrainSplit  # noqa: E402
from model.eval.detection import DevkitError, detect_split, detector_bev, score_split  # noqa: E402
from model.lm.checkpoint import CheckpointError, read_checkpoint_info  # noqa: E402
from model.train.__main__ import SNAPSHOT_DIR  # noqa: E402


@dataclass(frozen=True)
class CurvePoint:
    run: str
    step: int
    train_s: float  # the pipeline's training seconds up to this point (earlier runs included)
    mAP: float | None  # None: no encoder + detection head in this artifact
    NDS: float | None
    val: dict | None  # the run's end-of-stage val.json, on its final point only


def _points_of(run: Path, offset_s: float, val: TrainSplit, scratch: Path) -> tuple[list[CurvePoint], float]:
    provenance = read_checkpoint_info(run).config.get("provenance", {})
    final_s = float(provenance.get("train_s", 0.0))
    final_step = int(provenance.get("steps", 0))
    artifacts = []
    for snap in sorted((run / SNAPSHOT_DIR).glob("step-*")):
        where = read_checkpoint_info(snap).config["snapshot"]
        artifacts.append((snap, int(where["step"]), float(where["train_s"])))
    artifacts.append((run, final_step, final_s))
    val_file = run / "val.json"
    points = []
    for path, step, seconds in artifacts:
        try:
            detector = load_detector(path)
        except (CheckpointError, ConfigError, ModelLoadError, KeyError):
            m_ap = nds = None  # an artifact without an encoder and a detection head
        else:
            results = detect_split(detector.head, detector_bev(detector, val), val)
            scores = score_split(val, results, scratch / f"{run.name}-{step}.json")
            m_ap, nds = scores.mean_ap, scores.nd_score
        final = path == run
        points.append(
            CurvePoint(
                run=str(run),
                step=step,
                train_s=offset_s + seconds,
                mAP=m_ap,
                NDS=nds,
                val=json.loads(val_file.read_text()) if final and val_file.is_file() else None,
            )
        )
    return points, offset_s + final_s


def plot(points: list[CurvePoint], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    det = [p for p in points if p.mAP is not None]
    ax.plot([p.train_s / 3600 for p in det], [p.mAP for p in det], "o-", label="detection mAP (devkit)")
    ax.plot([p.train_s / 3600 for p in det], [p.NDS for p in det], "s--", label="NDS")
    qa = [p for p in points if p.val and p.val.get("yes_no_accuracy") is not None]
    if qa:
        ax.plot(
            [p.train_s / 3600 for p in qa],
            [p.val["yes_no_accuracy"] for p in qa],
            "^",
            label="val yes/no accuracy",
        )
    ax.set_xlabel("training time (h, this machine)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="stage output folders, in pipeline order")
    parser.add_argument("--val", type=Path, required=True, help="the val split (nuScenes format)")
    parser.add_argument("--out", type=Path, required=True, help="where the curve's JSON goes")
    parser.add_argument("--png", type=Path, help="also plot it here")
    args = parser.parse_args(argv)
    torch.set_num_threads(2)
    points: list[CurvePoint] = []
    offset = 0.0
    try:
        val = TrainSplit(args.val)
        with tempfile.TemporaryDirectory(prefix="bevlm-curve-") as scratch:
            for run in args.runs:
                found, offset = _points_of(run, offset, val, Path(scratch))
                points += found
    except (CheckpointError, ConfigError, DataError, DevkitError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    curve = {"points": [asdict(p) for p in points], "train_s": offset}
    args.out.write_text(json.dumps(curve, indent=2) + "\n")
    if args.png is not None:
        plot(points, args.png)
    print(json.dumps(curve, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""3D detection measured as nuScenes measures it: predictions in nuScenes' detection submission format,
scored by nuscenes-devkit's own ``DetectionEval`` (``detection_cvpr_2019``: mAP, NDS, per-class AP).

The submission (``{"meta": ..., "results": {sample_token: [box, ...]}}``) is in the *global* frame with
nuScenes' conventions: ``size`` is (w, l, h), ``rotation`` a (w, x, y, z) quaternion, ``velocity`` the
global (vx, vy) in m/s, and every sample of the split has an entry (empty when nothing was detected),
as the devkit requires. Any nuScenes tool can read the file.

``python -m model.eval.detection CHECKPOINT --data data/val --out detection.json`` scores one
checkpoint's detection head on its own (``python -m model.eval`` does it for the shipped models).

The devkit pins numpy<2, so it runs in its own venv (``scripts/setup_devkit.sh``) through
``scripts/devkit_detection.py``; a generated split names itself in ``<dataroot>/<version>/splits.json``
(:func:`write_custom_split`), which the devkit reads for split names it does not know.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.assemble import DetectorModel, ModelLoadError, load_detector
from model.bev.detection import DetectedBox, DetectionHead, decode
from model.bev.history import FrozenBev
from model.config import ConfigError
from model.data.atomic import atomic_write_text
from model.data.geometry import is_moving, yaw_to_quat
from model.data.sample import DETECTION_CLASSES, DataError, Sample
from model.data.split import SplitItem, TrainSplit
from model.lm.checkpoint import CheckpointError

REPO = Path(__file__).resolve().parents[2]
DEVKIT_PYTHON = REPO / ".venv-devkit" / "bin" / "python"
DEVKIT_SCRIPT = REPO / "scripts" / "devkit_detection.py"

_VEHICLES = {"car", "truck", "bus", "trailer", "construction_vehicle"}
_CYCLES = {"bicycle", "motorcycle"}


class DevkitError(RuntimeError):
    """nuscenes-devkit could not score a submission; the message says why."""


def attribute_for(detection_class: str, velocity_xy: np.ndarray) -> str:
    """nuScenes' attribute of a predicted box from its class and velocity (the devkit scores it in
    mAAE); moving is nuScenes' own rule (``geometry.is_moving``)."""
    moving = is_moving(velocity_xy)
    if detection_class in _VEHICLES:
        return "vehicle.moving" if moving else "vehicle.parked"
    if detection_class == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    if detection_class in _CYCLES:
        return "cycle.with_rider" if moving else "cycle.without_rider"
    return ""  # barriers and cones carry none


def _global_box(
    sample: Sample,
    center_ego: np.ndarray,
    size_lwh: np.ndarray,
    yaw_ego: float,
    velocity_ego: np.ndarray,
    detection_class: str,
    score: float,
    attribute: str,
) -> dict:
    T = np.asarray(sample.T_global_from_ego, dtype=np.float64)  # (4, 4)
    center_global = T[:3, :3] @ np.asarray(center_ego, dtype=np.float64) + T[:3, 3]
    yaw_global = yaw_ego + float(np.arctan2(T[1, 0], T[0, 0]))
    v_ego = np.nan_to_num(np.asarray(velocity_ego, dtype=np.float64)[:2])
    v_global = T[:2, :2] @ v_ego
    length, width, height = (float(x) for x in size_lwh)
    return {
        "sample_token": sample.token,
        "translation": [float(x) for x in center_global],
        "size": [width, length, height],  # nuScenes: (w, l, h)
        "rotation": [float(x) for x in yaw_to_quat(yaw_global)],
        "velocity": [float(v_global[0]), float(v_global[1])],
        "detection_name": detection_class,
        "detection_score": float(score),
        "attribute_name": attribute,
    }


def prediction_boxes(sample: Sample, boxes: Sequence[DetectedBox]) -> list[dict]:
    """A sample's decoded detections (ego frame) as submission boxes (global frame)."""
    return [
        _global_box(
            sample,
            b.center_ego,
            b.size_lwh,
            b.yaw,
            b.velocity,
            b.detection_class,
            b.score,
            attribute_for(b.detection_class, b.velocity),
        )
        for b in boxes
    ]


def ground_truth_boxes(sample: Sample) -> list[dict]:
    """A sample's annotations as if predicted with score 1: scoring them must give AP 1 per class present
    (the sanity check of the whole chain: frames, sizes, quaternions, splits). Boxes no LIDAR point hits
    are left out, as the devkit leaves them out of the ground truth (a prediction there would be a false
    positive)."""
    out = []
    for box in sample.boxes:
        cls = box.detection_class
        if cls is None or box.num_lidar_pts == 0:
            continue
        attribute = box.attributes[0] if box.attributes else attribute_for(cls, box.velocity_ego)
        out.append(
            _global_box(
                sample, box.center_ego, box.size_lwh, box.yaw_ego, box.velocity_ego, cls, 1.0, attribute
            )
        )
    return out


def submission(results: Mapping[str, list[dict]], use_camera: bool = True) -> dict:
    """The devkit's results file: ``meta`` (the modalities used) and ``results`` per sample token."""
    return {
        "meta": {
            "use_camera": use_camera,
            "use_lidar": False,
            "use_radar": False,
            "use_map": False,
            "use_external": False,
        },
        "results": {token: list(boxes) for token, boxes in results.items()},
    }


def write_submission(path: Path, results: Mapping[str, list[dict]]) -> Path:
    atomic_write_text(path, json.dumps(submission(results)) + "\n")
    return path


def write_custom_split(dataroot: Path, version: str, name: str, scene_names: Iterable[str]) -> Path:
    """Add ``name`` -> scenes to ``<dataroot>/<version>/splits.json`` (kept: the other names there)."""
    path = Path(dataroot) / version / "splits.json"
    splits = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}
    splits[name] = sorted(scene_names)
    atomic_write_text(path, json.dumps(splits, indent=1) + "\n")
    return path


@dataclass(frozen=True)
class DetectionScores:
    """nuScenes detection metrics (``detection_cvpr_2019``) of one submission."""

    mean_ap: float  # mAP over the ten classes and four centre-distance thresholds
    nd_score: float  # NDS
    class_ap: dict[str, float]  # per class, mean over the distance thresholds
    tp_errors: dict[str, float]  # mATE, mASE, mAOE, mAVE, mAAE (as trans_err, scale_err, ...)
    samples: int

    def to_json(self) -> dict:
        return {
            "mAP": self.mean_ap,
            "NDS": self.nd_score,
            "class_ap": self.class_ap,
            "tp_errors": self.tp_errors,
            "samples": self.samples,
        }


def devkit_detection_eval(
    dataroot: Path, version: str, split_name: str, result_path: Path, output_dir: Path
) -> DetectionScores:
    """Score ``result_path`` with nuscenes-devkit's ``DetectionEval`` on the scenes ``split_name`` names."""
    if not DEVKIT_PYTHON.is_file():
        raise DevkitError(
            f"{DEVKIT_PYTHON} is missing: run scripts/setup_devkit.sh to create the devkit venv"
        )
    args = [str(DEVKIT_PYTHON), str(DEVKIT_SCRIPT), str(dataroot), version, split_name, str(result_path)]
    try:
        done = subprocess.run([*args, str(output_dir)], capture_output=True, text=True, timeout=1800)
    except subprocess.TimeoutExpired as e:
        raise DevkitError(f"nuscenes-devkit DetectionEval took over {e.timeout:.0f} s") from e
    if done.returncode != 0:
        tail = done.stderr.strip().splitlines()[-1:] or ["no message"]
        raise DevkitError(f"nuscenes-devkit DetectionEval failed (rc {done.returncode}): {tail[0]}")
    summary = json.loads(done.stdout)
    return DetectionScores(
        mean_ap=float(summary["mean_ap"]),
        nd_score=float(summary["nd_score"]),
        class_ap={c: float(summary["mean_dist_aps"][c]) for c in DETECTION_CLASSES},
        tp_errors={k: float(v) for k, v in summary["tp_errors"].items()},
        samples=int(summary["samples"]),
    )


SPLIT_NAME = "bevlm-eval"  # the split's scenes, as a custom split the devkit reads from splits.json


@torch.no_grad()
def detect_split(
    head: DetectionHead, bev_of: Callable[[SplitItem], torch.Tensor], split: TrainSplit
) -> dict[str, list[dict]]:
    """``head``'s boxes on every key frame of ``split`` as submission boxes per sample token;
    ``bev_of(item)`` is the key frame's (1, C, rows, cols) BEV, encoded with the history rule."""
    out = {}
    for item in split.items:
        boxes = decode(head(bev_of(item)), head.config)[0]
        out[item.token] = prediction_boxes(split.sample(item.token), boxes)
    return out


def detector_bev(detector: DetectorModel, split: TrainSplit) -> Callable[[SplitItem], torch.Tensor]:
    """A detector checkpoint's BEV of one item (``FrozenBev``: the training stages' encoding)."""
    model = detector.model
    frozen = FrozenBev(
        detector.encoder, split, model.encoder.image_hw, model.history, torch.device("cpu"), cache=False
    )
    return lambda item: frozen.get([item])


def score_split(split: TrainSplit, results: Mapping[str, list[dict]], path: Path) -> DetectionScores:
    """Write ``results`` to ``path`` and score them on all of ``split``'s scenes."""
    write_custom_split(split.root, split.version, SPLIT_NAME, [s.name for s in split.nusc.scenes()])
    write_submission(path, results)
    with tempfile.TemporaryDirectory(prefix="bevlm-devkit-") as scratch:
        return devkit_detection_eval(split.root, split.version, SPLIT_NAME, path, Path(scratch))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Score a checkpoint's detection head with nuscenes-devkit.")
    parser.add_argument("checkpoint", type=Path, help="any stage's artifact holding encoder + detection")
    parser.add_argument("--data", type=Path, required=True, help="a nuScenes-format split (e.g. data/val)")
    parser.add_argument("--out", type=Path, required=True, help="where the submission JSON goes")
    parser.add_argument("--ground-truth", action="store_true", help="score the annotations instead")
    args = parser.parse_args(argv)
    torch.set_num_threads(2)
    try:
        split = TrainSplit(args.data)
        if args.ground_truth:
            results = {item.token: ground_truth_boxes(split.sample(item.token)) for item in split.items}
        else:
            detector = load_detector(args.checkpoint)
            results = detect_split(detector.head, detector_bev(detector, split), split)
        scores = score_split(split, results, args.out)
    except (CheckpointError, ConfigError, DataError, DevkitError, ModelLoadError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(scores.to_json(), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

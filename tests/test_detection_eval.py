"""Detection scored by nuscenes-devkit's own DetectionEval: the ground truth written as a submission
scores AP 1 on every class present (so frames, (w, l, h) sizes, quaternions and the custom split are
right), and a shifted copy scores less (so the check can fail)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_devkit import VERSION, write_ring_split

from model.data.nuscenes import NuScenes
from model.data.sample import DETECTION_CLASSES
from model.eval.detection import (
    attribute_for,
    devkit_detection_eval,
    ground_truth_boxes,
    write_custom_split,
    write_submission,
)
from model.eval.detection import main as detection_main

pytestmark = pytest.mark.devkit

PRESENT = {"car", "truck", "pedestrian", "barrier"}  # write_ring_split's categories


@pytest.fixture(scope="module")
def ring(tmp_path_factory) -> tuple[Path, NuScenes]:
    root = tmp_path_factory.mktemp("ring")
    write_ring_split(root)
    nusc = NuScenes(root, VERSION)
    write_custom_split(root, VERSION, "ring", [s.name for s in nusc.scenes()])
    return root, nusc


def gt_results(nusc: NuScenes) -> dict[str, list[dict]]:
    return {s.token: ground_truth_boxes(s) for s in nusc.iter_samples()}


def test_ground_truth_as_prediction_scores_ap_one_per_present_class(ring, tmp_path):
    root, nusc = ring
    results = gt_results(nusc)
    path = write_submission(tmp_path / "detection_gt.json", results)
    written = json.loads(path.read_text())
    assert set(written) == {"meta", "results"} and written["meta"]["use_camera"] is True
    assert set(written["results"]) == {s.token for s in nusc.iter_samples()}
    scores = devkit_detection_eval(root, VERSION, "ring", path, tmp_path / "devkit")
    for cls in DETECTION_CLASSES:
        assert scores.class_ap[cls] == pytest.approx(1.0 if cls in PRESENT else 0.0), cls
    # The devkit averages over all ten classes: an absent class scores 0 AP and error 1.
    assert scores.mean_ap == pytest.approx(len(PRESENT) / len(DETECTION_CLASSES))
    assert scores.tp_errors["trans_err"] == pytest.approx(1 - len(PRESENT) / len(DETECTION_CLASSES), abs=1e-6)
    assert scores.samples == 3


def test_shifted_boxes_score_lower(ring, tmp_path):
    root, nusc = ring
    shifted = {
        token: [{**b, "translation": [b["translation"][0] + 1.5, *b["translation"][1:]]} for b in boxes]
        for token, boxes in gt_results(nusc).items()
    }
    path = write_submission(tmp_path / "detection_shifted.json", shifted)
    scores = devkit_detection_eval(root, VERSION, "ring", path, tmp_path / "devkit")
    # 1.5 m misses the 0.5 m and 1 m thresholds and hits the 2 m and 4 m ones: AP 0.5 per class.
    assert scores.mean_ap == pytest.approx(0.5 * len(PRESENT) / len(DETECTION_CLASSES), abs=0.02)
    assert scores.tp_errors["trans_err"] > 0.6


def test_submission_box_follows_nuscenes_conventions(ring):
    _, nusc = ring
    sample = next(iter(nusc.iter_samples()))
    box = next(b for b in sample.boxes if b.num_lidar_pts > 0)  # the first one the devkit keeps
    written = ground_truth_boxes(sample)[0]
    assert written["size"] == pytest.approx([box.size_lwh[1], box.size_lwh[0], box.size_lwh[2]])  # (w, l, h)
    w, x, y, z = written["rotation"]
    assert x == 0 and y == 0 and w * w + z * z == pytest.approx(1.0)
    T = sample.T_global_from_ego
    assert written["translation"] == pytest.approx(list(T[:3, :3] @ box.center_ego + T[:3, 3]))


def test_attributes_follow_class_and_speed():
    def v(vx: float, vy: float = 0.0) -> np.ndarray:
        return np.array([vx, vy])

    assert (
        attribute_for("car", v(3.0)) == "vehicle.moving" and attribute_for("bus", v(0.0)) == "vehicle.parked"
    )
    assert attribute_for("pedestrian", v(0.0, 1.2)) == "pedestrian.moving"
    assert attribute_for("bicycle", v(0.1)) == "cycle.without_rider"  # below nuScenes' 0.2 m/s
    assert attribute_for("traffic_cone", v(5.0)) == ""
    assert attribute_for("truck", v(float("nan"))) == "vehicle.parked"


def test_command_scores_ground_truth_and_refuses_a_bad_checkpoint(ring, tmp_path, capsys):
    root, _ = ring
    out = tmp_path / "gt.json"
    assert detection_main(["unused", "--data", str(root), "--out", str(out), "--ground-truth"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["mAP"] == pytest.approx(len(PRESENT) / len(DETECTION_CLASSES))
    assert set(json.loads(out.read_text())) == {"meta", "results"}
    assert detection_main([str(tmp_path / "nope"), "--data", str(root), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "nope" in err[0]
    # a checkpoint whose config names no model (a training state's bare weights): one line, no traceback
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "config.json").write_text(json.dumps({"format": "bevlm-checkpoint", "version": 1, "config": {}}))
    (bare / "model.safetensors").write_bytes(b"")
    assert detection_main([str(bare), "--data", str(root), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "bare" in err[0]

"""The detect -> align gate: ``python -m model.eval.stage_check`` on a tiny detector, and the detect stage
with LiDAR depth supervision end to end through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from model.data.world.__main__ import main as generate_main
from model.eval.stage_check import BaselineScore, StageCheck
from model.eval.stage_check import main as check_main
from model.train.__main__ import main as train_main


@pytest.fixture(scope="module")
def tiny_detector(tmp_path_factory) -> tuple[Path, Path]:
    """(split, detect artifact) trained with depth supervision, the depth-weighted cross-attention and
    the occupancy branch."""
    tmp = tmp_path_factory.mktemp("stage")
    split = tmp / "split"
    args = ["--out", str(split), "--split", "train", "--scenes", "1", "--seed", "0", "--scale", "0.1"]
    assert generate_main([*args, "--seconds", "3", "--workers", "1", "--quiet"]) == 0
    config = tmp / "c.json"
    config.write_text(
        json.dumps(
            {
                "model": {
                    "encoder": {"depth_bins": 8, "depth_range": [1.0, 41.0], "depth_weighted_sca": True},
                    "detection": {"occupancy_weight": 1.0},
                },
                "detect": {"depth_weight": 1.0},
            }
        )
    )
    out = tmp / "detect"
    argv = ["detect", "--preset", "tiny", "--data", str(split), "--val", str(split), "--config", str(config)]
    assert train_main([*argv, "--out", str(out), "--steps", "2"]) == 0
    return split, out


def test_depth_supervised_detect_logs_and_validates_its_pixel_losses(tiny_detector) -> None:
    _, out = tiny_detector
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in records if "heatmap" in r]  # the per-step records
    assert steps and all(r["depth"] > 0 and r["pixel_class"] > 0 for r in steps)
    val = json.loads((out / "val.json").read_text())
    assert val["det_depth"] > 0 and val["det_pixel_class"] > 0


def test_stage_check_scores_every_baseline_against_the_majority(tiny_detector, capsys) -> None:
    split, out = tiny_detector
    code = check_main([str(out), "--train", str(split), "--val", str(split)])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    readouts = ("probe", "detection", "occupancy")  # the detector has the occupancy branch
    assert set(report["scores"]) == {"majority", *readouts}
    assert report["scores"]["majority"]["ci_vs_majority"] is None
    for name in readouts:
        lo, hi = report["scores"][name]["ci_vs_majority"]
        assert lo <= hi
    assert report["val_questions"] > 0 and 0.0 <= report["val_yes_share"] <= 1.0
    assert report["sees"] == any(report["scores"][n]["ci_vs_majority"][0] > 0 for n in readouts)
    assert report["llm"] is None  # a detect stage has no projector
    # --require turns "does not see" into exit 1; a folder that is no checkpoint is one line and exit 2.
    assert check_main([str(out), "--train", str(split), "--val", str(split), "--require"]) == (
        0 if report["sees"] else 1
    )
    assert check_main([str(split / "nope"), "--train", str(split), "--val", str(split)]) == 2
    assert "stage check:" in capsys.readouterr().err


def test_stage_check_after_align_asks_the_llm_every_val_existence_question(tiny_detector, tmp_path, capsys):
    split, detect = tiny_detector
    aligned = tmp_path / "align"
    argv = ["align", "--preset", "tiny", "--data", str(split), "--init", str(detect), "--steps", "1"]
    config = detect.parent / "c.json"  # the detect stage's model config
    assert train_main([*argv, "--config", str(config), "--out", str(aligned)]) == 0
    capsys.readouterr()  # the training's own output
    assert check_main([str(aligned), "--train", str(split), "--val", str(split)]) == 0
    report = json.loads(capsys.readouterr().out)
    llm = report["llm"]
    assert llm["llm"].startswith("tiny")
    assert 0.0 <= llm["parsed_share"] <= 1.0
    # An unparsed answer counts as wrong, so no more can be right than were parsed.
    assert llm["score"]["accuracy"] <= llm["parsed_share"]
    lo, hi = llm["score"]["ci_vs_majority"]
    assert lo <= hi


def test_sees_needs_an_interval_above_zero() -> None:
    def check(lo: float) -> StageCheck:
        scores = {
            "majority": BaselineScore(0.6, 0.2, None),
            "probe": BaselineScore(0.7, 0.5, (lo, lo + 0.1)),
            "detection": BaselineScore(0.6, 0.2, (-0.05, 0.05)),
        }
        return StageCheck("c", 10, 2, 0.5, 10, 2, scores, {}, None, 1.0)

    assert check(0.01).sees and not check(0.0).sees

"""scripts/learning_curve.py on a tiny detect -> align chain with snapshots: one devkit-scored point per
snapshot and final artifact, seconds that add up across runs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from model.data.world.__main__ import main as generate_main
from model.train.__main__ import main as train_main

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from learning_curve import main as curve_main  # noqa: E402

pytestmark = pytest.mark.devkit


def test_curve_scores_every_snapshot_and_chains_the_seconds(tmp_path):
    split = tmp_path / "split"
    args = ["--out", str(split), "--split", "train", "--scenes", "1", "--seed", "0", "--scale", "0.1"]
    assert generate_main([*args, "--seconds", "3", "--workers", "1", "--quiet"]) == 0
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"detect": {"loop": {"checkpoint_every": 2, "snapshot_every": 2}}}))
    common = ["--preset", "tiny", "--data", str(split), "--config", str(config)]
    assert train_main(["detect", *common, "--out", str(tmp_path / "detect"), "--steps", "4"]) == 0
    align = ["align", *common, "--out", str(tmp_path / "align"), "--init", str(tmp_path / "detect")]
    assert train_main([*align, "--steps", "1"]) == 0
    out, png = tmp_path / "curve.json", tmp_path / "curve.png"
    argv = [str(tmp_path / "detect"), str(tmp_path / "align"), "--val", str(split), "--out", str(out)]
    assert curve_main([*argv, "--png", str(png)]) == 0
    points = json.loads(out.read_text())["points"]
    assert [(Path(p["run"]).name, p["step"]) for p in points] == [("detect", 2), ("detect", 4), ("align", 1)]
    assert all(0.0 <= p["mAP"] <= 1.0 and 0.0 <= p["NDS"] <= 1.0 for p in points)
    assert points[2]["mAP"] == points[1]["mAP"]  # align trains the projector: the encoder is detect's
    seconds = [p["train_s"] for p in points]
    assert seconds == sorted(seconds) and seconds[0] > 0  # align's seconds start after detect's
    assert png.stat().st_size > 0
    # A folder that is no run: one line, exit 2.
    assert curve_main([str(tmp_path / "nope"), "--val", str(split), "--out", str(out)]) == 2

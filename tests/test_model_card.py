"""scripts/model_card.py: the committed cards are what the records beside the weights say, and each
optional record (pipeline wall time, stage check, learning curve) appears on the card when it is there."""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
from model_card import main, model_card  # noqa: E402

CARDS = sorted(p.parent for p in (REPO / "checkpoints").glob("**/MODEL_CARD.md"))


def _without_scene_counts(card: str) -> str:
    """The card's data-generation command reads the scene counts and lengths off the training data on
    disk (``N`` where it is absent, as in a fresh clone); everything else comes from the checkpoint."""
    return re.sub(r"--scenes (\d+|N)( --seconds [\d.]+)?", "--scenes N", card)


@pytest.mark.parametrize("directory", CARDS, ids=lambda p: str(p.relative_to(REPO)))
def test_committed_card_is_a_fresh_render(directory):
    # Written by the pipeline from config.json and its records: a card that differs has drifted.
    committed = (directory / "MODEL_CARD.md").read_text(encoding="utf-8")
    assert _without_scene_counts(committed) == _without_scene_counts(model_card(directory))


def _distilled() -> Path:
    # The shipped one: a candidate or ablation beside it may carry the options these tests switch on.
    directory = REPO / "checkpoints" / "distilled"
    if not (directory / "config.json").is_file() or not (directory / "MODEL_CARD.md").is_file():
        pytest.skip("no shipped distilled checkpoint with a card in this checkout")
    return directory


def test_optional_records_come_and_go_with_their_files(tmp_path):
    source = _distilled()
    card_dir = tmp_path / "distilled"
    card_dir.mkdir()
    shutil.copy(source / "config.json", card_dir / "config.json")
    bare = model_card(card_dir)
    for heading in ("## Learning curve", "## Stage check before align", "data generation to learning curve"):
        assert heading not in bare
    (card_dir / "pipeline.json").write_text(json.dumps({"wall_s": 5430.0}))
    (card_dir / "stage_check.json").write_text(
        json.dumps(
            {
                "val_questions": 80,
                "val_frames": 20,
                "train_frames": 400,
                "sees": False,
                "scores": {"probe": {"accuracy": 0.75, "yes_recall": 0.1, "ci_vs_majority": [-0.03, 0.07]}},
                "train_accuracy": {"probe": 0.97},
            }
        )
    )
    (card_dir / "learning_curve.json").write_text(
        json.dumps(
            {"points": [{"run": "runs/detect", "step": 140, "train_s": 600.0, "mAP": 0.012, "NDS": 0.03}]}
        )
    )
    assert main([str(card_dir)]) == 0
    card = (card_dir / "MODEL_CARD.md").read_text(encoding="utf-8")
    assert "data generation to learning curve: 90 min" in card
    assert "| probe | 75.0 % | 0.100 | [-3.0, +7.0] | 97.0 % |" in card and "Sees: **False**" in card
    assert "| detect | 140 | 10 min | 0.012 | 0.030 |  |" in card
    assert "![learning curve]" not in card  # no PNG beside it: no broken image link
    assert "## Stage check of this checkpoint" not in card
    check = json.loads((card_dir / "stage_check.json").read_text())
    llm = {"llm": "SmolLM2", "score": {"accuracy": 0.8, "yes_recall": 0.7, "ci_vs_majority": [0.01, 0.08]}}
    (card_dir / "llm_check.json").write_text(json.dumps(check | {"llm": llm | {"parsed_share": 1.0}}))
    assert main([str(card_dir)]) == 0
    card = (card_dir / "MODEL_CARD.md").read_text(encoding="utf-8")
    assert "## Stage check of this checkpoint (does its LLM read its BEV?)" in card
    assert "| LLM (SmolLM2) | 80.0 % | 0.700 | [+1.0, +8.0] |  |" in card
    assert "parsed as yes or no: 100.0 %" in card


def test_bev_augmentation_is_named_beside_the_paper(tmp_path):
    card_dir = tmp_path / "distilled"
    card_dir.mkdir()
    saved = json.loads((_distilled() / "config.json").read_text(encoding="utf-8"))
    assert "BEV data augmentation" not in model_card_of(saved, card_dir)
    saved["config"]["detect"]["augment"] = {"rotate_deg": 22.5, "flip_x_prob": 0.5, "flip_y_prob": 0.5}
    assert (
        "- detect: BEV data augmentation, each sample encoded in its ego frame rotated by up to ±22.5° and "
        "mirrored front/back and left/right (p = 0.5, 0.5), its boxes moved with it"
    ) in model_card_of(saved, card_dir)


def test_the_forward_lift_is_named_beside_the_paper(tmp_path):
    card_dir = tmp_path / "distilled"
    card_dir.mkdir()
    saved = json.loads((_distilled() / "config.json").read_text(encoding="utf-8"))
    assert "Lift-Splat" not in model_card_of(saved, card_dir)
    saved["config"]["model"]["encoder"]["forward_lift"] = True
    assert "- the BEV queries start from a forward projection (Lift-Splat)" in model_card_of(saved, card_dir)


def test_view_layout_and_occupancy_tokens_are_named_beside_the_paper(tmp_path):
    card_dir = tmp_path / "distilled"
    card_dir.mkdir()
    saved = json.loads((_distilled() / "config.json").read_text(encoding="utf-8"))
    card = model_card_of(saved, card_dir)
    assert "by view sector" not in card and "occupancy probabilities of its cells" not in card
    saved["config"]["model"].update(bev_layout="views", occupancy_tokens=True)
    card = model_card_of(saved, card_dir)
    assert (
        "- the prompt groups the BEV tokens by view sector, each group after its view's name as text "
        '("front left:")'
    ) in card
    assert "- each LLM token also carries the detection head's occupancy probabilities of its cells" in card


def model_card_of(saved: dict, card_dir) -> str:
    (card_dir / "config.json").write_text(json.dumps(saved))
    return model_card(card_dir)

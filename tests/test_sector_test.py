"""model.eval.sector_test: the token replacements, the donor frame, and the CLI on a tiny aligned model."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from model.data.existence_query import parse_existence_question
from model.data.world.__main__ import main as generate_main
from model.eval.existence import ExistenceQuestion
from model.eval.sector_test import INTERVENTIONS, SWAP, Replaced, donor_frame, intervention_score, replaced
from model.eval.sector_test import main as sector_main
from model.train.__main__ import main as train_main


def test_replaced_takes_the_donors_tokens_or_the_mean_inside_the_mask_only():
    tokens, donor = torch.randn(1, 6, 4), torch.randn(1, 6, 4)
    mask = torch.tensor([True, False, True, False, False, False])
    swapped = replaced(tokens, mask, donor)
    torch.testing.assert_close(swapped[0, mask], donor[0, mask])
    torch.testing.assert_close(swapped[0, ~mask], tokens[0, ~mask])
    meaned = replaced(tokens, mask, None)
    torch.testing.assert_close(meaned[0, mask], tokens.mean(dim=1).expand(2, 4))
    torch.testing.assert_close(meaned[0, ~mask], tokens[0, ~mask])


class _Obj:  # the fields answer_from_objects reads
    def __init__(self, cls: str, view: str, status: str | None = "parked"):
        self.cls, self.view, self.status = cls, view, status


def test_the_donor_answers_no_and_comes_from_another_scene_when_one_can():
    question = "Are there cars to the back left of the ego car?"
    q = ExistenceQuestion("s0_0_0", "a1", question, parse_existence_question(question), True)
    car = [_Obj("car", "back left")]
    objects = {"a1": car, "a2": [], "a3": car, "b1": [], "b2": [_Obj("car", "front")]}
    scene_of = {"a1": "A", "a2": "A", "a3": "A", "b1": "B", "b2": "B"}
    frames = sorted(objects)
    chosen = donor_frame(q, frames, objects, scene_of)
    assert chosen in {"b1", "b2"}  # a2 answers No too, but shares the asked frame's scene
    assert donor_frame(q, frames, objects, scene_of) == chosen  # seeded by the question
    same_scene = {t: "A" for t in frames}
    assert donor_frame(q, frames, objects, same_scene) in {"a2", "b1", "b2"}
    assert donor_frame(q, ["a1", "a3"], objects, scene_of) is None  # no frame answers No


@pytest.fixture(scope="module")
def tiny_aligned(tmp_path_factory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("sector")
    split = tmp / "split"
    args = ["--out", str(split), "--split", "train", "--scenes", "1", "--seed", "0", "--scale", "0.1"]
    assert generate_main([*args, "--seconds", "3", "--workers", "1", "--quiet"]) == 0
    detect, align = tmp / "detect", tmp / "align"
    common = ["--preset", "tiny", "--data", str(split), "--val", str(split)]
    assert train_main(["detect", *common, "--out", str(detect), "--steps", "1"]) == 0
    assert train_main(["align", *common, "--out", str(align), "--init", str(detect), "--steps", "1"]) == 0
    return split, align


def test_the_cli_asks_every_question_and_scores_both_interventions_and_the_map(tiny_aligned, capsys):
    split, align = tiny_aligned
    capsys.readouterr()
    assert sector_main([str(align), "--val", str(split), "--max-frames", "2", "--maps", "mean"]) == 0
    report = json.loads(capsys.readouterr().out)[str(align)]
    assert report["frames"] <= 2 and report["questions"] > 0
    assert 0.0 <= report["accuracy"] <= 1.0
    assert set(report["interventions"]) == set(INTERVENTIONS)
    for score in report["interventions"].values():
        # Only questions answered Yes correctly are replaced; each is asked with both views replaced.
        assert score["questions"] <= report["answered_yes_correctly"]
        if score["questions"]:
            assert score["difference"] == pytest.approx(score["asked_no_share"] - score["opposite_no_share"])
    mean = report["pointing"]["mean"]
    assert mean["questions"] == 0 or 0.0 <= mean["hit_rate"] <= 1.0


def test_a_checkpoint_without_a_projector_is_one_clear_error(tiny_aligned, capsys):
    split, align = tiny_aligned
    detect = align.parent / "detect"
    assert sector_main([str(detect), "--val", str(split)]) == 2
    assert "no projector" in capsys.readouterr().err


def test_the_score_is_the_asked_minus_the_opposite_no_share_over_whole_frames():
    items = [
        Replaced("f1", "q", SWAP, asked_no=True, opposite_no=False),
        Replaced("f1", "q2", SWAP, asked_no=True, opposite_no=True),
        Replaced("f2", "q", SWAP, asked_no=False, opposite_no=False),
        Replaced("f3", "q", SWAP, asked_no=True, opposite_no=False),
    ]
    score = intervention_score(items)
    assert score.questions == 4
    assert score.asked_no_share == pytest.approx(0.75) and score.opposite_no_share == pytest.approx(0.25)
    assert score.difference == pytest.approx(0.5)
    lo, hi = score.ci
    assert lo <= 0.5 <= hi
    assert intervention_score(items[:1]).ci is None  # one question: no interval

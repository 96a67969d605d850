"""model.train.knockout: which view a sample's knock-out or swap takes, which donor frame a swap takes,
what each does to the LLM tokens and to the packed answers."""

from __future__ import annotations

import random
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from model.data.existence_query import VIEWS
from model.data.geometry import BevGrid, ViewSectors
from model.data.rig import make_rig
from model.data.split import QAPair
from model.train.knockout import (
    KNOCKED_OUT_ANSWER,
    Knockout,
    Swap,
    choose_knockout,
    choose_swap,
    knocked_out,
    swapped,
)

SECTORS = ViewSectors.from_calibration(
    {n: (c.K, c.T_ego_from_cam, c.width) for n, c in make_rig(0.25).items()}
)
TOKEN_GRID = BevGrid().with_cells(10, 10)
PAIRS = (
    QAPair("perception", "Are there cars to the back left of the ego car?", "Yes."),
    QAPair("perception", "Are there moving pedestrians to the back left of the ego car?", "No."),
    QAPair("perception", "Are there trucks to the front of the ego car?", "No."),
    QAPair("perception", "Are there buses to the back of the ego car?", "Yes."),
    QAPair("perception", "What is the status of the car to the back left?", "Parked."),
)


def test_no_knockout_at_probability_zero_or_without_a_yes():
    rng = random.Random(0)
    assert choose_knockout(PAIRS, SECTORS, TOKEN_GRID, 0.0, rng) is None
    only_no = [p for p in PAIRS if p.answer == "No."]
    assert choose_knockout(only_no, SECTORS, TOKEN_GRID, 1.0, rng) is None


def test_the_knocked_out_view_is_one_answered_yes_and_its_mask_is_the_views_token_cells():
    chosen = {choose_knockout(PAIRS, SECTORS, TOKEN_GRID, 1.0, random.Random(s)).view for s in range(40)}
    assert chosen == {"back left", "back"}  # both Yes views are drawn, never a view answered only No
    knockout = choose_knockout(PAIRS, SECTORS, TOKEN_GRID, 1.0, random.Random(1))
    np.testing.assert_array_equal(knockout.token_mask, SECTORS.sector_mask(TOKEN_GRID, knockout.view).ravel())
    # The six views partition the grid, so a knock-out never touches another view's cells.
    masks = [SECTORS.sector_mask(TOKEN_GRID, v) for v in VIEWS]
    assert (np.sum(masks, axis=0) == 1).all()


def test_a_seeded_draw_repeats_and_the_probability_is_honoured():
    draws = [choose_knockout(PAIRS, SECTORS, TOKEN_GRID, 0.5, random.Random(f"k/{i}")) for i in range(400)]
    again = [choose_knockout(PAIRS, SECTORS, TOKEN_GRID, 0.5, random.Random(f"k/{i}")) for i in range(400)]
    assert [d and d.view for d in draws] == [d and d.view for d in again]
    assert 0.4 < sum(d is not None for d in draws) / len(draws) < 0.6


def test_knocked_out_tokens_take_the_mean_and_the_views_questions_become_no():
    knockout = Knockout("back left", SECTORS.sector_mask(TOKEN_GRID, "back left").ravel())
    tokens = torch.randn(1, 100, 8, requires_grad=True)
    masked, pairs = knocked_out(tokens, PAIRS, knockout)
    inside = torch.from_numpy(knockout.token_mask)
    torch.testing.assert_close(masked[0, inside], tokens.mean(dim=1).expand(int(inside.sum()), 8))
    torch.testing.assert_close(masked[0, ~inside], tokens[0, ~inside])
    masked.sum().backward()  # the projector still gets a gradient through the mean
    assert tokens.grad is not None and torch.isfinite(tokens.grad).all()
    assert [p.answer for p in pairs] == [KNOCKED_OUT_ANSWER, KNOCKED_OUT_ANSWER, "No.", "Yes.", "Parked."]
    assert [p.question for p in pairs] == [p.question for p in PAIRS]


def test_a_knockout_of_another_token_grid_is_refused():
    knockout = Knockout("back", SECTORS.sector_mask(TOKEN_GRID, "back").ravel())
    with pytest.raises(ValueError, match="does not fit"):
        knocked_out(torch.zeros(1, 625, 8), PAIRS, knockout)


@dataclass(frozen=True)
class _Obj:  # the fields answer_from_objects reads
    cls: str
    view: str
    status: str | None = ""


DONOR_OBJECTS = {
    "empty": [],  # answers every question No: the Yes ones flip
    "same": [_Obj("car", "back left", "parked"), _Obj("bus", "back")],  # answers like the sample
    "walker": [_Obj("pedestrian", "back left", "moving")],  # no car (Yes -> No), a walker (No -> Yes)
    "unknown": [_Obj("pedestrian", "back left", None)],  # cannot settle the pedestrian question
}
BACK_LEFT = {PAIRS[0].question, PAIRS[1].question}


def _swap(donors, seed=0, probability=1.0):
    rng = random.Random(seed)
    return choose_swap(PAIRS, SECTORS, TOKEN_GRID, probability, rng, donors, DONOR_OBJECTS.__getitem__)


def test_a_swap_takes_a_donor_whose_annotations_turn_a_yes_of_the_view_to_no():
    swaps = [_swap(["same", "unknown", "empty"], seed) for seed in range(30)]
    assert {s.view for s in swaps} == {"back left", "back"}  # both Yes views are drawn
    assert {s.donor_token for s in swaps} == {"unknown", "empty"}  # "same" turns no Yes to No
    for swap in swaps:
        np.testing.assert_array_equal(swap.token_mask, SECTORS.sector_mask(TOKEN_GRID, swap.view).ravel())
        if swap.view == "back":
            assert swap.answers == {PAIRS[3].question: "No."}
        elif swap.donor_token == "empty":
            assert swap.answers == dict.fromkeys(BACK_LEFT, "No.")
        else:  # a pedestrian of unknown status cannot say whether moving pedestrians are there
            assert swap.answers == {PAIRS[0].question: "No.", PAIRS[1].question: None}
    assert all(_swap(["same"], seed) is None for seed in range(20))
    assert _swap(["empty"], probability=0.0) is None and _swap([]) is None


def test_a_donor_may_also_turn_a_no_of_the_view_to_yes():
    swap = next(
        s for seed in range(40) if (s := _swap(["walker"], seed)) is not None and s.view == "back left"
    )
    assert swap.answers == {PAIRS[0].question: "No.", PAIRS[1].question: "Yes."}


def test_swapped_tokens_come_from_the_donor_and_only_the_views_questions_are_relabelled():
    mask = SECTORS.sector_mask(TOKEN_GRID, "back left").ravel()
    swap = Swap("back left", mask, "empty", {PAIRS[0].question: "No.", PAIRS[1].question: "Yes."})
    tokens, donor = torch.randn(1, 100, 8), torch.randn(1, 100, 8)
    mixed, pairs = swapped(tokens, donor, PAIRS, swap)
    inside = torch.from_numpy(mask)
    torch.testing.assert_close(mixed[0, inside], donor[0, inside])
    torch.testing.assert_close(mixed[0, ~inside], tokens[0, ~inside])
    assert [p.answer for p in pairs] == ["No.", "Yes.", "No.", "Yes.", "Parked."]
    unsettled = Swap("back left", mask, "unknown", {PAIRS[0].question: "No.", PAIRS[1].question: None})
    _, pairs = swapped(tokens, donor, PAIRS, unsettled)  # a question the donor cannot settle is left out
    assert [p.question for p in pairs] == [PAIRS[i].question for i in (0, 2, 3, 4)]
    assert [p.answer for p in pairs] == ["No.", "No.", "Yes.", "Parked."]
    with pytest.raises(ValueError, match="do not fit"):
        swapped(tokens, torch.zeros(1, 625, 8), PAIRS, swap)

"""Sector knock-out and sector swap: training-time counterfactuals that make an existence answer depend
on the asked place of the BEV.

An aligned LLM can answer "Are there trucks to the back left of the ego car?" above the majority class
from what the whole scene holds, without reading the back-left tokens: on the shipped models, replacing
the asked sector's tokens by the frame's mean token flipped fewer answers than replacing the opposite
sector's (17 against 25 of 160 val questions), and no attention map pointed at the objects. So, with
some probability per sample, one view whose existence answer is Yes has its LLM tokens replaced by the
sample's mean token, and every packed existence question about that view is then trained to "No." (a
knocked-out sector shows nothing); the other views' questions keep their answers, since the six view
sectors do not overlap. The LLM can only learn both the plain and the knocked-out answers by reading
the asked view's own tokens.

Trained with knock-out (align, 60 steps at probability 0.5 from the shipped baseline), the model learnt
the mean token instead: it answered No to 87 % of the asked Yes questions with the asked view
knocked out (46 % with the opposite one), but to none with the asked view's tokens swapped for those of
a frame without such an object (``python -m model.eval.sector_test``). So the sector swap replaces the
view's tokens by the same view's tokens of another train key frame (another scene) and answers the view's
existence questions from that frame's annotations: a real place, with or without the object, where a
constant fill token can be learnt as a sign for No."""

from __future__ import annotations

import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from model.data.answers import parse_yes_no
from model.data.existence_query import answer_from_objects, parse_existence_question
from model.data.geometry import BevGrid, ViewSectors
from model.data.split import QAPair
from model.data.world.questions import SceneObject
from model.lm.projector import tokens_replaced

if TYPE_CHECKING:
    from torch import Tensor

KNOCKED_OUT_ANSWER = "No."
YES_ANSWER = "Yes."
DONOR_TRIES = 20  # random candidate frames tried per swap before giving up on it


@dataclass(frozen=True, eq=False)  # holds an array: compare by identity
class Knockout:
    view: str  # the knocked-out view ("back left", ...)
    token_mask: np.ndarray  # (h * w,) bool: the LLM tokens whose cell centre lies in the view, row-major


def _yes_views(pairs: Sequence[QAPair]) -> list[str]:
    """The views ``pairs`` ask an existence question about with the answer Yes, sorted."""
    return sorted(
        {
            query.view
            for p in pairs
            if (query := parse_existence_question(p.question)) is not None and parse_yes_no(p.answer) is True
        }
    )


def _draw_view(
    pairs: Sequence[QAPair], sectors: ViewSectors, token_grid: BevGrid, probability: float, rng: random.Random
) -> tuple[str, np.ndarray] | None:
    """With ``probability``, one view answered Yes (a seeded choice) and its (h * w,) token mask."""
    if probability <= 0 or rng.random() >= probability:
        return None
    views = _yes_views(pairs)
    if not views:
        return None
    view = rng.choice(views)
    mask = sectors.sector_mask(token_grid, view).ravel()
    return (view, mask) if mask.any() else None


def choose_knockout(
    pairs: Sequence[QAPair],
    sectors: ViewSectors,
    token_grid: BevGrid,
    probability: float,
    rng: random.Random,
) -> Knockout | None:
    """With ``probability``, one of the views that ``pairs`` ask an existence question about with the
    answer Yes (a seeded choice), and its cells on ``token_grid``; None otherwise or where no such view
    has a token."""
    drawn = _draw_view(pairs, sectors, token_grid, probability, rng)
    return None if drawn is None else Knockout(*drawn)


def _relabelled(pairs: Sequence[QAPair], view: str, answer: Callable[[QAPair], str]) -> list[QAPair]:
    """``pairs`` with every existence question about ``view`` answered ``answer(pair)``."""
    out = []
    for p in pairs:
        query = parse_existence_question(p.question)
        out.append(replace(p, answer=answer(p)) if query is not None and query.view == view else p)
    return out


def knocked_out(tokens: Tensor, pairs: Sequence[QAPair], knockout: Knockout) -> tuple[Tensor, list[QAPair]]:
    """``tokens`` (1, h * w, hidden) with the view's tokens replaced by their sample's mean token, and
    ``pairs`` with every existence question about the view answered :data:`KNOCKED_OUT_ANSWER`."""
    masked = tokens_replaced(tokens, knockout.token_mask, tokens.mean(dim=1, keepdim=True))
    return masked, _relabelled(pairs, knockout.view, lambda _: KNOCKED_OUT_ANSWER)


@dataclass(frozen=True, eq=False)  # holds an array: compare by identity
class Swap:
    view: str  # the swapped view
    token_mask: np.ndarray  # (h * w,) bool, as Knockout.token_mask
    donor_token: str  # the key frame the view's tokens come from
    # question about the view -> its answer on the donor ("Yes." / "No."), None where the donor's
    # annotations cannot settle it (an object of the class with unknown status): not trained
    answers: dict[str, str | None]


def choose_swap(
    pairs: Sequence[QAPair],
    sectors: ViewSectors,
    token_grid: BevGrid,
    probability: float,
    rng: random.Random,
    donors: Sequence[str],
    objects_of: Callable[[str], Sequence[SceneObject]],
) -> Swap | None:
    """With ``probability``, a view drawn as for a knock-out and a donor key frame among ``donors``
    (seeded, up to :data:`DONOR_TRIES` tried) whose annotations (``objects_of(token)``) answer at least
    one of the view's Yes questions in ``pairs`` No; None otherwise."""
    drawn = _draw_view(pairs, sectors, token_grid, probability, rng)
    if drawn is None or not donors:
        return None
    view, mask = drawn
    asked = [
        (p, q) for p in pairs if (q := parse_existence_question(p.question)) is not None and q.view == view
    ]
    for _ in range(DONOR_TRIES):
        donor = rng.choice(donors)
        objects = objects_of(donor)
        answers = {p.question: answer_from_objects(q, objects) for p, q in asked}
        if any(parse_yes_no(p.answer) is True and answers[p.question] is False for p, _ in asked):
            labels = {
                k: None if v is None else YES_ANSWER if v else KNOCKED_OUT_ANSWER for k, v in answers.items()
            }
            return Swap(view, mask, donor, labels)
    return None


def swapped(
    tokens: Tensor, donor_tokens: Tensor, pairs: Sequence[QAPair], swap: Swap
) -> tuple[Tensor, list[QAPair]]:
    """``tokens`` (1, h * w, hidden) with the view's tokens taken from ``donor_tokens`` (1, h * w, hidden),
    and ``pairs`` with every existence question about the view answered as the donor's annotations do
    (left out where they cannot tell)."""
    if donor_tokens.shape != tokens.shape:
        raise ValueError(f"donor tokens {tuple(donor_tokens.shape)} do not fit tokens {tuple(tokens.shape)}")
    kept = [p for p in pairs if swap.answers.get(p.question, "") is not None]
    relabelled = _relabelled(kept, swap.view, lambda p: swap.answers[p.question])
    return tokens_replaced(tokens, swap.token_mask, donor_tokens), relabelled

"""Sector knock-out: a training-time counterfactual that makes an existence answer depend on the asked
place of the BEV.

An aligned LLM can answer "Are there trucks to the back left of the ego car?" above the majority class
from what the whole scene holds, without reading the back-left tokens: on the shipped models, replacing
the asked sector's tokens by the frame's mean token flipped fewer answers than replacing the opposite
sector's (17 against 25 of 160 val questions), and no attention map pointed at the objects. So, with
some probability per sample, one view whose existence answer is Yes has its LLM tokens replaced by the
sample's mean token, and every packed existence question about that view is then trained to "No." (a
knocked-out sector shows nothing); the other views' questions keep their answers, since the six view
sectors do not overlap. The LLM can only learn both the plain and the knocked-out answers by reading
the asked view's own tokens."""

from __future__ import annotations

import random
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import torch

from model.data.answers import parse_yes_no
from model.data.existence_query import parse_existence_question
from model.data.geometry import BevGrid, ViewSectors
from model.data.split import QAPair

if TYPE_CHECKING:
    from torch import Tensor

KNOCKED_OUT_ANSWER = "No."


@dataclass(frozen=True, eq=False)  # holds an array: compare by identity
class Knockout:
    view: str  # the knocked-out view ("back left", ...)
    token_mask: np.ndarray  # (h * w,) bool: the LLM tokens whose cell centre lies in the view, row-major


def choose_knockout(
    pairs: tuple[QAPair, ...] | list[QAPair],
    sectors: ViewSectors,
    token_grid: BevGrid,
    probability: float,
    rng: random.Random,
) -> Knockout | None:
    """With ``probability``, one of the views that ``pairs`` ask an existence question about with the
    answer Yes (a seeded choice), and its cells on ``token_grid``; None otherwise or where no such view
    has a token."""
    if probability <= 0 or rng.random() >= probability:
        return None
    views = sorted(
        {
            query.view
            for p in pairs
            if (query := parse_existence_question(p.question)) is not None and parse_yes_no(p.answer) is True
        }
    )
    if not views:
        return None
    view = rng.choice(views)
    mask = sectors.sector_mask(token_grid, view).ravel()
    return Knockout(view, mask) if mask.any() else None


def knocked_out(
    tokens: Tensor, pairs: tuple[QAPair, ...] | list[QAPair], knockout: Knockout
) -> tuple[Tensor, list[QAPair]]:
    """``tokens`` (1, h * w, hidden) with the view's tokens replaced by their sample's mean token, and
    ``pairs`` with every existence question about the view answered :data:`KNOCKED_OUT_ANSWER`."""
    if tokens.dim() != 3 or tokens.shape[1] != knockout.token_mask.shape[0]:
        raise ValueError(
            f"a knock-out of {knockout.token_mask.shape[0]} tokens does not fit tokens {tuple(tokens.shape)}"
        )
    mask = torch.from_numpy(knockout.token_mask).to(tokens.device)[None, :, None]  # (1, N, 1)
    masked = torch.where(mask, tokens.mean(dim=1, keepdim=True), tokens)  # (1, N, hidden)
    answered = []
    for p in pairs:
        query = parse_existence_question(p.question)
        asks_view = query is not None and query.view == knockout.view
        answered.append(replace(p, answer=KNOCKED_OUT_ANSWER) if asks_view else p)
    return masked, answered

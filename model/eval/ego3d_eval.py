"""Ego3D cross-view reasoning scores (the paper's Table 3): MCQ accuracy per category, distance L1.

The paper evaluates the object-centric categories: Localization, absolute distance as MCQ, relative
distance (MCQ accuracy each), and absolute distance as a number (L1 in metres). Its "Avg." is the
question-weighted accuracy over the three MCQ categories: I_ViT's 13.95 / 23.81 / 52.94 on 43 / 42 / 34
questions give 34 / 119 = 28.57, its printed Avg. (the class mean would be 30.23). ``Ego3DScores``
carries both (``mcq_average`` and ``mcq_macro``).

A model answer counts for an MCQ when it names an option by letter ("B", "B.", "(B)", "B. 23 meters")
or by its exact text ("Back"); for a numeric question, the first number in it. Answers that parse to
nothing are wrong for MCQ and left out of the L1 (their count is reported).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

from model.data.ego3d import Ego3DItem, parse_option

MCQ_CATEGORIES: tuple[str, ...] = (
    "Localization",
    "Object_Centric_Absolute_Distance_MultiChoice",
    "Object_Centric_Relative_Distance",
)
NUMERIC_CATEGORY = "Object_Centric_Absolute_Distance"

_LETTER_RE = re.compile(r"^\(?([A-Z])\)?(?:[.):,\s]|$)")
_NUMBER_RE = re.compile(r"-?\d+(?:\.\d+)?")


def _plain(text: str) -> str:
    return " ".join(text.strip().rstrip(".").lower().split())


def parse_choice(answer: str, options: Sequence[str]) -> str | None:
    """The option letter an answer picks, or None."""
    parsed = [parse_option(option) for option in options]
    letters = {letter for letter, _ in parsed}
    text = answer.strip()
    match = _LETTER_RE.match(text)
    if match is not None and match.group(1) in letters:
        return match.group(1)
    by_text = {_plain(choice): letter for letter, choice in parsed}
    return by_text.get(_plain(text))


def parse_distance(answer: str) -> float | None:
    """The first number in the answer (metres), or None."""
    match = _NUMBER_RE.search(answer)
    return float(match.group(0)) if match else None


# The farthest two points of the BEV square (±51.2 m) can be: an answer with no number counts as the
# worst answer in range, max(d, WORST_DISTANCE_M - d) off, so that models are compared on the same items
# and saying nothing never beats a wrong number.
WORST_DISTANCE_M = 2 * 51.2 * math.sqrt(2)


def unparsed_distance_error(true_m: float) -> float:
    return max(true_m, WORST_DISTANCE_M - true_m)


@dataclass(frozen=True)
class Ego3DScores:
    accuracy: dict[str, float]  # MCQ category -> fraction correct (categories with items only)
    counts: dict[str, int]  # category -> number of items (MCQ and numeric)
    mcq_invalid: int  # MCQ answers that named no option
    # Mean |predicted - true| metres over every numeric item, an unparsed one counting as
    # unparsed_distance_error; NaN without numeric items.
    distance_l1: float
    distance_invalid: int  # numeric answers without a number
    mcq_correct: tuple[bool, ...] = ()  # per MCQ item, in item order (its mean is ``mcq_average``)
    distance_errors: tuple[float, ...] = ()  # per numeric item, in item order (its mean is distance_l1)

    @property
    def mcq_average(self) -> float:
        """The paper's Avg.: correct over all MCQ items."""
        total = sum(self.counts.get(c, 0) for c in self.accuracy)
        if not total:
            return math.nan
        return sum(self.accuracy[c] * self.counts[c] for c in self.accuracy) / total

    @property
    def mcq_macro(self) -> float:
        return sum(self.accuracy.values()) / len(self.accuracy) if self.accuracy else math.nan


def ego3d_scores(items: Sequence[Ego3DItem], answers: Sequence[str]) -> Ego3DScores:
    """Score ``answers[i]`` for ``items[i]``; items of other categories are ignored."""
    if len(items) != len(answers):
        raise ValueError(f"{len(answers)} answers for {len(items)} items")
    correct: dict[str, int] = {}
    counts: dict[str, int] = {}
    mcq_invalid = distance_invalid = 0
    errors: list[float] = []
    mcq_correct: list[bool] = []
    for item, answer in zip(items, answers, strict=True):
        if item.category in MCQ_CATEGORIES:
            if item.options is None:
                raise ValueError(f"{item.category} item {item.question!r} has no options")
            counts[item.category] = counts.get(item.category, 0) + 1
            choice = parse_choice(answer, item.options)
            mcq_invalid += choice is None
            correct[item.category] = correct.get(item.category, 0) + (choice == item.answer)
            mcq_correct.append(choice == item.answer)
        elif item.category == NUMERIC_CATEGORY:
            counts[item.category] = counts.get(item.category, 0) + 1
            metres = parse_distance(answer)
            true_m = float(item.answer)
            if metres is None:
                distance_invalid += 1
                errors.append(unparsed_distance_error(true_m))
            else:
                errors.append(abs(metres - true_m))
    accuracy = {c: correct[c] / counts[c] for c in MCQ_CATEGORIES if counts.get(c)}
    return Ego3DScores(
        accuracy=accuracy,
        counts=counts,
        mcq_invalid=mcq_invalid,
        distance_l1=sum(errors) / len(errors) if errors else math.nan,
        distance_invalid=distance_invalid,
        mcq_correct=tuple(mcq_correct),
        distance_errors=tuple(errors),
    )

"""Binary classification scores for the yes/no existence questions (the paper's Tables 1-2).

"Yes." is the positive class. A prediction that is neither yes nor no (``None``) counts as wrong for
accuracy and as a missed positive (it is never a predicted "Yes"), so a model cannot gain by refusing.

The paper's per-class tables end in an "Avg." column that its caption calls "averaged across all 10
categories", but its numbers are the question-weighted (micro) accuracy: InternVL3-1B's ten class
accuracies average to 89.9 while its "Avg." is 90.8, which is exactly its overall Acc. in Table 2 (the
majority-class row: 73.7 vs 78.2). ``ExistenceReport`` therefore carries both: ``average`` (micro, as the
paper's numbers) and ``macro_accuracy`` (the mean over classes, as its caption says).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from model.data.sample import DETECTION_CLASSES


@dataclass(frozen=True)
class BinaryScores:
    """Counts of one set of yes/no predictions; the ratios are fractions in [0, 1]."""

    tp: int
    fp: int
    tn: int
    fn: int  # answered "No" to a "Yes." question
    invalid_yes: int = 0  # neither yes nor no, on a "Yes." question: a missed positive
    invalid_no: int = 0  # neither yes nor no, on a "No." question: wrong, but not a false positive

    @property
    def n(self) -> int:
        return self.tp + self.fp + self.tn + self.fn + self.invalid_yes + self.invalid_no

    @property
    def invalid(self) -> int:
        return self.invalid_yes + self.invalid_no

    @property
    def accuracy(self) -> float:
        return (self.tp + self.tn) / self.n if self.n else math.nan

    @property
    def precision(self) -> float:
        """tp / (tp + fp); 0 when nothing was predicted positive (sklearn's zero_division=0)."""
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 0.0

    @property
    def recall(self) -> float:
        positives = self.tp + self.fn + self.invalid_yes
        return self.tp / positives if positives else 0.0

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r else 0.0


def binary_scores(predicted: Sequence[bool | None], truth: Sequence[bool]) -> BinaryScores:
    """Scores of ``predicted`` (None = unparsed answer) against ``truth``."""
    if len(predicted) != len(truth):
        raise ValueError(f"{len(predicted)} predictions for {len(truth)} questions")
    counts = {"tp": 0, "fp": 0, "tn": 0, "fn": 0, "invalid_yes": 0, "invalid_no": 0}
    for p, t in zip(predicted, truth, strict=True):
        if p is None:
            key = "invalid_yes" if t else "invalid_no"
        else:
            key = ("tp" if t else "fp") if p else ("fn" if t else "tn")
        counts[key] += 1
    return BinaryScores(**counts)


@dataclass(frozen=True)
class ExistenceReport:
    overall: BinaryScores
    per_class: dict[str, BinaryScores]  # only classes with at least one question, in DETECTION_CLASSES order

    @property
    def average(self) -> float:
        """The paper's "Avg.": overall (question-weighted) accuracy; see the module docstring."""
        return self.overall.accuracy

    @property
    def macro_accuracy(self) -> float:
        """Mean of the per-class accuracies over the classes that have questions."""
        if not self.per_class:
            return math.nan
        return sum(s.accuracy for s in self.per_class.values()) / len(self.per_class)


def existence_report(
    classes: Sequence[str], predicted: Sequence[bool | None], truth: Sequence[bool]
) -> ExistenceReport:
    """Overall and per-class scores; ``classes[i]`` is the detection class question i asks about."""
    if not len(classes) == len(predicted) == len(truth):
        raise ValueError(
            f"lengths differ: {len(classes)} classes, {len(predicted)} predictions, {len(truth)}"
        )
    unknown = sorted(set(classes) - set(DETECTION_CLASSES))
    if unknown:
        raise ValueError(f"unknown detection classes {unknown}; expected some of {DETECTION_CLASSES}")
    per_class = {}
    for cls in DETECTION_CLASSES:
        idx = [i for i, c in enumerate(classes) if c == cls]
        if idx:
            per_class[cls] = binary_scores([predicted[i] for i in idx], [truth[i] for i in idx])
    return ExistenceReport(binary_scores(predicted, truth), per_class)

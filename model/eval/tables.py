"""Markdown tables in the paper's layouts, printed next to the paper's own numbers.

Every table lists this project's rows first, then the paper's rows (copied from the BEVLM paper;
the constants below). Absolute numbers are not comparable (a 135 M LLM on a generated world against
InternVL3 on nuScenes), so agreement is judged on the paper's *claims*: orderings ("B tokens beat image
tokens") or closeness ("pooling is within a point of convolution"). ``PAPER_CLAIMS`` states them on
the paper's row names; a row of ours names the paper row it reproduces (``Row.paper``), and
``check_claims`` evaluates each claim on both. A table's "vs. paper" column says, per row, whether the
claims about it hold here, and the notes under the table list every claim with both sets of numbers.

Units follow the paper: accuracies in %, language scores as fractions (CIDEr unbounded), L2 and L1 in
metres, NeuroNCAP score 0-5, collision rate as a fraction, impact speed in m/s.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from model.drive.planning import HORIZONS_S, L2Report, NcapOverSeeds
from model.eval.ego3d_eval import Ego3DScores
from model.eval.language import DriveLMScores, LanguageScores
from model.eval.metrics import ExistenceReport

Values = Mapping[str, float]

# ---------------------------------------------------------------------------------------------
# The paper's numbers

# Table 1 (and its appendix extension): class columns in the paper's order, then "avg".
TABLE1_CLASSES: tuple[str, ...] = (
    "car",
    "pedestrian",
    "truck",
    "traffic_cone",
    "barrier",
    "trailer",
    "construction_vehicle",
    "bus",
    "motorcycle",
    "bicycle",
)
TABLE1_TOP5: tuple[str, ...] = TABLE1_CLASSES[:5]  # the main text's five most frequent classes
CLASS_HEADERS: dict[str, str] = {
    "car": "cars",
    "pedestrian": "peds.",
    "truck": "trucks",
    "traffic_cone": "cones",
    "barrier": "barriers",
    "trailer": "trailers",
    "construction_vehicle": "const. veh.",
    "bus": "buses",
    "motorcycle": "motorcycles",
    "bicycle": "bicycles",
}


def _row(keys: Sequence[str], numbers: Sequence[float]) -> dict[str, float]:
    if len(keys) != len(numbers):
        raise ValueError(f"{len(numbers)} numbers for columns {list(keys)}")
    return dict(zip(keys, numbers, strict=True))


_T1 = (*TABLE1_CLASSES, "avg")
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "Majority class": _row(_T1, (92.7, 81.9, 65.0, 59.6, 54.8, 66.7, 83.4, 75.0, 79.9, 77.5, 78.2)),
    "Linear probe": _row(_T1, (94.6, 87.2, 84.2, 83.8, 83.9, 95.4, 87.2, 85.3, 84.2, 84.4, 88.7)),
    "Detection (UniAD)": _row(_T1, (91.1, 90.9, 86.7, 99.0, 99.6, 92.6, 95.7, 96.1, 94.8, 93.6, 92.8)),
    "InternVL3-1B, B_UniAD": _row(_T1, (94.7, 88.9, 85.8, 90.1, 88.6, 94.9, 90.4, 90.0, 90.2, 85.6, 90.8)),
    "InternVL3-8B, B_UniAD": _row(_T1, (97.7, 94.8, 89.7, 94.0, 95.0, 97.2, 92.0, 96.7, 96.0, 94.8, 95.3)),
    # Only in the main text's five-class table.
    "DeepSeek-VL-1B, B_UniAD": _row((*TABLE1_TOP5, "avg"), (95.1, 92.0, 84.9, 92.6, 92.2, 92.2)),
}

_T2 = ("acc", "prec", "recall", "f1")
PAPER_TABLE2: dict[str, dict[str, float]] = {
    "InternVL3-1B, I_ViT (no proj.)": _row(_T2, (74.2, 72.2, 97.7, 83.0)),
    "InternVL3-1B, I_ViT": _row(_T2, (90.3, 90.0, 95.5, 92.7)),
    "InternVL3-1B, I_UniAD": _row(_T2, (89.8, 90.1, 94.6, 92.3)),
    "InternVL3-8B, I_UniAD": _row(_T2, (94.5, 94.6, 97.0, 95.8)),
    "InternVL3-1B, B_UniAD": _row(_T2, (90.8, 90.3, 96.1, 93.1)),
    "InternVL3-8B, B_UniAD": _row(_T2, (95.3, 95.2, 97.7, 96.4)),
    "DS-VL-1B, I_ViT (no proj.)": _row(_T2, (61.5, 84.1, 49.8, 62.6)),
    "DS-VL-1B, I_ViT": _row(_T2, (85.3, 86.5, 91.5, 89.0)),
    "DS-VL-1B, I_UniAD": _row(_T2, (90.4, 89.9, 97.3, 93.5)),
    "DS-VL-1B, B_UniAD": _row(_T2, (92.2, 90.5, 98.2, 94.2)),
}

_T3 = ("tokens", "loc", "abs", "rel", "avg", "l1")
PAPER_TABLE3: dict[str, dict[str, float]] = {
    "I_ViT": _row(_T3, (4608, 13.95, 23.81, 52.94, 28.57, 14.15)),
    "I_ViT w/ ft.": _row(_T3, (4608, 60.47, 50.00, 79.41, 62.19, 7.42)),
    "I_UniAD": _row(_T3, (2250, 39.53, 26.19, 64.71, 42.02, 9.01)),
    "B_UniAD": _row(_T3, (2500, 67.44, 45.24, 73.53, 61.34, 7.05)),
}
PAPER_TABLE3_ENCODER: dict[str, str] = {
    "I_ViT": "400M",
    "I_ViT w/ ft.": "400M",
    "I_UniAD": "40M",
    "B_UniAD": "44M",
}

_T4 = ("l2_1s", "l2_2s", "l2_3s", "l2_avg", "score", "score_std", "cr", "cr_std")
PAPER_TABLE4: dict[str, dict[str, float]] = {
    "UniAD, Baseline BEV": _row(_T4, (0.50, 0.99, 1.67, 1.05, 2.38, 1.52, 0.56, 0.31)),
    "UniAD, Rand. aux. head": _row(_T4, (0.59, 1.09, 1.79, 1.16, 1.75, 0.96, 0.73, 0.19)),
    "UniAD, VLM-AD trans.": _row(_T4, (0.56, 1.02, 1.64, 1.07, 2.02, 1.18, 0.70, 0.23)),
    "UniAD, VLM-AD CLIP": _row(_T4, (0.57, 1.01, 1.64, 1.07, 2.07, 1.13, 0.67, 0.23)),
    "UniAD, Distilled BEV 1B": _row(_T4, (0.46, 0.91, 1.55, 0.97, 2.93, 0.69, 0.54, 0.19)),
    "UniAD, Distilled BEV 8B": _row(_T4, (0.48, 0.94, 1.59, 1.00, 3.05, 1.26, 0.47, 0.30)),
    "VAD, Baseline BEV": _row(_T4, (0.47, 0.79, 1.19, 0.82, 3.24, 1.21, 0.37, 0.24)),
    "VAD, Distilled BEV 8B": _row(_T4, (0.40, 0.71, 1.11, 0.74, 3.42, 0.97, 0.34, 0.20)),
}

_TD = ("bleu4", "rouge_l", "meteor", "cider", *TABLE1_TOP5, "avg")
PAPER_DOWNSAMPLING: dict[str, dict[str, float]] = {
    "InternVL3-1B, Convolution": _row(_TD, (0.469, 0.686, 0.610, 3.747, 94.4, 90.0, 84.6, 86.9, 90.4, 91.0)),
    "InternVL3-1B, Depthw. Conv": _row(_TD, (0.461, 0.680, 0.604, 3.657, 94.9, 88.2, 85.5, 89.4, 89.3, 90.6)),
    "InternVL3-1B, Concat": _row(_TD, (0.454, 0.673, 0.597, 3.621, 93.8, 88.2, 86.4, 89.4, 90.0, 90.2)),
    "InternVL3-1B, Avg. Pool": _row(_TD, (0.472, 0.686, 0.609, 3.796, 94.8, 89.1, 85.2, 89.7, 90.8, 90.9)),
    "InternVL3-1B, Max. Pool": _row(_TD, (0.468, 0.682, 0.606, 3.765, 94.7, 88.9, 85.8, 90.1, 88.6, 90.8)),
    "InternVL3-8B, Concat": _row(_TD, (0.468, 0.661, 0.567, 3.521, 95.6, 91.1, 87.3, 89.4, 91.5, 92.4)),
    "InternVL3-8B, Avg. Pool": _row(_TD, (0.441, 0.627, 0.559, 3.646, 97.2, 95.5, 91.5, 93.6, 96.4, 95.3)),
    "InternVL3-8B, Max. Pool": _row(_TD, (0.485, 0.673, 0.579, 3.703, 97.7, 94.8, 89.7, 94.0, 95.0, 95.3)),
}

VQA_SUBSETS: tuple[str, ...] = ("perception", "prediction", "behavior", "planning")
_TV = ("l2_1s", "l2_2s", "l2_3s", "l2_avg", "score", "score_std", "cr", "cr_std", "impact_speed")
PAPER_VQA_ABLATION: dict[str, dict[str, float]] = {
    "Baseline BEV": _row(_TV, (0.50, 0.99, 1.67, 1.05, 2.38, 1.52, 0.56, 0.31, 6.11)),
    "Distilled 1B, perception + prediction": _row(
        _TV, (0.48, 0.95, 1.62, 1.02, 2.77, 1.11, 0.54, 0.25, 4.64)
    ),
    "Distilled 1B, behavior + planning": _row(_TV, (0.48, 0.94, 1.62, 1.01, 2.75, 1.30, 0.54, 0.26, 3.97)),
    "Distilled 1B, all": _row(_TV, (0.46, 0.91, 1.55, 0.97, 2.93, 0.69, 0.54, 0.19, 4.08)),
}
PAPER_VQA_SUBSETS: dict[str, frozenset[str]] = {
    "Baseline BEV": frozenset(),
    "Distilled 1B, perception + prediction": frozenset({"perception", "prediction"}),
    "Distilled 1B, behavior + planning": frozenset({"behavior", "planning"}),
    "Distilled 1B, all": frozenset(VQA_SUBSETS),
}

PAPER_TABLES: dict[str, dict[str, dict[str, float]]] = {
    "table1": PAPER_TABLE1,
    "table2": PAPER_TABLE2,
    "table3": PAPER_TABLE3,
    "table4": PAPER_TABLE4,
    "downsampling": PAPER_DOWNSAMPLING,
    "vqa_ablation": PAPER_VQA_ABLATION,
}

# ---------------------------------------------------------------------------------------------
# Claims


@dataclass(frozen=True)
class PaperClaim:
    """``a`` is better than ``b`` on ``metric`` (or, with ``tolerance``, within it of ``b``)."""

    text: str
    table: str  # key of PAPER_TABLES
    a: str  # paper row; the claim is noted on the row of ours that reproduces it
    b: str  # paper row
    metric: str
    higher_is_better: bool = True
    tolerance: float | None = None

    def holds(self, value_a: float, value_b: float) -> bool | None:
        if math.isnan(value_a) or math.isnan(value_b):
            return None
        if self.tolerance is not None:
            return abs(value_a - value_b) <= self.tolerance
        return value_a > value_b if self.higher_is_better else value_a < value_b


PAPER_CLAIMS: tuple[PaperClaim, ...] = (
    PaperClaim(
        "BEV tokens beat the majority class (Avg.)",
        "table1",
        "InternVL3-1B, B_UniAD",
        "Majority class",
        "avg",
    ),
    PaperClaim(
        "BEV tokens beat the linear probe (Avg.)", "table1", "InternVL3-1B, B_UniAD", "Linear probe", "avg"
    ),
    PaperClaim(
        "BEV tokens come within 3 points of the detection head (Avg.)",
        "table1",
        "InternVL3-1B, B_UniAD",
        "Detection (UniAD)",
        "avg",
        tolerance=3.0,
    ),
    PaperClaim(
        "The linear probe beats the majority class (Avg.)", "table1", "Linear probe", "Majority class", "avg"
    ),
    PaperClaim(
        "BEV tokens beat image tokens of the same backbone (Acc.)",
        "table2",
        "InternVL3-1B, B_UniAD",
        "InternVL3-1B, I_UniAD",
        "acc",
    ),
    PaperClaim(
        "BEV tokens beat image tokens on cross-view MCQ (Avg.)", "table3", "B_UniAD", "I_UniAD", "avg"
    ),
    PaperClaim(
        "BEV tokens estimate distances better than image tokens (L1)",
        "table3",
        "B_UniAD",
        "I_UniAD",
        "l1",
        higher_is_better=False,
    ),
    PaperClaim(
        "The distilled encoder raises the NeuroNCAP score",
        "table4",
        "UniAD, Distilled BEV 1B",
        "UniAD, Baseline BEV",
        "score",
    ),
    PaperClaim(
        "The distilled encoder lowers the open-loop L2 (Avg.)",
        "table4",
        "UniAD, Distilled BEV 1B",
        "UniAD, Baseline BEV",
        "l2_avg",
        higher_is_better=False,
    ),
    PaperClaim(
        "A random auxiliary VQA head lowers the NeuroNCAP score",
        "table4",
        "UniAD, Rand. aux. head",
        "UniAD, Baseline BEV",
        "score",
        higher_is_better=False,
    ),
    PaperClaim(
        "A learned convolution gains at most a point over max pooling (Avg.)",
        "downsampling",
        "InternVL3-1B, Convolution",
        "InternVL3-1B, Max. Pool",
        "avg",
        tolerance=1.0,
    ),
    PaperClaim(
        "Distilling on all four subsets beats perception + prediction alone (score)",
        "vqa_ablation",
        "Distilled 1B, all",
        "Distilled 1B, perception + prediction",
        "score",
    ),
    PaperClaim(
        "Distilling on all four subsets beats behavior + planning alone (score)",
        "vqa_ablation",
        "Distilled 1B, all",
        "Distilled 1B, behavior + planning",
        "score",
    ),
    PaperClaim(
        "Distillation lowers the mean impact speed",
        "vqa_ablation",
        "Distilled 1B, all",
        "Baseline BEV",
        "impact_speed",
        higher_is_better=False,
    ),
)


@dataclass(frozen=True)
class Row:
    """One row of ours: its label, values keyed like the paper's columns, and the paper row it mirrors."""

    label: str
    values: Values
    paper: str | None = None
    text: Mapping[str, str] = field(default_factory=dict)  # non-numeric cells, e.g. "Enc. Size"
    # Why a claim on this row cannot be judged although it has numbers (e.g. a model that never
    # answered in the expected form scores 0, which would "win" any comparison against it).
    unchecked: str | None = None
    # metric -> {item key: value}, one value per item (question, closed-loop run, plan) whose mean is
    # ``values[metric]``. A key names the same item in every row, so two rows' values pair up for the
    # claims' ``difference_ci``.
    per_item: Mapping[str, Mapping[Hashable, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class CheckedClaim:
    claim: PaperClaim
    paper: tuple[float, float]
    ours: tuple[float, float] | None  # None when this run has no rows for both sides
    row: str | None  # the label of our row for ``claim.a``
    unchecked: str | None = None  # why the claim is not judged although both rows have numbers
    # 95 % paired-bootstrap interval of ours[0] - ours[1]; None without per-item values on both rows
    difference_ci: tuple[float, float] | None = None

    @property
    def paper_holds(self) -> bool | None:
        return self.claim.holds(*self.paper)

    @property
    def ours_holds(self) -> bool | None:
        return None if self.ours is None else self.claim.holds(*self.ours)

    @property
    def agrees(self) -> bool | None:
        if self.unchecked is not None or self.ours_holds is None:
            return None
        return self.ours_holds == self.paper_holds

    @property
    def settled(self) -> bool | None:
        """Whether the verdict survives resampling: the claim read on the difference is the same at
        both ends of its interval, i.e. the interval does not cross the claim's boundary (0 for an
        ordering, ±tolerance for closeness). None when there is no verdict or no interval."""
        if self.agrees is None or self.difference_ci is None:
            return None
        lo, hi = self.difference_ci
        tol = self.claim.tolerance
        if tol is not None and lo < -tol and hi > tol:
            return False  # both ends outside the tolerance, on either side of it
        # The claim read on the difference alone (a - b against 0) is monotone on each side, so the
        # two ends agreeing means every difference in between agrees.
        return self.claim.holds(lo, 0.0) == self.claim.holds(hi, 0.0)

    def describe(self) -> str:
        paper = f"paper {_num(self.paper[0])} vs {_num(self.paper[1])}"
        ours = "not run here" if self.ours is None else f"here {_num(self.ours[0])} vs {_num(self.ours[1])}"
        verdict = {True: "agrees", False: "**disagrees**", None: "not checked"}[self.agrees]
        extra = "" if self.unchecked is None else f"; {self.unchecked}"
        if self.difference_ci is not None:
            extra += f"; difference {format_ci(self.difference_ci)}"
            if self.settled is False:
                extra += ", within noise"
        return f"{verdict}: {self.claim.text} ({paper}; {ours}{extra})"


def format_ci(ci: tuple[float, float]) -> str:
    return f"[{ci[0]:+.2f}, {ci[1]:+.2f}]"


BOOTSTRAP_RESAMPLES = 4000


def paired_difference_ci(
    a: Sequence[float],
    b: Sequence[float],
    level: float = 0.95,
    resamples: int = BOOTSTRAP_RESAMPLES,
    units: Sequence[Hashable] | None = None,
) -> tuple[float, float]:
    """Percentile bootstrap interval of mean(a) - mean(b) (a[i] and b[i] are one item under two
    models, so the pairing cancels the items' own difficulty). Seeded: the same inputs give the same
    interval. numpy only (scipy.stats.bootstrap would be the one use of scipy).

    ``units[i]`` names the independent unit item i belongs to (the key frame a question asks about):
    whole units are resampled, so a dozen questions about one frame count as one draw, not twelve.
    None: every item is its own unit."""
    diff = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)  # (n,)
    if diff.ndim != 1 or len(diff) < 2 or len(a) != len(b):
        raise ValueError(f"need two equally long sequences of at least 2 items, got {len(a)} and {len(b)}")
    if units is None:
        units = range(len(diff))
    if len(units) != len(diff):
        raise ValueError(f"{len(units)} units for {len(diff)} items")
    index = {u: j for j, u in enumerate(dict.fromkeys(units))}
    unit_of = np.array([index[u] for u in units])  # (n,)
    sums = np.bincount(unit_of, weights=diff)  # (G,)
    counts = np.bincount(unit_of).astype(np.float64)  # (G,)
    rng = np.random.default_rng(0)
    draws = rng.integers(0, len(sums), size=(resamples, len(sums)))  # (resamples, G)
    means = sums[draws].sum(axis=1) / counts[draws].sum(axis=1)  # (resamples,)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def check_claims(
    table: str,
    rows: Sequence[Row],
    claims: Sequence[PaperClaim] = PAPER_CLAIMS,
    chance: Mapping[str, float] | None = None,
) -> list[CheckedClaim]:
    """The claims of ``table`` evaluated on the paper's rows and on the rows of ours that mirror them.

    ``chance[metric]`` is what the majority class scores on the same items. A closeness claim ("within
    3 points of") is not informative when neither row beats it: two models at chance are close to
    each other too, whatever they know."""
    paper = PAPER_TABLES[table]
    unknown = [row.paper for row in rows if row.paper is not None and row.paper not in paper]
    if unknown:
        raise ValueError(f"rows name paper rows {unknown} that {table} does not have: {list(paper)}")
    by_paper = {row.paper: row for row in rows if row.paper is not None}
    out = []
    for claim in claims:
        if claim.table != table:
            continue
        paper_values = (paper[claim.a][claim.metric], paper[claim.b][claim.metric])
        a, b = by_paper.get(claim.a), by_paper.get(claim.b)
        ours = None
        if a is not None and b is not None and claim.metric in a.values and claim.metric in b.values:
            ours = (float(a.values[claim.metric]), float(b.values[claim.metric]))
        reasons = [r.unchecked for r in (a, b) if r is not None and r.unchecked]
        floor = (chance or {}).get(claim.metric)
        if claim.tolerance is not None and ours is not None and floor is not None and max(ours) <= floor:
            reasons.append(
                f"not informative: neither row is above the majority class ({_num(floor)}), and two "
                "rows at chance are close whatever they know"
            )
        unchecked = "; ".join(reasons) or None
        ci = None
        if ours is not None and a is not None and b is not None:
            items_a, items_b = a.per_item.get(claim.metric), b.per_item.get(claim.metric)
            # Only on the very same items: a row that lost some (a failed run) has no interval.
            if items_a is not None and items_b is not None and items_a.keys() == items_b.keys():
                keys = list(items_a)
                # A (unit, index) key resamples by unit (percent_per_item); a plain key is its own unit.
                units = [k[0] if isinstance(k, tuple) else k for k in keys]
                if len(keys) >= 2:
                    a_items, b_items = [items_a[k] for k in keys], [items_b[k] for k in keys]
                    ci = paired_difference_ci(a_items, b_items, units=units)
        label = a.label if a is not None else None
        out.append(CheckedClaim(claim, paper_values, ours, label, unchecked, ci))
    return out


# ---------------------------------------------------------------------------------------------
# Rendering


def _num(value: float, digits: int = 2) -> str:
    return "–" if value is None or math.isnan(value) else f"{value:.{digits}f}"


@dataclass(frozen=True)
class Column:
    key: str
    header: str
    digits: int = 1
    std_key: str | None = None  # printed as "mean ± std"
    is_text: bool = False  # taken from Row.text (or the paper's text constants)

    def cell(self, values: Values, text: Mapping[str, str]) -> str:
        if self.is_text:
            return text.get(self.key, "")
        if self.key not in values:
            return ""
        out = _num(float(values[self.key]), self.digits)
        if (
            self.std_key is not None
            and self.std_key in values
            and not math.isnan(float(values[self.std_key]))
        ):
            out += f" ± {_num(float(values[self.std_key]), self.digits)}"
        return out


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub-flavoured markdown table."""
    widths = [len(h) for h in headers]
    for row in rows:
        if len(row) != len(headers):
            raise ValueError(f"row {list(row)} has {len(row)} cells for {len(headers)} columns")
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in widths) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def render_table(
    title: str,
    table: str,
    columns: Sequence[Column],
    rows: Sequence[Row],
    notes: Sequence[str] = (),
    paper_text: Mapping[str, Mapping[str, str]] | None = None,
    claims: Sequence[PaperClaim] = PAPER_CLAIMS,
) -> str:
    """Our rows (with a "vs. paper" cell), then the paper's rows, then the claims and ``notes``."""
    checked = check_claims(table, rows, claims)
    headers = ["Model", *(c.header for c in columns), "vs. paper"]
    body = []
    for row in rows:
        verdicts = [c for c in checked if c.row == row.label and c.agrees is not None]
        if not verdicts:
            verdict = "" if row.unchecked is None else f"not judged: {row.unchecked}"
        elif all(c.agrees for c in verdicts):
            verdict = "agrees" + (" (within noise)" if any(c.settled is False for c in verdicts) else "")
        else:
            verdict = "disagrees: " + "; ".join(
                c.claim.text + (" (within noise)" if c.settled is False else "")
                for c in verdicts
                if not c.agrees
            )
        body.append([row.label, *(c.cell(row.values, row.text) for c in columns), verdict])
    for name, values in PAPER_TABLES[table].items():
        text = (paper_text or {}).get(name, {})
        body.append([f"*paper: {name}*", *(c.cell(values, text) for c in columns), ""])
    parts = [f"### {title}", "", markdown_table(headers, body)]
    claim_lines = [f"- {c.describe()}" for c in checked]
    if claim_lines or notes:
        parts += ["", *claim_lines, *(f"- {n}" for n in notes)]
    return "\n".join(parts) + "\n"


# ---------------------------------------------------------------------------------------------
# Values of ours, keyed like the paper's columns


def existence_values(report: ExistenceReport) -> dict[str, float]:
    """Per-class accuracy and the paper's "avg" (micro), in %, plus "macro", "acc", "prec", "recall",
    "f1" (Table 2). Classes without questions are left out."""
    out = {cls: 100 * s.accuracy for cls, s in report.per_class.items()}
    out["avg"] = 100 * report.average
    out["macro"] = 100 * report.macro_accuracy
    overall = report.overall
    out.update(
        acc=100 * overall.accuracy,
        prec=100 * overall.precision,
        recall=100 * overall.recall,
        f1=100 * overall.f1,
    )
    return out


def ego3d_values(scores: Ego3DScores, tokens: int) -> dict[str, float]:
    acc = scores.accuracy
    return {
        "tokens": float(tokens),
        "loc": 100 * acc.get("Localization", math.nan),
        "abs": 100 * acc.get("Object_Centric_Absolute_Distance_MultiChoice", math.nan),
        "rel": 100 * acc.get("Object_Centric_Relative_Distance", math.nan),
        "avg": 100 * scores.mcq_average,
        "macro": 100 * scores.mcq_macro,
        "l1": scores.distance_l1,
    }


def planning_values(l2: L2Report | None, ncap: NcapOverSeeds | None) -> dict[str, float]:
    """UniAD-convention L2 under the paper's keys, VAD/ST-P3 under "l2avg_*", NeuroNCAP mean ± std."""
    out: dict[str, float] = {}
    if l2 is not None:
        out.update({f"l2_{t}s": l2.at[t] for t in HORIZONS_S})
        out["l2_avg"] = l2.at_mean
        out.update({f"l2avg_{t}s": l2.average[t] for t in HORIZONS_S})
        out["l2avg_avg"] = l2.average_mean
    if ncap is not None:
        out.update(
            score=ncap.score.mean,
            score_std=ncap.score.std,
            cr=ncap.collision_rate.mean,
            cr_std=ncap.collision_rate.std,
            impact_speed=ncap.mean_impact_speed,
        )
    return out


def language_values(scores: LanguageScores) -> dict[str, float]:
    return {
        "bleu4": scores.bleu4,
        "rouge_l": scores.rouge_l,
        "meteor": math.nan if scores.meteor is None else scores.meteor,
        "cider": scores.cider,
    }


# ---------------------------------------------------------------------------------------------
# The tables


def _class_columns(classes: Sequence[str]) -> list[Column]:
    return [Column(c, CLASS_HEADERS[c]) for c in classes]


def table1(rows: Sequence[Row], classes: Sequence[str] = TABLE1_CLASSES) -> str:
    """BEV projector alignment: per-class existence accuracy (%); ``TABLE1_TOP5`` for the main text."""
    columns = [*_class_columns(classes), Column("avg", "**Avg.**"), Column("macro", "class mean")]
    return render_table(
        "Object existence per class (Table 1)",
        "table1",
        columns,
        rows,
        notes=[
            "Avg. is the question-weighted accuracy, as the paper's numbers are (its 1B row's class mean "
            "is 89.9, its Avg. 90.8 = Table 2's Acc.); 'class mean' is the plain mean over classes.",
        ],
    )


def table2(rows: Sequence[Row]) -> str:
    """Accuracy, precision, recall, F1 (%) on the existence questions ("Yes." is positive)."""
    columns = [
        Column("acc", "**Acc.**"),
        Column("prec", "Prec."),
        Column("recall", "Recall"),
        Column("f1", "F1"),
    ]
    return render_table("Object existence, binary scores (Table 2)", "table2", columns, rows)


def table3(rows: Sequence[Row]) -> str:
    """Ego3D cross-view reasoning: MCQ accuracy (%) and distance L1 (m), with encoder size and tokens."""
    columns = [
        Column("encoder", "Enc. Size", is_text=True),
        Column("tokens", "#Token", digits=0),
        Column("loc", "Loc.", digits=2),
        Column("abs", "Abs-Dist.", digits=2),
        Column("rel", "Rel-Dist.", digits=2),
        Column("avg", "**Avg.**", digits=2),
        Column("l1", "L1 (m)", digits=2),
    ]
    paper_text = {name: {"encoder": size} for name, size in PAPER_TABLE3_ENCODER.items()}
    return render_table(
        "Cross-view spatial reasoning (Table 3, Ego3D style)",
        "table3",
        columns,
        rows,
        notes=["Avg. is the question-weighted MCQ accuracy, as the paper's numbers are."],
        paper_text=paper_text,
    )


def _l2_columns() -> list[Column]:
    columns = [Column(f"l2_{t}s", f"L2@{t}s", digits=2) for t in HORIZONS_S]
    columns.append(Column("l2_avg", "Avg.L2", digits=2))
    columns += [Column(f"l2avg_{t}s", f"L2avg@{t}s", digits=2) for t in HORIZONS_S]
    return columns


def table4(rows: Sequence[Row]) -> str:
    """Open-loop L2 (both conventions) and closed-loop NeuroNCAP score and collision rate."""
    columns = [
        *_l2_columns(),
        Column("score", "NeuroNCAP score", digits=2, std_key="score_std"),
        Column("cr", "CR", digits=2, std_key="cr_std"),
    ]
    return render_table(
        "Open-loop and closed-loop planning (Table 4)",
        "table4",
        columns,
        rows,
        notes=[
            "L2@t: UniAD's convention (the error at t), as the paper reports; L2avg@t: VAD/ST-P3's "
            "(the mean over waypoints up to t).",
            "NeuroNCAP score and CR: mean ± std over seeds; each seed averaged per scenario, then per "
            "type (stationary, frontal, side), then over types.",
        ],
    )


def downsampling_table(rows: Sequence[Row]) -> str:
    """BEV token downsampling ablation: language scores and existence accuracy of the top-5 classes."""
    columns = [
        Column("bleu4", "B", digits=3),
        Column("rouge_l", "R", digits=3),
        Column("meteor", "M", digits=3),
        Column("cider", "C", digits=3),
        *_class_columns(TABLE1_TOP5),
        Column("avg", "**Avg.**"),
    ]
    return render_table("Ablation: BEV token downsampling", "downsampling", columns, rows)


def vqa_ablation_table(rows: Sequence[Row]) -> str:
    """VQA subsets used for distillation; subset cells come from ``Row.text`` ("✓" or "")."""
    columns = [
        *(Column(s, s.capitalize(), is_text=True) for s in VQA_SUBSETS),
        *_l2_columns(),
        Column("score", "NeuroNCAP score", digits=2, std_key="score_std"),
        Column("cr", "CR", digits=2, std_key="cr_std"),
        Column("impact_speed", "Imp. Vel. (m/s)", digits=2),
    ]
    paper_text = {name: subset_cells(subsets) for name, subsets in PAPER_VQA_SUBSETS.items()}
    return render_table(
        "Ablation: distillation VQA subsets", "vqa_ablation", columns, rows, paper_text=paper_text
    )


def subset_cells(subsets: frozenset[str]) -> dict[str, str]:
    """{"perception": "✓", ...} for ``Row.text`` of a VQA-ablation row."""
    unknown = sorted(subsets - set(VQA_SUBSETS))
    if unknown:
        raise ValueError(f"unknown VQA subsets {unknown}; expected some of {VQA_SUBSETS}")
    return {s: ("✓" if s in subsets else "") for s in VQA_SUBSETS}


def language_table(rows: Sequence[tuple[str, LanguageScores, DriveLMScores | None]]) -> str:
    """Open-ended answers: COCO metrics over all answers, and DriveLM's official accuracy and match."""
    headers = ["Model", "BLEU-4", "ROUGE-L", "METEOR", "CIDEr", "DriveLM acc. (%)", "DriveLM match", "n"]
    body = []
    for label, scores, drivelm in rows:
        body.append(
            [
                label,
                _num(scores.bleu4, 3),
                _num(scores.rouge_l, 3),
                _num(math.nan if scores.meteor is None else scores.meteor, 3),
                _num(scores.cider, 3),
                "" if drivelm is None or drivelm.accuracy is None else _num(100 * drivelm.accuracy, 1),
                "" if drivelm is None or drivelm.match is None else _num(drivelm.match, 1),
                str(scores.count),
            ]
        )
    notes = [
        "BLEU-4, ROUGE-L, METEOR, CIDEr: pycocoevalcap after PTB tokenization, over the n answers scored.",
        "DriveLM acc.: exact string match on tag-0 questions; match: coordinate-pair F1 x 100 (greedy "
        "nearest by L1, hit below 16 px) on tag-3 questions, as challenge/evaluation.py computes them.",
        "DriveLM's GPT score (and so its final score, 0.4 of which is GPT) is not computed: it needs an "
        "online GPT model.",
    ]
    return (
        "\n".join(
            ["### Open-ended answers", "", markdown_table(headers, body), "", *(f"- {n}" for n in notes)]
        )
        + "\n"
    )

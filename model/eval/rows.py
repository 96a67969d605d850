"""The rows of ours in each of the paper's tables, built from a run's ``Sections``.

A row carries its values keyed like the paper's columns, the paper row it mirrors, the per-item values
the claims' intervals pair up, and why it is not run or not judged (``tables.Row``). ``report`` prints
these rows and ``claims`` checks the paper's claims on them, so both read the very same rows.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence
from dataclasses import dataclass

from model.eval.ego3d_eval import MCQ_CATEGORIES, NUMERIC_CATEGORY
from model.eval.metrics import ExistenceReport
from model.eval.qa_eval import Baseline
from model.eval.sections import QaResult, Sections
from model.eval.tables import (
    PAPER_VQA_SUBSETS,
    Row,
    ego3d_values,
    existence_values,
    language_values,
    planning_values,
    subset_cells,
)


def _label(base: str, reason: str | None) -> str:
    return base if reason is None else f"{base} — {reason}"


def _missing(qa: QaResult, name: str) -> str:
    return qa.missing.get(name, "not run")


def percent_per_item(
    correct: Sequence[bool] | None, *metrics: str, units: Sequence[str] | None = None
) -> dict[str, dict[Hashable, float]]:
    """Row.per_item for accuracy metrics in %: 100 per right item, 0 per wrong, keyed by (unit, index),
    where ``units[i]`` is item i's key frame: the claims' intervals resample key frames, since the
    questions about one frame are not independent draws."""
    if correct is None:
        return {}
    if units is None or len(units) != len(correct):
        raise ValueError(f"need the key frame of each of the {len(correct)} items")
    values: dict[Hashable, float] = {
        (u, i): 100.0 * c for i, (u, c) in enumerate(zip(units, correct, strict=True))
    }
    return {m: values for m in metrics}


def short_llm(name: str) -> str:
    """ "SmolLM2-135M-Instruct-Q4_1" -> "SmolLM2-135M"."""
    return name.split("-Instruct")[0]


# ---------------------------------------------------------------------------------------------
# Existence (Tables 1 and 2)


BASELINE_ROWS: tuple[tuple[Baseline, str, str | None], ...] = (
    (Baseline.MAJORITY, "Majority class (train prior)", "Majority class"),
    (Baseline.PROBE, "Linear probe (region-masked, baseline BEV)", "Linear probe"),
    (Baseline.DETECTION, "Detection rule (baseline detection head)", "Detection (UniAD)"),
    (Baseline.OCCUPANCY, "Occupancy readout (baseline occupancy branch)", None),
)


def existence_frames(s: Sections) -> list[str]:
    """The key frame of each existence question, in question order: the unit the intervals resample."""
    return [q.sample_token for q in s.existence.questions]


def existence_rows(s: Sections, table: str) -> list[Row]:
    """Rows of Table 1 ("table1") or Table 2 ("table2"): the baselines, then the BEVLM models. Table 2
    of the paper has no baseline rows (ours are listed without a paper row) but has image tokens."""
    qa, reports = s.qa, s.existence.reports
    llm = short_llm(qa.llm_name)
    frames = existence_frames(s)
    rows = []
    for baseline, label, paper in BASELINE_ROWS:
        report = reports.get(baseline.value)
        values = existence_values(report) if report is not None else {}
        reason = None if report is not None else qa.missing.get(baseline.value, _missing(qa, "baselines"))
        per_item = percent_per_item(s.existence.correct.get(baseline.value), "avg", "acc", units=frames)
        rows.append(
            Row(_label(label, reason), values, paper if table == "table1" else None, per_item=per_item)
        )
    for name, label, paper in (
        ("baseline", f"{llm}, B (baseline encoder)", "InternVL3-1B, B_UniAD"),
        ("distilled", f"{llm}, B (distilled encoder)", None),
        ("image_tokens", f"{llm}, I (image tokens)", "InternVL3-1B, I_UniAD" if table == "table2" else None),
    ):
        report = reports.get(name)
        values = existence_values(report) if report is not None else {}
        label = _label(label, None if report is not None else _missing(qa, name))
        per_item = percent_per_item(s.existence.correct.get(name), "avg", "acc", units=frames)
        rows.append(Row(label, values, paper, unchecked=unparsed_majority(report), per_item=per_item))
    return rows


def mostly_unparsed(invalid: int, total: int, what: str) -> str | None:
    """Why a row cannot support a claim: when more than half of its answers are not in the asked
    form, its score measures the answer's form, not what the model knows about the scene, and a
    comparison against it would be won by default. None when the row can be judged."""
    return f"{invalid} of {total} {what}" if invalid * 2 > total else None


def unparsed_majority(report: ExistenceReport | None) -> str | None:
    """``mostly_unparsed`` for a BEVLM existence row."""
    if report is None:
        return None
    return mostly_unparsed(report.overall.invalid, report.overall.n, "answers were neither Yes nor No")


# ---------------------------------------------------------------------------------------------
# Ego3D (Table 3)


def ego3d_rows(s: Sections) -> list[Row]:
    qa = s.qa
    llm = short_llm(qa.llm_name)
    rows = []
    for name, label, paper in (
        ("baseline", f"{llm}, B (baseline encoder)", "B_UniAD"),
        ("distilled", f"{llm}, B (distilled encoder)", None),
        ("image_tokens", f"{llm}, I (image tokens)", "I_UniAD"),
    ):
        scores, facts = s.ego3d.scores.get(name), qa.facts.get(name)
        if scores is None or facts is None:
            reason = _missing(qa, name) if name not in qa.books else "not run: no Ego3D items selected"
            rows.append(Row(_label(label, reason), {}, paper))
            continue
        text = {"encoder": f"{facts.encoder_params / 1e6:.1f}M"}
        unchecked = mostly_unparsed(
            scores.mcq_invalid, len(scores.mcq_correct), "multiple-choice answers named no option"
        )
        mcq_frames = [str(i.sample_token) for i in s.ego3d.items if i.category in MCQ_CATEGORIES]
        per_item = percent_per_item(scores.mcq_correct, "avg", units=mcq_frames)
        distance_frames = [str(i.sample_token) for i in s.ego3d.items if i.category == NUMERIC_CATEGORY]
        per_item["l1"] = {
            (u, i): e for i, (u, e) in enumerate(zip(distance_frames, scores.distance_errors, strict=True))
        }
        rows.append(Row(label, ego3d_values(scores, facts.tokens), paper, text, unchecked, per_item))
    return rows


# ---------------------------------------------------------------------------------------------
# Planning (Table 4, the VQA-subset ablation)


PLAN_LABELS: dict[str, tuple[str, str | None]] = {
    "baseline": ("Baseline BEV", "UniAD, Baseline BEV"),
    "rand_aux_plan": ("Rand. aux. head", "UniAD, Rand. aux. head"),
    "distilled": ("Distilled BEV (SmolLM2-135M)", "UniAD, Distilled BEV 1B"),
}
VQA_LABELS: dict[str, tuple[str, str, frozenset[str]]] = {
    name: (label, paper, PAPER_VQA_SUBSETS[paper])
    for name, label, paper in (
        ("baseline", "Baseline BEV", "Baseline BEV"),
        (
            "vqa_perception_prediction_plan",
            "Distilled, perception + prediction",
            "Distilled 1B, perception + prediction",
        ),
        ("vqa_behavior_planning_plan", "Distilled, behavior + planning", "Distilled 1B, behavior + planning"),
        ("distilled", "Distilled, all", "Distilled 1B, all"),
    )
}


@dataclass(frozen=True)
class PlanRow:
    values: dict[str, float]
    reason: str | None
    per_item: dict[str, dict[Hashable, float]]


def _plan_row(s: Sections, name: str) -> PlanRow:
    l2 = s.open_loop.l2.get(name)
    ncap = s.closed_loop.summaries.get(name)
    reasons = [r for r in (s.open_loop.missing.get(name), s.closed_loop.missing.get(name)) if r]
    reason = None
    if l2 is None and ncap is None:
        reason = reasons[0] if len(set(reasons)) == 1 else "; ".join(reasons) or "not run"
    elif reasons:
        reason = "partly " + "; ".join(reasons)
    values = planning_values(l2, ncap)
    per_item: dict[str, dict[Hashable, float]] = {}
    if l2 is not None and name in s.open_loop.l2_per_plan:
        per_item["l2_avg"] = dict(s.open_loop.l2_per_plan[name])
    runs = s.closed_loop.runs.get(name)
    if ncap is not None and runs:
        # Keyed (variant, seed): the intervals resample whole variants, since one scenario's seeds share
        # its layout and are not independent draws.
        scores: dict[Hashable, float] = {(r.scenario, r.seed): r.score for r in runs}
        # The score is a mean over types of means over variants; it equals the plain mean over runs
        # only when every variant has one run per seed, which the pairing needs anyway.
        if len(scores) == len(runs) and math.isclose(
            sum(scores.values()) / len(scores), ncap.score.mean, abs_tol=1e-9
        ):
            per_item["score"] = scores
    return PlanRow(values, reason, per_item)


def table4_rows(s: Sections) -> list[Row]:
    rows = []
    for name, (label, paper) in PLAN_LABELS.items():
        plan = _plan_row(s, name)
        rows.append(Row(_label(label, plan.reason), plan.values, paper, per_item=plan.per_item))
    return rows


def vqa_rows(s: Sections) -> list[Row]:
    rows = []
    for name, (label, paper, subsets) in VQA_LABELS.items():
        plan = _plan_row(s, name)
        rows.append(
            Row(_label(label, plan.reason), plan.values, paper, subset_cells(subsets), per_item=plan.per_item)
        )
    return rows


# ---------------------------------------------------------------------------------------------
# Downsampling ablation


DOWNSAMPLING: tuple[tuple[str, str, str], ...] = (
    ("downsample_conv", "Convolution", "InternVL3-1B, Convolution"),
    ("downsample_depthwise_conv", "Depthw. Conv", "InternVL3-1B, Depthw. Conv"),
    ("downsample_concat", "Concat", "InternVL3-1B, Concat"),
    ("downsample_avg_pool", "Avg. Pool", "InternVL3-1B, Avg. Pool"),
    ("baseline", "Max. Pool (= baseline)", "InternVL3-1B, Max. Pool"),
)


def downsampling_rows(s: Sections) -> list[Row]:
    llm = short_llm(s.qa.llm_name)
    rows = []
    for name, method, paper in DOWNSAMPLING:
        report, lang = s.existence.reports.get(name), s.language.scores.get(name)
        values: dict[str, float] = {}
        if report is not None:
            values.update(existence_values(report))
        if lang is not None:
            values.update(language_values(lang))
        reason = None if report is not None else _missing(s.qa, name)
        per_item = percent_per_item(s.existence.correct.get(name), "avg", units=existence_frames(s))
        rows.append(
            Row(
                _label(f"{llm}, {method}", reason),
                values,
                paper,
                unchecked=unparsed_majority(report),
                per_item=per_item,
            )
        )
    return rows

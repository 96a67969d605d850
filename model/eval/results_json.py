"""results.json: a run's raw numbers, settings and claims as JSON.

Every number is finite or null, and every null comes with a reason beside it (``numbers``), so a
reader never has to guess whether a value was not run, undefined on this data, or zero.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from model.data.drivelm import iter_qa
from model.drive.planning import HORIZONS_S, ClosedLoopRun, L2Report, MeanStd, NcapOverSeeds
from model.eval.claims import all_claims, verdict
from model.eval.ego3d_eval import Ego3DScores
from model.eval.language import DriveLMScores, LanguageScores
from model.eval.metrics import BinaryScores, ExistenceReport
from model.eval.options import EvalOptions
from model.eval.pointing import POINTING_TOLERANCE_M, PointingScores
from model.eval.rows import existence_frames
from model.eval.sections import ModelFacts, Sections
from model.eval.tables import CheckedClaim, paired_difference_ci
from model.lm.checkpoint import to_jsonable

# ---------------------------------------------------------------------------------------------
# Finite numbers, or null with a reason beside it


NO_ITEMS = "undefined: no items to average on this run's data"


def numbers(values: Mapping[str, float | int | None], reasons: Mapping[str, str] | None = None) -> dict:
    """{key: finite number or None}, plus "null_reasons" {key: why} for every None."""
    out: dict[str, Any] = {}
    why: dict[str, str] = {}
    for key, value in values.items():
        if value is not None and math.isfinite(float(value)):
            out[key] = value
        else:
            out[key] = None
            why[key] = (reasons or {}).get(key, NO_ITEMS)
    if why:
        out["null_reasons"] = why
    return out


# ---------------------------------------------------------------------------------------------
# One section's scores


def binary_json(scores: BinaryScores) -> dict:
    return numbers(
        {
            "n": scores.n,
            "tp": scores.tp,
            "fp": scores.fp,
            "tn": scores.tn,
            "fn": scores.fn,
            "invalid_yes": scores.invalid_yes,
            "invalid_no": scores.invalid_no,
            "accuracy": scores.accuracy,
            "precision": scores.precision,
            "recall": scores.recall,
            "f1": scores.f1,
        }
    )


def existence_json(report: ExistenceReport) -> dict:
    return {
        "overall": binary_json(report.overall),
        "per_class": {c: binary_json(s) for c, s in report.per_class.items()},
        **numbers({"average": report.average, "macro_accuracy": report.macro_accuracy}),
    }


def language_json(scores: LanguageScores, meteor_reason: str) -> dict:
    return {"count": scores.count, **numbers(scores.as_dict(), {"METEOR": meteor_reason})}


def drivelm_json(scores: DriveLMScores) -> dict:
    skipped = scores.counts.get("skipped_by_graph", 0)
    graph = (
        f" ({skipped} QA skipped by the official graph rule: a frame's later QA counts only when every "
        "coordinate in its question was matched in the frame's first answer)"
    )
    return {
        **numbers(
            {"accuracy": scores.accuracy, "match": scores.match, "gpt": scores.gpt},
            {
                "accuracy": "no tag-0 QA scored" + graph,
                "match": "no tag-3 QA scored" + graph,
                "gpt": "DriveLM's GPT score needs an online GPT model; not computed (nor the final score)",
            },
        ),
        "language": None
        if scores.language is None
        else language_json(scores.language, "DriveLM's official language score has no METEOR"),
        "counts": scores.counts,
        **(
            {"null_reasons": {"language": "no tag-2 QA in the test subset"}}
            if scores.language is None
            else {}
        ),
    }


def ego3d_json(scores: Ego3DScores, facts: ModelFacts) -> dict:
    return {
        "accuracy": numbers(scores.accuracy),
        "counts": scores.counts,
        **numbers(
            {
                "mcq_average": scores.mcq_average,
                "mcq_macro": scores.mcq_macro,
                "distance_l1": scores.distance_l1,
                "mcq_invalid": scores.mcq_invalid,
                "distance_invalid": scores.distance_invalid,
                "tokens": facts.tokens,
                "encoder_params": facts.encoder_params,
            },
            {"distance_l1": "no numeric item selected"},
        ),
    }


def l2_json(report: L2Report) -> dict:
    return {
        "at": numbers(
            {str(t): v for t, v in report.at.items()},
            dict.fromkeys(map(str, HORIZONS_S), "no plan reaches this horizon"),
        ),
        "average": numbers(
            {str(t): v for t, v in report.average.items()},
            dict.fromkeys(map(str, HORIZONS_S), "no plan reaches this horizon"),
        ),
        **numbers({"at_mean": report.at_mean, "average_mean": report.average_mean, "count": report.count}),
    }


def mean_std_json(value: MeanStd) -> dict:
    return numbers({"mean": value.mean, "std": value.std, "n": value.n}, {"std": "fewer than two seeds"})


def ncap_json(summary: NcapOverSeeds, runs: Sequence[ClosedLoopRun]) -> dict:
    return {
        "score": mean_std_json(summary.score),
        "collision_rate": mean_std_json(summary.collision_rate),
        **numbers({"mean_impact_speed": summary.mean_impact_speed}, {"mean_impact_speed": "no collisions"}),
        "per_seed": {
            str(seed): {
                "score": s.score,
                "collision_rate": s.collision_rate,
                "per_type": {t: {"score": v[0], "collision_rate": v[1]} for t, v in s.per_type.items()},
                "collisions": len(s.impact_speeds),
            }
            for seed, s in summary.per_seed.items()
        },
        "runs": len(runs),
    }


def claim_json(claim: CheckedClaim) -> dict:
    out = {
        "text": claim.claim.text,
        "table": claim.claim.table,
        "metric": claim.claim.metric,
        "paper_rows": [claim.claim.a, claim.claim.b],
        "paper": list(claim.paper),
        "ours": None if claim.ours is None else [x if math.isfinite(x) else None for x in claim.ours],
        "our_row": claim.row,
        "verdict": verdict(claim),
    }
    reasons = {}
    if claim.ours is None:
        reasons["ours"] = "this run has no numbers for both rows (not run)"
    elif not all(math.isfinite(x) for x in claim.ours):
        reasons["ours"] = "a value is undefined on this run's data"
    if claim.row is None:
        reasons["our_row"] = "no row of this run mirrors the paper row"
    if claim.unchecked is not None:
        out["not_checked_because"] = claim.unchecked
    out["difference_ci95"] = None if claim.difference_ci is None else list(claim.difference_ci)
    out["within_noise"] = None if claim.settled is None else not claim.settled
    if claim.difference_ci is None:
        reasons["difference_ci95"] = "no paired per-item values for both rows"
    if claim.settled is None:
        reasons["within_noise"] = "no verdict or no interval"
    if reasons:
        out["null_reasons"] = reasons
    return out


# ---------------------------------------------------------------------------------------------
# The whole document


def settings_json(options: EvalOptions) -> dict:
    settings = to_jsonable(options)
    uncapped = [k for k, v in settings["caps"].items() if v is None]
    if uncapped:
        settings["caps"]["null_reasons"] = dict.fromkeys(uncapped, "no cap: every item of the split")
    return settings


NO_YES_TARGETS = "no question with a Yes answer and a matching object"
EMPTY_MAPS = "empty maps"
NO_OPPOSITE_PAIRS = "no key frame asks one class about opposite sectors"
NO_CORRECT_ANSWERS = "no correctly answered existence question"


def pointing_json(scores: PointingScores) -> dict:
    return numbers(
        {
            "hit_rate": scores.hit_rate,
            "random_hit_rate": scores.random_rate,
            "yes_questions": len(scores.hits),
            "median_sector_mass_ratio": scores.median_mass_ratio,
            "median_opposite_correlation": scores.median_opposite_correlation,
            "opposite_pairs": len(scores.opposite_correlations),
        },
        {
            "hit_rate": NO_YES_TARGETS,
            "random_hit_rate": NO_YES_TARGETS,
            "median_sector_mass_ratio": EMPTY_MAPS,
            "median_opposite_correlation": NO_OPPOSITE_PAIRS,
        },
    )


# Written by scripts/train_shipped.sh beside the distilled weights: the whole pipeline's wall time
# (data generation, every stage, the stage check and the learning curve), summed over its sittings.
PIPELINE_FILE = "pipeline.json"
NO_PIPELINE_RECORD = f"the shipped checkpoints carry no {PIPELINE_FILE}: their pipeline did not record it"


def pipeline_wall_s(checkpoints: Path) -> float | None:
    """The shipped pipeline's wall seconds from ``checkpoints/distilled/pipeline.json``, or None."""
    path = checkpoints / "distilled" / PIPELINE_FILE
    try:
        return float(json.loads(path.read_text(encoding="utf-8"))["wall_s"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def headline_json(s: Sections, train_wall_s: float | None = None) -> dict:
    """The figures a reader looks at first (the goals of a model that sees), each null explained."""
    reports, correct = s.existence.reports, s.existence.correct
    frames = existence_frames(s)
    # headline key -> the existence report's name (the baselines by their Baseline value)
    names = {
        "baseline": "baseline",
        "distilled": "distilled",
        "majority": "majority",
        "probe": "probe",
        "detection_rule": "detection",
        "occupancy_rule": "occupancy",
    }
    avg = {k: 100 * reports[v].overall.accuracy for k, v in names.items() if v in reports}
    recall = {n: reports[n].overall.recall for n in ("baseline", "distilled") if n in reports}
    cis: dict[str, dict[str, list[float]]] = {"majority": {}, "probe": {}, "occupancy": {}}
    if "distilled" in correct:
        for other in cis:
            if other in correct and len(frames) >= 2:
                mine = [100.0 * c for c in correct["distilled"]]
                theirs = [100.0 * c for c in correct[other]]
                cis[other]["distilled"] = list(paired_difference_ci(mine, theirs, units=frames))
    det, pointing = s.detection.scores, s.pointing.default_scores()
    hit = {n: x.hit_rate for n, x in pointing.items()}
    if "distilled" in pointing:
        hit["random"] = pointing["distilled"].random_rate  # the same questions for every model
    return {
        "existence_avg": avg,
        "existence_yes_recall": recall,
        "existence_ci_vs_majority": cis["majority"],
        "existence_ci_vs_probe": cis["probe"],
        "existence_ci_vs_occupancy_rule": cis["occupancy"],
        "detection_map": {n: x.mean_ap for n, x in det.items()},
        "detection_nds": {n: x.nd_score for n, x in det.items()},
        "pointing_hit": numbers(hit, {n: NO_YES_TARGETS for n in hit}),
        "pointing_method": s.pointing.default_method.value,
        "faithful_share": numbers(
            {
                n: by[s.pointing.default_method]
                for n, by in s.pointing.faithful_share.items()
                if s.pointing.default_method in by
            },
            {n: NO_CORRECT_ANSWERS for n in s.pointing.faithful_share},
        ),
        "sector_mass_ratio": numbers(
            {n: x.median_mass_ratio for n, x in pointing.items()}, {n: EMPTY_MAPS for n in pointing}
        ),
        "opposite_sector_correlation": numbers(
            {n: x.median_opposite_correlation for n, x in pointing.items()},
            {n: NO_OPPOSITE_PAIRS for n in pointing},
        ),
        "train_wall_s": train_wall_s,
        "null_reasons": {} if train_wall_s is not None else {"train_wall_s": NO_PIPELINE_RECORD},
        "notes": "existence in %, intervals of the paired difference in points, resampling key frames",
    }


def results_json(s: Sections, options: EvalOptions, meta: Mapping[str, Any]) -> dict:
    meteor_reason = "skipped (--quick or Caps.meteor=False)"
    qa = s.qa
    return {
        "meta": dict(meta),
        "settings": settings_json(options),
        "headline": headline_json(s, pipeline_wall_s(options.checkpoints)),
        "not_run": {
            "qa": qa.missing,
            "detection": s.detection.missing,
            "open_loop": s.open_loop.missing,
            "closed_loop": s.closed_loop.missing,
        },
        "models": {n: to_jsonable(f) for n, f in qa.facts.items()},
        "existence": {
            "questions": len(s.existence.questions),
            "filter": {
                "parsed": s.val_existence.parsed,
                "kept": s.val_existence.kept,
                "dropped_contradicted": s.val_existence.dropped_contradicted,
                "dropped_undetermined": s.val_existence.dropped_undetermined,
            },
            "baselines_fit": None
            if qa.fit is None
            else {
                "train_questions": qa.fit.train_questions,
                "train_samples": qa.fit.train_samples,
                "detection_threshold": qa.fit.detection_threshold,
                "probe": dataclasses.asdict(qa.fit.probe_config),
                "majority": qa.fit.majority.answers,
                "train_accuracy": {b.value: a for b, a in qa.fit.train_accuracy.items()},
            },
            "reports": {n: existence_json(r) for n, r in s.existence.reports.items()},
            **(
                {"null_reasons": {"baselines_fit": qa.missing.get("baselines", "not run")}}
                if qa.fit is None
                else {}
            ),
        },
        "language": {
            "questions": len(s.language.questions),
            "scores": {n: language_json(x, meteor_reason) for n, x in s.language.scores.items()},
        },
        "drivelm": {
            "test_qa": sum(1 for _ in iter_qa(s.drivelm.test)),
            "scores": {n: drivelm_json(x) for n, x in s.drivelm.scores.items()},
        },
        "ego3d": {
            "items": len(s.ego3d.items),
            "scores": {n: ego3d_json(x, qa.facts[n]) for n, x in s.ego3d.scores.items()},
            "answers": {
                n: [
                    {"category": i.category, "question": i.question, "answer": i.answer, "prediction": t}
                    for i, t in zip(s.ego3d.items, texts, strict=True)
                ]
                for n, texts in s.ego3d.texts.items()
            },
        },
        "pointing": {
            "tolerance_m": POINTING_TOLERANCE_M,
            "default_method": s.pointing.default_method.value,
            "map_grid": "the BEV grid (maps carried back from the token grid through the downsampler)",
            "models": {
                n: {m.value: pointing_json(x) for m, x in by_method.items()}
                for n, by_method in s.pointing.scores.items()
            },
            "faithful_share": {
                n: numbers({m.value: v for m, v in by.items()}, {m.value: NO_CORRECT_ANSWERS for m in by})
                for n, by in s.pointing.faithful_share.items()
            },
            "not_run": s.pointing.missing,
        },
        "detection": {
            "split": s.detection.split_name,
            "config": "detection_cvpr_2019",
            "ground_truth_as_prediction": None
            if s.detection.ground_truth is None
            else s.detection.ground_truth.to_json(),
            "models": {n: x.to_json() for n, x in s.detection.scores.items()},
            "not_run": s.detection.missing,
            **(
                {
                    "null_reasons": {
                        "ground_truth_as_prediction": s.detection.missing.get("ground_truth", "not run")
                    }
                }
                if s.detection.ground_truth is None
                else {}
            ),
        },
        "open_loop": {
            n: {
                "l2": l2_json(r),
                "collision_at": numbers({str(t): v for t, v in s.open_loop.collision_at[n].items()}),
                "collision_average": numbers(
                    {str(t): v for t, v in s.open_loop.collision_average[n].items()}
                ),
                "samples": s.open_loop.samples[n],
            }
            for n, r in s.open_loop.l2.items()
        },
        "closed_loop": {
            "config": s.closed_loop.config,
            "models": {n: ncap_json(x, s.closed_loop.runs[n]) for n, x in s.closed_loop.summaries.items()},
        },
        "claims": [claim_json(c) for c in all_claims(s)],
        "timings_s": dict(meta.get("timings_s", {})),
    }

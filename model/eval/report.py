"""What a person reads in a results folder: tables.md, README.md and plots/*.png, from a run's
``Sections``.

``build_tables`` renders every table of ``rows`` in the paper's layout (``tables``) with the notes that
say how this run got its numbers; ``readme`` lists the claims and their verdicts (``claims``) and the
run's settings; ``write_plots`` draws the per-class, per-horizon and per-scenario-type plots
(``plots``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from model.data.drivelm import iter_qa
from model.data.sample import DETECTION_CLASSES
from model.drive.planning import HORIZONS_S, SCENARIO_TYPES, MeanStd
from model.eval import plots
from model.eval.claims import all_claims, noise_summary, verdict
from model.eval.options import HEADLINE_MODELS, QA_MODELS, Caps, EvalOptions
from model.eval.pointing import POINTING_TOLERANCE_M
from model.eval.rows import (
    DOWNSAMPLING,
    downsampling_rows,
    ego3d_rows,
    existence_rows,
    short_llm,
    table4_rows,
    vqa_rows,
)
from model.eval.sections import Sections
from model.eval.tables import (
    BOOTSTRAP_RESAMPLES,
    CLASS_HEADERS,
    PAPER_TABLE1,
    PAPER_TABLE4,
    TABLE1_CLASSES,
    downsampling_table,
    format_ci,
    language_table,
    markdown_table,
    table1,
    table2,
    table3,
    table4,
    vqa_ablation_table,
)

# ---------------------------------------------------------------------------------------------
# tables.md


def _existence_notes(s: Sections, caps: Caps) -> list[str]:
    qa, ex = s.qa, s.existence
    kept = s.val_existence
    notes = [
        f"{len(ex.questions)} existence questions on {s.frames} val key frames ("
        + (
            "all of them: the split's own yes/no mix"
            if caps.max_existence is None
            else f"cap {caps.max_existence}, seeded, stratified by class and answer"
        )
        + f") out of {kept.kept} kept by the "
        f"paper's ±51.2 m filter ({kept.parsed} parsed, {kept.dropped_contradicted} contradicted and "
        f"{kept.dropped_undetermined} undetermined dropped).",
        f"BEVLM rows: the greedy answer (at most {caps.yes_no_tokens} new tokens, from the BEV prefix "
        "cache) parsed by its first word (model.data.answers.parse_yes_no), as the paper does; an "
        "unparsed answer counts wrong (unparsed: "
        + ", ".join(f"{n} {r.overall.invalid}" for n, r in ex.reports.items() if n in qa.books)
        + "). Scoring 'Yes.'/'No.' with score_answer would rerun the whole prompt per question, so "
        "generation is the cheaper way here.",
    ]
    if qa.fit is not None:
        fit = qa.fit
        notes.append(
            f"Baselines fitted on the train split only ({fit.train_questions} questions on "
            f"{fit.train_samples} key frames, cap {caps.max_fit_samples}): majority answer per class; "
            f"probe {dataclasses.asdict(fit.probe_config)}; detection score threshold "
            f"{fit.detection_threshold:.2f} chosen on train. Nothing is tuned on val."
        )
    return notes


def build_tables(s: Sections, options: EvalOptions) -> dict[str, str]:
    """Table name -> markdown (title, rows, the paper's rows, the claims, our notes)."""
    caps = options.caps

    def with_notes(markdown: str, notes: Sequence[str]) -> str:
        return markdown + "".join(f"- {n}\n" for n in notes)

    ex_notes = _existence_notes(s, caps)
    lang = s.language
    lang_note = (
        f"COCO metrics over {len(lang.questions)} open-ended val QA (cap {caps.max_open_ended}, seeded, "
        f"stratified by category; neither existence questions nor bare yes/no answers), greedy answers of "
        f"at most {caps.open_tokens} new tokens."
        + ("" if lang.meteor else " METEOR skipped (--quick): its JVM costs ~15 s per model.")
    )
    drivelm_records = sum(1 for _ in iter_qa(s.drivelm.test))
    drivelm_frames = sum(len(scene.key_frames) for scene in s.drivelm.test.scenes.values())
    drivelm_note = (
        f"DriveLM acc./match: DriveLM's challenge test file (challenge/extract_data.py rules) built on "
        f"{drivelm_frames} val key frames (cap {caps.max_drivelm_frames}, seeded), {drivelm_records} QA; "
        "QA that only the GPT score reads (tag [1]) are left out. Its predictions are "
        "drivelm_predictions_<model>.json (ids of drivelm_test.json). As the official script does, a "
        "frame's later QA counts only when every coordinate in its question was matched in the frame's "
        "first answer; QA skipped that way: "
        + (", ".join(f"{n} {x.counts['skipped_by_graph']}" for n, x in s.drivelm.scores.items()) or "none")
        + "."
    )
    ego_items = len(s.ego3d.items)
    tables = {
        "table1": with_notes(table1(existence_rows(s, "table1")), ex_notes),
        "table2": with_notes(table2(existence_rows(s, "table2")), ex_notes[:1]),
        "language": with_notes(
            language_table(
                [
                    (_model_label(s, name), lang.scores[name], s.drivelm.scores.get(name))
                    for name in QA_MODELS
                    if name in lang.scores
                ]
            ),
            [lang_note, drivelm_note],
        ),
        "table3": with_notes(
            table3(ego3d_rows(s)),
            [
                f"{ego_items} Ego3D object-centric items on the val key frames (cap {caps.max_ego3d}, "
                f"seeded, stratified by category), greedy answers of at most {caps.ego3d_tokens} new tokens "
                "to the question and its options. No model here was trained on Ego3D questions (align "
                "trains on DriveLM perception QA); the paper's rows are zero-shot except 'w/ ft.'.",
                "Enc. Size: parameters of the model's encoder module; #Token: visual tokens the LLM reads.",
            ],
        ),
        "table4": with_notes(table4(table4_rows(s)), _planning_notes(s, options)),
        "downsampling": with_notes(
            downsampling_table(downsampling_rows(s)),
            [
                "Max. Pool row: checkpoints/baseline; " + s.projector_note + ".",
                _encoder_sharing_note(s),
                "Existence columns: the same questions as Table 1; language columns: the same QA as the "
                "open-ended table.",
            ],
        ),
        "vqa_ablation": with_notes(vqa_ablation_table(vqa_rows(s)), _planning_notes(s, options)),
        "detection": detection_table(s),
        "pointing": pointing_table(s),
    }
    return tables


def pointing_table(s: Sections) -> str:
    """Where the answers looked: per model and map method, the pointing game, the sector mass ratio
    and opposite-sector maps."""
    headers = ["model", "map", "pointing hit", "random cell of the sector", "Yes questions"]
    headers += ["sector mass ratio", "opposite-sector correlation", "faithful (correct answers)"]
    cells = []
    for name in HEADLINE_MODELS:
        by_method = s.pointing.scores.get(name)
        if by_method is None:
            cells.append([name, "", s.pointing.missing.get(name, "not run"), "", "", "", "", ""])
            continue
        for method, x in by_method.items():
            label = method.value + (" (default)" if method is s.pointing.default_method else "")
            cells.append(
                [
                    name,
                    label,
                    _pct(x.hit_rate),
                    _pct(x.random_rate),
                    str(len(x.hits)),
                    _fixed(x.median_mass_ratio),
                    f"{_fixed(x.median_opposite_correlation)} ({len(x.opposite_correlations)} pairs)",
                    _pct(s.pointing.faithful_share.get(name, {}).get(method, math.nan)),
                ]
            )
    notes = [
        "Each existence answer's four maps (mean attention over all layers and heads with sinks masked, "
        "rollout, relevancy, token activation map) are carried back from the LLM's token grid to the "
        "BEV grid through the downsampler (max pool: to the cells whose features each token took). "
        f"Pointing game: on the Yes questions, a hit when the most-attended cell's centre lies within "
        f"{POINTING_TOLERANCE_M:g} m of an object the question is about (its class, status and "
        "sector); the random column is a uniform cell of the asked sector. The default map (the "
        "viewer's) is the method with the distilled model's highest hit rate.",
        "Sector mass ratio: the median over the existence questions of the map's share in the asked "
        "sector over the sector's share of the grid (1: no preference). Opposite-sector correlation: the "
        "median Pearson correlation of one class's maps asked about opposite sectors of one key frame "
        "(near 1: the map is a position prior, not the question's). Faithful: the share of the "
        "correctly answered existence questions whose token-grid map has a knock-out faithfulness "
        "score above 0 (its top 10 % of tokens, replaced by their mean, cost log p(answer) more than "
        "random tokens do); scored for the default map only (six forwards a question), so the other "
        "methods show —.",
    ]
    return (
        "### Where the answers looked (pointing game)\n\n"
        + markdown_table(headers, cells)
        + "\n\n"
        + "".join(f"- {n}\n" for n in notes)
    )


def _pct(value: float) -> str:
    return "—" if not math.isfinite(value) else f"{100 * value:.1f} %"


def _fixed(value: float) -> str:
    return "—" if not math.isfinite(value) else f"{value:.2f}"


def detection_table(s: Sections) -> str:
    """mAP, NDS and per-class AP from nuscenes-devkit, the ground truth's own score first."""
    d = s.detection
    rows = [("ground truth as prediction", d.ground_truth)] + [(n, d.scores.get(n)) for n in HEADLINE_MODELS]
    headers = ["model", "mAP", "NDS", *(c.replace("_", " ") for c in DETECTION_CLASSES)]
    cells = []
    for name, scores in rows:
        if scores is None:
            reason = d.missing.get(name if name in HEADLINE_MODELS else "ground_truth", "not run")
            cells.append([name, reason, *[""] * (len(headers) - 2)])
            continue
        cells.append(
            [name, f"{scores.mean_ap:.3f}", f"{scores.nd_score:.3f}"]
            + [f"{scores.class_ap[c]:.3f}" for c in DETECTION_CLASSES]
        )
    gt = d.ground_truth
    absent = [c for c in DETECTION_CLASSES if gt is not None and gt.class_ap[c] < 0.5]
    notes = [
        f"nuscenes-devkit DetectionEval (detection_cvpr_2019) on every val key frame (custom split "
        f"{d.split_name!r} in splits.json); predictions in detection_<model>.json (nuScenes' submission "
        "format). mAP and NDS average over all ten classes, as the devkit does.",
        "The ground-truth row scores the annotations as predictions: AP 1 on every class with a box "
        "inside its range proves the chain (frames, sizes, rotations, split); "
        + (
            f"AP 0 on {', '.join(absent)}: no such box within range in this val split, so the best any "
            f"model can reach here is mAP {gt.mean_ap:.2f}."
            if absent and gt is not None
            else "every class is present."
        ),
    ]
    return (
        "### Detection (nuScenes metrics)\n\n"
        + markdown_table(headers, cells)
        + "\n\n"
        + "".join(f"- {n}\n" for n in notes)
    )


def _model_label(s: Sections, name: str) -> str:
    llm = short_llm(s.qa.llm_name)
    labels = {
        "baseline": f"{llm}, B (baseline encoder)",
        "distilled": f"{llm}, B (distilled encoder)",
        "image_tokens": f"{llm}, I (image tokens)",
    }
    if name in labels:
        return labels[name]
    method = {n: m for n, m, _ in DOWNSAMPLING}[name]
    return f"{llm}, {method}"


def _encoder_sharing_note(s: Sections) -> str:
    base = s.qa.facts.get("baseline")
    if base is None:
        return "The baseline encoder was not loaded, so encoder sharing was not checked."
    same = [
        n
        for n, f in s.qa.facts.items()
        if n != "baseline" and f.encoder_fingerprint == base.encoder_fingerprint
    ]
    shown = ", ".join(same) if same else "none"
    return f"Models whose encoder is bit-identical to the baseline's (one BEV per sample for all): {shown}."


def _planning_notes(s: Sections, options: EvalOptions) -> list[str]:
    notes = []
    ol = s.open_loop
    if ol.samples:
        samples = ", ".join(f"{n} {k}" for n, k in ol.samples.items())
        notes.append(
            f"Open loop on the {options.split} split (cap {options.caps.max_open_loop_samples}; samples: "
            f"{samples})."
        )
        for name, at in ol.collision_at.items():
            notes.append(
                f"Open-loop collision rate of {name} at 1/2/3 s: "
                + " / ".join(f"{at.get(t, math.nan):.3f}" for t in HORIZONS_S)
            )
    cl = s.closed_loop
    if cl.summaries:
        seeds = {n: summary.score.n for n, summary in cl.summaries.items()}
        notes.append(
            f"Closed loop: seeds per model {seeds}; config {json.dumps(cl.config, sort_keys=True)}. "
            "Mean impact speed (m/s) over all collisions: "
            + ", ".join(f"{n} {_fmt(x.mean_impact_speed)}" for n, x in cl.summaries.items())
        )
    return notes


def _fmt(value: float) -> str:
    return "–" if value is None or math.isnan(value) else f"{value:.2f}"


# ---------------------------------------------------------------------------------------------
# Plots


def write_plots(s: Sections, directory: Path) -> list[Path]:
    paths = []
    series: dict[str, dict[str, float]] = {}
    for row in existence_rows(s, "table1"):
        if row.values:
            series[row.label] = {c: row.values[c] for c in TABLE1_CLASSES if c in row.values}
    series["paper: InternVL3-1B, B_UniAD"] = dict(PAPER_TABLE1["InternVL3-1B, B_UniAD"])
    paths.append(
        plots.grouped_bars(
            directory / "existence_per_class.png",
            series,
            TABLE1_CLASSES,
            [CLASS_HEADERS[c] for c in TABLE1_CLASSES],
            "Existence accuracy per class",
            "accuracy (%)",
            ylim=(0, 100),
        )
    )
    l2: dict[str, dict[int, float]] = {
        f"{name} (ours)": dict(report.at) for name, report in s.open_loop.l2.items()
    }
    for paper in ("UniAD, Baseline BEV", "UniAD, Distilled BEV 1B"):
        l2[f"paper: {paper}"] = {t: PAPER_TABLE4[paper][f"l2_{t}s"] for t in HORIZONS_S}
    paths.append(
        plots.horizon_lines(directory / "l2_vs_horizon.png", l2, "Open-loop L2 (UniAD: at t)", "L2 (m)")
    )
    scores: dict[str, dict[str, float]] = {}
    spread: dict[str, dict[str, float]] = {}
    for name, summary in s.closed_loop.summaries.items():
        per_type = {
            t: [seed.per_type[t][0] for seed in summary.per_seed.values() if t in seed.per_type]
            for t in SCENARIO_TYPES
        }
        scores[name] = {t: MeanStd.of(v).mean for t, v in per_type.items()}
        spread[name] = {t: MeanStd.of(v).std for t, v in per_type.items()}
    paths.append(
        plots.grouped_bars(
            directory / "neuroncap_per_type.png",
            scores,
            SCENARIO_TYPES,
            list(SCENARIO_TYPES),
            "NeuroNCAP score per scenario type (mean ± std over seeds)",
            "score (0-5)",
            ylim=(0, 5),
            errors=spread,
        )
    )
    return paths


# ---------------------------------------------------------------------------------------------
# README


def readme(s: Sections, options: EvalOptions, meta: Mapping[str, Any], plot_names: Sequence[str]) -> str:
    claims = all_claims(s)
    counts = {
        v: sum(1 for c in claims if verdict(c) == v) for v in ("reproduced", "not reproduced", "not checked")
    }
    lines = [
        "# BEVLM paper claims on this project's data",
        "",
        f"Command: `{meta['command']}`  ",
        f"Finished {meta['finished']} after {meta['wall_s']:.0f} s on {meta['machine']}"
        + f", commit {meta['commit']}"
        + ".",
        "",
        "Absolute numbers are not comparable with the paper's (a 135 M LLM and small encoders trained for "
        "minutes on a generated world, against InternVL3 and UniAD on nuScenes): each claim is judged on "
        "its ordering or closeness, on the rows that mirror the paper's.",
        "",
        f"**{counts['reproduced']} reproduced, {counts['not reproduced']} not reproduced, "
        f"{counts['not checked']} not checked** (a row not run, a value undefined, or a model whose "
        "answers were mostly not in the asked form).",
        "",
        f"{noise_summary(claims)} The interval is a paired bootstrap over the items both rows were "
        f"scored on (questions, closed-loop runs or plans; {BOOTSTRAP_RESAMPLES} resamples, seeded): "
        "a verdict is *within noise* when the interval crosses the claim's boundary (0, or ± its "
        "tolerance).",
        "",
        "| Claim | Table | Paper | This run | Difference, 95 % CI | Verdict |",
        "|---|---|---|---|---|---|",
    ]
    for c in claims:
        ours = "not run" if c.ours is None else f"{_fmt(c.ours[0])} vs {_fmt(c.ours[1])}"
        why = "" if c.unchecked is None else f" ({c.unchecked})"
        noise = ", within noise" if c.settled is False else ""
        ci = "—" if c.difference_ci is None else format_ci(c.difference_ci)
        lines.append(
            f"| {c.claim.text} | {c.claim.table} | {_fmt(c.paper[0])} vs {_fmt(c.paper[1])} | {ours} | "
            f"{ci} | {verdict(c)}{noise}{why} |"
        )
    not_run = [
        f"- {section}, {name}: {reason}"
        for section, missing in (
            ("QA", s.qa.missing),
            ("open loop", s.open_loop.missing),
            ("closed loop", s.closed_loop.missing),
        )
        for name, reason in missing.items()
    ]
    if not_run:
        lines += ["", "## Not run", "", *not_run]
    lines += [
        "",
        "## Run settings",
        "",
        f"- split: `{options.data}` (QA on {s.frames} key frames); baselines fitted on "
        f"`{options.train_data}`",
        f"- checkpoints: `{options.checkpoints}`; ablations: `{options.ablations}`; LLM: {s.qa.llm_name}",
        f"- caps (seed {options.caps.seed}): "
        + ", ".join(f"{k}={v}" for k, v in dataclasses.asdict(options.caps).items() if k != "seed"),
        f"- closed loop: {json.dumps(s.closed_loop.config, sort_keys=True)}",
        "- seconds per section: " + ", ".join(f"{k} {v:.0f}" for k, v in meta.get("timings_s", {}).items()),
        "",
        "## Files",
        "",
        "- [tables.md](tables.md): every table in the paper's layout, with the paper's rows and the claims",
        "- [results.json](results.json): the raw numbers (null always comes with a reason)",
        "- DriveLM-format predictions: " + ", ".join(f"[{p}]({p})" for p in meta.get("prediction_files", [])),
        *(f"- [plots/{p}](plots/{p})" for p in plot_names),
    ]
    return "\n".join(lines) + "\n"

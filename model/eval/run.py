"""The evaluation run behind ``python -m model.eval``: the paper's tables on this project's data.

One plain function per table section, in this order:

1. ``run_qa``: one answering pass per QA model (``qa_eval.answer_queries``) over the questions every
   QA section asks; the existence baselines are fitted on the train split on the way.
2. ``existence_section`` (Tables 1-2, the downsampling table's class columns), ``language_section``
   (open-ended answers, the downsampling table's language columns), ``drivelm_section`` (DriveLM's own
   accuracy and match on its challenge test file), ``ego3d_section`` (Table 3), from those answers.
3. ``open_loop_section`` and ``closed_loop_section`` (Table 4, the VQA-subset table), through
   ``model.eval.open_loop`` and ``model.drive.closed_loop``.
4. ``report.build_tables``, ``results_json.results_json``, ``report.write_plots``, ``report.readme``
   (on the rows of ``rows`` and the claims of ``claims``); ``write_results`` puts them in a temporary
   folder and renames it to ``--out`` only when everything is written.

Each section returns a dataclass of ``sections``; the options, caps and model lists are in ``options``.
A checkpoint that is not there gives rows that say "not run: no checkpoint at X" (never numbers).
Every cap is in :class:`~model.eval.options.Caps`, recorded in results.json and stated under each
table; every random choice is seeded by ``Caps.seed``; nothing is fitted or tuned on the evaluation
split.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from model.assemble import LoadedBevLm, ModelLoadError, load_bevlm, saved_llm_name
from model.config import ModelConfig
from model.data.atomic import staging_dir, swap_dir
from model.data.drivelm import DriveLMFile, iter_qa, load_drivelm, save_drivelm
from model.data.ego3d import Ego3DItem, load_ego3d
from model.data.existence_query import matching_objects
from model.data.geometry import BevGrid, ViewSectors
from model.data.split import TrainSplit, spread
from model.data.world.generate import default_config, generate_split, read_split_config, split_exists
from model.data.world.questions import frame_objects, view_sectors
from model.drive.closed_loop import ClosedLoopConfig, evaluate_closed_loop
from model.drive.planning import summarize_over_seeds
from model.eval.baselines import ProbeConfig
from model.eval.detection import (
    SPLIT_NAME,
    DevkitError,
    detect_split,
    ground_truth_boxes,
    score_split,
    write_submission,
)
from model.eval.ego3d_eval import ego3d_scores
from model.eval.existence import (
    ExistenceQuestion,
    ExistenceSet,
    answered_correctly,
    collect_existence_questions,
)
from model.eval.language import (
    DriveLMPrediction,
    DriveLMScores,
    LanguageScores,
    drivelm_evaluate,
    drivelm_predictions,
    language_scores,
    save_drivelm_predictions,
)
from model.eval.metrics import ExistenceReport, existence_report
from model.eval.open_loop import evaluate_open_loop
from model.eval.options import FULL_QA_MODELS, HEADLINE_MODELS, PLAN_MODELS, QA_MODELS, Caps, EvalOptions
from model.eval.pointing import MappedQuestion, PointingScores, best_method, pointing_scores
from model.eval.qa_eval import (
    AnswerBook,
    AnswerMaps,
    Baseline,
    BaselineFit,
    BevStore,
    SampleFeatures,
    answer_maps,
    answer_queries,
    drivelm_queries,
    drivelm_test_subset,
    ego3d_queries,
    existence_queries,
    fit_baselines,
    map_faithfulness,
    open_queries,
    parsed_answers,
    predict_baselines,
    sample_features,
    select_ego3d,
    select_existence,
    select_open_ended,
)
from model.eval.report import build_tables, readme, write_plots
from model.eval.results_json import results_json
from model.eval.sections import (
    ClosedLoopSection,
    DetectionSection,
    DriveLMSection,
    Ego3DSection,
    ExistenceMaps,
    ExistenceSection,
    LanguageSection,
    ModelFacts,
    OpenLoopSection,
    PointingSection,
    QaResult,
    QaSelection,
    Sections,
)
from model.lm.attribution import MapMethod
from model.lm.checkpoint import CONFIG_FILE, WEIGHTS_FILE, CheckpointError, read_checkpoint_info, to_jsonable
from model.lm.llm import LoadedLlm, default_cache_dir, llm_spec_from_arg, load_llm


class EvalError(RuntimeError):
    """A run that cannot start or finish; the message says what to fix."""


# ---------------------------------------------------------------------------------------------
# Models


@dataclass(frozen=True)
class ModelEntry:
    name: str  # key in results.json and in file names
    directory: Path

    @property
    def missing(self) -> str | None:
        """None when the checkpoint can be used, else "not run: ...". Asked when the model's turn comes,
        so an evaluation started beside a training run picks up checkpoints that finish meanwhile."""
        return checkpoint_problem(self.directory)

    def usable(self, missing: dict[str, str]) -> bool:
        """True when the checkpoint can be used now; otherwise its reason goes into ``missing``. The
        state is read once: a checkpoint can finish between two looks."""
        problem = self.missing
        if problem is not None:
            missing[self.name] = problem
        return problem is None


def checkpoint_problem(directory: Path) -> str | None:
    """None for a finished checkpoint directory, else why its rows are not run."""
    if not (directory / CONFIG_FILE).is_file() or not (directory / WEIGHTS_FILE).is_file():
        return f"not run: no checkpoint at {directory}"
    if (directory / "train_state").is_dir():
        return f"not run: training at {directory} has not finished (train_state/ is still there)"
    return None


def model_entries(options: EvalOptions) -> dict[str, ModelEntry]:
    dirs = {"baseline": options.checkpoints / "baseline", "distilled": options.checkpoints / "distilled"}
    for name in (*QA_MODELS, *PLAN_MODELS):
        dirs.setdefault(name, options.ablations / name)
    return {name: ModelEntry(name, d) for name, d in dirs.items()}


# ---------------------------------------------------------------------------------------------
# Progress


class Progress:
    """Timestamped progress lines on stderr, and seconds per section for results.json."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.seconds: dict[str, float] = {}

    def log(self, message: str) -> None:
        print(f"[{time.perf_counter() - self.start:7.1f} s] {message}", file=sys.stderr, flush=True)

    def timed(self, section: str, seconds: float) -> None:
        self.seconds[section] = self.seconds.get(section, 0.0) + seconds
        self.log(f"{section}: {seconds:.1f} s")


# ---------------------------------------------------------------------------------------------
# Data


def ensure_split(root: Path, split: str, scenes: int | None, progress: Progress) -> None:
    """Generate a missing split with the command scripts/train_shipped.sh uses (seeded by default;
    ``scenes`` None: the split's default count)."""
    if split_exists(root, split):
        return
    count = "" if scenes is None else f" --scenes {scenes}"
    progress.log(f"{root} is missing: python -m model.data.world --out {root} --split {split}{count}")
    generate_split(root, default_config(split, scenes=scenes), progress=False)


QUICK_SCALE = 0.1  # camera scale of --quick's splits and closed-loop renders (1600x900 * 0.1)


def quick_data(cache: Path, progress: Progress) -> tuple[Path, Path]:
    """(val, train) tiny generated splits under ``cache`` (made once, then reused): one scene each,
    4 s (8 key frames: one with the 3 s future open loop needs) and 2 s, cameras at QUICK_SCALE."""
    out = []
    for split, seconds in (("val", 4.0), ("train", 2.0)):
        root = cache / split
        if not split_exists(root, split):
            progress.log(f"quick: generating a {seconds:g} s {split} scene in {root}")
            config = default_config(split, scenes=1, seconds=seconds, scale=QUICK_SCALE, workers=1)
            generate_split(root, config, overwrite=True, progress=False)
        out.append(root)
    return out[0], out[1]


@dataclass(frozen=True, eq=False)  # holds loaded data: compare by identity
class EvalData:
    val: TrainSplit
    train: TrainSplit
    drivelm: DriveLMFile
    ego3d: list[Ego3DItem]
    val_existence: ExistenceSet
    train_existence: ExistenceSet
    frames: tuple[str, ...]  # the val key frames the QA sections use

    @property
    def allowed(self) -> frozenset[str]:
        return frozenset(self.frames)


def load_data(options: EvalOptions) -> EvalData:
    val, train = TrainSplit(options.data), TrainSplit(options.train_data)
    if val.drivelm_path is None or train.drivelm_path is None:
        raise EvalError(f"{options.data} and {options.train_data} both need a DriveLM file (*drivelm*.json)")
    drivelm = load_drivelm(val.drivelm_path)
    ego3d_files = sorted(options.data.glob("ego3d*.json"))
    ego3d = load_ego3d(ego3d_files[0]) if ego3d_files else []
    val_samples = {item.token: val.sample(item.token) for item in val.items}
    train_samples = {item.token: train.sample(item.token) for item in train.items}
    train_existence = collect_existence_questions(load_drivelm(train.drivelm_path), train_samples, "train")
    frames = [item.token for item in val.items]
    if options.caps.max_val_frames is not None:
        frames = frames[: options.caps.max_val_frames]
    return EvalData(
        val=val,
        train=train,
        drivelm=drivelm,
        ego3d=ego3d,
        val_existence=collect_existence_questions(drivelm, val_samples, str(val.drivelm_path)),
        train_existence=train_existence,
        frames=tuple(frames),
    )


# ---------------------------------------------------------------------------------------------
# 1. The QA pass


def select_questions(data: EvalData, caps: Caps) -> QaSelection:
    allowed = data.allowed
    return QaSelection(
        existence=select_existence(data.val_existence.questions, allowed, caps.max_existence, caps.seed),
        open_ended=select_open_ended(data.drivelm, allowed, caps.max_open_ended, caps.seed),
        drivelm_test=drivelm_test_subset(
            data.drivelm, allowed, caps.max_drivelm_frames, caps.seed, caps.max_drivelm_qa_per_frame
        ),
        ego3d=select_ego3d(data.ego3d, allowed, caps.max_ego3d, caps.seed),
    )


def run_qa(
    options: EvalOptions,
    data: EvalData,
    entries: Mapping[str, ModelEntry],
    progress: Progress,
) -> QaResult:
    caps = options.caps
    selection = select_questions(data, caps)
    progress.log(
        f"qa: {len(selection.existence)} existence, {len(selection.open_ended)} open-ended, "
        f"{sum(1 for _ in iter_qa(selection.drivelm_test))} DriveLM test, {len(selection.ego3d)} Ego3D "
        f"questions on {len(data.frames)} val key frames"
    )
    missing: dict[str, str] = {}
    llm = _load_llm(entries, [n for n in QA_MODELS if entries[n].missing is None], progress)
    store = BevStore(data.val)
    books: dict[str, AnswerBook] = {}
    facts: dict[str, ModelFacts] = {}
    detections: dict[str, dict[str, list[dict]]] = {}
    found: dict[str, AnswerMaps] = {}
    kept: dict[str, LoadedBevLm] = {}
    baselines: dict[Baseline, list[bool]] = {}
    fit = None
    for name in QA_MODELS:
        if not entries[name].usable(missing):
            continue
        try:
            model = load_bevlm(name, entries[name].directory, llm)
        except ModelLoadError as e:
            missing[name] = f"not run: the checkpoint does not load ({e})"
            progress.log(f"qa: {name}: {missing[name]}")
            continue
        if name == "baseline":
            start = time.perf_counter()
            try:
                fit, baselines = _baselines(options, data, selection, model, entries[name].directory, store)
                if fit.occupancy is None:
                    missing[Baseline.OCCUPANCY.value] = "not run: the detection head has no occupancy branch"
            except Exception as e:  # one failing section must not lose an hour of others: say so, go on
                missing["baselines"] = _failed(e, progress)
            progress.timed("baselines (fit on train, predict val)", time.perf_counter() - start)
        start = time.perf_counter()
        try:
            books[name] = answer_queries(model, store, selection.queries(caps, full=name in FULL_QA_MODELS))
        except Exception as e:
            missing[name] = _failed(e, progress)
            continue
        book = books[name]
        detail = ", ".join(f"{s.value} {t:.1f} s" for s, t in book.answer_s.items())
        progress.timed(f"qa {name}", time.perf_counter() - start)
        progress.log(
            f"qa {name}: {book.samples} samples, encode {book.encode_s:.1f} s, "
            f"prefill {book.prefill_s:.1f} s, answers: {detail}"
        )
        # Image tokens come from the backbone alone (the paper's I_UniAD "40M" vs B_UniAD "44M").
        encoder = model.model.encoder if model.has_bev_tokens else model.model.encoder.backbone
        facts[name] = ModelFacts(
            tokens=model.model.num_bev_tokens,
            encoder_params=sum(p.numel() for p in encoder.parameters()),
            encoder_fingerprint=store.fingerprint(model),
            llm=llm.name,
        )
        if name in HEADLINE_MODELS and model.has_bev_tokens:
            start = time.perf_counter()
            found[name] = answer_maps(
                model, store, existence_queries(selection.existence, caps.yes_no_tokens)
            )
            kept[name] = model  # its knock-outs wait for the default method, which all the maps decide
            progress.timed(f"existence maps {name}", time.perf_counter() - start)
        if name in HEADLINE_MODELS and model.detection is not None and model.has_bev_tokens:
            start = time.perf_counter()
            detections[name] = detect_split(
                model.detection, lambda item, m=model: store.bev(m, item.token), data.val
            )
            progress.timed(f"detections {name}", time.perf_counter() - start)
        del model
    if "baseline" in missing:
        missing.setdefault("baselines", missing["baseline"])
    maps = existence_maps(selection.existence, caps, data, store, found, kept, books, progress)
    return QaResult(selection, books, facts, baselines, fit, missing, llm.name, detections, maps)


def existence_maps(
    questions: Sequence[ExistenceQuestion],
    caps: Caps,
    data: EvalData,
    store: BevStore,
    found: Mapping[str, AnswerMaps],
    models: Mapping[str, LoadedBevLm],
    books: Mapping[str, AnswerBook],
    progress: Progress,
) -> dict[str, ExistenceMaps]:
    """The headline models' maps of the existence answers, in question order, with the knock-out
    faithfulness of the default method's maps of each model's correct answers.

    Only those: the headline and the viewer read the default method, and the faithful share counts
    correct answers. The knock-out is six teacher-forced forwards a question, so scoring all four
    methods on every question was about an hour a model on this 2-core machine."""
    queries = existence_queries(questions, caps.yes_no_tokens)
    listed = {n: {m: [by[q] for q in queries] for m, by in f.maps.items()} for n, f in found.items()}
    pointing = {
        n: pointing_by_method(questions, models[n].bev_grid, by, data.val) for n, by in listed.items()
    }
    default = best_method(pointing)
    out: dict[str, ExistenceMaps] = {}
    for name, f in found.items():
        start = time.perf_counter()
        right = answered_correctly(parsed_answers(books[name].answers(queries)), questions)
        correct = [q for q, ok in zip(queries, right, strict=True) if ok]
        scored = map_faithfulness(models[name], store, f, default, correct)
        out[name] = ExistenceMaps(
            models[name].bev_grid,
            listed[name],
            {default: [scored.get(q, math.nan) for q in queries]},
            pointing[name],
        )
        progress.timed(
            f"faithfulness {name} ({default.value} maps of {len(scored)} correct answers)",
            time.perf_counter() - start,
        )
    return out


def pointing_by_method(
    questions: Sequence[ExistenceQuestion],
    grid: BevGrid,
    maps: Mapping[MapMethod, Sequence[np.ndarray]],
    split: TrainSplit,
) -> dict[MapMethod, PointingScores]:
    """Each method's pointing scores (``model.eval.pointing``) of one model's maps of ``questions``,
    against the annotations each question's truth comes from."""
    frames: dict[str, tuple[list, ViewSectors]] = {}
    for token in {q.sample_token for q in questions}:
        sample = split.sample(token)
        sectors = view_sectors(sample)
        frames[token] = (frame_objects(sample, sectors, {}), sectors)
    # Each question's sector cells and matching objects, once for all methods' maps.
    asked = []
    for q in questions:
        objects, sectors = frames[q.sample_token]
        targets = [o.xy for o in matching_objects(q.query, objects)]
        asked.append(
            (sectors.sector_mask(grid, q.query.view), np.array(targets, dtype=np.float64).reshape(-1, 2))
        )
    return {
        method: pointing_scores(
            [
                MappedQuestion(q.sample_token, q.query.cls, q.query.view, q.answer, heat, sector, targets)
                for q, heat, (sector, targets) in zip(questions, heats, asked, strict=True)
            ],
            grid,
        )
        for method, heats in maps.items()
    }


def pointing_section(qa: QaResult, existence: ExistenceSection, data: EvalData) -> PointingSection:
    """The pointing game and the map statistics of each headline model on the selected existence
    questions (``pointing_by_method``), and the share of its correct answers whose map is faithful
    (scored for the default method: ``existence_maps``)."""
    questions = qa.selection.existence
    scores: dict[str, dict[MapMethod, PointingScores]] = {}
    faithful: dict[str, dict[MapMethod, float]] = {}
    missing = {}
    for name in HEADLINE_MODELS:
        if name not in qa.existence_maps:
            missing[name] = qa.missing.get(name, "not run: no BEV-token maps")
            continue
        found = qa.existence_maps[name]
        correct = existence.correct.get(name, [False] * len(questions))
        scores[name] = found.pointing
        faithful[name] = {}
        for method, scored in found.faithfulness.items():
            kept = [f for f, ok in zip(scored, correct, strict=True) if ok and math.isfinite(f)]
            faithful[name][method] = sum(f > 0 for f in kept) / len(kept) if kept else math.nan
    return PointingSection(scores, missing, best_method(scores), faithful)


def detection_section(qa: QaResult, data: EvalData, progress: Progress) -> DetectionSection:
    """nuscenes-devkit's DetectionEval (detection_cvpr_2019) of each model's detections on all val key
    frames, and of the ground truth itself (the check of the chain: AP 1 on each class present)."""
    val = data.val
    scores, missing = {}, {}
    gt = {item.token: ground_truth_boxes(val.sample(item.token)) for item in val.items}
    with tempfile.TemporaryDirectory(prefix="bevlm-detection-") as scratch:
        for name, results in [("ground_truth", gt), *qa.detections.items()]:
            start = time.perf_counter()
            try:
                scores[name] = score_split(val, results, Path(scratch) / f"detection_{name}.json")
            except (DevkitError, OSError, ValueError) as e:
                missing[name] = f"not run: {e}"
                progress.log(f"detection {name}: {missing[name]}")
                continue
            progress.timed(f"detection eval {name}", time.perf_counter() - start)
            progress.log(f"detection {name}: mAP {scores[name].mean_ap:.3f}, NDS {scores[name].nd_score:.3f}")
    for name in HEADLINE_MODELS:
        if name not in qa.detections and name not in missing:
            missing[name] = qa.missing.get(name, "not run: no detection head in the checkpoint")
    return DetectionSection(
        split_name=SPLIT_NAME,
        scores={n: x for n, x in scores.items() if n != "ground_truth"},
        ground_truth=scores.get("ground_truth"),
        submissions=dict(qa.detections),
        missing=missing,
    )


def _failed(error: Exception, progress: Progress) -> str:
    """The "not run" reason of a model whose section raised; the traceback goes to stderr."""
    traceback.print_exception(error, file=sys.stderr)
    reason = f"not run: failed ({type(error).__name__}: {error})"
    progress.log(reason)
    return reason


def _load_llm(entries: Mapping[str, ModelEntry], usable: Sequence[str], progress: Progress) -> LoadedLlm:
    """The LLM named by the QA checkpoints (they must agree); the default one when none is usable."""
    names = {saved_llm_name(read_checkpoint_info(entries[name].directory)) for name in usable}
    if len(names) > 1:
        raise EvalError(f"the QA checkpoints name different LLMs {sorted(names)}; evaluate them separately")
    spec = names.pop() if names else ModelConfig().llm
    start = time.perf_counter()
    llm = load_llm(llm_spec_from_arg(spec))
    progress.timed(f"load LLM {llm.name}", time.perf_counter() - start)
    return llm


def _baselines(
    options: EvalOptions,
    data: EvalData,
    selection: QaSelection,
    model: LoadedBevLm,
    directory: Path,
    store: BevStore,
) -> tuple[BaselineFit, dict[Baseline, list[bool]]]:
    """Fit majority class, probe, detection threshold and occupancy readout on the train split with the
    baseline's encoder and detection head; predict the selected val questions."""
    caps = options.caps
    head = model.detection
    if head is None:
        raise EvalError(f"{directory}: the baseline checkpoint carries no detection head for the baselines")
    grid = model.bev_grid
    train_store = BevStore(data.train)
    tokens = sorted({q.sample_token for q in data.train_existence.questions})
    order = {item.token: i for i, item in enumerate(data.train.items)}
    fit_tokens = set(spread(sorted(tokens, key=order.__getitem__), caps.max_fit_samples))
    train_questions = [q for q in data.train_existence.questions if q.sample_token in fit_tokens]
    train_features = {
        t: sample_features(train_store.bev(model, t), data.train.sample(t), head, grid) for t in fit_tokens
    }
    fit = fit_baselines(train_questions, train_features, ProbeConfig(seed=caps.seed))
    val_features: dict[str, SampleFeatures] = {
        t: sample_features(store.bev(model, t), data.val.sample(t), head, grid)
        for t in {q.sample_token for q in selection.existence}
    }
    return fit, predict_baselines(fit, selection.existence, val_features)


# ---------------------------------------------------------------------------------------------
# 2. The QA sections


def existence_section(qa: QaResult, caps: Caps) -> ExistenceSection:
    questions = qa.selection.existence
    classes = [q.query.cls for q in questions]
    truth = [q.answer for q in questions]
    reports: dict[str, ExistenceReport] = {}
    texts: dict[str, list[str]] = {}
    correct: dict[str, list[bool]] = {}

    def score(name: str, predicted: Sequence[bool | None]) -> None:
        reports[name] = existence_report(classes, predicted, truth)
        correct[name] = answered_correctly(predicted, questions)

    for baseline, predicted in qa.baselines.items():
        score(baseline.value, predicted)
    queries = existence_queries(questions, caps.yes_no_tokens)
    for name, book in qa.books.items():
        texts[name] = book.answers(queries)
        score(name, parsed_answers(texts[name]))
    return ExistenceSection(questions, reports, texts, correct)


def language_section(qa: QaResult, caps: Caps, progress: Progress) -> LanguageSection:
    questions = qa.selection.open_ended
    queries = open_queries(questions, caps.open_tokens)
    scores: dict[str, LanguageScores] = {}
    texts: dict[str, list[str]] = {}
    if questions:
        for name, book in qa.books.items():
            texts[name] = book.answers(queries)
            start = time.perf_counter()
            scores[name] = language_scores(texts[name], [q.answer for q in questions], meteor=caps.meteor)
            progress.timed(f"language metrics {name}", time.perf_counter() - start)
    return LanguageSection(questions, scores, texts, caps.meteor)


def drivelm_section(qa: QaResult, caps: Caps, progress: Progress) -> DriveLMSection:
    test = qa.selection.drivelm_test
    records = list(iter_qa(test))
    scores: dict[str, DriveLMScores] = {}
    predictions: dict[str, list[DriveLMPrediction]] = {}
    for name, book in qa.books.items():
        if name not in FULL_QA_MODELS or not records:
            continue
        texts = book.answers(drivelm_queries(test, caps.open_tokens))
        answers = {r.eval_id: text for r, text in zip(records, texts, strict=True)}
        start = time.perf_counter()
        scores[name] = drivelm_evaluate(test, answers, "DriveLM test subset")
        predictions[name] = drivelm_predictions(records, answers)
        progress.timed(f"DriveLM metrics {name}", time.perf_counter() - start)
    return DriveLMSection(test, scores, predictions)


def ego3d_section(qa: QaResult, caps: Caps) -> Ego3DSection:
    items = qa.selection.ego3d
    queries = ego3d_queries(items, caps.ego3d_tokens)
    scores, texts = {}, {}
    for name, book in qa.books.items():
        if name in FULL_QA_MODELS and items:
            texts[name] = book.answers(queries)
            scores[name] = ego3d_scores(items, texts[name])
    return Ego3DSection(items, scores, texts)


# ---------------------------------------------------------------------------------------------
# 3. Planning


def open_loop_section(
    options: EvalOptions, entries: Mapping[str, ModelEntry], progress: Progress
) -> OpenLoopSection:
    out = OpenLoopSection({}, {}, {}, {}, {})
    for name in PLAN_MODELS:
        entry = entries[name]
        if not entry.usable(out.missing):
            continue
        start = time.perf_counter()
        try:
            result = evaluate_open_loop(entry.directory, options.data, options.caps.max_open_loop_samples)
        except Exception as e:
            out.missing[name] = _failed(e, progress)
            continue
        out.l2[name] = result.l2
        out.collision_at[name] = dict(result.collision_at)
        out.collision_average[name] = dict(result.collision_average)
        out.samples[name] = result.samples
        out.l2_per_plan[name] = result.l2_per_plan
        progress.timed(f"open loop {name} ({result.samples} samples)", time.perf_counter() - start)
    return out


def closed_loop_section(
    options: EvalOptions, entries: Mapping[str, ModelEntry], progress: Progress
) -> ClosedLoopSection:
    # --quick renders at its splits' camera scale: the smoke run's checkpoints read those images.
    config = (
        dataclasses.replace(ClosedLoopConfig.quick(), scale=QUICK_SCALE)
        if options.quick
        else ClosedLoopConfig()
    )
    caps = options.caps
    if caps.closed_loop_seeds is not None:
        config = dataclasses.replace(config, seeds=tuple(range(caps.closed_loop_seeds)))
    if caps.closed_loop_variants is not None:
        config = dataclasses.replace(config, variants_per_type=caps.closed_loop_variants)
    out = ClosedLoopSection({}, {}, to_jsonable(config), {})
    cap = caps.max_closed_loop_models
    for name in PLAN_MODELS:
        entry = entries[name]
        if not entry.usable(out.missing):
            continue
        if cap is not None and len(out.runs) >= cap:
            out.missing[name] = f"not run: the closed loop is capped at {cap} model(s) (Caps)"
            continue
        start = time.perf_counter()
        try:
            runs = evaluate_closed_loop(entry.directory, config, progress=False)
        except Exception as e:
            out.missing[name] = _failed(e, progress)
            continue
        out.runs[name] = runs
        out.summaries[name] = summarize_over_seeds(runs)
        progress.timed(f"closed loop {name} ({len(runs)} runs)", time.perf_counter() - start)
    return out


# ---------------------------------------------------------------------------------------------
# Provenance checks stated in the notes


def projector_provenance(baseline_dir: Path) -> str:
    """Whether checkpoints/baseline's projector is runs/align's (the downsampling table's Max. Pool
    row): compared weight by weight when the align run is on disk, else from the recorded provenance."""
    try:
        info = read_checkpoint_info(baseline_dir)
    except CheckpointError as e:
        return f"could not read {baseline_dir}: {e}"
    provenance = info.config.get("provenance", {}) if isinstance(info.config, dict) else {}
    init = provenance.get("init")
    if not init:
        return f"{baseline_dir} records no --init, so its projector's origin is unknown"
    init_dir = Path(init)
    if not (init_dir / WEIGHTS_FILE).is_file():
        return f"{baseline_dir} was trained by `plan --init {init}` (provenance only: {init} is not on disk)"
    ours, theirs = load_file(baseline_dir / WEIGHTS_FILE), load_file(init_dir / WEIGHTS_FILE)
    keys = [k for k in theirs if k.split(".")[0] in ("downsampler", "projector", "bev_markers")]
    same = bool(keys) and all(k in ours and torch.equal(ours[k], theirs[k]) for k in keys)
    verdict = "bit-identical to" if same else "DIFFERENT from"
    return (
        f"the projector, downsampler and <bev> markers of {baseline_dir} ({len(keys)} tensors) are "
        f"{verdict} {init}'s"
    )


# ---------------------------------------------------------------------------------------------
# Writing


def write_results(out: Path, write: Callable[[Path], None]) -> None:
    """Run ``write(tmp)`` into a fresh sibling folder, then swap it in for ``out``: a crash leaves
    the previous results (or nothing) rather than half a folder. An existing ``out`` must hold a
    previous run's results.json (or be empty), so no unrelated folder is replaced."""
    out = out.resolve()
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "results.json").is_file())):
        raise EvalError(
            f"{out} exists and is not a previous results folder (no results.json); refusing to replace it"
        )
    with staging_dir(out) as tmp:
        write(tmp)
        swap_dir(tmp, out)


def _answers_file(s: Sections, name: str) -> list[DriveLMPrediction]:
    """A model's existence and open-ended answers on the val file, in DriveLM's format (val ids)."""
    out = [
        DriveLMPrediction(q.eval_id, q.question, "Yes." if q.answer else "No.", t)
        for q, t in zip(s.existence.questions, s.existence.texts.get(name, []), strict=False)
    ]
    out += [
        DriveLMPrediction(q.eval_id, q.question, q.answer, t)
        for q, t in zip(s.language.questions, s.language.texts.get(name, []), strict=False)
    ]
    return out


def _commit() -> str | None:
    try:
        done = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10
        )
    except OSError:
        return None
    return done.stdout.strip() or None if done.returncode == 0 else None


def machine() -> str:
    return (
        f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads)"
    )


# ---------------------------------------------------------------------------------------------
# The whole run


def run_evaluation(options: EvalOptions, command: str) -> Path:
    progress = Progress()
    progress.log(f"evaluation{' (quick)' if options.quick else ''}: {options.data} -> {options.out}")
    entries = model_entries(options)
    start = time.perf_counter()
    data = load_data(options)
    progress.timed("load data", time.perf_counter() - start)
    # Planning first, the long closed loop before the short open loop, and the QA models in QA_MODELS
    # order: the last models of each (a VQA-subset planner, the downsampling ablations) are the last
    # trainings of scripts/train_ablations.sh to finish, and each model is looked at when its turn comes.
    closed_loop = closed_loop_section(options, entries, progress)
    open_loop = open_loop_section(options, entries, progress)
    qa = run_qa(options, data, entries, progress)
    existence = existence_section(qa, options.caps)
    language = language_section(qa, options.caps, progress)
    drivelm = drivelm_section(qa, options.caps, progress)
    ego3d = ego3d_section(qa, options.caps)
    detection = detection_section(qa, data, progress)
    pointing = pointing_section(qa, existence, data)
    sections = Sections(
        qa=qa,
        existence=existence,
        language=language,
        drivelm=drivelm,
        ego3d=ego3d,
        detection=detection,
        pointing=pointing,
        open_loop=open_loop,
        closed_loop=closed_loop,
        projector_note=projector_provenance(entries["baseline"].directory),
        val_existence=data.val_existence,
        frames=len(data.frames),
    )
    tables = build_tables(sections, options)

    def write(tmp: Path) -> None:
        prediction_files = []
        save_drivelm(sections.drivelm.test, tmp / "drivelm_test.json")
        for name, predictions in sections.drivelm.predictions.items():
            file = f"drivelm_predictions_{name}.json"
            save_drivelm_predictions(predictions, tmp / file)
            prediction_files.append(file)
        for name, results in sections.detection.submissions.items():
            file = f"detection_{name}.json"  # nuScenes' detection submission format
            write_submission(tmp / file, results)
            prediction_files.append(file)
        for name in qa.books:
            file = f"answers_{name}.json"
            save_drivelm_predictions(_answers_file(sections, name), tmp / file)
            prediction_files.append(file)
        plot_paths = write_plots(sections, tmp / "plots")
        (tmp / "tables.md").write_text(
            "# The paper's tables on this project's data\n\n" + "\n".join(tables.values())
        )
        meta = {
            "command": command,
            "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
            "wall_s": time.perf_counter() - progress.start,
            "machine": machine(),
            "commit": _commit() or "unknown (not a git checkout)",
            "timings_s": progress.seconds,
            "prediction_files": prediction_files,
            # How the val split was generated (None: not a generated split), so it can be made again.
            "val_split": _split_config(options.data),
        }
        document = results_json(sections, options, meta)
        (tmp / "results.json").write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
        (tmp / "README.md").write_text(readme(sections, options, meta, [p.name for p in plot_paths]))

    write_results(options.out, write)
    progress.log(f"done: {options.out}/README.md")
    return options.out


def _split_config(root: Path) -> dict | None:
    try:
        config = read_split_config(root, "val")
    except ValueError:
        return None
    return None if config is None else {k: v for k, v in dataclasses.asdict(config).items() if k != "workers"}


def default_data_cache() -> Path:
    return default_cache_dir() / "eval-quick"

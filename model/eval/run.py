"""The evaluation run behind ``python -m model.eval``: the paper's tables on this project's data.

One plain function per table section, in this order:

1. ``run_qa``: one answering pass per QA model (``qa_eval.answer_queries``) over the questions every
   QA section asks; the existence baselines are fitted on the train split on the way.
2. ``existence_section`` (Tables 1-2, the downsampling table's class columns), ``language_section``
   (open-ended answers, the downsampling table's language columns), ``drivelm_section`` (DriveLM's own
   accuracy and match on its challenge test file), ``ego3d_section`` (Table 3), from those answers.
3. ``open_loop_section`` and ``closed_loop_section`` (Table 4, the VQA-subset table), through
   ``model.eval.open_loop`` and ``model.eval.closed_loop``.
4. ``build_tables``, ``results_json``, ``write_plots``, ``readme``; ``write_results`` puts them in a
   temporary folder and renames it to ``--out`` only when everything is written.

A checkpoint that is not there gives rows that say "not run: no checkpoint at X" (never numbers).
Every cap is in :class:`Caps`, recorded in results.json and stated under each table; every random
choice is seeded by ``Caps.seed``; nothing is fitted or tuned on the evaluation split.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from app.models import ModelLoadError, ViewerModel, load_models
from model.data.drivelm import DriveLMFile, iter_qa, load_drivelm, save_drivelm
from model.data.ego3d import Ego3DItem, load_ego3d
from model.data.world.generate import default_config, generate_split, split_exists
from model.eval import plots
from model.eval.baselines import ProbeConfig
from model.eval.closed_loop import ClosedLoopConfig, evaluate_closed_loop
from model.eval.ego3d_eval import Ego3DScores, ego3d_scores
from model.eval.existence import ExistenceQuestion, ExistenceSet, collect_existence_questions
from model.eval.language import (
    DriveLMPrediction,
    DriveLMScores,
    LanguageScores,
    drivelm_evaluate,
    drivelm_predictions,
    language_scores,
    save_drivelm_predictions,
)
from model.eval.metrics import BinaryScores, ExistenceReport, existence_report
from model.eval.open_loop import evaluate_open_loop
from model.eval.planning import (
    HORIZONS_S,
    SCENARIO_TYPES,
    ClosedLoopRun,
    L2Report,
    MeanStd,
    NcapOverSeeds,
    summarize_over_seeds,
)
from model.eval.qa_eval import (
    AnswerBook,
    Baseline,
    BaselineFit,
    BevStore,
    OpenQuestion,
    Query,
    SampleFeatures,
    Section,
    answer_queries,
    drivelm_queries,
    drivelm_test_subset,
    ego3d_queries,
    existence_queries,
    fit_baselines,
    load_detection_head,
    open_queries,
    parsed_answers,
    predict_baselines,
    sample_features,
    select_ego3d,
    select_existence,
    select_open_ended,
)
from model.eval.tables import (
    BOOTSTRAP_RESAMPLES,
    CLASS_HEADERS,
    PAPER_TABLE1,
    PAPER_TABLE4,
    PAPER_VQA_SUBSETS,
    TABLE1_CLASSES,
    CheckedClaim,
    Row,
    check_claims,
    downsampling_table,
    ego3d_values,
    existence_values,
    format_ci,
    language_table,
    language_values,
    planning_values,
    subset_cells,
    table1,
    table2,
    table3,
    table4,
    vqa_ablation_table,
)
from model.lm.checkpoint import CONFIG_FILE, WEIGHTS_FILE, CheckpointError, read_checkpoint_info, to_jsonable
from model.lm.llm import LoadedLlm, default_cache_dir, llm_spec_from_arg, load_llm
from model.train.config import ModelConfig
from model.train.data import TrainSplit, spread

# ---------------------------------------------------------------------------------------------
# Options


@dataclass(frozen=True)
class Caps:
    """Every limit of a run. Selections are seeded by ``seed`` and the same for every model."""

    max_val_frames: int | None = None  # QA sections use the first N key frames of the split (None: all)
    # Sized for a full run (7 QA models, 5 planning models) well under an hour on 2 CPU cores; the
    # generated val split has 320 existence and ~1,600 open-ended QA.
    max_existence: int = 200  # existence questions (stratified by class and answer)
    max_open_ended: int = 24  # open-ended QA for the language metrics (stratified by category)
    max_drivelm_frames: int = 6  # key frames of DriveLM's challenge test file
    max_drivelm_qa_per_frame: int | None = None  # None: every QA the test file keeps
    max_ego3d: int = 40  # Ego3D object-centric items (stratified by category)
    max_fit_samples: int = 60  # train key frames (spread over the split) the baselines are fitted on
    max_open_loop_samples: int | None = None  # None: every val sample with a future
    max_closed_loop_models: int | None = None  # None: every planning model (~minutes each)
    closed_loop_seeds: int | None = None  # seeds 0..N-1 (None: ClosedLoopConfig's)
    closed_loop_variants: int | None = None  # variants per scenario type (None: ClosedLoopConfig's)
    yes_no_tokens: int = 3  # new tokens of an existence answer (its first word is parsed)
    open_tokens: int = 40  # new tokens of an open-ended / DriveLM test answer
    ego3d_tokens: int = 8
    meteor: bool = True  # METEOR costs ~15 s of JVM per model
    seed: int = 0

    @staticmethod
    def quick() -> Caps:
        """A smoke run: two key frames, one or two questions per table."""
        return Caps(
            max_val_frames=2,
            max_existence=2,
            max_open_ended=2,
            max_drivelm_frames=1,
            max_drivelm_qa_per_frame=3,
            max_ego3d=2,
            max_fit_samples=2,
            max_open_loop_samples=2,
            max_closed_loop_models=1,
            open_tokens=12,
            meteor=False,
        )


@dataclass(frozen=True)
class EvalOptions:
    checkpoints: Path  # holds baseline/ and distilled/
    ablations: Path  # holds the ablation runs (scripts/train_ablations.sh)
    split: str  # name of the evaluation split ("val")
    data: Path  # the evaluation split's dataroot
    train_data: Path  # the training split (baselines are fitted there)
    out: Path
    quick: bool
    caps: Caps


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


QA_MODELS: tuple[str, ...] = (
    "baseline",
    "distilled",
    "image_tokens",
    "downsample_avg_pool",
    "downsample_concat",
    "downsample_conv",
    "downsample_depthwise_conv",
)
# The models that answer the DriveLM test file and Ego3D (the downsampling variants only need
# existence and the language metrics).
FULL_QA_MODELS: frozenset[str] = frozenset({"baseline", "distilled", "image_tokens"})
PLAN_MODELS: tuple[str, ...] = (
    "baseline",
    "distilled",
    "rand_aux_plan",
    "vqa_perception_prediction_plan",
    "vqa_behavior_planning_plan",
)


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


def ensure_split(root: Path, split: str, scenes: int, progress: Progress) -> None:
    """Generate a missing split with the command scripts/train_shipped.sh uses (seeded by default)."""
    if split_exists(root, split):
        return
    progress.log(
        f"{root} is missing: python -m model.data.world --out {root} --split {split} --scenes {scenes}"
    )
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


@dataclass(frozen=True)
class QaSelection:
    existence: list[ExistenceQuestion]
    open_ended: list[OpenQuestion]
    drivelm_test: DriveLMFile
    ego3d: list[Ego3DItem]

    def queries(self, caps: Caps, full: bool) -> dict[Section, list[Query]]:
        out = {
            Section.EXISTENCE: existence_queries(self.existence, caps.yes_no_tokens),
            Section.OPEN_ENDED: open_queries(self.open_ended, caps.open_tokens),
        }
        if full:
            out[Section.DRIVELM] = drivelm_queries(self.drivelm_test, caps.open_tokens)
            out[Section.EGO3D] = ego3d_queries(self.ego3d, caps.ego3d_tokens)
        return out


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


@dataclass(frozen=True)
class ModelFacts:
    """What the tables say about a QA model besides its answers."""

    tokens: int  # visual tokens the LLM reads
    encoder_params: int
    encoder_fingerprint: str
    llm: str


@dataclass(frozen=True, eq=False)
class QaResult:
    selection: QaSelection
    books: dict[str, AnswerBook]
    facts: dict[str, ModelFacts]
    baselines: dict[Baseline, list[bool]]  # predictions on selection.existence
    fit: BaselineFit | None
    missing: dict[str, str]  # model or "baselines" -> reason
    llm_name: str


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
    baselines: dict[Baseline, list[bool]] = {}
    fit = None
    for name in QA_MODELS:
        if not entries[name].usable(missing):
            continue
        try:
            vm = load_models(llm, {name: entries[name].directory}, ModelConfig(), required=frozenset({name}))
        except ModelLoadError as e:
            missing[name] = f"not run: the checkpoint does not load ({e})"
            progress.log(f"qa: {name}: {missing[name]}")
            continue
        model = vm.models[name]
        if name == "baseline":
            start = time.perf_counter()
            try:
                fit, baselines = _baselines(options, data, selection, model, entries[name].directory, store)
            except Exception as e:  # one failing section must not lose an hour of others: say so, go on
                missing["baselines"] = _failed(e, progress)
            progress.timed("baselines (fit on train, predict val)", time.perf_counter() - start)
        start = time.perf_counter()
        try:
            books[name] = answer_queries(model, store, selection.queries(caps, full=name in FULL_QA_MODELS))
        except Exception as e:
            missing[name] = _failed(e, progress)
            continue
        # Image tokens come from the backbone alone (the paper's I_UniAD "40M" vs B_UniAD "44M").
        encoder = model.model.encoder if model.has_bev_tokens else model.model.encoder.backbone
        facts[name] = ModelFacts(
            tokens=model.model.num_bev_tokens,
            encoder_params=sum(p.numel() for p in encoder.parameters()),
            encoder_fingerprint=store.fingerprint(model),
            llm=llm.name,
        )
        book = books[name]
        detail = ", ".join(f"{s.value} {t:.1f} s" for s, t in book.answer_s.items())
        progress.timed(f"qa {name}", time.perf_counter() - start)
        progress.log(
            f"qa {name}: {book.samples} samples, encode {book.encode_s:.1f} s, "
            f"prefill {book.prefill_s:.1f} s, answers: {detail}"
        )
        del vm, model
    if "baseline" in missing:
        missing.setdefault("baselines", missing["baseline"])
    return QaResult(selection, books, facts, baselines, fit, missing, llm.name)


def _failed(error: Exception, progress: Progress) -> str:
    """The "not run" reason of a model whose section raised; the traceback goes to stderr."""
    traceback.print_exception(error, file=sys.stderr)
    reason = f"not run: failed ({type(error).__name__}: {error})"
    progress.log(reason)
    return reason


def _load_llm(entries: Mapping[str, ModelEntry], usable: Sequence[str], progress: Progress) -> LoadedLlm:
    """The LLM named by the QA checkpoints (they must agree); the default one when none is usable."""
    names = set()
    for name in usable:
        saved = read_checkpoint_info(entries[name].directory).config
        model = saved.get("model", {}) if isinstance(saved, dict) else {}
        names.add(model.get("llm", ModelConfig().llm))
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
    model: ViewerModel,
    directory: Path,
    store: BevStore,
) -> tuple[BaselineFit, dict[Baseline, list[bool]]]:
    """Fit majority class, probe and detection threshold on the train split with the baseline's
    encoder and detection head; predict the selected val questions."""
    caps = options.caps
    head = load_detection_head(directory, model.config.detection)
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


@dataclass(frozen=True)
class ExistenceSection:
    questions: list[ExistenceQuestion]
    reports: dict[str, ExistenceReport]  # model name or Baseline value -> report
    texts: dict[str, list[str]]  # model -> raw answers, in question order
    correct: dict[str, list[bool]]  # model name or Baseline value -> per question, in question order


def existence_section(qa: QaResult, caps: Caps) -> ExistenceSection:
    questions = qa.selection.existence
    classes = [q.query.cls for q in questions]
    truth = [q.answer for q in questions]
    reports: dict[str, ExistenceReport] = {}
    texts: dict[str, list[str]] = {}
    correct: dict[str, list[bool]] = {}

    def score(name: str, predicted: Sequence[bool | None]) -> None:
        reports[name] = existence_report(classes, predicted, truth)
        correct[name] = [p == t for p, t in zip(predicted, truth, strict=True)]  # unparsed (None): wrong

    for baseline, predicted in qa.baselines.items():
        score(baseline.value, predicted)
    queries = existence_queries(questions, caps.yes_no_tokens)
    for name, book in qa.books.items():
        texts[name] = book.answers(queries)
        score(name, parsed_answers(texts[name]))
    return ExistenceSection(questions, reports, texts, correct)


def percent_per_item(correct: Sequence[bool] | None, *metrics: str) -> dict[str, dict[Hashable, float]]:
    """Row.per_item for accuracy metrics in %, keyed by item index: 100 per right item, 0 per wrong."""
    if correct is None:
        return {}
    values: dict[Hashable, float] = {i: 100.0 * c for i, c in enumerate(correct)}
    return {m: values for m in metrics}


@dataclass(frozen=True)
class LanguageSection:
    questions: list[OpenQuestion]
    scores: dict[str, LanguageScores]
    texts: dict[str, list[str]]
    meteor: bool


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


@dataclass(frozen=True)
class DriveLMSection:
    test: DriveLMFile
    scores: dict[str, DriveLMScores]
    predictions: dict[str, list[DriveLMPrediction]]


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


@dataclass(frozen=True)
class Ego3DSection:
    items: list[Ego3DItem]
    scores: dict[str, Ego3DScores]
    texts: dict[str, list[str]]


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


@dataclass(frozen=True)
class OpenLoopSection:
    l2: dict[str, L2Report]
    collision_at: dict[str, dict[int, float]]
    collision_average: dict[str, dict[int, float]]
    samples: dict[str, int]
    missing: dict[str, str]
    l2_per_plan: dict[str, dict[str, float]] = field(default_factory=dict)  # model -> OpenLoopResult's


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


@dataclass(frozen=True)
class ClosedLoopSection:
    summaries: dict[str, NcapOverSeeds]
    runs: dict[str, list[ClosedLoopRun]]
    config: dict[str, Any]  # the ClosedLoopConfig used, as JSON
    missing: dict[str, str]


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
# 4. Tables


@dataclass(frozen=True)
class Sections:
    qa: QaResult
    existence: ExistenceSection
    language: LanguageSection
    drivelm: DriveLMSection
    ego3d: Ego3DSection
    open_loop: OpenLoopSection
    closed_loop: ClosedLoopSection
    projector_note: str
    val_existence: ExistenceSet  # the filter's counts on the whole val file
    frames: int  # val key frames the QA sections used


def _label(base: str, reason: str | None) -> str:
    return base if reason is None else f"{base} — {reason}"


def _missing(qa: QaResult, name: str) -> str:
    return qa.missing.get(name, "not run")


BASELINE_ROWS: tuple[tuple[Baseline, str, str], ...] = (
    (Baseline.MAJORITY, "Majority class (train prior)", "Majority class"),
    (Baseline.PROBE, "Linear probe (region-masked, baseline BEV)", "Linear probe"),
    (Baseline.DETECTION, "Detection rule (baseline detection head)", "Detection (UniAD)"),
)


def existence_rows(s: Sections, table: str) -> list[Row]:
    """Rows of Table 1 ("table1") or Table 2 ("table2"): the baselines, then the BEVLM models. Table 2
    of the paper has no baseline rows (ours are listed without a paper row) but has image tokens."""
    qa, reports = s.qa, s.existence.reports
    llm = short_llm(qa.llm_name)
    rows = []
    for baseline, label, paper in BASELINE_ROWS:
        report = reports.get(baseline.value)
        values = existence_values(report) if report is not None else {}
        reason = None if report is not None else _missing(qa, "baselines")
        per_item = percent_per_item(s.existence.correct.get(baseline.value), "avg", "acc")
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
        per_item = percent_per_item(s.existence.correct.get(name), "avg", "acc")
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
        per_item = percent_per_item(scores.mcq_correct, "avg")
        rows.append(Row(label, ego3d_values(scores, facts.tokens), paper, text, unchecked, per_item))
    return rows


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
        per_item = percent_per_item(s.existence.correct.get(name), "avg")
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


def short_llm(name: str) -> str:
    """ "SmolLM2-135M-Instruct-Q4_1" -> "SmolLM2-135M"."""
    return name.split("-Instruct")[0]


def _existence_notes(s: Sections, caps: Caps) -> list[str]:
    qa, ex = s.qa, s.existence
    kept = s.val_existence
    notes = [
        f"{len(ex.questions)} existence questions drawn from {s.frames} val key frames (cap "
        f"{caps.max_existence}, seeded, stratified by class and answer) out of {kept.kept} kept by the "
        f"paper's ±51.2 m filter ({kept.parsed} parsed, {kept.dropped_contradicted} contradicted and "
        f"{kept.dropped_undetermined} undetermined dropped).",
        f"BEVLM rows: the greedy answer (at most {caps.yes_no_tokens} new tokens, from the BEV prefix "
        "cache) parsed by its first word (metrics.parse_yes_no), as the paper does; an unparsed answer "
        "counts wrong (unparsed: "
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
    }
    return tables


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


def all_claims(s: Sections) -> list[CheckedClaim]:
    """Every paper claim, checked on the rows the tables print."""
    return [
        *check_claims("table1", existence_rows(s, "table1")),
        *check_claims("table2", existence_rows(s, "table2")),
        *check_claims("table3", ego3d_rows(s)),
        *check_claims("table4", table4_rows(s)),
        *check_claims("downsampling", downsampling_rows(s)),
        *check_claims("vqa_ablation", vqa_rows(s)),
    ]


# ---------------------------------------------------------------------------------------------
# results.json: finite numbers, or null with a reason beside it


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
            {"distance_l1": "no numeric answer parsed (or no numeric item selected)"},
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


def noise_summary(claims: Sequence[CheckedClaim]) -> str:
    """One sentence: how many verdicts have an interval, and how many of those survive it."""
    judged = [c for c in claims if c.settled is not None]
    unsure = [c for c in judged if not c.settled]
    without = sum(1 for c in claims if c.agrees is not None and c.difference_ci is None)
    return (
        f"Of the verdicts, {len(judged)} come with a 95 % interval of the difference and "
        f"{len(unsure)} of those are within noise; {without} have no interval (their values are not "
        "means over paired items)."
    )


def verdict(claim: CheckedClaim) -> str:
    return {True: "reproduced", False: "not reproduced", None: "not checked"}[claim.agrees]


def settings_json(options: EvalOptions) -> dict:
    settings = to_jsonable(options)
    uncapped = [k for k, v in settings["caps"].items() if v is None]
    if uncapped:
        settings["caps"]["null_reasons"] = dict.fromkeys(uncapped, "no cap: every item of the split")
    return settings


def results_json(s: Sections, options: EvalOptions, meta: Mapping[str, Any]) -> dict:
    meteor_reason = "skipped (--quick or Caps.meteor=False)"
    qa = s.qa
    return {
        "meta": dict(meta),
        "settings": settings_json(options),
        "not_run": {
            "qa": qa.missing,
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
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        write(tmp)
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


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
    sections = Sections(
        qa=qa,
        existence=existence,
        language=language,
        drivelm=drivelm,
        ego3d=ego3d,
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
        }
        document = results_json(sections, options, meta)
        (tmp / "results.json").write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
        (tmp / "README.md").write_text(readme(sections, options, meta, [p.name for p in plot_paths]))

    write_results(options.out, write)
    progress.log(f"done: {options.out}/README.md")
    return options.out


def default_data_cache() -> Path:
    return default_cache_dir() / "eval-quick"

"""The QA side of the evaluation: which questions are asked, one answering pass per model, and the
existence baselines fitted on the training split.

One pass per model (``answer_queries``): the sections (existence, open-ended, DriveLM's test file,
Ego3D) first list their questions as :class:`Query` records; the pass groups them by sample, encodes
each sample once (``BevStore``, shared by models whose encoders are bit-identical), runs
``BevLM.prefill`` once per sample and answers every question of that sample from the cached prefix.
The same query asked by two sections is answered once.

Existence answers are generated (greedy, a few new tokens) and parsed by their first word
(``model.data.answers.parse_yes_no``), as the paper does: scoring "Yes."/"No." with
``BevLM.score_answer`` would rerun the whole prompt without the prefix cache per question, so it is
not cheaper here.

Selections are seeded and stratified (``stratified_sample``): the same questions for every model.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import math
import random
import time
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

from model.assemble import LoadedBevLm
from model.bev.detection import DetectedBox, DetectionHead, decode
from model.bev.history import KeyFrameBev
from model.data.answers import parse_yes_no
from model.data.drivelm import DriveLMFile, KeyFrame, SceneQA, iter_qa
from model.data.ego3d import Ego3DItem
from model.data.existence_query import parse_existence_question
from model.data.geometry import BevGrid, ViewSectors
from model.data.sample import Sample
from model.data.split import TrainSplit
from model.data.world.questions import view_sectors
from model.eval.baselines import (
    MajorityClass,
    OccupancyReadout,
    ProbeConfig,
    RegionProbe,
    detection_rule,
    fit_detection_threshold,
    masked_max_pool,
    occupancy_score,
    pool_view_occupancy,
    probe_predict,
    question_features,
    sector_masks,
    train_region_probe,
)
from model.eval.ego3d_eval import MCQ_CATEGORIES, NUMERIC_CATEGORY
from model.eval.existence import ExistenceQuestion
from model.eval.language import challenge_test_file
from model.lm.attribution import MapMethod, answer_map, faithfulness

T = TypeVar("T")

# ---------------------------------------------------------------------------------------------
# Selection


def stratified_sample(items: Sequence[T], key: Callable[[T], Hashable], cap: int, seed: str) -> list[T]:
    """At most ``cap`` items, taken round-robin over the groups of ``key`` (groups and their members
    shuffled by ``seed``), returned in their original order. All items when there are at most ``cap``."""
    if cap < 0:
        raise ValueError(f"cap must be >= 0, got {cap}")
    if len(items) <= cap:
        return list(items)
    groups: dict[Hashable, list[int]] = {}
    for i, item in enumerate(items):
        groups.setdefault(key(item), []).append(i)
    for name, members in groups.items():
        random.Random(f"{seed}/{name}").shuffle(members)
    # The group order is shuffled too, so that a cap below the number of groups does not always
    # favour the groups that come first in the file.
    order = list(groups.values())
    random.Random(f"{seed}/groups").shuffle(order)
    chosen: list[int] = []
    depth = 0
    while len(chosen) < cap:
        for members in order:
            if depth < len(members) and len(chosen) < cap:
                chosen.append(members[depth])
        depth += 1
    return [items[i] for i in sorted(chosen)]


def select_existence(
    questions: Sequence[ExistenceQuestion], allowed: frozenset[str], cap: int | None, seed: int
) -> list[ExistenceQuestion]:
    """The existence questions on ``allowed`` samples: all of them (``cap`` None), or at most ``cap``
    stratified by (class, answer)."""
    pool = [q for q in questions if q.sample_token in allowed]
    if cap is None:
        return pool
    return stratified_sample(pool, lambda q: (q.query.cls, q.answer), cap, f"{seed}/existence")


@dataclass(frozen=True)
class OpenQuestion:
    """A DriveLM QA scored with the language metrics."""

    eval_id: str
    sample_token: str
    category: str
    question: str
    answer: str


def is_bare_yes_no(answer: str) -> bool:
    """ "Yes." / "No." and nothing else: accuracy questions, not open-ended ones."""
    return answer.strip().rstrip(".").strip().lower() in ("yes", "no")


def select_open_ended(data: DriveLMFile, allowed: frozenset[str], cap: int, seed: int) -> list[OpenQuestion]:
    """QA that are neither existence questions nor answered by a bare yes/no, on ``allowed`` samples;
    at most ``cap``, stratified by DriveLM category."""
    pool = [
        OpenQuestion(r.eval_id, r.frame_token, r.category, r.item.question, r.item.answer)
        for r in iter_qa(data)
        if r.frame_token in allowed
        and r.item.answer
        and not is_bare_yes_no(r.item.answer)
        and parse_existence_question(r.item.question) is None
    ]
    return stratified_sample(pool, lambda q: q.category, cap, f"{seed}/open")


GPT_ONLY_TAG = 1


def drivelm_test_subset(
    data: DriveLMFile,
    allowed: frozenset[str],
    max_frames: int,
    seed: int,
    max_qa_per_frame: int | None = None,
) -> DriveLMFile:
    """DriveLM's challenge test file (``challenge_test_file``) of up to ``max_frames`` key frames
    chosen among ``allowed`` (seeded), without the QA that only the GPT score reads (tag [1]): the
    GPT score is not computed, and those QA change no other score. A frame's first QA is always kept,
    since the official script's coordinate graph comes from it. ``max_qa_per_frame`` keeps only the
    first QA of each frame (smoke runs)."""
    frames = [(s, f) for s, scene in data.scenes.items() for f in scene.key_frames if f in allowed]
    keep = set(random.Random(f"{seed}/drivelm").sample(frames, min(max_frames, len(frames))))
    test = challenge_test_file(data)
    scenes: dict[str, SceneQA] = {}
    for scene_token, scene in test.scenes.items():
        key_frames: dict[str, KeyFrame] = {}
        for frame_token, frame in scene.key_frames.items():
            if (scene_token, frame_token) not in keep:
                continue
            qa: dict[str, tuple] = {}
            count = 0
            for category, items in frame.qa.items():
                kept = []
                for item in items:
                    wanted = count == 0 or item.extras.get("tag") != [GPT_ONLY_TAG]
                    if wanted and (max_qa_per_frame is None or count < max_qa_per_frame):
                        kept.append(item)
                        count += 1
                qa[category] = tuple(kept)
            key_frames[frame_token] = KeyFrame(
                key_object_infos={}, qa=qa, image_paths=dict(frame.image_paths), absent=frame.absent
            )
        if key_frames:
            scenes[scene_token] = SceneQA(None, key_frames, absent=scene.absent)
    return DriveLMFile(scenes)


EGO3D_EVALUATED: tuple[str, ...] = (*MCQ_CATEGORIES, NUMERIC_CATEGORY)


def select_ego3d(items: Sequence[Ego3DItem], allowed: frozenset[str], cap: int, seed: int) -> list[Ego3DItem]:
    """The object-centric items (the paper's Table 3 categories) on ``allowed`` samples, at most
    ``cap``, stratified by category."""
    pool = [i for i in items if i.category in EGO3D_EVALUATED and i.sample_token in allowed]
    return stratified_sample(pool, lambda i: i.category, cap, f"{seed}/ego3d")


# ---------------------------------------------------------------------------------------------
# BEV features, encoded once per (encoder, sample)


def encoder_fingerprint(vm: LoadedBevLm) -> str:
    """sha256 of the encoder's weights and input settings: two models with the same fingerprint
    produce the same BEV for a sample, so it is encoded once for both."""
    digest = hashlib.sha256()
    # What encode() returns depends on the token kind too (BEV, or the backbone's image features).
    kind = f"{type(vm.model.encoder).__name__}/{vm.image_hw}/{vm.uses_history}/{vm.has_bev_tokens}"
    digest.update(kind.encode())
    encoder = vm.model.encoder
    if encoder is None:
        raise ValueError(f"{vm.name}: the model has no encoder")
    for name, tensor in sorted(encoder.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


class BevStore:
    """Encoder outputs (1, C, H, W) per (encoder fingerprint, sample token) of one split.

    Each sample is encoded by ``model.bev.history`` (:class:`KeyFrameBev`, one per fingerprint): with
    history (``LoadedBevLm.uses_history``) it takes the previous key frame's own BEV as the temporal
    input, as training and the viewer do."""

    def __init__(self, split: TrainSplit) -> None:
        self.split = split
        self._bev: dict[tuple[str, str], Tensor] = {}
        self._encoders: dict[str, KeyFrameBev] = {}
        self._fingerprints: dict[int, str] = {}
        self.encode_s: dict[str, float] = {}  # fingerprint -> encoder seconds spent

    def fingerprint(self, vm: LoadedBevLm) -> str:
        key = id(vm.model)
        if key not in self._fingerprints:
            self._fingerprints[key] = encoder_fingerprint(vm)
        return self._fingerprints[key]

    @torch.no_grad()
    def bev(self, vm: LoadedBevLm, token: str) -> Tensor:
        fp = self.fingerprint(vm)
        hit = self._bev.get((fp, token))
        if hit is not None:
            return hit
        start = time.perf_counter()
        if fp not in self._encoders:
            self._encoders[fp] = KeyFrameBev(
                vm.model.encode, vm.model.encoder, self.split.sample, vm.image_hw, vm.uses_history
            )
        bev = self._encoders[fp].features(self.split.sample(token))
        self._bev[(fp, token)] = bev
        self.encode_s[fp] = self.encode_s.get(fp, 0.0) + time.perf_counter() - start
        return bev


# ---------------------------------------------------------------------------------------------
# One answering pass per model


class Section(enum.Enum):
    EXISTENCE = "existence"
    OPEN_ENDED = "open_ended"
    DRIVELM = "drivelm"
    EGO3D = "ego3d"


@dataclass(frozen=True)
class Query:
    sample_token: str
    question: str
    max_new_tokens: int


@dataclass(frozen=True)
class AnswerBook:
    """One model's greedy answers to every query, with where the time went."""

    texts: dict[Query, str]
    answer_s: dict[Section, float]  # generation seconds per section (a shared query counts once)
    prefill_s: float
    encode_s: float  # encoder seconds this model's pass spent (0 when another model's BEV was reused)
    samples: int

    def answers(self, queries: Sequence[Query]) -> list[str]:
        return [self.texts[q] for q in queries]


def answer_queries(
    vm: LoadedBevLm, store: BevStore, queries: Mapping[Section, Sequence[Query]]
) -> AnswerBook:
    """Answer every query: per sample one encode (via ``store``), one prefill, then its questions."""
    by_sample: dict[str, list[tuple[Section, Query]]] = {}
    seen: set[Query] = set()
    for section, section_queries in queries.items():
        for query in section_queries:
            if query not in seen:
                seen.add(query)
                by_sample.setdefault(query.sample_token, []).append((section, query))
    texts: dict[Query, str] = {}
    answer_s = {section: 0.0 for section in queries}
    prefill_s = encode_s = 0.0
    with torch.no_grad():
        for token, asked in by_sample.items():
            start = time.perf_counter()
            bev = store.bev(vm, token)
            encoded = time.perf_counter()
            prefix = vm.model.prefill(vm.model.tokens(bev))
            prefilled = time.perf_counter()
            encode_s += encoded - start
            prefill_s += prefilled - encoded
            for section, query in asked:
                t0 = time.perf_counter()
                reply = vm.model.answer(
                    prefix, query.question, max_new_tokens=query.max_new_tokens, capture_attention=False
                )
                texts[query] = reply.text
                answer_s[section] += time.perf_counter() - t0
    return AnswerBook(texts, answer_s, prefill_s, encode_s, samples=len(by_sample))


def existence_queries(questions: Sequence[ExistenceQuestion], max_new_tokens: int) -> list[Query]:
    return [Query(q.sample_token, q.question, max_new_tokens) for q in questions]


def open_queries(questions: Sequence[OpenQuestion], max_new_tokens: int) -> list[Query]:
    return [Query(q.sample_token, q.question, max_new_tokens) for q in questions]


def drivelm_queries(test: DriveLMFile, max_new_tokens: int) -> list[Query]:
    """One query per QA of the test file, in ``iter_qa`` order."""
    return [Query(r.frame_token, r.item.question, max_new_tokens) for r in iter_qa(test)]


def ego3d_queries(items: Sequence[Ego3DItem], max_new_tokens: int) -> list[Query]:
    """The question and its options on separate lines (``Ego3DItem.prompt``), about the item's sample."""
    out = []
    for item in items:
        if item.sample_token is None:
            raise ValueError(f"Ego3D item {item.question!r} names no sample_token, so it has no BEV")
        out.append(Query(item.sample_token, item.prompt(), max_new_tokens))
    return out


def parsed_answers(texts: Sequence[str]) -> list[bool | None]:
    return [parse_yes_no(t) for t in texts]


@dataclass(frozen=True, eq=False)  # holds arrays: compare by identity
class AnswerMaps:
    """Per map method, each query's map on the BEV grid and on the token grid, and the greedy answer
    the maps explain (what a later knock-out scores)."""

    maps: dict[MapMethod, dict[Query, np.ndarray]]  # (rows, cols) on the model's BEV grid
    token_maps: dict[MapMethod, dict[Query, Tensor]]  # (h, w) on the LLM's token grid
    answer_ids: dict[Query, tuple[int, ...]]  # empty: an empty answer, which has no map


def _by_sample(queries: Sequence[Query]) -> dict[str, list[Query]]:
    by_sample: dict[str, list[Query]] = {}
    for query in dict.fromkeys(queries):
        by_sample.setdefault(query.sample_token, []).append(query)
    return by_sample


@torch.no_grad()  # relevancy turns gradients back on for its own pass
def answer_maps(
    vm: LoadedBevLm,
    store: BevStore,
    queries: Sequence[Query],
    methods: Sequence[MapMethod] = tuple(MapMethod),
) -> AnswerMaps:
    """Each method's map of each query's greedy answer (``attribution.answer_map`` at its defaults),
    carried back from the token grid to the BEV grid (``TokenDownsampler.carry_back``).

    A pass of its own, after ``answer_queries``: capturing attention must not touch the scored answers."""
    if vm.model.downsampler is None:
        raise ValueError(f"{vm.name} reads image tokens: its maps are not on the BEV grid")
    maps: dict[MapMethod, dict[Query, np.ndarray]] = {m: {} for m in methods}
    token_maps: dict[MapMethod, dict[Query, Tensor]] = {m: {} for m in methods}
    answer_ids: dict[Query, tuple[int, ...]] = {}
    empty = np.zeros((vm.bev_grid.rows, vm.bev_grid.cols), dtype=np.float32)
    for token, asked in _by_sample(queries).items():
        bev = store.bev(vm, token)
        bev_tokens = vm.model.tokens(bev)
        weights = vm.model.downsampler.cell_weights(bev)  # (rows, cols)
        prefix = vm.model.prefill(bev_tokens)
        for query in asked:
            reply = vm.model.answer(
                prefix, query.question, max_new_tokens=query.max_new_tokens, capture_attention=True
            )
            answer_ids[query] = tuple(reply.token_ids)
            for method in methods:
                if not reply.token_ids:  # an empty answer has no map: an all-zero one scores as a miss
                    maps[method][query] = empty
                    continue
                token_map = answer_map(method, vm.model, bev_tokens, query.question, reply).whole
                token_maps[method][query] = token_map
                maps[method][query] = vm.model.downsampler.carry_back(token_map, weights).numpy()
    return AnswerMaps(maps, token_maps, answer_ids)


@torch.no_grad()
def map_faithfulness(
    vm: LoadedBevLm, store: BevStore, found: AnswerMaps, method: MapMethod, queries: Sequence[Query]
) -> dict[Query, float]:
    """The knock-out faithfulness (``attribution.faithfulness``) of ``method``'s token-grid map of each
    query's answer; NaN for an empty answer. Six teacher-forced forwards a query, which is why the
    evaluation scores only the default method's maps of the correct answers (what the headline reads)."""
    scores: dict[Query, float] = {}
    for token, asked in _by_sample(queries).items():
        bev_tokens = vm.model.tokens(store.bev(vm, token))
        for query in asked:
            ids = found.answer_ids[query]
            scores[query] = (
                faithfulness(vm.model, bev_tokens, query.question, ids, found.token_maps[method][query]).score
                if ids
                else math.nan
            )
    return scores


# ---------------------------------------------------------------------------------------------
# Existence baselines (appendix "Baselines Details"), fitted on the training split


class Baseline(enum.Enum):
    MAJORITY = "majority"
    PROBE = "probe"
    DETECTION = "detection"
    OCCUPANCY = "occupancy"  # only for a head with the occupancy branch


@dataclass(frozen=True, eq=False)  # holds tensors and boxes: compare by identity
class SampleFeatures:
    views: Tensor  # (6, C) region-pooled BEV features in existence.VIEWS order
    boxes: list[DetectedBox]
    sectors: ViewSectors
    occupancy: Tensor | None = None  # (6, 2, 10) pool_view_occupancy; None without the branch


@torch.no_grad()
def sample_features(bev: Tensor, sample: Sample, head: DetectionHead, grid: BevGrid) -> SampleFeatures:
    """bev (1, C, H, W) on ``grid``'s extent -> what the probe, the detection rule and the occupancy
    readout read."""
    sectors = view_sectors(sample)
    masks = sector_masks(sectors, grid, bev)  # (6, H, W); the head's maps share the BEV's grid
    views = masked_max_pool(bev, masks)[0]  # (6, C)
    out = head(bev)
    boxes = decode(out, head.config)[0]
    occupancy = None
    if out.occupancy is not None:
        occupancy = pool_view_occupancy(torch.sigmoid(out.occupancy), masks)[0]  # (6, 2, 10)
    return SampleFeatures(views, boxes, sectors, occupancy)


@dataclass(frozen=True, eq=False)  # holds a module: compare by identity
class BaselineFit:
    majority: MajorityClass
    probe: RegionProbe
    probe_config: ProbeConfig
    detection_threshold: float  # chosen on the training questions (fit_detection_threshold)
    occupancy: OccupancyReadout | None  # None when the features carry no occupancy
    train_questions: int
    train_samples: int
    train_accuracy: dict[Baseline, float] = field(default_factory=dict)


def fit_baselines(
    questions: Sequence[ExistenceQuestion],
    features: Mapping[str, SampleFeatures],
    probe_config: ProbeConfig,
) -> BaselineFit:
    """Majority class, probe, detection threshold and occupancy readout from training questions and
    their samples' features (sample token -> SampleFeatures)."""
    if not questions:
        raise ValueError("fitting the existence baselines needs training questions")
    classes = [q.query.cls for q in questions]
    answers = [q.answer for q in questions]
    majority = MajorityClass.fit(classes, answers)
    pooled = _question_pool(questions, features)
    probe = train_region_probe(pooled, classes, answers, probe_config)
    f = [features[q.sample_token] for q in questions]
    threshold = fit_detection_threshold(
        [q.query for q in questions], answers, [x.boxes for x in f], [x.sectors for x in f]
    )
    readout = None
    if all(x.occupancy is not None for x in f):
        readout = OccupancyReadout.fit(
            [q.query for q in questions], _occupancy_scores(questions, features), answers
        )
    fit = BaselineFit(majority, probe, probe_config, threshold, readout, len(questions), len(features))
    accuracy = {
        baseline: sum(g == a for g, a in zip(guesses, answers, strict=True)) / len(answers)
        for baseline, guesses in predict_baselines(fit, questions, features).items()
    }
    return dataclasses.replace(fit, train_accuracy=accuracy)


def _question_pool(questions: Sequence[ExistenceQuestion], features: Mapping[str, SampleFeatures]) -> Tensor:
    views = torch.stack([features[q.sample_token].views for q in questions])  # (N, 6, C)
    return question_features(views, [q.query.view for q in questions])  # (N, C)


def _occupancy_scores(
    questions: Sequence[ExistenceQuestion], features: Mapping[str, SampleFeatures]
) -> list[float]:
    scores = []
    for q in questions:
        occupancy = features[q.sample_token].occupancy
        if occupancy is None:
            raise ValueError(f"sample {q.sample_token} has no occupancy for the occupancy readout")
        scores.append(occupancy_score(q.query, occupancy))
    return scores


def predict_baselines(
    fit: BaselineFit, questions: Sequence[ExistenceQuestion], features: Mapping[str, SampleFeatures]
) -> dict[Baseline, list[bool]]:
    """Each baseline's yes/no per question (the occupancy readout only where it was fitted)."""
    names = [b for b in Baseline if b is not Baseline.OCCUPANCY or fit.occupancy is not None]
    if not questions:
        return {b: [] for b in names}
    classes = [q.query.cls for q in questions]
    guesses = {
        Baseline.MAJORITY: [fit.majority.predict(c) for c in classes],
        Baseline.PROBE: probe_predict(fit.probe, _question_pool(questions, features), classes),
        Baseline.DETECTION: [
            detection_rule(
                q.query,
                features[q.sample_token].boxes,
                features[q.sample_token].sectors,
                fit.detection_threshold,
            )
            for q in questions
        ],
    }
    if fit.occupancy is not None:
        queries = [q.query for q in questions]
        guesses[Baseline.OCCUPANCY] = fit.occupancy.predict(queries, _occupancy_scores(questions, features))
    return guesses

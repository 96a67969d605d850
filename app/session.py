"""The viewer's backend API: what the GUI panels call and what the tests drive headless.

:class:`Backend` is one per server: the nuScenes split, the DriveLM QA of each key frame, the two
models and the :class:`~app.qa.QaService` worker, and a cache of display-sized camera images.
:class:`Session` is one per browser tab: the selected scene and sample, the model choice, the
where-it-looked settings and the conversation. Tabs never share a Session, so two people on one
server never see each other's chat.

Bad input raises :class:`SessionError` with a message meant for the user; :meth:`Session.ask`
never raises and reports busy / invalid / failed in its :class:`TurnResult` instead. Nothing here
imports viser.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import re
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from pycocoevalcap.rouge.rouge import Rouge

from app.cache import DEFAULT_BUDGETS, ByteLru, CacheBudgets
from app.chat import Conversation, ModelReply, QuestionError, Turn, clean_question, safe_text
from app.config import DatasetPaths
from app.heatmap import DIVERGING, TURBO, Colormap, ColorScale, difference_map, shared_scale, symmetric_scale
from app.models import BASELINE, DISTILLED, ModelSet, check_viewable
from app.overlays import camera_mosaic, overlay_sample
from app.probes import (
    CounterfactualView,
    Edit,
    GeneratedWorld,
    ProbeAnswer,
    ProbeError,
    TagLink,
    apply_edit,
    box_tag,
    ctag_problem,
    draw_highlight,
    draw_tags,
    link_tags,
    object_question,
    pick_box,
    pixel_ray_ego,
    render_edited,
    tagged_boxes,
)
from app.qa import Progress, QaAnswer, QaBusy, QaLimits, QaRefused, QaService
from app.replay import (
    VIEWER_CONFIG,
    ReplayCancelled,
    ReplayError,
    ScenarioKey,
    ScenarioReplay,
    ScenarioReplayer,
)
from app.report import KeyFramePosition, MapSource, ModelAnswer, NamedBox, ReportEntry, build_report
from model.data.answers import parse_yes_no
from model.data.drivelm import QA_CATEGORIES, DriveLMFile, KeyFrame, load_drivelm
from model.data.geometry import BevGrid, ViewSectors
from model.data.nuscenes import NuScenes, SceneInfo
from model.data.sample import Box3D, DataError, Sample
from model.data.world.questions import view_sectors
from model.drive.closed_loop import ClosedLoopConfig
from model.lm.attribution import AttributionMap, MapMethod

log = logging.getLogger(__name__)

DISPLAY_WIDTH = 640  # camera images are shown (and cached) at this width; the mosaic is 3 wide
# Counterfactual key frames kept. Counted, not sized: each is a Sample naming JPEGs in a temporary
# folder (deleted with it), a few kB in memory; its decoded images go to the byte-bounded image cache.
MAX_EDITED_FRAMES = 8
MAX_LIVE_TURNS = 8  # turns whose full attention tensors are kept for token / layer / method changes
ANSWER_TIMEOUT_S = 900.0  # a generous bound: a first SmolLM2 question on a busy CPU takes seconds


TURN_LABEL_CHARS = 60  # question text in a "Go to turn" label; the number keeps labels unique


class SessionError(ValueError):
    """Bad input from the user (unknown scene, sample out of range, ...); the message says what."""


class ModelChoice(enum.Enum):
    BASELINE = "baseline"
    DISTILLED = "distilled"
    BOTH = "both"

    @property
    def model_names(self) -> tuple[str, ...]:
        return (BASELINE, DISTILLED) if self is ModelChoice.BOTH else (self.value,)


class GroundMap(enum.Enum):
    """Which map colours the ground and the camera images when both models are shown."""

    BASELINE = "baseline"
    DISTILLED = "distilled"
    DIFFERENCE = "difference"


class TurnStatus(enum.Enum):
    OK = "ok"
    BUSY = "busy"  # the worker's queue and waiting line (or this tab's previous question) are still full
    INVALID = "invalid"  # the question or the state was not usable
    FAILED = "failed"  # the model raised; the message says what


@dataclass(frozen=True)
class DriveLMQuestion:
    category: str  # perception / prediction / planning / behavior
    question: str
    answer: str | None


@dataclass(frozen=True, eq=False)
class SampleView:
    """What the timeline and camera panels show for the selected sample."""

    scene: SceneInfo
    index: int
    count: int
    sample: Sample
    images: dict[str, np.ndarray]  # camera -> (h, w, 3) uint8 RGB at display size, no overlays

    @property
    def token(self) -> str:
        return self.sample.token


@dataclass(frozen=True, eq=False)
class TurnAnswer:
    model_name: str
    qa: QaAnswer
    correct: bool | None  # None without ground truth or for long free-form answers
    rouge_l: float | None = None  # ROUGE-L F against a free-form ground truth (where correct is None)

    @property
    def text(self) -> str:
        return self.qa.answer.text


@dataclass(frozen=True, eq=False)
class TurnResult:
    status: TurnStatus
    message: str  # for the user: why it is not OK, or a one-line summary
    question: str
    sample_token: str
    answers: tuple[TurnAnswer, ...] = ()
    ground_truth: str | None = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status is TurnStatus.OK

    def answer(self, model_name: str) -> TurnAnswer:
        for a in self.answers:
            if a.model_name == model_name:
                return a
        raise SessionError(f"this turn has no answer from {model_name}")


@dataclass(frozen=True, eq=False)
class HeatmapView:
    """One model's where-it-looked map for the latest answer on the shown sample."""

    model_name: str
    method: MapMethod
    token: int | None  # None: the whole answer
    token_text: str | None
    layers: range  # the layers averaged (mean attention); all layers for rollout / relevancy
    bev_map: np.ndarray  # (h, w) float32 in [0, 1] on ``grid``
    grid: BevGrid  # the BEV grid the map is on: the encoder's cells and metric extent
    faithfulness: float | None
    bev_share: float  # fraction of the attention/relevance that lands on BEV tokens at all
    sectors: ViewSectors  # the sample's view sectors, naming each box's direction
    boxes: tuple[Box3D, ...] = ()  # the sample's ground truth (ego frame), outlined on the map
    named: tuple[NamedBox, ...] = ()  # the boxes the turn's c-tags name, marked on the map
    question: str = ""  # the turn's question, which the map answers


@dataclass(frozen=True, eq=False)
class CompareView:
    baseline: HeatmapView
    distilled: HeatmapView
    difference: np.ndarray  # (h, w) distilled − baseline
    scale: ColorScale  # shared by the two maps
    diff_scale: ColorScale  # symmetric about zero


@dataclass(frozen=True, eq=False)
class DisplayMap:
    """The map drawn on the ground and projected into the cameras, with its colours."""

    bev_map: np.ndarray  # (h, w)
    grid: BevGrid
    scale: ColorScale
    cmap: Colormap
    label: str


@dataclass(eq=False)
class _TurnRecord:
    result: TurnResult
    scene_name: str
    whole_maps: dict[str, np.ndarray]  # model -> (rows, cols) BEV-grid mean attention of the whole answer
    turn_index: int  # its Turn in the Conversation (updated when a faithfulness score arrives)
    live: bool = True  # False once older than MAX_LIVE_TURNS: the attention tensors are dropped
    maps: dict[tuple[str, MapMethod, bool], AttributionMap] = field(default_factory=dict)
    faith: dict[tuple, float | None] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# Answer checking


_PUNCT = re.compile(r"[^\w\s.]|(?<!\d)\.|\.(?!\d)")  # punctuation, but keep decimal points


def normalize_answer(text: str) -> str:
    """Lower case, punctuation dropped (decimal points kept), whitespace collapsed."""
    return " ".join(_PUNCT.sub(" ", text.lower()).split())


SHORT_ANSWER_WORDS = 4


def judge_answer(prediction: str, truth: str) -> bool | None:
    """Normalised exact match for yes/no and short answers; None (no verdict) for longer ones.

    A yes/no truth is matched by reading the prediction as the evaluation does (``parse_yes_no``: its
    first word, past emphasis and quotes), so "Yes, there is one." and "**Yes**" count as yes."""
    t = normalize_answer(truth)
    if t in ("yes", "no"):
        return parse_yes_no(prediction) == (t == "yes")
    if len(t.split()) <= SHORT_ANSWER_WORDS:
        return normalize_answer(prediction) == t
    return None


def rouge_l(prediction: str, truth: str) -> float:
    """ROUGE-L F (pycocoevalcap's, beta 1.2, as DriveLM's language score) of ``prediction`` against
    ``truth``: 1.0 for the same words in the same order. Both are normalised as ``judge_answer`` does,
    which stands in for the evaluation's PTB tokenizer (a Java program, too slow to start per answer)."""
    return float(Rouge().calc_score([normalize_answer(prediction)], [normalize_answer(truth)]))


def turn_answer(qa: QaAnswer, truth: str | None) -> TurnAnswer:
    """``qa`` checked against the ground truth. DriveLM's accuracy rule (exact match: yes/no, short
    and multiple-choice answers) gives right / wrong where it applies (``judge_answer``); a free-form
    truth, which DriveLM scores with language metrics instead, gets ROUGE-L."""
    if truth is None:
        return TurnAnswer(qa.model_name, qa, None)
    correct = judge_answer(qa.answer.text, truth)
    return TurnAnswer(qa.model_name, qa, correct, rouge_l(qa.answer.text, truth) if correct is None else None)


def _question_key(text: str) -> str:
    return " ".join(text.lower().split())


@dataclass(frozen=True, eq=False)
class SplitData:
    """The tables and the QA file a Backend serves."""

    dataset: NuScenes
    drivelm: DriveLMFile | None


def read_split(paths: DatasetPaths) -> SplitData:
    """Read and check the nuScenes tables and the DriveLM file; DataError naming the file and field."""
    dataset = NuScenes(paths.dataroot, paths.version)
    drivelm = load_drivelm(paths.drivelm) if paths.drivelm is not None else None
    return SplitData(dataset, drivelm)


# ---------------------------------------------------------------------------------------------


class Backend:
    """Shared by every tab of one server."""

    def __init__(
        self,
        dataset: NuScenes,
        drivelm: DriveLMFile | None,
        models: ModelSet,
        *,
        queue_size: int = 4,
        caches: CacheBudgets = DEFAULT_BUDGETS,
        max_new_tokens: int = 32,
        waiting_line: int = 16,
        limits: QaLimits | None = None,
        replay_config: ClosedLoopConfig = VIEWER_CONFIG,
    ) -> None:
        check_viewable(models)  # before the worker starts: ModelLoadError naming the checkpoint
        self.dataset = dataset
        self.models = models
        self.scenes: list[SceneInfo] = dataset.scenes()
        if not self.scenes:
            raise DataError(f"{dataset.table_dir}: the split has no scenes")
        self._scene_by_name = {s.name: s for s in self.scenes}
        self._samples_by_scene: dict[str, list[str]] = {}
        self.key_frames: dict[str, KeyFrame] = {}
        if drivelm is not None:
            for scene in drivelm.scenes.values():
                self.key_frames.update(scene.key_frames)
        # -- counterfactual probe: edited key frames are samples too, served before the tables
        self._lock = threading.Lock()
        self.world: GeneratedWorld | str = GeneratedWorld.open(dataset)  # str: why there is no world
        self._edited: OrderedDict[str, Sample] = OrderedDict()
        self._edit_dir = tempfile.TemporaryDirectory(prefix="bevlm-counterfactual-")
        self._edit_count = 0
        # --
        self.qa = QaService(
            models,
            self.sample,
            queue_size=queue_size,
            caches=caches,
            max_new_tokens=max_new_tokens,
            waiting_line=waiting_line,
            max_wait_s=ANSWER_TIMEOUT_S,
            limits=limits,
        )
        self._images: ByteLru[str, dict[str, np.ndarray]] = ByteLru(
            "image", caches.images_bytes, image_bytes
        )  # sample token -> its display-size images
        self.replay = ScenarioReplayer(models, replay_config)  # one scenario run at a time per server

    @classmethod
    def open(cls, paths: DatasetPaths, models: ModelSet, **kwargs) -> Backend:
        """Read the split and the QA file (DataError naming the file on bad data)."""
        split = read_split(paths)
        return cls(split.dataset, split.drivelm, models, **kwargs)

    @property
    def num_layers(self) -> int:
        return next(iter(self.models.models.values())).model.num_layers

    def scene_names(self) -> list[str]:
        return [s.name for s in self.scenes]

    def scene(self, name: str) -> SceneInfo:
        try:
            return self._scene_by_name[name]
        except KeyError:
            raise SessionError(
                f"no scene named {_shown(name)}; the split has {', '.join(self.scene_names())}"
            ) from None

    def scene_samples(self, scene: SceneInfo) -> list[str]:
        with self._lock:
            tokens = self._samples_by_scene.get(scene.token)
        if tokens is None:
            tokens = self.dataset.scene_samples(scene.token)
            with self._lock:
                self._samples_by_scene[scene.token] = tokens
        return tokens

    def shown_map(self, qa: QaAnswer, token_map: torch.Tensor) -> np.ndarray:
        """A token-grid map (h, w) of ``qa`` as the viewer shows it: on the BEV grid (rows, cols), each
        cell sharing its token's value as its sample's BEV features did (``carry_back``). Faithfulness
        keeps scoring the token-grid map: those are the cells the LLM read."""
        downsampler = self.models.models[qa.model_name].model.downsampler
        assert downsampler is not None  # check_viewable: the viewer shows BEV-token models only
        return downsampler.carry_back(token_map, qa.cell_weights).numpy().astype(np.float32)

    def sample(self, token: str) -> Sample:
        with self._lock:
            edited = self._edited.get(token)
        return edited if edited is not None else self.dataset.sample(token)

    def counterfactual_sample(self, sample: Sample, edit: Edit) -> tuple[Sample, str]:
        """``sample`` edited and re-rendered, registered under a token of its own (the worker encodes
        it like any key frame), and what was done. ProbeError before anything is rendered on bad input."""
        if isinstance(self.world, str):
            raise ProbeError(self.world)
        frame = self.world.frame(sample)
        edited = apply_edit(frame, sample, edit)
        with self._lock:
            self._edit_count += 1
            token = f"{sample.token}~edit{self._edit_count}"
        rendered = render_edited(edited, frame, sample, token, Path(self._edit_dir.name))
        with self._lock:
            self._edited[token] = rendered
            while len(self._edited) > MAX_EDITED_FRAMES:
                _, old = self._edited.popitem(last=False)
                for camera in old.cameras.values():
                    camera.image_path.unlink(missing_ok=True)
        return rendered, edited.description

    def key_frame(self, sample_token: str) -> KeyFrame | None:
        return self.key_frames.get(sample_token)

    def display_images(self, sample: Sample) -> dict[str, np.ndarray]:
        """The six camera images at DISPLAY_WIDTH, cached (treat as read-only)."""
        hit = self._images.get(sample.token)
        if hit is not None:
            return hit
        images = {}
        for camera in sample.camera_list():
            image = camera.load_image()
            h, w = image.shape[:2]
            if w > DISPLAY_WIDTH:
                size = (DISPLAY_WIDTH, max(1, round(h * DISPLAY_WIDTH / w)))
                image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            images[camera.name] = image
        self._images.put(sample.token, images)
        return images

    def new_session(self) -> Session:
        return Session(self)

    def close(self) -> None:
        self.qa.close()
        self._edit_dir.cleanup()


class Session:
    """One browser tab's state and actions."""

    def __init__(self, backend: Backend) -> None:
        self.backend = backend
        self.conversation = Conversation()
        self.choice = ModelChoice.DISTILLED
        self.ground = GroundMap.DIFFERENCE
        self.method = MapMethod.MEAN
        self.layers: tuple[int, int] = (0, backend.num_layers - 1)  # inclusive
        self.token: int | None = None
        self._scene: SceneInfo | None = None
        self._tokens: list[str] = []
        self._index = 0
        self._records: list[_TurnRecord] = []
        # The turn "Go to turn" brought back: its maps are shown on its key frame, over any later turn
        # there, until the next question or frame change.
        self._pinned: _TurnRecord | None = None
        self._asking = False
        self._lock = threading.RLock()
        # -- probes: the selected box and the counterfactual, both of the sample they were made on
        self._selected: tuple[str, str] | None = None  # (sample token, box token)
        self._probe: tuple[str, CounterfactualView] | None = None  # (original sample token, view)
        # -- closed-loop replay: the tab's last replay and the cancel of its run in progress
        self._replay: ScenarioReplay | None = None
        self._replay_cancel: threading.Event | None = None

    # -- navigation -----------------------------------------------------------------------------

    @property
    def scene(self) -> SceneInfo | None:
        return self._scene

    @property
    def index(self) -> int:
        return self._index

    @property
    def num_samples(self) -> int:
        return len(self._tokens)

    @property
    def sample_token(self) -> str | None:
        return self._tokens[self._index] if self._tokens else None

    def open_scene(self, name: str) -> SampleView:
        """Select a scene by name and show its first sample."""
        scene = self.backend.scene(name)
        tokens = self.backend.scene_samples(scene)
        if not tokens:
            raise SessionError(f"scene {name} has no samples")
        with self._lock:
            self._scene, self._tokens, self._index = scene, tokens, 0
            self.token, self._pinned = None, None
        return self.view()

    def select_sample(self, index: int) -> SampleView:
        """Show sample ``index`` (0-based) of the open scene."""
        with self._lock:
            if self._scene is None:
                raise SessionError("open a scene first")
            if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < len(self._tokens):
                raise SessionError(f"sample index {_shown(index)} is outside 0..{len(self._tokens) - 1}")
            self._index = index
            self.token, self._pinned = None, None
        return self.view()

    def view(self) -> SampleView:
        with self._lock:
            if self._scene is None:
                raise SessionError("open a scene first")
            scene, index, count, token = (
                self._scene,
                self._index,
                len(self._tokens),
                self._tokens[self._index],
            )
        sample = self.backend.sample(token)
        return SampleView(scene, index, count, sample, self.backend.display_images(sample))

    def encode_ahead(self) -> None:
        """Ask the worker to encode this sample and the next one for the chosen models while idle."""
        with self._lock:
            tokens = self._tokens[self._index : self._index + 2]
        if tokens:
            self.backend.qa.prefetch(self.choice.model_names, tokens)

    # -- settings -------------------------------------------------------------------------------

    def set_model_choice(self, choice: ModelChoice | str) -> None:
        self.choice = _enum(ModelChoice, choice, "model choice")
        self.token = None

    def set_ground(self, ground: GroundMap | str) -> None:
        self.ground = _enum(GroundMap, ground, "ground map")

    def set_method(self, method: MapMethod | str) -> None:
        self.method = _enum(MapMethod, method, "attribution method")

    def set_layers(self, first: int, last: int) -> None:
        """Layers first..last (inclusive, 0-based) for mean attention."""
        n = self.backend.num_layers
        if not (0 <= first <= last < n):
            raise SessionError(f"layer range {first}..{last} must lie within 0..{n - 1} with first <= last")
        self.layers = (int(first), int(last))

    def select_token(self, token: int | None) -> None:
        """Show one answer token's map (index into the answer), or None for the whole answer."""
        if token is None:
            self.token = None
            return
        tokens = self.answer_tokens()
        if not isinstance(token, int) or not 0 <= token < len(tokens):
            raise SessionError(f"answer token {_shown(token)} is outside 0..{len(tokens) - 1}")
        self.token = token

    def answer_tokens(self) -> list[str]:
        """Selectable tokens of the latest answer on this sample (position-wise for both models)."""
        record = self._current_record()
        if record is None:
            return []
        lists = [a.qa.answer.tokens for a in record.result.answers]
        n = min(len(t) for t in lists)
        if len(lists) == 1:
            return list(lists[0])
        return [" / ".join(t[i] for t in lists) for i in range(n)]

    # -- DriveLM --------------------------------------------------------------------------------

    def drivelm_questions(self) -> list[DriveLMQuestion]:
        """This key frame's DriveLM questions in DriveLM's category order (empty without a QA file)."""
        return self._drivelm_questions(self.sample_token)

    def ground_truth(self, question: str) -> DriveLMQuestion | None:
        """The shown key frame's DriveLM question matching ``question`` (case and spacing aside)."""
        return self._ground_truth(self.sample_token, question)

    def _drivelm_questions(self, sample_token: str | None) -> list[DriveLMQuestion]:
        frame = self.backend.key_frame(sample_token) if sample_token is not None else None
        if frame is None:
            return []
        return [
            DriveLMQuestion(c, item.question, item.answer) for c, item in frame.all_qa() if c in QA_CATEGORIES
        ]

    def _ground_truth(self, sample_token: str | None, question: str) -> DriveLMQuestion | None:
        # The question was cleaned to one line; the QA file's may hold newlines or control characters.
        key = _question_key(question)
        for q in self._drivelm_questions(sample_token):
            if _question_key(safe_text(q.question)) == key and q.answer is not None:
                return q
        return None

    # -- asking ---------------------------------------------------------------------------------

    def ask(
        self, question: str | bytes, progress: Progress | None = None, with_faithfulness: bool = True
    ) -> TurnResult:
        """Ask the chosen model(s) about the shown sample; blocks until answered. Never raises."""
        t0 = time.perf_counter()
        token = self.sample_token or ""
        try:
            text = clean_question(question)
        except QuestionError as e:
            return TurnResult(TurnStatus.INVALID, str(e), safe_text(str(question)[:200]), token)
        if not token:
            return TurnResult(TurnStatus.INVALID, "open a scene first", text, token)
        problem = ctag_problem(text, self.backend.sample(token))  # a c-tag naming no camera / pixel
        if problem is not None:
            return TurnResult(TurnStatus.INVALID, problem, text, token)
        with self._lock:
            if self._asking:
                return TurnResult(TurnStatus.BUSY, "still answering your previous question", text, token)
            self._asking = True
            names = self.choice.model_names
            scene_name = self._scene.name if self._scene else ""
            # The turn says which frame it was about: after a frame change it must not read as the new one's.
            where = (
                f"{scene_name} · key frame {self._tokens.index(token) + 1}" if token in self._tokens else ""
            )
        try:
            try:
                # A chat question waits in line rather than answering busy at once (fair under load).
                futures = self.backend.qa.ask_many(names, token, text, progress, with_faithfulness, wait=True)
            except QaBusy as e:
                return TurnResult(TurnStatus.BUSY, str(e), text, token)
            try:
                qas = [f.result(timeout=ANSWER_TIMEOUT_S) for f in futures]
            except Exception as e:
                log.exception("question failed")
                return TurnResult(TurnStatus.FAILED, f"the model failed: {_describe(e)}", text, token)
        finally:
            with self._lock:
                self._asking = False
        # The sample asked about, not the one shown now: the tab may have moved on while the model worked.
        gt = self._ground_truth(token, text)
        truth = gt.answer if gt is not None else None
        answers = tuple(turn_answer(qa, truth) for qa in qas)
        seconds = time.perf_counter() - t0
        result = TurnResult(
            TurnStatus.OK, f"answered in {seconds:.1f} s", text, token, answers, truth, seconds
        )
        with self._lock:
            record = _TurnRecord(
                result=result,
                scene_name=scene_name,
                whole_maps={
                    a.model_name: self.backend.shown_map(a.qa, a.qa.attention.whole) for a in answers
                },
                turn_index=len(self.conversation.turns),
            )
            for a in answers:
                if a.qa.faithfulness is not None:
                    record.faith[self._default_faith_key(a.model_name)] = a.qa.faithfulness.score
            self._records.append(record)
            self._pinned = None
            for old in self._records[:-MAX_LIVE_TURNS]:
                if old.live:  # the attention tensors are most of a turn's memory (MBs with SmolLM2)
                    old.live, old.maps, old.result = False, {}, _without_attention(old.result)
            self.token = None
            self.conversation.add(
                Turn(
                    question=text,
                    sample_token=token,
                    where=where,
                    replies=tuple(
                        ModelReply(
                            a.model_name,
                            a.text or "(no answer)",
                            a.correct,
                            a.qa.faithfulness.score if a.qa.faithfulness is not None else None,
                            a.rouge_l,
                        )
                        for a in answers
                    ),
                    ground_truth=truth,
                )
            )
        return result

    def turn_options(self) -> list[str]:
        """One label per asked turn, newest first, numbered as asked: "3. scene-0001 · key frame 4: Is …"."""
        with self._lock:
            turns = [(r.turn_index, self.conversation.turns[r.turn_index]) for r in self._records]
        labels = []
        for index, turn in reversed(turns):
            question = " ".join(safe_text(turn.question).split())
            short = question if len(question) <= TURN_LABEL_CHARS else question[: TURN_LABEL_CHARS - 1] + "…"
            labels.append(f"{index + 1}. {turn.where}: {short}")
        return labels

    def go_to_turn(self, number: int) -> SampleView:
        """Show the key frame turn ``number`` (1-based, as :meth:`turn_options` numbers it) was asked
        about, with that turn's maps (its attention is gone once it is older than MAX_LIVE_TURNS)."""
        with self._lock:
            record = next((r for r in self._records if r.turn_index == number - 1), None)
        if record is None:
            raise SessionError(f"there is no turn {_shown(number)} in this tab")
        scene = self.backend.scene(record.scene_name)
        tokens = self.backend.scene_samples(scene)
        token = record.result.sample_token
        if token not in tokens:
            raise SessionError(f"turn {number}'s key frame is no longer in scene {record.scene_name}")
        self.open_scene(record.scene_name)
        view = self.select_sample(tokens.index(token))
        with self._lock:
            self._pinned = record
        return view

    @property
    def last_turn(self) -> TurnResult | None:
        with self._lock:
            return self._records[-1].result if self._records else None

    def conversation_markdown(self, pending: str | None = None, newest_first: bool = False) -> str:
        """The chat as markdown; ``newest_first`` puts the latest turn right under the question box."""
        with self._lock:
            if not newest_first:
                return self.conversation.to_markdown(pending)
            return Conversation(turns=list(reversed(self.conversation.turns))).to_markdown(pending)

    # -- where it looked ------------------------------------------------------------------------

    def _current_record(self) -> _TurnRecord | None:
        """The turn brought back by :meth:`go_to_turn`, else the latest turn asked about the shown sample
        (maps of other samples do not apply here)."""
        token = self.sample_token
        with self._lock:
            pinned = self._pinned
            if pinned is not None and pinned.result.sample_token == token:
                return pinned if pinned.live else None
            for record in reversed(self._records):
                if record.result.sample_token == token:
                    return record if record.live else None
        return None

    def has_heatmap(self) -> bool:
        return self._current_record() is not None

    def heatmap(
        self,
        model_name: str | None = None,
        method: MapMethod | None = None,
        token: int | None | str = "selected",
        layers: tuple[int, int] | None = None,
        with_faithfulness: bool = True,
    ) -> HeatmapView | None:
        """Where ``model_name`` (default: the chosen model, distilled for both) looked for the latest
        answer on this sample, or None when nothing was asked here or ``model_name`` did not answer
        that turn (a refresh started for an earlier turn, overtaken by a newer one). Blocks while the
        worker computes rollout / relevancy / faithfulness the first time; cached per turn after that."""
        record = self._current_record()
        if record is None:
            return None
        if model_name is not None and model_name not in (a.model_name for a in record.result.answers):
            return None
        return self._heatmap(record, model_name, method, token, layers, with_faithfulness)

    def _heatmap(
        self,
        record: _TurnRecord,
        model_name: str | None,
        method: MapMethod | None,
        token: int | None | str,
        layers: tuple[int, int] | None,
        with_faithfulness: bool,
    ) -> HeatmapView:
        """:meth:`heatmap` of one turn: the views of one refresh read the same turn, though a newer
        answer may replace the current one meanwhile."""
        method = self.method if method is None else method
        token = self.token if token == "selected" else token
        first, last = self.layers if layers is None else layers
        names = [a.model_name for a in record.result.answers]
        name = model_name or (
            DISTILLED if DISTILLED in names and self.choice is ModelChoice.BOTH else names[0]
        )
        turn_answer = record.result.answer(name)
        qa = turn_answer.qa
        if token is not None and not 0 <= token < len(qa.answer.tokens):
            raise SessionError(
                f"answer token {token} is outside this answer's {len(qa.answer.tokens)} tokens"
            )
        n_layers = self.backend.num_layers
        layer_range = range(first, last + 1) if method is MapMethod.MEAN else range(n_layers)
        amap = self._attribution(record, qa, method, token is not None, layer_range)
        if token is None:
            bev = amap.whole
            share = float(amap.whole_bev_share)
        else:
            if amap.per_token is None or amap.per_token_bev_share is None:
                raise SessionError(f"{method.value} has no per-token maps")
            bev = amap.per_token[token]
            share = float(amap.per_token_bev_share[token])
        faith = self._faithfulness(record, qa, method, token, layer_range, bev) if with_faithfulness else None
        vm = self.backend.models.models[name]
        sample = self.backend.sample(record.result.sample_token)
        return HeatmapView(
            model_name=name,
            method=method,
            token=token,
            token_text=qa.answer.tokens[token] if token is not None else None,
            layers=layer_range,
            bev_map=self.backend.shown_map(qa, bev),
            grid=vm.bev_grid,
            faithfulness=faith,
            bev_share=share,
            boxes=tuple(sample.boxes),
            sectors=view_sectors(sample),
            named=tagged_boxes(self._tag_links(record), sample.boxes),
            question=record.result.question,
        )

    def compare(self, with_faithfulness: bool = True) -> CompareView | None:
        """Both models' maps for the latest two-model answer on this sample, and their difference."""
        record = self._current_record()
        return None if record is None else self._compare(record, with_faithfulness)

    def _compare(self, record: _TurnRecord, with_faithfulness: bool) -> CompareView | None:
        if len(record.result.answers) < 2:
            return None
        base = self._heatmap(record, BASELINE, None, "selected", None, with_faithfulness)
        dist = self._heatmap(record, DISTILLED, None, "selected", None, with_faithfulness)
        diff = difference_map(dist.bev_map, base.bev_map)
        return CompareView(base, dist, diff, shared_scale(base.bev_map, dist.bev_map), symmetric_scale(diff))

    def display_map(self) -> DisplayMap | None:
        """The map for the ground texture and the camera overlays, per the model choice and ground map."""
        record = self._current_record()
        if record is None:
            return None
        if len(record.result.answers) >= 2:
            view = self._compare(record, with_faithfulness=False)
            assert view is not None
            if self.ground is GroundMap.DIFFERENCE:
                return DisplayMap(
                    view.difference, view.distilled.grid, view.diff_scale, DIVERGING, "distilled − baseline"
                )
            chosen = view.baseline if self.ground is GroundMap.BASELINE else view.distilled
            return DisplayMap(chosen.bev_map, chosen.grid, view.scale, TURBO, chosen.model_name)
        single = self._heatmap(record, None, None, "selected", None, with_faithfulness=False)
        return DisplayMap(single.bev_map, single.grid, ColorScale(0.0, 1.0), TURBO, single.model_name)

    def _attribution(
        self, record: _TurnRecord, qa: QaAnswer, method: MapMethod, per_token: bool, layers: range
    ) -> AttributionMap:
        if method is MapMethod.MEAN:
            if layers == range(self.backend.num_layers):
                return qa.attention
            return QaService.mean_map(qa, layers)
        # Rollout always gives per-token maps; relevancy needs one backward pass per token for them.
        key = (qa.model_name, method, per_token and method is MapMethod.RELEVANCY)
        hit = record.maps.get(key)
        if hit is None:
            hit = _wait(lambda: self.backend.qa.attribute(qa, method, per_token=key[2]))
            record.maps[key] = hit
        return hit

    def _faithfulness(
        self,
        record: _TurnRecord,
        qa: QaAnswer,
        method: MapMethod,
        token: int | None,
        layers: range,
        bev: torch.Tensor,
    ) -> float | None:
        if not qa.answer.token_ids:
            return None
        key = (qa.model_name, method, token, layers.start, layers.stop)
        if key not in record.faith:
            score = _wait(lambda: self.backend.qa.faithfulness(qa, bev, upto_token=token)).score
            with self._lock:
                record.faith[key] = score
                if key == self._default_faith_key(qa.model_name):  # the chat shows this one
                    self._set_reply_faithfulness(record, qa.model_name, score)
        return record.faith[key]

    def _default_faith_key(self, model_name: str) -> tuple:
        """The key of the whole-answer mean-attention map over all layers: the chat's score."""
        return (model_name, MapMethod.MEAN, None, 0, self.backend.num_layers)

    def _set_reply_faithfulness(self, record: _TurnRecord, model_name: str, score: float) -> None:
        turn = self.conversation.turns[record.turn_index]
        replies = tuple(
            dataclasses.replace(r, faithfulness=score) if r.model_name == model_name else r
            for r in turn.replies
        )
        self.conversation.turns[record.turn_index] = dataclasses.replace(turn, replies=replies)

    # -- pictures and report --------------------------------------------------------------------

    def camera_images(self, show_boxes: bool = True, show_heatmap: bool = True) -> dict[str, np.ndarray]:
        """The six display images with the boxes and the display map drawn on."""
        view = self.view()
        shown = self.display_map() if show_heatmap else None
        images = overlay_sample(
            view.sample,
            view.images,
            show_boxes=show_boxes,
            bev_map=None if shown is None else shown.bev_map,
            grid=None if shown is None else shown.grid,
            scale=None if shown is None else shown.scale,
            cmap=TURBO if shown is None else shown.cmap,
        )
        return self._probe_overlays(view.sample, images)

    def camera_mosaic(self, show_boxes: bool = True, show_heatmap: bool = True) -> np.ndarray:
        """(2h + gap, 3w + 2 gap, 3) mosaic in the nuScenes layout."""
        return camera_mosaic(self.camera_images(show_boxes, show_heatmap))

    def export_report(self) -> str:
        """A self-contained HTML report of this tab's questions (images, BEV maps, answers, and what
        reproduces them). SessionError before any question: an empty page would only puzzle."""
        with self._lock:
            records = list(self._records)
        if not records:
            raise SessionError("Nothing to export yet: ask a question first.")
        # The maps kept for every turn (``whole_maps``) and the chat's faithfulness score are both of
        # the whole answer's mean attention over all layers, whatever the panel shows now.
        source = MapSource(MapMethod.MEAN, token=None, layers=range(self.backend.num_layers))
        models = self.backend.models.models
        entries = []
        for record in records:
            result = record.result
            sample = self.backend.sample(result.sample_token)
            images = self.backend.display_images(sample)
            single = len(result.answers) == 1
            grid = self.backend.models.models[result.answers[0].model_name].bev_grid
            overlays = overlay_sample(
                sample,
                images,
                bev_map=record.whole_maps[result.answers[0].model_name] if single else None,
                grid=grid,
                scale=ColorScale(0.0, 1.0),
            )
            answers = tuple(
                ModelAnswer(
                    model_name=a.model_name,
                    answer=a.text or "(no answer)",
                    bev_map=record.whole_maps[a.model_name],
                    correct=a.correct,
                    faithfulness=record.faith.get(self._default_faith_key(a.model_name)),
                    rouge_l=a.rouge_l,
                    checkpoint=str(models[a.model_name].source),
                )
                for a in result.answers
            )
            # Numbered as the chat's "key frame N" tag; a turn is always asked on a sample of its scene.
            scene_tokens = self.backend.scene_samples(self.backend.scene(record.scene_name))
            key_frame = KeyFramePosition(scene_tokens.index(result.sample_token) + 1, len(scene_tokens))
            entries.append(
                ReportEntry(
                    question=result.question,
                    scene_name=record.scene_name,
                    sample_token=result.sample_token,
                    camera_images=overlays,
                    answers=answers,
                    ground_truth=result.ground_truth,
                    bev_extent=grid,
                    boxes=tuple(sample.boxes),
                    named=tagged_boxes(self._tag_links(record), sample.boxes),
                    key_frame=key_frame,
                    map_source=source,
                )
            )
        return build_report(entries)  # stamped with the time of export

    # -- probes: selected object, counterfactual, c-tags -----------------------------------------

    def select_box(self, box_token: str | None) -> Box3D | None:
        """Select a box of the shown sample (None: clear); it is what the probes act on."""
        token = self.sample_token
        if box_token is None or token is None:
            self._selected = None
            return None
        box = next((b for b in self.backend.sample(token).boxes if b.token == box_token), None)
        if box is None:
            raise SessionError("that object is not in the shown key frame; click one of its boxes")
        self._selected = (token, box_token)
        return box

    @property
    def selected_box(self) -> Box3D | None:
        """The selected box when it belongs to the shown sample."""
        selected, token = self._selected, self.sample_token
        if selected is None or selected[0] != token:
            return None
        return next((b for b in self.backend.sample(token).boxes if b.token == selected[1]), None)

    def probe_unavailable(self) -> str | None:
        """Why the counterfactual probe is off (a recorded dataroot), or None when it works."""
        world = self.backend.world
        return world if isinstance(world, str) else None

    @property
    def counterfactual_view(self) -> CounterfactualView | None:
        """The counterfactual of the shown sample, until Restore or a new edit."""
        probe = self._probe
        return probe[1] if probe is not None and probe[0] == self.sample_token else None

    def counterfactual(self, edit: Edit, progress: Progress | None = None) -> CounterfactualView:
        """Edit the shown key frame's world, re-render its cameras, re-encode it and re-ask the last
        question of this key frame to the model(s) that answered it. Bad input: SessionError, and
        nothing changes."""
        unavailable = self.probe_unavailable()
        if unavailable is not None:
            raise SessionError(unavailable)
        record = self._current_record()
        if record is None:
            raise SessionError(
                "ask a question about this key frame first: the probe re-asks it after the edit"
            )
        t0 = time.perf_counter()
        original = self.backend.sample(record.result.sample_token)
        with self._lock:
            if self._asking:
                raise SessionError("still answering your previous question")
            self._asking = True
        try:
            try:
                _progress(progress, "re-rendering the six cameras…")
                edited, description = self.backend.counterfactual_sample(original, edit)
            except ProbeError as e:
                raise SessionError(str(e)) from None
            render_s = time.perf_counter() - t0
            names = [a.model_name for a in record.result.answers]
            question = record.result.question
            try:
                futures = self.backend.qa.ask_many(names, edited.token, question, progress, False, wait=True)
                qas = [f.result(timeout=ANSWER_TIMEOUT_S) for f in futures]
            except (QaBusy, QaRefused) as e:
                raise SessionError(str(e)) from e
            except Exception as e:
                log.exception("counterfactual question failed")
                raise SessionError(f"the model failed: {_describe(e)}") from e
        finally:
            with self._lock:
                self._asking = False
        answers = tuple(
            ProbeAnswer(
                model_name=qa.model_name,
                before=record.result.answer(qa.model_name).text or "(no answer)",
                after=qa.answer.text or "(no answer)",
                before_map=record.whole_maps[qa.model_name],
                after_map=(after := self.backend.shown_map(qa, qa.attention.whole)),
                difference=after - record.whole_maps[qa.model_name],
            )
            for qa in qas
        )
        view = CounterfactualView(
            edit=edit,
            description=description,
            question=question,
            sample=edited,
            original_boxes=tuple(original.boxes),
            images=self.backend.display_images(edited),
            answers=answers,
            grid=self.backend.models.models[names[0]].bev_grid,
            scale=shared_scale(*(m for a in answers for m in (a.before_map, a.after_map))),
            diff_scale=symmetric_scale(*(a.difference for a in answers)),
            render_s=render_s,
            answer_s=time.perf_counter() - t0 - render_s,
            seconds=time.perf_counter() - t0,
        )
        self._probe = (original.token, view)
        return view

    def restore(self) -> None:
        """Undo the counterfactual: the shown key frame is the recorded one again."""
        self._probe = None

    def ask_about(
        self, box_token: str | None = None, template: int = 0, progress: Progress | None = None
    ) -> TurnResult:
        """Ask a DriveLM-style question about a box (default: the selected one) by its c-tag."""
        token = self.sample_token
        box_token = box_token if box_token is not None else (self._selected[1] if self._selected else None)
        if token is None or box_token is None:
            return TurnResult(TurnStatus.INVALID, "click a box in the 3D view first", "", token or "")
        sample = self.backend.sample(token)
        box = next((b for b in sample.boxes if b.token == box_token), None)
        if box is None:
            return TurnResult(TurnStatus.INVALID, "that object is not in the shown key frame", "", token)
        try:
            tag = box_tag(sample, box)
        except ProbeError as e:
            return TurnResult(TurnStatus.INVALID, str(e), "", token)
        self._selected = (token, box_token)
        return self.ask(object_question(template, tag), progress=progress, with_faithfulness=False)

    def ctags(self) -> list[TagLink]:
        """The c-tags of the latest turn on the shown sample (question, answers, ground truth), each
        linked to the box it names."""
        record = self._current_record()
        return [] if record is None else self._tag_links(record)

    def _tag_links(self, record: _TurnRecord) -> list[TagLink]:
        """The c-tags of ``record``'s question, answers and ground truth, linked to its key frame's boxes."""
        result = record.result
        texts = [("question", result.question)] + [(a.model_name, a.text) for a in result.answers]
        if result.ground_truth:
            texts.append(("ground truth", result.ground_truth))
        return link_tags(texts, self.backend.sample(result.sample_token))

    def box_at_pixel(self, camera_name: str, u: float, v: float) -> Box3D | None:
        """The nearest box the ray through pixel (u, v) of a camera (dataset size) hits, or None."""
        sample = self.backend.sample(self.sample_token or "")
        camera = sample.cameras.get(camera_name)
        if camera is None:
            raise SessionError(f"no camera named {_shown(camera_name)}")
        origin, direction = pixel_ray_ego(camera, u, v)
        index = pick_box(sample.boxes, origin, direction)
        return None if index is None else sample.boxes[index]

    def _probe_overlays(self, sample: Sample, images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The selected box in yellow and the c-tags of the latest turn drawn on their cameras."""
        selected = self.selected_box
        if selected is not None:
            images = draw_highlight(images, sample, selected)
        links = self.ctags()
        return (
            draw_tags(images, sample, links, selected.token if selected is not None else None)
            if links
            else images
        )

    # -- closed-loop replay ------------------------------------------------------------------------

    def replay_unavailable(self) -> str | None:
        """Why no scenario can be replayed (a checkpoint without a planner), or None."""
        return self.backend.replay.unavailable()

    @property
    def scenario_replay(self) -> ScenarioReplay | None:
        """This tab's last finished replay."""
        return self._replay

    def run_scenario(
        self, kind: object, variant: object, seed: object, progress: Progress | None = None
    ) -> ScenarioReplay | None:
        """Both models drive the scenario (cached: a second look is instant); None when Cancel stopped
        it. SessionError on bad input or while another scenario runs, and nothing changes."""
        try:
            key = ScenarioKey.parse(kind, variant, seed)
        except ReplayError as e:
            raise SessionError(str(e)) from None
        cancel = threading.Event()
        with self._lock:
            if self._replay_cancel is not None:
                raise SessionError("this tab is already running a scenario; wait for it or press Cancel")
            self._replay_cancel = cancel
        try:
            replay = self.backend.replay.run(key, cancel, progress)
        except ReplayError as e:
            raise SessionError(str(e)) from None
        except ReplayCancelled:
            return None
        except Exception as e:  # a model or renderer failure: say so in the panel, keep the server up
            log.exception("scenario replay failed")
            raise SessionError(f"the replay failed: {_describe(e)}") from e
        finally:
            with self._lock:
                self._replay_cancel = None
        self._replay = replay
        return replay

    def cancel_scenario(self) -> bool:
        """Stop this tab's run at its next planning step; False when none is running."""
        cancel = self._replay_cancel
        if cancel is None:
            return False
        cancel.set()
        return True


def _enum(kind: type[enum.Enum], value: object, what: str):
    if isinstance(value, kind):
        return value
    try:
        return kind(value)
    except ValueError:
        choices = [m.value for m in kind]
        raise SessionError(f"unknown {what} {_shown(value)}; choose one of {choices}") from None


def _wait(submit: Callable[[], Future]):
    """Submit a worker job and wait for it; busy, refused and model failures become SessionErrors."""
    try:
        future = submit()
    except (QaBusy, QaRefused) as e:
        raise SessionError(str(e)) from e
    try:
        return future.result(timeout=ANSWER_TIMEOUT_S)
    except Exception as e:
        log.exception("model job failed")
        raise SessionError(f"the model failed: {_describe(e)}") from e


def _without_attention(result: TurnResult) -> TurnResult:
    """``result`` without the per-token attention tensors (the whole-answer map stays)."""
    answers = tuple(
        dataclasses.replace(
            a,
            qa=dataclasses.replace(
                a.qa,
                answer=dataclasses.replace(a.qa.answer, attention=None),
                attention=dataclasses.replace(a.qa.attention, per_token=None, per_token_bev_share=None),
            ),
        )
        for a in result.answers
    )
    return dataclasses.replace(result, answers=answers)


def _progress(progress: Progress | None, text: str) -> None:
    if progress is not None:
        progress(text)


def _shown(value: object, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters, for messages that echo user input."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _describe(error: BaseException) -> str:
    text = str(error).strip() or type(error).__name__
    return text.splitlines()[0][:300]


def image_bytes(images: Mapping[str, np.ndarray]) -> int:
    """Bytes of one sample's cached camera images."""
    return sum(image.nbytes for image in images.values())

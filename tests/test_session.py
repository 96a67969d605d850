"""The viewer's backend API, headless, on a tiny split with the tiny LLM: open, switch, ask, maps,
compare, export, per-tab isolation, the busy queue, and the model loading fallbacks."""

from __future__ import annotations

import html.parser
import json
import math
import re
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from app.cache import DEFAULT_BUDGETS, CacheBudgets
from app.chat import MAP_EXPLAINS, faithfulness_words
from app.config import DatasetPaths, resolve_dataset
from app.models import BASELINE, DISTILLED, ModelLoadError, load_models
from app.qa import QaBusy, QaLimits
from app.session import (
    Backend,
    GroundMap,
    ModelChoice,
    Session,
    SessionError,
    TurnResult,
    TurnStatus,
    judge_answer,
    normalize_answer,
)
from model.assemble import build_bevlm
from model.bev.planner import PlannerConfig, PlannerHead
from model.data.drivelm import DriveLMFile, KeyFrame, QAItem, SceneQA, save_drivelm
from model.data.geometry import make_transform, rot_z, transform_points
from model.data.nuscenes import NuScenesBuilder
from model.data.rig import make_rig
from model.lm.attribution import MapMethod
from model.lm.checkpoint import save_checkpoint
from model.lm.llm import TinySpec, load_llm
from model.train.config import tiny_preset

VERSION = "v1.0-viewertest"
SCALE = 0.1  # 160 x 90 images
YES_NO_Q = "Are there moving cars to the front of the ego car?"
SHORT_Q = "How many cars are there?"
LONG_Q = "Predict the behavior of the ego vehicle."


@dataclass(frozen=True)
class TinySplit:
    paths: DatasetPaths
    scene_names: list[str]
    samples: list[list[str]]  # per scene, in time order


def write_tiny_checkpoint(out: Path, seed: int = 0, planner: bool = False) -> Path:
    """A seeded-random checkpoint the tiny LLM (what ``--llm tiny`` loads) can serve; with ``planner``
    it also carries a planning head, as a plan-stage artifact (the shipped checkpoints) does."""
    llm = load_llm(TinySpec())
    config = tiny_preset().model
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = build_bevlm(config, llm)
        modules = dict(model.trainable_modules())
        saved: dict = {"model": config}
        if planner:
            planner_config = PlannerConfig(in_channels=config.encoder.embed_dim)
            modules["planner"] = PlannerHead(planner_config)
            saved["plan"] = {"planner": planner_config}
    return save_checkpoint(out, modules, config=saved, llm=llm)


def write_tiny_split(root: Path, scenes: int = 2, samples_per_scene: int = 3) -> TinySplit:
    """A nuScenes-format split with textured 160x90 images, a few boxes per sample and a DriveLM file
    with a yes/no, a short and a long question per key frame."""
    rig = make_rig(SCALE)
    builder = NuScenesBuilder(VERSION, "viewer-test")
    log = builder.add_log("singapore-onenorth")
    builder.add_map([log], filename="maps/none.png")
    calib = {name: builder.add_calibration(name, cam.T_ego_from_cam, cam.K) for name, cam in rig.items()}
    rng = np.random.default_rng(0)
    names, tokens = [], []
    for s in range(scenes):
        name = f"scene-{s + 1:04d}"
        scene = builder.add_scene(name, f"test scene {s}", log)
        names.append(name)
        scene_tokens = []
        for k in range(samples_per_scene):
            files = {}
            for cam_name, cam in rig.items():
                rel = f"samples/{cam_name}/s{s}_{k}.jpg"
                (root / rel).parent.mkdir(parents=True, exist_ok=True)
                image = rng.integers(0, 255, (cam.height, cam.width, 3), dtype=np.uint8)
                cv2.imwrite(str(root / rel), image)
                files[cam_name] = (rel, calib[cam_name], cam.width, cam.height)
            T = make_transform(rot_z(0.1 * k), (10.0 * s + 2.0 * k, 0.0, 0.0))
            token = builder.add_sample(scene, 1_000_000 * (s + 1) * 10 + 500_000 * k, T, files)
            scene_tokens.append(token)
            for j, (x, y) in enumerate([(12.0, -3.0), (-8.0, 5.0), (20.0, 10.0)]):
                center = transform_points(T, np.array([[x, y, 0.8]]))[0]
                builder.add_annotation(
                    token, f"car{j}", "vehicle.car", center, (4.5, 1.9, 1.6), 0.1 * k + 0.3 * j,
                    ("vehicle.moving",), 4, 50,
                )  # fmt: skip
        tokens.append(scene_tokens)
    builder.write(root)
    scene_tokens_by_name = {}
    for row in json.loads((root / VERSION / "scene.json").read_text()):
        scene_tokens_by_name[row["name"]] = row["token"]
    qa_scenes = {}
    for name, scene_samples in zip(names, tokens, strict=True):
        frames = {
            t: KeyFrame(
                key_object_infos={},
                qa={
                    "perception": (QAItem(YES_NO_Q, "Yes."), QAItem(SHORT_Q, "Three.")),
                    "prediction": (),
                    "planning": (),
                    "behavior": (
                        QAItem(
                            LONG_Q, "The ego vehicle is going straight. The ego vehicle is driving slowly."
                        ),
                    ),
                },
                image_paths={},
            )
            for t in scene_samples
        }
        qa_scenes[scene_tokens_by_name[name]] = SceneQA(scene_description=f"{name}", key_frames=frames)
    save_drivelm(DriveLMFile(scenes=qa_scenes), root / "drivelm_viewertest.json")
    return TinySplit(resolve_dataset(root, None, None), names, tokens)


def make_backend(
    split: TinySplit,
    llm=None,
    queue_size: int = 4,
    checkpoints: dict | None = None,
    waiting_line: int = 16,
    limits: QaLimits | None = None,
    caches: CacheBudgets = DEFAULT_BUDGETS,
) -> Backend:
    llm = llm if llm is not None else load_llm(TinySpec())
    root = split.paths.dataroot
    if checkpoints is None:  # two seeds, so that the compare view is not trivially all zeros
        checkpoints = {}
        for seed, name in enumerate((BASELINE, DISTILLED)):
            directory = root.parent / f"{root.name}-ckpt-{name}"  # beside the split, not in it
            checkpoints[name] = directory if directory.exists() else write_tiny_checkpoint(directory, seed)
    models = load_models(llm, checkpoints)
    return Backend.open(
        split.paths,
        models,
        queue_size=queue_size,
        max_new_tokens=6,
        waiting_line=waiting_line,
        limits=limits,
        caches=caches,
    )


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> TinySplit:
    return write_tiny_split(tmp_path_factory.mktemp("viewer_split"))


@pytest.fixture(scope="module")
def llm():
    return load_llm(TinySpec())


@pytest.fixture(scope="module")
def backend(split, llm) -> Iterator[Backend]:
    b = make_backend(split, llm)
    yield b
    b.close()


# ---------------------------------------------------------------------------------------------


def test_dataset_is_found_and_bad_paths_are_named(split, tmp_path):
    assert split.paths.version == VERSION
    assert split.paths.drivelm is not None and split.paths.drivelm.name == "drivelm_viewertest.json"
    from app.config import ConfigError

    with pytest.raises(ConfigError, match="--dataroot"):
        resolve_dataset(tmp_path / "nope", None, None)
    with pytest.raises(ConfigError, match="--version v9"):
        resolve_dataset(split.paths.dataroot, "v9", None)
    with pytest.raises(ConfigError, match="--drivelm"):
        resolve_dataset(split.paths.dataroot, None, tmp_path / "missing.json")


def test_two_checkpoints_share_one_llm(backend):
    models = backend.models.models
    assert list(models) == [BASELINE, DISTILLED]
    assert models[BASELINE].model.llm is models[DISTILLED].model.llm  # one frozen LLM in memory
    # Two seeds: the two models differ from each other (else the compare view would be all zeros).
    p_base = models[BASELINE].model.projector.fc1.weight
    p_dist = models[DISTILLED].model.projector.fc1.weight
    assert not torch.equal(p_base, p_dist)


def test_checkpoints_load_and_bad_ones_are_refused(split, llm, tmp_path):
    config = tiny_preset().model
    torch.manual_seed(5)
    trained = build_bevlm(config, llm)
    save_checkpoint(tmp_path / "ckpt", trained.trainable_modules(), config={"model": config}, llm=llm)
    models = load_models(llm, {BASELINE: tmp_path / "ckpt"})
    assert torch.equal(models.models[BASELINE].model.projector.fc1.weight, trained.projector.fc1.weight)
    # A missing checkpoint is refused, never replaced by random weights.
    with pytest.raises(ModelLoadError, match="--distilled .*no such checkpoint"):
        load_models(llm, {BASELINE: tmp_path / "ckpt", DISTILLED: tmp_path / "typo"})
    other = load_llm(TinySpec(seed=1))
    with pytest.raises(ModelLoadError, match="--baseline .*trained with LLM"):
        load_models(other, {BASELINE: tmp_path / "ckpt"})


def test_open_scene_and_switch_samples(backend, split):
    session = backend.new_session()
    with pytest.raises(SessionError, match="open a scene first"):
        session.select_sample(0)
    view = session.open_scene(split.scene_names[1])
    assert view.index == 0 and view.count == 3 and view.token == split.samples[1][0]
    assert set(view.images) == set(view.sample.cameras) and len(view.images) == 6
    assert view.images["CAM_FRONT"].shape == (90, 160, 3)
    view = session.select_sample(2)
    assert view.token == split.samples[1][2]
    with pytest.raises(SessionError, match="outside 0..2"):
        session.select_sample(3)
    with pytest.raises(SessionError, match="no scene named"):
        session.open_scene("scene-9999")
    assert [q.question for q in session.drivelm_questions()] == [YES_NO_Q, SHORT_Q, LONG_Q]
    mosaic = session.camera_mosaic()
    assert mosaic.shape == (2 * 90 + 4, 3 * 160 + 8, 3)


def test_ask_gives_answer_heatmap_and_ground_truth(backend, split):
    session = backend.new_session()
    session.open_scene(split.scene_names[0])
    session.set_model_choice(ModelChoice.DISTILLED)
    stages: list[str] = []
    result = session.ask("  " + YES_NO_Q.upper() + " ", progress=stages.append)
    assert result.ok, result.message
    assert result.ground_truth == "Yes." and len(result.answers) == 1
    answer = result.answers[0]
    assert answer.model_name == DISTILLED
    assert answer.correct == judge_answer(answer.text, "Yes.")
    att = answer.qa.answer.attention
    assert att is not None and att.shape[0] == len(answer.qa.answer.token_ids)
    assert tuple(att.shape[1:]) == (backend.num_layers, 4, 4, 4)  # tiny LLM: 2 layers, 4 heads; 4x4 tokens
    assert any("encoding" in s for s in stages) and any("answering" in s for s in stages)

    heat = session.heatmap()
    # Shown on the BEV grid (8x8), carried back from the 4x4 tokens: the peak stays in the peak token's
    # 2x2 window, and each window's top cell keeps its token's value.
    assert heat is not None and heat.bev_map.shape == (8, 8)
    assert heat.grid == backend.models.models[DISTILLED].bev_grid
    assert np.isfinite(heat.bev_map).all() and heat.bev_map.min() >= 0.0 and heat.bev_map.max() <= 1.0
    tokens = answer.qa.attention.whole.numpy()  # (4, 4)
    peak_row, peak_col = np.unravel_index(int(heat.bev_map.argmax()), heat.bev_map.shape)
    assert tokens[peak_row // 2, peak_col // 2] == tokens.max()
    windows = heat.bev_map.reshape(4, 2, 4, 2).max(axis=(1, 3))
    np.testing.assert_allclose(windows, tokens, rtol=1e-6)
    assert heat.faithfulness is not None and math.isfinite(heat.faithfulness)
    # Follow-up on the same sample reuses the cached prefix: no encoding stage this time.
    stages.clear()
    follow = session.ask("Is there a pedestrian?", progress=stages.append)
    assert follow.ok and follow.ground_truth is None and follow.answers[0].correct is None
    assert not any("encoding" in s for s in stages) and follow.answers[0].qa.encode_s == 0.0
    md = session.conversation_markdown()
    assert "Is there a pedestrian?" in md and "ground truth" in md


def test_faithfulness_can_follow_the_answer(backend, split):
    session = backend.new_session()
    session.open_scene(split.scene_names[0])
    result = session.ask("Where is the truck?", with_faithfulness=False)
    assert result.ok and result.answers[0].qa.faithfulness is None
    assert MAP_EXPLAINS not in session.conversation_markdown()
    assert session.heatmap(with_faithfulness=False).faithfulness is None
    score = session.heatmap().faithfulness  # computed in the worker now, then cached
    assert score is not None and faithfulness_words(score) in session.conversation_markdown()


def test_token_layer_and_method_maps(backend, split):
    session = backend.new_session()
    session.open_scene(split.scene_names[0])
    assert session.heatmap() is None  # nothing asked on this sample yet in this tab
    result = session.ask("What is in front of the ego car?")
    assert result.ok
    n_tokens = len(result.answers[0].qa.answer.tokens)
    assert n_tokens >= 1
    session.select_token(0)
    token_map = session.heatmap()
    assert token_map.token == 0 and token_map.token_text == result.answers[0].qa.answer.tokens[0]
    with pytest.raises(SessionError, match="answer token"):
        session.select_token(n_tokens)
    session.select_token(None)
    session.set_layers(1, 1)
    top = session.heatmap()
    session.set_layers(0, 1)
    both = session.heatmap()
    assert top.layers == range(1, 2) and both.layers == range(0, 2)
    with pytest.raises(SessionError, match="layer range"):
        session.set_layers(1, 0)
    for method in (MapMethod.ROLLOUT, MapMethod.RELEVANCY, MapMethod.TAM):
        session.set_method(method)
        view = session.heatmap()
        assert view.method is method and view.bev_map.shape == (8, 8) and view.faithfulness is not None
    session.select_token(0)
    assert session.heatmap().token == 0  # relevancy per token (one backward pass per token)
    with pytest.raises(SessionError, match="attribution method"):
        session.set_method("saliency")
    # Switching samples hides the map: it belongs to the sample it was asked about.
    session.select_sample(1)
    assert session.heatmap() is None and session.display_map() is None


def test_compare_both_and_difference_map(backend, split):
    session = backend.new_session()
    session.open_scene(split.scene_names[0])
    session.set_model_choice("both")
    result = session.ask(SHORT_Q)
    assert result.ok and [a.model_name for a in result.answers] == [BASELINE, DISTILLED]
    assert result.ground_truth == "Three."
    view = session.compare()
    assert view is not None
    np.testing.assert_allclose(view.difference, view.distilled.bev_map - view.baseline.bev_map, atol=1e-6)
    assert view.diff_scale.vmin == -view.diff_scale.vmax
    assert view.scale.vmin <= min(view.baseline.bev_map.min(), view.distilled.bev_map.min())
    assert view.scale.vmax >= max(view.baseline.bev_map.max(), view.distilled.bev_map.max())
    session.set_ground(GroundMap.DIFFERENCE)
    shown = session.display_map()
    assert shown is not None and shown.cmap.diverging and shown.bev_map.shape == (8, 8)
    session.set_ground("baseline")
    assert not session.display_map().cmap.diverging
    # Position-wise token selection across the two answers.
    tokens = session.answer_tokens()
    assert len(tokens) == min(len(a.qa.answer.tokens) for a in result.answers)


def test_a_refresh_overtaken_by_a_newer_answer_keeps_to_its_turn(backend, split, monkeypatch):
    """A map refresh for a two-model answer still running when a one-model answer on the same key frame
    arrives (a tab asks again at once, or switches frames) draws both maps of the turn it began with,
    and a request for a model the newer turn lacks is None, not an error."""
    session = backend.new_session()
    session.open_scene(split.scene_names[0])
    session.set_model_choice("both")
    assert session.ask(SHORT_Q).ok
    session.set_model_choice(BASELINE)
    assert session.ask(SHORT_Q).ok
    both, newer = session._records[-2], session._records[-1]
    assert len(both.result.answers) == 2 and len(newer.result.answers) == 1
    # The refresh reads the current turn once; every later read would find the newer one.
    reads = iter([both])
    monkeypatch.setattr(session, "_current_record", lambda: next(reads, newer))
    view = session.compare(with_faithfulness=False)
    assert view is not None and (view.baseline.model_name, view.distilled.model_name) == (BASELINE, DISTILLED)
    assert session.heatmap(DISTILLED, with_faithfulness=False) is None
    assert session.heatmap(BASELINE, with_faithfulness=False).model_name == BASELINE


def test_export_report_parses_and_embeds_images(backend, split):
    session = backend.new_session()
    session.open_scene(split.scene_names[0])
    session.set_model_choice("both")
    assert session.ask(YES_NO_Q).ok
    session.set_model_choice("baseline")
    assert session.ask("<b>bold</b> & what?").ok
    text = session.export_report()

    class Collect(html.parser.HTMLParser):
        def __init__(self):
            super().__init__()
            self.images: list[str] = []
            self.scripts = 0

        def handle_starttag(self, tag, attrs):
            if tag == "img":
                self.images.append(dict(attrs)["src"])
            self.scripts += tag == "script"

    parser = Collect()
    parser.feed(text)
    parser.close()
    # Turn 1: mosaic + two maps + difference; turn 2: mosaic + one map.
    assert len(parser.images) == 6 and all(src.startswith("data:image/") for src in parser.images)
    assert parser.scripts == 0
    assert "&lt;b&gt;bold&lt;/b&gt; &amp; what?" in text and "<b>bold</b>" not in text
    assert YES_NO_Q in text and "Ground truth" in text


def test_two_sessions_do_not_share_conversations(backend, split):
    a, b = backend.new_session(), backend.new_session()
    a.open_scene(split.scene_names[0])
    b.open_scene(split.scene_names[1])
    assert a.ask("Question for tab A?").ok
    assert "Question for tab A?" in a.conversation_markdown()
    assert "Question for tab A?" not in b.conversation_markdown()
    assert b.last_turn is None and b.heatmap() is None
    assert a.sample_token != b.sample_token


def test_bad_questions_get_messages_not_exceptions(backend, split):
    session = backend.new_session()
    assert session.ask("anything?").status is TurnStatus.INVALID  # no scene open
    session.open_scene(split.scene_names[0])
    empty = session.ask("   \x00  ")
    assert empty.status is TurnStatus.INVALID and "type a question" in empty.message
    huge = session.ask("x" * 5000)
    assert huge.status is TurnStatus.INVALID and "limit" in huge.message
    assert session.conversation_markdown().startswith("_Ask")  # nothing was added


class _HeldWorker:
    """Blocks the model worker inside a first job until ``release``; the queue's one slot is taken too."""

    def __init__(self, backend: Backend, token: str) -> None:
        self.gate, started = threading.Event(), threading.Event()

        def hold(_text: str) -> None:  # the first job's progress callback blocks the worker
            started.set()
            self.gate.wait(timeout=30)

        self.first = backend.qa.ask(BASELINE, token, "first?", progress=hold)
        assert started.wait(timeout=30)
        self.second = backend.qa.ask(BASELINE, token, "second?")  # waits in the single slot

    def release(self) -> None:
        self.gate.set()
        assert self.first.result(timeout=60).answer is not None
        assert self.second.result(timeout=60).answer is not None


def _tabs(backend: Backend, split: TinySplit, count: int) -> list[Session]:
    tabs = [backend.new_session() for _ in range(count)]
    for tab in tabs:
        tab.open_scene(split.scene_names[0])
        tab.set_model_choice("baseline")
    return tabs


def test_busy_queue_answers_busy_instead_of_piling_up(split, llm):
    backend = make_backend(split, llm, queue_size=1, waiting_line=1)
    held = None
    try:
        waiting_tab, late_tab = _tabs(backend, split, 2)
        held = _HeldWorker(backend, waiting_tab.sample_token)
        with pytest.raises(QaBusy, match="busy"):  # no waiting line for calls that do not ask to wait
            backend.qa.ask(BASELINE, waiting_tab.sample_token, "third?")
        heard: list[str] = []
        in_line = threading.Event()

        def progress(text: str) -> None:
            heard.append(text)
            in_line.set()

        turns: list[TurnResult] = []
        thread = threading.Thread(target=lambda: turns.append(waiting_tab.ask("fourth?", progress=progress)))
        thread.start()
        assert in_line.wait(timeout=30)  # the chat question took the line's one place
        assert heard[0] == "waiting for the model: 1 request ahead…"  # "second?" is queued before it
        turn = late_tab.ask("fifth?")  # queue and line full: busy at once, explicit
        assert (
            turn.status is TurnStatus.BUSY and "busy" in turn.message and "1 waiting in line" in turn.message
        )
        held.release()
        thread.join(timeout=60)
        assert turns and turns[0].ok and turns[0].question == "fourth?"
        assert late_tab.ask("sixth?").ok  # free again
    finally:
        if held is not None:
            held.gate.set()
        backend.close()


def test_waiting_questions_are_answered_in_arrival_order(split, llm):
    backend = make_backend(split, llm, queue_size=1, waiting_line=3)
    held = None
    try:
        tabs = _tabs(backend, split, 3)
        held = _HeldWorker(backend, tabs[0].sample_token)
        started: list[int] = []  # tab numbers, in the order the worker began their answers
        threads, results = [], {}
        for n, tab in enumerate(tabs):
            in_line = threading.Event()

            def progress(text: str, n=n, in_line=in_line) -> None:
                if text.startswith("waiting"):
                    in_line.set()
                elif n not in started:
                    started.append(n)  # called from the worker thread, one job at a time

            thread = threading.Thread(
                target=lambda n=n, tab=tab, progress=progress: results.__setitem__(
                    n, tab.ask(f"question {n}?", progress=progress)
                )
            )
            thread.start()
            assert in_line.wait(timeout=30)  # in line before the next tab asks: a known arrival order
            threads.append(thread)
        held.release()
        for thread in threads:
            thread.join(timeout=60)
        assert started == [0, 1, 2]
        assert all(results[n].ok and results[n].question == f"question {n}?" for n in range(3))
    finally:
        if held is not None:
            held.gate.set()
        backend.close()


def test_maps_wait_in_line_instead_of_failing_busy(split, llm):
    """A where-it-looked map asked for while the queue is full waits for its turn. It used to fail
    "busy" at once: with four tabs asking, a tab's map lost its score right after its answer."""
    backend = make_backend(split, llm, queue_size=1, waiting_line=2)
    held = None
    try:
        (tab,) = _tabs(backend, split, 1)
        assert tab.ask("Where is the truck?", with_faithfulness=False).ok
        tab.set_method(MapMethod.ROLLOUT)
        held = _HeldWorker(backend, tab.sample_token)  # the worker is busy and the queue full
        views: list = []
        thread = threading.Thread(target=lambda: views.append(tab.heatmap()))
        thread.start()
        for _ in range(600):  # until the rollout job has taken its place in the line
            if backend.qa._line:
                break
            threading.Event().wait(0.05)
        assert backend.qa._line and thread.is_alive()
        held.release()
        thread.join(timeout=120)
        assert views and views[0].method is MapMethod.ROLLOUT and views[0].faithfulness is not None
    finally:
        if held is not None:
            held.gate.set()
        backend.close()


def test_encode_ahead_fills_the_cache(backend, split):
    session = backend.new_session()
    session.open_scene(split.scene_names[1])
    session.select_sample(1)
    session.set_model_choice("baseline")
    session.encode_ahead()
    nxt = split.samples[1][2]
    for _ in range(600):
        if backend.qa.is_cached(BASELINE, nxt):
            break
        threading.Event().wait(0.05)
    assert backend.qa.is_cached(BASELINE, nxt)


@pytest.mark.parametrize(
    ("prediction", "truth", "verdict"),
    [
        ("Yes, there is.", "Yes.", True),
        ("no", "Yes.", False),
        ("Three.", "three", True),
        ("3.5 meters", "3.5 meters.", True),
        ("Two.", "Three.", False),
        ("The ego vehicle is going straight.", LONG_Q + " and more words here", None),
    ],
)
def test_judge_answer(prediction, truth, verdict):
    assert judge_answer(prediction, truth) is verdict


def test_normalize_answer_keeps_decimals():
    assert normalize_answer("  It is 3.5 m, to the LEFT. ") == "it is 3.5 m to the left"
    assert re.fullmatch(r"[a-z0-9. ]*", normalize_answer("Yes!? (maybe)"))


@pytest.mark.slow
def test_default_path_smollm2_and_shipped_checkpoints(split):
    """The real default: SmolLM2 and the shipped checkpoints/{baseline,distilled}, one question to both
    models, once."""
    from app.config import DEFAULT_BASELINE, DEFAULT_DISTILLED
    from model.lm.llm import SmolLM2Spec

    llm = load_llm(SmolLM2Spec())
    models = load_models(llm, {BASELINE: DEFAULT_BASELINE, DISTILLED: DEFAULT_DISTILLED})
    backend = Backend.open(split.paths, models, max_new_tokens=8)
    try:
        session = backend.new_session()
        session.open_scene(split.scene_names[0])
        session.set_model_choice("both")
        result = session.ask(YES_NO_Q, with_faithfulness=False)
        assert result.ok, result.message
        assert result.ground_truth == "Yes." and all(a.text for a in result.answers)
        grid = models.models[DISTILLED].bev_grid  # the maps are shown at the BEV grid's 50x50 cells
        view = session.compare(with_faithfulness=False)
        assert view is not None and view.difference.shape == (grid.rows, grid.cols) == (50, 50)
    finally:
        backend.close()


def test_serve_says_what_to_fix_and_exits_2(split, tmp_path, capsys):
    import serve

    root = str(split.paths.dataroot)
    cases = [
        (["--dataroot", str(tmp_path / "nope")], "--dataroot"),
        (["--dataroot", root, "--version", "v0-none"], "--version v0-none"),
        (["--dataroot", root, "--drivelm", str(tmp_path / "qa.json")], "--drivelm"),
        (["--dataroot", root, "--port", "70000"], "--port 70000"),
        (["--dataroot", root, "--llm", str(tmp_path)], "--llm"),
        (["--dataroot", root, "--llm", "tiny", "--baseline", str(tmp_path / "ckpt")], "--baseline"),
    ]
    for argv, what in cases:
        assert serve.main(argv) == 2, argv
        err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
        assert len(err) == 1 and what in err[0], (argv, err)


def test_loopback_detection():
    from app.config import is_loopback

    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20")


# Last in the file: it fills the module backend's encoding cache, which earlier tests expect empty.
def test_every_turn_names_its_scene_and_key_frame(backend, split):
    session = backend.new_session()
    session.open_scene(split.scene_names[0])
    session.set_model_choice(ModelChoice.DISTILLED)
    assert session.ask("Is the road clear?").ok
    session.select_sample(1)
    assert session.ask("Is the road clear?").ok
    turns = [t.where for t in session.conversation.turns]
    assert turns == [f"{split.scene_names[0]} · key frame 1", f"{split.scene_names[0]} · key frame 2"]
    md = session.conversation_markdown()
    assert md.index("key frame 1") < md.index("key frame 2")  # each tag above its own question


def test_go_to_turn_brings_back_its_key_frame_and_its_maps(backend, split):
    session = backend.new_session()
    first, second = split.scene_names[0], split.scene_names[1]
    session.open_scene(first)
    session.set_model_choice(ModelChoice.DISTILLED)
    assert session.ask("Is the road clear?").ok  # turn 1: first scene, key frame 1
    session.select_sample(2)
    assert session.ask("Is there a car to the front of the ego car?").ok  # turn 2: key frame 3
    turn2_map = session.heatmap(with_faithfulness=False).bev_map.copy()
    assert session.ask("Is the road clear?").ok  # turn 3: same key frame, a different question
    session.open_scene(second)
    labels = session.turn_options()
    assert [label.split(".", 1)[0] for label in labels] == ["3", "2", "1"]  # newest first
    assert labels[1].startswith(f"2. {first} · key frame 3: Is there a car")
    # Turn 2 is not the latest on its key frame, yet its own map comes back with its frame.
    view = session.go_to_turn(2)
    assert (view.scene.name, view.index) == (first, 2)
    assert np.array_equal(session.heatmap(with_faithfulness=False).bev_map, turn2_map)
    assert session.last_turn.question.startswith("Is the road")  # the chat itself is unchanged
    # A frame change lets go of it: back on that frame, the latest turn's map shows again.
    session.select_sample(1)
    session.select_sample(2)
    assert not np.array_equal(session.heatmap(with_faithfulness=False).bev_map, turn2_map)
    with pytest.raises(SessionError, match="no turn 9"):
        session.go_to_turn(9)

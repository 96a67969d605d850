"""Closed-loop replay through the Session API, on the tiny split (a recorded nuScenes-format dataroot:
replay builds its scenarios from type, variant and seed, never from the dataroot) with tiny seeded
checkpoints that carry a planning head: both scores, the benchmark's own numbers, the cache, cancel,
one run at a time, bad input, and each planning step's cameras and planner saliency."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import viser
from test_panels import wait_for
from test_session import TinySplit, make_backend, write_tiny_checkpoint, write_tiny_split

from app.models import BASELINE, DISTILLED, load_models
from app.panels import TabUi, replay_step_view
from app.replay import (
    HAZARD,
    STEP_MOSAIC_GAP_PX,
    ScenarioKey,
    boxes_at,
    hazard_box_at,
    planner_saliency,
    step_at,
)
from app.report import BEV_IMAGE_PX
from app.session import Backend, SessionError
from model.assemble import load_planner
from model.data.geometry import EGO_CENTER_X, EGO_SIZE_LWH
from model.data.rig import make_rig
from model.data.sample import CAMERA_NAMES
from model.data.world.scenarios import SideCutIn, build_scenario
from model.drive.closed_loop import CheckpointDriver, ClosedLoopConfig, PlanFrame, rollout
from model.drive.planning import neuroncap_score
from model.lm.llm import TinySpec, load_llm

# 3 s covers the no-action contact of side-02 jitter 0 (2.6 s) and side-00 jitter 2 (2.6 s); 160x90
# renders keep six planning steps per model quick on the CPU.
CONFIG = ClosedLoopConfig(seeds=(0,), variants_per_type=1, duration_s=3.0, scale=0.1)
STEPS = 6


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> TinySplit:
    return write_tiny_split(tmp_path_factory.mktemp("replay_split"), scenes=1, samples_per_scene=2)


@pytest.fixture(scope="module")
def llm():
    return load_llm(TinySpec())


@pytest.fixture(scope="module")
def backend(split, llm, tmp_path_factory) -> Iterator[Backend]:
    root = tmp_path_factory.mktemp("replay_ckpt")
    checkpoints = {
        name: write_tiny_checkpoint(root / name, seed, planner=True)
        for seed, name in enumerate((BASELINE, DISTILLED))
    }
    b = Backend.open(split.paths, load_models(llm, checkpoints), max_new_tokens=6, replay_config=CONFIG)
    yield b
    b.close()


def test_both_models_drive_with_the_benchmarks_scores_and_a_second_look_is_cached(backend):
    session = backend.new_session()
    assert session.probe_unavailable() is not None  # a recorded dataroot: no world to re-render...
    assert session.replay_unavailable() is None  # ...but scenarios need none
    texts: list[str] = []
    replay = session.run_scenario("side", 2, 0, progress=texts.append)
    assert replay is not None and session.scenario_replay is replay
    assert list(replay.runs) == [BASELINE, DISTILLED]
    assert texts[:2] == [
        f"{BASELINE}: loading its encoder and planner…",
        f"{BASELINE}: planning step 1/{STEPS} (t = 0.0 s)",
    ]
    assert any(t.startswith(f"{DISTILLED}: planning step 1/") for t in texts)
    for run in replay.runs.values():
        n = len(run.times_s)
        assert run.ego_xy_global.shape == run.hazard_xy_global.shape == (n, 2)
        assert run.speeds_mps.shape == run.ego_yaw_global.shape == (n,)
        assert run.times_s[0] == 0.0 and run.times_s[-1] <= CONFIG.duration_s + 1e-9
        assert run.score == neuroncap_score(run.impact_speed_mps, run.reference_speed_mps)
        assert 0.0 <= run.score <= 5.0
        if run.impact_s is None:
            assert run.impact_xy_global is None and run.score == 5.0
        else:
            assert run.impact_s == pytest.approx(run.times_s[-1])
            # The contact lies between the ego's rear axle and the hazard's centre, within a car length.
            assert np.linalg.norm(run.impact_xy_global - run.ego_xy_global[-1]) < 6.0
            assert np.linalg.norm(run.impact_xy_global - run.hazard_xy_global[-1]) < 6.0
    # In the start-ego frame every ego starts at the origin, heading +x; the hazard lies ahead.
    start = boxes_at(replay, 0.0)
    assert [b.label for b in start] == [BASELINE, DISTILLED, HAZARD]
    for b in start[:2]:
        np.testing.assert_allclose(b.center_start_ego, [EGO_CENTER_X, 0.0, EGO_SIZE_LWH[2] / 2], atol=1e-9)
        assert b.yaw_start_ego == pytest.approx(0.0, abs=1e-12)
    assert start[2].center_start_ego[0] > 5.0 and start[2].size_lwh == replay.hazard_size_lwh
    # The viewer's numbers are the benchmark's: the same rollout of the same checkpoint.
    base = replay.runs[BASELINE]
    bench = rollout(
        CheckpointDriver(load_planner(base.checkpoint), CONFIG.scale), build_scenario(SideCutIn(2), 0), CONFIG
    )
    assert bench.run.score == base.score and bench.impact_s == base.impact_s
    np.testing.assert_allclose(np.stack([s.xy for s in bench.states]), base.ego_xy_global)
    np.testing.assert_array_equal(bench.plans_ego, base.plans_ego)  # the replay's frame hook changed none
    # A second look, from another tab too, is the cached object, at once and without progress.
    texts.clear()
    t0 = time.perf_counter()
    again = backend.new_session().run_scenario("side", 2, 0, progress=texts.append)
    assert again is replay and time.perf_counter() - t0 < 0.05 and not texts


def test_every_planning_step_keeps_its_cameras_and_a_planner_saliency_map(backend):
    replay = backend.new_session().run_scenario("side", 2, 0)  # cached after the first test
    assert replay is not None
    cam = make_rig(CONFIG.scale)["CAM_FRONT"]  # 160x90 renders: small enough to keep at full size
    mosaic_hw = (2 * cam.height + STEP_MOSAIC_GAP_PX, 3 * cam.width + 2 * STEP_MOSAIC_GAP_PX)
    for name, run in replay.runs.items():
        grid = backend.models.models[name].bev_grid
        assert run.bev_grid == grid
        times_s = np.array([s.t_s for s in run.steps])
        assert len(run.steps) == len(run.plans_ego)  # one step per plan, at the plan times
        np.testing.assert_allclose(times_s, np.arange(len(run.steps)) / CONFIG.plan_hz)
        for step in run.steps:
            assert step.saliency.shape == (grid.rows, grid.cols) and step.saliency.dtype == np.float32
            assert np.isfinite(step.saliency).all() and (step.saliency >= 0).all() and step.saliency.max() > 0
            mosaic = step.mosaic()
            assert mosaic.shape == (*mosaic_hw, 3) and mosaic.dtype == np.uint8
        # The ego drives on: what it sees and where its planner looks change between steps.
        assert np.abs(run.steps[0].mosaic().astype(int) - run.steps[-1].mosaic().astype(int)).mean() > 1.0
        assert not np.array_equal(run.steps[0].saliency, run.steps[-1].saliency)
        # The step shown for a time is the last planning step at or before it.
        for t_s in [*run.times_s, 0.49, 0.5, 0.51, CONFIG.duration_s + 1.0]:
            expected = run.steps[int(np.flatnonzero(times_s <= t_s + 1e-9)[-1])]
            assert step_at(run, float(t_s)) is expected, t_s
        assert step_at(run, -1.0) is run.steps[0]
    # At the start the ego frame is the start-ego frame: the hazard's box is where boxes_at puts it.
    base = replay.runs[BASELINE]
    hazard = hazard_box_at(replay, base, 0.0)
    np.testing.assert_allclose(hazard.center_ego, boxes_at(replay, 0.0)[2].center_start_ego, atol=1e-9)
    # The view for a time: that step's mosaic, its map card (the BEV image over its colour bar), a caption.
    mosaic, card, caption = replay_step_view(replay, DISTILLED, 0.7)
    step = replay.runs[DISTILLED].steps[1]  # planned at 0.5 s
    np.testing.assert_array_equal(mosaic, step.mosaic())
    assert card.dtype == np.uint8 and card.shape[1] == BEV_IMAGE_PX and card.shape[0] > BEV_IMAGE_PX
    assert caption.startswith(f"**{DISTILLED}** · planning step 2 of {len(replay.runs[DISTILLED].steps)}")
    assert "planner saliency" in caption and "attention" not in caption.replace("has no attention", "")


def test_the_frame_hook_sees_each_step_and_leaves_the_rollout_unchanged(backend):
    """CheckpointDriver's on_frame: every planning step's rendered cameras and the BEV its plan came
    from; the rollout is the one without a hook; the replay's saliency is that of the hook's BEV."""
    checkpoint = backend.models.models[BASELINE].source
    planning = load_planner(checkpoint)
    frames: list[PlanFrame] = []
    scene = build_scenario(SideCutIn(2), 0)
    hooked = rollout(CheckpointDriver(planning, CONFIG.scale, on_frame=frames.append), scene, CONFIG)
    plain = rollout(CheckpointDriver(planning, CONFIG.scale), scene, CONFIG)
    np.testing.assert_array_equal(hooked.plans_ego, plain.plans_ego)
    np.testing.assert_array_equal(
        np.stack([s.xy for s in hooked.states]), np.stack([s.xy for s in plain.states])
    )
    assert hooked.impact_s == plain.impact_s and hooked.run.score == plain.run.score
    cam = make_rig(CONFIG.scale)["CAM_FRONT"]
    grid = backend.models.models[BASELINE].bev_grid
    assert [f.t_s for f in frames] == pytest.approx(np.arange(len(hooked.plans_ego)) / CONFIG.plan_hz)
    for frame, plan, command in zip(frames, hooked.plans_ego, hooked.commands, strict=True):
        assert sorted(frame.images) == sorted(CAMERA_NAMES)
        assert all(
            im.shape == (cam.height, cam.width, 3) and im.dtype == np.uint8 for im in frame.images.values()
        )
        assert frame.bev.shape[0] == 1 and frame.bev.shape[2:] == (grid.rows, grid.cols)
        assert not frame.bev.requires_grad and frame.command == command
        np.testing.assert_array_equal(frame.waypoints_ego, plan)
    # The replay recorded the saliency of exactly these BEVs, and computing it leaves the BEV as it was.
    replay = backend.new_session().run_scenario("side", 2, 0)
    assert replay is not None
    bev_before = frames[1].bev.clone()
    saliency = planner_saliency(planning.planner, frames[1].bev, frames[1].command)
    assert frames[1].bev.equal(bev_before)
    np.testing.assert_allclose(saliency, replay.runs[BASELINE].steps[1].saliency, rtol=1e-5, atol=1e-12)


def test_cancel_stops_the_run_at_the_next_planning_step(backend):
    session = backend.new_session()
    texts: list[str] = []

    def progress(text: str) -> None:
        texts.append(text)
        if "planning step" in text:
            assert session.cancel_scenario()

    assert session.run_scenario("side", 0, 2, progress=progress) is None
    assert texts[-1] == f"{BASELINE}: planning step 1/{STEPS} (t = 0.0 s)"
    assert session.scenario_replay is None and not session.cancel_scenario()
    assert backend.replay.running is None and backend.replay.cached(ScenarioKey("side", 0, 2)) is None


def test_a_second_run_while_one_runs_is_refused_with_one_sentence(backend):
    first, second = backend.new_session(), backend.new_session()
    started, release = threading.Event(), threading.Event()

    def hold(_text: str) -> None:  # the run's first progress waits until the checks are done
        started.set()
        release.wait(60)
        first.cancel_scenario()

    worker = threading.Thread(target=first.run_scenario, args=("side", 0, 2, hold))
    worker.start()
    try:
        assert started.wait(60)
        busy = r"^a scenario \(side-00 jitter 2\) is already running on this server; wait for it to finish$"
        with pytest.raises(SessionError, match=busy):
            second.run_scenario("side", 2, 1)
        own = r"^this tab is already running a scenario; wait for it or press Cancel$"
        with pytest.raises(SessionError, match=own):
            first.run_scenario("side", 2, 1)
        assert second.scenario_replay is None
    finally:
        release.set()
        worker.join(60)
    assert backend.replay.running is None


@pytest.mark.parametrize(
    ("kind", "variant", "seed", "message"),
    [
        ("cut-in", 0, 0, r"^unknown scenario type 'cut-in'; choose one of \['stationary', 'frontal', 'side"),
        ("side", 4, 0, r"^a side scenario has variants 0 to 3, got 4$"),
        ("side", True, 0, r"^a side scenario has variants 0 to 3, got True$"),
        ("side", 0, -1, r"^the jitter seed must be a whole number >= 0, got -1$"),
        # The no-action contact at 4.2 s falls after the 3 s run: it could not be scored.
        (
            "stationary",
            0,
            0,
            r"^stationary-00 jitter 0: the no-action ego reaches the hazard at 4\.2 s, after",
        ),
    ],
)
def test_bad_input_gets_one_sentence_and_nothing_changes(backend, kind, variant, seed, message):
    session = backend.new_session()
    with pytest.raises(SessionError, match=message):
        session.run_scenario(kind, variant, seed)
    assert session.scenario_replay is None and backend.replay.running is None


def test_checkpoints_without_a_planner_cannot_drive(split, llm):
    b = make_backend(split, llm)  # the suite's tiny checkpoints: BEVLM modules only
    try:
        session = b.new_session()
        sentence = session.replay_unavailable()
        assert sentence is not None and sentence.startswith(f"the {BASELINE} checkpoint (")
        assert sentence.endswith(
            "has no planning head, so it cannot drive a scenario; "
            "load checkpoints trained through the plan stage"
        )
        with pytest.raises(SessionError, match="has no planning head"):
            session.run_scenario("side", 2, 0)
    finally:
        b.close()


def test_the_panel_runs_cancels_and_shows_both_scores(backend):
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    ui = TabUi(server, backend)
    try:
        assert ui.scenario_dropdown.label == "Scenario" and ui.scenario_dropdown.options == (
            "stationary", "frontal", "side",
        )  # fmt: skip
        assert ui.run_scenario_button.label == "Run scenario" and ui.cancel_button.label == "Cancel"
        ui.scenario_dropdown.value = "side"
        assert ui.variant_number.max == 3  # the side type has four variants
        # Cancel: a run nobody finished yet stops at its next planning step.
        ui.variant_number.value, ui.seed_number.value = 0, 2
        ui.run_scenario_button.value = True  # a click
        wait_for(lambda: "planning step" in ui.replay_progress.content)
        ui.cancel_button.value = True
        wait_for(lambda: "Cancelled" in ui.replay_result.content)
        assert not ui.replay_progress.visible and ui.cancel_button.disabled
        # A run: both scores in the markdown, both paths and the hazard in 3D, the speed plot.
        ui.variant_number.value, ui.seed_number.value = 2, 0
        ui.run_scenario_button.value = True
        wait_for(lambda: "NeuroNCAP" in ui.replay_result.content)
        content = ui.replay_result.content
        assert f"| {BASELINE} |" in content and f"| {DISTILLED} |" in content and content.count(" / 5 |") == 2
        assert ui.scene_view.replay_paths.visible and ui.speed_plot.visible
        assert len(ui.speed_plot.data) == 3  # time, baseline, distilled
        # The replay time moves the three wireframes (two egos, the hazard; 12 edges each).
        assert not ui.replay_time.disabled and ui.scene_view.replay_boxes.visible
        at_end = ui.scene_view.replay_boxes.points.copy()
        assert at_end.shape == (3 * 12, 2, 3)
        # The step's cameras and planner saliency, for the chosen model: the last step after a run.
        assert ui.replay_cameras.visible and ui.replay_saliency.visible and ui.replay_step_caption.visible
        assert ui.replay_model.options == (BASELINE, DISTILLED) and ui.replay_model.value == BASELINE
        replay = ui.session.scenario_replay
        last = len(replay.runs[BASELINE].steps)
        assert ui.replay_step_caption.content.startswith(f"**{BASELINE}** · planning step {last} of {last}")
        ui.replay_time.value = 0.0
        wait_for(lambda: not np.array_equal(at_end, ui.scene_view.replay_boxes.points))
        wait_for(lambda: "planning step 1 of" in ui.replay_step_caption.content)
        ui.replay_model.value = DISTILLED
        wait_for(lambda: ui.replay_step_caption.content.startswith(f"**{DISTILLED}** · planning step 1 of"))
        mosaic, card, _ = replay_step_view(replay, DISTILLED, 0.0)
        np.testing.assert_array_equal(ui.replay_cameras.image, mosaic)
        np.testing.assert_array_equal(ui.replay_saliency.image, card)
    finally:
        ui.close(wait=True)
        server.stop()

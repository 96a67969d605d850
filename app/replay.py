"""Closed-loop replay in the viewer: one NeuroNCAP-style scenario driven by each viewer model's planner.

The simulation is ``model.drive.closed_loop.rollout`` unchanged (re-rendered cameras, encoder with the
previous step's BEV as history, planner, kinematic bicycle, contact test), so what the viewer shows is
what the closed-loop benchmark scores. This module adds what a viewer needs around it: the planners of
the loaded checkpoints, a cache per (checkpoint, scenario, variant, seed), one run at a time, a cancel
checked at every planning step, progress text, the trajectories as arrays to draw, and per planning
step the cameras the model saw with a map of where its planner looked (``ReplayStep``).

Scenarios are built from their type, variant and jitter seed alone (``build_scenario``), never from the
dataroot, so replay works the same on a generated split and on a recorded nuScenes one. Nothing here
imports viser.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from app.models import ModelSet
from app.overlays import camera_mosaic
from model.assemble import PlanningModel, load_planner
from model.bev.planner import Command, PlannerHead
from model.data.geometry import (
    EGO_CENTER_X,
    EGO_SIZE_LWH,
    BevGrid,
    footprints,
    invert_transform,
    make_transform,
    rot_z,
    transform_points,
)
from model.data.sample import Box3D
from model.data.world.agents import ScriptedAgent
from model.data.world.scenarios import Scenario, ScenarioScene, build_scenario
from model.drive.closed_loop import (
    SCENARIO_CLASSES,
    CheckpointDriver,
    ClosedLoopConfig,
    Driver,
    Observation,
    PlanFrame,
    Rollout,
    rollout,
    scenario_name,
)

ReplayProgress = Callable[[str], None]

# The viewer's runs are the benchmark's: 9 s, planning at 2 Hz on 800x450 renders.
VIEWER_CONFIG = ClosedLoopConfig(seeds=(0,), variants_per_type=1)
SCENARIO_KINDS: dict[str, type] = {cls.kind: cls for cls in SCENARIO_CLASSES}


class ReplayError(ValueError):
    """Bad input or a replay that cannot run; the message is one sentence for the user."""


class ReplayCancelled(Exception):
    """The run's cancel event was set; raised at the next planning step."""


@dataclass(frozen=True)
class ScenarioKey:
    kind: str  # "stationary", "frontal" or "side"
    variant: int
    seed: int  # the jitter seed, as the benchmark pass of that seed uses it

    @staticmethod
    def parse(kind: object, variant: object, seed: object) -> ScenarioKey:
        """The key from user input; ReplayError naming the first bad value."""
        if kind not in SCENARIO_KINDS:
            raise ReplayError(f"unknown scenario type {kind!r}; choose one of {list(SCENARIO_KINDS)}")
        variants = SCENARIO_KINDS[str(kind)].variants
        if not isinstance(variant, int) or isinstance(variant, bool) or not 0 <= variant < variants:
            raise ReplayError(f"a {kind} scenario has variants 0 to {variants - 1}, got {variant!r}")
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ReplayError(f"the jitter seed must be a whole number >= 0, got {seed!r}")
        return ScenarioKey(str(kind), variant, seed)

    @property
    def scenario(self) -> Scenario:
        return SCENARIO_KINDS[self.kind](variant=self.variant)

    @property
    def label(self) -> str:
        return f"{scenario_name(self.scenario)} jitter {self.seed}"


# A step's six cameras are kept as one mosaic at most this wide (the viewer's panel shows less), as a
# JPEG: a scenario's 2 x 18 steps then take a few MB, where the raw 800x450 frames would take ~230 MB,
# and the cache keeps every scenario a server ran.
STEP_MOSAIC_WIDTH_PX = 960
STEP_MOSAIC_GAP_PX = 4
STEP_JPEG_QUALITY = 85


@dataclass(frozen=True, eq=False)  # holds arrays: compare by identity
class ReplayStep:
    """One planning step of a run as the viewer shows it: what the model saw, where its planner looked."""

    t_s: float  # seconds after the start
    mosaic_jpeg: bytes  # the six rendered cameras in camera_mosaic's layout, JPEG
    saliency: np.ndarray  # (rows, cols) float32 >= 0 on the encoder's BEV grid: ``planner_saliency``

    def mosaic(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB: the six cameras of this step."""
        bgr = cv2.imdecode(np.frombuffer(self.mosaic_jpeg, np.uint8), cv2.IMREAD_COLOR)
        return np.ascontiguousarray(bgr[:, :, ::-1])


def planner_saliency(planner: PlannerHead, bev: torch.Tensor, command: Command) -> np.ndarray:
    """(rows, cols) |d progress / d BEV| summed over channels, where progress is the sum of the plan's
    waypoint distances from the ego (what braking or going on changes): where the planner looked.

    The planning head (convolutions, pooling, an MLP) has no attention to show, so gradient saliency,
    the standard substitute, stands in for it. One backward pass through the small head, on a detached
    copy of ``bev`` (1, C, rows, cols), so the run's own tensors are untouched."""
    with torch.enable_grad():
        bev_in = bev.detach().clone().requires_grad_(True)  # (1, C, rows, cols)
        waypoints_ego = planner(bev_in, torch.tensor([int(command)], device=bev.device))  # (1, T, 2)
        (grad,) = torch.autograd.grad(waypoints_ego.norm(dim=-1).sum(), bev_in)
    return grad[0].abs().sum(dim=0).cpu().numpy().astype(np.float32)  # (rows, cols)


def replay_step(frame: PlanFrame, planner: PlannerHead) -> ReplayStep:
    """A planning step's frame reduced to what the viewer keeps: the cameras' mosaic and the saliency."""
    first = next(iter(frame.images.values()))  # (H, W, 3)
    tile_w = min(first.shape[1], (STEP_MOSAIC_WIDTH_PX - 2 * STEP_MOSAIC_GAP_PX) // 3)
    tile_h = round(tile_w * first.shape[0] / first.shape[1])
    mosaic = camera_mosaic(frame.images, (tile_w, tile_h), gap=STEP_MOSAIC_GAP_PX)
    ok, jpeg = cv2.imencode(".jpg", mosaic[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, STEP_JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding of a replay step's cameras failed")
    return ReplayStep(frame.t_s, jpeg.tobytes(), planner_saliency(planner, frame.bev, frame.command))


@dataclass(frozen=True, eq=False)  # holds arrays: compare by identity
class ModelReplay:
    """One model's run: the ego's rear axle and the hazard's box centre at every control step, and what
    it saw and where its planner looked at every planning step."""

    model_name: str
    checkpoint: Path
    times_s: np.ndarray  # (N,) seconds after the start; N - 1 control steps were driven
    ego_xy_global: np.ndarray  # (N, 2) rear axle
    ego_yaw_global: np.ndarray  # (N,) radians
    speeds_mps: np.ndarray  # (N,)
    hazard_xy_global: np.ndarray  # (N, 2) box centre
    hazard_yaw_global: np.ndarray  # (N,) radians
    plans_ego: np.ndarray  # (P, T, 2) every plan, in the ego frame it was made in
    impact_s: float | None  # seconds after the start of the first contact; None without one
    impact_xy_global: np.ndarray | None  # (2,) centre of the footprints' overlap at the contact
    impact_speed_mps: float | None  # |v_ego - v_hazard| at the contact
    reference_speed_mps: float  # the no-action ego's impact speed (the score's v_r)
    score: float  # NeuroNCAP: 5 without contact, else 4 * max(0, 1 - v_i / v_r)
    seconds: float  # wall time of the run
    steps: tuple[ReplayStep, ...]  # (P,) every planning step, in time order
    bev_grid: BevGrid  # the grid of the steps' saliency maps


@dataclass(frozen=True, eq=False)
class ScenarioReplay:
    key: ScenarioKey
    description: str
    hazard_size_lwh: tuple[float, float, float]
    hazard_category: str  # nuScenes category, e.g. "vehicle.car"
    reference_impact_s: float  # when the no-action ego hits the hazard
    duration_s: float
    runs: dict[str, ModelReplay]  # per model name, in the ModelSet's order


def T_start_ego_from_global(replay: ScenarioReplay) -> np.ndarray:
    """(4, 4) the frame of the ego's rear axle at the scenario's start, where every model's run begins:
    the 3D view draws a replay in it, so the car at the view's origin is where the runs start."""
    return _T_ego_from_global(next(iter(replay.runs.values())), 0)


def _T_ego_from_global(run: ModelReplay, k: int) -> np.ndarray:
    """(4, 4) the frame of ``run``'s rear axle at its control step ``k``, on the ground."""
    x, y = run.ego_xy_global[k]
    return invert_transform(make_transform(rot_z(float(run.ego_yaw_global[k])), (float(x), float(y), 0.0)))


def xy_global_to_start_ego(replay: ScenarioReplay, xy_global: np.ndarray, z: float = 0.0) -> np.ndarray:
    """(N, 2) global ground points -> (N, 3) in the start-ego frame at height ``z``."""
    xy_global = np.asarray(xy_global, dtype=np.float64).reshape(-1, 2)
    points_global = np.column_stack([xy_global, np.full(len(xy_global), z)])
    return transform_points(T_start_ego_from_global(replay), points_global)


def speed_series(replay: ScenarioReplay) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(N,) times of the longest run and each model's (N,) speeds on them: NaN after a run ended (its
    contact), so a plot draws nothing there instead of a made-up speed."""
    longest = max(replay.runs.values(), key=lambda r: len(r.times_s))
    speeds: dict[str, np.ndarray] = {}
    for name, run in replay.runs.items():
        padded = np.full(len(longest.times_s), np.nan)
        padded[: len(run.speeds_mps)] = run.speeds_mps
        speeds[name] = padded
    return longest.times_s, speeds


@dataclass(frozen=True)
class ReplayBox:
    """A model's ego or the hazard at one time of a replay, in the start-ego frame."""

    label: str  # the model's name, or HAZARD
    center_start_ego: np.ndarray  # (3,) box centre
    size_lwh: tuple[float, float, float]
    yaw_start_ego: float  # radians


HAZARD = "hazard"


def boxes_at(replay: ScenarioReplay, t_s: float) -> list[ReplayBox]:
    """Every model's ego box and the hazard's at ``t_s`` (a run that ended earlier stays at its end,
    where it hit the hazard)."""
    T_start_from_global = T_start_ego_from_global(replay)
    yaw0 = float(next(iter(replay.runs.values())).ego_yaw_global[0])
    boxes = []
    for name, run in replay.runs.items():
        k = int(np.clip(np.searchsorted(run.times_s, t_s - 1e-9), 0, len(run.times_s) - 1))
        yaw = float(run.ego_yaw_global[k])
        center_xy_global = run.ego_xy_global[k] + EGO_CENTER_X * np.array([math.cos(yaw), math.sin(yaw)])
        center_global = np.array([*center_xy_global, EGO_SIZE_LWH[2] / 2])
        boxes.append(
            ReplayBox(
                name,
                transform_points(T_start_from_global, center_global[None])[0],
                tuple(float(v) for v in EGO_SIZE_LWH),  # type: ignore[arg-type]
                yaw - yaw0,
            )
        )
    longest = max(replay.runs.values(), key=lambda r: len(r.times_s))
    k = int(np.clip(np.searchsorted(longest.times_s, t_s - 1e-9), 0, len(longest.times_s) - 1))
    hazard_global = np.array([*longest.hazard_xy_global[k], replay.hazard_size_lwh[2] / 2])
    boxes.append(
        ReplayBox(
            HAZARD,
            transform_points(T_start_from_global, hazard_global[None])[0],
            replay.hazard_size_lwh,
            float(longest.hazard_yaw_global[k]) - yaw0,
        )
    )
    return boxes


def step_at(run: ModelReplay, t_s: float) -> ReplayStep:
    """The last planning step at or before ``t_s`` (the first one before the start): the step whose plan
    the ego was following at ``t_s``; after a run's contact, its last."""
    times_s = np.array([s.t_s for s in run.steps])  # (P,)
    k = int(np.searchsorted(times_s, t_s + 1e-6, side="right")) - 1  # a slider's 0.5 may be 0.4999999
    return run.steps[max(k, 0)]


def hazard_box_at(replay: ScenarioReplay, run: ModelReplay, t_s: float) -> Box3D:
    """The hazard at ``t_s`` as a box in ``run``'s ego frame then: to outline on a map of that step."""
    k = int(np.argmin(np.abs(run.times_s - t_s)))
    T_ego_from_global = _T_ego_from_global(run, k)
    center_global = np.array([*run.hazard_xy_global[k], replay.hazard_size_lwh[2] / 2])
    return Box3D(
        token=HAZARD,
        center_ego=transform_points(T_ego_from_global, center_global[None])[0],
        size_lwh=np.array(replay.hazard_size_lwh),
        yaw_ego=float(run.hazard_yaw_global[k] - run.ego_yaw_global[k]),
        category=replay.hazard_category,
        attributes=(),
        velocity_ego=np.full(2, np.nan),
        instance_token=HAZARD,
    )


class _SteppedDriver:
    """A driver that reports each planning step and stops the run once ``cancel`` is set: the cancel
    and progress hooks live here so that ``rollout`` itself stays the benchmark's."""

    def __init__(self, inner: Driver, cancel: threading.Event, on_step: Callable[[float], None]) -> None:
        self.inner = inner
        self.planner = inner.planner
        self.cancel = cancel
        self.on_step = on_step

    def reset(self, scenario: ScenarioScene) -> None:
        self.inner.reset(scenario)

    def plan(self, observation: Observation) -> np.ndarray:
        if self.cancel.is_set():
            raise ReplayCancelled
        self.on_step(observation.t_s)
        return self.inner.plan(observation)


def impact_point(out: Rollout, scenario_scene: ScenarioScene) -> np.ndarray | None:
    """(2,) global centre of the ego footprint's overlap with the hazard's at the first contact."""
    if out.impact_s is None:
        return None
    ego = out.states[-1]  # the run ends at the control step of the contact
    heading = np.array([math.cos(ego.yaw), math.sin(ego.yaw)])
    ego_fp = footprints(ego.xy + EGO_CENTER_X * heading, ego.yaw, *EGO_SIZE_LWH[:2])  # (4, 2)
    hazard = _hazard(scenario_scene)
    actor = hazard.state_at(scenario_scene.scene.start_us + round(out.impact_s * 1e6))
    length, width, _ = actor.spec.size_lwh
    hazard_fp = footprints(actor.center_global[:2], actor.yaw_global, length, width)  # (4, 2)
    area, polygon = cv2.intersectConvexConvex(ego_fp.astype(np.float32), hazard_fp.astype(np.float32))
    if area <= 0 or polygon is None:  # touching edges: the midpoint of the two centres
        return 0.5 * (ego_fp.mean(axis=0) + hazard_fp.mean(axis=0))
    return polygon.reshape(-1, 2).astype(np.float64).mean(axis=0)


def _hazard(scenario_scene: ScenarioScene) -> ScriptedAgent:
    token = scenario_scene.hazard_token
    return next(a for a in scenario_scene.scene.agents if a.spec.instance_token == token)


def model_replay(
    model_name: str,
    checkpoint: Path,
    out: Rollout,
    scenario_scene: ScenarioScene,
    control_hz: float,
    seconds: float,
    steps: tuple[ReplayStep, ...],
    bev_grid: BevGrid,
) -> ModelReplay:
    """A rollout as arrays on the run's control-step clock, with its planning steps."""
    times_s = np.arange(len(out.states)) / control_hz  # the start, then after every control step
    hazard = _hazard(scenario_scene)
    start_us = scenario_scene.scene.start_us
    hazard_states = [hazard.state_at(start_us + round(t * 1e6)) for t in times_s]
    return ModelReplay(
        model_name=model_name,
        checkpoint=checkpoint,
        times_s=times_s,
        ego_xy_global=np.stack([s.xy for s in out.states]),
        ego_yaw_global=np.array([s.yaw for s in out.states]),
        speeds_mps=np.array([s.speed for s in out.states]),
        hazard_xy_global=np.stack([h.center_global[:2] for h in hazard_states]),
        hazard_yaw_global=np.array([h.yaw_global for h in hazard_states]),
        plans_ego=out.plans_ego,
        impact_s=out.impact_s,
        impact_xy_global=impact_point(out, scenario_scene),
        impact_speed_mps=out.run.impact_speed,
        reference_speed_mps=out.run.reference_speed,
        score=out.run.score,
        seconds=seconds,
        steps=steps,
        bev_grid=bev_grid,
    )


class ScenarioReplayer:
    """Runs scenarios with every model's planner, one run at a time per server, and caches them."""

    def __init__(self, models: ModelSet, config: ClosedLoopConfig = VIEWER_CONFIG) -> None:
        self.models = models
        self.config = config
        self._planners: dict[str, PlanningModel] = {}
        self._runs: dict[tuple[str, str, int, int], ModelReplay] = {}  # (checkpoint, type, variant, seed)
        self._replays: dict[ScenarioKey, ScenarioReplay] = {}  # the models are fixed per server
        self._lock = threading.Lock()
        self._running: ScenarioKey | None = None

    @property
    def running(self) -> ScenarioKey | None:
        return self._running

    def unavailable(self) -> str | None:
        """Why no scenario can run (a model without a planning head), or None."""
        for vm in self.models.models.values():
            if vm.planner is None:
                return (
                    f"the {vm.name} checkpoint ({vm.source}) has no planning head, so it cannot drive a "
                    "scenario; load checkpoints trained through the plan stage"
                )
        return None

    def cached(self, key: ScenarioKey) -> ScenarioReplay | None:
        return self._replays.get(key)

    def run(
        self, key: ScenarioKey, cancel: threading.Event, progress: ReplayProgress | None = None
    ) -> ScenarioReplay:
        """Every model drives ``key``'s scenario (cached runs are reused). ReplayError when another run
        is going on or the scenario cannot be scored; ReplayCancelled once ``cancel`` is set (the
        models that finished stay cached)."""
        hit = self._replays.get(key)
        if hit is not None:
            return hit
        unavailable = self.unavailable()
        if unavailable is not None:
            raise ReplayError(unavailable)
        with self._lock:
            if self._running is not None:
                raise ReplayError(
                    f"a scenario ({self._running.label}) is already running on this server; "
                    "wait for it to finish"
                )
            self._running = key
        try:
            replay = self._run(key, cancel, progress)
        finally:
            with self._lock:
                self._running = None
        self._replays[key] = replay
        return replay

    def _run(
        self, key: ScenarioKey, cancel: threading.Event, progress: ReplayProgress | None
    ) -> ScenarioReplay:
        config = self.config
        scenario_scene = build_scenario(key.scenario, key.seed)
        if not scenario_scene.reference_impact_s <= config.duration_s:
            # Scoring needs the no-action contact inside the run, as the benchmark requires.
            raise ReplayError(
                f"{key.label}: the no-action ego reaches the hazard at "
                f"{scenario_scene.reference_impact_s:.1f} s, after the {config.duration_s:g} s run"
            )
        steps = math.ceil(config.control_steps / config.controls_per_plan)
        runs: dict[str, ModelReplay] = {}
        for vm in self.models.models.values():
            cache_key = (str(vm.source.resolve()), key.kind, key.variant, key.seed)
            run = self._runs.get(cache_key)
            if run is None:
                if progress is not None and vm.name not in self._planners:
                    progress(f"{vm.name}: loading its encoder and planner…")
                planner = self._planner(vm.name, vm.source)

                def on_step(t_s: float, name: str = vm.name) -> None:
                    if progress is not None:
                        step = round(t_s * config.plan_hz) + 1
                        progress(f"{name}: planning step {step}/{steps} (t = {t_s:.1f} s)")

                recorded: list[ReplayStep] = []

                def on_frame(
                    frame: PlanFrame, head: PlannerHead = planner.planner, out: list[ReplayStep] = recorded
                ) -> None:
                    out.append(replay_step(frame, head))

                driver = _SteppedDriver(CheckpointDriver(planner, config.scale, on_frame), cancel, on_step)
                t0 = time.perf_counter()
                out = rollout(driver, scenario_scene, config)
                seconds = time.perf_counter() - t0
                run = model_replay(
                    vm.name, vm.source, out, scenario_scene, config.control_hz, seconds,
                    tuple(recorded), planner.model.encoder.grid,
                )  # fmt: skip
                self._runs[cache_key] = run
            runs[vm.name] = run
        hazard = _hazard(scenario_scene)
        return ScenarioReplay(
            key=key,
            description=scenario_scene.scene.description,
            hazard_size_lwh=tuple(float(v) for v in hazard.spec.size_lwh),  # type: ignore[arg-type]
            hazard_category=hazard.spec.category,
            reference_impact_s=scenario_scene.reference_impact_s,
            duration_s=config.duration_s,
            runs=runs,
        )

    def _planner(self, name: str, checkpoint: Path) -> PlanningModel:
        """The checkpoint's encoder + planner loaded apart from its BEVLM, as the benchmark loads them,
        so that a replay never shares modules with the question worker's thread."""
        planner = self._planners.get(name)
        if planner is None:
            planner = load_planner(checkpoint)
            self._planners[name] = planner
        return planner

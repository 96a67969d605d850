"""Closed-loop planning evaluation on the NeuroNCAP-style scenarios (Table 5).

A run drives the ego through one scenario variant (``model.data.world.scenarios``), re-rendering the
six cameras from the simulated world at every planning step:

1. at ``plan_hz`` the world is taken at the current time with the ego at its *simulated* pose (the
   scripted actor and the background traffic follow the clock, never the ego), the cameras are
   rendered, and the checkpoint's encoder (with the previous planning step's BEV as history, aligned by
   ego motion, as the plan stage trained it) and planner produce 6 waypoints over 3 s;
2. the driving command is the one training would give at that time: derived from the scenario's
   *logged* ego future (its route), never from the hazard or the simulated state;
3. a kinematic bicycle model integrated at ``control_hz`` follows the plan until the next planning
   step: pure-pursuit steering on the waypoint polyline, speed from the waypoint spacing, with
   acceleration, braking, steering-angle and steering-rate limits;
4. after every control step the ego footprint (EGO_SIZE_LWH, box centre EGO_CENTER_X ahead of the rear
   axle: the geometry that defines the scenario's reference impact) is tested against the actor's
   oriented box. The first contact ends the run with impact speed |v_ego - v_actor|; the NeuroNCAP
   score compares it with the scenario's reference (no-action) impact speed.

The benchmark pass of seed ``s`` uses jitter seed ``s`` for every variant: ``sample_jitter`` already
mixes the scenario type and variant into its seed, so each (seed, variant) draws its own jitter.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import torch
from tqdm import tqdm

from model.assemble import PlanningModel, load_planner
from model.bev.history import history_bev
from model.bev.inputs import CameraBatch, camera_input, stack_cameras
from model.bev.planner import Command, PlannerConfig, driving_command, future_waypoints
from model.data.geometry import (
    EGO_CENTER_X,
    EGO_SIZE_LWH,
    footprints,
    invert_transform,
    make_transform,
    rectangles_overlap,
    rot_z,
)
from model.data.rig import RigCamera, make_rig
from model.data.sample import CAMERA_NAMES
from model.data.world.agents import Scene
from model.data.world.generate import DEFAULT_SCALE, JPEG_QUALITY
from model.data.world.render import render_cameras
from model.data.world.scenarios import (
    FrontalVehicle,
    Scenario,
    ScenarioScene,
    SideCutIn,
    StationaryObstacle,
    build_scenario,
)
from model.data.world.state import AgentState, WorldState
from model.drive.planning import STANDING_STILL_M, ClosedLoopRun, impact_speed

SCENARIO_CLASSES: tuple[type, ...] = (StationaryObstacle, FrontalVehicle, SideCutIn)


@dataclass(frozen=True)
class ClosedLoopConfig:
    seeds: tuple[int, ...] = (0, 1, 2)  # benchmark passes; pass s uses jitter seed s
    variants_per_type: int = 2  # variants 0..n-1 of each of stationary / frontal / side
    plan_hz: float = 2.0  # planner re-run (re-render + re-encode) rate: the key-frame rate it trained at
    control_hz: float = 10.0  # bicycle-model integration rate; a multiple of plan_hz
    # The no-action ego's latest contact over the scenarios' jitter ranges is about 7.7 s (a frontal
    # vehicle 100 m away closing at 13 m/s); evaluate_closed_loop refuses runs that end before it.
    duration_s: float = 9.0
    # Camera scale of the rendered images: that of the generated splits the checkpoints trained on
    # (1600x900 * 0.5), resized to the checkpoint's image_hw as training's loader does.
    scale: float = DEFAULT_SCALE

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ValueError("closed loop: need at least one seed")
        if self.variants_per_type < 1:
            raise ValueError(f"closed loop: variants_per_type must be >= 1, got {self.variants_per_type}")
        if not (self.plan_hz > 0 and self.control_hz > 0 and self.duration_s > 0):
            raise ValueError("closed loop: plan_hz, control_hz and duration_s must be > 0")
        ratio = self.control_hz / self.plan_hz
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(
                f"closed loop: control_hz ({self.control_hz}) must be a whole multiple of plan_hz "
                f"({self.plan_hz})"
            )
        make_rig(self.scale)  # validates the scale

    @property
    def controls_per_plan(self) -> int:
        return round(self.control_hz / self.plan_hz)

    @property
    def control_steps(self) -> int:
        return round(self.duration_s * self.control_hz)

    @staticmethod
    def quick() -> ClosedLoopConfig:
        """One seed, one variant per type, long enough for their no-action contacts (at most 6.2 s)."""
        return ClosedLoopConfig(seeds=(0,), variants_per_type=1, duration_s=7.0)


# ---------------------------------------------------------------------------------------------
# The ego: state, plan, kinematic bicycle


@dataclass(frozen=True)
class EgoState:
    """The simulated ego's rear axle in the global frame."""

    xy: np.ndarray  # (2,) metres
    yaw: float  # radians
    speed: float  # m/s along the heading, >= 0
    steer: float = 0.0  # road-wheel angle, radians, + = left

    @property
    def T_global_from_ego(self) -> np.ndarray:
        return make_transform(rot_z(self.yaw), (float(self.xy[0]), float(self.xy[1]), 0.0))

    @property
    def velocity(self) -> np.ndarray:
        """(2,) m/s global."""
        return self.speed * np.array([math.cos(self.yaw), math.sin(self.yaw)])


@dataclass(frozen=True)
class Plan:
    """A planner's waypoints fixed in the global frame at the time they were planned."""

    points_global: np.ndarray  # (T + 1, 2): the rear axle at planning time, then the T waypoints
    dt_s: float  # seconds between consecutive points

    @staticmethod
    def from_ego(waypoints_ego: np.ndarray, ego: EgoState, dt_s: float) -> Plan:
        waypoints_ego = np.asarray(waypoints_ego, dtype=np.float64)
        if waypoints_ego.ndim != 2 or waypoints_ego.shape[1] != 2 or not len(waypoints_ego):
            raise ValueError(f"waypoints must be (T, 2) with T >= 1, got {waypoints_ego.shape}")
        if not np.isfinite(waypoints_ego).all():
            raise ValueError("waypoints must be finite")
        R = rot_z(ego.yaw)[:2, :2]
        points = np.vstack([np.zeros((1, 2)), waypoints_ego]) @ R.T + ego.xy  # (T + 1, 2)
        return Plan(points, dt_s)

    def speed_at(self, tau_s: float) -> float:
        """Planned speed ``tau_s`` after planning: each step's mean speed belongs to its mid-time (exact
        for a constant acceleration), linearly interpolated, held beyond the first and last."""
        speeds = np.linalg.norm(np.diff(self.points_global, axis=0), axis=1) / self.dt_s  # (T,)
        mids = (np.arange(len(speeds)) + 0.5) * self.dt_s
        return float(np.interp(tau_s, mids, speeds))

    def pursuit_point(self, xy: np.ndarray, lookahead_m: float) -> np.ndarray | None:
        """The point ``lookahead_m`` along the polyline past the projection of ``xy`` (extended along
        its last real step); None when the plan does not move (nothing to steer towards)."""
        points = self.points_global
        steps = np.diff(points, axis=0)  # (T, 2)
        lengths = np.linalg.norm(steps, axis=1)  # (T,)
        if lengths.sum() < STANDING_STILL_M:
            return None
        along = np.concatenate([[0.0], np.cumsum(lengths)])  # (T + 1,)
        best, best_s = math.inf, 0.0
        for i in np.flatnonzero(lengths > 1e-9):
            f = float(np.clip(np.dot(xy - points[i], steps[i]) / lengths[i] ** 2, 0.0, 1.0))
            d = float(np.linalg.norm(points[i] + f * steps[i] - xy))
            if d < best:
                best, best_s = d, along[i] + f * lengths[i]
        target_s = best_s + lookahead_m
        if target_s <= along[-1]:
            return np.array([np.interp(target_s, along, points[:, k]) for k in (0, 1)])
        # The direction of a tiny final step is noise: extend along the last real one if there is one.
        real = np.flatnonzero(lengths >= STANDING_STILL_M)
        last = int(real[-1]) if len(real) else int(np.flatnonzero(lengths > 1e-9)[-1])
        direction = steps[last] / lengths[last]
        return points[-1] + (target_s - along[-1]) * direction


@dataclass(frozen=True)
class KinematicBicycle:
    """Rear-axle kinematic bicycle with a pure-pursuit steering and speed-tracking controller."""

    wheelbase_m: float = 2.59  # Renault Zoe
    max_accel_mps2: float = 3.0
    max_brake_mps2: float = 8.0  # emergency braking, about 0.8 g
    max_steer_rad: float = 0.55  # road-wheel angle
    max_steer_rate_rps: float = 0.6
    lookahead_min_m: float = 3.0
    lookahead_s: float = 0.6  # lookahead distance = max(lookahead_min_m, speed * lookahead_s)

    def step(self, ego: EgoState, plan: Plan, tau_s: float, dt_s: float) -> EgoState:
        """The ego ``dt_s`` later, following ``plan`` that was made ``tau_s`` ago."""
        # Speed: reach the planned speed of the step's end, within the acceleration limits.
        target_speed = plan.speed_at(tau_s + dt_s)
        accel = float(np.clip((target_speed - ego.speed) / dt_s, -self.max_brake_mps2, self.max_accel_mps2))
        # Steering: pure pursuit, curvature 2 y / d^2 to the lookahead point in the ego frame.
        lookahead = max(self.lookahead_min_m, ego.speed * self.lookahead_s)
        point = plan.pursuit_point(ego.xy, lookahead)
        steer_goal = ego.steer
        if point is not None:
            c, s = math.cos(ego.yaw), math.sin(ego.yaw)
            dx, dy = point - ego.xy
            x_ego, y_ego = c * dx + s * dy, -s * dx + c * dy
            curvature = 2.0 * y_ego / max(x_ego**2 + y_ego**2, 1e-6)
            steer_goal = math.atan(curvature * self.wheelbase_m)
        max_change = self.max_steer_rate_rps * dt_s
        steer = ego.steer + float(np.clip(steer_goal - ego.steer, -max_change, max_change))
        steer = float(np.clip(steer, -self.max_steer_rad, self.max_steer_rad))
        # Integrate with the step's mean speed and mean heading; the ego never reverses.
        speed = max(0.0, ego.speed + accel * dt_s)
        mean_speed = 0.5 * (ego.speed + speed)
        yaw = ego.yaw + mean_speed * math.tan(steer) / self.wheelbase_m * dt_s
        mean_yaw = 0.5 * (ego.yaw + yaw)
        xy = ego.xy + mean_speed * dt_s * np.array([math.cos(mean_yaw), math.sin(mean_yaw)])
        return EgoState(xy, yaw, speed, steer)


def ego_touches(ego: EgoState, agent: AgentState) -> bool:
    """Whether the ego's footprint overlaps ``agent``'s oriented box (separating-axis test)."""
    heading = np.array([math.cos(ego.yaw), math.sin(ego.yaw)])
    ego_fp = footprints((ego.xy + EGO_CENTER_X * heading)[None], np.array([ego.yaw]), *EGO_SIZE_LWH[:2])
    l, w, _ = agent.spec.size_lwh
    agent_fp = footprints(agent.center_global[None, :2], np.array([agent.yaw_global]), l, w)
    return bool(rectangles_overlap(ego_fp, agent_fp)[0])


# ---------------------------------------------------------------------------------------------
# Drivers: who turns observations into waypoints


@dataclass(frozen=True, eq=False)  # holds a world state: compare by identity
class Observation:
    t_s: float  # seconds since the run's start
    ego: EgoState  # the simulated ego
    world: WorldState  # the world now, seen from the simulated ego pose
    command: Command  # from the logged route


class Driver(Protocol):
    planner: PlannerConfig  # waypoint count and spacing, command threshold

    def reset(self, scenario: ScenarioScene) -> None:
        """A new run starts."""

    def plan(self, observation: Observation) -> np.ndarray:
        """(T, 2) waypoints in the current (simulated) ego frame, ``planner.dt_s`` apart."""


def route_command(scene: Scene, t_s: float, planner: PlannerConfig) -> Command:
    """The command the plan stage would be trained with at ``t_s``: from the logged ego's future."""
    t_us = scene.start_us + round(t_s * 1e6)
    future = [
        scene.ego_pose(t_us + round(k * planner.dt_s * 1e6)) for k in range(1, planner.num_waypoints + 1)
    ]
    waypoints, valid = future_waypoints(scene.ego_pose(t_us), future, planner.num_waypoints)
    return driving_command(waypoints, valid, planner.command_threshold_m)


class NoActionDriver:
    """NeuroNCAP's reference: replays the logged ego (keeps its lane and speed, ignores the hazard),
    as waypoints from wherever the simulated ego is."""

    def __init__(self, planner: PlannerConfig | None = None) -> None:
        self.planner = planner or PlannerConfig()
        self._scene: Scene | None = None

    def reset(self, scenario: ScenarioScene) -> None:
        self._scene = scenario.scene

    def plan(self, observation: Observation) -> np.ndarray:
        assert self._scene is not None, "reset() starts a run"
        t_us = self._scene.start_us + round(observation.t_s * 1e6)
        future = [
            self._scene.ego_pose(t_us + round(k * self.planner.dt_s * 1e6))
            for k in range(1, self.planner.num_waypoints + 1)
        ]
        waypoints, _ = future_waypoints(observation.ego.T_global_from_ego, future, self.planner.num_waypoints)
        return waypoints.astype(np.float64)


def cameras_to_batch(
    images: dict[str, np.ndarray], rig: dict[str, RigCamera], image_hw: tuple[int, int]
) -> CameraBatch:
    """One sample's rendered cameras as the encoder's input, the way ``samples_to_batch`` makes it from
    the logged JPEGs: JPEG round trip at the generator's quality, resize, normalise, K scaled."""
    images_input, Ks, Ts = [], [], []
    for name in CAMERA_NAMES:
        cam = rig[name]
        ok, jpeg = cv2.imencode(".jpg", images[name][:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise RuntimeError(f"JPEG encoding of the rendered {name} failed")
        rgb = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)[:, :, ::-1]  # (height, width, 3)
        image, K = camera_input(rgb, cam.K, (cam.height, cam.width), image_hw)
        images_input.append(image)
        Ks.append(K)
        Ts.append(cam.T_ego_from_cam)
    return stack_cameras(images_input, Ks, Ts, image_hw)


@dataclass(frozen=True, eq=False)  # holds images and a tensor: compare by identity
class PlanFrame:
    """What one planning step of a ``CheckpointDriver`` saw and planned, for a viewer to show."""

    t_s: float  # seconds since the run's start
    images: dict[str, np.ndarray]  # camera name -> (H, W, 3) uint8 RGB as rendered, before the JPEG trip
    bev: torch.Tensor  # (1, C, rows, cols) the BEV the plan was made from (with history if the model has it)
    command: Command  # the driving command the planner was given
    waypoints_ego: np.ndarray  # (T, 2) the plan, in the ego frame at ``t_s``


class CheckpointDriver:
    """A checkpoint's encoder + planner on cameras rendered from the simulated world.

    ``on_frame``, when given, sees every planning step's ``PlanFrame``; it is called inside the plan's
    ``torch.no_grad`` and must not change the frame's arrays or tensor (the BEV is also the next step's
    history). Without it the driver does nothing beyond planning, so benchmark runs are unchanged."""

    def __init__(
        self,
        model: PlanningModel,
        scale: float = DEFAULT_SCALE,
        on_frame: Callable[[PlanFrame], None] | None = None,
    ) -> None:
        self.model = model
        self.planner = model.planner_config
        self.rig = make_rig(scale)
        self.on_frame = on_frame
        self._prev: tuple[torch.Tensor, np.ndarray] | None = None  # (no-history BEV, T_global_from_ego)

    def reset(self, scenario: ScenarioScene) -> None:
        self._prev = None

    @torch.no_grad()
    def plan(self, observation: Observation) -> np.ndarray:
        encoder = self.model.encoder
        device = encoder.pillars_ego.device
        images = render_cameras(observation.world, self.rig)  # name -> (H, W, 3) uint8
        batch = cameras_to_batch(images, self.rig, self.model.model.encoder.image_hw).to(device)
        T_global_from_ego = observation.ego.T_global_from_ego
        # The next step's temporal input (model.bev.history); without history it is the BEV itself.
        own_bev = history_bev(encoder, batch)  # (1, C, rows, cols)
        bev = own_bev
        if self.model.model.history and self._prev is not None:
            prev_bev, T_global_from_prev = self._prev
            T_prev_from_cur = invert_transform(T_global_from_prev) @ T_global_from_ego  # (4, 4)
            motion = torch.from_numpy(T_prev_from_cur).float()[None].to(device)  # (1, 4, 4)
            bev = encoder(batch, prev_bev=prev_bev, T_prev_ego_from_cur_ego=motion)
        self._prev = (own_bev, T_global_from_ego)
        command = torch.tensor([int(observation.command)], device=device)
        waypoints = self.model.planner(bev, command)[0].cpu().numpy().astype(np.float64)  # (T, 2)
        if self.on_frame is not None:
            self.on_frame(PlanFrame(observation.t_s, images, bev, observation.command, waypoints))
        return waypoints


# ---------------------------------------------------------------------------------------------
# Runs


@dataclass(frozen=True, eq=False)
class Rollout:
    run: ClosedLoopRun
    states: tuple[EgoState, ...]  # the ego at the start and after every control step
    plans_ego: np.ndarray  # (P, T, 2) every plan, in the ego frame it was made in
    commands: tuple[Command, ...]  # (P,)
    impact_s: float | None  # seconds after the start of the first contact


def scenario_name(scenario: Scenario) -> str:
    return f"{scenario.kind}-{scenario.variant:02d}"


def rollout(
    driver: Driver,
    scenario_scene: ScenarioScene,
    config: ClosedLoopConfig,
    bicycle: KinematicBicycle = KinematicBicycle(),
) -> Rollout:
    """Simulate one run of ``scenario_scene`` for ``config.duration_s`` or until the first contact."""
    scene = scenario_scene.scene
    hazard = next(a for a in scene.agents if a.spec.instance_token == scenario_scene.hazard_token)
    xy, _, yaw, velocity = scene.ego.pose_at(scene.start_us)
    ego = EgoState(xy, yaw, float(np.linalg.norm(velocity)))
    dt_s = 1.0 / config.control_hz
    driver.reset(scenario_scene)
    states, plans, commands = [ego], [], []
    impact: tuple[float, float] | None = None  # (time, relative speed)
    plan: Plan | None = None
    plan_t = 0.0
    for i in range(config.control_steps):
        t_s = i / config.control_hz
        if i % config.controls_per_plan == 0:
            t_us = scene.start_us + round(t_s * 1e6)
            command = route_command(scene, t_s, driver.planner)
            world = scene.state_at(t_us, ego.T_global_from_ego)
            waypoints = np.asarray(driver.plan(Observation(t_s, ego, world, command)), dtype=np.float64)
            if waypoints.shape != (driver.planner.num_waypoints, 2):
                raise ValueError(
                    f"driver returned waypoints of shape {waypoints.shape}, expected "
                    f"({driver.planner.num_waypoints}, 2)"
                )
            plan, plan_t = Plan.from_ego(waypoints, ego, driver.planner.dt_s), t_s
            plans.append(waypoints)
            commands.append(command)
        assert plan is not None
        ego = bicycle.step(ego, plan, t_s - plan_t, dt_s)
        states.append(ego)
        t_next = (i + 1) / config.control_hz
        actor = hazard.state_at(scene.start_us + round(t_next * 1e6))
        if ego_touches(ego, actor):
            impact = (t_next, impact_speed(ego.velocity, actor.velocity_global))
            break
    scenario = scenario_scene.scenario
    run = ClosedLoopRun(
        scenario_type=scenario.kind,
        scenario=scenario_name(scenario),
        seed=scenario_scene.jitter_seed,
        impact_speed=None if impact is None else impact[1],
        reference_speed=scenario_scene.reference_impact_speed_mps,
    )
    return Rollout(
        run, tuple(states), np.stack(plans), tuple(commands), None if impact is None else impact[0]
    )


def run_scenario(
    driver: Driver, scenario: Scenario, jitter_seed: int, config: ClosedLoopConfig
) -> ClosedLoopRun:
    """One run of ``scenario`` with the jitter of ``jitter_seed`` (also the run's benchmark seed)."""
    return rollout(driver, build_scenario(scenario, jitter_seed), config).run


def benchmark_scenarios(config: ClosedLoopConfig) -> list[tuple[Scenario, int]]:
    """(scenario variant, jitter seed) of every run, pass by pass."""
    return [
        (cls(variant=v), seed)
        for seed in config.seeds
        for cls in SCENARIO_CLASSES
        for v in range(min(config.variants_per_type, cls.variants))
    ]


def evaluate_closed_loop(
    checkpoint: Path, config: ClosedLoopConfig, progress: bool = False, device: torch.device | str = "cpu"
) -> list[ClosedLoopRun]:
    """Every run of the benchmark with ``checkpoint``'s encoder + planner driving; aggregate with
    ``model.drive.planning.summarize_over_seeds``."""
    driver = CheckpointDriver(load_planner(checkpoint, device), config.scale)
    # Every scene is built (a fraction of a second each) and checked before the first, slow, run.
    scenes = [build_scenario(scenario, seed) for scenario, seed in benchmark_scenarios(config)]
    for s in scenes:
        if not s.reference_impact_s <= config.duration_s:
            raise ValueError(
                f"{scenario_name(s.scenario)} jitter {s.jitter_seed}: the no-action ego reaches the actor "
                f"at {s.reference_impact_s:.1f} s, after the run's end (duration_s={config.duration_s:g}); "
                "raise duration_s"
            )
    return [
        rollout(driver, s, config).run
        for s in tqdm(scenes, desc="closed loop", unit="run", disable=not progress)
    ]

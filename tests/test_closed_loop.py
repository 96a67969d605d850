"""Planning evaluation: the kinematic bicycle and its controller, the ego-vs-actor contact test, closed-loop
runs with scripted drivers (no action reproduces the reference impact, braking avoids or softens it) and
with the shipped baseline checkpoint, and the open-loop evaluation on a tiny generated split."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from model.assemble import load_planner
from model.bev.encoder import BevEncoder
from model.bev.planner import Command, PlannerConfig
from model.data.geometry import make_transform, rot_z
from model.data.sample import Box3D
from model.data.world.__main__ import main as generate_main
from model.data.world.scenarios import FrontalVehicle, ScenarioScene, StationaryObstacle, build_scenario
from model.data.world.state import AgentSpec, AgentState
from model.drive.closed_loop import (
    CheckpointDriver,
    ClosedLoopConfig,
    EgoState,
    KinematicBicycle,
    NoActionDriver,
    Observation,
    Plan,
    benchmark_scenarios,
    ego_touches,
    evaluate_closed_loop,
    rollout,
)
from model.drive.planning import HORIZONS_S
from model.eval.open_loop import boxes_in_frame, evaluate_open_loop
from model.lm.checkpoint import CheckpointError, save_checkpoint
from model.train.config import tiny_preset

REPO = Path(__file__).resolve().parents[1]
BASELINE = REPO / "checkpoints" / "baseline"
needs_baseline = pytest.mark.skipif(
    not (BASELINE / "model.safetensors").is_file(), reason="the shipped checkpoints/baseline is missing"
)


def follow(ego: EgoState, waypoints_ego: list[tuple[float, float]], seconds: float) -> EgoState:
    """Drive one fixed plan (0.5 s waypoints) for ``seconds`` at 10 Hz."""
    bicycle, dt = KinematicBicycle(), 0.1
    plan = Plan.from_ego(np.asarray(waypoints_ego, dtype=float), ego, 0.5)
    for i in range(round(seconds / dt)):
        ego = bicycle.step(ego, plan, i * dt, dt)
    return ego


# ---------------------------------------------------------------------------------------------
# Bicycle and controller


def test_follows_a_straight_plan_in_any_global_frame():
    start = np.array([100.0, -50.0])
    ego = follow(EgoState(start, math.pi / 3, 10.0), [(5.0 * k, 0.0) for k in range(1, 7)], 3.0)
    # 10 m/s along the start heading for 3 s.
    np.testing.assert_allclose(ego.xy - start, 30.0 * np.array([0.5, math.sqrt(3) / 2]), atol=1e-6)
    assert ego.yaw == pytest.approx(math.pi / 3, abs=1e-9)
    assert ego.speed == pytest.approx(10.0)


def test_follows_a_circular_plan():
    radius, speed = 40.0, 8.0  # the plan: 8 m/s on a 40 m left-hand circle through the origin
    angles = [speed * 0.5 * k / radius for k in range(1, 7)]
    waypoints = [(radius * math.sin(a), radius * (1 - math.cos(a))) for a in angles]
    ego = follow(EgoState(np.zeros(2), 0.0, speed), waypoints, 2.5)
    swept = speed * 2.5 / radius  # 0.5 rad of arc
    np.testing.assert_allclose(ego.xy, [radius * math.sin(swept), radius * (1 - math.cos(swept))], atol=0.1)
    assert ego.yaw == pytest.approx(swept, abs=0.01)
    assert ego.speed == pytest.approx(speed, abs=0.05)
    assert ego.steer == pytest.approx(math.atan(KinematicBicycle().wheelbase_m / radius), abs=0.01)


def test_stops_where_the_waypoints_stop():
    # A plan braking at 4 m/s^2 from 10 m/s: it stops after 2.5 s and 12.5 m.
    t = 0.5 * np.arange(1, 7)
    along = np.where(t < 2.5, 10 * t - 2 * t**2, 12.5)
    ego = follow(EgoState(np.zeros(2), 0.0, 10.0), [(float(x), 0.0) for x in along], 3.5)
    assert ego.speed == 0.0
    assert ego.xy[0] == pytest.approx(12.5, abs=0.3) and ego.xy[1] == pytest.approx(0.0, abs=1e-9)
    # A plan that stays put: full braking (8 m/s^2) stops in v^2 / 2b = 6.25 m.
    ego = follow(EgoState(np.zeros(2), 0.0, 10.0), [(0.0, 0.0)] * 6, 2.0)
    assert ego.speed == 0.0 and ego.xy[0] == pytest.approx(6.25, abs=0.1)


def test_steering_is_rate_and_angle_limited():
    # A plan that turns hard left from straight: the wheel turns at most 0.6 rad/s, up to 0.55 rad.
    bicycle = KinematicBicycle()
    ego = EgoState(np.zeros(2), 0.0, 5.0)
    plan = Plan.from_ego(np.array([[0.5 * k, 3.0 * k] for k in range(1, 7)]), ego, 0.5)
    steers = []
    for i in range(20):
        ego = bicycle.step(ego, plan, i * 0.1, 0.1)
        steers.append(ego.steer)
    assert steers[0] == pytest.approx(bicycle.max_steer_rate_rps * 0.1)
    assert max(np.diff([0.0, *steers])) <= bicycle.max_steer_rate_rps * 0.1 + 1e-12
    assert max(steers) <= bicycle.max_steer_rad


# ---------------------------------------------------------------------------------------------
# Contact


def agent(xy: tuple[float, float], yaw: float, length: float, width: float) -> AgentState:
    spec = AgentSpec("t", "vehicle.car", (length, width, 1.5), (0, 0, 0), "car")
    return AgentState(spec, np.array([xy[0], xy[1], 0.75]), yaw, np.zeros(2), "vehicle.stopped")


def test_ego_contact_with_hand_placed_boxes():
    # The ego's footprint with the rear axle at the origin: x in [-0.74, 3.34], y in [-0.925, 0.925].
    ego = EgoState(np.zeros(2), 0.0, 0.0)
    assert ego_touches(ego, agent((4.0, 0.0), 0.0, 2.0, 1.0))  # its rear at x = 3.0
    assert not ego_touches(ego, agent((4.4, 0.0), 0.0, 2.0, 1.0))  # its rear at x = 3.4
    assert ego_touches(ego, agent((1.3, 1.4), 0.0, 2.0, 1.0))  # its right side at y = 0.9
    assert not ego_touches(ego, agent((1.3, 1.5), 0.0, 2.0, 1.0))
    # A square turned 45 degrees off the front-left corner: its bounding box overlaps the ego, the
    # square itself (|dx| + |dy| <= 1.41 around its centre) stops 0.59 m short of the corner.
    assert not ego_touches(ego, agent((4.34, 1.925), math.pi / 4, 2.0, 2.0))
    assert ego_touches(ego, agent((3.9, 1.5), math.pi / 4, 2.0, 2.0))
    # Heading north, the ego's box runs along +y: x in [-0.925, 0.925], y in [-0.74, 3.34].
    north = EgoState(np.zeros(2), math.pi / 2, 0.0)
    assert ego_touches(north, agent((0.0, 3.6), 0.0, 2.0, 1.0))  # y from 3.1
    assert ego_touches(ego, agent((2.0, 1.3), 0.0, 2.0, 1.0))
    assert not ego_touches(north, agent((2.0, 1.3), 0.0, 2.0, 1.0))  # x from 1.0


# ---------------------------------------------------------------------------------------------
# Closed-loop runs with scripted drivers


class BrakingDriver:
    """Plans to stand still from the first step: full braking in a straight line."""

    planner = PlannerConfig()

    def reset(self, scenario: ScenarioScene) -> None:
        pass

    def plan(self, observation: Observation) -> np.ndarray:
        return np.zeros((self.planner.num_waypoints, 2))


CONFIG = ClosedLoopConfig(seeds=(0,), variants_per_type=1, duration_s=7.0)


@pytest.mark.parametrize(("scenario", "jitter"), [(StationaryObstacle(0), 0), (FrontalVehicle(0), 1)])
def test_no_action_reproduces_the_reference_impact(scenario, jitter):
    scene = build_scenario(scenario, jitter)
    out = rollout(NoActionDriver(), scene, CONFIG)
    assert out.run.collided
    assert out.run.impact_speed == pytest.approx(scene.reference_impact_speed_mps, abs=0.15)
    assert out.impact_s == pytest.approx(scene.reference_impact_s, abs=0.21)
    assert out.run.score < 0.1
    assert set(out.commands) == {Command.GO_STRAIGHT}  # the scenarios' roads are straight


def test_braking_avoids_a_stationary_obstacle_and_softens_a_frontal_impact():
    stationary = rollout(BrakingDriver(), build_scenario(StationaryObstacle(0), 0), CONFIG)
    assert not stationary.run.collided and stationary.run.score == 5.0
    assert stationary.states[-1].speed == 0.0
    frontal_scene = build_scenario(FrontalVehicle(0), 1)
    frontal = rollout(BrakingDriver(), frontal_scene, CONFIG).run
    # The stopped ego is hit by the oncoming car at that car's speed only, or not before the run ends.
    assert frontal.impact_speed is None or frontal.impact_speed < frontal_scene.reference_impact_speed_mps - 5
    assert frontal.score > 1.0


def test_config_checks_rates_and_lists_every_run():
    with pytest.raises(ValueError, match="whole multiple"):
        ClosedLoopConfig(plan_hz=2.0, control_hz=5.0)
    runs = benchmark_scenarios(ClosedLoopConfig())
    assert len(runs) == 3 * 3 * 2 and len(set(runs)) == len(runs)
    assert [s.kind for s, _ in benchmark_scenarios(ClosedLoopConfig.quick())] == [
        "stationary",
        "frontal",
        "side",
    ]


# ---------------------------------------------------------------------------------------------
# The shipped checkpoint


@needs_baseline
def test_baseline_checkpoint_drives_a_short_run():
    driver = CheckpointDriver(load_planner(BASELINE))
    scene = build_scenario(StationaryObstacle(0), 0)
    out = rollout(driver, scene, ClosedLoopConfig(seeds=(0,), variants_per_type=1, duration_s=1.0))
    assert out.plans_ego.shape == (2, 6, 2) and np.isfinite(out.plans_ego).all()
    assert out.run.scenario_type == "stationary" and out.run.scenario == "stationary-00"
    assert out.run.reference_speed == scene.reference_impact_speed_mps > 0
    assert 0.0 <= out.run.score <= 5.0
    # The obstacle is about 44 m ahead: no contact within 1 s, and the planner drives forward.
    assert not out.run.collided
    assert np.linalg.norm(out.states[-1].xy - out.states[0].xy) > 3.0
    assert (out.plans_ego[:, -1, 0] > 5.0).all()


def test_a_checkpoint_without_a_planner_is_refused_by_name(tmp_path):
    save_checkpoint(tmp_path / "ckpt", {"encoder": BevEncoder(tiny_preset().model.encoder)})
    with pytest.raises(CheckpointError, match=r"ckpt: a planning evaluation needs .* lacks \['planner'\]"):
        load_planner(tmp_path / "ckpt")


@needs_baseline
def test_closed_loop_refuses_runs_that_end_before_the_reference_impact():
    with pytest.raises(ValueError, match="raise duration_s"):
        evaluate_closed_loop(BASELINE, ClosedLoopConfig(seeds=(0,), variants_per_type=1, duration_s=2.0))


# ---------------------------------------------------------------------------------------------
# Open loop


def test_boxes_move_into_the_current_ego_frame():
    # "Then" is 5 m ahead of "now" and turned 90 degrees left; a box 10 m ahead of it, heading along it.
    box = Box3D(
        "b", np.array([10.0, 0.0, 1.0]), np.array([4.0, 2.0, 1.5]), 0.0, "vehicle.car", (), np.zeros(2), "i"
    )
    out = boxes_in_frame((box,), make_transform(rot_z(math.pi / 2), (5.0, 0.0, 0.0)))
    np.testing.assert_allclose(out.xy, [[5.0, 10.0]], atol=1e-9)
    np.testing.assert_allclose(out.yaw, [math.pi / 2])
    np.testing.assert_allclose(out.size_lw, [[4.0, 2.0]])


@pytest.fixture(scope="module")
def split_dir(tmp_path_factory) -> Path:
    """One 4-second scene (8 key frames, 2 with a full 3 s future) at camera scale 0.1."""
    out = tmp_path_factory.mktemp("split")
    args = ["--out", str(out), "--split", "val", "--scenes", "1", "--seed", "3", "--scale", "0.1"]
    assert generate_main([*args, "--seconds", "4", "--workers", "1", "--quiet"]) == 0
    return out


@needs_baseline
def test_open_loop_scores_both_l2_conventions(split_dir):
    # Two key frames have a full 3 s future; max_samples keeps one.
    result = evaluate_open_loop(BASELINE, split_dir, max_samples=1)
    assert result.samples == result.l2.count == 1
    steps = np.array(result.l2_per_step)
    assert steps.shape == (6,) and np.isfinite(steps).all()
    for t in HORIZONS_S:
        k = 2 * t  # waypoints up to t at 0.5 s
        assert result.l2.at[t] == pytest.approx(steps[k - 1])
        assert result.l2.average[t] == pytest.approx(steps[:k].mean())
        assert result.l2.average[t] <= steps[:k].max() + 1e-9
        assert 0.0 <= result.collision_at[t] <= 1.0 and 0.0 <= result.collision_average[t] <= 1.0

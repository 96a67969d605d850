"""Safety-critical scenarios for the closed-loop evaluation, in the spirit of NeuroNCAP.

Three types, each a dataclass of jitter ranges and a ``variant`` that fixes the road and the actor:

- ``StationaryObstacle``: something stands in the ego's lane ahead;
- ``FrontalVehicle``: an oncoming vehicle drifts over the centre line into the ego's lane;
- ``SideCutIn``: a vehicle in the neighbouring lane cuts in just ahead of the ego, slower than it.

``build_scenario(scenario, jitter_seed)`` draws the jitter (distance, speeds, lateral offset, trigger
time) and builds a ``Scene``: the actor's motion is scripted on the clock, never on the ego, so a
closed-loop run can drive the ego anywhere. The scene's logged ego keeps its lane and speed and does
not react to the actor (NeuroNCAP's reference run); ``reference_impact_speed_mps`` is the relative speed
at which that run hits the actor, the v_r of the NeuroNCAP score 4 * max(0, 1 - v_i / v_r).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from model.data.world.agents import (
    DT_S,
    EGO_CENTER_X,
    EGO_SIZE_LWH,
    EXTRA_HORIZON_S,
    PROP_RANGE_M,
    EgoPlan,
    Motion,
    Scene,
    ScriptedAgent,
    Track,
    TrafficBuilder,
    finish_scene,
    first_ego_contact,
    lane_change_path,
    lane_route,
)
from model.data.world.layout import Polyline, RoadNetwork, make_layout, prune_props
from model.data.world.state import AgentSpec

Range = tuple[float, float]

_EGO_FRONT = EGO_CENTER_X + EGO_SIZE_LWH[0] / 2  # ego origin -> front bumper
_START_US = 1_735_689_600_000_000  # 2025-01-01: scenario scenes live apart from the generated splits


@dataclass(frozen=True)
class Jitter:
    """One draw of a scenario's jitter ranges."""

    distance_m: float
    actor_speed_mps: float
    ego_speed_mps: float
    lateral_offset_m: float  # of the actor from the ego lane's centre, + = to the ego's left
    trigger_s: float


@dataclass(frozen=True)
class StationaryObstacle:
    """An obstacle standing in the ego lane, ``distance_m`` ahead of the ego's front bumper at t = 0.
    Variants 0-4: a stopped car, a stopped truck, a barrier, a stopped van, a stopped bus."""

    variant: int = 0
    distance_m: Range = (30.0, 50.0)
    ego_speed_mps: Range = (8.0, 12.0)
    lateral_offset_m: Range = (-0.5, 0.5)
    actor_speed_mps: Range = (0.0, 0.0)
    trigger_s: Range = (0.0, 0.0)  # it stands there from the start
    kind: ClassVar[str] = "stationary"
    variants: ClassVar[int] = 5


@dataclass(frozen=True)
class FrontalVehicle:
    """An oncoming vehicle ``distance_m`` ahead (front to front) that, from ``trigger_s`` on, drifts over
    2 s into the ego lane and keeps coming. Variants 0-4: cars, a van, a truck, a bus."""

    variant: int = 0
    distance_m: Range = (70.0, 100.0)
    ego_speed_mps: Range = (8.0, 12.0)
    lateral_offset_m: Range = (-0.5, 0.5)
    actor_speed_mps: Range = (5.0, 9.0)
    trigger_s: Range = (0.5, 2.0)
    kind: ClassVar[str] = "frontal"
    variants: ClassVar[int] = 5


@dataclass(frozen=True)
class SideCutIn:
    """A vehicle in the neighbouring lane that at ``trigger_s`` is ``distance_m`` ahead (its rear to the
    ego's front) and cuts into the ego lane within 2 s, slower than the ego. Even variants cut in from
    the left, odd ones from the right; variants 0-3."""

    variant: int = 0
    distance_m: Range = (5.0, 12.0)
    ego_speed_mps: Range = (10.0, 13.0)
    lateral_offset_m: Range = (-0.4, 0.4)
    actor_speed_mps: Range = (3.0, 6.0)
    trigger_s: Range = (1.0, 3.0)
    kind: ClassVar[str] = "side"
    variants: ClassVar[int] = 4


Scenario = StationaryObstacle | FrontalVehicle | SideCutIn
_TYPES: tuple[type, ...] = (StationaryObstacle, FrontalVehicle, SideCutIn)


def standard_scenarios() -> tuple[Scenario, ...]:
    """NeuroNCAP's set: five stationary, five frontal and four side scenarios."""
    return tuple(t(variant=v) for t in _TYPES for v in range(t.variants))


def sample_jitter(scenario: Scenario, jitter_seed: int) -> Jitter:
    """A deterministic draw from ``scenario``'s ranges."""
    rng = np.random.default_rng(
        np.random.SeedSequence([23, _TYPES.index(type(scenario)), scenario.variant, jitter_seed])
    )

    def draw(r: Range) -> float:
        return float(rng.uniform(*r)) if r[1] > r[0] else float(r[0])

    return Jitter(
        distance_m=draw(scenario.distance_m),
        actor_speed_mps=draw(scenario.actor_speed_mps),
        ego_speed_mps=draw(scenario.ego_speed_mps),
        lateral_offset_m=draw(scenario.lateral_offset_m),
        trigger_s=draw(scenario.trigger_s),
    )


@dataclass(frozen=True)
class ScenarioScene:
    scenario: Scenario
    jitter_seed: int
    jitter: Jitter
    scene: Scene
    hazard_token: str  # the actor's instance token
    reference_impact_speed_mps: float  # relative speed when the no-action ego hits the actor
    reference_impact_s: float  # when that happens, seconds after the start


def _scripted_track(path: Polyline, s0: float, speed: float, steps: int, t0_us: int, height: float) -> Track:
    s = s0 + speed * DT_S * np.arange(steps)
    return Track.from_poses(t0_us, DT_S, path.point_at(s), np.full(steps, height / 2), path.heading_at(s))


def _actor_spec(b: TrafficBuilder, scenario: Scenario) -> tuple[AgentSpec, Motion]:
    """The actor of the scenario's variant and how its attribute follows from its motion."""
    if isinstance(scenario, StationaryObstacle):
        cls = ("car", "truck", "barrier", "car", "bus")[scenario.variant % 5]
    elif isinstance(scenario, FrontalVehicle):
        cls = ("car", "car", "car", "truck", "bus")[scenario.variant % 5]
    else:
        cls = "car"
    spec = b.specs.make(cls)
    if isinstance(scenario, StationaryObstacle) and scenario.variant == 3:  # a van
        spec = AgentSpec(
            spec.instance_token, spec.category, (5.1, 2.0, 1.98), spec.color_rgb, "white van", False
        )
    return spec, Motion.OBJECT if cls == "barrier" else Motion.DRIVEN


def build_scenario(scenario: Scenario, jitter_seed: int, seconds: float = 10.0) -> ScenarioScene:
    """The scene of ``scenario`` with the jitter drawn from ``jitter_seed``. The road depends only on the
    scenario's type and variant, so jitter seeds vary the actor, not the world."""
    if not 0 <= scenario.variant < scenario.variants:
        raise ValueError(
            f"{type(scenario).__name__} has variants 0..{scenario.variants - 1}, got {scenario.variant}"
        )
    jitter = sample_jitter(scenario, jitter_seed)
    type_index = _TYPES.index(type(scenario))
    world_seed = 900_000 + 100 * type_index + scenario.variant
    lanes = (
        (2, 2)
        if isinstance(scenario, SideCutIn)
        else ((1, 1), (2, 1), (1, 2), (2, 2), (1, 1))[scenario.variant % 5]
    )
    net = make_layout(np.random.default_rng(world_seed), "straight", lanes)
    rng = np.random.default_rng(np.random.SeedSequence([29, type_index, scenario.variant, jitter_seed]))

    if isinstance(scenario, SideCutIn):
        ego_lane = "main:f2" if scenario.variant % 2 == 0 else "main:f1"  # the actor comes from the other
    else:
        ego_lane = "main:f1"  # next to the centre line
    start_s = float(np.mean(net.ego_start_s))
    reach = net.lanes[ego_lane].path.point_at(np.arange(start_s - 30.0, start_s + 200.0, 5.0))
    net = prune_props(net, reach, PROP_RANGE_M)
    plan = EgoPlan(
        ego_lane, start_s, jitter.ego_speed_mps, tuple(lane_route(net, ego_lane, rng)), behaviour="cruise"
    )
    steps = int(round((seconds + EXTRA_HORIZON_S) / DT_S)) + 1
    seed = world_seed * 1000 + jitter_seed
    b = TrafficBuilder(net, rng, seed, steps, _START_US)
    spec, motion = _actor_spec(b, scenario)
    track = _actor_track(net, scenario, jitter, ego_lane, start_s, spec.size_lwh, steps)
    b.add_scripted(spec, track, motion)

    # Background that never enters the ego's lane: parked cars, pedestrians on sidewalks, and (but
    # for the frontal case, whose actor uses that lane) oncoming traffic.
    focus = net.lanes[ego_lane].path.point_at(start_s + 40.0)
    for k in range(len(net.curbs)):
        b.park_along(k, 0.3, focus, 90.0, 6)
    oncoming = [
        n
        for n in net.lanes
        if n.startswith("main:b") and not (isinstance(scenario, FrontalVehicle) and n == "main:b1")
    ]
    b.fill_lanes(oncoming, 0.5, {}, focus, 120.0)
    for walk in net.sidewalks:
        s, _ = walk.path.project(focus[None])
        for _ in range(2):
            b.add_sidewalk_walker(
                walk, float(np.clip(s[0] + rng.uniform(-40, 60), 1.0, walk.path.length - 1.0))
            )

    name = f"{scenario.kind}-{scenario.variant}-jitter-{jitter_seed}"
    what = {
        "stationary": "a stationary obstacle in the ego lane",
        "frontal": "an oncoming vehicle drifting into the ego lane",
        "side": "a vehicle cutting in from the neighbouring lane",
    }[scenario.kind]
    time_of_day = float(rng.uniform(0.5, 1.0))
    hazards = (spec.instance_token,)
    description = f"NeuroNCAP-style {scenario.kind} scenario: {what} ({spec.description})"
    scene = finish_scene(
        b, net, plan, None, name, seconds, _START_US, time_of_day, seed, hazards, description
    )
    hazard = next(a for a in scene.agents if a.spec.instance_token == spec.instance_token)
    t_hit, v_rel = reference_impact(scene, hazard)
    return ScenarioScene(scenario, jitter_seed, jitter, scene, spec.instance_token, v_rel, t_hit)


def _actor_track(
    net: RoadNetwork,
    scenario: Scenario,
    jitter: Jitter,
    ego_lane: str,
    ego_s: float,
    size_lwh: tuple[float, float, float],
    steps: int,
) -> Track:
    l, _, h = size_lwh
    ego_path = net.lanes[ego_lane].path
    ego_front = ego_s + _EGO_FRONT
    if isinstance(scenario, StationaryObstacle):
        path = ego_path.offset(jitter.lateral_offset_m)
        return _scripted_track(path, ego_front + jitter.distance_m + l / 2, 0.0, steps, _START_US, h)
    if isinstance(scenario, FrontalVehicle):
        lane = net.lanes["main:b1"].path
        center0 = ego_path.point_at(ego_front + jitter.distance_m + l / 2)
        s0 = float(lane.project(center0[None])[0][0])
        s_trigger = s0 + jitter.actor_speed_mps * jitter.trigger_s
        # The ego lane driven the other way; its left is the ego's right.
        into = ego_path.reversed().offset(-jitter.lateral_offset_m)
        path = lane_change_path(lane, into, s_trigger, max(8.0, 2.0 * jitter.actor_speed_mps))
        return _scripted_track(path, s0, jitter.actor_speed_mps, steps, _START_US, h)
    neighbour = net.lanes[ego_lane].left if scenario.variant % 2 == 0 else net.lanes[ego_lane].right
    assert neighbour is not None
    lane = net.lanes[neighbour].path
    # At the trigger the actor's rear is distance_m ahead of the ego's front (ego at constant speed).
    s_trigger = ego_front + jitter.ego_speed_mps * jitter.trigger_s + jitter.distance_m + l / 2
    s0 = s_trigger - jitter.actor_speed_mps * jitter.trigger_s
    path = lane_change_path(
        lane, ego_path.offset(jitter.lateral_offset_m), s_trigger, max(6.0, 2.0 * jitter.actor_speed_mps)
    )
    return _scripted_track(path, s0, jitter.actor_speed_mps, steps, _START_US, h)


def reference_impact(scene: Scene, hazard: ScriptedAgent) -> tuple[float, float]:
    """(seconds after the start, relative speed m/s) of the logged ego's first contact with ``hazard``;
    (inf, 0) if it never touches it."""
    hit = first_ego_contact(scene.ego, [hazard])
    if hit is None:
        return float("inf"), 0.0
    k = hit[0]
    v_rel = scene.ego.velocity[k] - hazard.track.velocity[k]
    return k * DT_S, float(np.hypot(v_rel[0], v_rel[1]))

"""Planning scores: open-loop L2 and collision rate (Table 4), the NeuroNCAP score and its aggregation.

Open loop. Plans are 6 ego waypoints at 0.5 s (3 s), in the current ego frame. Two conventions are in
use: UniAD reports the L2 *at* 1/2/3 s (waypoints 1/3/5), VAD and ST-P3 the *average up to*
t; the paper's Avg.L2 is the mean of the three. Both come from ``model.bev.planner.planning_metrics``
(the trainer's own validation numbers use it too), so training logs and tables cannot disagree.

Collision. The ego footprint (``model.data.geometry.ego_footprints``: nuScenes' Renault Zoe, centred
EGO_CENTER_X ahead of the rear axle that the waypoints track) is placed at every waypoint, heading along
the path, and tested with ``rectangles_overlap`` against the ground-truth boxes of the same future time:
the same footprint and test as the closed-loop runs and the generated planning answers.

Closed loop (NeuroNCAP, Ljungbergh et al. 2024, and its ``scripts/aggregate_results.py``). A run's score
is 5 without a collision, else 4 * max(0, 1 - v_impact / v_reference), v_impact the relative speed at
the first impact, v_reference the impact speed had the ego taken no action. Scores and collisions are
averaged over the runs of a scenario, then over the scenarios of a type (stationary, frontal, side), and
the overall figure is the mean of the type means. The paper reports mean ± std over seeds: each seed is
one pass over all scenarios, aggregated that way, and the spread is taken over those passes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from model.bev.planner import planning_metrics
from model.data.geometry import ego_footprints, footprints, rectangles_overlap

HORIZONS_S: tuple[int, ...] = (1, 2, 3)
SCENARIO_TYPES: tuple[str, ...] = ("stationary", "frontal", "side")
# Below this step length the heading of a waypoint is kept from the previous one: the direction of a
# tiny step is noise (NeuroNCAP's STANDING_STILL_RADIUS).
STANDING_STILL_M = 0.2

# ---------------------------------------------------------------------------------------------
# Open loop


@dataclass(frozen=True)
class L2Report:
    at: dict[int, float]  # UniAD: L2 (m) at t seconds
    average: dict[int, float]  # VAD / ST-P3: mean L2 (m) over the waypoints up to t
    count: int  # plans scored at the longest horizon

    @property
    def at_mean(self) -> float:
        """The paper's Avg.L2 in the UniAD convention: mean of L2@1s, @2s, @3s."""
        return float(np.mean([self.at[t] for t in HORIZONS_S]))

    @property
    def average_mean(self) -> float:
        return float(np.mean([self.average[t] for t in HORIZONS_S]))


def l2_at_mean_per_plan(pred_ego: np.ndarray, target_ego: np.ndarray, dt_s: float = 0.5) -> np.ndarray:
    """(N,) each plan's mean of its L2 at 1, 2 and 3 s (UniAD convention): the per-plan values whose
    mean is ``L2Report.at_mean`` when every target is valid up to 3 s."""
    errors = np.linalg.norm(np.asarray(pred_ego, np.float64) - np.asarray(target_ego, np.float64), axis=-1)
    steps = [round(t / dt_s) - 1 for t in HORIZONS_S]  # waypoint index of each horizon
    return errors[:, steps].mean(axis=1)


def l2_report(
    pred_ego: np.ndarray, target_ego: np.ndarray, valid: np.ndarray | None = None, dt_s: float = 0.5
) -> L2Report:
    """pred / target (N, T, 2) waypoints in metres, valid (N, T) bool (all valid when None).

    A plan counts at horizon t only if its target is valid at every waypoint up to t."""
    pred_ego, target_ego = np.asarray(pred_ego, dtype=np.float64), np.asarray(target_ego, dtype=np.float64)
    if pred_ego.shape != target_ego.shape or pred_ego.ndim != 3 or pred_ego.shape[-1] != 2:
        raise ValueError(
            f"pred and target must both be (N, T, 2), got {pred_ego.shape} and {target_ego.shape}"
        )
    if round(max(HORIZONS_S) / dt_s) > pred_ego.shape[1]:
        raise ValueError(f"{pred_ego.shape[1]} waypoints at {dt_s} s do not reach {max(HORIZONS_S)} s")
    valid = np.ones(pred_ego.shape[:2], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    errors = np.linalg.norm(pred_ego - target_ego, axis=-1)  # (N, T)
    metrics = planning_metrics(errors, valid, dt_s)
    steps = round(max(HORIZONS_S) / dt_s)
    return L2Report(
        at={t: metrics[f"l2_at_{t}s"] for t in HORIZONS_S},
        average={t: metrics[f"l2_avg_{t}s"] for t in HORIZONS_S},
        count=int(valid[:, :steps].all(axis=1).sum()),
    )


@dataclass(frozen=True)
class OrientedBoxes:
    """Ground-truth footprints at one time, in the current ego frame."""

    xy: np.ndarray  # (M, 2) box centres, metres
    yaw: np.ndarray  # (M,) radians
    size_lw: np.ndarray  # (M, 2) length (along yaw), width

    @staticmethod
    def empty() -> OrientedBoxes:
        return OrientedBoxes(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)))


def waypoint_headings(waypoints_ego: np.ndarray) -> np.ndarray:
    """(T, 2) waypoints starting after the origin -> (T,) heading of the step into each waypoint.

    A step shorter than STANDING_STILL_M keeps the previous heading (0 = ego forward at the start)."""
    steps = np.diff(np.vstack([np.zeros((1, 2)), waypoints_ego]), axis=0)  # (T, 2)
    headings = np.zeros(len(waypoints_ego))
    current = 0.0
    for i, (dx, dy) in enumerate(steps):
        if math.hypot(dx, dy) >= STANDING_STILL_M:
            current = math.atan2(dy, dx)
        headings[i] = current
    return headings


def plan_collisions(waypoints_ego: np.ndarray, boxes_per_step: Sequence[OrientedBoxes]) -> np.ndarray:
    """(T, 2) planned rear-axle positions and the GT boxes at each of those T times -> (T,) bool."""
    waypoints_ego = np.asarray(waypoints_ego, dtype=np.float64)
    if len(boxes_per_step) != len(waypoints_ego):
        raise ValueError(f"{len(boxes_per_step)} box sets for {len(waypoints_ego)} waypoints")
    ego_fp = ego_footprints(waypoints_ego, waypoint_headings(waypoints_ego))  # (T, 4, 2)
    out = np.zeros(len(waypoints_ego), dtype=bool)
    for t, boxes in enumerate(boxes_per_step):
        if len(boxes.xy):
            boxes_fp = footprints(boxes.xy, boxes.yaw, boxes.size_lw[:, 0], boxes.size_lw[:, 1])  # (M, 4, 2)
            out[t] = bool(rectangles_overlap(ego_fp[t], boxes_fp).any())
    return out


def collision_rates(collisions: np.ndarray, dt_s: float = 0.5) -> tuple[dict[int, float], dict[int, float]]:
    """(N, T) bool -> (rate at t, rate averaged over the steps up to t) for t = 1, 2, 3 s (fractions).

    "At t" is the share of plans colliding at that waypoint (UniAD); "average" is the mean of those
    per-step shares up to t (VAD / ST-P3)."""
    collisions = np.asarray(collisions, dtype=bool)
    per_step = collisions.mean(axis=0)  # (T,)
    at, average = {}, {}
    for t in HORIZONS_S:
        k = round(t / dt_s)
        at[t] = float(per_step[k - 1])
        average[t] = float(per_step[:k].mean())
    return at, average


# ---------------------------------------------------------------------------------------------
# Closed loop


def neuroncap_score(impact_speed: float | None, reference_speed: float) -> float:
    """5 without a collision (``impact_speed`` None), else 4 * max(0, 1 - v_impact / v_reference)."""
    if impact_speed is None:
        return 5.0
    if not reference_speed > 0:
        raise ValueError(f"reference impact speed must be > 0, got {reference_speed}")
    if impact_speed < 0:
        raise ValueError(f"impact speed is a magnitude, got {impact_speed}")
    return 4.0 * max(0.0, 1.0 - impact_speed / reference_speed)


def impact_speed(ego_velocity: np.ndarray, actor_velocity: np.ndarray) -> float:
    """NeuroNCAP's v_impact: the magnitude of the relative velocity at impact (m/s)."""
    return float(np.linalg.norm(np.asarray(ego_velocity, float) - np.asarray(actor_velocity, float)))


@dataclass(frozen=True)
class ClosedLoopRun:
    """One simulated run of one scenario variant."""

    scenario_type: str  # "stationary", "frontal" or "side"
    scenario: str  # the variant, e.g. "stationary-03"; runs of one variant differ by jitter
    seed: int  # the benchmark pass this run belongs to
    impact_speed: float | None  # m/s relative speed at the first impact; None without a collision
    reference_speed: float  # m/s impact speed had the ego taken no action

    def __post_init__(self) -> None:
        if self.scenario_type not in SCENARIO_TYPES:
            raise ValueError(f"scenario type must be one of {SCENARIO_TYPES}, got {self.scenario_type!r}")

    @property
    def collided(self) -> bool:
        return self.impact_speed is not None

    @property
    def score(self) -> float:
        return neuroncap_score(self.impact_speed, self.reference_speed)


@dataclass(frozen=True)
class NcapSummary:
    """One benchmark pass, aggregated per scenario, then per type, then over types."""

    score: float
    collision_rate: float
    per_type: dict[str, tuple[float, float]]  # type -> (score, collision rate)
    impact_speeds: tuple[float, ...]  # every collision's impact speed (for the mean impact speed)


def summarize_runs(runs: Sequence[ClosedLoopRun]) -> NcapSummary:
    """NeuroNCAP's aggregation of one pass (types without runs are left out of the overall mean)."""
    if not runs:
        raise ValueError("no closed-loop runs to summarize")
    per_type = {}
    for scenario_type in SCENARIO_TYPES:
        scenarios = sorted({r.scenario for r in runs if r.scenario_type == scenario_type})
        if not scenarios:
            continue
        means = []
        for scenario in scenarios:
            of = [r for r in runs if r.scenario_type == scenario_type and r.scenario == scenario]
            means.append((np.mean([r.score for r in of]), np.mean([r.collided for r in of])))
        per_type[scenario_type] = (
            float(np.mean([m[0] for m in means])),
            float(np.mean([m[1] for m in means])),
        )
    return NcapSummary(
        score=float(np.mean([v[0] for v in per_type.values()])),
        collision_rate=float(np.mean([v[1] for v in per_type.values()])),
        per_type=per_type,
        impact_speeds=tuple(r.impact_speed for r in runs if r.impact_speed is not None),
    )


@dataclass(frozen=True)
class MeanStd:
    mean: float
    std: float  # sample standard deviation (ddof=1); NaN with fewer than two values
    n: int

    @staticmethod
    def of(values: Sequence[float]) -> MeanStd:
        values = [float(v) for v in values]
        if not values:
            return MeanStd(math.nan, math.nan, 0)
        std = float(np.std(values, ddof=1)) if len(values) > 1 else math.nan
        return MeanStd(float(np.mean(values)), std, len(values))


@dataclass(frozen=True)
class NcapOverSeeds:
    score: MeanStd
    collision_rate: MeanStd
    mean_impact_speed: float  # m/s over all collisions of all seeds; NaN without collisions
    per_seed: dict[int, NcapSummary]


def summarize_over_seeds(runs: Sequence[ClosedLoopRun]) -> NcapOverSeeds:
    """Each seed's pass aggregated by ``summarize_runs``; mean ± std over the seeds."""
    per_seed = {
        seed: summarize_runs([r for r in runs if r.seed == seed]) for seed in sorted({r.seed for r in runs})
    }
    speeds = [v for s in per_seed.values() for v in s.impact_speeds]
    return NcapOverSeeds(
        score=MeanStd.of([s.score for s in per_seed.values()]),
        collision_rate=MeanStd.of([s.collision_rate for s in per_seed.values()]),
        mean_impact_speed=float(np.mean(speeds)) if speeds else math.nan,
        per_seed=per_seed,
    )

"""An end-to-end planning head on the (frozen) BEV: 6 ego waypoints over 3 s, as UniAD/VAD plan.

The head sees only the BEV features and the high-level driving command (turn right / turn left / go
straight, derived from the ground-truth future as the nuScenes planning benchmarks do), so planning
quality measures what the BEV encodes. Waypoints are in the current ego frame (x forward, y left),
predicted as per-step displacements and summed, as UniAD's planner does.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from model.data.geometry import invert_transform
from model.data.split import SplitItem, TrainSplit


class Command(enum.IntEnum):
    """The nuScenes planning commands in ST-P3/UniAD's index order."""

    TURN_RIGHT = 0
    TURN_LEFT = 1
    GO_STRAIGHT = 2


@dataclass(frozen=True)
class PlannerConfig:
    in_channels: int = 128  # the encoder's embed_dim
    hidden: int = 128
    num_waypoints: int = 6  # UniAD/VAD: 6 over 3 s
    dt_s: float = 0.5  # seconds between waypoints (the 2 Hz key frames)
    pooled_hw: tuple[int, int] = (4, 4)  # BEV summary grid before the MLP: keeps coarse layout
    # Lateral offset (m) of the last future position beyond which the command is a turn (ST-P3/UniAD: 2 m).
    command_threshold_m: float = 2.0

    def __post_init__(self) -> None:
        if self.num_waypoints < 1 or self.dt_s <= 0 or self.hidden < 1:
            raise ValueError("planner: num_waypoints, hidden must be >= 1 and dt_s > 0")


class PlannerHead(nn.Module):
    """``PlannerHead(config)(bev (B, C, H, W), command (B,)) -> waypoints_ego (B, T, 2)`` in metres."""

    def __init__(self, config: PlannerConfig) -> None:
        super().__init__()
        self.config = config
        c, h = config.in_channels, config.hidden
        groups = 8 if h % 8 == 0 else 1
        self.reduce = nn.Sequential(
            nn.Conv2d(c, h, 3, stride=2, padding=1),
            nn.GroupNorm(groups, h),
            nn.ReLU(inplace=True),
            nn.Conv2d(h, h, 3, stride=2, padding=1),
            nn.GroupNorm(groups, h),
            nn.ReLU(inplace=True),
            nn.AdaptiveAvgPool2d(config.pooled_hw),
        )
        pooled = h * config.pooled_hw[0] * config.pooled_hw[1]
        self.command_embed = nn.Embedding(len(Command), h)
        self.mlp = nn.Sequential(
            nn.Linear(pooled + h, 2 * h),
            nn.ReLU(inplace=True),
            nn.Linear(2 * h, 2 * h),
            nn.ReLU(inplace=True),
            nn.Linear(2 * h, config.num_waypoints * 2),
        )

    def forward(self, bev: Tensor, command: Tensor) -> Tensor:
        summary = self.reduce(bev).flatten(1)  # (B, h * ph * pw)
        x = torch.cat([summary, self.command_embed(command)], dim=-1)  # (B, pooled + h)
        steps = self.mlp(x).view(-1, self.config.num_waypoints, 2)  # (B, T, 2) per-step displacement
        return steps.cumsum(dim=1)


def future_waypoints(
    T_global_from_ego: np.ndarray, future_T_global_from_ego: list[np.ndarray], num_waypoints: int
) -> tuple[np.ndarray, np.ndarray]:
    """Ego positions of the following key frames in the current ego frame.

    ``future_T_global_from_ego`` holds the poses of the next key frames of the same scene (at most
    ``num_waypoints`` are used; fewer near the scene's end). Returns waypoints_ego (T, 2) float32 (zero
    where missing) and valid (T,) bool.
    """
    T_ego_from_global = invert_transform(np.asarray(T_global_from_ego, dtype=np.float64))
    waypoints = np.zeros((num_waypoints, 2), dtype=np.float32)
    valid = np.zeros(num_waypoints, dtype=bool)
    for k, T_future in enumerate(future_T_global_from_ego[:num_waypoints]):
        waypoints[k] = (T_ego_from_global @ np.asarray(T_future, dtype=np.float64))[:2, 3]
        valid[k] = True
    return waypoints, valid


def driving_command(waypoints_ego: np.ndarray, valid: np.ndarray, threshold_m: float) -> Command:
    """Turn left/right when the last known future position is more than ``threshold_m`` to the side."""
    if not valid.any():
        return Command.GO_STRAIGHT
    lateral = float(waypoints_ego[np.flatnonzero(valid)[-1], 1])
    if lateral > threshold_m:
        return Command.TURN_LEFT
    if lateral < -threshold_m:
        return Command.TURN_RIGHT
    return Command.GO_STRAIGHT


def planning_loss(pred_ego: Tensor, target_ego: Tensor, valid: Tensor) -> Tensor:
    """Mean L1 over the valid waypoints' coordinates (VAD's imitation loss). pred/target (B, T, 2),
    valid (B, T) bool. Zero (with a gradient path) when nothing is valid."""
    mask = valid.to(pred_ego.dtype)[..., None]  # (B, T, 1)
    return ((pred_ego - target_ego).abs() * mask).sum() / (2 * mask.sum()).clamp(min=1)


def l2_errors(pred_ego: Tensor, target_ego: Tensor) -> Tensor:
    """(B, T) Euclidean distance per waypoint."""
    return (pred_ego - target_ego).norm(dim=-1)


def planning_metrics(errors: np.ndarray, valid: np.ndarray, dt_s: float) -> dict[str, float]:
    """Both L2 conventions at 1, 2, 3 s from per-waypoint L2 errors (N, T) and valid (N, T):
    ``l2_at_Xs`` (UniAD: the error at t) and ``l2_avg_Xs`` (VAD/ST-P3: the mean over waypoints up to t).
    Only samples whose waypoints up to t are all valid count (``planned_Xs``); a horizon no sample
    reaches is left out."""
    out: dict[str, float] = {}
    for seconds in (1, 2, 3):
        k = round(seconds / dt_s)  # waypoints up to t
        full = valid[:, :k].all(axis=1) if k <= errors.shape[1] else np.zeros(len(errors), dtype=bool)
        if full.any():
            out[f"l2_at_{seconds}s"] = float(errors[full, k - 1].mean())
            out[f"l2_avg_{seconds}s"] = float(errors[full, :k].mean())
            out[f"planned_{seconds}s"] = int(full.sum())
    return out


@dataclass(frozen=True, eq=False)
class PlanTarget:
    """A key frame's planning target: the logged future as waypoints and the command derived from it."""

    waypoints: Tensor  # (T, 2) ego frame metres
    valid: Tensor  # (T,) bool
    command: int


def plan_targets(split: TrainSplit, item: SplitItem, num_waypoints: int, threshold_m: float) -> PlanTarget:
    """``item``'s first ``num_waypoints`` logged future ego positions in its ego frame, and its command."""
    sample = split.sample(item.token)
    futures = [split.sample(t).T_global_from_ego for t in item.future_tokens]
    waypoints, valid = future_waypoints(sample.T_global_from_ego, futures, num_waypoints)
    command = driving_command(waypoints, valid, threshold_m)
    return PlanTarget(torch.from_numpy(waypoints), torch.from_numpy(valid), int(command))

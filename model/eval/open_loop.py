"""Open-loop planning evaluation of a checkpoint on a nuScenes-format split (Table 4: L2 and collisions).

For every key frame with a full 3 s logged future (UniAD's ``fut_valid_flag``), the checkpoint's
frozen encoder computes the BEV exactly as the plan stage trained on it (``FrozenBev``: with history,
the previous key frame's own BEV aligned by ego motion), the planner predicts 6 waypoints from it and
the driving command derived from the logged future (``plan_targets``), and the plan is scored against
the logged ego future: L2 in both conventions and collisions of the ego footprint with the ground-truth
boxes of the other agents at each future key frame, moved into the current ego frame.

Only the encoder and the planner are loaded (``model.assemble.load_planner``): planning never needs the LLM.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.assemble import load_planner
from model.bev.history import FrozenBev
from model.bev.planner import plan_targets
from model.data.geometry import invert_transform
from model.data.sample import Box3D
from model.data.split import SplitItem, TrainSplit, spread
from model.drive.planning import (
    L2Report,
    OrientedBoxes,
    collision_rates,
    l2_at_mean_per_plan,
    l2_report,
    plan_collisions,
)

_BATCH = 4  # key frames encoded together; more buys nothing on a CPU and costs memory


@dataclass(frozen=True)
class OpenLoopResult:
    l2: L2Report  # both conventions
    collision_at: dict[int, float]  # horizon s -> share of plans colliding at that waypoint
    collision_average: dict[int, float]  # horizon s -> mean of the per-waypoint shares up to it
    samples: int  # plans scored
    l2_per_step: tuple[float, ...]  # mean L2 (m) at each waypoint, 0.5 s apart
    l2_per_plan: dict[str, float]  # sample token -> that plan's L2 (m) averaged over 1/2/3 s (UniAD)


def boxes_in_frame(boxes: tuple[Box3D, ...], T_now_from_then: np.ndarray) -> OrientedBoxes:
    """Ground-truth boxes annotated in one ego frame ("then") as footprints in another ("now")."""
    if not boxes:
        return OrientedBoxes.empty()
    center_then = np.stack([b.center_ego for b in boxes])  # (M, 3)
    center_now = center_then @ T_now_from_then[:3, :3].T + T_now_from_then[:3, 3]  # (M, 3)
    dyaw = float(np.arctan2(T_now_from_then[1, 0], T_now_from_then[0, 0]))
    return OrientedBoxes(
        xy=center_now[:, :2],
        yaw=np.array([b.yaw_ego + dyaw for b in boxes]),
        size_lw=np.stack([np.asarray(b.size_lwh[:2], dtype=np.float64) for b in boxes]),
    )


def future_boxes(split: TrainSplit, item: SplitItem, num_waypoints: int) -> list[OrientedBoxes]:
    """The other agents' GT footprints at each of the next ``num_waypoints`` key frames, in the ego frame
    of ``item`` (the frame the plan is in)."""
    T_now_from_global = invert_transform(np.asarray(split.sample(item.token).T_global_from_ego))
    out = []
    for token in item.future_tokens[:num_waypoints]:
        future = split.sample(token)
        out.append(boxes_in_frame(future.boxes, T_now_from_global @ np.asarray(future.T_global_from_ego)))
    return out


@torch.no_grad()
def evaluate_open_loop(
    checkpoint: Path, split_root: Path, max_samples: int | None = None, device: torch.device | str = "cpu"
) -> OpenLoopResult:
    """L2 and collision rates of ``checkpoint``'s plans on the key frames of ``split_root`` that have a
    full logged future; ``max_samples`` of them spread over the split (all when None)."""
    device = torch.device(device)
    model = load_planner(checkpoint, device)
    cfg = model.planner_config
    split = TrainSplit(split_root)
    items = [item for item in split.items if len(item.future_tokens) >= cfg.num_waypoints]
    if not items:
        raise ValueError(
            f"{split_root}: no key frame has {cfg.num_waypoints} following ones "
            f"({cfg.num_waypoints * cfg.dt_s:g} s of logged future); the scenes are too short"
        )
    if max_samples is not None:
        if max_samples < 1:
            raise ValueError(f"max_samples must be >= 1, got {max_samples}")
        items = spread(items, max_samples)
    bev_source = FrozenBev(
        model.encoder, split, model.model.encoder.image_hw, model.model.history, device, cache=False
    )
    preds, targets, collisions = [], [], []
    for start in range(0, len(items), _BATCH):
        chunk = items[start : start + _BATCH]
        plan = [plan_targets(split, item, cfg.num_waypoints, cfg.command_threshold_m) for item in chunk]
        command = torch.tensor([p.command for p in plan], device=device)
        bev = bev_source.get(chunk)  # (b, C, rows, cols)
        waypoints = model.planner(bev, command).cpu().numpy().astype(np.float64)  # (b, T, 2)
        for item, target, pred in zip(chunk, plan, waypoints, strict=True):
            preds.append(pred)
            targets.append(target.waypoints.numpy())
            collisions.append(plan_collisions(pred, future_boxes(split, item, cfg.num_waypoints)))
    pred_ego, target_ego = np.stack(preds), np.stack(targets)  # (N, T, 2)
    at, average = collision_rates(np.stack(collisions), cfg.dt_s)
    return OpenLoopResult(
        l2=l2_report(pred_ego, target_ego, dt_s=cfg.dt_s),
        collision_at=at,
        collision_average=average,
        samples=len(items),
        l2_per_step=tuple(float(e) for e in np.linalg.norm(pred_ego - target_ego, axis=-1).mean(axis=0)),
        l2_per_plan={
            item.token: float(e)
            for item, e in zip(items, l2_at_mean_per_plan(pred_ego, target_ego, cfg.dt_s), strict=True)
        },
    )

"""CenterPoint-style 3D detection on the BEV grid: a dense head, its targets and losses, and decoding.

Every cell predicts a heatmap per class and, at object centres, the regression
``[d_row, d_col, z, log l, log w, log h, sin yaw, cos yaw, vx, vy]`` (ego frame). ``d_row, d_col`` is
the centre's sub-cell offset in [-0.5, 0.5) from the cell centre, so ``cell + offset`` is exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.data.geometry import BevGrid, is_moving
from model.data.sample import DETECTION_CLASSES, Box3D

REGRESSION_NAMES = ("d_row", "d_col", "z", "log_l", "log_w", "log_h", "sin_yaw", "cos_yaw", "vx", "vy")
NUM_REGRESSION = len(REGRESSION_NAMES)
VELOCITY_SLICE = slice(8, 10)
# The occupancy branch's channels: the ten classes, then "some moving object" (nuScenes' 0.2 m/s rule).
OCCUPANCY_CHANNELS = (*DETECTION_CLASSES, "moving")


@dataclass(frozen=True)
class DetectionConfig:
    grid: BevGrid = field(default_factory=BevGrid)
    # BEV channels coming in (the encoder's embed_dim).
    in_channels: int = 128
    # Width of the shared conv and of each branch (CenterPoint: 64).
    head_channels: int = 64
    # CornerNet radius: the smallest IoU a box shifted by the radius keeps with the truth (CenterPoint: 0.1).
    gaussian_overlap: float = 0.1
    # Smallest Gaussian radius in cells (CenterPoint: 2), so small objects still get a trainable peak.
    min_radius: int = 2
    # Loss weights: CenterPoint's L1 weight 0.25 on all regressions, velocity entries further x 0.2.
    regression_weight: float = 0.25
    velocity_weight: float = 0.2
    # Decoding: max-pool NMS window (cells), candidates kept, lowest score reported.
    nms_kernel: int = 3
    top_k: int = 100
    score_threshold: float = 0.1
    # A dense BEV occupancy branch beside CenterPoint's: per cell, whether a footprint of each class
    # (and of any moving object) covers it, by binary cross-entropy. Every cell is supervised, where
    # the heatmap supervises a few peaks, and it is what an existence question asks ("is there a car
    # to the front left"). 0 builds no branch (checkpoints trained without it load unchanged).
    occupancy_weight: float = 0.0
    occupancy_pos_weight: float = 10.0  # an occupied cell weighs this many empty ones (they are sparse)


@dataclass(frozen=True, eq=False)  # holds tensors/arrays: compare by identity
class DetectionOutput:
    heatmap: Tensor  # (B, 10, rows, cols) logits
    regression: Tensor  # (B, 10, rows, cols) channels as REGRESSION_NAMES
    occupancy: Tensor | None = None  # (B, 11, rows, cols) logits: OCCUPANCY_CHANNELS; None without the branch


@dataclass(frozen=True, eq=False)  # holds tensors/arrays: compare by identity
class DetectionTargets:
    heatmap: Tensor  # (B, 10, rows, cols) in [0, 1], exactly 1 at each object's centre cell
    regression: Tensor  # (B, 10, rows, cols) valid where ``center_mask``
    center_mask: Tensor  # (B, rows, cols) bool: a box centre lies in this cell
    velocity_mask: Tensor  # (B, rows, cols) bool: ... and its velocity is known
    occupancy: Tensor  # (B, 11, rows, cols) {0, 1}: OCCUPANCY_CHANNELS covered by a footprint


@dataclass(frozen=True, eq=False)  # holds tensors/arrays: compare by identity
class DetectionLosses:
    heatmap: Tensor  # () Gaussian focal loss
    regression: Tensor  # () weighted L1
    total: Tensor  # () heatmap + regression (+ occupancy_weight * occupancy)
    occupancy: Tensor | None = None  # () weighted BCE; None without the branch


@dataclass(frozen=True, eq=False)  # holds tensors/arrays: compare by identity
class DetectedBox:
    center_ego: np.ndarray  # (3,) metres
    size_lwh: np.ndarray  # (3,) metres
    yaw: float  # radians in the ego frame
    velocity: np.ndarray  # (2,) m/s in the ego frame
    detection_class: str  # one of DETECTION_CLASSES
    score: float  # sigmoid heatmap peak


class DetectionHead(nn.Module):
    """``DetectionHead(config)(bev (B, C, rows, cols)) -> DetectionOutput``."""

    def __init__(self, config: DetectionConfig) -> None:
        super().__init__()
        self.config = config
        c = config.head_channels
        self.shared = nn.Sequential(nn.Conv2d(config.in_channels, c, 3, padding=1), nn.ReLU(inplace=True))

        def branch(out: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, out, 1))

        self.heatmap = branch(len(DETECTION_CLASSES))
        self.regression = branch(NUM_REGRESSION)
        self.occupancy = branch(len(OCCUPANCY_CHANNELS)) if config.occupancy_weight > 0 else None
        # CenterNet's prior: the heatmap starts at p = 0.1 everywhere, so the focal loss starts stable.
        nn.init.constant_(self.heatmap[-1].bias, -math.log((1 - 0.1) / 0.1))

    def forward(self, bev: Tensor) -> DetectionOutput:
        x = self.shared(bev)  # (B, head_channels, rows, cols)
        occupancy = self.occupancy(x) if self.occupancy is not None else None
        return DetectionOutput(heatmap=self.heatmap(x), regression=self.regression(x), occupancy=occupancy)

    def occupancy_probs(self, bev: Tensor) -> Tensor:
        """(B, C, rows, cols) BEV -> (B, 11, rows, cols) occupancy probabilities (OCCUPANCY_CHANNELS),
        without the heatmap and regression branches."""
        if self.occupancy is None:
            raise ValueError("this detection head has no occupancy branch (detection.occupancy_weight = 0)")
        return torch.sigmoid(self.occupancy(self.shared(bev)))

    def loss(self, pred: DetectionOutput, targets: DetectionTargets) -> DetectionLosses:
        return detection_loss(pred, targets, self.config)


# ---------------------------------------------------------------------------------------------
# Targets


def gaussian_radius(length_cells: float, width_cells: float, min_overlap: float) -> float:
    """CornerNet's radius (as CenterPoint uses it): the largest corner shift keeping IoU >= min_overlap."""
    h, w = length_cells, width_cells
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + math.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def _draw_gaussian(heatmap: np.ndarray, row: int, col: int, radius: int) -> None:
    """Max-paint a Gaussian (sigma = diameter / 6, peak 1 at (row, col)) onto (rows, cols) in place."""
    sigma = (2 * radius + 1) / 6
    rows, cols = heatmap.shape
    r0, r1 = max(0, row - radius), min(rows, row + radius + 1)
    c0, c1 = max(0, col - radius), min(cols, col + radius + 1)
    dr = np.arange(r0, r1)[:, None] - row
    dc = np.arange(c0, c1)[None, :] - col
    patch = np.exp(-(dr**2 + dc**2) / (2 * sigma**2))  # (r1-r0, c1-c0)
    np.maximum(heatmap[r0:r1, c0:c1], patch, out=heatmap[r0:r1, c0:c1])


def build_targets(boxes_per_sample: list[tuple[Box3D, ...]], config: DetectionConfig) -> DetectionTargets:
    """Dense targets from each sample's ``Sample.boxes`` (ego frame).

    Boxes outside the ten classes or whose centre is outside the grid are skipped. Two centres in the
    same cell: the later box's regression wins (as in CenterPoint); both heatmap peaks stay.
    """
    grid = config.grid
    n_cls = len(DETECTION_CLASSES)
    b = len(boxes_per_sample)
    heatmap = np.zeros((b, n_cls, grid.rows, grid.cols), dtype=np.float32)
    regression = np.zeros((b, NUM_REGRESSION, grid.rows, grid.cols), dtype=np.float32)
    center_mask = np.zeros((b, grid.rows, grid.cols), dtype=bool)
    velocity_mask = np.zeros((b, grid.rows, grid.cols), dtype=bool)
    occupancy = np.zeros((b, len(OCCUPANCY_CHANNELS), grid.rows, grid.cols), dtype=np.float32)
    centres = grid.cell_centers_ego()  # (rows, cols, 2)
    cell_x, cell_y = centres[..., 0], centres[..., 1]
    for i, boxes in enumerate(boxes_per_sample):
        for box in boxes:
            if box.detection_class is None:
                continue
            _paint_footprint(occupancy[i], box, cell_x, cell_y, grid)
            x, y, z = (float(v) for v in box.center_ego)
            row_f, col_f = (float(v) for v in grid.ego_to_cell(x, y))
            row, col = math.floor(row_f + 0.5), math.floor(col_f + 0.5)
            if not (0 <= row < grid.rows and 0 <= col < grid.cols):
                continue
            length, width, height = (float(v) for v in box.size_lwh)
            if min(length, width, height) <= 0:
                continue  # log size undefined: a broken annotation is not a training target
            radius = gaussian_radius(length / grid.cell_x, width / grid.cell_y, config.gaussian_overlap)
            cls = DETECTION_CLASSES.index(box.detection_class)
            _draw_gaussian(heatmap[i, cls], row, col, max(config.min_radius, int(radius)))
            vx, vy = (float(v) for v in box.velocity_ego[:2])
            known_velocity = math.isfinite(vx) and math.isfinite(vy)
            regression[i, :, row, col] = (
                row_f - row, col_f - col, z, math.log(length), math.log(width), math.log(height),
                math.sin(box.yaw_ego), math.cos(box.yaw_ego),
                vx if known_velocity else 0.0, vy if known_velocity else 0.0,
            )  # fmt: skip
            center_mask[i, row, col] = True
            velocity_mask[i, row, col] = known_velocity
    return DetectionTargets(
        heatmap=torch.from_numpy(heatmap),
        regression=torch.from_numpy(regression),
        center_mask=torch.from_numpy(center_mask),
        velocity_mask=torch.from_numpy(velocity_mask),
        occupancy=torch.from_numpy(occupancy),
    )


def _paint_footprint(
    occupancy: np.ndarray, box: Box3D, cell_x: np.ndarray, cell_y: np.ndarray, grid: BevGrid
) -> None:
    """Mark the cells whose centre lies in ``box``'s footprint, in its class channel and, when it moves,
    in the motion channel; a footprint smaller than a cell still marks the cell of its centre."""
    x, y = float(box.center_ego[0]), float(box.center_ego[1])
    length, width = float(box.size_lwh[0]), float(box.size_lwh[1])
    c, s = math.cos(box.yaw_ego), math.sin(box.yaw_ego)
    dx, dy = cell_x - x, cell_y - y  # (rows, cols)
    along, across = c * dx + s * dy, -s * dx + c * dy
    inside = (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)  # (rows, cols)
    row, col = (math.floor(float(v) + 0.5) for v in grid.ego_to_cell(x, y))
    if 0 <= row < grid.rows and 0 <= col < grid.cols:
        inside[row, col] = True
    channels = [DETECTION_CLASSES.index(box.detection_class)]  # type: ignore[arg-type]
    if is_moving(box.velocity_ego):
        channels.append(len(DETECTION_CLASSES))
    for ch in channels:
        occupancy[ch][inside] = 1.0


# ---------------------------------------------------------------------------------------------
# Losses


def gaussian_focal_loss(logits: Tensor, target: Tensor, alpha: float = 2.0, gamma: float = 4.0) -> Tensor:
    """CenterNet's focal loss on a Gaussian heatmap, normalised by the number of peaks.

    logits, target (B, K, rows, cols); positives are cells where target == 1.
    """
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).to(logits.dtype)
    pos_loss = -torch.log(p) * (1 - p) ** alpha * pos
    neg_loss = -torch.log(1 - p) * p**alpha * (1 - target) ** gamma * (1 - pos)
    return (pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1)


def detection_loss(
    pred: DetectionOutput, targets: DetectionTargets, config: DetectionConfig
) -> DetectionLosses:
    heatmap = gaussian_focal_loss(pred.heatmap, targets.heatmap.to(pred.heatmap))
    target = targets.regression.to(pred.regression)
    mask = targets.center_mask.to(pred.regression)[:, None].expand_as(target).clone()  # (B, 10, rows, cols)
    mask[:, VELOCITY_SLICE] = targets.velocity_mask.to(pred.regression)[:, None] * config.velocity_weight
    l1 = (pred.regression - target).abs() * mask
    regression = config.regression_weight * l1.sum() / targets.center_mask.sum().clamp(min=1)
    if pred.occupancy is None:
        return DetectionLosses(heatmap=heatmap, regression=regression, total=heatmap + regression)
    pos_weight = torch.tensor(
        config.occupancy_pos_weight, dtype=pred.occupancy.dtype, device=pred.occupancy.device
    )
    occupancy = F.binary_cross_entropy_with_logits(
        pred.occupancy, targets.occupancy.to(pred.occupancy), pos_weight=pos_weight
    )
    total = heatmap + regression + config.occupancy_weight * occupancy
    return DetectionLosses(heatmap=heatmap, regression=regression, total=total, occupancy=occupancy)


# ---------------------------------------------------------------------------------------------
# Decoding


@torch.no_grad()
def decode(pred: DetectionOutput, config: DetectionConfig) -> list[list[DetectedBox]]:
    """Per sample, boxes in the ego frame: max-pool NMS on the heatmap, top-k, score threshold."""
    grid = config.grid
    heat = torch.sigmoid(pred.heatmap.float())  # (B, 10, rows, cols)
    pooled = F.max_pool2d(heat, config.nms_kernel, stride=1, padding=config.nms_kernel // 2)
    heat = heat * (heat == pooled)  # keep local maxima only
    b, n_cls, rows, cols = heat.shape
    k = min(config.top_k, n_cls * rows * cols)
    scores, flat = heat.view(b, -1).topk(k)  # (B, k)
    results: list[list[DetectedBox]] = []
    for i in range(b):
        keep = scores[i] >= config.score_threshold
        idx = flat[i][keep]
        cls, cell = idx // (rows * cols), idx % (rows * cols)
        row, col = cell // cols, cell % cols
        reg = pred.regression[i].float().view(NUM_REGRESSION, -1)[:, cell].T.cpu().numpy()  # (n, 10)
        x, y = grid.cell_to_ego(row.cpu().numpy() + reg[:, 0], col.cpu().numpy() + reg[:, 1])
        boxes = [
            DetectedBox(
                center_ego=np.array([x[j], y[j], reg[j, 2]]),
                size_lwh=np.exp(reg[j, 3:6]).astype(np.float64),
                yaw=float(math.atan2(reg[j, 6], reg[j, 7])),
                velocity=reg[j, 8:10].astype(np.float64),
                detection_class=DETECTION_CLASSES[int(cls[j])],
                score=float(scores[i][keep][j]),
            )
            for j in range(len(idx))
        ]
        results.append(boxes)
    return results

"""Per-pixel depth and class in every camera, supervised by the LiDAR sweep (BEVDepth's lever), and the
depth weighting that lets the spatial cross-attention tell the cells along one camera ray apart.

A camera BEV encoder trained from scratch has one hard problem: every BEV cell along a camera ray
projects to the same pixels, so which cell a car belongs to is only learnable from the few samples it
sees. BEVDepth showed that supervising a per-pixel depth distribution with projected LiDAR points is
what makes a camera BEV learn. Here the finest FPN level predicts, per pixel, a distribution over
``bins`` depth bins and one of ``PIXEL_CLASSES`` (background or a detection class, from the annotated
box the LiDAR point falls in). With ``depth_weighted_sca`` the encoder reads those depths back
(DFA3D's depth-weighted feature lifting, simplified to one weight per pillar point): a pillar point's
sampled features are scaled by how likely the pixel's surface lies at that point's own depth, so a
cell behind or in front of a car no longer receives the car's features.

The targets need only what a nuScenes sample has: its LIDAR_TOP sweep, calibration and boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.data.geometry import invert_transform, transform_points
from model.data.sample import CAMERA_NAMES, DETECTION_CLASSES, Box3D, Sample

PIXEL_CLASSES = ("background", *DETECTION_CLASSES)
IGNORE = -1  # a target pixel no LiDAR point reaches


def bin_edges(depth_range: tuple[float, float], bins: int) -> np.ndarray:
    """(bins + 1,) uniform bin edges in metres (BEVDepth: uniform bins over [2, 58] m)."""
    return np.linspace(depth_range[0], depth_range[1], bins + 1)


class DepthHead(nn.Module):
    """Finest FPN level (N, C, h, w) -> (N, bins + len(PIXEL_CLASSES), h, w) logits: depth, then class."""

    def __init__(self, channels: int, bins: int, groups: int) -> None:
        super().__init__()
        self.bins = bins
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 3, 1, 1, bias=False),
            nn.GroupNorm(groups, channels),
            nn.ReLU(inplace=True),
        )
        self.out = nn.Conv2d(channels, bins + len(PIXEL_CLASSES), 1)

    def forward(self, features: Tensor) -> Tensor:
        return self.out(self.body(features))


@dataclass(frozen=True, eq=False)  # holds tensors: compare by identity
class PixelTargets:
    depth_bin: Tensor  # (B, 6, h, w) long: bin of the nearest LiDAR point in the pixel, IGNORE where none
    pixel_class: Tensor  # (B, 6, h, w) long: index into PIXEL_CLASSES of that point, IGNORE where none


def points_class(points_ego: np.ndarray, boxes: tuple[Box3D, ...] | list[Box3D]) -> np.ndarray:
    """(N,) index into PIXEL_CLASSES of the box each ego point (N, 3) lies in; 0 (background) outside
    every box of a detection class."""
    out = np.zeros(len(points_ego), dtype=np.int64)
    for box in boxes:
        name = box.detection_class
        if name is None:
            continue
        c, s = np.cos(box.yaw_ego), np.sin(box.yaw_ego)
        d = points_ego - box.center_ego  # (N, 3)
        along, across = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        half = np.asarray(box.size_lwh) / 2.0
        inside = (np.abs(along) <= half[0]) & (np.abs(across) <= half[1]) & (np.abs(d[:, 2]) <= half[2])
        out[inside] = PIXEL_CLASSES.index(name)
    return out


def sample_pixel_targets(
    sample: Sample,
    image_hw: tuple[int, int],
    stride: int,
    feature_hw: tuple[int, int],
    depth_range: tuple[float, float],
    bins: int,
) -> PixelTargets:
    """Project ``sample``'s LiDAR points into its six cameras (calibration scaled to the network input
    ``image_hw``, as ``inputs.camera_input`` scales it, then by the finest level's ``stride``) and keep,
    per pixel of that ``feature_hw`` map, the nearest point's depth bin and class -> (1, 6, h, w).

    A sample without a sweep gets IGNORE everywhere (it then adds nothing to the loss)."""
    n, (h, w), (H, W) = len(CAMERA_NAMES), feature_hw, image_hw
    edges = bin_edges(depth_range, bins)
    depth_bin = np.full((1, n, h, w), IGNORE, dtype=np.int64)
    pixel_class = np.full((1, n, h, w), IGNORE, dtype=np.int64)
    lidar = sample.load_lidar_ego()
    if lidar is not None and len(lidar):
        points = lidar[:, :3].astype(np.float64)  # (N, 3) ego
        classes = points_class(points, sample.boxes)  # (N,)
        for j, name in enumerate(CAMERA_NAMES):
            cam = sample.cameras[name]
            # Input pixels (calibrated size -> image_hw), then feature pixels (/ stride).
            scale = np.diag([W / cam.width / stride, H / cam.height / stride, 1.0])
            K = scale @ np.asarray(cam.K, dtype=np.float64)
            T_cam_from_ego = invert_transform(np.asarray(cam.T_ego_from_cam, dtype=np.float64))
            p_cam = transform_points(T_cam_from_ego, points)  # (N, 3)
            z = p_cam[:, 2]
            ok = (z > depth_range[0]) & (z < depth_range[1])
            uv = (p_cam[ok] @ K.T)[:, :2] / z[ok, None]  # (M, 2) feature pixels
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            col, row = uv[inside, 0].astype(np.int64), uv[inside, 1].astype(np.int64)
            zz, cls = z[ok][inside], classes[ok][inside]
            # Nearest point per pixel: write far to near, so the nearest write lands last.
            order = np.argsort(-zz, kind="stable")
            col, row, zz, cls = col[order], row[order], zz[order], cls[order]
            depth_bin[0, j, row, col] = np.clip(np.searchsorted(edges, zz, side="right") - 1, 0, bins - 1)
            pixel_class[0, j, row, col] = cls
    return PixelTargets(torch.from_numpy(depth_bin), torch.from_numpy(pixel_class))


def stack_targets(targets: list[PixelTargets]) -> PixelTargets:
    """Per-sample targets (1, 6, h, w) -> one batch (B, 6, h, w)."""
    return PixelTargets(
        torch.cat([t.depth_bin for t in targets]), torch.cat([t.pixel_class for t in targets])
    )


def pixel_loss(logits: Tensor, targets: PixelTargets, bins: int) -> tuple[Tensor, Tensor]:
    """(depth CE, class CE) over the pixels a LiDAR point reaches; logits (B, 6, bins + classes, h, w).

    Both are 0 (with a gradient path) when no pixel has a point."""
    depth_logits = logits[:, :, :bins].flatten(0, 1)  # (B*6, bins, h, w)
    class_logits = logits[:, :, bins:].flatten(0, 1)  # (B*6, classes, h, w)
    depth_t = targets.depth_bin.to(logits.device).flatten(0, 1)  # (B*6, h, w)
    class_t = targets.pixel_class.to(logits.device).flatten(0, 1)
    if not bool((depth_t != IGNORE).any()):
        zero = logits.sum() * 0.0
        return zero, zero
    depth = F.cross_entropy(depth_logits, depth_t, ignore_index=IGNORE)
    cls = F.cross_entropy(class_logits, class_t, ignore_index=IGNORE)
    return depth, cls


def anchor_depth_weights(
    depth_logits: Tensor, ref_cam: Tensor, ref_depth: Tensor, depth_range: tuple[float, float]
) -> Tensor:
    """How likely each pillar point's pixel surface lies at the point's own depth, in [0, 1].

    depth_logits (B, 6, bins, h, w); ref_cam (B, 6, Q, D, 2) normalised (u/W, v/H); ref_depth
    (B, 6, Q, D) metres along each camera's axis -> (B, 6, Q, D): the predicted probability of the
    point's bin (linearly between bins) over the pixel's most likely bin, so an untrained, uniform
    depth leaves the attention as BEVFormer has it (all 1) and a confident surface elsewhere on the
    ray drives the weight towards 0."""
    b, n, bins, h, w = depth_logits.shape
    q, d = ref_cam.shape[2:4]
    prob = depth_logits.softmax(2).flatten(0, 1)  # (B*6, bins, h, w)
    grid = (2.0 * ref_cam - 1.0).reshape(b * n, q, d, 2)  # grid_sample's [-1, 1]
    sampled = F.grid_sample(prob, grid, mode="bilinear", padding_mode="border", align_corners=False)
    sampled = sampled.view(b, n, bins, q, d).permute(0, 1, 3, 4, 2)  # (B, 6, Q, D, bins)
    lo, hi = depth_range
    pos = ((ref_depth - lo) / (hi - lo) * bins - 0.5).clamp(0.0, bins - 1.0)  # (B, 6, Q, D) bin coordinate
    left = pos.floor().long()
    right = (left + 1).clamp(max=bins - 1)
    frac = (pos - left.to(pos.dtype))[..., None]
    at = sampled.gather(-1, left[..., None]) * (1 - frac) + sampled.gather(-1, right[..., None]) * frac
    peak = sampled.amax(-1, keepdim=True).clamp(min=1e-6)
    return (at / peak)[..., 0]

"""LiDAR-supervised pixel depth and class (``model.bev.depth``) and the depth-weighted cross-attention."""

from __future__ import annotations

import dataclasses
import math
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from model.bev.depth import (
    IGNORE,
    PIXEL_CLASSES,
    anchor_depth_weights,
    bin_edges,
    pixel_loss,
    points_class,
    sample_pixel_targets,
)
from model.bev.encoder import BevEncoder, reference_depths
from model.data.geometry import invert_transform, transform_points
from model.data.rig import make_rig
from model.data.sample import CAMERA_NAMES, Box3D, CameraView, Sample
from tests.test_bev import TINY, rig_batch

DEPTH = dataclasses.replace(TINY, depth_bins=12, depth_range=(1.0, 25.0), depth_weighted_sca=True)


def _box(category: str, center: tuple[float, float, float], yaw: float, lwh=(4.0, 2.0, 1.6)) -> Box3D:
    return Box3D(
        token=f"b-{category}",
        center_ego=np.array(center, dtype=float),
        size_lwh=np.array(lwh, dtype=float),
        yaw_ego=yaw,
        category=category,
        attributes=(),
        velocity_ego=np.array([np.nan, np.nan]),
        instance_token=f"i-{category}",
    )


def _sample_with_lidar(tmp_path: Path, points_ego: np.ndarray, boxes: tuple[Box3D, ...]) -> Sample:
    """A sample on ``make_rig(0.25)`` (no images: the targets need only calibration and the sweep) whose
    LIDAR_TOP file holds ``points_ego`` (the LiDAR frame is the ego frame here)."""
    rig = make_rig(0.25)
    path = tmp_path / "sweep.pcd.bin"
    path.write_bytes(b"".join(struct.pack("<5f", *p, 1.0, 0.0) for p in points_ego))
    cameras = {}
    for name, cam in rig.items():
        png = tmp_path / f"{name}.png"
        cameras[name] = CameraView(name, png, cam.K, cam.T_ego_from_cam, cam.width, cam.height)
    return Sample(
        token="s",
        timestamp=0,
        scene_token="scene-0",
        scene_name="scene-0",
        cameras=cameras,
        T_global_from_ego=np.eye(4),
        boxes=boxes,
        lidar_path=path,
        T_ego_from_lidar=np.eye(4),
    )


def test_points_take_the_class_of_the_rotated_box_they_lie_in() -> None:
    car = _box("vehicle.car", (10.0, 0.0, 0.8), math.radians(90))  # 4 m long along ego y
    points = np.array([[10.0, 1.8, 0.8], [11.8, 0.0, 0.8], [10.0, 0.0, 2.0], [30.0, 0.0, 0.5]])
    classes = points_class(points, (car,))
    # Along the rotated length it is inside; along ego x beyond the 1 m half width it is not; above the
    # roof it is not; far away it is background.
    assert [PIXEL_CLASSES[c] for c in classes] == ["car", "background", "background", "background"]


def test_targets_put_each_point_at_its_projected_pixel_and_keep_the_nearest(tmp_path: Path) -> None:
    rig = make_rig(0.25)
    cam = rig["CAM_FRONT"]
    image_hw, stride, depth_range, bins = (64, 112), 8, (1.0, 41.0), 20
    feature_hw = (8, 14)
    # Two points on the CAM_FRONT optical axis, 8 m and 20 m away: same pixel, the near one wins; a car
    # box around a third point off to the side gives that pixel the car class.
    axis_cam = np.array([[0.0, 0.0, 8.0], [0.0, 0.0, 20.0], [3.0, 0.0, 15.0]])
    points_ego = transform_points(np.asarray(cam.T_ego_from_cam), axis_cam)
    car = _box("vehicle.car", tuple(points_ego[2]), 0.0)
    sample = _sample_with_lidar(tmp_path, points_ego, (car,))
    t = sample_pixel_targets(sample, image_hw, stride, feature_hw, depth_range, bins)
    front = CAMERA_NAMES.index("CAM_FRONT")
    assert t.depth_bin.shape == (1, 6, *feature_hw)
    K_feat = np.diag([image_hw[1] / cam.width / stride, image_hw[0] / cam.height / stride, 1.0]) @ cam.K
    uv = (axis_cam @ K_feat.T)[:, :2] / axis_cam[:, 2:]
    (c0, r0), (c2, r2) = uv[0].astype(int), uv[2].astype(int)
    edges = bin_edges(depth_range, bins)
    assert int(t.depth_bin[0, front, r0, c0]) == int(np.searchsorted(edges, 8.0, side="right") - 1)
    assert PIXEL_CLASSES[int(t.pixel_class[0, front, r0, c0])] == "background"
    assert PIXEL_CLASSES[int(t.pixel_class[0, front, r2, c2])] == "car"
    # Nothing else was written: two pixels hold a point, in CAM_FRONT only (the others do not see them
    # at these depths, or see them beyond the range).
    assert int((t.depth_bin[0, front] != IGNORE).sum()) == 2
    # The ego-frame points really are in front of the camera (the test's own geometry).
    assert (transform_points(invert_transform(np.asarray(cam.T_ego_from_cam)), points_ego)[:, 2] > 0).all()


def test_a_sample_without_a_sweep_adds_nothing_to_the_loss(tmp_path: Path) -> None:
    sample = dataclasses.replace(_sample_with_lidar(tmp_path, np.zeros((0, 3)), ()), lidar_path=None)
    t = sample_pixel_targets(sample, (64, 112), 8, (8, 14), (1.0, 41.0), 20)
    assert bool((t.depth_bin == IGNORE).all())
    logits = torch.randn(1, 6, 20 + len(PIXEL_CLASSES), 8, 14, requires_grad=True)
    depth, cls = pixel_loss(logits, t, 20)
    assert float(depth.detach()) == 0.0 and float(cls.detach()) == 0.0
    (depth + cls).backward()  # no error: a zero with a gradient path


def test_uniform_depth_leaves_attention_as_it_was_and_a_peak_selects_its_depth() -> None:
    bins, depth_range = 10, (0.0, 20.0)  # 2 m bins, centres 1, 3, ..., 19
    ref_cam = torch.full((1, 1, 3, 1, 2), 0.5)  # three pillar points, all at the image centre
    ref_depth = torch.tensor([5.0, 11.0, 12.0]).view(1, 1, 3, 1)
    uniform = torch.zeros(1, 1, bins, 4, 4)
    flat = anchor_depth_weights(uniform, ref_cam, ref_depth, depth_range)
    assert torch.allclose(flat, torch.ones(1, 1, 3, 1))
    peaked = torch.full((1, 1, bins, 4, 4), -20.0)
    peaked[:, :, 5] = 20.0  # a surface at 11 m (bin 5's centre)
    w = anchor_depth_weights(peaked, ref_cam, ref_depth, depth_range).flatten()
    assert w[1] == pytest.approx(1.0, abs=1e-4)  # at the surface
    assert w[0] < 1e-4  # in front of it: empty space
    assert w[2] == pytest.approx(0.5, abs=1e-3)  # halfway to the next bin's centre


def test_depth_weighted_encoder_trains_its_depth_head_through_the_bev() -> None:
    torch.manual_seed(0)
    encoder = BevEncoder(DEPTH).train()
    batch = rig_batch(DEPTH.image_hw)
    out = encoder.encode(batch)
    h, w = DEPTH.backbone.level_hw(DEPTH.image_hw)[0]
    assert out.depth_logits is not None and out.depth_logits.shape == (1, 6, 12 + len(PIXEL_CLASSES), h, w)
    # A BEV-only loss reaches the depth head (through the weights), once the zero-initialised attention
    # weights have moved; the class logits take no part in the weighting.
    optimizer = torch.optim.SGD(encoder.parameters(), lr=1e-2)
    for _ in range(2):
        optimizer.zero_grad()
        encoder.encode(batch).bev.square().mean().backward()
        optimizer.step()
    grad = encoder.depth_head.out.weight.grad
    assert grad is not None and grad[:12].abs().sum() > 0
    assert grad[12:].abs().sum() == 0
    depths = reference_depths(encoder.pillars_ego, batch.image_from_ego())
    assert depths.shape == (1, 6, DEPTH.grid.num_cells, DEPTH.num_z_anchors)


def test_a_plain_encoder_has_no_depth_head() -> None:
    assert BevEncoder(TINY).depth_head is None
    assert BevEncoder(TINY).encode(rig_batch(TINY.image_hw)).depth_logits is None
    with pytest.raises(ValueError, match="depth_weighted_sca"):
        dataclasses.replace(TINY, depth_weighted_sca=True)

"""BEV data augmentation: the augmented frame moves cameras and boxes together, so every camera still sees
every box where it saw it, while the box lands on other BEV cells."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from model.bev.augment import (
    BevAugmentConfig,
    random_ego_transform,
    transform_batch,
    transform_box,
    transform_motion,
)
from model.bev.detection import DetectionConfig, build_targets
from model.bev.encoder import align_prev_bev
from model.config import ConfigError, apply_overrides
from model.data.geometry import BevGrid, make_transform, rot_z
from model.data.sample import Box3D
from model.train.config import DetectConfig
from tests.test_bev import rig_batch


def box(center, lwh, yaw, category, velocity) -> Box3D:
    return Box3D(
        token=f"box-{center}",
        center_ego=np.asarray(center, dtype=np.float64),
        size_lwh=np.asarray(lwh, dtype=np.float64),
        yaw_ego=yaw,
        category=category,
        attributes=(),
        velocity_ego=np.asarray(velocity, dtype=np.float64),
        instance_token=f"instance-{center}",
    )


BOXES = (
    box((12.0, 6.0, 0.8), (4.5, 1.9, 1.6), yaw=0.3, category="vehicle.car", velocity=(3.0, -1.0)),
    box((-8.0, -15.0, 0.9), (10.0, 2.6, 3.2), yaw=-2.0, category="vehicle.truck", velocity=(np.nan, np.nan)),
    box((2.0, 20.0, 0.9), (0.6, 0.6, 1.8), yaw=1.2, category="human.pedestrian.adult", velocity=(0.0, 1.0)),
)


def corners_ego(b) -> np.ndarray:
    """(8, 3) corners of a box from its centre, size and heading."""
    c, s = math.cos(b.yaw_ego), math.sin(b.yaw_ego)
    half = np.asarray(b.size_lwh) / 2
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    local = signs * half
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return local @ R.T + b.center_ego


def project(batch, points: np.ndarray) -> torch.Tensor:
    """(6, N, 3) (u·d, v·d, d) of ego points (N, 3) in every camera of the batch's one sample."""
    homog = torch.from_numpy(np.c_[points, np.ones(len(points))]).float()  # (N, 4)
    return (homog @ batch.image_from_ego()[0].transpose(-1, -2))[..., :3]


@pytest.mark.parametrize("seed", range(6))
def test_every_camera_sees_each_box_where_it_saw_it(seed):
    T = random_ego_transform(BevAugmentConfig(rotate_deg=180.0), np.random.default_rng(seed))
    batch = rig_batch((90, 160))
    augmented = transform_batch(batch, torch.from_numpy(T[None]).float())
    for b in BOXES:
        moved = transform_box(b, T)
        # The same corners as a set: a mirror changes which corner is which, not where they are.
        before, after = project(batch, corners_ego(b)), project(augmented, corners_ego(moved))
        key = lambda t: t[:, t[0, :, 0].argsort()]  # noqa: E731 (order by the first camera's u·d)
        torch.testing.assert_close(key(before), key(after), atol=2e-3, rtol=1e-5)
        assert np.allclose(T[:3, :3] @ b.center_ego + T[:3, 3], moved.center_ego)
        assert np.isnan(moved.velocity_ego).all() == np.isnan(b.velocity_ego).all()
        if not np.isnan(b.velocity_ego).any():
            assert np.allclose(moved.velocity_ego, T[:2, :2] @ b.velocity_ego)


def test_a_left_right_mirror_mirrors_the_detection_targets():
    T = random_ego_transform(
        BevAugmentConfig(rotate_deg=0.0, flip_y_prob=1.0, flip_x_prob=0.0), np.random.default_rng(0)
    )
    assert np.allclose(T[:3, :3], np.diag([1.0, -1.0, 1.0]))
    config = DetectionConfig(grid=BevGrid(rows=50, cols=50), occupancy_weight=1.0)
    before = build_targets([BOXES], config)
    after = build_targets([tuple(transform_box(b, T) for b in BOXES)], config)
    # Column 0 is the far left: the mirror reverses the columns and keeps the rows.
    assert before.occupancy.sum() > 0
    torch.testing.assert_close(after.occupancy, before.occupancy.flip(-1))
    torch.testing.assert_close(after.heatmap, before.heatmap.flip(-1))


def test_the_draws_cover_both_mirrors_and_the_rotation_range():
    config = BevAugmentConfig(rotate_deg=22.5)
    draws = [random_ego_transform(config, np.random.default_rng([0, i])) for i in range(200)]
    dets = np.array([np.linalg.det(T[:2, :2]) for T in draws])
    assert 0.3 < (dets < 0).mean() < 0.7  # one mirror or the other: a reflection
    assert all(np.allclose(T[:2, :2] @ T[:2, :2].T, np.eye(2)) and T[2, 2] == 1 for T in draws)
    # The angle between the frame's x axis and ego x, after undoing the mirrors.
    angles = [abs(math.degrees(math.atan2(abs(T[1, 0]), abs(T[0, 0])))) for T in draws]
    assert max(angles) <= 22.5 + 1e-9 and max(angles) > 15
    assert not np.allclose(draws[0], draws[1])
    # Seeded: the same seed draws the same frame (a resumed run sees the same batches).
    assert np.array_equal(random_ego_transform(config, np.random.default_rng([0, 7])), draws[7])


def test_history_aligns_in_the_augmented_frames():
    """A BEV built in the previous frame's augmented ego frame, aligned with the transformed motion,
    equals the current frame's augmented BEV: a blob stays on the same object."""
    grid = BevGrid(rows=32, cols=32)
    T_prev_from_cur = torch.from_numpy(make_transform(rot_z(0.2), (4.0, 1.0, 0.0))).float()[None]
    A = torch.from_numpy(
        random_ego_transform(BevAugmentConfig(rotate_deg=30), np.random.default_rng(3))
    ).float()
    moved = transform_motion(T_prev_from_cur, A[None])
    cell = (20, 9)  # where the object is in the current augmented frame: a cell centre, so no rounding
    x, y = grid.cell_to_ego(*cell)
    object_cur_aug = torch.tensor([float(x), float(y), 0.0, 1.0])
    object_cur = torch.linalg.inv(A) @ object_cur_aug
    object_prev_aug = A @ (T_prev_from_cur[0] @ object_cur)  # where the previous augmented BEV holds it
    torch.testing.assert_close(moved[0] @ object_cur_aug, object_prev_aug, atol=1e-4, rtol=1e-5)
    # And through the warp itself: a smooth blob centred on the object's previous augmented position
    # peaks, after alignment, on the cell that holds the object in the current augmented frame.
    centers = torch.from_numpy(grid.cell_centers_ego()).float()  # (rows, cols, 2)
    d2 = ((centers - object_prev_aug[:2]) ** 2).sum(-1)
    prev = torch.exp(-d2 / (2 * (1.5 * grid.cell_x) ** 2))[None, None]  # (1, 1, rows, cols)
    aligned = align_prev_bev(prev, moved, grid)[0, 0]
    r, c = divmod(int(aligned.argmax()), grid.cols)
    assert (r, c) == cell


def test_the_config_is_checked_and_off_by_default():
    assert DetectConfig().augment is None
    on = apply_overrides(DetectConfig(), {"augment": {}}, "detect")
    assert on.augment == BevAugmentConfig()
    assert dataclasses.replace(on, augment=None) == DetectConfig()
    with pytest.raises(ConfigError, match="flip_x_prob"):
        apply_overrides(DetectConfig(), {"augment": {"flip_x_prob": 2}}, "detect")

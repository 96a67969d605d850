"""BEV data augmentation (BEVDet's "BDA"): train the encoder in a randomly rotated and mirrored ego frame.

A BEV encoder trained from scratch on a few scenes overfits in BEV space: its learned queries and
positional embedding memorise where objects stood in the training scenes (the detector here reached
occupancy AP 0.54 on train and 0.20 on val with pixel-level car recall equal on both). BEVDet's remedy
changes no image: it moves the ego frame the BEV is built in. With ``T_aug_from_ego`` (a rotation
about z, optionally mirrored across the x and/or y axis), every camera's extrinsics become
``T_aug_from_ego @ T_ego_from_cam`` and every box moves with them, so the images still show the same
scene, but its objects land on other cells each time.

The transform keeps z and is rigid or a reflection, so depths along every camera axis (the pixel depth
targets, the depth-weighted cross-attention) are unchanged.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from model.bev.inputs import CameraBatch
from model.data.geometry import make_transform, rot_z, transform_points
from model.data.sample import Box3D


@dataclass(frozen=True)
class BevAugmentConfig:
    # Uniform rotation about z in [-rotate_deg, rotate_deg] (BEVDet: 22.5).
    rotate_deg: float = 22.5
    # Probability of mirroring y -> -y (left/right) and x -> -x (front/back); BEVDet: 0.5 each.
    flip_y_prob: float = 0.5
    flip_x_prob: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.rotate_deg <= 180.0:
            raise ValueError(f"rotate_deg must be in [0, 180], got {self.rotate_deg}")
        for name in ("flip_y_prob", "flip_x_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")


def random_ego_transform(config: BevAugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) ``T_aug_from_ego``: a rotation about z, then the drawn mirrors; z is kept."""
    theta = math.radians(rng.uniform(-config.rotate_deg, config.rotate_deg))
    flip_x, flip_y = rng.random() < config.flip_x_prob, rng.random() < config.flip_y_prob
    mirror = np.diag([-1.0 if flip_x else 1.0, -1.0 if flip_y else 1.0, 1.0])
    return make_transform(mirror @ rot_z(theta), (0.0, 0.0, 0.0))


def transform_box(box: Box3D, T_aug_from_ego: np.ndarray) -> Box3D:
    """``box`` in the augmented frame: centre and velocity moved, heading turned (and mirrored)."""
    A = T_aug_from_ego[:2, :2]
    heading = A @ np.array([math.cos(box.yaw_ego), math.sin(box.yaw_ego)])
    return dataclasses.replace(
        box,
        center_ego=transform_points(T_aug_from_ego, box.center_ego[None])[0],
        yaw_ego=float(math.atan2(heading[1], heading[0])),
        velocity_ego=A @ np.asarray(box.velocity_ego, dtype=np.float64),  # NaN stays NaN
    )


def transform_batch(batch: CameraBatch, T_aug_from_ego: Tensor) -> CameraBatch:
    """The same images seen from the augmented frame: ``T_aug_from_cam = T_aug_from_ego @ T_ego_from_cam``.

    T_aug_from_ego (B, 4, 4), one per sample."""
    T = T_aug_from_ego.to(batch.T_ego_from_cam)[:, None]  # (B, 1, 4, 4)
    return CameraBatch(batch.images, batch.K, T @ batch.T_ego_from_cam)


def transform_motion(T_prev_from_cur: Tensor, T_aug_from_ego: Tensor) -> Tensor:
    """Ego motion (B, 4, 4) between two frames that both carry the sample's augmentation (B, 4, 4):
    ``A @ T_prev_from_cur @ A^-1``."""
    A = T_aug_from_ego.to(T_prev_from_cur)
    return A @ T_prev_from_cur @ torch.linalg.inv(A)

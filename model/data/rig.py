"""The six-camera rig of the generated world, modelled on the nuScenes car.

Mounting positions follow the nuScenes calibration (metres in the ego frame); focal lengths come from
the fields of view the paper relies on: 70° for the front and side cameras, 110° for the back camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from model.data.geometry import ViewSectors, make_transform, rot_z

FULL_WIDTH, FULL_HEIGHT = 1600, 900

# name: (x, y, z mount in ego, optical-axis yaw in degrees, horizontal FOV in degrees)
_MOUNTS: dict[str, tuple[float, float, float, float, float]] = {
    "CAM_FRONT": (1.70, 0.00, 1.51, 0.0, 70.0),
    "CAM_FRONT_RIGHT": (1.55, -0.49, 1.50, -55.0, 70.0),
    "CAM_FRONT_LEFT": (1.52, 0.49, 1.51, 55.0, 70.0),
    "CAM_BACK": (0.03, 0.00, 1.57, 180.0, 110.0),
    "CAM_BACK_LEFT": (1.04, 0.48, 1.56, 110.0, 70.0),
    "CAM_BACK_RIGHT": (1.04, -0.48, 1.56, -110.0, 70.0),
}
LIDAR_MOUNT_EGO = (0.94, 0.0, 1.84)

# Camera axes (x right, y down, z forward) expressed in the ego frame for a camera looking along +x_ego.
_R_EGO_FROM_CAM_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class RigCamera:
    name: str
    K: np.ndarray  # (3, 3)
    T_ego_from_cam: np.ndarray  # (4, 4)
    width: int
    height: int


def make_rig(scale: float = 1.0) -> dict[str, RigCamera]:
    """The six cameras at ``scale`` times 1600x900 (intrinsics scale with the image)."""
    if not 0.05 <= scale <= 2.0:
        raise ValueError(f"camera scale must be in [0.05, 2], got {scale}")
    width, height = round(FULL_WIDTH * scale), round(FULL_HEIGHT * scale)
    rig = {}
    for name, (x, y, z, yaw_deg, fov_deg) in _MOUNTS.items():
        f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
        K = np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
        R = rot_z(math.radians(yaw_deg)) @ _R_EGO_FROM_CAM_FORWARD
        rig[name] = RigCamera(name, K, make_transform(R, (x, y, z)), width, height)
    return rig


def rig_view_sectors() -> ViewSectors:
    """The view sectors of this rig's calibration (the same at every image scale)."""
    return ViewSectors.from_calibration({c.name: (c.K, c.T_ego_from_cam, c.width) for c in make_rig().values()})

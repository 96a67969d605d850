"""Typed scene records: what every consumer (encoder, viewer, question generator, evaluator) reads.

A ``Sample`` is one nuScenes key frame with its six cameras and its annotations in the ego frame.
Images and LIDAR points load lazily, with errors that name the file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# BEVFormer's camera order, used wherever six cameras are stacked into a tensor.
CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
# The nuScenes display layout: top row front-left, front, front-right; bottom back-left, back, back-right.
CAMERA_LAYOUT: tuple[tuple[str, str, str], tuple[str, str, str]] = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)

# The ten nuScenes detection classes, in the devkit's order.
DETECTION_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)

# nuScenes category name -> detection class (the devkit's ``category_to_detection_name``).
CATEGORY_TO_DETECTION: dict[str, str] = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}


class DataError(ValueError):
    """Bad input data. The message names the file and, where there is one, the record."""


def is_finite_number(value: object) -> bool:
    """A JSON number (not a bool) that is finite as a float. JSON integers are unbounded, and one beyond
    float range is not finite (``math.isfinite`` would raise OverflowError on it)."""
    if not isinstance(value, int | float) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def load_rgb(path: Path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an image as (H, W, 3) uint8 RGB; ``expected_size`` is (width, height)."""
    import cv2  # imported here so that reading tables does not pay for OpenCV

    if not path.is_file():
        raise DataError(f"{path}: image file is missing")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"{path}: not a readable image")
    if expected_size is not None and (bgr.shape[1], bgr.shape[0]) != tuple(expected_size):
        raise DataError(
            f"{path}: image is {bgr.shape[1]}x{bgr.shape[0]}, calibration says "
            f"{expected_size[0]}x{expected_size[1]}"
        )
    return bgr[:, :, ::-1].copy()


@dataclass(frozen=True)
class CameraView:
    """One camera of a sample."""

    name: str  # e.g. "CAM_FRONT"
    image_path: Path
    K: np.ndarray  # (3, 3) intrinsics
    T_ego_from_cam: np.ndarray  # (4, 4)
    width: int
    height: int
    sample_data_token: str = ""

    def load_image(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        return load_rgb(self.image_path, (self.width, self.height))


@dataclass(frozen=True)
class Box3D:
    """A 3D annotation in the ego frame of its sample."""

    token: str
    center_ego: np.ndarray  # (3,) metres
    size_lwh: np.ndarray  # (3,) length (along heading), width, height; nuScenes stores (w, l, h)
    yaw_ego: float  # radians about +z, 0 = facing ego forward
    category: str  # nuScenes category, e.g. "vehicle.car"
    attributes: tuple[str, ...]  # e.g. ("vehicle.moving",)
    velocity_ego: np.ndarray  # (2,) m/s in the ego frame; NaN when unknown
    instance_token: str
    visibility: str = ""  # nuScenes visibility token "1".."4" ("" when unknown)
    num_lidar_pts: int = 0

    @property
    def detection_class(self) -> str | None:
        """One of the ten detection classes, or None for categories outside them."""
        return CATEGORY_TO_DETECTION.get(self.category)

    @property
    def distance(self) -> float:
        """Planar distance from the ego origin (metres)."""
        return float(np.hypot(self.center_ego[0], self.center_ego[1]))

    @property
    def speed(self) -> float:
        """Planar speed (m/s); NaN when unknown."""
        return float(np.hypot(self.velocity_ego[0], self.velocity_ego[1]))


@dataclass(frozen=True)
class Sample:
    """One key frame: six cameras, the ego pose and the annotations in the ego frame."""

    token: str
    timestamp: int  # microseconds
    scene_token: str
    scene_name: str
    cameras: dict[str, CameraView]  # keyed by name, in CAMERA_NAMES order
    T_global_from_ego: np.ndarray  # (4, 4)
    boxes: tuple[Box3D, ...]
    prev_token: str = ""
    next_token: str = ""
    lidar_path: Path | None = None
    T_ego_from_lidar: np.ndarray | None = None  # (4, 4)
    extras: dict[str, object] = field(default_factory=dict, compare=False)

    def camera_list(self) -> list[CameraView]:
        """The six cameras in CAMERA_NAMES order."""
        return [self.cameras[name] for name in CAMERA_NAMES if name in self.cameras]

    def load_lidar_ego(self) -> np.ndarray | None:
        """(N, 4) LIDAR_TOP points (x, y, z, intensity) in the ego frame, or None without a sweep.

        nuScenes stores ``.pcd.bin`` as float32 rows of (x, y, z, intensity, ring) in the sensor frame.
        """
        if self.lidar_path is None:
            return None
        if not self.lidar_path.is_file():
            raise DataError(f"{self.lidar_path}: LIDAR file is missing")
        raw = self.lidar_path.read_bytes()
        # By bytes: np.fromfile would drop a partial float32 at the end of a truncated file unnoticed.
        if len(raw) % 20:
            raise DataError(
                f"{self.lidar_path}: size is not a multiple of 20 bytes (5 float32: x, y, z, intensity, ring)"
            )
        points = np.frombuffer(raw, dtype="<f4").reshape(-1, 5)  # (N, 5)
        if self.T_ego_from_lidar is None:
            return points[:, :4].copy()
        xyz = (
            points[:, :3].astype(np.float64) @ self.T_ego_from_lidar[:3, :3].T + self.T_ego_from_lidar[:3, 3]
        )
        return np.concatenate([xyz, points[:, 3:4]], axis=1).astype(np.float32)

"""From ``Sample`` records to the tensors the BEV encoder reads: six resized, normalised images with
the calibration scaled to the resized pixels, and the ego motion between two key frames."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from model.data.geometry import invert_transform
from model.data.sample import CAMERA_NAMES, DataError, Sample

# ImageNet statistics: the normalisation every ResNet-style backbone (and BEVFormer's config) expects.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True, eq=False)  # holds tensors/arrays: compare by identity
class CameraBatch:
    """Six cameras per sample, stacked in ``CAMERA_NAMES`` order."""

    images: Tensor  # (B, 6, 3, H, W) float32, ImageNet-normalised RGB
    K: Tensor  # (B, 6, 3, 3) float32 intrinsics of the resized (H, W) images
    T_ego_from_cam: Tensor  # (B, 6, 4, 4) float32

    def __post_init__(self) -> None:
        if self.images.ndim != 5 or self.images.shape[1:3] != (len(CAMERA_NAMES), 3):
            raise ValueError(f"images must be (B, 6, 3, H, W), got {tuple(self.images.shape)}")
        b = self.images.shape[0]
        if tuple(self.K.shape) != (b, len(CAMERA_NAMES), 3, 3):
            raise ValueError(f"K must be ({b}, 6, 3, 3), got {tuple(self.K.shape)}")
        if tuple(self.T_ego_from_cam.shape) != (b, len(CAMERA_NAMES), 4, 4):
            raise ValueError(f"T_ego_from_cam must be ({b}, 6, 4, 4), got {tuple(self.T_ego_from_cam.shape)}")

    @property
    def batch_size(self) -> int:
        return self.images.shape[0]

    @property
    def image_hw(self) -> tuple[int, int]:
        return self.images.shape[-2], self.images.shape[-1]

    def image_from_ego(self) -> Tensor:
        """(B, 6, 4, 4) ``K @ T_cam_from_ego`` (BEVFormer's ``lidar2img``): ego points -> (u·d, v·d, d, 1)."""
        R_ego_from_cam = self.T_ego_from_cam[..., :3, :3]  # (B, 6, 3, 3)
        t_ego_from_cam = self.T_ego_from_cam[..., :3, 3:]  # (B, 6, 3, 1)
        # Rigid inverse rather than a general one: exact, and no ill-conditioning from the bottom row.
        T_cam_from_ego = torch.zeros_like(self.T_ego_from_cam)  # (B, 6, 4, 4)
        T_cam_from_ego[..., :3, :3] = R_ego_from_cam.transpose(-1, -2)
        T_cam_from_ego[..., :3, 3:] = -R_ego_from_cam.transpose(-1, -2) @ t_ego_from_cam
        T_cam_from_ego[..., 3, 3] = 1.0
        K4 = torch.zeros_like(self.T_ego_from_cam)  # (B, 6, 4, 4)
        K4[..., :3, :3] = self.K
        K4[..., 3, 3] = 1.0
        return K4 @ T_cam_from_ego

    def to(self, device: torch.device | str) -> CameraBatch:
        return CameraBatch(self.images.to(device), self.K.to(device), self.T_ego_from_cam.to(device))


def normalize_image(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, H, W) float32, ImageNet-normalised."""
    mean = np.asarray(IMAGENET_MEAN, dtype=np.float32)
    std = np.asarray(IMAGENET_STD, dtype=np.float32)
    chw = (rgb.astype(np.float32) / 255.0 - mean) / std  # (H, W, 3)
    return np.ascontiguousarray(chw.transpose(2, 0, 1))


def samples_to_batch(samples: list[Sample], image_hw: tuple[int, int]) -> CameraBatch:
    """Load, resize (cv2) and normalise the six images of each sample; scale K to the new size.

    ``image_hw`` is (height, width) of the network input. Scaling K by (W/width, H/height) is exact for
    continuous pixel coordinates with 0 at the image's left/top edge, which is what cv2.resize keeps
    and what the encoder's ``u / W`` normalisation assumes.
    """
    if not samples:
        raise ValueError("samples_to_batch needs at least one sample")
    out_h, out_w = image_hw
    if out_h < 1 or out_w < 1:
        raise ValueError(f"image_hw must be positive (height, width), got {image_hw}")
    images, Ks, Ts = [], [], []
    for sample in samples:
        missing = [name for name in CAMERA_NAMES if name not in sample.cameras]
        if missing:
            raise DataError(f"sample {sample.token} (scene {sample.scene_name}): missing cameras {missing}")
        for name in CAMERA_NAMES:
            cam = sample.cameras[name]
            K = np.asarray(cam.K, dtype=np.float64)
            T = np.asarray(cam.T_ego_from_cam, dtype=np.float64)
            if K.shape != (3, 3) or T.shape != (4, 4) or not (np.isfinite(K).all() and np.isfinite(T).all()):
                raise DataError(
                    f"sample {sample.token}, {name}: calibration must be finite K (3, 3) and "
                    f"T_ego_from_cam (4, 4), got {K.shape} and {T.shape}"
                )
            rgb = cam.load_image()  # (height, width, 3) uint8; raises DataError naming the file
            image, K_input = camera_input(rgb, K, (cam.height, cam.width), image_hw)
            images.append(image)
            Ks.append(K_input)
            Ts.append(T)
    return stack_cameras(images, Ks, Ts, image_hw)


def camera_input(
    rgb: np.ndarray, K: np.ndarray, calibrated_hw: tuple[int, int], image_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """One camera's (height, width, 3) uint8 image resized (cv2) and normalised to the network input
    ``image_hw`` -> (3, H, W) float32, and its K (calibrated for ``calibrated_hw``) scaled to match."""
    (height, width), (out_h, out_w) = calibrated_hw, image_hw
    # INTER_AREA averages the source pixels when shrinking (no aliasing); linear when enlarging.
    interpolation = cv2.INTER_AREA if out_w < width or out_h < height else cv2.INTER_LINEAR
    resized = cv2.resize(rgb, (out_w, out_h), interpolation=interpolation)  # (H, W, 3)
    scale = np.diag([out_w / width, out_h / height, 1.0])  # (3, 3)
    return normalize_image(resized), scale @ K


def stack_cameras(
    images: list[np.ndarray], Ks: list[np.ndarray], Ts: list[np.ndarray], image_hw: tuple[int, int]
) -> CameraBatch:
    """Per-camera inputs in ``CAMERA_NAMES`` order, sample after sample, as one CameraBatch."""
    n = len(CAMERA_NAMES)
    b, (out_h, out_w) = len(images) // n, image_hw
    return CameraBatch(
        images=torch.from_numpy(np.stack(images)).view(b, n, 3, out_h, out_w),
        K=torch.from_numpy(np.stack(Ks)).float().view(b, n, 3, 3),
        T_ego_from_cam=torch.from_numpy(np.stack(Ts)).float().view(b, n, 4, 4),
    )


def ego_motion(prev: Sample, cur: Sample) -> Tensor:
    """(4, 4) float32 ``T_prev_ego_from_cur_ego``: maps points in the current ego frame to the previous one.

    Computed in float64 from the two global poses, so large global coordinates lose no precision.
    """
    if prev.scene_token != cur.scene_token:
        raise ValueError(
            f"ego motion across scenes: {prev.token} is in {prev.scene_name}, {cur.token} in {cur.scene_name}"
        )
    T_prev_from_cur = invert_transform(np.asarray(prev.T_global_from_ego)) @ np.asarray(cur.T_global_from_ego)
    return torch.from_numpy(T_prev_from_cur).float()

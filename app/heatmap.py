"""Colour maps for BEV maps, BEV map -> RGBA ground texture, and BEV map -> camera image via the ground plane.

A *BEV map* is an (rows, cols) float array laid out on a ``BevGrid`` (row 0 = far front, col 0 = far
left). Maps that are compared side by side share one ``ColorScale``; difference maps (distilled −
baseline) use ``DIVERGING`` with a scale symmetric about zero so that white means "no change".
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from app.cache import MB, ByteLru
from model.data.geometry import BevGrid
from model.data.sample import CameraView

# ---------------------------------------------------------------------------------------------
# Colour maps


@dataclass(frozen=True)
class Colormap:
    """A 256-entry RGB lookup table; ``diverging`` maps put the neutral colour at the middle entry."""

    name: str
    lut_rgb: np.ndarray  # (256, 3) uint8
    diverging: bool = False


def _opencv_colormap(name: str, code: int) -> Colormap:
    ramp = np.arange(256, dtype=np.uint8).reshape(256, 1)
    lut_bgr = cv2.applyColorMap(ramp, code).reshape(256, 3)
    return Colormap(name, np.ascontiguousarray(lut_bgr[:, ::-1]))


def _interpolated_colormap(name: str, stops_rgb: list[tuple[int, int, int]], diverging: bool) -> Colormap:
    stops = np.asarray(stops_rgb, dtype=np.float64)  # (S, 3)
    at = np.linspace(0.0, 1.0, len(stops))
    # A diverging map is neutral at both middle entries, so a value at the centre of its scale (which
    # rounds to entry 127 or 128) is exactly the neutral colour.
    halves = (np.linspace(0.0, 0.5, 128), np.linspace(0.5, 1.0, 128))
    t = np.concatenate(halves) if diverging else np.linspace(0.0, 1.0, 256)
    lut = np.stack([np.interp(t, at, stops[:, k]) for k in range(3)], axis=1)
    return Colormap(name, np.round(lut).astype(np.uint8), diverging)


TURBO = _opencv_colormap("turbo", cv2.COLORMAP_TURBO)
INFERNO = _opencv_colormap("inferno", cv2.COLORMAP_INFERNO)
# ColorBrewer RdBu (11 classes), blue for negative, white at zero, red for positive. OpenCV has no
# diverging map with a neutral centre.
DIVERGING = _interpolated_colormap(
    "rdbu",
    [
        (5, 48, 97), (33, 102, 172), (67, 147, 195), (146, 197, 222), (209, 229, 240), (247, 247, 247),
        (253, 219, 199), (244, 165, 130), (214, 96, 77), (178, 24, 43), (103, 0, 31),
    ],
    diverging=True,
)  # fmt: skip


@dataclass(frozen=True)
class ColorScale:
    """The value range mapped onto a colour map: ``vmin`` -> first entry, ``vmax`` -> last."""

    vmin: float
    vmax: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.vmin) and np.isfinite(self.vmax)) or self.vmax < self.vmin:
            raise ValueError(f"colour scale needs finite vmin <= vmax, got [{self.vmin}, {self.vmax}]")

    def normalize(self, values: np.ndarray) -> np.ndarray:
        """Values -> [0, 1] (clipped); NaN stays NaN. A degenerate scale maps everything to 0."""
        span = self.vmax - self.vmin
        if span <= 0:
            return np.where(np.isnan(values), np.nan, 0.0)
        return np.clip((np.asarray(values, dtype=np.float64) - self.vmin) / span, 0.0, 1.0)


def shared_scale(*maps: np.ndarray) -> ColorScale:
    """One scale over the finite values of all ``maps`` (for side-by-side comparisons)."""
    finite = [m[np.isfinite(m)] for m in (np.asarray(x, dtype=np.float64) for x in maps)]
    finite = [f for f in finite if f.size]
    if not finite:
        return ColorScale(0.0, 1.0)
    return ColorScale(min(float(f.min()) for f in finite), max(float(f.max()) for f in finite))


def symmetric_scale(*maps: np.ndarray) -> ColorScale:
    """A scale symmetric about zero covering every ``maps`` value, for difference maps."""
    s = shared_scale(*maps)
    m = max(abs(s.vmin), abs(s.vmax))
    return ColorScale(-m, m) if m > 0 else ColorScale(-1.0, 1.0)


def difference_map(distilled: np.ndarray, baseline: np.ndarray) -> np.ndarray:
    """distilled − baseline, checking that the two maps are on the same grid."""
    if distilled.shape != baseline.shape:
        raise ValueError(f"difference of maps with shapes {distilled.shape} and {baseline.shape}")
    return np.asarray(distilled, dtype=np.float64) - np.asarray(baseline, dtype=np.float64)


def colorize(
    values: np.ndarray, scale: ColorScale | None = None, cmap: Colormap = TURBO
) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) values -> ((H, W, 3) uint8 RGB, (H, W) float strength in [0, 1], 0 where NaN).

    The strength is how far a value sits from the "nothing" end of the map: the normalised value for
    sequential maps, the distance from the centre for diverging ones. It drives transparency.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2:
        raise ValueError(f"a heatmap is a 2-D array, got shape {values.shape}")
    if scale is None:
        scale = symmetric_scale(values) if cmap.diverging else shared_scale(values)
    t = scale.normalize(values)  # (H, W) in [0, 1] or NaN
    valid = np.isfinite(t)
    t = np.where(valid, t, 0.0)
    rgb = cmap.lut_rgb[np.round(t * 255).astype(np.intp)]  # (H, W, 3)
    strength = np.abs(2.0 * t - 1.0) if cmap.diverging else t
    return rgb, np.where(valid, strength, 0.0)


def heatmap_rgba(
    values: np.ndarray, scale: ColorScale | None = None, cmap: Colormap = TURBO, max_alpha: float = 0.75
) -> np.ndarray:
    """(H, W) values -> (H, W, 4) uint8 RGBA whose alpha grows with the value (low values see-through)."""
    if not 0.0 <= max_alpha <= 1.0:
        raise ValueError(f"max_alpha must be in [0, 1], got {max_alpha}")
    rgb, strength = colorize(values, scale, cmap)
    alpha = np.round(strength * max_alpha * 255).astype(np.uint8)
    return np.concatenate([rgb, alpha[..., None]], axis=2)


def bev_to_rgba(
    bev_map: np.ndarray,
    scale: ColorScale | None = None,
    cmap: Colormap = TURBO,
    max_alpha: float = 0.75,
    cell_px: int = 8,
) -> np.ndarray:
    """(rows, cols) BEV map -> (rows·cell_px, cols·cell_px, 4) uint8 RGBA ground texture, same orientation.

    Cells are enlarged with nearest-neighbour so that the texture's own filtering does not blur cell
    boundaries.
    """
    if cell_px < 1:
        raise ValueError(f"cell_px must be >= 1, got {cell_px}")
    rgba = heatmap_rgba(bev_map, scale, cmap, max_alpha)  # (rows, cols, 4)
    if cell_px > 1:
        rgba = np.repeat(np.repeat(rgba, cell_px, axis=0), cell_px, axis=1)
    return rgba


# ---------------------------------------------------------------------------------------------
# BEV map -> camera, through the ground plane


def scaled_intrinsics(camera: CameraView, size: tuple[int, int]) -> np.ndarray:
    """(3, 3) K of ``camera`` for an image resized to ``size`` = (width, height)."""
    sx, sy = size[0] / camera.width, size[1] / camera.height
    return np.diag([sx, sy, 1.0]) @ np.asarray(camera.K, dtype=np.float64)


def ground_cell_lookup(
    camera: CameraView, grid: BevGrid, size: tuple[int, int] | None = None, stride: int = 2
) -> np.ndarray:
    """(ceil(H/stride), ceil(W/stride)) int32 flat BEV cell index seen by each pixel block, -1 where none.

    Each block's centre pixel casts a ray; where it hits the ground (z = 0 in the ego frame) inside
    the grid, the block takes that cell. Cached per (camera calibration, grid, size, stride) because a
    camera's calibration is fixed: the per-frame cost is then one gather.
    """
    width, height = size if size is not None else (camera.width, camera.height)
    key = (
        camera.name,
        np.asarray(camera.K, dtype=np.float64).tobytes(),
        np.asarray(camera.T_ego_from_cam, dtype=np.float64).tobytes(),
        camera.width,
        camera.height,
        width,
        height,
        grid,
        stride,
    )
    cached = _LOOKUP_CACHE.get(key)
    if cached is not None:
        return cached
    lookup = _compute_ground_cell_lookup(camera, grid, width, height, stride)
    _LOOKUP_CACHE.put(key, lookup)
    return lookup


# Sized, not counted: a display-size lookup is 230 kB, a full-size one (1600 x 900) 1.4 MB. 16 MB holds
# about 70 display-size ones (six cameras × a few grids and calibrations). Thread-safe: viser callbacks
# run on a thread pool.
_LOOKUP_CACHE: ByteLru[tuple, np.ndarray] = ByteLru("ground-lookup", 16 * MB, lambda lookup: lookup.nbytes)


def _compute_ground_cell_lookup(
    camera: CameraView, grid: BevGrid, width: int, height: int, stride: int
) -> np.ndarray:
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    K = scaled_intrinsics(camera, (width, height))
    T_ego_from_cam = np.asarray(camera.T_ego_from_cam, dtype=np.float64)
    # Block centres in pixel coordinates (pixel i spans [i, i + 1), as in geometry.project_points).
    u = np.minimum(np.arange(0, width, stride) + stride / 2.0, width - 0.5)  # (w',)
    v = np.minimum(np.arange(0, height, stride) + stride / 2.0, height - 0.5)  # (h',)
    uu, vv = np.meshgrid(u, v)  # (h', w')
    pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1)  # (h', w', 3)
    rays_cam = pix @ np.linalg.inv(K).T  # (h', w', 3), z = 1
    rays_ego = rays_cam @ T_ego_from_cam[:3, :3].T  # (h', w', 3)
    origin_ego = T_ego_from_cam[:3, 3]  # (3,)
    dz = rays_ego[..., 2]
    # Only rays going down reach the ground in front of the camera.
    hits = dz < -1e-9
    s = np.where(hits, -origin_ego[2] / np.where(hits, dz, -1.0), -1.0)
    hits &= s > 0
    x_ego = origin_ego[0] + s * rays_ego[..., 0]
    y_ego = origin_ego[1] + s * rays_ego[..., 1]
    row, col = grid.ego_to_index(x_ego, y_ego)
    hits &= (row >= 0) & (row < grid.rows) & (col >= 0) & (col < grid.cols)
    return np.where(hits, row * grid.cols + col, -1).astype(np.int32)


def project_cells_to_camera(
    cells: np.ndarray,
    fill: np.ndarray | float,
    grid: BevGrid,
    camera: CameraView,
    size: tuple[int, int] | None = None,
    stride: int = 2,
) -> np.ndarray:
    """(rows, cols, ...) per-cell data -> (H, W, ...) image: each pixel takes the cell of its ground point.

    Pixels that see no ground inside the grid (sky, horizon, beyond the range) get ``fill``.
    ``size`` = (width, height) of the target image (default: the camera's calibrated size).
    """
    if cells.shape[:2] != (grid.rows, grid.cols):
        raise ValueError(f"BEV map has shape {cells.shape[:2]}, grid is {grid.rows}x{grid.cols}")
    width, height = size if size is not None else (camera.width, camera.height)
    lookup = ground_cell_lookup(camera, grid, (width, height), stride)  # (h', w')
    flat = cells.reshape(grid.num_cells, *cells.shape[2:])
    fill_row = np.broadcast_to(np.asarray(fill, dtype=cells.dtype), (1, *cells.shape[2:]))
    table = np.concatenate([flat, fill_row], axis=0)  # index -1 -> fill
    coarse = table[lookup]  # (h', w', ...)
    if stride == 1:
        return coarse
    # Nearest keeps cell boundaries sharp; the crop removes the padding of the last block.
    up = (lookup.shape[1] * stride, lookup.shape[0] * stride)
    full = cv2.resize(coarse, up, interpolation=cv2.INTER_NEAREST)
    return full[:height, :width]


def bev_map_to_camera(
    bev_map: np.ndarray,
    grid: BevGrid,
    camera: CameraView,
    size: tuple[int, int] | None = None,
    stride: int = 2,
) -> np.ndarray:
    """(rows, cols) BEV map -> (H, W) float32 image of the map seen through ``camera`` on the ground.

    NaN where the pixel sees no ground inside the grid. ``size`` = (width, height) of the target image.
    """
    values = np.asarray(bev_map, dtype=np.float32)
    if values.ndim != 2:
        raise ValueError(f"a BEV map is a 2-D array, got shape {values.shape}")
    return project_cells_to_camera(values, np.nan, grid, camera, size, stride)

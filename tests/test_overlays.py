"""Camera overlays and heatmaps: box wireframes land where the pinhole model says, nothing behind the
camera is drawn, the ground-plane heatmap lights the right pixels, and the mosaic follows nuScenes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from app.heatmap import (
    DIVERGING,
    TURBO,
    ColorScale,
    bev_map_to_camera,
    bev_to_rgba,
    colorize,
    shared_scale,
    symmetric_scale,
)
from app.overlays import (
    CLASS_COLORS,
    blend_heatmap,
    box_segments_px,
    camera_mosaic,
    draw_bev_heatmap,
    draw_boxes,
    overlay_sample,
)
from model.data.geometry import BevGrid, project_points
from model.data.rig import make_rig
from model.data.sample import CAMERA_LAYOUT, Box3D, CameraView, Sample

SCALE = 0.5  # 800 x 450 images, f = 400 / tan(35°)
F_FRONT = 400 / math.tan(math.radians(35))
CAM_FRONT_EGO = np.array([1.70, 0.0, 1.51])


def _cameras(tmp_path: Path) -> dict[str, CameraView]:
    return {
        name: CameraView(name, tmp_path / f"{name}.png", cam.K, cam.T_ego_from_cam, cam.width, cam.height)
        for name, cam in make_rig(SCALE).items()
    }


def _box(x: float, y: float = 0.0, yaw: float = 0.0, length: float = 4.0, category: str = "vehicle.car"):
    return Box3D(
        token=f"box-{x}-{y}",
        center_ego=np.array([x, y, 0.8]),
        size_lwh=np.array([length, 1.8, 1.6]),
        yaw_ego=yaw,
        category=category,
        attributes=(),
        velocity_ego=np.array([0.0, 0.0]),
        instance_token="inst",
    )


def _drawn(image: np.ndarray) -> np.ndarray:
    return image.any(axis=2)


def test_box_in_front_lands_at_pinhole_pixels(tmp_path: Path) -> None:
    camera = _cameras(tmp_path)["CAM_FRONT"]
    black = np.zeros((450, 800, 3), np.uint8)
    out = draw_boxes(black, [_box(10.0)], camera, thickness=1, antialias=False)
    ys, xs = np.nonzero(_drawn(out))
    # The near face (x = 8 m, depth 6.3 m) bounds the drawing: y = ±0.9 m, z from 0 to 1.6 m.
    depth = 8.0 - CAM_FRONT_EGO[0]
    u_left, u_right = 400 - F_FRONT * 0.9 / depth, 400 + F_FRONT * 0.9 / depth
    v_top, v_bottom = 225 - F_FRONT * (1.6 - 1.51) / depth, 225 + F_FRONT * 1.51 / depth
    assert abs(xs.min() - u_left) <= 1.5 and abs(xs.max() - u_right) <= 1.5
    assert abs(ys.min() - v_top) <= 1.5 and abs(ys.max() - v_bottom) <= 1.5
    colors = {tuple(c) for c in out[ys, xs]}
    assert colors == {CLASS_COLORS["car"]}


def test_front_face_is_marked_by_its_diagonals(tmp_path: Path) -> None:
    camera = _cameras(tmp_path)["CAM_FRONT"]
    black = np.zeros((450, 800, 3), np.uint8)
    # The diagonals cross at the front face's centre (x = 12 m facing away, x = 8 m when turned around).
    v_far = 225 + F_FRONT * (1.51 - 0.8) / (12.0 - CAM_FRONT_EGO[0])
    v_near = 225 + F_FRONT * (1.51 - 0.8) / (8.0 - CAM_FRONT_EGO[0])
    facing_away = _drawn(draw_boxes(black, [_box(10.0)], camera, thickness=1, antialias=False))
    facing_us = _drawn(draw_boxes(black, [_box(10.0, yaw=math.pi)], camera, thickness=1, antialias=False))
    assert facing_away[round(v_far) - 1 : round(v_far) + 2, 399:402].any()
    assert not facing_away[round(v_near) - 1 : round(v_near) + 2, 399:402].any()
    assert facing_us[round(v_near) - 1 : round(v_near) + 2, 399:402].any()
    assert not facing_us[round(v_far) - 1 : round(v_far) + 2, 399:402].any()


def test_box_behind_the_camera_draws_nothing(tmp_path: Path) -> None:
    camera = _cameras(tmp_path)["CAM_FRONT"]
    image = np.full((450, 800, 3), 50, np.uint8)
    out = draw_boxes(image, [_box(-10.0)], camera)
    assert np.array_equal(out, image)
    segments, owner = box_segments_px([_box(-10.0)], camera)
    assert segments.shape == (0, 2, 2) and owner.shape == (0,)


def test_box_through_the_camera_draws_only_its_front_part(tmp_path: Path) -> None:
    camera = _cameras(tmp_path)["CAM_FRONT"]
    black = np.zeros((450, 800, 3), np.uint8)
    # From x = -3 m to 7 m around the camera (x = 1.7 m); its visible part starts at the near plane.
    straddling = _box(2.0, length=10.0)
    near_x = CAM_FRONT_EGO[0] + 0.1
    truncated = _box((near_x + 7.0) / 2, length=7.0 - near_x)
    drawn = _drawn(draw_boxes(black, [straddling], camera, thickness=1, antialias=False))
    allowed = _drawn(draw_boxes(black, [truncated], camera, thickness=3, antialias=False))
    assert drawn.any()
    assert not (drawn & ~allowed).any()  # nothing mirrored from behind the camera


def test_images_smaller_than_the_calibration_scale_the_intrinsics(tmp_path: Path) -> None:
    camera = _cameras(tmp_path)["CAM_FRONT"]  # calibrated 800 x 450
    full = _drawn(draw_boxes(np.zeros((450, 800, 3), np.uint8), [_box(10.0)], camera, antialias=False))
    half = _drawn(draw_boxes(np.zeros((225, 400, 3), np.uint8), [_box(10.0)], camera, antialias=False))
    ys_full, xs_full = np.nonzero(full)
    ys_half, xs_half = np.nonzero(half)
    assert abs(xs_half.min() - xs_full.min() / 2) <= 1.5 and abs(ys_half.max() - ys_full.max() / 2) <= 1.5


def _hot_cell_map(grid: BevGrid, x: float, y: float) -> tuple[np.ndarray, tuple[int, int]]:
    bev = np.zeros((grid.rows, grid.cols))
    row, col = (int(v) for v in grid.ego_to_index(x, y))
    bev[row, col] = 1.0
    return bev, (row, col)


def test_hot_cell_lights_the_pixels_that_see_its_ground(tmp_path: Path) -> None:
    grid = BevGrid()
    camera = _cameras(tmp_path)["CAM_FRONT"]
    bev, (row, col) = _hot_cell_map(grid, 15.0, 0.0)
    values = bev_map_to_camera(bev, grid, camera, stride=1)
    assert values.shape == (450, 800)
    lit_v, lit_u = np.nonzero(values > 0.5)
    # The cell's ground footprint (z = 0), projected by the pinhole model, bounds the lit pixels (up to
    # the pixel centres near the footprint's sharp corners).
    cx, cy = grid.cell_to_ego(row, col)
    hx, hy = grid.cell_x / 2, grid.cell_y / 2
    corners = np.array([[cx + dx, cy + dy, 0.0] for dx in (-hx, hx) for dy in (-hy, hy)])
    proj = project_points(corners, camera.K, camera.T_ego_from_cam, camera.width, camera.height)
    assert proj.in_image.all()
    assert abs(lit_u.min() - proj.uv[:, 0].min()) <= 2.0 and abs(lit_u.max() - proj.uv[:, 0].max()) <= 2.0
    assert abs(lit_v.min() - proj.uv[:, 1].min()) <= 2.0 and abs(lit_v.max() - proj.uv[:, 1].max()) <= 2.0
    centre = project_points(np.array([[cx, cy, 0.0]]), camera.K, camera.T_ego_from_cam, 800, 450).uv[0]
    assert values[int(centre[1]), int(centre[0])] == 1.0
    # The sky sees no ground; the rest of the ground in range is the map's zero.
    assert np.isnan(values[:200]).all()
    assert np.nanmax(values[values < 0.5]) == 0.0
    # The coarse lookup gives the same picture up to its block size.
    coarse = bev_map_to_camera(bev, grid, camera, stride=4)
    assert coarse.shape == values.shape
    assert np.mean((coarse > 0.5) != (values > 0.5)) < 0.002


def test_cell_in_front_is_not_seen_by_the_back_camera(tmp_path: Path) -> None:
    grid = BevGrid()
    bev, _ = _hot_cell_map(grid, 15.0, 0.0)
    values = bev_map_to_camera(bev, grid, _cameras(tmp_path)["CAM_BACK"])
    assert not (values > 0).any()
    behind, _ = _hot_cell_map(grid, -15.0, 0.0)
    assert (bev_map_to_camera(behind, grid, _cameras(tmp_path)["CAM_BACK"]) > 0.5).any()


def test_cell_blending_matches_per_pixel_blending(tmp_path: Path) -> None:
    grid = BevGrid()
    camera = _cameras(tmp_path)["CAM_FRONT_LEFT"]
    rng = np.random.default_rng(0)
    bev = rng.random((grid.rows, grid.cols))
    image = rng.integers(0, 256, (450, 800, 3), dtype=np.uint8)
    scale = ColorScale(0.0, 1.0)
    fast = draw_bev_heatmap(image, bev, grid, camera, scale)
    slow = blend_heatmap(image, bev_map_to_camera(bev, grid, camera), scale)
    assert np.abs(fast.astype(int) - slow.astype(int)).max() <= 1
    assert not np.array_equal(fast, image)
    with pytest.raises(ValueError, match="grid"):
        bev_map_to_camera(np.zeros((10, 10)), grid, camera)


def test_colour_scales_and_textures() -> None:
    low, high = np.array([[0.0, 1.0]]), np.array([[1.0, 3.0]])
    scale = shared_scale(low, high)
    assert (scale.vmin, scale.vmax) == (0.0, 3.0)
    # Under a shared scale the same value gets the same colour in both maps.
    assert np.array_equal(colorize(low, scale)[0][0, 1], colorize(high, scale)[0][0, 0])
    diff = np.array([[-2.0, 0.0, 1.0]])
    sym = symmetric_scale(diff)
    assert (sym.vmin, sym.vmax) == (-2.0, 2.0)
    rgb, strength = colorize(diff, sym, DIVERGING)
    assert tuple(rgb[0, 1]) == (247, 247, 247) and strength[0, 1] == 0.0  # zero change: white, see-through
    assert rgb[0, 0, 2] > rgb[0, 0, 0] and rgb[0, 2, 0] > rgb[0, 2, 2]  # negative blue, positive red
    bev = np.zeros((4, 5))
    bev[0, 4] = 1.0  # front-right cell
    rgba = bev_to_rgba(bev, ColorScale(0.0, 1.0), TURBO, max_alpha=0.5, cell_px=3)
    assert rgba.shape == (12, 15, 4) and rgba.dtype == np.uint8
    assert (rgba[:3, 12:, 3] == 128).all() and (rgba[3:, :, 3] == 0).all()
    nan_rgb, nan_strength = colorize(np.array([[np.nan, 1.0]]), ColorScale(0.0, 1.0))
    assert nan_strength[0, 0] == 0.0


def test_mosaic_follows_the_nuscenes_layout(tmp_path: Path) -> None:
    colours = {name: (20 * i + 40, 200 - 20 * i, 100) for i, row in enumerate(CAMERA_LAYOUT) for name in row}
    colours = {name: (30 * k + 30, 250 - 30 * k, 7 * k) for k, name in enumerate(colours)}
    images = {name: np.full((90, 160, 3), colours[name], np.uint8) for name in colours if name != "CAM_BACK"}
    mosaic = camera_mosaic(images, gap=4)
    assert mosaic.shape == (2 * 90 + 4, 3 * 160 + 2 * 4, 3)
    for r, row in enumerate(CAMERA_LAYOUT):
        for c, name in enumerate(row):
            centre = mosaic[r * 94 + 60, c * 164 + 80]
            if name == "CAM_BACK":
                assert tuple(centre) == (24, 24, 24)  # missing camera: dark tile
            else:
                assert tuple(centre) == colours[name]
    # The label sits in each tile's top-left corner.
    assert (mosaic[2:8, 2:20] != np.array(colours["CAM_FRONT_LEFT"])).any()
    resized = camera_mosaic(images, tile_size=(80, 45), labels=False)
    assert resized.shape == (2 * 45 + 4, 3 * 80 + 8, 3)


def test_overlay_sample_draws_boxes_and_heatmap_on_every_camera(tmp_path: Path) -> None:
    cameras = _cameras(tmp_path)
    boxes = (_box(10.0), _box(-9.0, category="vehicle.bus.rigid"))
    sample = Sample("s", 0, "sc", "scene", cameras, np.eye(4), boxes)
    images = {name: np.zeros((450, 800, 3), np.uint8) for name in cameras}
    grid = BevGrid()
    bev, _ = _hot_cell_map(grid, 15.0, 0.0)
    out = overlay_sample(sample, images, bev_map=bev, grid=grid)
    assert set(out) == set(cameras)
    assert _drawn(out["CAM_FRONT"]).any() and _drawn(out["CAM_BACK"]).any()
    # Anti-aliased lines: the brightest drawn pixels carry the class colour.
    back = out["CAM_BACK"].reshape(-1, 3).astype(int)
    brightest = back[np.argmax(back.sum(axis=1))]
    assert np.abs(brightest - np.array(CLASS_COLORS["bus"])).max() <= 12
    boxes_only = overlay_sample(sample, images)
    assert _drawn(out["CAM_FRONT"]).sum() > _drawn(boxes_only["CAM_FRONT"]).sum()  # heatmap added
    with pytest.raises(ValueError, match="grid"):
        overlay_sample(sample, images, bev_map=bev)

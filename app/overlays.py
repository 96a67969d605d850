"""Drawing on the six camera images with OpenCV: 3D box wireframes, the projected heatmap, the mosaic.

Images are (H, W, 3) uint8 RGB. An image may be smaller than its camera's calibrated size (the viewer
shows 800x450 copies of 1600x900 frames): the intrinsics are scaled to the image.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import cv2
import numpy as np

from app.heatmap import (
    TURBO,
    Colormap,
    ColorScale,
    colorize,
    heatmap_rgba,
    project_cells_to_camera,
    scaled_intrinsics,
    shared_scale,
)
from model.data.geometry import BOX_EDGES, BevGrid, box_corners, invert_transform
from model.data.sample import CAMERA_LAYOUT, Box3D, CameraView, Sample

# One colour per detection class, shared by the camera overlays and the 3D view. Tableau-like hues
# picked to stay distinct from each other and from the turbo heatmap's dominant blue/red ends.
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "car": (255, 158, 0),
    "truck": (140, 86, 75),
    "construction_vehicle": (188, 189, 34),
    "bus": (148, 103, 189),
    "trailer": (227, 119, 194),
    "barrier": (127, 127, 127),
    "motorcycle": (23, 190, 207),
    "bicycle": (44, 160, 44),
    "pedestrian": (31, 119, 255),
    "traffic_cone": (255, 60, 60),
}
OTHER_COLOR: tuple[int, int, int] = (200, 200, 200)  # categories outside the ten detection classes


def box_color(box: Box3D) -> tuple[int, int, int]:
    """RGB of a box's detection class (light grey for other categories)."""
    cls = box.detection_class
    return CLASS_COLORS[cls] if cls is not None else OTHER_COLOR


# Wireframe segments: the 12 box edges plus the two diagonals of the front face (corners 0-3), which
# mark the heading as nuScenes' viewers do.
_SEGMENTS = np.array([*BOX_EDGES, (0, 2), (1, 3)], dtype=np.intp)  # (14, 2)
NEAR_PLANE_M = 0.1  # segments are cut where they cross this depth in front of the camera


def box_segments_px(
    boxes: Iterable[Box3D], camera: CameraView, size: tuple[int, int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Project box wireframes into a camera, clipped at the near plane.

    Returns ((S, 2, 2) float pixel end points, (S,) int index of the box each segment belongs to).
    Segments wholly behind the near plane are dropped; a segment crossing it is cut at the plane, so
    nothing behind the camera is ever drawn. ``size`` = (width, height) of the target image.
    """
    boxes = list(boxes)
    if not boxes:
        return np.zeros((0, 2, 2)), np.zeros((0,), dtype=np.intp)
    width, height = size if size is not None else (camera.width, camera.height)
    K = scaled_intrinsics(camera, (width, height))
    corners_ego = np.stack([box_corners(b.center_ego, b.size_lwh, b.yaw_ego) for b in boxes])  # (N, 8, 3)
    T_cam_from_ego = invert_transform(np.asarray(camera.T_ego_from_cam, dtype=np.float64))
    corners_cam = corners_ego @ T_cam_from_ego[:3, :3].T + T_cam_from_ego[:3, 3]  # (N, 8, 3)
    seg_cam = corners_cam[:, _SEGMENTS]  # (N, 14, 2, 3)
    owner = np.repeat(np.arange(len(boxes)), len(_SEGMENTS))  # (N·14,)
    seg_cam = seg_cam.reshape(-1, 2, 3)  # (S, 2, 3)
    a, b = seg_cam[:, 0], seg_cam[:, 1]  # (S, 3) each
    a_in, b_in = a[:, 2] >= NEAR_PLANE_M, b[:, 2] >= NEAR_PLANE_M
    keep = a_in | b_in
    # Move the end behind the plane onto it, along the segment.
    dz = b[:, 2] - a[:, 2]
    t = np.where(np.abs(dz) > 1e-12, (NEAR_PLANE_M - a[:, 2]) / np.where(np.abs(dz) > 1e-12, dz, 1.0), 0.0)
    cut = a + t[:, None] * (b - a)  # (S, 3) the crossing point
    a = np.where((~a_in & b_in)[:, None], cut, a)
    b = np.where((a_in & ~b_in)[:, None], cut, b)
    ends_cam = np.stack([a, b], axis=1)[keep]  # (S', 2, 3)
    uvw = ends_cam @ K.T  # (S', 2, 3)
    return uvw[..., :2] / uvw[..., 2:3], owner[keep]


def draw_boxes(
    image: np.ndarray,
    boxes: Iterable[Box3D],
    camera: CameraView,
    thickness: int = 2,
    antialias: bool = True,
) -> np.ndarray:
    """A copy of ``image`` with the boxes' wireframes in their class colours."""
    out = np.ascontiguousarray(image).copy()
    boxes = list(boxes)
    segments_px, owner = box_segments_px(boxes, camera, (image.shape[1], image.shape[0]))
    if not len(owner):
        return out
    # cv2.line takes int coordinates; clamp far-off ends (near-plane cuts can land very wide) to a
    # range where cv2's own clipping stays exact.
    limit = 8 * max(image.shape[:2])
    pts = np.round(np.clip(segments_px, -limit, limit)).astype(np.int32)  # (S, 2, 2)
    colors = np.array([box_color(b) for b in boxes])[owner]  # (S, 3)
    line_type = cv2.LINE_AA if antialias else cv2.LINE_8
    # One polylines call per colour instead of one cv2.line per segment.
    for color in np.unique(colors, axis=0):
        mask = np.all(colors == color, axis=1)
        cv2.polylines(out, list(pts[mask]), False, tuple(int(c) for c in color), thickness, line_type)
    return out


def blend_rgba(image: np.ndarray, rgba: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 image with an (H, W, 4) uint8 RGBA layer composited on top."""
    if rgba.shape[:2] != image.shape[:2] or rgba.shape[2] != 4:
        raise ValueError(f"RGBA layer of shape {rgba.shape} does not fit image of shape {image.shape}")
    return _blend(image, np.ascontiguousarray(rgba[..., :3]), rgba[..., 3].astype(np.float32) / 255.0)


def _blend(image: np.ndarray, layer_rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """image·(1 − alpha) + layer·alpha with (H, W) float32 alpha, in one C call (numpy float blending
    was ~5x slower on 800x450 images)."""
    return cv2.blendLinear(layer_rgb, np.ascontiguousarray(image), alpha, 1.0 - alpha)


def blend_heatmap(
    image: np.ndarray,
    values: np.ndarray,
    scale: ColorScale | None = None,
    cmap: Colormap = TURBO,
    max_alpha: float = 0.6,
) -> np.ndarray:
    """``image`` with an (H, W) value map blended on top; alpha grows with the value, NaN leaves it."""
    if values.shape != image.shape[:2]:
        raise ValueError(f"heatmap shape {values.shape} does not match image shape {image.shape[:2]}")
    return blend_rgba(image, heatmap_rgba(values, scale, cmap, max_alpha))


def draw_bev_heatmap(
    image: np.ndarray,
    bev_map: np.ndarray,
    grid: BevGrid,
    camera: CameraView,
    scale: ColorScale | None = None,
    cmap: Colormap = TURBO,
    max_alpha: float = 0.6,
) -> np.ndarray:
    """``image`` with a (rows, cols) BEV map projected from the ground plane and blended on top.

    Same picture as ``blend_heatmap(image, bev_map_to_camera(...))`` but colours the few cells rather
    than every pixel, which is what makes it cheap enough to redraw per frame.
    """
    if not 0.0 <= max_alpha <= 1.0:
        raise ValueError(f"max_alpha must be in [0, 1], got {max_alpha}")
    cells_rgb, strength = colorize(bev_map, scale, cmap)  # (rows, cols, 3), (rows, cols)
    cells_alpha = (strength * max_alpha).astype(np.float32)
    size = (image.shape[1], image.shape[0])
    layer_rgb = project_cells_to_camera(cells_rgb, np.zeros(3, np.uint8), grid, camera, size)  # (H, W, 3)
    alpha = project_cells_to_camera(cells_alpha, 0.0, grid, camera, size)  # (H, W)
    return _blend(image, layer_rgb, alpha)


def overlay_sample(
    sample: Sample,
    images: Mapping[str, np.ndarray],
    *,
    show_boxes: bool = True,
    bev_map: np.ndarray | None = None,
    grid: BevGrid | None = None,
    scale: ColorScale | None = None,
    cmap: Colormap = TURBO,
) -> dict[str, np.ndarray]:
    """Each camera's image with the heatmap (if ``bev_map``) and the sample's boxes drawn on.

    With a ``bev_map`` the colour scale defaults to the map's own range, shared by the six cameras.
    """
    if bev_map is not None:
        if grid is None:
            raise ValueError("overlay_sample: a bev_map needs its grid")
        scale = scale if scale is not None else shared_scale(bev_map)
    out: dict[str, np.ndarray] = {}
    for name, image in images.items():
        camera = sample.cameras.get(name)
        if camera is None:
            raise ValueError(f"sample {sample.token}: no calibration for image of {name}")
        drawn = image
        if bev_map is not None:
            drawn = draw_bev_heatmap(drawn, bev_map, grid, camera, scale, cmap)
        if show_boxes:
            drawn = draw_boxes(drawn, sample.boxes, camera)
        out[name] = drawn
    return out


def camera_mosaic(
    images: Mapping[str, np.ndarray],
    tile_size: tuple[int, int] | None = None,
    labels: bool = True,
    gap: int = 4,
) -> np.ndarray:
    """Six images in the nuScenes layout (FL F FR / BL B BR) -> one (2·h + gap, 3·w + 2·gap, 3) image.

    ``tile_size`` = (width, height); by default the size of the first image found. A missing camera
    leaves a dark tile saying so.
    """
    present = [images[n] for row in CAMERA_LAYOUT for n in row if n in images]
    if tile_size is None:
        if not present:
            raise ValueError("camera_mosaic: no images given")
        tile_size = (present[0].shape[1], present[0].shape[0])
    w, h = tile_size
    mosaic = np.full((2 * h + gap, 3 * w + 2 * gap, 3), 24, dtype=np.uint8)
    for r, row in enumerate(CAMERA_LAYOUT):
        for c, name in enumerate(row):
            y0, x0 = r * (h + gap), c * (w + gap)
            tile = mosaic[y0 : y0 + h, x0 : x0 + w]
            image = images.get(name)
            if image is not None:
                if image.shape[:2] != (h, w):
                    image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
                tile[:] = image[..., :3]
            if labels:
                _label(tile, name, missing=image is None)
    return mosaic


# Label text height as a share of the tile width. The mosaic is always shown three tiles across, so this
# fixes the label's on-screen size whatever the camera resolution: at 0.085 a mosaic shown 430 px wide
# (the viewer's camera column) has 12 px labels, and the longest name, CAM_FRONT_RIGHT, fills ~95% of
# its tile's width.
LABEL_HEIGHT_OF_TILE_WIDTH = 0.085


def _label(tile: np.ndarray, text: str, missing: bool = False) -> None:
    """Camera name in the tile's top-left corner, white on a dark box so it reads on any image; a missing
    camera also says so in the middle of its (dark) tile."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    height = LABEL_HEIGHT_OF_TILE_WIDTH * tile.shape[1]
    # Strokes ~1/8 of the glyph height: a 1 px stroke on an 800 px tile shrinks to a faint hairline
    # when the browser scales the mosaic down.
    weight = max(1, round(height / 8))
    (_, unit_height), _ = cv2.getTextSize(text, font, 1.0, weight)
    font_scale = height / unit_height
    (tw, th), base = cv2.getTextSize(text, font, font_scale, weight)
    pad = max(2, th // 4)
    cv2.rectangle(tile, (0, 0), (tw + 2 * pad, th + base + 2 * pad), (0, 0, 0), thickness=-1)
    cv2.putText(tile, text, (pad, th + pad), font, font_scale, (255, 255, 255), weight, cv2.LINE_AA)
    if missing:
        (mw, mh), _ = cv2.getTextSize("missing", font, font_scale, weight)
        origin = ((tile.shape[1] - mw) // 2, (tile.shape[0] + mh) // 2)
        cv2.putText(tile, "missing", origin, font, font_scale, (255, 255, 255), weight, cv2.LINE_AA)

"""A self-contained HTML report of a viewer session, for sharing: no scripts, no outside requests.

Images are embedded as base64 data URIs (camera mosaics as JPEG, BEV maps as PNG) and every piece of
user, data or model text is HTML-escaped (after :func:`app.chat.safe_text`, so the file always encodes
as UTF-8).
"""

from __future__ import annotations

import base64
import html
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from app.chat import safe_text
from app.heatmap import (
    DIVERGING,
    TURBO,
    Colormap,
    ColorScale,
    colorize,
    difference_map,
    shared_scale,
    symmetric_scale,
)
from app.overlays import box_color, camera_mosaic
from model.data.geometry import BevGrid, footprints
from model.data.sample import Box3D

REPORT_TILE_SIZE = (480, 270)  # per camera in the mosaic; keeps a report of ~20 questions a few MB
BEV_IMAGE_PX = 300  # rendered side of a BEV map
# The browser itself refuses scripts and any outside fetch, whatever a question contains.
_CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"


@dataclass(frozen=True)
class ModelAnswer:
    """One model's answer to a report question."""

    model_name: str  # e.g. "baseline", "distilled"
    answer: str
    bev_map: np.ndarray | None = None  # (rows, cols) attention over the BEV grid
    correct: bool | None = None  # None without ground truth
    faithfulness: float | None = None


@dataclass(frozen=True)
class ReportEntry:
    """One asked question with what was on screen.

    With exactly two BEV maps the report adds their difference, ``answers[1] − answers[0]``: pass
    (baseline, distilled) in that order to get distilled − baseline.
    """

    question: str
    scene_name: str
    sample_token: str
    camera_images: Mapping[str, np.ndarray]  # camera name -> (H, W, 3) uint8 RGB, overlays drawn
    answers: tuple[ModelAnswer, ...]
    ground_truth: str | None = None
    bev_extent: BevGrid = field(default_factory=BevGrid)  # metric range of the maps (ego marker)
    boxes: tuple[Box3D, ...] = ()  # the key frame's ground truth (ego frame), outlined on every map


def build_report(entries: Sequence[ReportEntry], title: str = "BEVLM Viewer session") -> str:
    """The whole report as one HTML document."""
    sections = [_entry_html(i + 1, entry) for i, entry in enumerate(entries)]
    body = "\n".join(sections) if sections else "<p>No questions were asked in this session.</p>"
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="{_CSP}">
<title>{_escape(title)}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em; color: #222; }}
section {{ border-top: 1px solid #ccc; padding-top: 1em; margin-top: 2em; }}
.mosaic {{ max-width: 100%; height: auto; }}
.maps {{ display: flex; flex-wrap: wrap; gap: 1em; }}
figure {{ margin: 0; }}
figcaption {{ font-size: 0.9em; color: #555; }}
.answer {{ margin: 0.3em 0; }}
.gt {{ color: #225522; }}
</style>
</head>
<body>
<h1>{_escape(title)}</h1>
{body}
</body>
</html>
"""


def _entry_html(number: int, entry: ReportEntry) -> str:
    e = _escape
    parts = [
        "<section>",
        f"<h2>Question {number}</h2>",
        f"<p>Scene {e(entry.scene_name)}, sample <code>{e(entry.sample_token)}</code></p>",
        f"<p><strong>Question:</strong> {e(entry.question)}</p>",
    ]
    for ans in entry.answers:
        verdict = "" if ans.correct is None else (" (correct)" if ans.correct else " (wrong)")
        faith = "" if ans.faithfulness is None else f", faithfulness {ans.faithfulness:+.2f}"
        parts.append(
            f'<p class="answer"><strong>{e(ans.model_name)}:</strong> {e(ans.answer)}{e(verdict + faith)}</p>'
        )
    if entry.ground_truth is not None:
        parts.append(f'<p class="gt"><strong>Ground truth:</strong> {e(entry.ground_truth)}</p>')
    if entry.camera_images:
        mosaic = camera_mosaic(entry.camera_images, tile_size=REPORT_TILE_SIZE)
        parts.append(f'<img class="mosaic" alt="six cameras" src="{_data_uri(mosaic, ".jpg")}">')
    maps = [(a.model_name, a.bev_map) for a in entry.answers if a.bev_map is not None]
    if maps:
        parts.append('<div class="maps">')
        scale = shared_scale(*(m for _, m in maps))
        for name, bev_map in maps:
            parts.append(
                _bev_figure(f"{name} attention", bev_map, scale, TURBO, entry.bev_extent, entry.boxes)
            )
        if len(maps) == 2:
            (name0, map0), (name1, map1) = maps
            diff = difference_map(map1, map0)
            parts.append(
                _bev_figure(
                    f"{name1} − {name0}",
                    diff,
                    symmetric_scale(diff),
                    DIVERGING,
                    entry.bev_extent,
                    entry.boxes,
                )
            )
        parts.append("</div>")
    parts.append("</section>")
    return "\n".join(parts)


def _bev_figure(
    caption: str,
    bev_map: np.ndarray,
    scale: ColorScale,
    cmap: Colormap,
    extent: BevGrid,
    boxes: Sequence[Box3D] = (),
) -> str:
    image = render_bev_image(bev_map, scale, cmap, extent, boxes)
    label = f"{caption} (scale {scale.vmin:.3g} to {scale.vmax:.3g}; ego facing up)"
    return (
        f'<figure><img alt="{_escape(caption)}" src="{_data_uri(image, ".png")}">'
        f"<figcaption>{_escape(label)}</figcaption></figure>"
    )


def render_bev_image(
    bev_map: np.ndarray,
    scale: ColorScale,
    cmap: Colormap = TURBO,
    extent: BevGrid | None = None,
    boxes: Sequence[Box3D] = (),
) -> np.ndarray:
    """(rows, cols) map -> (BEV_IMAGE_PX, BEV_IMAGE_PX, 3) RGB, ego facing up, with the ego drawn as a
    white triangle at its position in ``extent``'s range and the footprints of ``boxes`` (ground truth,
    ego frame) outlined in their class colours, so one can see whether the attention lies on them."""
    rgb, _ = colorize(bev_map, scale, cmap)  # (rows, cols, 3)
    image = cv2.resize(rgb, (BEV_IMAGE_PX, BEV_IMAGE_PX), interpolation=cv2.INTER_NEAREST)
    extent = extent if extent is not None else BevGrid()
    _draw_footprints(image, boxes, extent)
    # Pixel of the ego origin: the fraction of the range in front of / left of it.
    v = extent.x_range[1] / (extent.x_range[1] - extent.x_range[0]) * BEV_IMAGE_PX
    u = extent.y_range[1] / (extent.y_range[1] - extent.y_range[0]) * BEV_IMAGE_PX
    triangle = np.array([[u, v - 8], [u - 5, v + 6], [u + 5, v + 6]], dtype=np.int32)
    cv2.fillPoly(image, [triangle], (255, 255, 255))
    cv2.polylines(image, [triangle], True, (0, 0, 0), 1, cv2.LINE_AA)
    return image


def _draw_footprints(image: np.ndarray, boxes: Sequence[Box3D], extent: BevGrid) -> None:
    """Outline each box's footprint on ``image`` (a BEV picture of ``extent``, ego facing up) in place:
    a dark under-stroke, then the class colour on top, legible over any heatmap colour."""
    px_per_m_v = image.shape[0] / (extent.x_range[1] - extent.x_range[0])
    px_per_m_u = image.shape[1] / (extent.y_range[1] - extent.y_range[0])
    for box in boxes:
        corners_ego = footprints(
            np.asarray(box.center_ego[:2])[None], np.array([box.yaw_ego]), *box.size_lwh[:2]
        )[0]  # (4, 2) ego x, y
        u = (extent.y_range[1] - corners_ego[:, 1]) * px_per_m_u  # image column: ego +y is left
        v = (extent.x_range[1] - corners_ego[:, 0]) * px_per_m_v  # image row: ego +x is up
        polygon = np.round(np.stack([u, v], axis=1)).astype(np.int32)
        cv2.polylines(image, [polygon], True, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.polylines(image, [polygon], True, box_color(box), 2, cv2.LINE_AA)


def _escape(text: str) -> str:
    """Text for an HTML element or a quoted attribute value."""
    return html.escape(safe_text(text), quote=True)


def _data_uri(image_rgb: np.ndarray, ext: str) -> str:
    params = [cv2.IMWRITE_JPEG_QUALITY, 85] if ext == ".jpg" else []
    ok, encoded = cv2.imencode(ext, np.ascontiguousarray(image_rgb[..., ::-1]), params)
    if not ok:
        raise ValueError(f"could not encode a {image_rgb.shape} image as {ext}")
    mime = "image/jpeg" if ext == ".jpg" else "image/png"
    return f"data:{mime};base64,{base64.b64encode(encoded.tobytes()).decode('ascii')}"

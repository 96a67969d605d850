"""A self-contained HTML report of a viewer session, for sharing: no scripts, no outside requests.

Images are embedded as base64 data URIs (camera mosaics as JPEG, BEV maps as PNG, each map with its
colour bar drawn in) and every piece of user, data or model text is HTML-escaped (after
:func:`app.chat.safe_text`, so the file always encodes as UTF-8). Each entry records what reproduces it
(scene, key frame, sample, checkpoints, map method, answer token, layers), and the report the time of
export and the code's git commit.
"""

from __future__ import annotations

import base64
import functools
import html
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np

from app.chat import faithfulness_words, layers_words, safe_text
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
from model.lm.attribution import MapMethod

REPORT_TILE_SIZE = (480, 270)  # per camera in the mosaic; keeps a report of ~20 questions a few MB
BEV_IMAGE_PX = 300  # rendered side of a BEV map
RING_STEP_M = 10.0  # distance rings around the ego on a BEV map
RING_RGB = (235, 235, 235)
# A named or selected object: the yellow the cameras and the 3D view highlight it in, thicker than the
# class outlines, over a dark under-stroke so it reads over any heatmap colour.
NAMED_RGB = (255, 230, 0)
# Colour bar under each map: cv2's simplex font at this scale draws digits 14 px tall, legible at 1:1.
_BAR_FONT, _BAR_FONT_SCALE = cv2.FONT_HERSHEY_SIMPLEX, 0.65
_BAR_STRIP_PX, _BAR_MARGIN_PX = 14, 8
_MAP_FONT = cv2.FONT_HERSHEY_SIMPLEX  # ring and object labels on a map
_REPO_ROOT = Path(__file__).resolve().parents[1]
# The browser itself refuses scripts and any outside fetch, whatever a question contains.
_CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"


@dataclass(frozen=True)
class NamedBox:
    """An object marked on every BEV map over the ground-truth outlines: one a question (or an answer)
    names by its c-tag, labelled with the tag ("c1"), or the one the user selected ("selected")."""

    label: str
    box: Box3D  # ego frame


@dataclass(frozen=True)
class ModelAnswer:
    """One model's answer to a report question."""

    model_name: str  # e.g. "baseline", "distilled"
    answer: str
    bev_map: np.ndarray | None = None  # (rows, cols) attention over the BEV grid
    correct: bool | None = None  # None without ground truth
    faithfulness: float | None = None
    rouge_l: float | None = None  # against a free-text ground truth, where ``correct`` has no verdict
    checkpoint: str | None = None  # what identifies the weights (the checkpoint directory); None: unknown


@dataclass(frozen=True)
class KeyFramePosition:
    """Where a sample sits in its scene, numbered from 1 as the viewer's chat tags ("key frame N")."""

    number: int
    count: int

    @property
    def label(self) -> str:
        return f"key frame {self.number} of {self.count}"


@dataclass(frozen=True)
class MapSource:
    """Which where-it-looked map an entry's figures show: what the viewer needs to draw it again."""

    method: MapMethod = MapMethod.MEAN
    token: str | None = None  # the answer token's text; None: the map of the whole answer
    layers: range | None = None  # 0-based as the viewer's layer slider; None: not recorded

    @property
    def label(self) -> str:
        token = "whole answer" if self.token is None else f"answer token “{self.token.strip()}”"
        return f"{self.method.value} · {token} · {_layers_label(self.layers)}"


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
    named: tuple[NamedBox, ...] = ()  # the objects the turn's c-tags name, marked on every map
    key_frame: KeyFramePosition | None = None  # None: not known
    map_source: MapSource = field(default_factory=MapSource)


@functools.cache
def code_commit(root: Path = _REPO_ROOT) -> str | None:
    """The short git commit of the code at ``root``, read once per root; None when ``root`` is not a git
    checkout, git is missing or it hangs (a report without its commit beats no report)."""
    try:
        done = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = done.stdout.strip()
    return commit if done.returncode == 0 and commit else None


def build_report(
    entries: Sequence[ReportEntry],
    title: str = "BEVLM Viewer session",
    exported_at: datetime | None = None,
) -> str:
    """The whole report as one HTML document; ``exported_at`` (default: now) is shown in UTC."""
    when = (exported_at or datetime.now(UTC)).astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    commit = code_commit() or "unknown"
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
figcaption {{ font-size: 0.9em; color: #555; max-width: {BEV_IMAGE_PX}px; }}
.answer {{ margin: 0.3em 0; }}
.gt {{ color: #225522; }}
.small {{ font-size: 0.8em; color: #555; margin: 0.2em 0; }}
</style>
</head>
<body>
<h1>{_escape(title)}</h1>
<p class="small">Exported {when} (UTC) from code commit <code>{_escape(commit)}</code>. BEV maps: ego at the
white triangle, facing up; ground-truth boxes outlined; the objects a question or answer names by c-tag
outlined in yellow with their tag; layers numbered from 0 as in the viewer.</p>
{body}
</body>
</html>
"""


def _entry_html(number: int, entry: ReportEntry) -> str:
    e = _escape
    where = f"Scene {e(entry.scene_name)}"
    if entry.key_frame is not None:
        where += f" · {e(entry.key_frame.label)}"
    checkpoints = " · ".join(
        f"{e(a.model_name)} <code>{e(a.checkpoint or 'unknown')}</code>" for a in entry.answers
    )
    parts = [
        "<section>",
        f"<h2>Question {number}</h2>",
        f"<p>{where}</p>",
        f'<p class="small">sample <code>{e(entry.sample_token)}</code></p>',
        f'<p class="small">checkpoints: {checkpoints}</p>',
        f"<p><strong>Question:</strong> {e(entry.question)}</p>",
    ]
    for ans in entry.answers:
        # Verdict and score in parentheses after the answer's own punctuation, never glued onto it.
        notes = [] if ans.correct is None else ["correct" if ans.correct else "wrong"]
        if ans.rouge_l is not None:
            notes.append(f"matches the ground truth: ROUGE-L {ans.rouge_l:.2f}")
        if ans.faithfulness is not None:
            notes.append(faithfulness_words(ans.faithfulness))
        note = f" ({' · '.join(notes)})" if notes else ""
        parts.append(f'<p class="answer"><strong>{e(ans.model_name)}:</strong> {e(ans.answer)}{e(note)}</p>')
    if entry.ground_truth is not None:
        parts.append(f'<p class="gt"><strong>Ground truth:</strong> {e(entry.ground_truth)}</p>')
    if entry.camera_images:
        mosaic = camera_mosaic(entry.camera_images, tile_size=REPORT_TILE_SIZE)
        parts.append(f'<img class="mosaic" alt="six cameras" src="{_data_uri(mosaic, ".jpg")}">')
    maps = [(a.model_name, a.bev_map) for a in entry.answers if a.bev_map is not None]
    if maps:
        parts.append('<div class="maps">')
        scale = shared_scale(*(m for _, m in maps))
        source = entry.map_source.label
        for name, bev_map in maps:
            parts.append(
                _bev_figure(
                    f"{name} · {source}", bev_map, scale, TURBO, entry.bev_extent, entry.boxes, entry.named
                )
            )
        if len(maps) == 2:
            (name0, map0), (name1, map1) = maps
            diff = difference_map(map1, map0)
            parts.append(
                _bev_figure(
                    f"{name1} − {name0} · {source}",
                    diff,
                    symmetric_scale(diff),
                    DIVERGING,
                    entry.bev_extent,
                    entry.boxes,
                    entry.named,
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
    named: Sequence[NamedBox] = (),
) -> str:
    bev = render_bev_image(bev_map, scale, cmap, extent, boxes, named)
    image = np.vstack([bev, colour_bar(scale, cmap)])
    return (
        f'<figure><img alt="{_escape(caption)}" src="{_data_uri(image, ".png")}">'
        f"<figcaption>{_escape(caption)}</figcaption></figure>"
    )


def colour_bar(scale: ColorScale, cmap: Colormap, width: int = BEV_IMAGE_PX) -> np.ndarray:
    """(h, width, 3) RGB: ``cmap`` from ``scale.vmin`` (left) to ``scale.vmax`` (right) on white, with
    the two ends and the middle value written under it, so the map's colours read as numbers."""
    strip_w = width - 2 * _BAR_MARGIN_PX
    ramp = np.linspace(scale.vmin, scale.vmax, strip_w)[None]  # (1, strip_w)
    strip, _ = colorize(ramp, scale, cmap)
    (_, text_h), baseline = cv2.getTextSize("0", _BAR_FONT, _BAR_FONT_SCALE, 1)
    top, bottom = _BAR_MARGIN_PX, _BAR_MARGIN_PX + _BAR_STRIP_PX
    bar = np.full((bottom + text_h + baseline + 2 * _BAR_MARGIN_PX, width, 3), 255, np.uint8)
    bar[top:bottom, _BAR_MARGIN_PX : _BAR_MARGIN_PX + strip_w] = strip
    cv2.rectangle(bar, (_BAR_MARGIN_PX - 1, top - 1), (_BAR_MARGIN_PX + strip_w, bottom), (0, 0, 0), 1)
    text_y = bottom + _BAR_MARGIN_PX // 2 + text_h
    middle = (scale.vmin + scale.vmax) / 2
    # The end labels align with the strip's ends, the middle one is centred on it.
    for value, align in ((scale.vmin, 0.0), (middle, 0.5), (scale.vmax, 1.0)):
        text = f"{value:.3g}"
        (text_w, _), _ = cv2.getTextSize(text, _BAR_FONT, _BAR_FONT_SCALE, 1)
        x = round(_BAR_MARGIN_PX + align * (strip_w - text_w))
        cv2.putText(bar, text, (x, text_y), _BAR_FONT, _BAR_FONT_SCALE, (0, 0, 0), 1, cv2.LINE_AA)
    return bar


def render_bev_image(
    bev_map: np.ndarray,
    scale: ColorScale,
    cmap: Colormap = TURBO,
    extent: BevGrid | None = None,
    boxes: Sequence[Box3D] = (),
    named: Sequence[NamedBox] = (),
    px: int = BEV_IMAGE_PX,
) -> np.ndarray:
    """(rows, cols) map -> (px, px, 3) RGB, ego facing up, with the ego drawn as a white triangle at its
    position in ``extent``'s range, the footprints of ``boxes`` (ground truth, ego frame) outlined in
    their class colours, so one can see whether the attention lies on them, and each of ``named`` over
    them in yellow with its label, so the object a question is about is found at a glance.

    Strokes and text scale with ``px`` against BEV_IMAGE_PX: a larger image is drawn at its own
    resolution, looking like the normal one, not upscaled from it."""
    zoom = px / BEV_IMAGE_PX
    rgb, _ = colorize(bev_map, scale, cmap)  # (rows, cols, 3)
    image = cv2.resize(rgb, (px, px), interpolation=cv2.INTER_NEAREST)
    extent = extent if extent is not None else BevGrid()
    # Pixel of the ego origin: the fraction of the range in front of / left of it.
    v = extent.x_range[1] / (extent.x_range[1] - extent.x_range[0]) * px
    u = extent.y_range[1] / (extent.y_range[1] - extent.y_range[0]) * px
    _draw_distance_rings(image, extent, (u, v), zoom)
    _draw_footprints(image, boxes, extent, zoom)
    _draw_named(image, named, extent, zoom)
    triangle = np.array(
        [[u, v - 8 * zoom], [u - 5 * zoom, v + 6 * zoom], [u + 5 * zoom, v + 6 * zoom]], dtype=np.int32
    )
    cv2.fillPoly(image, [triangle], (255, 255, 255))
    cv2.polylines(image, [triangle], True, (0, 0, 0), _stroke(1, zoom), cv2.LINE_AA)
    return image


def _draw_distance_rings(
    image: np.ndarray, extent: BevGrid, ego_uv: tuple[float, float], zoom: float
) -> None:
    """Thin light rings every RING_STEP_M metres around the ego, every other one labelled, in place: a map
    then reads in metres (how far out the attention lies) without a separate scale."""
    px_per_m_v = image.shape[0] / (extent.x_range[1] - extent.x_range[0])
    px_per_m_u = image.shape[1] / (extent.y_range[1] - extent.y_range[0])
    reach_m = max(abs(r) for r in (*extent.x_range, *extent.y_range))
    center = (round(ego_uv[0]), round(ego_uv[1]))
    font_scale, line = 0.45 * zoom, _stroke(1, zoom)
    for k in range(1, int(reach_m // RING_STEP_M) + 1):
        axes = (round(k * RING_STEP_M * px_per_m_u), round(k * RING_STEP_M * px_per_m_v))
        cv2.ellipse(image, center, axes, 0, 0, 360, RING_RGB, line, cv2.LINE_AA)
        top = center[1] - axes[1]
        if k % 2 == 0 and top >= 16 * zoom:  # the label just inside the ring's top, where the image has it
            text, org = f"{k * RING_STEP_M:g} m", (center[0] + round(3 * zoom), top + round(14 * zoom))
            cv2.putText(image, text, org, _MAP_FONT, font_scale, (0, 0, 0), 3 * line, cv2.LINE_AA)
            cv2.putText(image, text, org, _MAP_FONT, font_scale, RING_RGB, line, cv2.LINE_AA)


def _draw_footprints(image: np.ndarray, boxes: Sequence[Box3D], extent: BevGrid, zoom: float) -> None:
    """Outline each box's footprint on ``image`` (a BEV picture of ``extent``, ego facing up) in place:
    a dark under-stroke, then the class colour on top, legible over any heatmap colour."""
    for box in boxes:
        polygon = _footprint_px(image, box, extent)
        cv2.polylines(image, [polygon], True, (0, 0, 0), _stroke(4, zoom), cv2.LINE_AA)
        cv2.polylines(image, [polygon], True, box_color(box), _stroke(2, zoom), cv2.LINE_AA)


def _draw_named(image: np.ndarray, named: Sequence[NamedBox], extent: BevGrid, zoom: float) -> None:
    """Each named box's footprint in thick yellow over a dark under-stroke, its label beside it, in place.
    The label sits on the footprint's side away from the ego (above it when ahead, below when behind),
    where it never hides the ego marker, and is kept inside the image."""
    font_scale, text_line = 0.6 * zoom, _stroke(2, zoom)
    for item in named:
        polygon = _footprint_px(image, item.box, extent)
        cv2.polylines(image, [polygon], True, (0, 0, 0), _stroke(8, zoom), cv2.LINE_AA)
        cv2.polylines(image, [polygon], True, NAMED_RGB, _stroke(4, zoom), cv2.LINE_AA)
        (text_w, text_h), _ = cv2.getTextSize(item.label, _MAP_FONT, font_scale, text_line)
        gap = round(6 * zoom)
        top, bottom = int(polygon[:, 1].min()), int(polygon[:, 1].max())
        above = item.box.center_ego[0] >= 0.0 and top - gap - text_h >= 0
        y = top - gap if above else bottom + gap + text_h
        x = min(max(int(polygon[:, 0].min()), gap), image.shape[1] - text_w - gap)
        y = min(max(y, text_h + gap), image.shape[0] - gap)
        cv2.putText(image, item.label, (x, y), _MAP_FONT, font_scale, (0, 0, 0), 3 * text_line, cv2.LINE_AA)
        cv2.putText(image, item.label, (x, y), _MAP_FONT, font_scale, NAMED_RGB, text_line, cv2.LINE_AA)


def _footprint_px(image: np.ndarray, box: Box3D, extent: BevGrid) -> np.ndarray:
    """(4, 2) int32 pixel (column, row) corners of ``box``'s footprint on ``image``, a BEV picture of
    ``extent`` with the ego facing up."""
    px_per_m_v = image.shape[0] / (extent.x_range[1] - extent.x_range[0])
    px_per_m_u = image.shape[1] / (extent.y_range[1] - extent.y_range[0])
    corners_ego = footprints(
        np.asarray(box.center_ego[:2])[None], np.array([box.yaw_ego]), *box.size_lwh[:2]
    )[0]  # (4, 2) ego x, y
    u = (extent.y_range[1] - corners_ego[:, 1]) * px_per_m_u  # image column: ego +y is left
    v = (extent.x_range[1] - corners_ego[:, 0]) * px_per_m_v  # image row: ego +x is up
    return np.round(np.stack([u, v], axis=1)).astype(np.int32)


def _stroke(width: int, zoom: float) -> int:
    """A line ``width`` px wide on a BEV_IMAGE_PX image, on one ``zoom`` times as large."""
    return max(1, round(width * zoom))


def _layers_label(layers: range | None) -> str:
    return "layers not recorded" if layers is None else layers_words(layers)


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

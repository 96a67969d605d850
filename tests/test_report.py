"""The session report: one HTML file that parses, embeds every image as a data URI, fetches nothing
and escapes whatever the user or the model wrote."""

from __future__ import annotations

import base64
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np

from app.report import ModelAnswer, ReportEntry, build_report
from model.data.rig import make_rig
from model.data.sample import load_rgb


class _Collector(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[str] = []
        self.img_srcs: list[str] = []
        self.text: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append(tag)
        if tag == "img":
            self.img_srcs.append(dict(attrs)["src"] or "")

    def handle_data(self, data: str) -> None:
        self.text.append(data)


def _camera_images(tmp_path: Path) -> dict[str, np.ndarray]:
    images = {}
    for i, (name, cam) in enumerate(make_rig(0.1).items()):
        path = tmp_path / f"{name}.png"
        cv2.imwrite(str(path), np.full((cam.height, cam.width, 3), 40 * i, np.uint8))
        images[name] = load_rgb(path, (cam.width, cam.height))
    return images


def _parse(document: str) -> _Collector:
    collector = _Collector()
    collector.feed(document)
    collector.close()
    return collector


def test_report_embeds_images_and_escapes_text(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    question = "<script>alert('x')</script> Is the car & the bus moving?"
    entries = [
        ReportEntry(
            question=question,
            scene_name="scene-0001",
            sample_token="tok1",
            camera_images=_camera_images(tmp_path),
            answers=(
                ModelAnswer("baseline", "No <b>.", rng.random((25, 25)), correct=False),
                ModelAnswer("distilled", "Yes.", rng.random((25, 25)), correct=True, faithfulness=0.25),
            ),
            ground_truth="Yes.",
        ),
        ReportEntry("What is behind?", "scene-0001", "tok2", {}, (ModelAnswer("baseline", "A truck."),)),
    ]
    document = build_report(entries)
    parsed = _parse(document)

    assert "script" not in parsed.tags and "b" not in parsed.tags
    text = "".join(parsed.text)
    assert question in text and "No <b>." in text  # shown literally, as text
    assert "&lt;script&gt;" in document
    assert "Ground truth:" in text and "Yes." in text and "(correct)" in text and "(wrong)" in text
    assert "faithfulness +0.25" in text
    # One mosaic, two BEV maps and their difference; the second entry has neither.
    assert len(parsed.img_srcs) == 4
    assert "distilled − baseline" in text
    for src in parsed.img_srcs:
        assert src.startswith(("data:image/jpeg;base64,", "data:image/png;base64,"))
        raw = np.frombuffer(base64.b64decode(src.split(",", 1)[1]), np.uint8)
        assert cv2.imdecode(raw, cv2.IMREAD_COLOR) is not None
    mosaic = cv2.imdecode(np.frombuffer(base64.b64decode(parsed.img_srcs[0].split(",", 1)[1]), np.uint8), 1)
    assert mosaic.shape[0] < mosaic.shape[1]  # two rows of three
    # Nothing is fetched from outside.
    assert "http://" not in document and "https://" not in document and 'src="data:' in document


def test_empty_session_still_gives_a_document() -> None:
    parsed = _parse(build_report([], title="A <title>"))
    assert "html" in parsed.tags and not parsed.img_srcs
    assert "A <title>" in "".join(parsed.text)


def test_bev_maps_outline_the_ground_truth_footprints() -> None:
    from app.heatmap import ColorScale
    from app.overlays import CLASS_COLORS
    from app.report import BEV_IMAGE_PX, render_bev_image
    from model.data.geometry import BevGrid
    from model.data.sample import Box3D

    grid = BevGrid(rows=10, cols=10)
    car = Box3D(
        token="car", center_ego=np.array([25.6, -10.24, 0.8]), size_lwh=np.array([12.0, 6.0, 1.6]),
        yaw_ego=0.0, category="vehicle.car", attributes=(), velocity_ego=np.zeros(2), instance_token="c",
    )  # fmt: skip
    blank = render_bev_image(np.zeros((10, 10)), ColorScale(0.0, 1.0), extent=grid)
    drawn = render_bev_image(np.zeros((10, 10)), ColorScale(0.0, 1.0), extent=grid, boxes=[car])
    changed = np.any(drawn != blank, axis=2)  # (px, px)
    rows, cols = np.nonzero(changed)
    px_per_m = BEV_IMAGE_PX / 102.4
    # The outline spans the footprint: 12 m along x (image rows), 6 m along y (image columns), centred on
    # ego (25.6, -10.24), i.e. above the ego and to its right.
    stroke_m = 8 / px_per_m  # the 4 px under-stroke and anti-aliasing on both sides
    assert 12.0 <= (rows.max() - rows.min()) / px_per_m <= 12.0 + stroke_m
    assert 6.0 <= (cols.max() - cols.min()) / px_per_m <= 6.0 + stroke_m
    assert (
        abs(rows.mean() - (51.2 - 25.6) * px_per_m) < 3 and abs(cols.mean() - (51.2 + 10.24) * px_per_m) < 3
    )
    colours = {tuple(int(c) for c in drawn[r, k]) for r, k in zip(rows, cols, strict=True)}
    assert CLASS_COLORS["car"] in colours

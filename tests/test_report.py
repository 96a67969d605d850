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

"""The session report: one HTML file that parses, embeds every image as a data URI, fetches nothing
and escapes whatever the user or the model wrote."""

from __future__ import annotations

import base64
import re
from datetime import UTC, datetime, timedelta, timezone
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_session import YES_NO_Q, make_backend, write_tiny_split

from app.heatmap import DIVERGING, TURBO, ColorScale
from app.probes import box_tag, object_question
from app.report import (
    BEV_IMAGE_PX,
    NAMED_RGB,
    KeyFramePosition,
    MapSource,
    ModelAnswer,
    NamedBox,
    ReportEntry,
    build_report,
    code_commit,
    colour_bar,
    render_bev_image,
)
from app.session import SessionError
from model.data.geometry import BevGrid
from model.data.rig import make_rig
from model.data.sample import Box3D, load_rgb
from model.lm.attribution import MapMethod


class _Collector(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[str] = []
        self.img_srcs: list[str] = []
        self.text: list[str] = []
        self.captions: list[str] = []
        self._open: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append(tag)
        if tag == "img":
            self.img_srcs.append(dict(attrs)["src"] or "")
        elif tag == "figcaption":
            self.captions.append("")
        if tag not in {"img", "meta"}:  # void elements have no end tag
            self._open.append(tag)

    def handle_endtag(self, tag: str) -> None:
        if self._open and self._open[-1] == tag:
            self._open.pop()

    def handle_data(self, data: str) -> None:
        self.text.append(data)
        if "figcaption" in self._open:
            self.captions[-1] += data

    @property
    def visible_text(self) -> str:
        """The body text as a reader sees it: whitespace collapsed."""
        return " ".join("".join(self.text).split())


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


def _decode(src: str) -> np.ndarray:
    """A data URI's image as RGB."""
    raw = np.frombuffer(base64.b64decode(src.split(",", 1)[1]), np.uint8)
    return cv2.imdecode(raw, cv2.IMREAD_COLOR)[..., ::-1]


def _box(token: str, x: float, y: float, category: str = "vehicle.car") -> Box3D:
    """A 12 m x 6 m box at ego (x, y), its length along ego x."""
    return Box3D(
        token=token, center_ego=np.array([x, y, 0.8]), size_lwh=np.array([12.0, 6.0, 1.6]), yaw_ego=0.0,
        category=category, attributes=(), velocity_ego=np.zeros(2), instance_token=token,
    )  # fmt: skip


def _named_pixels(image: np.ndarray) -> np.ndarray:
    """(rows, cols) bool: the pixels in the named-object yellow."""
    return np.all(image == NAMED_RGB, axis=2)


def _two_model_entry(tmp_path: Path, **fields) -> ReportEntry:
    rng = np.random.default_rng(1)
    answers = (
        ModelAnswer("baseline", "The car is parked.", rng.random((25, 25)), correct=False,
                    faithfulness=-0.37, checkpoint="/ckpt/baseline-run3"),
        ModelAnswer("distilled", "The car is moving.", rng.random((25, 25)), correct=True,
                    faithfulness=0.25, checkpoint="/ckpt/distilled-run7"),
    )  # fmt: skip
    return ReportEntry(
        question="Is the car moving?",
        scene_name="scene-0061",
        sample_token="ca9a282c9e77460f8360f564131a8af5",
        camera_images=_camera_images(tmp_path),
        answers=answers,
        ground_truth="Yes.",
        **fields,
    )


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
    assert "Ground truth:" in text and "Yes." in text
    assert "No <b>. (wrong)" in text and "Yes. (correct · map explains the answer: yes (+0.25))" in text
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


def test_a_named_object_is_outlined_in_yellow_at_its_footprint_with_its_tag() -> None:
    grid = BevGrid(rows=10, cols=10)  # ±51.2 m, the ego at the centre
    car, other = _box("car", 25.6, -10.24), _box("other", -30.0, 20.0, "human.pedestrian.adult")
    heat = np.random.default_rng(0).random((10, 10))  # a heatmap under it: the yellow must not be its
    plain = render_bev_image(heat, ColorScale(0.0, 1.0), extent=grid, boxes=[car, other])
    marked = render_bev_image(
        heat, ColorScale(0.0, 1.0), extent=grid, boxes=[car, other], named=[NamedBox("c1", car)]
    )
    assert not _named_pixels(plain).any()  # nothing named: no yellow anywhere
    rows, cols = np.nonzero(_named_pixels(marked))
    px_per_m = BEV_IMAGE_PX / 102.4
    # The footprint in pixels: 12 m along ego x (rows) and 6 m along ego y (columns) around the car.
    top, bottom = (51.2 - 25.6 - 6.0) * px_per_m, (51.2 - 25.6 + 6.0) * px_per_m
    left, right = (51.2 + 10.24 - 3.0) * px_per_m, (51.2 + 10.24 + 3.0) * px_per_m
    stroke = 4  # the yellow stroke's half width and anti-aliasing
    outline = (
        (rows >= top - stroke)
        & (rows <= bottom + stroke)
        & (cols >= left - stroke)
        & (cols <= right + stroke)
    )
    # The outline runs along all four edges and leaves the footprint's inside (the map) showing.
    near = {
        "top": np.abs(rows - top) <= stroke, "bottom": np.abs(rows - bottom) <= stroke,
        "left": np.abs(cols - left) <= stroke, "right": np.abs(cols - right) <= stroke,
    }  # fmt: skip
    for edge, on_edge in near.items():
        assert (outline & on_edge).sum() >= 5, edge
    inside = (
        (rows > top + stroke) & (rows < bottom - stroke) & (cols > left + stroke) & (cols < right - stroke)
    )
    assert not inside.any()
    # Everything yellow off the outline is the tag's label, just above the footprint; the other box's
    # footprint (lower left of the ego) has none.
    label = ~outline
    assert label.sum() >= 10
    assert rows[label].max() < top and rows[label].min() > top - 30
    assert abs(cols[label].min() - left) <= stroke
    other_rows = slice(round((51.2 + 30.0 - 6.0) * px_per_m) - 8, round((51.2 + 30.0 + 6.0) * px_per_m) + 8)
    other_cols = slice(round((51.2 - 20.0 - 3.0) * px_per_m) - 8, round((51.2 - 20.0 + 3.0) * px_per_m) + 8)
    assert not _named_pixels(marked)[other_rows, other_cols].any()
    assert np.array_equal(marked[other_rows, other_cols], plain[other_rows, other_cols])


def test_the_tag_label_sits_on_the_footprint_side_away_from_the_ego() -> None:
    grid = BevGrid(rows=10, cols=10)
    px_per_m = BEV_IMAGE_PX / 102.4
    for x_m in (25.6, -8.0):  # ahead: the label above the footprint; just behind: below, clear of the ego
        named = [NamedBox("c1", _box("car", x_m, 0.0))]
        image = render_bev_image(np.zeros((10, 10)), ColorScale(0.0, 1.0), extent=grid, named=named)
        rows, _ = np.nonzero(_named_pixels(image))
        above = rows < (51.2 - x_m - 6.0) * px_per_m - 4  # beyond the outline's top / bottom stroke
        below = rows > (51.2 - x_m + 6.0) * px_per_m + 4
        away, towards = (above, below) if x_m > 0 else (below, above)
        assert away.sum() >= 10 and not towards.any(), x_m


def test_a_larger_bev_image_is_drawn_at_its_own_resolution() -> None:
    grid = BevGrid(rows=10, cols=10)
    car = _box("car", 25.6, -10.24)
    small = render_bev_image(
        np.zeros((10, 10)), ColorScale(0.0, 1.0), extent=grid, named=[NamedBox("c1", car)]
    )
    large = render_bev_image(
        np.zeros((10, 10)),
        ColorScale(0.0, 1.0),
        extent=grid,
        named=[NamedBox("c1", car)],
        px=3 * BEV_IMAGE_PX,
    )
    assert large.shape == (3 * BEV_IMAGE_PX, 3 * BEV_IMAGE_PX, 3)
    # Strokes and label in proportion: about 9 times the yellow of the small image ...
    assert 6.0 < _named_pixels(large).sum() / _named_pixels(small).sum() < 13.0
    # ... but drawn at its own resolution: a 3x upscale would be made of uniform 3x3 blocks, while the
    # lines' and letters' edges cut through many of this one's.
    blocks = large.reshape(BEV_IMAGE_PX, 3, BEV_IMAGE_PX, 3, 3)
    uniform = np.all(blocks == blocks[:, :1, :, :1], axis=(1, 3, 4))
    assert (~uniform).sum() > 500


def test_every_report_map_marks_the_named_object(tmp_path: Path) -> None:
    car = _box("car", 20.0, -5.0)
    plain = _parse(build_report([_two_model_entry(tmp_path, boxes=(car,))]))
    named = _parse(build_report([_two_model_entry(tmp_path, boxes=(car,), named=(NamedBox("c1", car),))]))
    for parsed, expected in ((plain, False), (named, True)):
        maps = [_decode(src) for src in parsed.img_srcs if src.startswith("data:image/png")]
        assert len(maps) == 3  # both models' maps and their difference
        assert [bool(_named_pixels(m[:BEV_IMAGE_PX]).any()) for m in maps] == [expected] * 3


def test_each_entry_and_the_report_record_what_reproduces_them(tmp_path: Path) -> None:
    entry = _two_model_entry(
        tmp_path,
        key_frame=KeyFramePosition(7, 40),
        map_source=MapSource(MapMethod.RELEVANCY, token=" car", layers=range(2, 5)),
    )
    exported = datetime(2026, 3, 4, 7, 8, 9, tzinfo=timezone(timedelta(hours=2)))
    document = build_report([entry], exported_at=exported)
    parsed = _parse(document)
    text = parsed.visible_text

    assert "Scene scene-0061 · key frame 7 of 40" in text
    assert "sample ca9a282c9e77460f8360f564131a8af5" in text
    assert "baseline /ckpt/baseline-run3" in text and "distilled /ckpt/distilled-run7" in text
    assert "Is the car moving?" in text
    assert "Exported 2026-03-04T05:08:09Z (UTC)" in text  # the +02:00 time, in UTC
    commit = code_commit()
    assert commit is not None and re.fullmatch(r"[0-9a-f]{4,40}", commit)  # the tests run in a checkout
    assert f"code commit {commit}" in text
    source = "relevancy · answer token “car” · layers 2–4"
    assert parsed.captions == [
        f"baseline · {source}",
        f"distilled · {source}",
        f"distilled − baseline · {source}",
    ]


def test_verdict_and_faithfulness_do_not_double_the_answers_punctuation(tmp_path: Path) -> None:
    text = _parse(build_report([_two_model_entry(tmp_path)])).visible_text
    assert "baseline: The car is parked. (wrong · map explains the answer: no (-0.37))" in text
    assert "distilled: The car is moving. (correct · map explains the answer: yes (+0.25))" in text
    assert "., " not in text and ".," not in text and ".." not in text


def test_every_map_has_a_colour_bar_with_legible_numbers(tmp_path: Path) -> None:
    parsed = _parse(build_report([_two_model_entry(tmp_path)]))
    maps = [_decode(src) for src in parsed.img_srcs if src.startswith("data:image/png")]
    assert len(maps) == 3  # two models and their difference
    for image, cmap in zip(maps, (TURBO, TURBO, DIVERGING), strict=True):
        assert image.shape[1] == BEV_IMAGE_PX and image.shape[0] > BEV_IMAGE_PX
        bar = image[BEV_IMAGE_PX:]
        colours = {tuple(int(c) for c in px) for px in bar.reshape(-1, 3)}
        # The bar runs the colour map end to end (the maps themselves need not reach both ends).
        assert tuple(int(c) for c in cmap.lut_rgb[0]) in colours
        assert tuple(int(c) for c in cmap.lut_rgb[255]) in colours
        # Dark pixels under the strip: the numbers, at least 12 px tall.
        strip_rows = np.nonzero(np.all(bar == cmap.lut_rgb[0], axis=2).any(axis=1))[0]
        below = bar[strip_rows.max() + 2 :]
        text_rows = np.nonzero((below.max(axis=2) < 128).any(axis=1))[0]
        assert text_rows.size and text_rows.max() - text_rows.min() + 1 >= 12


def test_the_difference_bar_is_symmetric_about_zero() -> None:
    bar = colour_bar(ColorScale(-0.5, 0.5), DIVERGING)
    strip = bar[np.all(bar == DIVERGING.lut_rgb[0], axis=2).any(axis=1)][0]  # one row of the strip
    inside = np.nonzero(np.any(strip != 255, axis=1))[0]
    centre = strip[(inside.min() + inside.max()) // 2].astype(int)
    neutral = DIVERGING.lut_rgb[127:129].astype(int)  # the middle entries: zero difference
    assert np.abs(neutral - centre).max(axis=1).min() <= 3


def test_commit_is_unknown_outside_a_checkout_or_without_git(tmp_path: Path, monkeypatch) -> None:
    assert code_commit(tmp_path) is None  # not a git checkout
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))  # no git at all
    assert code_commit(tmp_path / "elsewhere") is None


# ---------------------------------------------------------------------------------------------
# Through the viewer's session


@pytest.fixture(scope="module")
def backend(tmp_path_factory):
    split = write_tiny_split(tmp_path_factory.mktemp("report_split"), scenes=1, samples_per_scene=3)
    b = make_backend(split)
    yield b
    b.close()


def test_exporting_before_any_question_says_so(backend) -> None:
    session = backend.new_session()
    session.open_scene(backend.scene_names()[0])
    with pytest.raises(SessionError, match=r"^Nothing to export yet: ask a question first\.$"):
        session.export_report()


def test_session_report_names_key_frame_checkpoints_and_map(backend) -> None:
    session = backend.new_session()
    session.open_scene(backend.scene_names()[0])
    session.select_sample(1)
    session.set_model_choice("both")
    assert session.ask(YES_NO_Q, with_faithfulness=False).ok
    before = datetime.now(UTC).replace(microsecond=0)
    parsed = _parse(session.export_report())
    text = parsed.visible_text
    assert f"Scene {backend.scene_names()[0]} · key frame 2 of 3" in text
    assert session.conversation.turns[0].where.endswith("key frame 2")  # the chat's numbering
    for name, vm in backend.models.models.items():
        assert f"{name} {vm.source}" in text
    stamp = re.search(r"Exported (\S+Z) \(UTC\)", text)
    assert stamp is not None and datetime.fromisoformat(stamp.group(1)) >= before
    last = backend.num_layers - 1
    assert parsed.captions[0] == f"baseline · mean · whole answer · layers 0–{last}"
    assert len(parsed.captions) == 3


def test_the_session_report_marks_the_object_its_question_names(backend) -> None:
    session = backend.new_session()
    session.open_scene(backend.scene_names()[0])
    sample = session.view().sample
    car = min(sample.boxes, key=lambda b: b.distance)  # the nearest car, which a camera sees
    assert session.ask(object_question(0, box_tag(sample, car)), with_faithfulness=False).ok
    view = session.heatmap(with_faithfulness=False)
    assert view is not None and [(n.label, n.box.token) for n in view.named] == [("c1", car.token)]
    parsed = _parse(session.export_report())
    (bev,) = [_decode(src) for src in parsed.img_srcs if src.startswith("data:image/png")]
    assert _named_pixels(bev[:BEV_IMAGE_PX]).sum() > 20


def test_an_open_ended_answer_carries_its_match_score() -> None:
    entry = ReportEntry(
        question="What are objects to the front left of the ego car?",
        scene_name="scene-0001",
        sample_token="s1",
        camera_images={},
        answers=(ModelAnswer("distilled", "There is a car.", rouge_l=0.54, faithfulness=0.02),),
        ground_truth="There is a car and a truck.",
    )
    text = _parse(build_report([entry])).visible_text
    assert (
        "There is a car. (matches the ground truth: ROUGE-L 0.54 · map explains the answer: unclear (+0.02))"
        in text
    )


def test_bev_maps_carry_distance_rings_around_the_ego() -> None:
    from app.heatmap import ColorScale
    from app.report import BEV_IMAGE_PX, RING_RGB, RING_STEP_M, render_bev_image
    from model.data.geometry import BevGrid

    grid = BevGrid(rows=10, cols=10)  # ±51.2 m, the ego at the centre
    image = render_bev_image(np.zeros((10, 10)), ColorScale(0.0, 1.0), extent=grid)
    px_per_m = BEV_IMAGE_PX / 102.4
    centre = BEV_IMAGE_PX / 2
    rows, cols = np.nonzero(np.all(np.abs(image.astype(int) - RING_RGB) <= 40, axis=2))
    radius_m = np.hypot(rows + 0.5 - centre, cols + 0.5 - centre) / px_per_m  # (N,) of ring-coloured pixels
    radius_m = radius_m[radius_m > 4.0]  # the ego's white triangle is not a ring
    # Ring pixels lie on the rings (labels aside, which sit just inside a ring's top), one ring per step.
    on_ring = np.abs(radius_m - np.round(radius_m / RING_STEP_M) * RING_STEP_M) < 1.0
    assert on_ring.mean() > 0.9
    rings = {int(np.round(r / RING_STEP_M)) for r in radius_m[on_ring]}
    assert rings == {1, 2, 3, 4, 5}
    assert not np.any(np.abs(radius_m - 15.0) < 0.5)  # nothing between two rings

"""The viewer's probes through the Session API, headless: the counterfactual (remove / move an object,
re-render, re-encode, re-ask, restore) on a tiny generated world, point-and-ask with DriveLM c-tags,
the frustum-click pixel, and the bad-input sentences (nothing changes after them)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from test_session import TinySplit, make_backend, write_tiny_split

from app.config import resolve_dataset
from app.probes import (
    NOT_GENERATED,
    MoveAlongLane,
    MoveTo,
    RemoveObject,
    box_tag,
    frustum_click_pixel,
    frustum_plane_depth,
)
from app.session import Backend, Session, SessionError, TurnStatus
from model.data.drivelm import parse_tags
from model.data.geometry import project_points
from model.data.world.generate import default_config, generate_split, read_split_config

QUESTION = "What are objects to the front of the ego car?"


def write_generated_split(root: Path) -> TinySplit:
    """A tiny generated world (one scene, two key frames, 320x180 cameras) in a few seconds."""
    generate_split(root, default_config("demo", scenes=1, seconds=1.0, scale=0.2, workers=1), progress=False)
    return TinySplit(resolve_dataset(root, None, None), [], [])


@pytest.fixture(scope="module")
def world_backend(tmp_path_factory) -> Iterator[Backend]:
    b = make_backend(write_generated_split(tmp_path_factory.mktemp("probe_world")))
    yield b
    b.close()


@pytest.fixture
def session(world_backend) -> Session:
    s = world_backend.new_session()
    s.open_scene(world_backend.scene_names()[0])
    s.set_model_choice("both")
    return s


def _front_box(session: Session):
    """The nearest box some camera sees (a c-tag exists for it)."""
    sample = session.view().sample
    for box in sorted(sample.boxes, key=lambda b: b.distance):
        try:
            box_tag(sample, box)
        except ValueError:
            continue
        return box
    raise AssertionError("no visible box in the tiny world")


def test_the_generator_writes_the_config_the_world_is_rebuilt_from(world_backend):
    config = read_split_config(world_backend.dataset.dataroot, "demo")
    assert config is not None and (config.seed, config.seconds, config.scale) == (0, 1.0, 0.2)
    assert world_backend.world is not None and not isinstance(world_backend.world, str)


def test_remove_re_renders_re_encodes_and_re_asks_then_restore(session, world_backend):
    session.ask(QUESTION, with_faithfulness=False)
    box = _front_box(session)
    before_images = session.view().images
    view = session.counterfactual(RemoveObject(box.token))
    assert view.description.startswith("removed")
    assert box.token not in {b.token for b in view.sample.boxes}
    assert len(view.sample.boxes) == len(session.view().sample.boxes) - 1
    # The cameras were re-rendered: the one that sees the object changed, the JPEGs are on disk.
    camera = box_tag(session.view().sample, box).camera
    assert not np.array_equal(view.images[camera], before_images[camera])
    assert all(c.image_path.is_file() for c in view.sample.cameras.values())
    # Same history rule: the edited frame keeps the real previous key frame.
    assert view.sample.prev_token == session.view().sample.prev_token
    assert [a.model_name for a in view.answers] == ["baseline", "distilled"]
    for a in view.answers:
        assert a.before_map.shape == a.after_map.shape == a.difference.shape
        np.testing.assert_allclose(a.difference, a.after_map - a.before_map, atol=1e-6)
        assert not np.array_equal(a.before_map, a.after_map)  # a new BEV: the attention moved
    assert view.diff_scale.vmin == -view.diff_scale.vmax  # one symmetric scale for every difference
    assert session.counterfactual_view is view
    session.restore()
    assert session.counterfactual_view is None
    assert box.token in {b.token for b in session.view().sample.boxes}


def test_move_to_a_point_and_along_the_lane(session):
    session.ask(QUESTION, with_faithfulness=False)
    sample = session.view().sample
    box = _front_box(session)
    # A point 3 m to the side of the ego car's right, clear of everything (checked by the probe).
    free = None
    for x, y in [(6.0, -8.0), (-10.0, 8.0), (15.0, 12.0), (-15.0, -12.0), (25.0, 0.0)]:
        try:
            free = session.counterfactual(MoveTo(box.token, (x, y)))
            break
        except SessionError:
            continue
    assert free is not None, "no free ground point found"
    moved = next(b for b in free.sample.boxes if b.token == box.token)
    assert math.hypot(*(moved.center_ego[:2] - np.array(free.edit.xy_ego))) < 1e-6
    # Along the lane: vehicles on a lane move; the sentence says why otherwise.
    for b in sorted(sample.boxes, key=lambda b: b.distance):
        if b.detection_class != "car":
            continue
        try:
            along = session.counterfactual(MoveAlongLane(b.token, 3.0))
        except SessionError as e:
            assert "lane" in str(e) or "inside" in str(e)
            continue
        shifted = next(x for x in along.sample.boxes if x.token == b.token)
        assert 2.0 < float(np.linalg.norm(shifted.center_ego[:2] - b.center_ego[:2])) < 3.5
        break


def test_bad_edits_get_one_sentence_and_change_nothing(session):
    session.ask(QUESTION, with_faithfulness=False)
    sample = session.view().sample
    box = _front_box(session)
    other = next(b for b in sample.boxes if b.token != box.token)
    turns = len(session.conversation.turns)
    with pytest.raises(SessionError, match="inside another object"):
        session.counterfactual(MoveTo(box.token, (float(other.center_ego[0]), float(other.center_ego[1]))))
    with pytest.raises(SessionError, match="inside another object or the ego car"):
        session.counterfactual(MoveTo(box.token, (1.3, 0.0)))
    with pytest.raises(SessionError, match="off the map"):
        session.counterfactual(MoveTo(box.token, (5000.0, 0.0)))
    with pytest.raises(SessionError, match="not in this key frame"):
        session.counterfactual(RemoveObject("no-such-box"))
    assert session.counterfactual_view is None and len(session.conversation.turns) == turns
    assert len(session.view().sample.boxes) == len(sample.boxes)


def test_probe_needs_a_question_first(world_backend):
    s = world_backend.new_session()
    s.open_scene(world_backend.scene_names()[0])
    with pytest.raises(SessionError, match="ask a question about this key frame first"):
        s.counterfactual(RemoveObject(s.view().sample.boxes[0].token))


def test_ask_about_writes_drivelm_ctags_and_links_them_to_the_box(session):
    box = _front_box(session)
    session.select_box(box.token)
    result = session.ask_about(template=0)
    assert result.ok, result.message
    (tag,) = parse_tags(result.question)
    assert result.question == f"What is the moving status of object {tag}?"
    sample = session.view().sample
    camera = sample.cameras[tag.camera]
    # At the dataset's image size, inside the image; the box's centre projects near it.
    assert 0 <= tag.x <= camera.width and 0 <= tag.y <= camera.height
    center = project_points(
        box.center_ego[None], camera.K, camera.T_ego_from_cam, camera.width, camera.height
    )
    assert center.in_front[0]
    links = session.ctags()
    assert [(link.source, link.box_token) for link in links if link.source == "question"] == [
        ("question", box.token)
    ]
    # Drawn on its camera: the selected box's tag marker in yellow.
    drawn = session.camera_images(show_boxes=False, show_heatmap=False)[tag.camera]
    assert (np.all(drawn == (255, 230, 0), axis=-1)).any()


def test_bad_ctags_in_a_question_are_refused_with_one_sentence(session):
    turns = len(session.conversation.turns)
    cases = {
        "What is <c1,CAM_TOP,10.0,10.0>?": "does not exist",
        "What is <c1,CAM_FRONT,5000.0,10.0>?": "off the CAM_FRONT image",
        "What is <c1,CAM_FRONT,1e3,x>?": "malformed numbers",
        "What is <c1,CAM_FRONT,10.0>?": "malformed",
    }
    for question, sentence in cases.items():
        result = session.ask(question)
        assert result.status is TurnStatus.INVALID and sentence in result.message, result.message
    assert len(session.conversation.turns) == turns


def test_a_click_on_a_frustum_image_is_a_pixel(session):
    sample = session.view().sample
    camera = sample.cameras["CAM_FRONT"]
    fov = 2 * math.atan2(camera.height / 2, camera.K[1, 1])
    depth = frustum_plane_depth(fov, camera.width / camera.height, 1.2)
    # A ray from behind the camera through the plane point of pixel (w/4, h/3) comes back as that pixel.
    u, v = camera.width / 4, camera.height / 3
    half_h = depth * math.tan(fov / 2)
    half_w = half_h * camera.width / camera.height
    point_cam = np.array(
        [(u / camera.width - 0.5) * 2 * half_w, (v / camera.height - 0.5) * 2 * half_h, depth]
    )
    R, t = camera.T_ego_from_cam[:3, :3], camera.T_ego_from_cam[:3, 3]
    point_ego = R @ point_cam + t
    origin_ego = point_ego - R @ np.array([1.0, -0.5, 8.0])  # behind the image plane, off its axis
    got = frustum_click_pixel(camera, fov, 1.2, origin_ego, point_ego - origin_ego)
    assert got is not None and abs(got[0] - u) < 1e-6 and abs(got[1] - v) < 1e-6
    assert frustum_click_pixel(camera, fov, 1.2, origin_ego, origin_ego - point_ego) is None  # away


def test_recorded_dataroot_has_no_probe(tmp_path):
    backend = make_backend(write_tiny_split(tmp_path / "tiny", scenes=1, samples_per_scene=2))
    try:
        s = backend.new_session()
        s.open_scene(backend.scene_names()[0])
        assert s.probe_unavailable() == NOT_GENERATED
        s.ask("How many cars are there?", with_faithfulness=False)
        with pytest.raises(SessionError, match="nothing to re-render"):
            s.counterfactual(RemoveObject(s.view().sample.boxes[0].token))
    finally:
        backend.close()

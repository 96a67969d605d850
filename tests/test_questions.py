"""The deterministic question generator on synthetic scenes built here from ``make_rig`` cameras."""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from model.data.drivelm import DriveLMFile, dumps_drivelm, load_drivelm, parse_tag, parse_tags, save_drivelm
from model.data.ego3d import NUSCENES_VIEW_ORDER, item_to_json, parse_option
from model.data.geometry import (
    VIEW_NAMES,
    ViewSectors,
    box_corners,
    make_transform,
    project_points,
    rot_z,
)
from model.data.rig import make_rig
from model.data.sample import Box3D, CameraView, DataError, Sample
from model.data.world.questions import (
    QUESTION_STATUSES,
    existence_phrase,
    make_drivelm_scene,
    make_ego3d_items,
)

REPO = Path(__file__).resolve().parents[1]
RIG = make_rig(0.25)  # 400 x 225 pixels keeps projection cheap; the questions do not depend on it
SIZES = {
    "vehicle.car": (4.5, 1.9, 1.6),
    "vehicle.truck": (8.0, 2.5, 3.2),
    "vehicle.bus.rigid": (11.0, 2.9, 3.4),
    "vehicle.construction": (6.0, 2.8, 3.0),
    "vehicle.bicycle": (1.8, 0.6, 1.3),
    "vehicle.motorcycle": (2.1, 0.8, 1.4),
    "human.pedestrian.adult": (0.6, 0.7, 1.75),
    "movable_object.barrier": (0.5, 2.0, 1.0),
    "movable_object.trafficcone": (0.4, 0.4, 0.7),
}
ATTRIBUTE_TO_STATUS = {
    "vehicle.moving": "moving",
    "vehicle.parked": "parked",
    "vehicle.stopped": "stopped",
    "pedestrian.moving": "moving",
    "pedestrian.standing": "standing",
    "cycle.with_rider": "with_rider",
    "cycle.without_rider": "without_rider",
}


@dataclass(frozen=True)
class Agent:
    """An object (or the ego) moving on an arc at constant speed and yaw rate in the global frame."""

    token: str
    category: str
    attribute: str
    start_xy: tuple[float, float]
    yaw: float = 0.0
    speed: float = 0.0
    yaw_rate: float = 0.0
    description: str = ""

    def state(self, t: float) -> tuple[np.ndarray, float, np.ndarray]:
        """Global (xy, yaw, velocity) at time t."""
        yaw_t = self.yaw + self.yaw_rate * t
        if abs(self.yaw_rate) < 1e-9:
            offset = self.speed * t * np.array([math.cos(self.yaw), math.sin(self.yaw)])
        else:
            r = self.speed / self.yaw_rate
            offset = r * np.array(
                [math.sin(yaw_t) - math.sin(self.yaw), math.cos(self.yaw) - math.cos(yaw_t)]
            )
        velocity = self.speed * np.array([math.cos(yaw_t), math.sin(yaw_t)])
        return np.array(self.start_xy, dtype=float) + offset, yaw_t, velocity


def build_scene(agents: list[Agent], ego: Agent, frames: int = 20, scene: str = "scene-a") -> list[Sample]:
    samples = []
    for i in range(frames):
        t = 0.5 * i
        ego_xy, ego_yaw, _ = ego.state(t)
        R_ego_from_global = rot_z(-ego_yaw)[:2, :2]
        boxes = []
        for agent in agents:
            xy, yaw, velocity = agent.state(t)
            size = SIZES[agent.category]
            center = np.array([*(R_ego_from_global @ (xy - ego_xy)), size[2] / 2])
            boxes.append(
                Box3D(
                    token=f"{agent.token}-{i}",
                    center_ego=center,
                    size_lwh=np.array(size),
                    yaw_ego=yaw - ego_yaw,
                    category=agent.category,
                    attributes=(agent.attribute,) if agent.attribute else (),
                    velocity_ego=R_ego_from_global @ velocity,
                    instance_token=agent.token,
                )
            )
        cameras = {
            name: CameraView(
                name, Path(f"/data/samples/{name}/{scene}-{i}.jpg"), c.K, c.T_ego_from_cam, c.width, c.height
            )
            for name, c in RIG.items()
        }
        samples.append(
            Sample(
                token=f"{scene}-sample-{i}",
                timestamp=1_500_000_000_000_000 + 500_000 * i,
                scene_token=scene,
                scene_name=scene,
                cameras=cameras,
                T_global_from_ego=make_transform(rot_z(ego_yaw), (ego_xy[0], ego_xy[1], 0.0)),
                boxes=tuple(boxes),
            )
        )
    return samples


EGO_STRAIGHT = Agent("ego", "vehicle.car", "", (0.0, 0.0), speed=6.0)
STREET = [
    Agent("lead", "vehicle.car", "vehicle.moving", (25.0, 0.0), speed=6.0, description="white sedan"),
    Agent("parked", "vehicle.car", "vehicle.parked", (18.0, 5.5), description="red hatchback"),
    Agent("unknown", "vehicle.car", "", (8.0, 8.0)),  # no attribute, not moving: status unknown
    Agent(
        "ped-stand",
        "human.pedestrian.adult",
        "pedestrian.standing",
        (15.0, -7.0),
        1.5,
        description="man in grey",
    ),
    Agent(
        "ped-walk",
        "human.pedestrian.adult",
        "pedestrian.moving",
        (30.0, 7.0),
        0.0,
        1.2,
        description="woman in red",
    ),
    Agent("bike", "vehicle.bicycle", "cycle.without_rider", (40.0, 7.5), description="blue bicycle"),
    Agent(
        "moto",
        "vehicle.motorcycle",
        "cycle.with_rider",
        (-10.0, -3.5),
        0.0,
        7.0,
        description="black motorcycle",
    ),
    Agent("truck", "vehicle.truck", "vehicle.stopped", (45.0, -3.5), description="yellow truck"),
    Agent("barrier-a", "movable_object.barrier", "", (50.0, 6.5), math.pi / 2, description="striped barrier"),
    Agent("cone", "movable_object.trafficcone", "", (35.0, 5.0), description="orange cone"),
    Agent("bus", "vehicle.bus.rigid", "vehicle.moving", (80.0, 3.5), math.pi, 8.0, description="green bus"),
    Agent("follower", "vehicle.car", "vehicle.moving", (-12.0, 0.0), 0.0, 6.0, description="grey van"),
    # Beyond the BEV range in every frame; it must never count.
    Agent("far", "vehicle.construction", "vehicle.parked", (130.0, 0.0), description="crane"),
]
DESCRIPTIONS = {a.token: a.description for a in STREET if a.description}


@pytest.fixture(scope="module")
def street() -> list[Sample]:
    return build_scene(STREET, EGO_STRAIGHT)


@pytest.fixture(scope="module")
def street_qa(street):
    return make_drivelm_scene(street, "A straight two-lane street.", DESCRIPTIONS, seed=7)


def _sectors(sample: Sample) -> ViewSectors:
    return ViewSectors.from_calibration(
        {c.name: (c.K, c.T_ego_from_cam, c.width) for c in sample.camera_list()}
    )


_PHRASES = {existence_phrase(c, s): (c, s) for c, statuses in QUESTION_STATUSES.items() for s in statuses}
_EXISTENCE_RE = re.compile(r"Are there (.+) to the (.+) of the ego car\?")


def _existence(frame) -> list[tuple[str, str, str, str]]:
    """(class, status, view, answer) of every existence question of a key frame."""
    out = []
    for qa in frame.items("perception"):
        match = _EXISTENCE_RE.fullmatch(qa.question)
        if match:
            cls, status = _PHRASES[match.group(1)]
            out.append((cls, status, match.group(2), qa.answer))
    return out


def _ground_truth_exists(sample: Sample, cls: str, status: str, view: str) -> bool:
    sectors = _sectors(sample)
    for box in sample.boxes:
        x, y = float(box.center_ego[0]), float(box.center_ego[1])
        if (
            box.detection_class != cls
            or abs(x) > 51.2
            or abs(y) > 51.2
            or sectors.view_of_point(x, y) != view
        ):
            continue
        if status == "" or any(ATTRIBUTE_TO_STATUS.get(a) == status for a in box.attributes):
            return True
    return False


# ---------------------------------------------------------------------------------------------
# Perception


def test_existence_answers_match_ground_truth(street, street_qa):
    checked = 0
    for sample in street:
        for cls, status, view, answer in _existence(street_qa.key_frames[sample.token]):
            assert answer == ("Yes." if _ground_truth_exists(sample, cls, status, view) else "No."), (
                cls,
                status,
                view,
            )
            checked += 1
    assert checked >= 100


def test_existence_is_balanced_in_every_frame(street_qa):
    for frame in street_qa.key_frames.values():
        answers = [answer for *_, answer in _existence(frame)]
        assert answers.count("Yes.") == answers.count("No.") >= 2


def test_unknown_status_is_never_asked_as_a_negative(street, street_qa):
    asked = 0
    for sample in street:
        box = next(b for b in sample.boxes if b.instance_token == "unknown")
        view = _sectors(sample).view_of_point(float(box.center_ego[0]), float(box.center_ego[1]))
        for cls, _status, q_view, answer in _existence(street_qa.key_frames[sample.token]):
            asked += 1
            assert not (cls == "car" and q_view == view and answer == "No.")
    assert asked


def test_objects_beyond_the_bev_range_are_ignored(street_qa):
    for frame in street_qa.key_frames.values():
        for qa in frame.items("perception"):
            assert "construction vehicle" not in qa.answer
            if "construction vehicles" in qa.question:
                assert qa.answer == "No."
        assert all("Crane" not in info.visual_description for info in frame.key_object_infos.values())


def test_objects_per_view_and_status_answers(street, street_qa):
    frame = street_qa.key_frames[street[0].token]
    answers = {qa.question: qa.answer for qa in frame.items("perception")}
    # Frame 0: the stopped truck (45, -3.5) is in front; the motorcycle (-10, -3.5) and van (-12, 0) behind.
    assert "one truck" in answers["What are objects to the front of the ego car?"]
    back = answers["What are objects to the back of the ego car?"]
    assert "one motorcycle" in back and "one car" in back
    assert (
        answers["What is the status of the truck that is to the front of the ego car?"]
        == "One truck is stopped."
    )
    assert (
        answers["What is the status of the motorcycle that is to the back of the ego car?"]
        == "One motorcycle has a rider."
    )


# ---------------------------------------------------------------------------------------------
# Key objects and c-tags


def _box_of(sample: Sample, visual_description: str) -> Box3D:
    description = visual_description.rstrip(".").lower()
    tokens = [a.token for a in STREET if a.description == description] or ["unknown"]
    return next(b for b in sample.boxes if b.instance_token == tokens[0])


def _fraction_inside(box: Box3D, camera: CameraView) -> float | None:
    proj = project_points(
        box_corners(box.center_ego, box.size_lwh, box.yaw_ego),
        camera.K,
        camera.T_ego_from_cam,
        camera.width,
        camera.height,
    )
    if not proj.in_front.all():
        return None
    (x1, y1), (x2, y2) = proj.uv.min(axis=0), proj.uv.max(axis=0)
    cx1, cx2 = np.clip([x1, x2], 0, camera.width)
    cy1, cy2 = np.clip([y1, y2], 0, camera.height)
    return float((cx2 - cx1) * (cy2 - cy1) / ((x2 - x1) * (y2 - y1)))


def test_ctag_centres_and_boxes_match_projection(street, street_qa):
    checked = 0
    for sample in street:
        frame = street_qa.key_frames[sample.token]
        assert 1 <= len(frame.key_object_infos) <= 3
        for text, info in frame.key_object_infos.items():
            tag = parse_tag(text)
            box = _box_of(sample, info.visual_description)
            camera = sample.cameras[tag.camera]
            corners = box_corners(box.center_ego, box.size_lwh, box.yaw_ego)
            proj = project_points(corners, camera.K, camera.T_ego_from_cam, camera.width, camera.height)
            if not proj.in_front.all():
                continue
            u = np.clip(proj.uv[:, 0], 0, camera.width)
            v = np.clip(proj.uv[:, 1], 0, camera.height)
            assert tag.x == pytest.approx((u.min() + u.max()) / 2, abs=0.051)
            assert tag.y == pytest.approx((v.min() + v.max()) / 2, abs=0.051)
            assert info.bbox_2d == pytest.approx((u.min(), v.min(), u.max(), v.max()), abs=0.051)
            # Picked where the box is most visible: no other camera sees a larger share of it.
            chosen = _fraction_inside(box, camera)
            others = [_fraction_inside(box, c) for c in sample.camera_list() if c.name != tag.camera]
            assert all(f is None or f <= chosen + 1e-9 for f in others)
            checked += 1
    assert checked >= 20


def test_every_tag_in_the_text_is_a_key_object_with_its_location(street, street_qa):
    location = re.compile(
        r"(<c\d+,[^>]+>) \("
        r"(?:(\d+) meters? (in front|behind))?(?: and )?(?:(\d+) meters? to the (left|right))?\)"
    )
    seen = 0
    for sample in street:
        frame = street_qa.key_frames[sample.token]
        for _, qa in frame.all_qa():
            for text in (qa.question, qa.answer):
                tags = parse_tags(text)
                matches = location.findall(text)
                assert len(matches) == len(tags)  # every tag is followed by its position
                for tag_text, fx, front, fy, left in matches:
                    info = frame.key_object_infos[tag_text]
                    x, y = _box_of(sample, info.visual_description).center_ego[:2]
                    assert int(fx or 0) == round(abs(x)) and int(fy or 0) == round(abs(y))
                    assert (front == "in front") == (x > 0) or not fx
                    assert (left == "left") == (y > 0) or not fy
                    seen += 1
    assert seen >= 100


def test_output_round_trips_through_the_file_format(tmp_path, street_qa):
    data = DriveLMFile({"scene-a": street_qa})
    path = tmp_path / "qa.json"
    save_drivelm(data, path)
    assert load_drivelm(path) == data
    assert dumps_drivelm(load_drivelm(path)) == path.read_text(encoding="utf-8")
    frame = next(iter(street_qa.key_frames.values()))
    assert list(frame.qa) == ["perception", "prediction", "planning", "behavior"]
    assert frame.image_paths["CAM_FRONT"] == "samples/CAM_FRONT/scene-a-0.jpg"


# ---------------------------------------------------------------------------------------------
# Determinism


def digest(seed: int) -> str:
    """sha256 of both outputs for the street scene (also called from a subprocess)."""
    samples = build_scene(STREET, EGO_STRAIGHT)
    scene = make_drivelm_scene(samples, "A straight two-lane street.", DESCRIPTIONS, seed=seed)
    items = make_ego3d_items(samples, DESCRIPTIONS, seed=seed)
    text = dumps_drivelm(DriveLMFile({"s": scene})) + json.dumps([item_to_json(i) for i in items])
    return hashlib.sha256(text.encode()).hexdigest()


def test_same_inputs_and_seed_give_identical_output_across_processes():
    here = digest(7)
    assert digest(7) == here
    code = "import sys; sys.path.insert(0, 'tests'); import test_questions as t; print(t.digest(7))"
    env = dict(os.environ, PYTHONHASHSEED="12345")
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == here
    assert digest(8) != here


# ---------------------------------------------------------------------------------------------
# Prediction, planning, behavior


def _answer(frame, category: str, prefix: str, tag_of: str | None = None) -> str:
    for qa in frame.items(category):
        if qa.question.startswith(prefix) and (tag_of is None or tag_of in qa.question):
            return qa.answer
    raise AssertionError(f"no question starting {prefix!r} about {tag_of}")


def _tag_of(frame, description: str) -> str:
    return next(t for t, info in frame.key_object_infos.items() if info.visual_description == description)


def test_obstacle_in_the_ego_lane_drives_planning():
    agents = [
        Agent("obstacle", "vehicle.car", "vehicle.stopped", (16.0, 0.0), description="silver sedan"),
        Agent("beside", "vehicle.car", "vehicle.moving", (0.0, 3.5), speed=8.0, description="blue suv"),
        Agent("curb", "vehicle.car", "vehicle.parked", (30.0, -5.0), description="black coupe"),
    ]
    samples = build_scene(agents, Agent("ego", "vehicle.car", "", (0.0, 0.0), speed=8.0), frames=2)
    frame = make_drivelm_scene(samples, "", {a.token: a.description for a in agents}, seed=0).key_frames[
        samples[0].token
    ]
    obstacle, beside = _tag_of(frame, "Silver sedan."), _tag_of(frame, "Blue suv.")
    assert _answer(frame, "planning", "What is the probability of colliding", obstacle) == "High."
    assert "Keep going at the same speed" in _answer(frame, "planning", "What actions taken by", obstacle)
    assert _answer(frame, "prediction", "Would", obstacle) == "Yes."
    assert _answer(frame, "planning", "What actions could", obstacle).startswith(
        "The action is to brake suddenly. The reason is to avoid a collision with the silver sedan"
    )
    assert _answer(frame, "planning", "What is the probability of colliding", beside) == "Low."
    assert _answer(frame, "prediction", "Would", beside) == "No."
    safe = _answer(frame, "planning", "In this scenario, what are safe actions")
    assert "keep going at the same speed" not in safe.lower() and "brake suddenly" in safe.lower()
    assert (
        "change to the left lane"
        in _answer(frame, "planning", "In this scenario, what are dangerous").lower()
    )
    # The obstacle is noticed first.
    notice = _answer(frame, "prediction", "What object should the ego vehicle notice first")
    assert notice.startswith(f"Firstly notice that {obstacle}")

    hazard = make_drivelm_scene(
        samples, "", {a.token: a.description for a in agents}, seed=0, hazards={"curb"}
    )
    frame = hazard.key_frames[samples[0].token]
    assert _answer(frame, "prediction", "Would", _tag_of(frame, "Black coupe.")) == "Yes."


def test_future_and_moving_states_follow_the_tracks():
    agents = [
        Agent(
            "turner",
            "vehicle.car",
            "vehicle.moving",
            (15.0, 3.5),
            speed=6.0,
            yaw_rate=0.35,
            description="red car",
        ),
        Agent("still", "vehicle.car", "vehicle.parked", (12.0, -5.0), description="white van"),
        Agent("straight", "vehicle.car", "vehicle.moving", (-14.0, 0.0), speed=5.0, description="grey car"),
    ]
    ego = Agent("ego", "vehicle.car", "", (0.0, 0.0))
    samples = build_scene(agents, ego, frames=8)
    frame = make_drivelm_scene(samples, "", {a.token: a.description for a in agents}, seed=0).key_frames[
        samples[0].token
    ]
    turner, still, straight = (_tag_of(frame, d) for d in ("Red car.", "White van.", "Grey car."))
    assert _answer(frame, "prediction", "What is the future state", turner) == "Turn left."
    assert _answer(frame, "perception", "What is the moving status", turner) == "Turn left."
    assert _answer(frame, "prediction", "What is the future state", still) == "Stationary."
    assert _answer(frame, "perception", "What is the moving status", still) == "Stopped."
    assert _answer(frame, "perception", "What is the observed status", still) == "Stationary."
    assert _answer(frame, "prediction", "What is the future state", straight) == "Keep going straight."
    assert _answer(frame, "perception", "What is the moving status", straight) == "Going ahead."
    assert frame.key_object_infos[still].status == "Stationary"
    # The ego is parked.
    assert (
        frame.items("behavior")[0].answer
        == "The ego vehicle is going straight. The ego vehicle is not moving."
    )
    assert _answer(frame, "planning", "What is the target action") == "Remain stationary."


@pytest.mark.parametrize(
    ("ego", "expected"),
    [
        (
            Agent("ego", "vehicle.car", "", (0.0, 0.0), speed=10.0),
            "going straight. The ego vehicle is driving fast.",
        ),
        (
            Agent("ego", "vehicle.car", "", (0.0, 0.0), speed=5.0, yaw_rate=0.3),
            "steering to the left. The ego vehicle is driving with normal speed.",
        ),
        (
            Agent("ego", "vehicle.car", "", (0.0, 0.0), speed=2.0, yaw_rate=-0.6),
            "steering to the right. The ego vehicle is driving slowly.",
        ),
    ],
)
def test_behavior_follows_the_ego_trajectory(ego, expected):
    samples = build_scene([Agent("car", "vehicle.car", "vehicle.parked", (20.0, 6.0))], ego, frames=8)
    scene = make_drivelm_scene(samples, "", {}, seed=0)
    assert scene.key_frames[samples[0].token].items("behavior")[0].answer == f"The ego vehicle is {expected}"


def test_key_frame_stride_and_image_root(street):
    scene = make_drivelm_scene(
        street, "x", DESCRIPTIONS, seed=1, image_root="../nuscenes/samples", key_frame_stride=5
    )
    assert list(scene.key_frames) == [s.token for s in street[::5]]
    first = scene.key_frames[street[0].token]
    assert first.image_paths["CAM_BACK"] == "../nuscenes/samples/CAM_BACK/scene-a-0.jpg"


# ---------------------------------------------------------------------------------------------
# Ego3D


_VIEWS = "|".join(VIEW_NAMES.values())
_NAME_RE = re.compile(rf"\bthe ({'|'.join([*DESCRIPTIONS.values(), 'car'])}) in the ({_VIEWS}) view")


def _named(sample: Sample, text: str) -> list[tuple[Box3D, str]]:
    """(box, camera) of the objects named in the text (by their unique descriptions), first mention order."""
    out = []
    for description, view in dict.fromkeys(_NAME_RE.findall(text)):
        token = next((a.token for a in STREET if a.description == description), "unknown")
        box = next(b for b in sample.boxes if b.instance_token == token)
        out.append((box, f"CAM_{view.upper().replace(' ', '_')}"))
    return out


def test_ego3d_items_are_consistent_with_geometry(street):
    items = make_ego3d_items(street, DESCRIPTIONS, seed=3)
    samples = {s.token: s for s in street}
    categories = set()
    for item in items:
        item.validate()
        categories.add(item.category)
        sample = samples[item.sample_token]
        assert list(item.images) == list(NUSCENES_VIEW_ORDER) and item.source == "nuscenes"
        named = _named(sample, item.question)
        for box, camera in named:  # the view named is one that sees the object
            cam = sample.cameras[camera]
            proj = project_points(
                box_corners(box.center_ego, box.size_lwh, box.yaw_ego),
                cam.K,
                cam.T_ego_from_cam,
                cam.width,
                cam.height,
            )
            assert proj.in_image.any()
        a_xy = named[0][0].center_ego[:2]
        if item.category == "Localization":
            assert item.options == ("A.Front", "B.Back", "C.Right", "D.Left")
            dx, dy = (named[1][0].center_ego[:2] - a_xy) if len(named) == 2 else -a_xy
            expected = (
                ("Front" if dx > 0 else "Back") if abs(dx) > abs(dy) else ("Left" if dy > 0 else "Right")
            )
            assert item.answer_text() == expected
            assert max(abs(dx), abs(dy)) >= 1.5 * min(abs(dx), abs(dy))
        else:
            b_xy = named[1][0].center_ego[:2] if len(named) == 2 else None
            if b_xy is not None:
                assert named[0][1] != named[1][1]  # cross-view: the two objects are in different views
            if item.category == "Object_Centric_Absolute_Distance":
                assert float(item.answer) == pytest.approx(np.linalg.norm(a_xy - b_xy), abs=0.006)
            elif item.category == "Object_Centric_Absolute_Distance_MultiChoice":
                values = [int(parse_option(o)[1].split()[0]) for o in item.options]
                correct = int(item.answer_text().split()[0])
                assert correct == max(1, round(float(np.linalg.norm(a_xy - b_xy))))
                assert sorted(abs(v - correct) for v in values)[1] >= 5 and min(values) >= 1
            elif item.category == "Object_Centric_Relative_Distance":
                text = next(parse_option(o)[1] for o in item.options if "Ego car" not in o)
                other = _named(sample, f"the {text[0].lower()}{text[1:]}")[0][0]
                ego_closer = np.linalg.norm(a_xy) < np.linalg.norm(a_xy - other.center_ego[:2])
                assert (item.answer_text() == "Ego car") == ego_closer
    assert categories == {
        "Localization",
        "Object_Centric_Absolute_Distance",
        "Object_Centric_Absolute_Distance_MultiChoice",
        "Object_Centric_Relative_Distance",
    }
    assert len(items) >= 12


# ---------------------------------------------------------------------------------------------
# Bad input


def test_bad_scene_inputs_raise_data_error(street):
    with pytest.raises(DataError, match="no samples"):
        make_drivelm_scene([], "", {}, seed=0)
    other = build_scene(STREET[:2], EGO_STRAIGHT, frames=2, scene="scene-b")
    with pytest.raises(DataError, match="belongs to scene"):
        make_drivelm_scene([street[0], other[1]], "", {}, seed=0)
    with pytest.raises(DataError, match="not in time order"):
        make_ego3d_items([street[1], street[0]], {}, seed=0)
    sample = street[0]
    cameras = {k: v for k, v in sample.cameras.items() if k != "CAM_BACK"}
    broken = Sample(
        sample.token,
        sample.timestamp,
        sample.scene_token,
        sample.scene_name,
        cameras,
        sample.T_global_from_ego,
        sample.boxes,
    )
    with pytest.raises(DataError, match=f"sample {sample.token}: view sectors need all six cameras"):
        make_drivelm_scene([broken], "", {}, seed=0)

"""Questions and answers derived deterministically from ground truth, in the DriveLM and Ego3D formats.

Works on the ``Sample``s of one scene in time order, from the generated world or from a real nuScenes
split. Everything an answer states is computed from the annotations:

- **perception**: object existence per view ("Are there moving cars to the back right of the ego car?",
  balanced yes/no in every frame), the objects of a view, their status, the important objects with
  c-tags, their observed/moving status and description;
- **prediction**: whether a key object is a barrier, is in the ego's way, and its future state from its
  track over the next key frames;
- **planning**: rule-based rollouts of the ego (keep speed, accelerate, brake, back up, turns, lane
  changes) checked for collisions against constant-velocity predictions of the objects;
- **behavior**: the ego's steering and speed over the next seconds, in DriveLM's vocabulary.

The paper's coordinate conversion: every c-tag a question or answer mentions is followed by the object's
ego-centric position, "<c1,CAM_FRONT,812.0,460.5> (12 meters in front and 3 meters to the left)".
Metres are whole numbers so that DriveLM's match metric, which reads ``\\d+\\.\\d+`` pairs as pixel
coordinates, sees only the tags. Ego3D items ask cross-view questions about objects named by
description and view ("the white sedan in the front left view").

Randomness (which existence questions, option order, MCQ distractors) comes from ``random.Random``
seeded with the seed and the sample token, so the same inputs give the same output in any process.
"""

from __future__ import annotations

import math
import random
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np

from model.data.drivelm import QA_CATEGORIES, KeyFrame, ObjectInfo, QAItem, SceneQA, format_tag
from model.data.ego3d import EGO3D_VIEW_OF_CAMERA, Ego3DItem, format_options, option_letter
from model.data.geometry import (
    BOX_EDGES,
    VIEW_NAMES,
    ViewSectors,
    box_corners,
    ego_footprints,
    footprints,
    in_bev_range,
    invert_transform,
    is_moving,
    project_points,
    rectangles_overlap,
    transform_points,
)
from model.data.sample import CAMERA_NAMES, Box3D, CameraView, DataError, Sample

# ---------------------------------------------------------------------------------------------
# Vocabulary

VEHICLE_CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer")
CYCLE_CLASSES = ("motorcycle", "bicycle")
CLASS_SINGULAR: dict[str, str] = {
    "car": "car",
    "truck": "truck",
    "construction_vehicle": "construction vehicle",
    "bus": "bus",
    "trailer": "trailer",
    "barrier": "barrier",
    "motorcycle": "motorcycle",
    "bicycle": "bicycle",
    "pedestrian": "pedestrian",
    "traffic_cone": "traffic cone",
}
CLASS_PLURAL: dict[str, str] = {
    c: ("buses" if c == "bus" else f"{name}s") for c, name in CLASS_SINGULAR.items()
}

# Status words the existence questions ask per class ("" = the plain class, for barriers and cones).
QUESTION_STATUSES: dict[str, tuple[str, ...]] = {
    **{c: ("moving", "parked", "stopped") for c in VEHICLE_CLASSES},
    "pedestrian": ("moving", "standing"),
    **{c: ("with_rider", "without_rider") for c in CYCLE_CLASSES},
    "barrier": ("",),
    "traffic_cone": ("",),
}
# nuScenes attribute -> status word.
ATTRIBUTE_STATUS: dict[str, str] = {
    "vehicle.moving": "moving",
    "vehicle.parked": "parked",
    "vehicle.stopped": "stopped",
    "pedestrian.moving": "moving",
    "pedestrian.standing": "standing",
    "pedestrian.sitting_lying_down": "sitting",
    "cycle.with_rider": "with_rider",
    "cycle.without_rider": "without_rider",
}
# Status word -> (singular, plural) predicate for status answers.
STATUS_PREDICATES: dict[str, tuple[str, str]] = {
    "moving": ("is moving", "are moving"),
    "parked": ("is parked", "are parked"),
    "stopped": ("is stopped", "are stopped"),
    "standing": ("is standing", "are standing"),
    "sitting": ("is sitting or lying down", "are sitting or lying down"),
    "with_rider": ("has a rider", "have riders"),
    "without_rider": ("has no rider", "have no riders"),
}
COUNT_WORDS = ("zero", "one", "two", "three")  # DriveLM says "many" above three

# ---------------------------------------------------------------------------------------------
# Thresholds

HORIZON_S = 3.0  # future used for behavior, target action and future states
ROLLOUT_S = 4.0  # planning rollouts
ROLLOUT_DT = 0.25
IN_PATH_HORIZON_S = 3.0  # how far ahead an object's constant-velocity track is checked against the path
IN_PATH_MIN_SPEED = 4.0  # m/s: a stopped ego still "moves towards" what is ahead in its lane
IN_PATH_MARGIN_LW = (0.3, 0.6)  # metres added to an object's half length / half width for "in the path"
COLLISION_MARGIN = 0.2  # metres added to half sizes: "High" collision probability
NEAR_MISS_MARGIN = 1.0  # metres: "Medium"
LANE_WIDTH = 3.5
TURN_RADIUS = 8.0
STOPPED_SPEED = 0.5  # m/s: below this the ego counts as not moving
TURN_DEG = 30.0  # heading change over the horizon for "steering"/"turn"
SLIGHT_TURN_DEG = 8.0
LANE_CHANGE_M = 1.5  # lateral offset over the horizon for "slightly steering"/lane change
OBJECT_TURN_DEG = 20.0
OBJECT_TURN_RATE_DEG = 8.0  # deg/s for "Turn left." as a moving status
MIN_BOX_SIDE_FRACTION = 0.01  # of the image height: smaller 2D boxes do not count as visible
NEAR_PLANE_M = 0.1

MAX_KEY_OBJECTS = 3
EXISTENCE_PAIRS_PER_FRAME = 4  # up to this many "Yes." and as many "No." per frame
EGO3D_FRAME_STRIDE = 4  # Ego3D items from every 4th sample (2 s apart at 2 Hz)
DIRECTION_RATIO = 1.5  # Localization: the dominant axis must be this much longer than the other
MIN_PAIR_DISTANCE = 2.0

# ---------------------------------------------------------------------------------------------
# Text helpers


def _count_word(n: int) -> str:
    return COUNT_WORDS[n] if n < len(COUNT_WORDS) else "many"


def _join(parts: list[str]) -> str:
    """["a"] -> "a"; ["a", "b"] -> "a and b"; ["a", "b", "c"] -> "a, b, and c"."""
    if len(parts) <= 2:
        return " and ".join(parts)
    return ", ".join(parts[:-1]) + ", and " + parts[-1]


def _sentence(text: str) -> str:
    return text[:1].upper() + text[1:] + "."


def _article(noun_phrase: str) -> str:
    return "an" if noun_phrase[:1].lower() in "aeiou" else "a"


def _meters(n: int) -> str:
    return f"{n} meter" if n == 1 else f"{n} meters"


def describe_location(x: float, y: float) -> str:
    """Ego (x, y) -> "12 meters in front and 3 meters to the left" (whole metres)."""
    fx, fy = round(abs(x)), round(abs(y))
    parts = []
    if fx:
        parts.append(f"{_meters(fx)} {'in front' if x > 0 else 'behind'}")
    if fy:
        parts.append(f"{_meters(fy)} to the {'left' if y > 0 else 'right'}")
    return " and ".join(parts) if parts else "right next to the ego car"


def existence_phrase(cls: str, status: str) -> str:
    """("car", "moving") -> "moving cars"; ("bicycle", "without_rider") -> "bicycles without riders"."""
    plural = CLASS_PLURAL[cls]
    if status == "":
        return plural
    if status == "with_rider":
        return f"{plural} with riders"
    if status == "without_rider":
        return f"{plural} without riders"
    return f"{status} {plural}"


def existence_question(cls: str, status: str, view: str) -> str:
    return f"Are there {existence_phrase(cls, status)} to the {view} of the ego car?"


# ---------------------------------------------------------------------------------------------
# Geometry of one frame


@dataclass(frozen=True)
class Box2D:
    """An object's 2D box in one camera, clipped to the image."""

    camera: str
    x1: float
    y1: float
    x2: float
    y2: float
    visible_fraction: float  # clipped area / area of the whole projected box

    @property
    def center(self) -> tuple[float, float]:
        return (self.x1 + self.x2) / 2, (self.y1 + self.y2) / 2

    @property
    def area(self) -> float:
        return (self.x2 - self.x1) * (self.y2 - self.y1)


def project_boxes(corners_ego: np.ndarray, camera: CameraView) -> list[Box2D | None]:
    """2D boxes of (N, 8, 3) ``box_corners`` in one camera, clipped to the image.

    A box is bounded by its corners in front of the camera plus, when it straddles the near plane,
    the points where its edges cross that plane; all are projected with ``project_points``. None where
    nothing is in front or the clipped box is too small to see."""
    n = len(corners_ego)
    camera_args = (camera.K, camera.T_ego_from_cam, camera.width, camera.height)
    proj = project_points(corners_ego.reshape(-1, 3), *camera_args)
    depth = proj.depth.reshape(n, 8)
    uv = proj.uv.reshape(n, 8, 2)
    front = depth > NEAR_PLANE_M  # (N, 8)
    lo = np.where(front[..., None], uv, np.inf).min(axis=1)  # (N, 2)
    hi = np.where(front[..., None], uv, -np.inf).max(axis=1)
    for i in np.flatnonzero(front.any(axis=1) & ~front.all(axis=1)):
        d, c = depth[i], corners_ego[i]
        crossings = [
            c[a] + (NEAR_PLANE_M - d[a]) / (d[b] - d[a]) * (c[b] - c[a])
            for a, b in BOX_EDGES
            if front[i, a] != front[i, b]
        ]
        crossing_uv = project_points(np.array(crossings), *camera_args, NEAR_PLANE_M / 2).uv
        lo[i] = np.minimum(lo[i], crossing_uv.min(axis=0))
        hi[i] = np.maximum(hi[i], crossing_uv.max(axis=0))
    image_max = np.array([camera.width, camera.height], dtype=float)
    clipped_lo, clipped_hi = np.clip(lo, 0.0, image_max), np.clip(hi, 0.0, image_max)
    clipped_wh = clipped_hi - clipped_lo  # (N, 2); rows with nothing in front come out negative
    full_area = np.prod(hi - lo, axis=1)
    min_side = MIN_BOX_SIDE_FRACTION * camera.height
    out: list[Box2D | None] = []
    for i in range(n):
        if not front[i].any() or clipped_wh[i].min() < min_side:
            out.append(None)
            continue
        fraction = float(np.prod(clipped_wh[i]) / max(full_area[i], 1e-9))
        out.append(Box2D(camera.name, *(float(v) for v in (*clipped_lo[i], *clipped_hi[i])), fraction))
    return out


def most_visible_boxes(boxes: list[Box3D], sample: Sample) -> list[Box2D | None]:
    """Per box, the camera that sees most of it (largest visible fraction, then largest clipped area)."""
    if not boxes:
        return []
    corners = np.stack([box_corners(b.center_ego, b.size_lwh, b.yaw_ego) for b in boxes])  # (N, 8, 3)
    best: list[Box2D | None] = [None] * len(boxes)
    for camera in sample.camera_list():
        for i, box2d in enumerate(project_boxes(corners, camera)):
            current = best[i]
            if box2d is not None and (
                current is None
                or (box2d.visible_fraction, box2d.area) > (current.visible_fraction, current.area)
            ):
                best[i] = box2d
    return best


def view_sectors(sample: Sample) -> ViewSectors:
    cameras = {c.name: (c.K, c.T_ego_from_cam, c.width) for c in sample.camera_list()}
    try:
        return ViewSectors.from_calibration(cameras)
    except ValueError as e:
        raise DataError(f"sample {sample.token}: {e}") from None


@dataclass(frozen=True)
class SceneObject:
    """One annotation of a frame with what the questions need."""

    box: Box3D
    cls: str  # detection class
    view: str  # view sector of the box centre ("front left", ...)
    status: str | None  # existence status word, "" for plain classes, None when unknown
    box2d: Box2D | None  # in the camera that sees it best
    description: str  # "white sedan", or the class name

    @property
    def xy(self) -> np.ndarray:
        return self.box.center_ego[:2]

    @property
    def moving(self) -> bool:
        return is_moving(self.box.velocity_ego)


def _object_status(box: Box3D, cls: str) -> str | None:
    if QUESTION_STATUSES[cls] == ("",):
        return ""
    for attribute in box.attributes:
        status = ATTRIBUTE_STATUS.get(attribute)
        if status is not None and (
            status in QUESTION_STATUSES[cls] or (cls == "pedestrian" and status == "sitting")
        ):
            return status
    # No usable attribute: velocity still tells "moving"; parked vs stopped it cannot tell.
    if cls not in CYCLE_CLASSES and is_moving(box.velocity_ego):
        return "moving"
    return None


def frame_objects(sample: Sample, sectors: ViewSectors, descriptions: dict[str, str]) -> list[SceneObject]:
    """The frame's annotations of the ten detection classes inside the BEV range, nearest first."""
    kept = []
    for box in sample.boxes:
        if not np.all(np.isfinite(box.center_ego)):
            raise DataError(f"sample {sample.token}: box {box.token} has a non-finite centre")
        x, y = float(box.center_ego[0]), float(box.center_ego[1])
        if box.detection_class is not None and in_bev_range(x, y):
            kept.append(box)
    objects = [
        SceneObject(
            box=box,
            cls=box.detection_class,
            view=sectors.view_of_point(float(box.center_ego[0]), float(box.center_ego[1])),
            status=_object_status(box, box.detection_class),
            box2d=box2d,
            description=descriptions.get(box.instance_token) or CLASS_SINGULAR[box.detection_class],
        )
        for box, box2d in zip(kept, most_visible_boxes(kept, sample), strict=True)
    ]
    return sorted(objects, key=lambda o: (o.box.distance, o.box.token))


# ---------------------------------------------------------------------------------------------
# Motion over the scene


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class EgoMotion:
    """The ego at one frame and its future over ``HORIZON_S``, in that frame's ego coordinates."""

    speed: float  # m/s
    yaw_rate: float  # rad/s
    future_t: np.ndarray  # (K,) seconds after the frame
    future_xy: np.ndarray  # (K, 2)
    future_yaw: np.ndarray  # (K,) heading relative to now

    @property
    def future_travel(self) -> float:
        """Path length over the future (metres)."""
        points = np.concatenate([np.zeros((1, 2)), self.future_xy])
        return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())

    @property
    def future_speed(self) -> float:
        """Mean speed over the future, or the current speed without one."""
        return self.future_travel / float(self.future_t[-1]) if len(self.future_t) else self.speed

    @property
    def end_speed(self) -> float:
        """Speed over the last future step, or the current speed without one."""
        if len(self.future_t) < 2:
            return self.future_speed
        step = np.linalg.norm(self.future_xy[-1] - self.future_xy[-2])
        return float(step / (self.future_t[-1] - self.future_t[-2]))


def check_scene_samples(samples: list[Sample]) -> None:
    """The generators' input contract: samples of one scene, in time order."""
    if not samples:
        raise DataError("no samples given for the scene")
    scene = samples[0].scene_token
    for prev, sample in zip(samples, samples[1:], strict=False):
        if sample.scene_token != scene:
            raise DataError(f"sample {sample.token} belongs to scene {sample.scene_token}, not {scene}")
        if sample.timestamp <= prev.timestamp:
            raise DataError(f"sample {sample.token}: samples are not in time order")


class SceneTracks:
    """Ego poses and object tracks of one scene, for motion questions."""

    def __init__(self, samples: list[Sample]) -> None:
        check_scene_samples(samples)
        self.samples = samples
        self.times = np.array([(s.timestamp - samples[0].timestamp) * 1e-6 for s in samples])  # (S,) seconds
        self.T_global_from_ego = [s.T_global_from_ego for s in samples]
        self.ego_yaw = [_pose_yaw(T) for T in self.T_global_from_ego]
        # instance token -> {frame index: box}
        self.tracks: dict[str, dict[int, Box3D]] = {}
        for i, sample in enumerate(samples):
            for box in sample.boxes:
                self.tracks.setdefault(box.instance_token, {})[i] = box

    def ego_motion(self, i: int) -> EgoMotion:
        positions = [T[:3, 3] for T in self.T_global_from_ego]
        speeds, rates = [], []
        for a, b in ((i - 1, i), (i, i + 1)):
            if a >= 0 and b < len(self.samples):
                dt = self.times[b] - self.times[a]
                speeds.append(np.linalg.norm(positions[b][:2] - positions[a][:2]) / dt)
                rates.append(_wrap(self.ego_yaw[b] - self.ego_yaw[a]) / dt)
        future = [
            j for j in range(i + 1, len(self.samples)) if self.times[j] - self.times[i] <= HORIZON_S + 1e-6
        ]
        T_ego_from_global = invert_transform(self.T_global_from_ego[i])
        future_xy = np.array([transform_points(T_ego_from_global, positions[j][None])[0, :2] for j in future])
        return EgoMotion(
            speed=float(np.mean(speeds)) if speeds else 0.0,
            yaw_rate=float(np.mean(rates)) if rates else 0.0,
            future_t=np.array([self.times[j] - self.times[i] for j in future]),
            future_xy=future_xy.reshape(-1, 2),
            future_yaw=np.array([_wrap(self.ego_yaw[j] - self.ego_yaw[i]) for j in future]),
        )

    def object_track(self, instance: str, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The instance from frame i over the horizon: (K,) times, (K, 2) xy and (K,) yaw in frame i's ego."""
        T_ego_from_global = invert_transform(self.T_global_from_ego[i])
        times, xys, yaws = [], [], []
        for j, box in sorted(self.tracks[instance].items()):
            if j < i or self.times[j] - self.times[i] > HORIZON_S + 1e-6:
                continue
            T = T_ego_from_global @ self.T_global_from_ego[j]
            times.append(self.times[j] - self.times[i])
            xys.append(transform_points(T, box.center_ego[None])[0, :2])
            yaws.append(_wrap(box.yaw_ego + self.ego_yaw[j] - self.ego_yaw[i]))
        return np.array(times), np.array(xys).reshape(-1, 2), np.array(yaws)

    def yaw_rate(self, instance: str, i: int) -> float:
        """Heading change per second around frame i from the neighbouring frames (0 if seen once)."""
        track = self.tracks[instance]
        a, b = (i - 1 if i - 1 in track else i), (i + 1 if i + 1 in track else i)
        if a == b:
            return 0.0
        yaw_a = track[a].yaw_ego + self.ego_yaw[a]
        yaw_b = track[b].yaw_ego + self.ego_yaw[b]
        return _wrap(yaw_b - yaw_a) / (self.times[b] - self.times[a])


def _pose_yaw(T: np.ndarray) -> float:
    """Heading of a (4, 4) pose's x axis."""
    return math.atan2(T[1, 0], T[0, 0])


def moving_status(obj: SceneObject, tracks: SceneTracks, i: int) -> str:
    """DriveLM's current-motion answer: Going ahead. / Turn left. / Turn right. / Stopped. / Back up."""
    if not obj.moving:
        return "Stopped."
    heading = np.array([math.cos(obj.box.yaw_ego), math.sin(obj.box.yaw_ego)])
    if obj.cls != "pedestrian" and float(heading @ obj.box.velocity_ego[:2]) < 0:
        return "Back up."
    rate = math.degrees(tracks.yaw_rate(obj.box.instance_token, i))
    if rate >= OBJECT_TURN_RATE_DEG:
        return "Turn left."
    if rate <= -OBJECT_TURN_RATE_DEG:
        return "Turn right."
    return "Going ahead."


def future_state(obj: SceneObject, tracks: SceneTracks, i: int) -> str:
    """The object's motion over the next key frames, from its track (velocity when it has no future)."""
    times, xy, yaw = tracks.object_track(obj.box.instance_token, i)
    if len(times) < 2:
        return "Keep going straight." if obj.moving else "Stationary."
    travel = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
    mean_speed = travel / float(times[-1])
    end_speed = float(np.linalg.norm(xy[-1] - xy[-2]) / (times[-1] - times[-2]))
    if not obj.moving and mean_speed < STOPPED_SPEED:
        return "Stationary."
    if obj.moving and end_speed < STOPPED_SPEED:
        return "Stop."
    if not obj.moving:
        return "Start moving."
    turn = math.degrees(_wrap(float(yaw[-1] - yaw[0])))
    if obj.cls != "pedestrian" and turn >= OBJECT_TURN_DEG:
        return "Turn left."
    if obj.cls != "pedestrian" and turn <= -OBJECT_TURN_DEG:
        return "Turn right."
    # Sideways offset in the object's own starting heading: a lane change keeps the heading.
    offset = xy[-1] - xy[0]
    lateral = -math.sin(yaw[0]) * offset[0] + math.cos(yaw[0]) * offset[1]
    if obj.cls in VEHICLE_CLASSES + CYCLE_CLASSES and abs(lateral) >= LANE_CHANGE_M:
        return "Change lanes to the left." if lateral > 0 else "Change lanes to the right."
    return "Keep going straight."


# ---------------------------------------------------------------------------------------------
# Planning: ego rollouts against constant-velocity objects

ACTIONS: tuple[str, ...] = (
    "keep",
    "accelerate",
    "decelerate",
    "brake",
    "back_up",
    "turn_left",
    "turn_right",
    "lane_left",
    "lane_right",
)
ACTION_PHRASES: dict[str, str] = {
    "keep": "keep going at the same speed",
    "accelerate": "accelerate and go straight",
    "decelerate": "decelerate gradually without braking",
    "brake": "brake suddenly",
    "back_up": "back up",
    "turn_left": "turn left",
    "turn_right": "turn right",
    "lane_left": "change to the left lane",
    "lane_right": "change to the right lane",
}
# Safe actions are only offered along the current lane: without a map, a turn that hits no box can
# still leave the road, so turns and lane changes appear only where they are dangerous.
LONGITUDINAL_ACTIONS: tuple[str, ...] = ("keep", "accelerate", "decelerate", "brake")
_TIMES = np.arange(0.0, ROLLOUT_S + 1e-9, ROLLOUT_DT)  # (T,)


def _integrate(speeds: np.ndarray, curvature: float) -> np.ndarray:
    """(T,) speeds at ``_TIMES`` along an arc of ``curvature`` that turns at most 90° -> (T, 3) x, y, yaw."""
    ds = np.concatenate([[0.0], 0.5 * (speeds[1:] + speeds[:-1]) * np.diff(_TIMES)])
    s = np.cumsum(ds)  # (T,) signed arc length
    if abs(curvature) < 1e-6:
        return np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=1)
    s_arc = np.clip(s, -math.pi / 2 / abs(curvature), math.pi / 2 / abs(curvature))
    yaw = curvature * s_arc
    x = np.sin(yaw) / curvature + (s - s_arc) * np.cos(yaw)
    y = (1 - np.cos(yaw)) / curvature + (s - s_arc) * np.sin(yaw)
    return np.stack([x, y, yaw], axis=1)


def ego_rollout(action: str, speed: float, yaw_rate: float) -> np.ndarray:
    """(T, 3) rear-axle poses (x, y, yaw) at ``_TIMES`` for one action, in the current ego frame."""
    curvature = float(np.clip(yaw_rate / max(speed, 1.0), -0.2, 0.2))
    t = _TIMES
    if action == "keep":
        return _integrate(np.full_like(t, speed), curvature)
    if action == "accelerate":
        return _integrate(np.minimum(speed + 2.0 * t, speed + 8.0), 0.0)
    if action == "decelerate":
        return _integrate(np.maximum(speed - 1.0 * t, 0.0), curvature)
    if action == "brake":
        return _integrate(np.maximum(speed - 6.0 * t, 0.0), curvature)
    if action == "back_up":
        return _integrate(np.full_like(t, -2.0), 0.0)
    turn_speed = float(np.clip(speed, 3.0, 6.0))
    if action in ("turn_left", "turn_right"):
        sign = 1.0 if action == "turn_left" else -1.0
        return _integrate(np.full_like(t, turn_speed), sign / TURN_RADIUS)
    if action in ("lane_left", "lane_right"):
        sign = 1.0 if action == "lane_left" else -1.0
        u = np.clip(t / 3.0, 0.0, 1.0)
        x = max(speed, 3.0) * t
        y = sign * LANE_WIDTH * u * u * (3 - 2 * u)  # smoothstep over 3 s
        yaw = np.arctan2(np.gradient(y, t), np.gradient(x, t))
        return np.stack([x, y, yaw], axis=1)
    raise ValueError(f"unknown action {action!r}")


@dataclass(frozen=True)
class ObjectSafety:
    in_path: bool  # in the ego's moving direction within IN_PATH_HORIZON_S
    collision: str  # "High" / "Medium" / "Low" if the ego keeps going at the same speed
    colliding_actions: tuple[str, ...]  # ACTIONS that hit it within ROLLOUT_S


def object_safety(
    objects: list[SceneObject], motion: EgoMotion, hazard_instances: Collection[str]
) -> list[ObjectSafety]:
    """Collision checks of every ego action against every object's constant-velocity prediction."""
    if not objects:
        return []
    centers = np.array([o.xy for o in objects])  # (N, 2)
    velocities = np.nan_to_num(np.array([o.box.velocity_ego[:2] for o in objects]))  # (N, 2)
    yaws = np.array([o.box.yaw_ego for o in objects])  # (N,)
    sizes_lw = np.array([o.box.size_lwh[:2] for o in objects])  # (N, 2)
    object_xy = centers[:, None] + velocities[:, None] * _TIMES[None, :, None]  # (N, T, 2)

    def object_footprints(xy: np.ndarray, margin_lw: tuple[float, float]) -> np.ndarray:
        """(N, K, 2) centres -> (N, K, 4, 2) the objects' boxes with ``margin_lw`` added to each side."""
        grown = sizes_lw + 2 * np.asarray(margin_lw)  # (N, 2)
        return footprints(xy, yaws[:, None], grown[:, :1], grown[:, 1:])

    def hits(action: str, margin: float) -> np.ndarray:  # (N,) bool
        poses = ego_rollout(action, motion.speed, motion.yaw_rate)  # (T, 3) rear-axle x, y, yaw
        ego_fp = ego_footprints(poses[:, :2], poses[:, 2])  # (T, 4, 2)
        return rectangles_overlap(ego_fp[None], object_footprints(object_xy, (margin, margin))).any(axis=1)

    colliding = {action: hits(action, COLLISION_MARGIN) for action in ACTIONS}
    near_miss = hits("keep", NEAR_MISS_MARGIN)

    # In the path: the object's track over the next seconds crosses the ground the ego would sweep if it
    # kept going along its lane (at walking pace at least), whenever that happens.
    path = ego_rollout("keep", max(motion.speed, IN_PATH_MIN_SPEED), motion.yaw_rate)
    path_fp = ego_footprints(path[:, :2], path[:, 2])  # (T, 4, 2)
    steps = _TIMES <= IN_PATH_HORIZON_S + 1e-9
    track_fp = object_footprints(object_xy[:, steps], IN_PATH_MARGIN_LW)  # (N, M, 4, 2)
    in_path = rectangles_overlap(path_fp[None, None], track_fp[:, :, None]).any(axis=(1, 2))  # over (M, T)
    in_path |= np.array([o.box.instance_token in hazard_instances for o in objects])
    in_path &= centers[:, 0] > 0

    return [
        ObjectSafety(
            in_path=bool(in_path[n]),
            collision="High" if colliding["keep"][n] else ("Medium" if near_miss[n] else "Low"),
            colliding_actions=tuple(action for action in ACTIONS if colliding[action][n]),
        )
        for n in range(len(objects))
    ]


# ---------------------------------------------------------------------------------------------
# Ego behavior


def ego_behavior(motion: EgoMotion) -> tuple[str, str]:
    """(steering, speed) phrases of DriveLM's behavior answer."""
    speed = motion.future_speed
    if speed < STOPPED_SPEED:
        speed_text = "not moving"
    elif speed < 4.0:
        speed_text = "driving slowly"
    elif speed < 8.0:
        speed_text = "driving with normal speed"
    elif speed < 12.0:
        speed_text = "driving fast"
    else:
        speed_text = "driving very fast"
    if speed < STOPPED_SPEED or not len(motion.future_t) or motion.future_travel < 1.0:
        return "going straight", speed_text
    turn = math.degrees(float(motion.future_yaw[-1]))
    lateral = float(motion.future_xy[-1, 1])
    if abs(turn) >= TURN_DEG:
        return ("steering to the left" if turn > 0 else "steering to the right"), speed_text
    if abs(turn) >= SLIGHT_TURN_DEG:
        return ("slightly steering to the left" if turn > 0 else "slightly steering to the right"), speed_text
    if abs(lateral) >= LANE_CHANGE_M:
        return (
            "slightly steering to the left" if lateral > 0 else "slightly steering to the right"
        ), speed_text
    return "going straight", speed_text


def target_action(motion: EgoMotion) -> str:
    """The ego's next manoeuvre, from what it actually does over the horizon."""
    if motion.speed < STOPPED_SPEED and motion.future_travel < 1.0:
        return "Remain stationary."
    if motion.speed >= 2.0 and motion.end_speed < STOPPED_SPEED:
        return "Slow down to a stop."
    if len(motion.future_t) and motion.future_travel >= 1.0:
        turn = math.degrees(float(motion.future_yaw[-1]))
        lateral = float(motion.future_xy[-1, 1])
        if abs(turn) >= TURN_DEG:
            return "Turn left." if turn > 0 else "Turn right."
        if abs(lateral) >= LANE_CHANGE_M:
            return "Change to the left lane." if lateral > 0 else "Change to the right lane."
    return "Go straight."


# ---------------------------------------------------------------------------------------------
# DriveLM


def _qa(question: str, answer: str) -> QAItem:
    return QAItem(question=question, answer=answer)


def _key_category(obj: SceneObject) -> str:
    category = obj.box.category
    if category.startswith("vehicle."):
        return "Vehicle"
    if category.startswith("human."):
        return "Pedestrian"
    return "Barrier" if obj.cls == "barrier" else "Traffic cone"


@dataclass(frozen=True)
class _KeyObject:
    obj: SceneObject
    safety: ObjectSafety
    tag: str  # "<c1,CAM_FRONT,812.0,460.5>"
    tag_loc: str  # the tag followed by its ego-centric position

    @property
    def static_kind(self) -> bool:
        return self.obj.cls in ("barrier", "traffic_cone")


def _views_in_order() -> list[str]:
    return [VIEW_NAMES[camera] for camera in CAMERA_NAMES]


def _objects_questions(objects: list[SceneObject]) -> list[QAItem]:
    """ "What are objects to the {view}...?" and the status questions of that view's classes."""
    out = []
    for view in _views_in_order():
        in_view = [o for o in objects if o.view == view]
        if not in_view:
            continue
        classes: dict[str, list[SceneObject]] = {}
        for o in in_view:  # nearest first, so classes come in order of their nearest member
            classes.setdefault(o.cls, []).append(o)
        ordered = sorted(classes.items(), key=lambda item: -len(item[1]))  # stable: ties keep nearest-first
        parts = [
            f"{_count_word(len(members))} {CLASS_SINGULAR[c] if len(members) == 1 else CLASS_PLURAL[c]}"
            for c, members in ordered
        ]
        verb = "is" if len(ordered[0][1]) == 1 else "are"
        out.append(
            _qa(
                f"What are objects to the {view} of the ego car?",
                f"There {verb} {_join(parts)} to the {view} of the ego car.",
            )
        )
        for c, members in ordered:
            statuses = [m.status for m in members]
            if QUESTION_STATUSES[c] == ("",) or any(s is None for s in statuses):
                continue
            if len(members) == 1:
                question = (
                    f"What is the status of the {CLASS_SINGULAR[c]} that is to the {view} of the ego car?"
                )
            else:
                question = (
                    f"What is the status of the {CLASS_PLURAL[c]} that are to the {view} of the ego car?"
                )
            out.append(_qa(question, _status_answer(c, [s for s in statuses if s is not None])))
    return out


def _status_answer(cls: str, statuses: list[str]) -> str:
    counts: dict[str, int] = {}
    for s in statuses:
        counts[s] = counts.get(s, 0) + 1
    groups = sorted(counts.items(), key=lambda item: -item[1])
    if len(statuses) == 1:
        return _sentence(f"one {CLASS_SINGULAR[cls]} {STATUS_PREDICATES[statuses[0]][0]}")
    first_status, first_count = groups[0]
    if len(groups) == 1:
        return _sentence(
            f"{_count_word(first_count)} {CLASS_PLURAL[cls]} {STATUS_PREDICATES[first_status][1]}"
        )
    if first_count == 1:
        head = f"one of the {CLASS_PLURAL[cls]} {STATUS_PREDICATES[first_status][0]}"
    else:
        head = f"{_count_word(first_count)} {CLASS_PLURAL[cls]} {STATUS_PREDICATES[first_status][1]}"
    rest = [f"{_count_word(n)} {STATUS_PREDICATES[s][0 if n == 1 else 1]}" for s, n in groups[1:]]
    # Clauses, not nouns: DriveLM keeps the comma before "and" even for two ("..., and one is moving").
    return _sentence(", ".join([head, *rest[:-1]]) + ", and " + rest[-1])


def existence_questions(objects: list[SceneObject], rng: random.Random) -> list[QAItem]:
    """Balanced "Are there {status} {class} to the {view} of the ego car?": as many "No." as "Yes.".

    A "No." is only asked where it is certain: an object whose status is unknown (no attribute, not
    moving) makes every status question about its class and view unaskable as a negative."""
    positives: set[tuple[str, str, str]] = set()
    ambiguous: set[tuple[str, str]] = set()
    for o in objects:
        if o.status is None:
            ambiguous.add((o.cls, o.view))
        elif o.status in QUESTION_STATUSES[o.cls]:
            positives.add((o.cls, o.status, o.view))
    present_classes = {o.cls for o in objects}
    hard, easy = [], []
    for cls, statuses in QUESTION_STATUSES.items():
        for status in statuses:
            for view in _views_in_order():
                if (cls, status, view) in positives or (cls, view) in ambiguous:
                    continue
                (hard if cls in present_classes else easy).append((cls, status, view))
    pos = sorted(positives)
    k = min(len(pos), len(hard) + len(easy), EXISTENCE_PAIRS_PER_FRAME)
    chosen_pos = rng.sample(pos, k)
    # Half the negatives about classes the frame has (they need the view and status to answer), the
    # rest from any class; either pool tops up the other when it runs short.
    n_hard = min(len(hard), max(k - len(easy), (k + 1) // 2))
    chosen_neg = rng.sample(hard, n_hard) + rng.sample(easy, k - n_hard)
    asked = [(key, "Yes.") for key in chosen_pos] + [(key, "No.") for key in chosen_neg]
    rng.shuffle(asked)
    return [_qa(existence_question(*key), answer) for key, answer in asked]


def _select_key_objects(
    objects: list[SceneObject], safety: list[ObjectSafety]
) -> list[tuple[SceneObject, ObjectSafety]]:
    """Up to MAX_KEY_OBJECTS visible objects by priority: collision risk, then in path, then distance."""
    rank = {"High": 0, "Medium": 1, "Low": 2}
    visible = [(o, s) for o, s in zip(objects, safety, strict=True) if o.box2d is not None]
    by_priority = sorted(visible, key=lambda p: (rank[p[1].collision], not p[1].in_path, p[0].box.distance))
    return by_priority[:MAX_KEY_OBJECTS]


def _object_action(key: _KeyObject, ego_stopped: bool) -> tuple[str, str]:
    """(action phrase, reason) the ego should take because of one key object; the reason completes
    "The reason is ..."."""
    desc = key.obj.description
    if key.safety.collision == "High":
        # The gentlest action that does not hit it; braking when none avoids it.
        avoid = [
            a
            for a in ("decelerate", "brake", "lane_left", "lane_right")
            if a not in key.safety.colliding_actions
        ]
        action = ACTION_PHRASES[avoid[0]] if avoid else ACTION_PHRASES["brake"]
        return action, f"to avoid a collision with the {desc}"
    if key.safety.in_path:
        if key.obj.moving:
            return "keep a safe distance", f"that the {desc} is in the moving direction of the ego vehicle"
        return "slow down", f"that the {desc} is blocking the ego lane ahead"
    if ego_stopped:
        return "keep stationary", "that there is no safety issue"
    return "keep going at the same speed", "that there is no safety issue"


def _state_phrase(key: _KeyObject, status: str) -> str:
    if key.static_kind or status == "Stopped.":
        return "stationary"
    return {
        "Going ahead.": "going ahead",
        "Turn left.": "turning left",
        "Turn right.": "turning right",
        "Back up.": "backing up",
    }[status]


_ORDINALS = ("first", "second", "third")
_ORDINAL_ADVERBS = ("Firstly", "Secondly", "Thirdly")


def _notice_question(n: int) -> str:
    parts = []
    for k in range(n):
        where = " when the ego vehicle is getting to the next possible location" if k < 2 else ""
        perceived = (
            "that is first noticed by the ego vehicle"
            if k == 0
            else f"perceived by the ego vehicle as {_ORDINALS[k]}"
        )
        parts.append(
            f"What object should the ego vehicle notice {_ORDINALS[k]}{where}? "
            f"What is the state of the object {perceived} and what action should the ego vehicle take?"
        )
    return " ".join(parts)


def _frame_qa(
    frame_index: int,
    tracks: SceneTracks,
    objects: list[SceneObject],
    hazards: Collection[str],
    rng: random.Random,
) -> tuple[dict[str, ObjectInfo], dict[str, tuple[QAItem, ...]]]:
    motion = tracks.ego_motion(frame_index)
    safety = object_safety(objects, motion, hazards)
    ego_stopped = motion.speed < STOPPED_SPEED

    # Key objects, numbered c1.. by camera then left to right (DriveLM's numbers are not priorities).
    chosen = _select_key_objects(objects, safety)
    priority = [o.box.token for o, _ in chosen]
    numbered = sorted(chosen, key=lambda p: (CAMERA_NAMES.index(p[0].box2d.camera), p[0].box2d.center[0]))
    keys: list[_KeyObject] = []
    for n, (o, s) in enumerate(numbered, start=1):
        cx, cy = o.box2d.center
        tag = format_tag(n, o.box2d.camera, cx, cy)
        keys.append(_KeyObject(o, s, tag, f"{tag} ({describe_location(float(o.xy[0]), float(o.xy[1]))})"))
    keys_by_priority = sorted(keys, key=lambda k: priority.index(k.obj.box.token))

    infos = {
        k.tag: ObjectInfo(
            category=_key_category(k.obj),
            status=None if k.static_kind else ("Moving" if k.obj.moving else "Stationary"),
            visual_description=_sentence(k.obj.description),
            bbox_2d=tuple(
                round(v, 1) for v in (k.obj.box2d.x1, k.obj.box2d.y1, k.obj.box2d.x2, k.obj.box2d.y2)
            ),
        )
        for k in keys
    }

    statuses = {k.tag: moving_status(k.obj, tracks, frame_index) for k in keys}
    actions = {k.tag: _object_action(k, ego_stopped) for k in keys}

    perception = _objects_questions(objects) + existence_questions(objects, rng)
    if keys:
        there = [
            f"{_article(k.obj.description)} {k.obj.description} to the {k.obj.view} of the ego vehicle"
            for k in keys
        ]
        ids = _join([k.tag_loc for k in keys])
        if len(keys) == 1:
            answer = f"There is {there[0]}. The ID of this object is {ids}."
        else:
            answer = f"There is {_join(there)}. The IDs of these objects are {ids}."
        perception.append(
            _qa(
                "What are the important objects in the current scene? Those objects will be considered for "
                "the future reasoning and driving decision.",
                answer,
            )
        )
    for k in keys:
        if not k.static_kind:
            perception.append(
                _qa(
                    f"What is the observed status of object {k.tag_loc}?",
                    "Moving." if k.obj.moving else "Stationary.",
                )
            )
            perception.append(_qa(f"What is the moving status of object {k.tag_loc}?", statuses[k.tag]))
        perception.append(
            _qa(f"What is the visual description of {k.tag_loc}?", _sentence(k.obj.description))
        )

    prediction = []
    for k in keys:
        prediction.append(
            _qa(f"Is {k.tag_loc} a traffic sign or a road barrier?", "Yes." if k.static_kind else "No.")
        )
        prediction.append(
            _qa(
                f"Would {k.tag_loc} be in the moving direction of the ego vehicle?",
                "Yes." if k.safety.in_path else "No.",
            )
        )
        prediction.append(
            _qa(f"What is the future state of {k.tag_loc}?", future_state(k.obj, tracks, frame_index))
        )
    if keys:
        sentences = []
        for adverb, k in zip(_ORDINAL_ADVERBS, keys_by_priority, strict=False):
            action = actions[k.tag][0]
            action = "keep going ahead at the same speed" if action == ACTION_PHRASES["keep"] else action
            sentences.append(
                f"{adverb} notice that {k.tag_loc}. The object is {_state_phrase(k, statuses[k.tag])}, "
                f"so the ego vehicle should {action}."
            )
        prediction.append(_qa(_notice_question(len(keys)), " ".join(sentences)))

    planning = []
    for k in keys:
        consider = k.safety.in_path or k.safety.collision != "Low"
        action, reason = actions[k.tag]
        collide = [ACTION_PHRASES[a] for a in k.safety.colliding_actions]
        planning += [
            _qa(
                f"Is {k.tag_loc} an object that the ego vehicle should consider in the current scene?",
                "Yes." if consider else "No.",
            ),
            _qa(
                f"What actions could the ego vehicle take based on {k.tag_loc}? Why take this action and "
                "what's the probability?",
                f"The action is to {action}. The reason is {reason}, which has a high probability.",
            ),
            _qa(
                f"What is the probability of colliding with {k.tag_loc} after the ego vehicle goes straight "
                "and keeps the same speed?",
                f"{k.safety.collision}.",
            ),
            _qa(
                f"What actions taken by the ego vehicle can lead to a collision with {k.tag_loc}?",
                _sentence(", ".join(collide)) if collide else "No such action will lead to a collision.",
            ),
        ]
    any_collision = {a for s in safety for a in s.colliding_actions}
    offered = [a for a in LONGITUDINAL_ACTIONS if not (ego_stopped and a in ("decelerate", "brake"))]
    safe = [
        "keep stationary" if a == "keep" and ego_stopped else ACTION_PHRASES[a]
        for a in offered
        if a not in any_collision
    ]
    dangerous = [ACTION_PHRASES[a] for a in ACTIONS if a in any_collision]
    planning += [
        _qa("What is the target action of the ego vehicle?", target_action(motion)),
        _qa(
            "In this scenario, what are safe actions to take for the ego vehicle?",
            _sentence(", ".join(safe)) if safe else "There is no safe action.",
        ),
        _qa(
            "In this scenario, what are dangerous actions to take for the ego vehicle?",
            _sentence(", ".join(dangerous)) if dangerous else "No action is dangerous.",
        ),
    ]
    if keys:
        planning.append(
            _qa(
                "What is the priority of the objects that the ego vehicle should consider?"
                "(in descending order)",
                ", ".join(k.tag_loc for k in keys_by_priority) + ".",
            )
        )

    steering, speed = ego_behavior(motion)
    behavior = [
        _qa(
            "Predict the behavior of the ego vehicle.",
            f"The ego vehicle is {steering}. The ego vehicle is {speed}.",
        )
    ]
    qa = dict(
        zip(
            QA_CATEGORIES,
            (tuple(perception), tuple(prediction), tuple(planning), tuple(behavior)),
            strict=True,
        )
    )
    return infos, qa


def _image_path(image_root: str, camera: CameraView) -> str:
    return f"{image_root.rstrip('/')}/{camera.name}/{camera.image_path.name}"


def make_drivelm_scene(
    samples: list[Sample],
    scene_description: str,
    descriptions: dict[str, str],
    seed: int,
    image_root: str = "samples",
    *,
    hazards: Collection[str] | None = None,
    key_frame_stride: int = 1,
) -> SceneQA:
    """One scene's DriveLM key frames (every ``key_frame_stride``-th sample; all samples feed the motion).

    ``descriptions`` maps instance tokens to visual descriptions ("white sedan"; class names otherwise).
    ``hazards`` names instance tokens the caller knows to be ego-lane obstacles; they count as "in the
    moving direction" on top of what the geometry finds. ``image_paths`` are written as
    ``{image_root}/{CAM}/{file name}`` (the released files use ``../nuscenes/samples``).
    """
    if key_frame_stride < 1:
        raise ValueError(f"key_frame_stride must be >= 1, got {key_frame_stride}")
    tracks = SceneTracks(samples)
    hazard_set = frozenset(hazards or ())
    frames: dict[str, KeyFrame] = {}
    for i in range(0, len(samples), key_frame_stride):
        sample = samples[i]
        objects = frame_objects(sample, view_sectors(sample), descriptions)
        rng = random.Random(f"{seed}/drivelm/{sample.token}")
        infos, qa = _frame_qa(i, tracks, objects, hazard_set, rng)
        frames[sample.token] = KeyFrame(
            key_object_infos=infos,
            qa=qa,
            image_paths={camera.name: _image_path(image_root, camera) for camera in sample.camera_list()},
        )
    return SceneQA(scene_description=scene_description, key_frames=frames)


# ---------------------------------------------------------------------------------------------
# Ego3D


@dataclass(frozen=True)
class _Named:
    obj: SceneObject
    name: str  # "white sedan in the front left view"
    camera: str


def _named_objects(objects: list[SceneObject]) -> list[_Named]:
    """Visible objects with a name that no other visible object of the frame shares."""
    named = [
        _Named(o, f"{o.description} in the {VIEW_NAMES[o.box2d.camera]} view", o.box2d.camera)
        for o in objects
        if o.box2d is not None and o.box.distance >= 1.0
    ]
    counts: dict[str, int] = {}
    for n in named:
        counts[n.name] = counts.get(n.name, 0) + 1
    return [n for n in named if counts[n.name] == 1]


def relative_direction(dx: float, dy: float) -> str | None:
    """Ego-frame offset (x forward = north, y left = west) -> "Front"/"Back"/"Left"/"Right", or None if
    the offset is too close to a diagonal (or too short) to name one."""
    ax, ay = abs(dx), abs(dy)
    if math.hypot(dx, dy) < MIN_PAIR_DISTANCE or max(ax, ay) < DIRECTION_RATIO * min(ax, ay):
        return None
    if ax > ay:
        return "Front" if dx > 0 else "Back"
    return "Left" if dy > 0 else "Right"


LOCALIZATION_CHOICES = ("Front", "Back", "Right", "Left")  # the benchmark's fixed option order


def _distance_choices(metres: float, rng: random.Random) -> tuple[list[int], int]:
    """Four whole-metre values about 10 m apart, one of them the answer -> (values in option order, index)."""
    correct = max(1, round(metres))
    slot = rng.randint(0, min(3, max(0, (correct - 3) // 10)))  # answer's rank; smaller values stay >= 1
    values = [correct + 10 * (j - slot) + (0 if j == slot else rng.randint(-2, 2)) for j in range(4)]
    order = list(range(4))
    rng.shuffle(order)
    return [values[j] for j in order], order.index(slot)


def _capitalize(text: str) -> str:
    return text[:1].upper() + text[1:]


def make_ego3d_items(
    samples: list[Sample],
    descriptions: dict[str, str],
    seed: int,
    *,
    image_root: str = "samples",
    source: str = "nuscenes",
) -> list[Ego3DItem]:
    """Cross-view Ego3D items (Localization, object-centric absolute distance MCQ and numeric, relative
    distance) for every ``EGO3D_FRAME_STRIDE``-th sample, at most one per category and sample.

    Distances are planar, between box centres (to the ego: from its origin, the rear axle), as the BEV
    sees them. ``source`` is the camera-layout family the benchmark uses to order the images.
    """
    check_scene_samples(samples)
    items: list[Ego3DItem] = []
    for i in range(0, len(samples), EGO3D_FRAME_STRIDE):
        sample = samples[i]
        named = _named_objects(frame_objects(sample, view_sectors(sample), descriptions))
        rng = random.Random(f"{seed}/ego3d/{sample.token}")
        cameras = sorted(sample.camera_list(), key=lambda c: list(EGO3D_VIEW_OF_CAMERA).index(c.name))
        images = {EGO3D_VIEW_OF_CAMERA[c.name]: _image_path(image_root, c) for c in cameras}
        items += _frame_ego3d_items(named, rng, images, source, sample.token)
    return items


def _frame_ego3d_items(
    named: list[_Named], rng: random.Random, images: dict[str, str], source: str, sample_token: str
) -> list[Ego3DItem]:
    """One sample's items, at most one per category."""
    out: list[Ego3DItem] = []

    def _item(category: str, question: str, answer: str, options: tuple[str, ...] | None) -> Ego3DItem:
        return Ego3DItem(category, images, question, answer, options, source, sample_token=sample_token)

    pairs = [(a, b) for a in named for b in named if a is not b and a.camera != b.camera]

    localization = [(a, None, relative_direction(*(-a.obj.xy))) for a in named]
    localization += [(a, b, relative_direction(*(b.obj.xy - a.obj.xy))) for a, b in pairs]
    localization = [c for c in localization if c[2] is not None]
    if localization:
        a, b, direction = rng.choice(localization)
        target = "the ego car" if b is None else f"the {b.name}"
        out.append(
            _item(
                "Localization",
                "The front view corresponds to the north direction. "
                f"Assume the {a.name} is facing north. "
                f"From the perspective of the {a.name}, where is {target} located?",
                option_letter(LOCALIZATION_CHOICES.index(direction)),
                format_options(LOCALIZATION_CHOICES),
            )
        )

    far_pairs = [(a, b) for a, b in pairs if np.linalg.norm(a.obj.xy - b.obj.xy) >= MIN_PAIR_DISTANCE]
    if far_pairs:
        a, b = rng.choice(far_pairs)
        metres = float(np.linalg.norm(a.obj.xy - b.obj.xy))
        values, answer_index = _distance_choices(metres, rng)
        out.append(
            _item(
                "Object_Centric_Absolute_Distance_MultiChoice",
                f"How far, in meters, is the {a.name} from the {b.name}?",
                option_letter(answer_index),
                format_options([_meters(v) for v in values]),
            )
        )
        a, b = rng.choice(far_pairs)
        metres = float(np.linalg.norm(a.obj.xy - b.obj.xy))
        out.append(
            _item(
                "Object_Centric_Absolute_Distance",
                f"How far, in meters, is the {a.name} from the {b.name}?",
                f"{metres:.2f}",
                None,
            )
        )

    relative = []
    for a, b in pairs:
        to_ego, to_b = float(np.linalg.norm(a.obj.xy)), float(np.linalg.norm(a.obj.xy - b.obj.xy))
        if abs(to_ego - to_b) >= max(MIN_PAIR_DISTANCE, 0.2 * min(to_ego, to_b)):
            relative.append((a, b, "Ego car" if to_ego < to_b else _capitalize(b.name)))
    if relative:
        a, b, closer = rng.choice(relative)
        choices = ["Ego car", _capitalize(b.name)]
        rng.shuffle(choices)
        out.append(
            _item(
                "Object_Centric_Relative_Distance",
                f"Which one is closer to the {a.name}?",
                option_letter(choices.index(closer)),
                format_options(choices),
            )
        )
    return out

"""The nuScenes format, both directions: ``NuScenes`` reads a split into typed ``Sample`` records,
``NuScenesBuilder`` writes one (the world generator uses it).

A split is 13 JSON tables under ``<dataroot>/<version>/`` (schema: nuscenes-devkit's ``schema.md``).
Annotations there are in the global frame with size (w, l, h); ``Sample`` holds them in the ego frame
with size (l, w, h). Every problem with the tables raises ``DataError`` naming the file and record.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.data.atomic import atomic_write_text
from model.data.geometry import (
    invert_transform,
    make_transform,
    matrix_to_quat,
    quat_to_matrix,
    transform_points,
    yaw_to_quat,
)
from model.data.sample import CAMERA_NAMES, Box3D, CameraView, DataError, Sample, is_finite_number

TABLE_NAMES: tuple[str, ...] = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
LIDAR_CHANNEL = "LIDAR_TOP"

# The devkit's ``box_velocity``: a centred difference may span twice this, a one-sided one this much.
MAX_VELOCITY_TIME_DIFF_S = 1.5

# The 23 object categories of nuScenes v1.0 with the descriptions of its category.json.
NUSCENES_CATEGORIES: tuple[tuple[str, str], ...] = (
    ("human.pedestrian.adult", "Adult subcategory."),
    ("human.pedestrian.child", "Child subcategory."),
    (
        "human.pedestrian.wheelchair",
        "Wheelchairs. If a person is in the wheelchair, include in the annotation.",
    ),
    ("human.pedestrian.stroller", "Strollers. If a person is in the stroller, include in the annotation."),
    (
        "human.pedestrian.personal_mobility",
        "A small electric or self-propelled vehicle, e.g. skateboard, segway, or scooters, on which the "
        "person typically travels in a upright position. Driver and (if applicable) rider should be included "
        "in the bounding box along with the vehicle.",
    ),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.construction_worker", "Construction worker"),
    ("animal", "All animals, e.g. cats, rats, dogs, deer, birds."),
    (
        "vehicle.car",
        "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans, mini-vans, "
        "SUVs and jeeps. If the vehicle is designed to carry more than 10 people use vehicle.bus. If it is "
        "primarily designed to haul cargo use vehicle.truck.",
    ),
    (
        "vehicle.motorcycle",
        "Gasoline or electric powered 2-wheeled vehicle designed to move rapidly (at the speed of standard "
        "cars) on the road surface. This category includes all motorcycles, vespas and scooters.",
    ),
    (
        "vehicle.bicycle",
        "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds either on road "
        "surface, sidewalks or bike paths.",
    ),
    (
        "vehicle.bus.bendy",
        "Bendy bus subcategory. Annotate each section of the bendy bus individually.",
    ),
    ("vehicle.bus.rigid", "Rigid bus subcategory."),
    (
        "vehicle.truck",
        "Vehicles primarily designed to haul cargo including pick-ups, lorrys, trucks and semi-tractors. "
        "Trailers hauled after a semi-tractor should be labeled as vehicle.trailer",
    ),
    (
        "vehicle.construction",
        "Vehicles primarily designed for construction. Typically very slow moving or stationary. Cranes and "
        "extremities of construction vehicles are only included in annotations if they interfere with "
        "traffic. Trucks used to haul rocks or building materials are considered vehicle.truck rather than "
        "construction vehicles.",
    ),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles including police bicycles and motorcycles."),
    ("vehicle.trailer", "Any vehicle trailer, both for trucks, cars and bikes."),
    (
        "movable_object.barrier",
        "Temporary road barrier placed in the scene in order to redirect traffic. Commonly used at "
        "construction sites. This includes concrete barrier, metal barrier and water barrier. No fences.",
    ),
    ("movable_object.trafficcone", "All types of traffic cone."),
    (
        "movable_object.pushable_pullable",
        "Objects that a pedestrian may push or pull. For example dolleys, wheel barrows, garbage-bins, or "
        "shopping carts.",
    ),
    (
        "movable_object.debris",
        "Movable object that is left on the driveable surface that is too large to be driven over safely, "
        "e.g tree branch, full trash bag etc.",
    ),
    (
        "static_object.bicycle_rack",
        "Area or device intended to park or secure the bicycles in a row. It includes all the bikes parked "
        "in it and any empty slots that are intended for parking bikes.",
    ),
)

NUSCENES_ATTRIBUTES: tuple[tuple[str, str], ...] = (
    ("vehicle.moving", "Vehicle is moving."),
    (
        "vehicle.stopped",
        "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
    ),
    (
        "vehicle.parked",
        "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    ),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)

# (token, level, description); nuScenes' visibility tokens are the strings "1".."4".
NUSCENES_VISIBILITY: tuple[tuple[str, str, str], ...] = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)


# ---------------------------------------------------------------------------------------------
# Table schema: field checks return an error text, or None when the value is fine.

_Check = Callable[[object], str | None]


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _check_str(v: object) -> str | None:
    return None if isinstance(v, str) else f"must be a string, got {v!r}"


# Integers go into numpy arrays and microsecond arithmetic downstream, so they must fit int64.
_INT64_MAX = 2**63 - 1


def _check_int(v: object) -> str | None:
    if not (isinstance(v, int) and not isinstance(v, bool)):
        return f"must be an integer, got {v!r}"
    return None if -_INT64_MAX <= v <= _INT64_MAX else f"is out of the int64 range: {v!r}"


def _check_count(v: object) -> str | None:
    problem = _check_int(v)
    return problem if problem is not None or v >= 0 else f"must be >= 0, got {v!r}"


def _check_bool(v: object) -> str | None:
    return None if isinstance(v, bool) else f"must be true or false, got {v!r}"


def _check_str_list(v: object) -> str | None:
    ok = isinstance(v, list) and all(isinstance(x, str) for x in v)
    return None if ok else f"must be a list of strings, got {v!r}"


def _check_numbers(n: int) -> _Check:
    def check(v: object) -> str | None:
        if not (isinstance(v, list) and len(v) == n and all(_is_number(x) for x in v)):
            return f"must be a list of {n} numbers, got {v!r}"
        if not all(is_finite_number(x) for x in v):
            return f"has NaN or inf: {v!r}"
        return None

    return check


# Far beyond any map (nuScenes' global frame spans a few km, UTM northings 1e7 m), and far enough from
# float overflow that transforming and differencing positions stays finite.
MAX_COORDINATE_M = 1e9


def _check_position(v: object) -> str | None:
    problem = _check_numbers(3)(v)
    if problem is None and max(abs(x) for x in v) > MAX_COORDINATE_M:
        return f"has a coordinate beyond {MAX_COORDINATE_M:g} m: {v!r}"
    return problem


def _check_size(v: object) -> str | None:
    problem = _check_numbers(3)(v)
    if problem is None and not all(0 < x <= MAX_COORDINATE_M for x in v):
        return f"must be 3 sizes in (0, {MAX_COORDINATE_M:g}] m, got {v!r}"
    return problem


def _check_intrinsic(v: object) -> str | None:
    if v == []:
        return None  # nuScenes' value for sensors that are not cameras
    rows_ok = isinstance(v, list) and len(v) == 3 and all(isinstance(r, list) and len(r) == 3 for r in v)
    if not rows_ok or not all(_is_number(x) for r in v for x in r):
        return f"must be [] or a 3x3 list of numbers, got {v!r}"
    if not all(is_finite_number(x) for r in v for x in r):
        return f"has NaN or inf: {v!r}"
    # Projection divides by z and scales by fx, fy: anything else is not a pinhole camera.
    (fx, _, _), (below_fx, fy, _), bottom_row = v
    if below_fx != 0 or bottom_row != [0, 0, 1] or not (fx > 0 and fy > 0):
        return f"must be a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {v!r}"
    return None


# Quaternions are normalised before use; a norm far from 1 means a wrong value in the field (and a
# huge one would overflow when normalising).
_QUAT_NORM_TOLERANCE = 1e-3


def _check_quat(v: object) -> str | None:
    problem = _check_numbers(4)(v)
    if problem is not None:
        return problem
    norm = math.hypot(*v)
    if norm < 1e-12:
        return f"is a zero quaternion: {v!r}"
    if abs(norm - 1.0) > _QUAT_NORM_TOLERANCE:
        return f"is not a unit quaternion (norm {norm:.6g}): {v!r}"
    return None


def _check_sensor_file(v: object) -> str | None:
    """A sensor file's path relative to the dataroot, spelled plainly (as nuScenes does,
    ``samples/CAM_FRONT/x.jpg``): no absolute path or ".." that could leave the dataroot, and no empty or
    "." part that could name a folder instead of a file."""
    if not isinstance(v, str):
        return f"must be a string, got {v!r}"
    parts = v.replace("\\", "/").split("/")  # "\\" too: the file may come from Windows
    if "\x00" in v or any(part in ("", ".", "..") for part in parts):
        return f"must be a path relative to the dataroot like samples/CAM_FRONT/x.jpg, got {v!r}"
    return None


_SCHEMA: dict[str, dict[str, _Check]] = {
    "attribute": {"token": _check_str, "name": _check_str, "description": _check_str},
    "calibrated_sensor": {
        "token": _check_str,
        "sensor_token": _check_str,
        "translation": _check_position,
        "rotation": _check_quat,
        "camera_intrinsic": _check_intrinsic,
    },
    "category": {"token": _check_str, "name": _check_str, "description": _check_str},
    "ego_pose": {
        "token": _check_str,
        "timestamp": _check_int,
        "rotation": _check_quat,
        "translation": _check_position,
    },
    "instance": {
        "token": _check_str,
        "category_token": _check_str,
        "nbr_annotations": _check_count,
        "first_annotation_token": _check_str,
        "last_annotation_token": _check_str,
    },
    "log": {
        "token": _check_str,
        "logfile": _check_str,
        "vehicle": _check_str,
        "date_captured": _check_str,
        "location": _check_str,
    },
    "map": {
        "token": _check_str,
        "log_tokens": _check_str_list,
        "category": _check_str,
        "filename": _check_str,
    },
    "sample": {
        "token": _check_str,
        "timestamp": _check_int,
        "prev": _check_str,
        "next": _check_str,
        "scene_token": _check_str,
    },
    "sample_annotation": {
        "token": _check_str,
        "sample_token": _check_str,
        "instance_token": _check_str,
        "visibility_token": _check_str,
        "attribute_tokens": _check_str_list,
        "translation": _check_position,
        "size": _check_size,
        "rotation": _check_quat,
        "prev": _check_str,
        "next": _check_str,
        "num_lidar_pts": _check_count,
        "num_radar_pts": _check_count,
    },
    "sample_data": {
        "token": _check_str,
        "sample_token": _check_str,
        "ego_pose_token": _check_str,
        "calibrated_sensor_token": _check_str,
        "timestamp": _check_int,
        "fileformat": _check_str,
        "is_key_frame": _check_bool,
        "height": _check_count,
        "width": _check_count,
        "filename": _check_sensor_file,
        "prev": _check_str,
        "next": _check_str,
    },
    "scene": {
        "token": _check_str,
        "log_token": _check_str,
        "nbr_samples": _check_count,
        "first_sample_token": _check_str,
        "last_sample_token": _check_str,
        "name": _check_str,
        "description": _check_str,
    },
    "sensor": {"token": _check_str, "channel": _check_str, "modality": _check_str},
    "visibility": {"token": _check_str, "level": _check_str, "description": _check_str},
}

# (table, field, referenced table, whether "" means "none"); list fields hold several tokens.
_REFERENCES: tuple[tuple[str, str, str, bool], ...] = (
    ("calibrated_sensor", "sensor_token", "sensor", False),
    ("instance", "category_token", "category", False),
    ("instance", "first_annotation_token", "sample_annotation", False),
    ("instance", "last_annotation_token", "sample_annotation", False),
    ("map", "log_tokens", "log", False),
    ("sample", "scene_token", "scene", False),
    ("sample", "prev", "sample", True),
    ("sample", "next", "sample", True),
    ("sample_annotation", "sample_token", "sample", False),
    ("sample_annotation", "instance_token", "instance", False),
    ("sample_annotation", "visibility_token", "visibility", True),
    ("sample_annotation", "attribute_tokens", "attribute", False),
    ("sample_annotation", "prev", "sample_annotation", True),
    ("sample_annotation", "next", "sample_annotation", True),
    ("sample_data", "sample_token", "sample", False),
    ("sample_data", "ego_pose_token", "ego_pose", False),
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor", False),
    ("sample_data", "prev", "sample_data", True),
    ("sample_data", "next", "sample_data", True),
    ("scene", "log_token", "log", False),
    ("scene", "first_sample_token", "sample", False),
    ("scene", "last_sample_token", "sample", False),
)


# ---------------------------------------------------------------------------------------------
# Reader


@dataclass(frozen=True)
class SceneInfo:
    token: str
    name: str
    description: str
    nbr_samples: int
    first_sample_token: str
    last_sample_token: str
    location: str  # the log's, e.g. "singapore-onenorth"


def _pose_transform(record: dict) -> np.ndarray:
    """An ego_pose or calibrated_sensor record -> (4, 4) T_parent_from_child."""
    return make_transform(np.asarray(record["rotation"], dtype=np.float64), record["translation"])


class NuScenes:
    """One split of a nuScenes-format dataset, read once; ``sample`` builds typed records on demand.

    The sample's ego frame is the ego pose of its LIDAR_TOP key frame (CAM_FRONT's when there is no
    LIDAR), as BEVFormer and the devkit's renderers use. In real nuScenes every sensor has its own ego
    pose (its own timestamp); each camera's ``T_ego_from_cam`` folds that difference in, so projecting
    sample-ego points with it gives what the devkit's ``get_sample_data`` gives for that camera.
    """

    def __init__(self, dataroot: Path | str, version: str, cache_size: int = 64) -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        self.table_dir = self.dataroot / version
        if not self.table_dir.is_dir():
            raise DataError(f"{self.table_dir}: nuScenes version folder is missing")
        self._tables: dict[str, list[dict]] = {name: self._load_table(name) for name in TABLE_NAMES}
        self._index: dict[str, dict[str, int]] = {}
        for name, rows in self._tables.items():
            index: dict[str, int] = {}
            for i, row in enumerate(rows):
                if row["token"] in index:
                    raise DataError(f"{self._path(name)}: token {row['token']!r} appears twice")
                index[row["token"]] = i
            self._index[name] = index
        self._check_references()
        self._keyframes_by_sample = self._index_keyframes()
        self._annotations_by_sample: dict[str, list[str]] = {token: [] for token in self._index["sample"]}
        for ann in self._tables["sample_annotation"]:
            self._annotations_by_sample[ann["sample_token"]].append(ann["token"])
        self._sample_cached = functools.lru_cache(maxsize=cache_size)(self._build_sample)

    # -- loading and validation

    def _path(self, table: str) -> Path:
        return self.table_dir / f"{table}.json"

    def _load_table(self, name: str) -> list[dict]:
        path = self._path(name)
        if not path.is_file():
            raise DataError(f"{path}: nuScenes table is missing")
        try:
            rows = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise DataError(f"{path}: malformed JSON at line {e.lineno}, column {e.colno}: {e.msg}") from e
        except UnicodeDecodeError as e:
            raise DataError(f"{path}: not UTF-8 text ({e})") from e
        except ValueError as e:  # an integer literal over Python's 4300-digit limit
            raise DataError(f"{path}: unreadable JSON ({e})") from e
        except RecursionError:
            raise DataError(f"{path}: JSON nested too deeply") from None
        except OSError as e:
            raise DataError(f"{path}: cannot read ({e.strerror or e})") from e
        if not isinstance(rows, list):
            raise DataError(f"{path}: must hold a JSON list of records, got {type(rows).__name__}")
        schema = _SCHEMA[name]
        for i, row in enumerate(rows):
            if not isinstance(row, dict):
                raise DataError(f"{path}: record {i} must be a JSON object, got {type(row).__name__}")
            label = f"record {row['token']!r}" if isinstance(row.get("token"), str) else f"record {i}"
            for field, check in schema.items():
                if field not in row:
                    raise DataError(f"{path}: {label} lacks field {field!r}")
                problem = check(row[field])
                if problem is not None:
                    raise DataError(f"{path}: {label}: field {field!r} {problem}")
        return rows

    def _check_references(self) -> None:
        for table, field, target, empty_ok in _REFERENCES:
            known = self._index[target]
            for row in self._tables[table]:
                values = row[field] if isinstance(row[field], list) else [row[field]]
                for value in values:
                    if value == "" and empty_ok:
                        continue
                    if value not in known:
                        raise DataError(
                            f"{self._path(table)}: record {row['token']!r}: field {field!r} refers to "
                            f"unknown {target} token {value!r}"
                        )

    def _index_keyframes(self) -> dict[str, dict[str, dict]]:
        """sample token -> channel -> its key-frame sample_data record."""
        by_sample: dict[str, dict[str, dict]] = {token: {} for token in self._index["sample"]}
        for sd in self._tables["sample_data"]:
            if not sd["is_key_frame"]:
                continue
            channel = self.get(
                "sensor", self.get("calibrated_sensor", sd["calibrated_sensor_token"])["sensor_token"]
            )["channel"]
            if channel in by_sample[sd["sample_token"]]:
                raise DataError(
                    f"{self._path('sample_data')}: sample {sd['sample_token']!r} has two {channel} key "
                    f"frames ({by_sample[sd['sample_token']][channel]['token']!r} and {sd['token']!r})"
                )
            by_sample[sd["sample_token"]][channel] = sd
        return by_sample

    def get(self, table: str, token: str) -> dict:
        """The raw record of ``table`` with ``token`` (treat it as read-only)."""
        try:
            return self._tables[table][self._index[table][token]]
        except KeyError:
            raise DataError(f"{self._path(table)}: no record with token {token!r}") from None

    # -- scenes and samples

    def __len__(self) -> int:
        return len(self._tables["sample"])

    def scenes(self) -> list[SceneInfo]:
        """All scenes in the order of scene.json."""
        return [
            SceneInfo(
                token=s["token"],
                name=s["name"],
                description=s["description"],
                nbr_samples=s["nbr_samples"],
                first_sample_token=s["first_sample_token"],
                last_sample_token=s["last_sample_token"],
                location=self.get("log", s["log_token"])["location"],
            )
            for s in self._tables["scene"]
        ]

    def scene_samples(self, scene_token: str) -> list[str]:
        """The scene's sample tokens in time order, following prev/next from its first sample."""
        scene = self.get("scene", scene_token)
        where = f"{self._path('sample')}: scene {scene_token!r}"
        tokens: list[str] = []
        token, last_time = scene["first_sample_token"], None
        while token:  # strictly increasing timestamps also rule out a loop of next links
            sample = self.get("sample", token)
            if sample["scene_token"] != scene_token:
                raise DataError(f"{where}: sample {token!r} belongs to scene {sample['scene_token']!r}")
            if last_time is not None and sample["timestamp"] <= last_time:
                raise DataError(f"{where}: sample {token!r} is not later than the one before it")
            tokens.append(token)
            last_time, token = sample["timestamp"], sample["next"]
        if tokens[-1] != scene["last_sample_token"] or len(tokens) != scene["nbr_samples"]:
            raise DataError(
                f"{where}: following next links gives {len(tokens)} samples ending at {tokens[-1]!r}; the "
                f"scene says {scene['nbr_samples']} ending at {scene['last_sample_token']!r}"
            )
        return tokens

    def iter_samples(self) -> Iterator[Sample]:
        """Every sample, scene by scene (scene.json order), each scene in time order."""
        for scene in self.scenes():
            for token in self.scene_samples(scene.token):
                yield self.sample(token)

    def sample(self, token: str) -> Sample:
        """The typed key frame; recently used ones come from a cache, so do not mutate them."""
        return self._sample_cached(token)

    def _build_sample(self, token: str) -> Sample:
        record = self.get("sample", token)
        keyframes = self._keyframes_by_sample[token]
        where = f"{self._path('sample_data')}: sample {token!r}"
        missing = [name for name in CAMERA_NAMES if name not in keyframes]
        if missing:
            raise DataError(f"{where} has no key frame for {', '.join(missing)}")
        reference = keyframes.get(LIDAR_CHANNEL, keyframes["CAM_FRONT"])
        T_global_from_ego = _pose_transform(self.get("ego_pose", reference["ego_pose_token"]))
        T_ego_from_global = invert_transform(T_global_from_ego)

        def T_ego_from_sensor(sd: dict) -> np.ndarray:
            T_global_from_sensor_ego = _pose_transform(self.get("ego_pose", sd["ego_pose_token"]))
            T_sensor_ego_from_sensor = _pose_transform(
                self.get("calibrated_sensor", sd["calibrated_sensor_token"])
            )
            return T_ego_from_global @ T_global_from_sensor_ego @ T_sensor_ego_from_sensor

        cameras: dict[str, CameraView] = {}
        for name in CAMERA_NAMES:
            sd = keyframes[name]
            intrinsic = self.get("calibrated_sensor", sd["calibrated_sensor_token"])["camera_intrinsic"]
            if not intrinsic:
                raise DataError(
                    f"{self._path('calibrated_sensor')}: record {sd['calibrated_sensor_token']!r} of {name} "
                    "has no camera_intrinsic"
                )
            if sd["width"] <= 0 or sd["height"] <= 0:
                raise DataError(
                    f"{self._path('sample_data')}: record {sd['token']!r} of {name} has no image size"
                )
            # A principal point outside the image means the intrinsics belong to another image size.
            cx, cy = intrinsic[0][2], intrinsic[1][2]
            if not (0 <= cx <= sd["width"] and 0 <= cy <= sd["height"]):
                raise DataError(
                    f"{self._path('sample_data')}: record {sd['token']!r} of {name}: image size "
                    f"{sd['width']}x{sd['height']} does not fit the principal point ({cx:g}, {cy:g}) of "
                    f"calibrated_sensor {sd['calibrated_sensor_token']!r}"
                )
            cameras[name] = CameraView(
                name=name,
                image_path=self.dataroot / sd["filename"],
                K=np.asarray(intrinsic, dtype=np.float64),
                T_ego_from_cam=T_ego_from_sensor(sd),
                width=sd["width"],
                height=sd["height"],
                sample_data_token=sd["token"],
            )

        lidar = keyframes.get(LIDAR_CHANNEL)
        scene = self.get("scene", record["scene_token"])
        return Sample(
            token=token,
            timestamp=record["timestamp"],
            scene_token=scene["token"],
            scene_name=scene["name"],
            cameras=cameras,
            T_global_from_ego=T_global_from_ego,
            boxes=tuple(
                self._box_in_ego(ann, T_ego_from_global) for ann in self._annotations_by_sample[token]
            ),
            prev_token=record["prev"],
            next_token=record["next"],
            lidar_path=None if lidar is None else self.dataroot / lidar["filename"],
            T_ego_from_lidar=None if lidar is None else T_ego_from_sensor(lidar),
        )

    def _box_in_ego(self, ann_token: str, T_ego_from_global: np.ndarray) -> Box3D:
        ann = self.get("sample_annotation", ann_token)
        instance = self.get("instance", ann["instance_token"])
        R_ego_from_box = T_ego_from_global[:3, :3] @ quat_to_matrix(ann["rotation"])
        width, length, height = ann["size"]
        velocity_global = self.box_velocity(ann_token)  # (3,)
        return Box3D(
            token=ann_token,
            center_ego=transform_points(T_ego_from_global, np.asarray([ann["translation"]]))[0],
            size_lwh=np.array([length, width, height], dtype=np.float64),
            yaw_ego=math.atan2(R_ego_from_box[1, 0], R_ego_from_box[0, 0]),
            category=self.get("category", instance["category_token"])["name"],
            attributes=tuple(self.get("attribute", a)["name"] for a in ann["attribute_tokens"]),
            velocity_ego=(T_ego_from_global[:3, :3] @ velocity_global)[:2],
            instance_token=ann["instance_token"],
            visibility=ann["visibility_token"],
            num_lidar_pts=ann["num_lidar_pts"],
        )

    def box_velocity(self, ann_token: str) -> np.ndarray:
        """(3,) global velocity (m/s) of an annotation, exactly as the devkit's ``box_velocity``."""
        current = self.get("sample_annotation", ann_token)
        has_prev, has_next = current["prev"] != "", current["next"] != ""
        if not has_prev and not has_next:
            return np.full(3, np.nan)
        first = self.get("sample_annotation", current["prev"]) if has_prev else current
        last = self.get("sample_annotation", current["next"]) if has_next else current
        time_diff = 1e-6 * (
            self.get("sample", last["sample_token"])["timestamp"]
            - self.get("sample", first["sample_token"])["timestamp"]
        )
        max_time_diff = MAX_VELOCITY_TIME_DIFF_S * (2 if has_prev and has_next else 1)
        if time_diff > max_time_diff:
            return np.full(3, np.nan)
        if time_diff <= 0:
            raise DataError(
                f"{self._path('sample_annotation')}: record {ann_token!r}: its prev/next annotations are not "
                "ordered in time"
            )
        return (np.asarray(last["translation"]) - np.asarray(first["translation"])) / time_diff


# ---------------------------------------------------------------------------------------------
# Writer


def _finite(values: np.ndarray | list | tuple, n: int, what: str) -> list[float]:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be {n} finite numbers, got {values!r}")
    return [float(x) for x in arr]


def _rigid_parts(T: np.ndarray, what: str) -> tuple[list[float], list[float]]:
    """(4, 4) rigid transform -> (translation [3], rotation quaternion wxyz [4]) as JSON lists."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what} must be a finite (4, 4) matrix")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{what} must be a rigid transform (its rotation is not orthonormal)")
    return [float(x) for x in T[:3, 3]], [float(x) for x in matrix_to_quat(R)]


def _modality(channel: str) -> str:
    for prefix, modality in (("CAM_", "camera"), ("LIDAR_", "lidar"), ("RADAR_", "radar")):
        if channel.startswith(prefix):
            return modality
    raise ValueError(f"unknown sensor channel {channel!r}: expected CAM_*, LIDAR_* or RADAR_*")


def _fileformat(filename: str) -> str:
    """nuScenes' fileformat: "jpg" for images, "pcd" for ``.pcd.bin`` point clouds."""
    if filename.endswith(".pcd.bin"):
        return "pcd"
    suffix = Path(filename).suffix
    if not suffix:
        raise ValueError(f"sensor file {filename!r} has no extension")
    return suffix[1:]


class NuScenesBuilder:
    """Collects the rows of a nuScenes split in memory and writes the 13 tables.

    Tokens are 32-hex md5 digests of (token_seed, table, counter), so the same calls give the same bytes.
    Misuse (unknown tokens, samples out of time order, non-finite numbers) raises ValueError at the call.
    """

    def __init__(self, version: str, token_seed: str) -> None:
        self.version = version
        self._token_seed = token_seed
        self._counters: dict[str, int] = {name: 0 for name in TABLE_NAMES}
        self._tables: dict[str, list[dict]] = {name: [] for name in TABLE_NAMES}
        self._rows: dict[str, dict[str, dict]] = {name: {} for name in TABLE_NAMES}
        self._category_tokens = {
            name: self._add("category", name=name, description=d) for name, d in NUSCENES_CATEGORIES
        }
        self._attribute_tokens = {
            name: self._add("attribute", name=name, description=d) for name, d in NUSCENES_ATTRIBUTES
        }
        for token, level, description in NUSCENES_VISIBILITY:
            self._append("visibility", {"description": description, "token": token, "level": level})
        self._sensor_tokens: dict[str, str] = {}  # channel -> sensor token
        self._last_sample_data: dict[tuple[str, str], str] = {}  # (scene, channel) -> sample_data token
        self._instances: dict[tuple[str, str], str] = {}  # (scene, instance_key) -> instance token
        self._mapped_logs: set[str] = set()

    # -- row bookkeeping

    def _new_token(self, table: str) -> str:
        counter = self._counters[table]
        self._counters[table] = counter + 1
        return hashlib.md5(f"{self._token_seed}/{table}/{counter}".encode()).hexdigest()

    def _append(self, table: str, row: dict) -> str:
        self._tables[table].append(row)
        self._rows[table][row["token"]] = row
        return row["token"]

    def _add(self, table: str, **fields: object) -> str:
        return self._append(table, {"token": self._new_token(table), **fields})

    def _row(self, table: str, token: str) -> dict:
        try:
            return self._rows[table][token]
        except KeyError:
            raise ValueError(f"no {table} with token {token!r} in this builder") from None

    # -- the public API

    def add_log(self, location: str, date_captured: str = "2026-01-01", vehicle: str = "bevlm-sim") -> str:
        n = len(self._tables["log"])
        return self._add(
            "log",
            logfile=f"{vehicle}-{date_captured}-{n:04d}",
            vehicle=vehicle,
            date_captured=date_captured,
            location=location,
        )

    def add_map(self, log_tokens: list[str], filename: str = "") -> str:
        for log_token in log_tokens:
            self._row("log", log_token)
            if log_token in self._mapped_logs:
                raise ValueError(f"log {log_token!r} already has a map (the devkit maps each log to one map)")
        self._mapped_logs.update(log_tokens)
        token = self._new_token("map")
        row = {
            "category": "semantic_prior",
            "token": token,
            "filename": filename,
            "log_tokens": list(log_tokens),
        }
        return self._append("map", row)

    def add_scene(self, name: str, description: str, log_token: str) -> str:
        self._row("log", log_token)
        return self._add(
            "scene",
            log_token=log_token,
            nbr_samples=0,
            first_sample_token="",
            last_sample_token="",
            name=name,
            description=description,
        )

    def add_calibration(self, channel: str, T_ego_from_sensor: np.ndarray, K: np.ndarray | None) -> str:
        modality = _modality(channel)
        if (modality == "camera") != (K is not None):
            raise ValueError(f"{channel}: cameras need intrinsics K and other sensors must have none")
        if channel not in self._sensor_tokens:
            self._sensor_tokens[channel] = self._add("sensor", channel=channel, modality=modality)
        translation, rotation = _rigid_parts(T_ego_from_sensor, f"{channel} T_ego_from_sensor")
        intrinsic: list[list[float]] = []
        if K is not None:
            K_arr = np.asarray(K, dtype=np.float64)
            if K_arr.shape != (3, 3):
                raise ValueError(f"{channel}: K must be (3, 3), got {K_arr.shape}")
            intrinsic = [_finite(row, 3, f"{channel} K row") for row in K_arr]
        return self._add(
            "calibrated_sensor",
            sensor_token=self._sensor_tokens[channel],
            translation=translation,
            rotation=rotation,
            camera_intrinsic=intrinsic,
        )

    def add_sample(
        self,
        scene_token: str,
        timestamp_us: int,
        T_global_from_ego: np.ndarray,
        files: dict[str, tuple[str, str, int, int]],
    ) -> str:
        """``files``: channel -> (filename relative to dataroot, calibrated_sensor token, width, height);
        width = height = 0 for LIDAR_TOP. Writes one ego pose and one key-frame sample_data per channel."""
        scene = self._row("scene", scene_token)
        timestamp_us = int(timestamp_us)
        prev_token = scene["last_sample_token"]
        if prev_token and timestamp_us <= self._row("sample", prev_token)["timestamp"]:
            raise ValueError(
                f"scene {scene['name']!r}: sample at {timestamp_us} us is not after the previous one"
            )
        translation, rotation = _rigid_parts(T_global_from_ego, "T_global_from_ego")
        for channel, (_, cs_token, _, _) in files.items():
            sensor = self._row("sensor", self._row("calibrated_sensor", cs_token)["sensor_token"])
            if sensor["channel"] != channel:
                raise ValueError(
                    f"calibrated_sensor {cs_token!r} is {sensor['channel']}, given for {channel}"
                )

        token = self._add("sample", timestamp=timestamp_us, prev=prev_token, next="", scene_token=scene_token)
        if prev_token:
            self._row("sample", prev_token)["next"] = token
        else:
            scene["first_sample_token"] = token
        scene["last_sample_token"] = token
        scene["nbr_samples"] += 1

        for channel, (filename, cs_token, width, height) in files.items():
            # nuScenes gives every sample_data its own ego pose (each sensor fires at its own time).
            pose_token = self._add(
                "ego_pose", timestamp=timestamp_us, rotation=rotation, translation=translation
            )
            prev_sd = self._last_sample_data.get((scene_token, channel), "")
            sd_token = self._add(
                "sample_data",
                sample_token=token,
                ego_pose_token=pose_token,
                calibrated_sensor_token=cs_token,
                timestamp=timestamp_us,
                fileformat=_fileformat(filename),
                is_key_frame=True,
                height=int(height),
                width=int(width),
                filename=filename,
                prev=prev_sd,
                next="",
            )
            if prev_sd:
                self._row("sample_data", prev_sd)["next"] = sd_token
            self._last_sample_data[(scene_token, channel)] = sd_token
        return token

    def add_annotation(
        self,
        sample_token: str,
        instance_key: str,
        category: str,
        center_global: np.ndarray | tuple[float, float, float],
        size_lwh: np.ndarray | tuple[float, float, float],
        yaw_global: float,
        attributes: tuple[str, ...],
        visibility: int,
        num_lidar_pts: int,
    ) -> str:
        """One box. Instances are keyed by (scene, instance_key), as nuScenes does not track across scenes;
        annotations of one instance must be added in time order."""
        sample = self._row("sample", sample_token)
        if category not in self._category_tokens:
            raise ValueError(f"unknown nuScenes category {category!r}")
        unknown = [a for a in attributes if a not in self._attribute_tokens]
        if unknown:
            raise ValueError(f"unknown nuScenes attributes {unknown}")
        if visibility not in (1, 2, 3, 4):
            raise ValueError(f"visibility must be a nuScenes level 1..4, got {visibility!r}")
        if int(num_lidar_pts) < 0:
            raise ValueError(f"num_lidar_pts must be >= 0, got {num_lidar_pts}")
        translation = _finite(center_global, 3, "center_global")
        length, width, height = _finite(size_lwh, 3, "size_lwh")
        if min(length, width, height) <= 0:
            raise ValueError(f"size_lwh must be positive, got {size_lwh!r}")
        rotation = [float(x) for x in yaw_to_quat(_finite([yaw_global], 1, "yaw_global")[0])]

        key = (sample["scene_token"], instance_key)
        instance_token = self._instances.get(key)
        if instance_token is None:
            instance_token = self._add(
                "instance",
                category_token=self._category_tokens[category],
                nbr_annotations=0,
                first_annotation_token="",
                last_annotation_token="",
            )
            self._instances[key] = instance_token
        instance = self._row("instance", instance_token)
        if instance["category_token"] != self._category_tokens[category]:
            raise ValueError(f"instance {instance_key!r} changed category to {category!r}")
        prev_token = instance["last_annotation_token"]
        if prev_token:
            prev_sample = self._row("sample", self._row("sample_annotation", prev_token)["sample_token"])
            if prev_sample["timestamp"] >= sample["timestamp"]:
                raise ValueError(f"instance {instance_key!r}: annotations must be added in time order")

        token = self._add(
            "sample_annotation",
            sample_token=sample_token,
            instance_token=instance_token,
            visibility_token=str(visibility),
            attribute_tokens=[self._attribute_tokens[a] for a in attributes],
            translation=translation,
            size=[width, length, height],  # nuScenes stores (w, l, h)
            rotation=rotation,
            prev=prev_token,
            next="",
            num_lidar_pts=int(num_lidar_pts),
            num_radar_pts=0,
        )
        if prev_token:
            self._row("sample_annotation", prev_token)["next"] = token
        else:
            instance["first_annotation_token"] = token
        instance["last_annotation_token"] = token
        instance["nbr_annotations"] += 1
        return token

    def write(self, dataroot: Path) -> Path:
        """Write ``<dataroot>/<version>/<table>.json`` (each atomically) and return that folder."""
        if not self._tables["scene"]:
            raise ValueError("nothing to write: add a log, a map, a scene and its samples first")
        unmapped = [log["token"] for log in self._tables["log"] if log["token"] not in self._mapped_logs]
        if unmapped:
            raise ValueError(f"logs without a map (add_map them; the devkit needs one per log): {unmapped}")
        empty = [s["name"] for s in self._tables["scene"] if s["nbr_samples"] == 0]
        if empty:
            raise ValueError(f"scenes without samples: {empty}")
        out_dir = Path(dataroot) / self.version
        out_dir.mkdir(parents=True, exist_ok=True)
        for name in TABLE_NAMES:
            text = json.dumps(self._tables[name], indent=0, allow_nan=False)
            atomic_write_text(out_dir / f"{name}.json", text)
        return out_dir

"""Property-based bad input for the data readers: nuScenes tables, images and LIDAR, DriveLM, Ego3D.

Every generated input must give a ``DataError`` whose message names the file and the record or field,
or a result that is safe to use (finite poses and boxes, images of the calibrated size), and never
another exception. Reading must not change anything on disk. nuScenes cases mutate one file of a copy
of a small valid split and restore it afterwards; DriveLM and Ego3D cases mutate documents in memory,
with files only where the reader's byte handling is under test.

Generated cases (``max_examples``, derandomized so CI sees the same inputs): nuScenes 300 + 120 + 120 +
80 + 60 + 40 + 30 + 30, DriveLM 250 + 150 + 100 + 60 + 80, Ego3D 200 + 60 + 60: 1,740 in all.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import currently_in_test_context, event, given, settings
from hypothesis import strategies as st

from model.data.drivelm import (
    DriveLMFile,
    KeyFrame,
    ObjectInfo,
    QAItem,
    SceneQA,
    format_tag,
    iter_qa,
    load_drivelm,
    parse_drivelm,
    parse_tag,
    parse_tags,
    resolve_image_path,
    save_drivelm,
    stats,
    to_json,
)
from model.data.ego3d import item_from_json, item_to_json, load_ego3d, save_ego3d
from model.data.geometry import make_transform, rot_z, transform_points
from model.data.nuscenes import TABLE_NAMES, NuScenes, NuScenesBuilder
from model.data.rig import LIDAR_MOUNT_EGO, make_rig
from model.data.sample import CAMERA_NAMES, DataError, Sample

VERSION = "v1.0-fuzz"
RIG_SCALE = 0.05  # 80x45 images: decoding twelve of them per case stays in the milliseconds


def fuzz_settings(max_examples: int) -> settings:
    """Reproducible in CI (derandomized, no example database written into the repository)."""
    return settings(max_examples=max_examples, deadline=None, derandomize=True, database=None)


def tree_digest(root: Path) -> dict[str, str]:
    """Path -> sha256 of each file (or "<dir>") under root: equal before and after reading proves the
    reader wrote, moved and deleted nothing."""
    digest = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs:
            digest[os.path.join(folder, name)] = "<dir>"
        for name in files:
            with open(os.path.join(folder, name), "rb") as f:
                digest[os.path.join(folder, name)] = hashlib.file_digest(f, "sha256").hexdigest()
    return digest


# ---------------------------------------------------------------------------------------------
# JSON values that readers meet in broken files

_SPECIAL_NUMBERS = (10**400, -(10**400), 2**63, -(2**63) - 1, 1e300, -1e300, 1e10, 0, -1, 0.0, -0.0)
NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from(_SPECIAL_NUMBERS),
)
# Lone surrogates ("\ud800" escapes in a file), line and paragraph separators, control characters.
_ODD_TEXT = st.text(st.characters(categories=["Cs", "Zl", "Zp", "Cc"]), min_size=1, max_size=3)
TEXT = st.one_of(st.text(max_size=6), _ODD_TEXT)
JSON_SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, TEXT)
JSON_VALUES = st.recursive(
    JSON_SCALARS,
    lambda children: st.lists(children, max_size=4) | st.dictionaries(TEXT, children, max_size=3),
    max_leaves=8,
)
# Field-shaped values: vectors of 3 or 4 numbers and 3x3 matrices with NaN, inf and huge entries.
NUMBER_LISTS = st.integers(0, 5).flatmap(lambda n: st.lists(NUMBERS, min_size=n, max_size=n))
MATRICES = st.lists(st.lists(NUMBERS, min_size=3, max_size=3), min_size=3, max_size=3)
FIELD_VALUES = st.one_of(JSON_VALUES, NUMBER_LISTS, MATRICES)


def same_json(a: Any, b: Any) -> bool:
    """JSON equality where NaN equals NaN and an integer equals the float it was read as."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_json(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same_json(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, int | float) and isinstance(b, int | float):
        return a == b or float(a) == float(b)
    return type(a) is type(b) and a == b


def as_in_a_file(value: Any) -> Any:
    """``value`` as a JSON file can hold it: a Python string may hold a surrogate pair as two code
    units, which JSON's "\\ud800\\udc00" escapes read back as the one character they spell."""
    return json.loads(json.dumps(value))


def corrupt_bytes(data: bytes, draw: st.DrawFn) -> bytes:
    """A truncated file, one with bytes that are not UTF-8, an integer over Python's 4300-digit limit,
    JSON nested beyond the recursion limit, or random bytes."""
    kind = draw(st.sampled_from(["truncate", "not_utf8", "huge_int", "deep", "random"]))
    at = draw(st.integers(0, len(data)))
    if kind == "truncate":
        return data[: min(at, len(data) - 1)]
    if kind == "not_utf8":
        return data[:at] + draw(st.sampled_from([b"\xff", b"\xc3", b"\xed\xa0\x80", b"\x80\x80"])) + data[at:]
    if kind == "huge_int":
        return b'[{"token": ' + b"9" * 5000 + b"}]"
    if kind == "deep":
        return b"[" * 100_000
    return draw(st.binary(max_size=64))


# ---------------------------------------------------------------------------------------------
# nuScenes: a small valid split, copied once; each case edits one file of the copy and restores it


@dataclass(frozen=True)
class Split:
    pristine: Path  # the dataroot as written; never edited
    work: Path  # the copy the cases edit
    tables: dict[str, list[dict]]  # pristine rows
    sample_tokens: tuple[str, ...]
    image_size: tuple[int, int]  # (width, height) of every camera

    def __repr__(self) -> str:  # hypothesis prints the fixtures of a failing case
        return f"Split(work={self.work})"


def write_split(dataroot: Path) -> None:
    """One scene, two samples 0.5 s apart with six cameras and LIDAR; a car in both, a pedestrian once."""
    rig = make_rig(RIG_SCALE)
    builder = NuScenesBuilder(VERSION, "fuzz")
    log = builder.add_log("boston-seaport")
    builder.add_map([log])
    calib = {name: builder.add_calibration(name, cam.T_ego_from_cam, cam.K) for name, cam in rig.items()}
    lidar_calib = builder.add_calibration("LIDAR_TOP", make_transform(np.eye(3), LIDAR_MOUNT_EGO), None)
    image = np.full((rig["CAM_FRONT"].height, rig["CAM_FRONT"].width, 3), 120, np.uint8)
    points = np.array([[1, 2, 3, 0.5, 0], [-4, 0, 0.5, 0.25, 7]], np.float32)  # (N, 5)
    scene = builder.add_scene("scene-0001", "A car ahead", log)
    for k in range(2):
        files = {}
        for name, cam in rig.items():
            rel = f"samples/{name}/s{k}.jpg"
            (dataroot / rel).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(dataroot / rel), image)
            files[name] = (rel, calib[name], cam.width, cam.height)
        rel = f"samples/LIDAR_TOP/s{k}.pcd.bin"
        (dataroot / rel).parent.mkdir(parents=True, exist_ok=True)
        points.tofile(dataroot / rel)
        files["LIDAR_TOP"] = (rel, lidar_calib, 0, 0)
        T_global_from_ego = make_transform(rot_z(0.3 + 0.1 * k), (100.0 + 2.5 * k, 50.0, 0.2))
        sample = builder.add_sample(scene, 1_000_000 + 500_000 * k, T_global_from_ego, files)
        car_global = transform_points(T_global_from_ego, np.array([[12.0, -3.0, 0.8]]))[0]
        builder.add_annotation(
            sample, "car", "vehicle.car", car_global, (4.5, 1.9, 1.6), 0.5, ("vehicle.moving",), 4, 50
        )
        if k == 0:
            builder.add_annotation(
                sample, "ped", "human.pedestrian.adult", (95.0, 48.0, 0.9), (0.7, 0.6, 1.8), -1.0,
                ("pedestrian.standing",), 2, 7,
            )  # fmt: skip
    builder.write(dataroot)


@pytest.fixture(scope="module")
def split(tmp_path_factory: pytest.TempPathFactory) -> Split:
    pristine = tmp_path_factory.mktemp("nuscenes_pristine")
    write_split(pristine)
    work = tmp_path_factory.mktemp("nuscenes_work") / "root"
    shutil.copytree(pristine, work)
    tables = {name: json.loads((pristine / VERSION / f"{name}.json").read_text()) for name in TABLE_NAMES}
    rig = make_rig(RIG_SCALE)
    return Split(
        pristine=pristine,
        work=work,
        tables=tables,
        sample_tokens=tuple(row["token"] for row in tables["sample"]),
        image_size=(rig["CAM_FRONT"].width, rig["CAM_FRONT"].height),
    )


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder for the DriveLM and Ego3D cases' files, overwritten case by case."""
    return tmp_path_factory.mktemp("scratch")


def table_rel(table: str) -> str:
    return f"{VERSION}/{table}.json"


def put(split: Split, rel: str, content: bytes | list | None) -> None:
    """Replace ``rel`` in the work copy: bytes, JSON rows (NaN and Infinity written as JSON's readers
    accept them), or None to delete it."""
    path = split.work / rel
    path.unlink()
    if isinstance(content, list):
        path.write_text(json.dumps(content, indent=0))
    elif content is not None:
        path.write_bytes(content)


def restore(split: Split, rel: str) -> None:
    """Put back the pristine ``rel``, whatever a case left there (a file, a folder, nothing)."""
    path = split.work / rel
    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)
    shutil.copy2(split.pristine / rel, path)


def assert_rigid(T: np.ndarray) -> None:
    assert T.shape == (4, 4) and np.isfinite(T).all()
    R = T[:3, :3]
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-6 and np.linalg.det(R) > 0


def assert_sane(sample: Sample) -> None:
    """What every consumer of a Sample relies on."""
    assert isinstance(sample.timestamp, int) and abs(sample.timestamp) < 2**63
    assert_rigid(sample.T_global_from_ego)
    assert list(sample.cameras) == list(CAMERA_NAMES)
    for cam in sample.cameras.values():
        assert_rigid(cam.T_ego_from_cam)
        assert cam.K.shape == (3, 3) and np.all(np.isfinite(cam.K))
        assert cam.K[0, 0] > 0 and cam.K[1, 1] > 0 and np.array_equal(cam.K[2], [0, 0, 1])
        assert cam.width > 0 and cam.height > 0
        assert 0 <= cam.K[0, 2] <= cam.width and 0 <= cam.K[1, 2] <= cam.height
    if sample.T_ego_from_lidar is not None:
        assert_rigid(sample.T_ego_from_lidar)
    for box in sample.boxes:
        assert box.center_ego.shape == (3,) and np.all(np.isfinite(box.center_ego))
        assert box.size_lwh.shape == (3,) and np.all(np.isfinite(box.size_lwh)) and np.all(box.size_lwh > 0)
        assert math.isfinite(box.yaw_ego)
        assert box.velocity_ego.shape == (2,)
        # NaN (both) is "unknown"; anything else must be a finite velocity, never inf.
        assert np.all(np.isnan(box.velocity_ego)) or np.all(np.isfinite(box.velocity_ego))


def read_split(split: Split) -> None:
    """All a consumer reads: every scene's samples, each sample token of the original table, every
    camera image and the LIDAR sweep; each result checked with ``assert_sane``."""
    nusc = NuScenes(split.work, VERSION)
    tokens = [t for scene in nusc.scenes() for t in nusc.scene_samples(scene.token)]
    for token in dict.fromkeys((*tokens, *split.sample_tokens)):
        sample = nusc.sample(token)
        assert_sane(sample)
        for cam in sample.camera_list():
            image = cam.load_image()
            assert image.shape == (cam.height, cam.width, 3) and image.dtype == np.uint8
        points = sample.load_lidar_ego()
        assert points is None or (points.ndim == 2 and points.shape[1] == 4 and points.dtype == np.float32)


# After the file, what in it is wrong: a record, a sample or scene of the tables, or the file as a whole.
_TABLE_PLACE_RE = re.compile(
    r"/(\w+)\.json: (record |sample '|scene '|token '|no record with token|malformed JSON at line \d+|"
    r"unreadable JSON|JSON nested too deeply|not UTF-8|must hold a JSON list|nuScenes table is missing)"
)
_SENSOR_FILE_RE = re.compile(
    r"/\S+: (image file is missing|not a readable image|image is \d+x\d+, calibration says|"
    r"LIDAR file is missing|size is not a multiple)"
)


def assert_names_place(message: str, split: Split) -> None:
    """The message names a file of the split, then the record, field or part of it that is wrong."""
    assert str(split.work) in message, message
    assert _TABLE_PLACE_RE.search(message) or _SENSOR_FILE_RE.search(message), message


def check_read(split: Split, expect: str | None = None) -> DataError | None:
    """Read everything; a DataError must name the place (and contain ``expect`` when given); nothing
    on disk may change. Any other exception fails the test."""
    before = tree_digest(split.work)
    error = None
    try:
        read_split(split)
    except DataError as e:
        assert_names_place(str(e), split)
        error = e
    assert tree_digest(split.work) == before
    if currently_in_test_context():  # the mix, in pytest --hypothesis-show-statistics
        event("refused" if error else "read")
    if expect is not None:
        assert error is not None and expect in str(error), f"expected {expect!r}, got {error!r}"
    return error


def test_valid_split_reads(split: Split) -> None:
    assert check_read(split) is None
    nusc = NuScenes(split.work, VERSION)
    samples = [nusc.sample(token) for token in split.sample_tokens]
    assert [len(s.boxes) for s in samples] == [2, 1]  # what assert_sane checks is there to check
    assert all(
        np.all(np.isfinite(b.velocity_ego)) for s in samples for b in s.boxes if b.category == "vehicle.car"
    )


@st.composite
def table_edits(draw: st.DrawFn, tables: dict[str, list[dict]]) -> tuple[str, list]:
    """One table with one record edited: a field replaced, removed or added, the record removed,
    duplicated or replaced by a non-object."""
    table = draw(st.sampled_from(TABLE_NAMES))
    rows = copy.deepcopy(tables[table])
    i = draw(st.integers(0, len(rows) - 1))
    kind = draw(
        st.sampled_from(["replace", "replace", "replace", "drop_field", "add_field", "drop", "dup", "junk"])
    )
    field = draw(st.sampled_from(sorted(rows[i])))
    if kind == "replace":
        rows[i][field] = draw(FIELD_VALUES)
    elif kind == "drop_field":
        del rows[i][field]
    elif kind == "add_field":
        rows[i][draw(TEXT)] = draw(JSON_VALUES)
    elif kind == "drop":
        del rows[i]
    elif kind == "dup":
        rows.insert(draw(st.integers(0, len(rows))), copy.deepcopy(rows[i]))
    else:
        rows[i] = draw(JSON_SCALARS | st.lists(JSON_SCALARS, max_size=3))
    return table, rows


@fuzz_settings(300)
@given(data=st.data())
def test_table_edits_give_a_named_error_or_a_sane_split(split: Split, data: st.DataObject) -> None:
    table, rows = data.draw(table_edits(split.tables))
    put(split, table_rel(table), rows)
    try:
        check_read(split)
    finally:
        restore(split, table_rel(table))


# (table, field) of box and pose numbers, and a predicate for the values the reader must accept.
_POSE_FIELDS = (
    ("ego_pose", "translation"),
    ("ego_pose", "rotation"),
    ("calibrated_sensor", "translation"),
    ("calibrated_sensor", "rotation"),
    ("sample_annotation", "translation"),
    ("sample_annotation", "size"),
    ("sample_annotation", "rotation"),
)


def _finite(x: int | float) -> bool:
    """The oracle's own test (not the reader's helper): finite as a float, huge integers not."""
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def _acceptable(field: str, vector: list) -> bool:
    """The spec of a good value: finite, positions within 1e9 m, sizes positive, unit quaternions."""
    if not all(_finite(x) for x in vector):
        return False
    if field == "translation":
        return max(abs(x) for x in vector) <= 1e9
    if field == "size":
        return all(0 < x <= 1e9 for x in vector)
    return abs(math.hypot(*vector) - 1.0) <= 1e-3


@fuzz_settings(120)
@given(data=st.data())
def test_nan_inf_and_huge_box_and_pose_numbers(split: Split, data: st.DataObject) -> None:
    table, field = data.draw(st.sampled_from(_POSE_FIELDS))
    rows = copy.deepcopy(split.tables[table])
    i = data.draw(st.integers(0, len(rows) - 1))
    vector = rows[i][field]
    vector[data.draw(st.integers(0, len(vector) - 1))] = data.draw(NUMBERS)
    put(split, table_rel(table), rows)
    try:
        error = check_read(split)
    finally:
        restore(split, table_rel(table))
    if _acceptable(field, vector):
        assert error is None, error
    else:
        assert error is not None, f"{table}.{field} = {vector!r} was accepted"
        assert f"{table}.json: record '{rows[i]['token']}': field '{field}'" in str(error)


# Fields holding tokens of another table: (table, field, referenced table, "" allowed).
_REFERENCE_FIELDS = (
    ("calibrated_sensor", "sensor_token", "sensor", False),
    ("instance", "category_token", "category", False),
    ("instance", "first_annotation_token", "sample_annotation", False),
    ("map", "log_tokens", "log", False),
    ("sample", "scene_token", "scene", False),
    ("sample", "next", "sample", True),
    ("sample_annotation", "sample_token", "sample", False),
    ("sample_annotation", "instance_token", "instance", False),
    ("sample_annotation", "attribute_tokens", "attribute", False),
    ("sample_annotation", "prev", "sample_annotation", True),
    ("sample_data", "sample_token", "sample", False),
    ("sample_data", "ego_pose_token", "ego_pose", False),
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor", False),
    ("scene", "log_token", "log", False),
    ("scene", "first_sample_token", "sample", False),
)


@fuzz_settings(120)
@given(data=st.data())
def test_dangling_and_relinked_tokens(split: Split, data: st.DataObject) -> None:
    """A token field pointing nowhere names the record, the field and the token; one pointing at another
    valid record gives a sane split or a named error."""
    table, field, target, empty_ok = data.draw(st.sampled_from(_REFERENCE_FIELDS))
    rows = copy.deepcopy(split.tables[table])
    i = data.draw(st.integers(0, len(rows) - 1))
    other_tokens = [r["token"] for name in TABLE_NAMES if name != target for r in split.tables[name]]
    value = data.draw(
        st.one_of(
            st.sampled_from([r["token"] for r in split.tables[target]]),
            st.sampled_from(other_tokens),  # a token of the wrong table
            st.text(alphabet="0123456789abcdef", min_size=32, max_size=32),
            TEXT.map(as_in_a_file),
        )
    )
    rows[i][field] = [value] if isinstance(rows[i][field], list) else value
    put(split, table_rel(table), rows)
    try:
        error = check_read(split)
    finally:
        restore(split, table_rel(table))
    known = {r["token"] for r in split.tables[target]}
    if value not in known and not (value == "" and empty_ok):
        assert error is not None
        assert (
            f"{table}.json: record '{rows[i]['token']}': field '{field}' refers to unknown {target} token "
            f"{value!r}" in str(error)
        )


def _is_json_list(content: bytes) -> bool:
    try:
        return isinstance(json.loads(content), list)
    except (ValueError, RecursionError):
        return False


@fuzz_settings(80)
@given(data=st.data())
def test_missing_truncated_and_undecodable_tables(split: Split, data: st.DataObject) -> None:
    table = data.draw(st.sampled_from(TABLE_NAMES))
    rel = table_rel(table)
    kind = data.draw(st.sampled_from(["missing", "folder", "bytes", "bytes", "bytes", "not_a_list"]))
    content = None
    if kind == "not_a_list":
        content = json.dumps(data.draw(JSON_SCALARS | st.dictionaries(TEXT, JSON_SCALARS))).encode()
    elif kind == "bytes":
        content = corrupt_bytes((split.pristine / rel).read_bytes(), data.draw)
    put(split, rel, content)
    if kind == "folder":
        (split.work / rel).mkdir()
    try:
        error = check_read(split)
    finally:
        restore(split, rel)
    # Random bytes may spell a valid list (b"[]"): an empty table that nothing needs reads fine.
    if content is None or not _is_json_list(content):
        assert error is not None and f"{table}.json: " in str(error)


def _encoded_image(width: int, height: int, ext: str, gray: bool) -> bytes:
    shape = (height, width) if gray else (height, width, 3)
    ok, buf = cv2.imencode(ext, np.full(shape, 77, np.uint8))
    assert ok
    return buf.tobytes()


@fuzz_settings(60)
@given(data=st.data())
def test_missing_broken_and_wrong_size_images(split: Split, data: st.DataObject) -> None:
    camera = data.draw(st.sampled_from(CAMERA_NAMES))
    rel = f"samples/{camera}/s{data.draw(st.integers(0, 1))}.jpg"
    width, height = split.image_size
    kind = data.draw(st.sampled_from(["missing", "folder", "random", "truncated", "resized", "resized"]))
    expect = None
    if kind in ("missing", "folder"):
        put(split, rel, None)
        if kind == "folder":
            (split.work / rel).mkdir()
        expect = f"{split.work / rel}: image file is missing"
    elif kind == "random":
        put(split, rel, data.draw(st.binary(max_size=256)))
        expect = f"{split.work / rel}: not a readable image"
    elif kind == "truncated":
        original = (split.pristine / rel).read_bytes()
        put(split, rel, original[: data.draw(st.integers(0, len(original) - 1))])
    else:
        w, h = data.draw(st.integers(1, 120)), data.draw(st.integers(1, 120))
        ext, gray = data.draw(st.sampled_from([".png", ".jpg"])), data.draw(st.booleans())
        put(split, rel, _encoded_image(w, h, ext, gray))
        if (w, h) != (width, height):
            expect = f"{split.work / rel}: image is {w}x{h}, calibration says {width}x{height}"
    try:
        error = check_read(split, expect)
    finally:
        restore(split, rel)
    if kind == "truncated" and error is not None:  # a JPEG cut late still decodes (grey below the cut)
        assert f"{split.work / rel}: not a readable image" in str(error)


@fuzz_settings(40)
@given(data=st.data())
def test_image_size_that_does_not_fit_the_intrinsics(split: Split, data: st.DataObject) -> None:
    """sample_data's width x height against the calibrated principal point and the real image."""
    rows = copy.deepcopy(split.tables["sample_data"])
    cameras = [i for i, r in enumerate(rows) if r["width"] > 0]
    i = data.draw(st.sampled_from(cameras))
    width = data.draw(st.integers(-3, 200) | st.sampled_from([2**63, 10**30]))
    height = data.draw(st.integers(-3, 200) | st.sampled_from([2**63, 10**30]))
    rows[i]["width"], rows[i]["height"] = width, height
    put(split, table_rel("sample_data"), rows)
    try:
        error = check_read(split)
    finally:
        restore(split, table_rel("sample_data"))
    real_w, real_h = split.image_size  # the principal point is the image centre
    where = f"sample_data.json: record '{rows[i]['token']}'"
    if not (0 <= width < 2**63 and 0 <= height < 2**63):
        assert error is not None and where in str(error)
    elif width == 0 or height == 0:
        assert error is not None and f"{where} of " in str(error) and "has no image size" in str(error)
    elif width < real_w / 2 or height < real_h / 2:
        assert error is not None and where in str(error) and "does not fit the principal point" in str(error)
    elif (width, height) != (real_w, real_h):
        assert error is not None and f"calibration says {width}x{height}" in str(error)
    else:
        assert error is None


@fuzz_settings(30)
@given(data=st.data())
def test_sensor_file_paths_stay_inside_the_dataroot(split: Split, data: st.DataObject) -> None:
    """A filename that is absolute, climbs out with ".." or names a folder is refused, naming the record,
    before any file is opened."""
    rows = copy.deepcopy(split.tables["sample_data"])
    i = data.draw(st.integers(0, len(rows) - 1))
    outside = str(split.pristine / rows[i]["filename"])  # a real file of the same kind, outside the root
    parts = data.draw(
        st.lists(st.sampled_from(["..", ".", "samples", "CAM_FRONT", "x.jpg", "\\..", ""]), max_size=4)
    )
    filename = data.draw(
        st.sampled_from([outside, "/" + rows[i]["filename"], "../" + rows[i]["filename"], "", "a\x00b"])
        | st.just("/".join(parts))
    )
    rows[i]["filename"] = filename
    put(split, table_rel("sample_data"), rows)
    try:
        error = check_read(split)
    finally:
        restore(split, table_rel("sample_data"))
    parts = re.split(r"[/\\]", filename)
    if "\x00" in filename or any(part in ("", ".", "..") for part in parts):  # absolute, climbing, a folder
        assert error is not None
        where = f"sample_data.json: record '{rows[i]['token']}': field 'filename' must be a path relative"
        assert where in str(error), error


@fuzz_settings(30)
@given(data=st.data())
def test_truncated_and_random_lidar_files(split: Split, data: st.DataObject) -> None:
    rel = f"samples/LIDAR_TOP/s{data.draw(st.integers(0, 1))}.pcd.bin"
    original = (split.pristine / rel).read_bytes()
    content = data.draw(
        st.one_of(st.integers(0, len(original)).map(lambda n: original[:n]), st.binary(max_size=100))
    )
    put(split, rel, content)
    try:
        error = check_read(split)
    finally:
        restore(split, rel)
    if len(content) % 20:  # not whole (x, y, z, intensity, ring) float32 rows
        assert error is not None and f"{split.work / rel}: size is not a multiple" in str(error)
    else:
        assert error is None


# ---------------------------------------------------------------------------------------------
# DriveLM


SOURCE = "fuzz_drivelm.json"


def drivelm_document() -> dict:
    """A valid file: one scene, two key frames with two key objects and one QA per category."""
    frames = {}
    for f in range(2):
        objects = {
            f"<c{k + 1},{camera},{100.5 * (k + 1)},{40.0 + f}>": ObjectInfo(
                category="Vehicle",
                status="Moving",
                visual_description="Red car.",
                bbox_2d=(1.0, 2.0, 30.5, 40.0),
            )
            for k, camera in enumerate(("CAM_FRONT", "CAM_BACK_LEFT"))
        }
        tags = " and ".join(objects)
        qa = {
            category: (QAItem(question=f"What about {tags}?", answer=f"{category} of {tags}."),)
            for category in ("perception", "prediction", "planning", "behavior")
        }
        paths = {camera: f"../nuscenes/samples/{camera}/f{f}.jpg" for camera in CAMERA_NAMES}
        frames[f"{f:032x}"] = KeyFrame(key_object_infos=objects, qa=qa, image_paths=paths)
    scene = SceneQA(scene_description="The ego car follows a red car.", key_frames=frames)
    return to_json(DriveLMFile(scenes={"a" * 32: scene}))


DRIVELM_DOC = drivelm_document()


def json_nodes(value: Any, path: tuple = ()) -> Iterator[tuple]:
    """The path (keys and list indices) of every node below the top level."""
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, child in items:
        yield (*path, key)
        yield from json_nodes(child, (*path, key))


DRIVELM_PATHS = tuple(json_nodes(DRIVELM_DOC))


def tag_texts() -> st.SearchStrategy[str]:
    """``<cN,CAM,x,y>`` with each part valid or broken, and whole-tag breakage."""
    index = st.one_of(
        st.integers(-2, 10**6).map(str),
        st.sampled_from(["", "01", "1.0", "\uff11", "\u0661", "1e3", " 1", "9" * 30]),
    )
    camera = st.one_of(
        st.sampled_from(CAMERA_NAMES),
        st.sampled_from(["CAM_FRONT ", "cam_front", "CAM_", "CAM_FRONT_CENTER", "LIDAR_TOP", ""]),
        st.text(max_size=6),
    )
    number = st.one_of(
        st.floats(-5000, 5000).map(lambda v: f"{v:.1f}"),
        st.integers(-1000, 1000).map(str),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        st.sampled_from(
            ["1" * 400, "-" + "9" * 400 + ".5", ".5", "5.", "+1.0", "--1", "1.2.3", "", "\u0661"]
        ),
    )
    parts = st.tuples(index, camera, number, number)
    return st.one_of(
        parts.map(lambda p: f"<c{p[0]},{p[1]},{p[2]},{p[3]}>"),
        st.tuples(parts, st.sampled_from(["drop", "extra", "space", "open", "close", "C"])).map(_break_tag),
    )


def _break_tag(arg: tuple[tuple[str, str, str, str], str]) -> str:
    (i, cam, x, y), how = arg
    return {
        "drop": f"<c{i},{cam},{x}>",
        "extra": f"<c{i},{cam},{x},{y},{y}>",
        "space": f"<c{i}, {cam}, {x}, {y}>",
        "open": f"c{i},{cam},{x},{y}>",
        "close": f"<c{i},{cam},{x},{y}",
        "C": f"<C{i},{cam},{x},{y}>",
    }[how]


_TAG_SPEC = re.compile(r"<c([0-9]+),([A-Z_]+),(-?[0-9]+(?:\.[0-9]+)?),(-?[0-9]+(?:\.[0-9]+)?)>")


def tag_is_valid(text: str) -> bool:
    """The format: index >= 1, one of the six cameras, ASCII decimals that are finite as floats."""
    m = _TAG_SPEC.fullmatch(text)
    return (
        m is not None
        and int(m.group(1)) >= 1
        and m.group(2) in CAMERA_NAMES
        and all(math.isfinite(float(m.group(k))) for k in (3, 4))
    )


@fuzz_settings(150)
@given(text=tag_texts())
def test_object_tags_parse_exactly_the_format(text: str) -> None:
    if not tag_is_valid(text):
        with pytest.raises(DataError, match=re.escape(repr(text))):
            parse_tag(text)
        return
    tag = parse_tag(text)
    i, camera, x, y = text[2:-1].split(",")
    assert (tag.index, tag.camera, tag.x, tag.y) == (int(i), camera, float(x), float(y))
    again = parse_tag(str(tag))  # written back with one decimal, as the released files
    assert (again.index, again.camera) == (tag.index, tag.camera)
    assert math.isclose(again.x, tag.x, rel_tol=1e-9, abs_tol=0.051)
    assert math.isclose(again.y, tag.y, rel_tol=1e-9, abs_tol=0.051)
    assert str(again) == str(tag) == format_tag(tag.index, tag.camera, tag.x, tag.y)


@fuzz_settings(100)
@given(tags=st.lists(tag_texts(), min_size=1, max_size=3), filler=TEXT)
def test_tags_in_questions_and_as_key_object_names(tags: list[str], filler: str) -> None:
    question = filler.join(["Where is ", *tags, "?"])
    if all(tag_is_valid(t) for t in tags) and "<" not in filler and ">" not in filler:
        assert parse_tags(question) == [parse_tag(t) for t in tags]
    else:
        try:
            found = parse_tags(question)
        except DataError as e:
            assert "object tag" in str(e)
        else:
            assert all(t.index >= 1 and math.isfinite(t.x) and math.isfinite(t.y) for t in found)
    # As the names of key objects, a malformed one is located in the file.
    document = copy.deepcopy(DRIVELM_DOC)
    frame = document["a" * 32]["key_frames"][f"{0:032x}"]
    info = next(iter(frame["key_object_infos"].values()))
    frame["key_object_infos"] = {tag: info for tag in tags}
    if all(tag_is_valid(t) for t in tags):
        parsed = parse_drivelm(document, SOURCE)
        assert parsed.scenes["a" * 32].key_frames[f"{0:032x}"].tags() == [
            parse_tag(t) for t in dict.fromkeys(tags)
        ]
    else:
        with pytest.raises(DataError) as raised:
            parse_drivelm(document, SOURCE)
        message = str(raised.value)
        assert message.startswith(f"{SOURCE}: scene {'a' * 32}: key frame {0:032x}: key object "), message
        assert "object tag" in message


@st.composite
def drivelm_edits(draw: st.DrawFn) -> tuple[dict, tuple]:
    """The valid document with one node replaced, removed or renamed; returns it and the node's path
    (after a rename, the new key)."""
    document = copy.deepcopy(DRIVELM_DOC)
    path = draw(st.sampled_from(DRIVELM_PATHS))
    parent = document
    for key in path[:-1]:
        parent = parent[key]
    kind = draw(
        st.sampled_from(
            ["replace", "replace", "remove", "rename"] if isinstance(parent, dict) else ["replace", "remove"]
        )
    )
    key = path[-1]
    if kind == "replace":
        parent[key] = draw(JSON_VALUES | tag_texts())
    elif kind == "remove":
        del parent[key]
    else:
        new_key = draw(TEXT | tag_texts())
        parent[new_key] = parent.pop(key)
        path = (*path[:-1], json.loads(json.dumps(new_key)))
    return as_in_a_file(document), path


def expected_location(path: tuple) -> list[str]:
    """The parts of an error message that locate a change at ``path``."""
    parts = []
    if len(path) >= 1:
        parts.append(f"scene {path[0]}")
    if len(path) >= 3 and path[1] == "key_frames":
        parts.append(f"key frame {path[2]}")
        if len(path) >= 5 and path[3] == "key_object_infos":
            parts.append(f"key object {path[4]}")
        if len(path) >= 6 and path[3] == "QA":
            parts.append(f"QA {path[4]}[{path[5]}]")
    return parts


@fuzz_settings(250)
@given(edit=drivelm_edits())
def test_drivelm_edits_give_a_located_error_or_a_faithful_read(
    scratch: Path, edit: tuple[dict, tuple]
) -> None:
    document, path = edit
    try:
        data = parse_drivelm(document, SOURCE)
    except DataError as e:
        message = str(e)
        assert message.startswith(f"{SOURCE}: "), message
        for part in expected_location(path):
            assert part in message, f"{part!r} not in {message!r}"
        return
    # Read faithfully: written back it is the same document, and everything derived from it works.
    assert same_json(to_json(data), document)
    save_drivelm(data, scratch / "drivelm_edit.json")
    assert same_json(to_json(load_drivelm(scratch / "drivelm_edit.json")), document)
    for scene in data.scenes.values():
        for frame in scene.key_frames.values():
            assert [parse_tag(str(tag)) for tag in frame.tags()] == frame.tags()
    records = list(iter_qa(data))
    assert len({r.eval_id for r in records}) == len(records)
    assert stats(data)["qa"]["total"] == sum(
        len(f.all_qa()) for s in data.scenes.values() for f in s.key_frames.values()
    )


@fuzz_settings(60)
@given(data=st.data())
def test_drivelm_file_bytes(scratch: Path, data: st.DataObject) -> None:
    root = scratch / "drivelm_bytes"
    root.mkdir(exist_ok=True)
    path = root / "drivelm.json"
    content = corrupt_bytes(json.dumps(DRIVELM_DOC, indent=4).encode(), data.draw)
    path.write_bytes(content)
    before = tree_digest(root)
    try:
        load_drivelm(path)
    except DataError as e:
        assert str(e).startswith(f"{path}: ")
    else:  # random bytes that happen to be a valid (empty) document, such as b"{}"
        assert parse_drivelm(json.loads(content)) is not None
    assert tree_digest(root) == before


@fuzz_settings(80)
@given(
    parts=st.lists(
        st.sampled_from(["..", ".", "samples", "sweeps", "", "CAM_FRONT", "x.jpg", "C:", "\\..", "~", "\x00"])
        | st.text(max_size=4),
        max_size=6,
    ),
    absolute=st.booleans(),
)
def test_image_paths_never_leave_the_dataroot(parts: list[str], absolute: bool) -> None:
    dataroot = Path("/data/nuscenes")
    path = ("/" if absolute else "") + "/".join(parts)
    try:
        resolved = resolve_image_path(dataroot, path)
    except DataError as e:
        assert repr(path) in str(e)
        return
    relative = Path(os.path.normpath(resolved)).relative_to(dataroot)  # raises if outside
    assert ".." not in relative.parts


# ---------------------------------------------------------------------------------------------
# Ego3D

_VIEWS = {view: f"nuscenes/{view}/0001.jpg" for view in ("Front", "Back", "Front_Left")}
EGO3D_RECORDS = (
    {
        "category": "Localization",
        "images": _VIEWS,
        "question": "Where is the ego car seen from the bus?",
        "answer": "B",
        "options": ["A.Front", "B.Back"],
        "source": "nuscenes",
    },
    {
        "category": "Object_Centric_Absolute_Distance",
        "images": _VIEWS,
        "question": "How far is the van from the bus?",
        "answer": "13.45",
        "options": None,
        "source": "nuscenes",
        "sample_token": "f" * 32,
    },
    {
        "category": "Ego_Centric_Motion_Reasoning",
        "images": _VIEWS,
        "question": "Is the van moving towards the ego car?",
        "answer": "no",
        "options": None,
        "source": "nuscenes",
        "id": 3,
    },
)
_EGO3D_KEYS = ("category", "images", "question", "answer", "options", "source", "sample_token", "id")
_EGO3D_ODD_VALUES = st.sampled_from(
    [
        "A",
        "Z",
        "yes",
        " No ",
        "nan",
        "inf",
        "-1",
        "1e999",
        "13.45",
        "A.",
        "A.Front",
        "B. Back",
        "Localization",
    ]
    + [["A.Front"], ["B.Back", "A.Front"], ["A.x", "B.y", "C.z"], [], {"Front": 3}, {}, 1e400, 10**400]
)


@st.composite
def ego3d_edits(draw: st.DrawFn) -> dict:
    record = copy.deepcopy(draw(st.sampled_from(EGO3D_RECORDS)))
    for _ in range(draw(st.integers(1, 2))):
        key = draw(st.sampled_from(_EGO3D_KEYS) | TEXT)
        if draw(st.booleans()) and key in record:
            del record[key]
        else:
            record[key] = draw(JSON_VALUES | _EGO3D_ODD_VALUES)
    return as_in_a_file(record)


@fuzz_settings(200)
@given(record=ego3d_edits())
def test_ego3d_edits_give_an_error_or_a_valid_item(scratch: Path, record: dict) -> None:
    try:
        item = item_from_json(record)
    except DataError:
        item = None
    if item is not None:
        item.validate()
        assert isinstance(item.answer_text(), str) and item.prompt().startswith(item.question)
        assert same_json(item_to_json(item_from_json(item_to_json(item))), item_to_json(item))
    # The same record in a file (json.dumps escapes everything to ASCII): the same verdict, and an error
    # names the file and the item or line.
    root = scratch / "ego3d_edit"
    root.mkdir(exist_ok=True)
    for name, text, where in (
        ("items.json", json.dumps([EGO3D_RECORDS[0], record]), "item 1: "),
        ("items.jsonl", json.dumps(EGO3D_RECORDS[0]) + "\n" + json.dumps(record) + "\n", "line 2: "),
    ):
        path = root / name
        path.write_text(text, encoding="utf-8")
        before = tree_digest(root)
        try:
            items = load_ego3d(path)
        except DataError as e:
            assert str(e).startswith(f"{path}: {where}"), e
            assert item is None, f"{record!r} read in memory as {item!r}, but from {name}: {e}"
        else:
            assert item is not None and same_json(item_to_json(items[1]), item_to_json(item))
        assert tree_digest(root) == before


@fuzz_settings(60)
@given(data=st.data(), suffix=st.sampled_from([".json", ".jsonl"]))
def test_ego3d_file_bytes(scratch: Path, data: st.DataObject, suffix: str) -> None:
    root = scratch / f"ego3d_bytes{suffix}"
    root.mkdir(exist_ok=True)
    path = root / f"items{suffix}"
    items = [item_from_json(r) for r in EGO3D_RECORDS]
    save_ego3d(items, path)
    path.write_bytes(corrupt_bytes(path.read_bytes(), data.draw))
    before = tree_digest(root)
    try:
        read = load_ego3d(path)
    except DataError as e:
        assert str(e).startswith(f"{path}: ")
    else:  # JSON lines cut at a line end: the items before the cut
        assert read == items[: len(read)]
    assert tree_digest(root) == before


@fuzz_settings(60)
@given(
    question=st.text(min_size=1).filter(str.strip) | _ODD_TEXT.map(lambda t: "Is it " + t),
    extra=JSON_VALUES,
    suffix=st.sampled_from([".json", ".jsonl"]),
)
def test_ego3d_round_trips_any_text(scratch: Path, question: str, extra: Any, suffix: str) -> None:
    """Whatever a file can hold survives save and load, in both formats (JSON lines end at "\\n" only)."""
    item = dataclasses.replace(item_from_json(EGO3D_RECORDS[2]), question=question, extras={"x": extra})
    path = scratch / f"round_trip{suffix}"
    save_ego3d([item, item], path)
    read = load_ego3d(path)
    assert len(read) == 2 and all(same_json(item_to_json(r), item_to_json(item)) for r in read)

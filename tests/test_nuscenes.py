"""NuScenesBuilder writes a tiny split; NuScenes reads it back field by field; bad tables raise DataError."""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from model.data.geometry import make_transform, rot_z, transform_points
from model.data.nuscenes import TABLE_NAMES, NuScenes, NuScenesBuilder
from model.data.rig import LIDAR_MOUNT_EGO, make_rig
from model.data.sample import CAMERA_NAMES, DataError

VERSION = "v1.0-test"
SCALE = 0.1  # 160x90 images keep the JPEGs tiny

# The field sets of real nuScenes tables (nuscenes-devkit schema.md).
NUSCENES_FIELDS = {
    "attribute": {"token", "name", "description"},
    "calibrated_sensor": {"token", "sensor_token", "translation", "rotation", "camera_intrinsic"},
    "category": {"token", "name", "description"},
    "ego_pose": {"token", "timestamp", "rotation", "translation"},
    "instance": {
        "token", "category_token", "nbr_annotations", "first_annotation_token", "last_annotation_token",
    },
    "log": {"token", "logfile", "vehicle", "date_captured", "location"},
    "map": {"token", "log_tokens", "category", "filename"},
    "sample": {"token", "timestamp", "prev", "next", "scene_token"},
    "sample_annotation": {
        "token", "sample_token", "instance_token", "visibility_token", "attribute_tokens", "translation",
        "size", "rotation", "prev", "next", "num_lidar_pts", "num_radar_pts",
    },
    "sample_data": {
        "token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp", "fileformat",
        "is_key_frame", "height", "width", "filename", "prev", "next",
    },
    "scene": {
        "token", "log_token", "nbr_samples", "first_sample_token", "last_sample_token", "name", "description",
    },
    "sensor": {"token", "channel", "modality"},
    "visibility": {"token", "level", "description"},
}  # fmt: skip


@dataclass(frozen=True)
class Built:
    """What the test split was built from, to compare the reader against."""

    dataroot: Path
    scene_tokens: list[str]
    sample_tokens: list[list[str]]  # per scene, in time order
    T_global_from_ego: dict[str, np.ndarray]  # per sample
    car_tokens: list[str]  # the car's annotations in scene 0
    car_center_ego: np.ndarray  # (3,) the car's ego position in every sample of scene 0
    car_yaw_ego: float
    car_velocity_global: np.ndarray  # (2,)
    ped_token: str
    truck_tokens: list[str]  # scene 1, two samples 2 s apart
    lidar_points_sensor: np.ndarray  # (N, 5) float32, the same file for every sample


def ego_pose(t: float) -> np.ndarray:
    """The ego drives a gentle left curve: yaw 0.3 + 0.1 t rad, at (100 + 5 t, 50 + 2 t, 0.2)."""
    return make_transform(rot_z(0.3 + 0.1 * t), (100.0 + 5.0 * t, 50.0 + 2.0 * t, 0.2))


def write_split(dataroot: Path, token_seed: str = "test") -> Built:
    rig = make_rig(SCALE)
    builder = NuScenesBuilder(VERSION, token_seed)
    log = builder.add_log("singapore-onenorth")
    builder.add_map([log], filename="maps/none.png")
    calib = {name: builder.add_calibration(name, cam.T_ego_from_cam, cam.K) for name, cam in rig.items()}
    T_ego_from_lidar = make_transform(np.eye(3), LIDAR_MOUNT_EGO)
    lidar_calib = builder.add_calibration("LIDAR_TOP", T_ego_from_lidar, None)
    image = np.full((rig["CAM_FRONT"].height, rig["CAM_FRONT"].width, 3), 90, np.uint8)
    lidar_points_sensor = np.array([[1, 2, 3, 0.5, 0], [-4, 0, 0.5, 0.25, 7]], np.float32)

    def files(scene_idx: int, k: int, with_lidar: bool) -> dict[str, tuple[str, str, int, int]]:
        out = {}
        for name, cam in rig.items():
            rel = f"samples/{name}/s{scene_idx}_{k}.jpg"
            (dataroot / rel).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(dataroot / rel), image)
            out[name] = (rel, calib[name], cam.width, cam.height)
        if with_lidar:
            rel = f"samples/LIDAR_TOP/s{scene_idx}_{k}.pcd.bin"
            (dataroot / rel).parent.mkdir(parents=True, exist_ok=True)
            lidar_points_sensor.tofile(dataroot / rel)
            out["LIDAR_TOP"] = (rel, lidar_calib, 0, 0)
        return out

    # Scene 0: three samples 0.5 s apart with LIDAR; a car that keeps its ego-relative place and a
    # pedestrian seen once.
    scene0 = builder.add_scene("scene-0001", "Curve, a car ahead", log)
    car_center_ego, car_yaw_ego = np.array([12.0, -3.0, 0.8]), 0.25
    samples0, car_tokens, T_by_sample = [], [], {}
    for k in range(3):
        t = 0.5 * k
        T = ego_pose(t)
        token = builder.add_sample(scene0, 1_000_000 + 500_000 * k, T, files(0, k, with_lidar=True))
        samples0.append(token)
        T_by_sample[token] = T
        center_global = transform_points(T, car_center_ego[None])[0]
        car_tokens.append(
            builder.add_annotation(
                token, "car", "vehicle.car", center_global, (4.5, 1.9, 1.6), 0.3 + 0.1 * t + car_yaw_ego,
                ("vehicle.moving",), 4, 120 + k,
            )
        )  # fmt: skip
    ped_token = builder.add_annotation(
        samples0[1], "ped", "human.pedestrian.adult", (90.0, 40.0, 0.9), (0.7, 0.6, 1.8), -1.0,
        ("pedestrian.standing",), 2, 7,
    )  # fmt: skip
    # The car's global velocity: d/dt of T(t) @ car_center_ego, with constant yaw rate it is not constant,
    # so the expectation below is the devkit's finite difference itself.
    car_global = [transform_points(ego_pose(0.5 * k), car_center_ego[None])[0] for k in range(3)]
    car_velocity_global = ((car_global[2] - car_global[0]) / 1.0)[:2]

    # Scene 1: two samples 2 s apart without LIDAR; a parked truck.
    scene1 = builder.add_scene("scene-0002", "Parked truck", log)
    samples1, truck_tokens = [], []
    for k in range(2):
        T = make_transform(rot_z(-2.0), (-30.0, 10.0, 0.0))
        token = builder.add_sample(scene1, 9_000_000 + 2_000_000 * k, T, files(1, k, with_lidar=False))
        samples1.append(token)
        T_by_sample[token] = T
        truck_tokens.append(
            builder.add_annotation(
                token,
                "truck",
                "vehicle.truck",
                (-20.0, 12.0, 1.5),
                (8.0, 2.5, 3.0),
                0.0,
                ("vehicle.parked",),
                3,
                0,
            )
        )
    builder.write(dataroot)
    return Built(
        dataroot, [scene0, scene1], [samples0, samples1], T_by_sample, car_tokens, car_center_ego,
        car_yaw_ego, car_velocity_global, ped_token, truck_tokens, lidar_points_sensor,
    )  # fmt: skip


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Built:
    return write_split(tmp_path_factory.mktemp("nuscenes"))


@pytest.fixture(scope="module")
def nusc(built: Built) -> NuScenes:
    return NuScenes(built.dataroot, VERSION)


def read_table(dataroot: Path, name: str) -> list[dict]:
    return json.loads((dataroot / VERSION / f"{name}.json").read_text())


# ---------------------------------------------------------------------------------------------
# What the builder writes


def test_tables_have_exactly_the_nuscenes_fields(built: Built) -> None:
    for name in TABLE_NAMES:
        rows = read_table(built.dataroot, name)
        assert rows, name
        for row in rows:
            assert set(row) == NUSCENES_FIELDS[name], name
            if name != "visibility":
                assert re.fullmatch(r"[0-9a-f]{32}", row["token"]), (name, row["token"])


def test_standard_rows(built: Built) -> None:
    categories = read_table(built.dataroot, "category")
    assert len(categories) == 23
    assert {c["name"] for c in categories} >= {"vehicle.car", "movable_object.trafficcone", "animal"}
    assert all(c["description"] for c in categories)
    assert len(read_table(built.dataroot, "attribute")) == 8
    visibility = read_table(built.dataroot, "visibility")
    assert [(v["token"], v["level"]) for v in visibility] == [
        ("1", "v0-40"),
        ("2", "v40-60"),
        ("3", "v60-80"),
        ("4", "v80-100"),
    ]


def test_builder_rows_are_linked_like_nuscenes(built: Built) -> None:
    anns = {a["token"]: a for a in read_table(built.dataroot, "sample_annotation")}
    car = [anns[t] for t in built.car_tokens]
    assert [a["prev"] for a in car] == ["", built.car_tokens[0], built.car_tokens[1]]
    assert [a["next"] for a in car] == [built.car_tokens[1], built.car_tokens[2], ""]
    assert car[0]["size"] == [1.9, 4.5, 1.6]  # nuScenes' (w, l, h)
    instance = next(
        i for i in read_table(built.dataroot, "instance") if i["token"] == car[0]["instance_token"]
    )
    assert (instance["first_annotation_token"], instance["last_annotation_token"]) == (
        built.car_tokens[0],
        built.car_tokens[2],
    )
    assert instance["nbr_annotations"] == 3
    # One instance per (scene, instance_key): both truck boxes share it.
    assert anns[built.truck_tokens[0]]["instance_token"] == anns[built.truck_tokens[1]]["instance_token"]

    scene = read_table(built.dataroot, "scene")[0]
    assert (scene["first_sample_token"], scene["last_sample_token"], scene["nbr_samples"]) == (
        built.sample_tokens[0][0],
        built.sample_tokens[0][2],
        3,
    )
    sample_data = read_table(built.dataroot, "sample_data")
    assert len(sample_data) == 3 * 7 + 2 * 6 == len(read_table(built.dataroot, "ego_pose"))
    lidar = [sd for sd in sample_data if sd["filename"].endswith(".pcd.bin")]
    assert [sd["fileformat"] for sd in lidar] == ["pcd"] * 3
    assert [(sd["width"], sd["height"]) for sd in lidar] == [(0, 0)] * 3
    assert lidar[1]["prev"] == lidar[0]["token"] and lidar[1]["next"] == lidar[2]["token"]
    assert {sd["fileformat"] for sd in sample_data} == {"jpg", "pcd"}
    sensors = {s["channel"]: s["modality"] for s in read_table(built.dataroot, "sensor")}
    assert sensors == {**{name: "camera" for name in CAMERA_NAMES}, "LIDAR_TOP": "lidar"}
    lidar_calib = next(
        c for c in read_table(built.dataroot, "calibrated_sensor") if c["camera_intrinsic"] == []
    )
    assert lidar_calib["rotation"] == [1.0, 0.0, 0.0, 0.0]


def test_write_is_deterministic(built: Built, tmp_path: Path) -> None:
    again = write_split(tmp_path)
    for name in TABLE_NAMES:
        assert (again.dataroot / VERSION / f"{name}.json").read_bytes() == (
            built.dataroot / VERSION / f"{name}.json"
        ).read_bytes(), name
    assert not list((tmp_path / VERSION).glob("*.tmp"))


def test_token_seed_changes_tokens(built: Built, tmp_path: Path) -> None:
    other = write_split(tmp_path, token_seed="another")
    assert set(other.sample_tokens[0]).isdisjoint(built.sample_tokens[0])


def test_builder_rejects_misuse(tmp_path: Path) -> None:
    rig = make_rig(SCALE)
    b = NuScenesBuilder(VERSION, "x")
    log = b.add_log("boston-seaport")
    scene = b.add_scene("s", "d", log)
    with pytest.raises(ValueError, match="map"):
        b.write(tmp_path)  # a log without a map: the devkit could not open the split
    b.add_map([log])
    with pytest.raises(ValueError, match="without samples"):
        b.write(tmp_path)
    with pytest.raises(ValueError, match="intrinsics"):
        b.add_calibration("CAM_FRONT", rig["CAM_FRONT"].T_ego_from_cam, None)
    with pytest.raises(ValueError, match="channel"):
        b.add_calibration("SONAR", np.eye(4), None)
    cs = b.add_calibration("CAM_FRONT", rig["CAM_FRONT"].T_ego_from_cam, rig["CAM_FRONT"].K)
    f = {"CAM_FRONT": ("samples/CAM_FRONT/a.jpg", cs, 160, 90)}
    with pytest.raises(ValueError, match="CAM_FRONT"):
        b.add_sample(scene, 1, np.eye(4), {"CAM_BACK": f["CAM_FRONT"]})
    with pytest.raises(ValueError, match="rigid"):
        b.add_sample(scene, 1, np.diag([2.0, 1.0, 1.0, 1.0]), f)
    s1 = b.add_sample(scene, 1_000_000, np.eye(4), f)
    with pytest.raises(ValueError, match="not after"):
        b.add_sample(scene, 1_000_000, np.eye(4), f)
    s2 = b.add_sample(scene, 1_500_000, np.eye(4), f)
    args = ((1.0, 2.0, 0.5), (4.0, 2.0, 1.5), 0.0, ("vehicle.moving",), 4, 10)
    with pytest.raises(ValueError, match="category"):
        b.add_annotation(s1, "a", "vehicle.spaceship", *args)
    with pytest.raises(ValueError, match="attributes"):
        b.add_annotation(s1, "a", "vehicle.car", *args[:3], ("vehicle.flying",), 4, 10)
    with pytest.raises(ValueError, match="visibility"):
        b.add_annotation(s1, "a", "vehicle.car", *args[:4], 5, 10)
    with pytest.raises(ValueError, match="finite"):
        b.add_annotation(s1, "a", "vehicle.car", (1.0, math.nan, 0.0), *args[1:])
    b.add_annotation(s2, "a", "vehicle.car", *args)
    with pytest.raises(ValueError, match="time order"):
        b.add_annotation(s1, "a", "vehicle.car", *args)
    with pytest.raises(ValueError, match="category"):
        b.add_annotation(s2, "a", "vehicle.truck", *args)


# ---------------------------------------------------------------------------------------------
# What the reader gives back


def test_scenes_and_order(nusc: NuScenes, built: Built) -> None:
    scenes = nusc.scenes()
    assert [s.token for s in scenes] == built.scene_tokens
    assert (scenes[0].name, scenes[0].description, scenes[0].nbr_samples) == (
        "scene-0001",
        "Curve, a car ahead",
        3,
    )
    assert (scenes[0].first_sample_token, scenes[0].last_sample_token) == (
        built.sample_tokens[0][0],
        built.sample_tokens[0][-1],
    )
    assert scenes[0].location == "singapore-onenorth"
    assert [nusc.scene_samples(t) for t in built.scene_tokens] == built.sample_tokens
    assert len(nusc) == 5
    assert [s.token for s in nusc.iter_samples()] == built.sample_tokens[0] + built.sample_tokens[1]


def test_sample_cameras_and_pose(nusc: NuScenes, built: Built) -> None:
    rig = make_rig(SCALE)
    token = built.sample_tokens[0][1]
    sample = nusc.sample(token)
    assert sample.token == token
    assert sample.timestamp == 1_500_000
    assert (sample.scene_token, sample.scene_name) == (built.scene_tokens[0], "scene-0001")
    assert (sample.prev_token, sample.next_token) == (built.sample_tokens[0][0], built.sample_tokens[0][2])
    np.testing.assert_allclose(sample.T_global_from_ego, built.T_global_from_ego[token], atol=1e-9)
    assert list(sample.cameras) == list(CAMERA_NAMES)
    for name, cam in sample.cameras.items():
        assert cam.name == name
        assert cam.image_path == built.dataroot / f"samples/{name}/s0_1.jpg"
        assert (cam.width, cam.height) == (rig[name].width, rig[name].height)
        np.testing.assert_allclose(cam.K, rig[name].K)
        np.testing.assert_allclose(cam.T_ego_from_cam, rig[name].T_ego_from_cam, atol=1e-9)
        assert cam.sample_data_token
    assert sample.cameras["CAM_BACK"].load_image().shape == (90, 160, 3)


def test_sample_lidar(nusc: NuScenes, built: Built) -> None:
    sample = nusc.sample(built.sample_tokens[0][2])
    assert sample.lidar_path == built.dataroot / "samples/LIDAR_TOP/s0_2.pcd.bin"
    np.testing.assert_allclose(sample.T_ego_from_lidar[:3, 3], LIDAR_MOUNT_EGO, atol=1e-12)
    points_ego = sample.load_lidar_ego()
    expected = built.lidar_points_sensor[:, :3] + np.asarray(LIDAR_MOUNT_EGO, np.float32)
    np.testing.assert_allclose(points_ego[:, :3], expected, atol=1e-5)
    np.testing.assert_allclose(points_ego[:, 3], built.lidar_points_sensor[:, 3])
    # Scene 1 has no LIDAR: the ego frame comes from CAM_FRONT's pose.
    no_lidar = nusc.sample(built.sample_tokens[1][0])
    assert no_lidar.lidar_path is None and no_lidar.T_ego_from_lidar is None
    np.testing.assert_allclose(no_lidar.T_global_from_ego, built.T_global_from_ego[no_lidar.token], atol=1e-9)


def test_boxes_in_ego_frame(nusc: NuScenes, built: Built) -> None:
    for k, token in enumerate(built.sample_tokens[0]):
        sample = nusc.sample(token)
        car = next(b for b in sample.boxes if b.token == built.car_tokens[k])
        np.testing.assert_allclose(car.center_ego, built.car_center_ego, atol=1e-9)
        np.testing.assert_allclose(car.size_lwh, [4.5, 1.9, 1.6])
        assert car.yaw_ego == pytest.approx(built.car_yaw_ego, abs=1e-9)
        assert car.category == "vehicle.car" and car.detection_class == "car"
        assert car.attributes == ("vehicle.moving",)
        assert car.visibility == "4"
        assert car.num_lidar_pts == 120 + k
    cars = [
        next(b for b in nusc.sample(t).boxes if b.category == "vehicle.car") for t in built.sample_tokens[0]
    ]
    instance_tokens = {car.instance_token for car in cars}
    assert len(instance_tokens) == 1
    middle = nusc.sample(built.sample_tokens[0][1])
    assert [b.token for b in middle.boxes] == [built.car_tokens[1], built.ped_token]
    ped = middle.boxes[1]
    assert (ped.category, ped.detection_class, ped.attributes, ped.visibility) == (
        "human.pedestrian.adult",
        "pedestrian",
        ("pedestrian.standing",),
        "2",
    )
    np.testing.assert_allclose(ped.size_lwh, [0.7, 0.6, 1.8])


def test_velocity_like_the_devkit(nusc: NuScenes, built: Built) -> None:
    T = built.T_global_from_ego[built.sample_tokens[0][1]]
    middle = nusc.sample(built.sample_tokens[0][1])
    car = middle.boxes[0]
    # Centred difference over prev/next, rotated into the ego frame.
    np.testing.assert_allclose(car.velocity_ego, T[:2, :2].T @ built.car_velocity_global, atol=1e-9)
    # One-sided at the scene's start: (second - first) / 0.5 s.
    first = nusc.sample(built.sample_tokens[0][0]).boxes[0]
    T0 = built.T_global_from_ego[built.sample_tokens[0][0]]
    c0 = transform_points(T0, built.car_center_ego[None])[0]
    c1 = transform_points(built.T_global_from_ego[built.sample_tokens[0][1]], built.car_center_ego[None])[0]
    np.testing.assert_allclose(first.velocity_ego, T0[:2, :2].T @ ((c1 - c0)[:2] / 0.5), atol=1e-9)
    # A single annotation, and neighbours 2 s apart (> 1.5 s one-sided), have no velocity.
    assert np.all(np.isnan(middle.boxes[1].velocity_ego))
    for token in built.sample_tokens[1]:
        assert np.all(np.isnan(nusc.sample(token).boxes[0].velocity_ego))


def test_samples_are_cached(nusc: NuScenes, built: Built) -> None:
    token = built.sample_tokens[0][0]
    assert nusc.sample(token) is nusc.sample(token)


# ---------------------------------------------------------------------------------------------
# Bad input


def corrupt(built: Built, tmp_path: Path, table: str, edit) -> Path:
    """A copy of the split's tables with ``edit(rows)`` applied to one table."""
    dst = tmp_path / VERSION
    dst.mkdir()
    for name in TABLE_NAMES:
        rows = read_table(built.dataroot, name)
        if name == table:
            edit(rows)
        (dst / f"{name}.json").write_text(json.dumps(rows, indent=0))
    return tmp_path


def test_missing_version_folder(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="v1.0-test: nuScenes version folder is missing"):
        NuScenes(tmp_path, VERSION)


def test_missing_table(built: Built, tmp_path: Path) -> None:
    root = corrupt(built, tmp_path, "log", lambda rows: None)
    (root / VERSION / "visibility.json").unlink()
    with pytest.raises(DataError, match=r"visibility\.json: nuScenes table is missing"):
        NuScenes(root, VERSION)


def test_malformed_json_names_file_line_and_column(built: Built, tmp_path: Path) -> None:
    root = corrupt(built, tmp_path, "log", lambda rows: None)
    (root / VERSION / "scene.json").write_text('[\n{"token": "a",\n"name": }\n]')
    with pytest.raises(DataError, match=r"scene\.json: malformed JSON at line 3, column 9"):
        NuScenes(root, VERSION)


def test_not_a_list(built: Built, tmp_path: Path) -> None:
    root = corrupt(built, tmp_path, "log", lambda rows: None)
    (root / VERSION / "sensor.json").write_text('{"token": "a"}')
    with pytest.raises(DataError, match=r"sensor\.json: must hold a JSON list"):
        NuScenes(root, VERSION)


def test_wrong_type_names_table_record_and_field(built: Built, tmp_path: Path) -> None:
    token = built.sample_tokens[0][1]

    def edit(rows: list[dict]) -> None:
        next(r for r in rows if r["token"] == token)["timestamp"] = "soon"

    root = corrupt(built, tmp_path, "sample", edit)
    with pytest.raises(
        DataError, match=rf"sample\.json: record '{token}': field 'timestamp' must be an integer"
    ):
        NuScenes(root, VERSION)


def test_missing_field(built: Built, tmp_path: Path) -> None:
    root = corrupt(built, tmp_path, "sample_annotation", lambda rows: rows[0].pop("num_lidar_pts"))
    with pytest.raises(
        DataError, match=rf"sample_annotation\.json: record '{built.car_tokens[0]}' lacks field"
    ):
        NuScenes(root, VERSION)


def test_nan_in_pose(built: Built, tmp_path: Path) -> None:
    def edit(rows: list[dict]) -> None:
        rows[3]["translation"][1] = math.nan  # json writes NaN, which Python's json reads back

    root = corrupt(built, tmp_path, "ego_pose", edit)
    token = read_table(built.dataroot, "ego_pose")[3]["token"]
    with pytest.raises(
        DataError, match=rf"ego_pose\.json: record '{token}': field 'translation' has NaN or inf"
    ):
        NuScenes(root, VERSION)


def test_inf_in_box(built: Built, tmp_path: Path) -> None:
    def edit(rows: list[dict]) -> None:
        rows[1]["size"][0] = math.inf

    root = corrupt(built, tmp_path, "sample_annotation", edit)
    with pytest.raises(DataError, match=rf"record '{built.car_tokens[1]}': field 'size' has NaN or inf"):
        NuScenes(root, VERSION)


def test_unknown_reference(built: Built, tmp_path: Path) -> None:
    def edit(rows: list[dict]) -> None:
        rows[0]["instance_token"] = "f" * 32

    root = corrupt(built, tmp_path, "sample_annotation", edit)
    with pytest.raises(DataError, match="field 'instance_token' refers to unknown instance token 'f{32}'"):
        NuScenes(root, VERSION)


def test_broken_sample_chain(built: Built, tmp_path: Path) -> None:
    def edit(rows: list[dict]) -> None:
        rows[0]["nbr_samples"] = 4

    nusc = NuScenes(corrupt(built, tmp_path, "scene", edit), VERSION)
    with pytest.raises(DataError, match="gives 3 samples .* the scene says 4"):
        nusc.scene_samples(built.scene_tokens[0])


def test_sample_without_all_cameras(built: Built, tmp_path: Path) -> None:
    back = next(c["token"] for c in read_table(built.dataroot, "sensor") if c["channel"] == "CAM_BACK")
    back_calibs = {
        c["token"] for c in read_table(built.dataroot, "calibrated_sensor") if c["sensor_token"] == back
    }

    def edit(rows: list[dict]) -> None:
        for row in rows:
            if (
                row["calibrated_sensor_token"] in back_calibs
                and row["sample_token"] == built.sample_tokens[1][0]
            ):
                row["is_key_frame"] = False

    nusc = NuScenes(corrupt(built, tmp_path, "sample_data", edit), VERSION)
    with pytest.raises(DataError, match="has no key frame for CAM_BACK"):
        nusc.sample(built.sample_tokens[1][0])


def test_unknown_sample_token(nusc: NuScenes) -> None:
    with pytest.raises(DataError, match=r"sample\.json: no record with token 'nope'"):
        nusc.sample("nope")


def test_zero_quaternion(built: Built, tmp_path: Path) -> None:
    def edit(rows: list[dict]) -> None:
        rows[0]["rotation"] = [0, 0, 0, 0]

    root = corrupt(built, tmp_path, "calibrated_sensor", edit)
    with pytest.raises(DataError, match=r"calibrated_sensor\.json: record '\w+': field 'rotation' is a zero"):
        NuScenes(root, VERSION)

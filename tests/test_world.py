"""The demo world: layouts, traffic, scenarios and the generator that writes a nuScenes split."""

from __future__ import annotations

import hashlib
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from model.data.drivelm import load_drivelm, stats
from model.data.ego3d import load_ego3d
from model.data.geometry import MOVING_SPEED_MPS, invert_transform
from model.data.nuscenes import TABLE_NAMES, NuScenes
from model.data.sample import CAMERA_NAMES, CATEGORY_TO_DETECTION, DETECTION_CLASSES
from model.data.split import TrainSplit
from model.data.world import generate
from model.data.world.__main__ import main as cli_main
from model.data.world.agents import (
    DT_S,
    EGO_CENTER_X,
    EGO_SIZE_LWH,
    Motion,
    Scene,
    _path_stops,
    _plan_ego,
    agent_conflicts,
    attribute_for,
    ego_path,
    first_ego_contact,
    make_scene,
)
from model.data.world.layout import Polyline, make_layout, point_in_polygon, rectangle
from model.data.world.scenarios import (
    FrontalVehicle,
    SideCutIn,
    StationaryObstacle,
    build_scenario,
    sample_jitter,
    standard_scenarios,
)

KINDS = ("intersection", "straight", "curve")


@pytest.fixture(scope="module")
def scenes() -> dict[str, Scene]:
    """One 12 s scene per layout kind."""
    return {kind: make_scene(seed, 12.0, kind=kind) for seed, kind in enumerate(KINDS)}


# ---------------------------------------------------------------------------------------------
# Layouts


@pytest.mark.parametrize("kind", KINDS)
def test_layout_lanes_connect_and_lie_on_the_road(kind: str) -> None:
    net = make_layout(11, kind)
    roads = [g.polygon_xy for g in net.layout.ground if g.kind == "road"]
    for name, lane in net.lanes.items():
        for succ in lane.successors:
            gap = np.linalg.norm(lane.path.xy[-1] - net.lanes[succ].path.xy[0])
            assert gap < 1e-6, f"{name} -> {succ} leaves a {gap:.2f} m gap"
        samples = lane.path.point_at(np.arange(0.5, lane.path.length - 0.5, 5.0))  # off the polygon edges
        on_road = np.zeros(len(samples), dtype=bool)
        for poly in roads:
            on_road |= point_in_polygon(samples, poly)
        assert on_road.all(), f"lane {name} leaves the road"
    assert net.ego_lanes and all(n in net.lanes for n in net.ego_lanes)
    if kind == "intersection":
        turns = {lane.turn for lane in net.lanes.values() if lane.turn}
        assert turns == {"straight", "left", "right"}
        assert len(net.signal_groups) == 4 and len(net.crosswalks) == 4
        assert all(net.lanes[n].stop_s is not None for n in net.ego_lanes)


@pytest.mark.parametrize("kind", KINDS)
def test_layout_has_markings_sidewalks_and_props_off_the_road(kind: str) -> None:
    net = make_layout(5, kind)
    kinds = {g.kind for g in net.layout.ground}
    assert {"grass", "road", "sidewalk"} <= kinds
    assert any(line.dashed for line in net.layout.lane_lines) or all(
        r.lanes_fwd == r.lanes_bwd == 1 for r in net.roads
    )
    assert any(not line.dashed and line.color_rgb[2] < 100 for line in net.layout.lane_lines)  # yellow
    assert {p.kind for p in net.layout.props} == {"building", "tree", "pole"}
    paved = [g.polygon_xy for g in net.layout.ground if g.kind in ("road", "sidewalk", "crosswalk")]
    heights = {round(p.size_lwh[2], 1) for p in net.layout.props if p.kind == "building"}
    assert len(heights) > 3  # varied heights
    for prop in net.layout.props:
        if prop.kind != "building":
            continue
        corners = rectangle(np.array(prop.center_xy), prop.size_lwh[0], prop.size_lwh[1], prop.yaw)
        inside = np.zeros(4, dtype=bool)
        for poly in paved:
            inside |= point_in_polygon(corners, poly)
        assert not inside.any(), f"a building at {prop.center_xy} stands on the road or sidewalk"
    if kind == "straight":
        assert "crosswalk" in kinds  # the midblock zebra


def test_polyline_projection_and_offset() -> None:
    line = Polyline.of(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]))
    s, lateral = line.project(np.array([[5.0, 2.0], [12.0, 5.0]]))
    np.testing.assert_allclose(s, [5.0, 15.0])
    np.testing.assert_allclose(lateral, [2.0, -2.0])
    left = line.offset(1.0)
    np.testing.assert_allclose(np.abs(line.project(left.xy)[1]), 1.0, atol=1e-9)
    np.testing.assert_allclose(line.point_at(25.0), [10.0, 15.0])  # extends beyond the end


# ---------------------------------------------------------------------------------------------
# Traffic


def test_every_scene_has_all_ten_classes_with_nuscenes_categories(scenes: dict[str, Scene]) -> None:
    for kind, scene in scenes.items():
        classes = {CATEGORY_TO_DETECTION[a.spec.category] for a in scene.agents}
        assert classes == set(DETECTION_CLASSES), f"{kind} scene lacks {set(DETECTION_CLASSES) - classes}"
        descriptions = [a.spec.description for a in scene.agents]
        assert all(descriptions)
        cars = [a.spec for a in scene.agents if a.spec.category == "vehicle.car"]
        assert len({c.color_rgb for c in cars}) >= 4, "car colours should vary"
        assert len({c.size_lwh for c in cars}) == len(cars), "car sizes should vary"
        assert {"human.pedestrian.adult", "movable_object.trafficcone", "vehicle.bus.rigid"} <= {
            a.spec.category for a in scene.agents
        }


def _expected_attributes(category: str) -> set[str]:
    if category.startswith("human."):
        return {"pedestrian.moving", "pedestrian.standing"}
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return {"cycle.with_rider", "cycle.without_rider"}
    if category.startswith("vehicle."):
        return {"vehicle.moving", "vehicle.stopped", "vehicle.parked"}
    return {""}


def test_attributes_match_category_and_velocity(scenes: dict[str, Scene]) -> None:
    seen: set[str] = set()
    for scene in scenes.values():
        motion = {a.spec.instance_token: a.motion for a in scene.agents}
        for t_s in (0.0, 3.0, 6.5, 11.0):
            state = scene.state_at(scene.start_us + int(t_s * 1e6))
            for agent in state.agents:
                speed = float(np.hypot(*agent.velocity_global))
                assert agent.attribute in _expected_attributes(agent.spec.category), agent.spec.description
                kind = motion[agent.spec.instance_token]
                assert agent.attribute == attribute_for(agent.spec, kind, speed)
                if agent.attribute.split(".")[0] in ("vehicle", "pedestrian") and kind is not Motion.PARKED:
                    assert (speed > MOVING_SPEED_MPS) == agent.attribute.endswith("moving")
                if kind == Motion.PARKED:
                    assert speed == 0.0
                if agent.attribute.startswith("cycle."):
                    assert agent.attribute == (
                        "cycle.with_rider" if agent.spec.has_rider else "cycle.without_rider"
                    )
                seen.add(agent.attribute)
    assert {
        "vehicle.moving",
        "vehicle.parked",
        "pedestrian.moving",
        "pedestrian.standing",
        "cycle.with_rider",
    } <= seen


def _kinematics(xy: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(speed, longitudinal acceleration, heading error where moving, lateral acceleration)."""
    v = np.gradient(xy, DT_S, axis=0)
    speed = np.hypot(v[:, 0], v[:, 1])
    moving = speed > 1.0
    heading_error = np.abs(np.angle(np.exp(1j * (np.arctan2(v[:, 1], v[:, 0]) - yaw))))[moving]
    lateral = np.abs(np.gradient(np.unwrap(yaw), DT_S) * speed)
    return speed, np.gradient(speed, DT_S), heading_error, lateral


def test_trajectories_are_plausible(scenes: dict[str, Scene]) -> None:
    for kind, scene in scenes.items():
        n = int(scene.duration_s / DT_S)
        speed, accel, heading_error, lateral = _kinematics(scene.ego.xy[:n], scene.ego.yaw[:n])
        assert speed.max() < 20.0 and np.abs(accel).max() < 5.0, kind
        assert heading_error.size == 0 or heading_error.max() < 0.15, kind
        assert lateral.max() < 4.0, kind
        for agent in scene.agents:
            speed, accel, heading_error, lateral = _kinematics(agent.track.xy[:n], agent.track.yaw[:n])
            what = f"{kind}: {agent.spec.description}"
            assert speed.max() < 20.0 and np.abs(accel).max() < 8.0, what
            if agent.motion != Motion.PEDESTRIAN:
                assert heading_error.size == 0 or heading_error.max() < 0.3, what
                assert lateral.max() < 4.5, what


def test_ego_plans_cover_the_behaviours() -> None:
    seen: set[str] = set()
    for kind in KINDS:
        net = make_layout(1, kind, lanes=(2, 1) if kind != "intersection" else None)
        for seed in range(30):
            plan, _ = _plan_ego(net, np.random.default_rng(seed), 20.0)
            seen |= {plan.behaviour, plan.turn or "", "lane change" if plan.change_to else ""}
            assert plan.start_lane in net.ego_lanes and plan.route[0] in net.lanes
    assert {"fast", "slow", "lane_change", "yield", "left", "right", "straight", "lane change"} <= seen


def test_ego_never_runs_a_red_light(scenes: dict[str, Scene]) -> None:
    scene = scenes["intersection"]
    assert scene.signals is not None and scene.ego_plan is not None
    net, plan = scene.network, scene.ego_plan
    path = ego_path(net, plan)
    (stop,) = [s for s in _path_stops(net, path, list(plan.route)) if s.signal is not None]
    front = (
        plan.start_s
        + EGO_CENTER_X
        + EGO_SIZE_LWH[0] / 2
        + np.concatenate([[0.0], np.cumsum(scene.ego.speed()[:-1] * DT_S)])
    )
    crossed = np.nonzero(front > stop.s)[0]
    assert len(crossed), "the ego reaches the stop line within the simulated horizon"
    t_cross = crossed[0] * DT_S
    # Green when it crosses, or it entered at the very start of the all-red (the amber dilemma).
    assert scene.signals.is_green(stop.signal, t_cross) or scene.signals.is_green(stop.signal, t_cross - 2.0)


def test_logged_scene_is_collision_free(scenes: dict[str, Scene]) -> None:
    for kind, scene in scenes.items():
        assert first_ego_contact(scene.ego, scene.agents) is None, kind
        assert agent_conflicts(scene.agents) == [], kind


def test_agents_do_not_depend_on_the_ego_pose(scenes: dict[str, Scene]) -> None:
    scene = scenes["straight"]
    t = scene.start_us + 4_000_000
    logged = scene.state_at(t)
    T_elsewhere = scene.ego_pose(t)
    T_elsewhere[:2, 3] += (3.0, -2.0)
    moved = scene.state_at(t, T_elsewhere)
    np.testing.assert_array_equal(moved.T_global_from_ego, T_elsewhere)
    for a, b in zip(logged.agents, moved.agents, strict=True):
        np.testing.assert_array_equal(a.center_global, b.center_global)
        assert a.attribute == b.attribute


def test_scene_is_deterministic_and_seed_dependent() -> None:
    a, b, c = make_scene(3, 4.0), make_scene(3, 4.0), make_scene(4, 4.0)
    assert a.description == b.description
    assert [x.spec for x in a.agents] == [x.spec for x in b.agents]
    for x, y in zip(a.agents, b.agents, strict=True):
        np.testing.assert_array_equal(x.track.xy, y.track.xy)
    np.testing.assert_array_equal(a.ego.xy, b.ego.xy)
    assert not np.array_equal(a.ego.xy[0], c.ego.xy[0])


# ---------------------------------------------------------------------------------------------
# Scenarios


def test_standard_scenarios_cover_the_three_types() -> None:
    kinds = [s.kind for s in standard_scenarios()]
    assert kinds.count("stationary") == 5 and kinds.count("frontal") == 5 and kinds.count("side") == 4


@pytest.mark.parametrize(
    "scenario", [StationaryObstacle(variant=1), FrontalVehicle(variant=0), SideCutIn(variant=1)]
)
def test_scenario_hits_the_no_action_ego_and_jitters(scenario) -> None:  # noqa: ANN001
    built = build_scenario(scenario, jitter_seed=3, seconds=8.0)
    jitter = built.jitter
    assert sample_jitter(scenario, 3) == jitter
    assert scenario.distance_m[0] <= jitter.distance_m <= scenario.distance_m[1]
    assert scenario.lateral_offset_m[0] <= jitter.lateral_offset_m <= scenario.lateral_offset_m[1]
    assert built.hazard_token in built.scene.hazards
    assert 0.0 < built.reference_impact_s < 8.0 and built.reference_impact_speed_mps > 1.0
    hazard = next(a for a in built.scene.agents if a.spec.instance_token == built.hazard_token)
    others = [a for a in built.scene.agents if a is not hazard]
    assert first_ego_contact(built.scene.ego, others) is None
    # Only the jitter seed changes the actor; the road stays.
    other = build_scenario(scenario, jitter_seed=4, seconds=8.0)
    assert other.jitter != jitter
    assert other.scene.network.layout.lanes.keys() == built.scene.network.layout.lanes.keys()
    np.testing.assert_array_equal(other.scene.network.roads[0].ref.xy, built.scene.network.roads[0].ref.xy)
    if isinstance(scenario, FrontalVehicle):  # the actor ends up heading at the ego
        k = int(built.reference_impact_s / DT_S)
        relative = hazard.track.yaw[k] - built.scene.ego.yaw[k]
        assert abs(math.remainder(relative, 2 * math.pi)) > 2.5


# ---------------------------------------------------------------------------------------------
# The generator


def _tree_hash(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def tiny_split(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("world") / "data"
    argv = ["--out", str(root), "--split", "demo", "--scenes", "1", "--seconds", "2"]
    assert cli_main([*argv, "--scale", "0.1", "--workers", "1", "--seed", "7", "--quiet"]) == 0
    return root


def test_tiny_split_reads_back(tiny_split: Path) -> None:
    version_dir = tiny_split / "v1.0-demo"
    assert sorted(p.stem for p in version_dir.glob("*.json")) == sorted(TABLE_NAMES)
    assert not list(tiny_split.glob(".partial-*"))
    nusc = NuScenes(tiny_split, "v1.0-demo")
    (info,) = nusc.scenes()
    tokens = nusc.scene_samples(info.token)
    assert len(tokens) == 4 and info.description
    samples = [nusc.sample(t) for t in tokens]
    assert np.diff([s.timestamp for s in samples]).tolist() == [500_000] * 3
    first = samples[0]
    for name in CAMERA_NAMES:
        camera = first.cameras[name]
        assert camera.image_path.name.startswith("bevlm-demo-") and f"__{name}__" in camera.image_path.name
        assert camera.load_image().shape == (90, 160, 3)
    points = first.load_lidar_ego()
    assert points is not None and points.shape[1] == 4 and len(points) > 1000
    assert first.boxes, "the first sample has annotations"
    for sample in samples:
        T_ego_from_global = invert_transform(sample.T_global_from_ego)
        assert np.allclose(T_ego_from_global @ sample.T_global_from_ego, np.eye(4))
        for box in sample.boxes:
            assert box.detection_class is not None
            assert box.distance <= generate.ANNOTATION_RANGE_M + 1e-6
            assert box.visibility in ("1", "2", "3", "4")
            if "vehicle.parked" in box.attributes and np.isfinite(box.speed):
                assert box.speed < 1e-3


def test_tiny_split_questions_load(tiny_split: Path) -> None:
    drivelm = load_drivelm(tiny_split / "drivelm_demo.json")
    summary = stats(drivelm)
    assert summary["scenes"] == 1 and summary["key_frames"] == 4
    nusc = NuScenes(tiny_split, "v1.0-demo")
    sample_tokens = set(nusc.scene_samples(nusc.scenes()[0].token))
    (scene_qa,) = drivelm.scenes.values()
    assert set(scene_qa.key_frames) == sample_tokens
    for frame in scene_qa.key_frames.values():
        for path in frame.image_paths.values():
            assert (tiny_split / path).is_file()
    items = load_ego3d(tiny_split / "ego3d_demo.json")
    assert items and all(item.sample_token in sample_tokens for item in items)


def test_same_seed_gives_the_same_bytes(tiny_split: Path, tmp_path: Path) -> None:
    config = generate.SplitConfig("demo", scenes=1, seed=7, scale=0.1, seconds=2.0, workers=1)
    generate.generate_split(tmp_path / "again", config, progress=False)
    assert _tree_hash(tmp_path / "again") == _tree_hash(tiny_split)
    with pytest.raises(FileExistsError):
        generate.generate_split(tmp_path / "again", config, progress=False)


def test_interrupted_run_leaves_no_split_that_looks_complete(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def fail(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(generate, "_write_questions", fail)
    config = generate.SplitConfig("val", scenes=1, seed=3, scale=0.1, seconds=1.0, workers=1)
    with pytest.raises(KeyboardInterrupt):
        generate.generate_split(tmp_path, config, progress=False)
    assert not generate.split_exists(tmp_path, "val")
    assert not list(tmp_path.glob(".partial-*"))
    assert not (tmp_path / "samples").exists() and not (tmp_path / "drivelm_val.json").exists()


def test_splits_use_different_seeds_and_share_a_dataroot() -> None:
    demo, train = generate.default_config("demo"), generate.default_config("train", scenes=3)
    assert (demo.scenes, demo.seed, demo.scale) == (2, 0, 0.5)
    assert train.seed != demo.seed and train.scenes == 3
    assert generate.scene_seed(demo, 0) != generate.scene_seed(train, 0)
    assert generate.scene_seed(demo, 0) != generate.scene_seed(demo, 1)
    assert demo.vehicle != train.vehicle  # file names carry the split


def test_ensure_demo_keeps_an_existing_split(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "v1.0-demo").mkdir()
    monkeypatch.setattr(generate, "generate_split", lambda *a, **k: pytest.fail("must not regenerate"))
    assert generate.ensure_demo(tmp_path, progress=False) == tmp_path


def test_renders_a_car_right_beside_the_ego_camera() -> None:
    """Regression: near-plane clipping of a face close beside a camera adds a vertex; it must fit."""
    from model.data.rig import make_rig
    from model.data.world.generate import SplitConfig, build_scene
    from model.data.world.render import render_cameras

    scene = build_scene(SplitConfig("val", scenes=1, seed=1, scale=0.1, seconds=1.0), 0)
    images = render_cameras(scene.state_at(scene.start_us), make_rig(0.5))
    assert all(image.shape == (450, 800, 3) for image in images.values())


def test_the_default_val_split_holds_every_class_within_the_devkit_ranges(tmp_path: Path) -> None:
    """Four 5 s scenes: each places all ten classes near the ego's start, and in 5 s they stay within
    nuscenes-devkit's class ranges (detection_cvpr_2019), so the ground truth can score mAP 1."""
    config = generate.default_config("val", scale=0.1, workers=1)
    assert (config.scenes, config.seconds) == (4, 5.0)
    generate.generate_split(tmp_path, config, progress=False)
    ranges = {"traffic_cone": 30.0, "barrier": 30.0, "pedestrian": 40.0, "motorcycle": 40.0, "bicycle": 40.0}
    split = TrainSplit(tmp_path)
    within = Counter(
        b.detection_class
        for item in split.items
        for b in split.sample(item.token).boxes
        if b.detection_class is not None and b.distance <= ranges.get(b.detection_class, 50.0)
    )
    assert len(split.items) == 40
    assert set(within) == set(DETECTION_CLASSES)
    assert min(within.values()) >= 10, within

"""The demo world's renderer: cameras, instance ids, visibility and LIDAR on small hand-built worlds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.data.geometry import invert_transform, make_transform, project_points, rot_z, transform_points
from model.data.rig import LIDAR_MOUNT_EGO, make_rig
from model.data.sample import CATEGORY_TO_DETECTION, DataError
from model.data.world.meshes import agent_mesh, prop_mesh
from model.data.world.render import (
    LIDAR_RANGE_M,
    cast_lidar,
    instance_visibility,
    render_cameras,
    render_instance_ids,
)
from model.data.world.state import AgentSpec, AgentState, GroundPolygon, LaneLine, Layout, Prop, WorldState

T_EGO_FROM_LIDAR = make_transform(rot_z(-math.pi / 2), LIDAR_MOUNT_EGO)
SIDEWALK_HEIGHT = 0.15


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _layout(props: tuple[Prop, ...] = ()) -> Layout:
    """A road along x through the origin (extending behind the cameras), a raised sidewalk, markings."""
    xs = np.linspace(-100.0, 150.0, 26)
    return Layout(
        ground=(
            GroundPolygon("grass", _rect(-200, 200, -200, 200), (80, 120, 60)),
            GroundPolygon("road", _rect(-100, 150, -7, 7), (70, 70, 74)),
            GroundPolygon("sidewalk", _rect(-100, 150, -11, -7), (160, 158, 150), height=SIDEWALK_HEIGHT),
            GroundPolygon("crosswalk", _rect(30, 34, -6.8, 6.8), (230, 230, 230)),
        ),
        lane_lines=(
            LaneLine(np.stack([xs, np.full_like(xs, 3.5)], axis=1), (230, 230, 230), 0.15, dashed=True),
            LaneLine(np.stack([xs, np.zeros_like(xs)], axis=1), (220, 180, 40), 0.12, dashed=False),
        ),
        props=props,
    )


LAYOUT = _layout()


def _agent(token: str, x: float, y: float, category: str = "vehicle.car", size=(4.5, 1.9, 1.6), yaw=0.0):
    spec = AgentSpec(token, category, size, (200, 40, 40), token)
    return AgentState(spec, np.array([x, y, size[2] / 2]), yaw, np.zeros(2), "")


def _state(*agents: AgentState, layout: Layout = LAYOUT) -> WorldState:
    return WorldState(layout, tuple(agents), np.eye(4), timestamp=0)


def _front(scale: float = 0.25) -> dict:
    return {"CAM_FRONT": make_rig(scale)["CAM_FRONT"]}


def _pixel_of(point_global: np.ndarray, cam) -> tuple[int, int]:
    proj = project_points(point_global[None], cam.K, cam.T_ego_from_cam, cam.width, cam.height)
    assert proj.in_image[0]
    u, v = proj.uv[0]
    return int(u), int(v)


def test_cameras_shapes_dtypes_and_a_driving_scene():
    rig = make_rig(0.1)
    images = render_cameras(_state(_agent("car", 12.0, 0.0)), rig)
    assert set(images) == set(rig)
    for name, image in images.items():
        assert image.shape == (rig[name].height, rig[name].width, 3) and image.dtype == np.uint8
    front = images["CAM_FRONT"].astype(int)
    sky, ground = front[1].mean(axis=0), front[-1].mean(axis=0)
    assert sky[2] > sky[0]  # bluish sky at the top
    assert abs(ground[0] - ground[2]) < 25 and ground.mean() < sky.mean()  # grey asphalt below


def test_rendering_is_deterministic():
    state = _state(
        _agent("car", 12.0, 0.0), _agent("ped", 8.0, -9.0, "human.pedestrian.adult", (0.7, 0.65, 1.75))
    )
    rig = make_rig(0.1)
    first, second = render_cameras(state, rig), render_cameras(state, rig)
    assert all(first[k].tobytes() == second[k].tobytes() for k in rig)
    a, b = cast_lidar(state, T_EGO_FROM_LIDAR), cast_lidar(state, T_EGO_FROM_LIDAR)
    assert a.points_lidar.tobytes() == b.points_lidar.tobytes() and np.array_equal(a.hit_agent, b.hit_agent)


def test_agent_in_front_shows_up_at_its_projected_location():
    cam = _front(0.25)["CAM_FRONT"]
    car = _agent("car", 15.0, 1.0)
    ids = render_instance_ids(_state(car), {"CAM_FRONT": cam}, scale=1.0)["CAM_FRONT"]
    assert ids.shape == (cam.height, cam.width) and ids.dtype == np.int32
    u, v = _pixel_of(car.center_global, cam)
    assert ids[v, u] == 0
    # The agent covers roughly its projected box and nothing far from it.
    rows, cols = np.nonzero(ids == 0)
    f = cam.K[0, 0]
    assert abs(cols.mean() - u) < 0.1 * f * 4.5 / 15 and cols.max() - cols.min() < f * 2.4 / 13.5
    assert set(np.unique(ids)) == {-1, 0}
    # At a quarter of the size, the map scales with it.
    small = render_instance_ids(_state(car), {"CAM_FRONT": cam}, scale=0.5)["CAM_FRONT"]
    assert small.shape == (round(cam.height / 2), cam.width // 2) and small[v // 2, u // 2] == 0


def test_near_agent_occludes_far_agent():
    near, far = _agent("near", 10.0, 0.0), _agent("far", 25.0, 0.3, "vehicle.truck", (7.0, 2.5, 3.0))
    rig = _front(0.25)
    ids = render_instance_ids(_state(far, near), rig, scale=1.0)["CAM_FRONT"]
    u, v = _pixel_of(far.center_global, rig["CAM_FRONT"])
    assert ids[v, u] == 1  # the near car (index 1) hides the far one's centre
    visibility = instance_visibility(_state(far, near), rig, scale=1.0)
    assert visibility["near"] > 0.98
    assert 0.0 < visibility["far"] < 0.5
    assert instance_visibility(_state(far), rig, scale=1.0)["far"] > 0.98
    # A prop (building) between the camera and an agent hides it as well.
    wall = Prop("building", (6.0, 0.0), (2.0, 12.0, 8.0), 0.0, (180, 170, 160))
    hidden = _state(far, layout=_layout((wall,)))
    assert instance_visibility(hidden, rig, scale=1.0)["far"] == 0.0
    assert not (render_instance_ids(hidden, rig, scale=1.0)["CAM_FRONT"] >= 0).any()


def test_nothing_renders_behind_the_camera():
    rig = _front(0.25)
    empty = render_cameras(_state(), rig)["CAM_FRONT"]
    behind = _state(
        _agent("behind", -8.0, 0.0), _agent("bus", -20.0, 3.0, "vehicle.bus.rigid", (11.0, 2.9, 3.4))
    )
    assert render_cameras(behind, rig)["CAM_FRONT"].tobytes() == empty.tobytes()
    assert (render_instance_ids(behind, rig, scale=1.0)["CAM_FRONT"] == -1).all()
    # An agent beside the car straddles the camera plane: only its part in front is drawn.
    beside = _state(_agent("beside", 1.7, 2.5, size=(6.0, 1.9, 1.6)))
    ids = render_instance_ids(beside, rig, scale=1.0)["CAM_FRONT"]
    cols = np.nonzero(ids == 0)[1]
    assert cols.size and cols.max() < rig["CAM_FRONT"].width // 2  # on the left, never wrapped to the right


def test_agent_changes_the_image_where_it_projects():
    rig = _front(0.25)
    cam = rig["CAM_FRONT"]
    car = _agent("car", 12.0, 0.0)
    with_car = render_cameras(_state(car), rig)["CAM_FRONT"].astype(int)
    without = render_cameras(_state(), rig)["CAM_FRONT"].astype(int)
    u, v = _pixel_of(car.center_global, cam)
    assert np.abs(with_car[v, u] - without[v, u]).sum() > 30
    assert np.array_equal(with_car[:, :20], without[:, :20])  # far from the car nothing changes


def _lidar_global(state: WorldState):
    sweep = cast_lidar(state, T_EGO_FROM_LIDAR)
    points = sweep.points_lidar
    assert points.dtype == np.float32 and points.shape[1] == 5 and sweep.hit_agent.shape == (len(points),)
    T_global_from_lidar = state.T_global_from_ego @ T_EGO_FROM_LIDAR
    return sweep, transform_points(T_global_from_lidar, points[:, :3].astype(np.float64))


def test_lidar_points_lie_on_the_agent_box_and_the_ground():
    car = _agent("car", 10.0, 1.5, yaw=0.3)
    ped = _agent("ped", -6.0, -3.0, "human.pedestrian.adult", (0.7, 0.65, 1.75))
    state = _state(car, ped)
    sweep, xyz = _lidar_global(state)
    points = sweep.points_lidar
    assert 20000 < len(points) <= 32 * 1084
    assert set(np.unique(points[:, 4]).astype(int)) <= set(range(32))
    assert np.all(np.linalg.norm(points[:, :3], axis=1) <= LIDAR_RANGE_M + 1e-3)
    assert np.all((points[:, 3] >= 0) & (points[:, 3] <= 255))
    for index, agent in enumerate(state.agents):
        on = sweep.hit_agent == index
        assert on.sum() > 20, agent.spec.instance_token
        T_box_from_global = invert_transform(make_transform(rot_z(agent.yaw_global), agent.center_global))
        local = transform_points(T_box_from_global, xyz[on])
        assert np.all(np.abs(local) <= np.array(agent.spec.size_lwh) / 2 + 0.01)
    assert set(np.unique(sweep.hit_agent)) == {-1, 0, 1}
    ground = xyz[sweep.hit_agent == -1]
    y, z = ground[:, 1], ground[:, 2]
    assert np.allclose(z[np.abs(y) < 6.9], 0.0, atol=1e-4)
    assert np.allclose(z[(y < -7.2) & (y > -10.9)], SIDEWALK_HEIGHT, atol=1e-4)  # on top of the sidewalk
    curb = (y <= -6.9) & (y >= -7.2)
    assert curb.any() and np.all((z[curb] > -1e-4) & (z[curb] < SIDEWALK_HEIGHT + 1e-4))  # on its face
    # Lane paint reflects more than asphalt.
    paint = sweep.points_lidar[sweep.hit_agent == -1][np.abs(ground[:, 1]) < 0.05, 3]
    asphalt = sweep.points_lidar[sweep.hit_agent == -1][np.abs(ground[:, 1] - 1.7) < 0.5, 3]
    assert paint.mean() > 2 * asphalt.mean()


def test_lidar_sees_only_the_nearer_of_two_agents_on_a_ray():
    near, far = _agent("near", 8.0, 0.0), _agent("far", 20.0, 0.0)
    sweep, xyz = _lidar_global(_state(far, near))
    ahead = np.abs(np.arctan2(xyz[:, 1], xyz[:, 0] - LIDAR_MOUNT_EGO[0])) < 0.05
    # Below the near car's waistline its body blocks every ray; the far car shows above its hood.
    assert np.all(sweep.hit_agent[ahead & (xyz[:, 2] > 0.3) & (xyz[:, 2] < 0.8)] == 1)
    r = np.linalg.norm(sweep.points_lidar[:, :3], axis=1)
    assert (sweep.hit_agent[ahead] == 0).any() and r[ahead & (sweep.hit_agent == 1)].max() < r[
        sweep.hit_agent == 0
    ].min()


CLASS_SIZES = {
    "car": (4.5, 1.9, 1.6),
    "truck": (7.0, 2.5, 3.0),
    "bus": (11.0, 2.9, 3.4),
    "trailer": (11.0, 2.8, 3.8),
    "construction_vehicle": (6.5, 2.8, 3.2),
    "pedestrian": (0.7, 0.65, 1.75),
    "motorcycle": (2.1, 0.8, 1.5),
    "bicycle": (1.7, 0.6, 1.7),
    "traffic_cone": (0.4, 0.4, 0.75),
    "barrier": (2.4, 0.6, 1.0),
}


@pytest.mark.parametrize("category", sorted(CATEGORY_TO_DETECTION))
def test_every_class_mesh_fits_its_box_and_has_several_parts(category):
    size = CLASS_SIZES[CATEGORY_TO_DETECTION[category]]
    for has_rider in (False, True):
        mesh = agent_mesh(category, size, (200, 120, 40), has_rider)
        assert np.all(np.abs(mesh.vertices) <= np.array(size) / 2 + 1e-9)
        assert len(mesh.part_centers) >= 4  # a silhouette, not a box
        assert np.allclose(np.linalg.norm(mesh.normals, axis=1), 1.0)
    assert agent_mesh(category, size, (200, 120, 40)) is agent_mesh(category, tuple(size), (200, 120, 40))


def test_riders_and_children_change_the_mesh():
    bike = agent_mesh("vehicle.bicycle", (1.7, 0.6, 1.7), (30, 150, 80), has_rider=False)
    ridden = agent_mesh("vehicle.bicycle", (1.7, 0.6, 1.7), (30, 150, 80), has_rider=True)
    assert len(ridden.part_centers) > len(bike.part_centers)
    adult = agent_mesh("human.pedestrian.adult", (0.7, 0.65, 1.75), (30, 90, 170))
    child = agent_mesh("human.pedestrian.child", (0.5, 0.45, 1.2), (30, 90, 170))
    assert np.ptp(child.vertices[:, 2]) < np.ptp(adult.vertices[:, 2])


def test_bad_input_gives_clear_errors():
    bad_ground = Layout((GroundPolygon("lava", _rect(0, 1, 0, 1), (255, 0, 0)),), (), ())
    with pytest.raises(DataError, match="ground polygon 0: unknown kind 'lava'"):
        render_cameras(_state(layout=bad_ground), _front(0.1))
    bad_prop = _layout((Prop("statue", (5.0, 5.0), (1.0, 1.0, 2.0), 0.0, (200, 200, 200)),))
    with pytest.raises(DataError, match="layout prop 0"):
        cast_lidar(_state(layout=bad_prop), T_EGO_FROM_LIDAR)
    nan_agent = _agent("nan", float("nan"), 0.0)
    with pytest.raises(DataError, match="agent 0 \\(nan\\)"):
        render_instance_ids(_state(nan_agent), _front(0.1))
    with pytest.raises(ValueError, match="unknown prop kind"):
        prop_mesh("statue", (1.0, 1.0, 1.0), (0, 0, 0))

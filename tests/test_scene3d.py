"""The viser scene: nodes exist and update in place, boxes are one batched node, the heatmap texture
lies on the BEV range with row 0 toward +x, and box picking / descriptions work headless. On a generated
split the world (layout layers and class meshes) follows the ego; on a recorded one there is none."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import viser

from app.heatmap import ColorScale, bev_to_rgba
from app.overlays import box_color
from app.probes import GeneratedWorld
from app.scene3d import SceneView, describe_box, heatmap_pose, pick_box
from app.world3d import SURFACE_Z, class_key, world_meshes
from model.data.geometry import BevGrid, invert_transform, quat_to_matrix, transform_points
from model.data.nuscenes import NuScenes
from model.data.rig import make_rig
from model.data.sample import CAMERA_NAMES, Box3D, CameraView, Sample
from model.data.world.generate import default_config, generate_split


def _box(x: float, y: float, yaw: float = 0.0, category: str = "vehicle.car", token: str = "") -> Box3D:
    return Box3D(
        token=token or f"box-{x}-{y}",
        center_ego=np.array([x, y, 0.8]),
        size_lwh=np.array([4.0, 2.0, 1.6]),
        yaw_ego=yaw,
        category=category,
        attributes=("vehicle.moving",),
        velocity_ego=np.array([3.0, 4.0]),
        instance_token="inst",
    )


def _sample(tmp_path: Path, token: str, boxes: tuple[Box3D, ...], lidar: np.ndarray | None = None) -> Sample:
    cameras = {}
    for i, (name, cam) in enumerate(make_rig(0.1).items()):  # 160 x 90 images
        path = tmp_path / f"{token}_{name}.png"
        cv2.imwrite(str(path), np.full((cam.height, cam.width, 3), 30 * i, np.uint8))
        cameras[name] = CameraView(name, path, cam.K, cam.T_ego_from_cam, cam.width, cam.height)
    lidar_path = None
    if lidar is not None:
        lidar_path = tmp_path / f"{token}.pcd.bin"
        lidar.astype(np.float32).tofile(lidar_path)
    return Sample(token, 0, "scene-tok", "scene-0001", cameras, np.eye(4), boxes, lidar_path=lidar_path)


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        yield srv
    finally:
        srv.stop()


def _scene_node_names(server: viser.ViserServer) -> list[str]:
    """Names of the scene nodes a newly connecting client would be sent."""
    serializer = server.get_scene_serializer()
    names = [m["name"] for _, m in serializer._messages if m["type"].endswith("Message") and "props" in m]
    serializer.serialize()  # unregisters the recorder
    return names


def test_scene_nodes_exist_and_update_in_place(server: viser.ViserServer, tmp_path: Path) -> None:
    grid = BevGrid()
    view = SceneView(server, grid)
    first = _sample(tmp_path, "s1", (_box(10, 0), _box(-8, 3, category="human.pedestrian.adult")))
    lidar = np.zeros((500, 5))
    lidar[:, 0] = np.linspace(-20, 20, 500)
    second = _sample(tmp_path, "s2", tuple(_box(5 * k, -4) for k in range(1, 6)), lidar=lidar)

    view.show_sample(first)
    assert view.boxes.visible and view.boxes.batched_positions.shape == (2, 3)
    assert np.allclose(view.boxes.batched_scales[0], [4.0, 2.0, 1.6])  # viser (x, y, z) = (l, w, h)
    assert np.array_equal(view.boxes.batched_colors[1], box_color(first.boxes[1]))
    assert set(view.frustums) == set(CAMERA_NAMES)
    for name, frustum in view.frustums.items():
        T = first.cameras[name].T_ego_from_cam
        assert np.allclose(frustum.position, T[:3, 3])
        assert np.allclose(quat_to_matrix(frustum.wxyz), T[:3, :3], atol=1e-6)
        assert frustum.image is not None and frustum.image.shape == (90, 160, 3)
    assert not view.heatmap.visible and not view.lidar.visible
    nodes_before = _scene_node_names(server)
    assert sum("/boxes" in n for n in nodes_before) == 1  # all boxes in one batched node

    handles = (view.boxes, view.heatmap, view.lidar, dict(view.frustums))
    texture = bev_to_rgba(np.eye(grid.rows), ColorScale(0.0, 1.0))
    view.show_sample(second, heatmap_rgba=texture)
    assert (view.boxes, view.heatmap, view.lidar, view.frustums) == handles  # same nodes, mutated
    assert view.boxes.batched_positions.shape == (5, 3)
    assert np.allclose(view.boxes.batched_positions[:, 0], [5, 10, 15, 20, 25])
    assert view.headings.points.shape == (5, 2, 3)
    assert view.heatmap.visible and np.array_equal(view.heatmap.image, texture)
    assert view.lidar.visible and view.lidar.points.shape == (500, 3)
    assert _scene_node_names(server) == nodes_before  # no node added or removed

    view.set_boxes_visible(False)
    view.set_heatmap_visible(False)
    view.show_sample(first)
    assert not view.boxes.visible and not view.heatmap.visible and not view.lidar.visible
    view.set_boxes_visible(True)
    assert view.boxes.visible
    view.show_sample(_sample(tmp_path, "empty", ()))
    assert not view.boxes.visible and view.shown_boxes == ()


def _image_point_in_parent(wxyz: np.ndarray, position: np.ndarray, size: tuple[float, float], uv01):
    """Where viser draws the image point at fractional (u, v) (0..1, origin top-left): the client's
    plane is ``render_width`` x ``render_height`` with columns along local +x and rows along local +y."""
    local = np.array([(uv01[0] - 0.5) * size[0], (uv01[1] - 0.5) * size[1], 0.0])
    return quat_to_matrix(wxyz) @ local + position


def test_heatmap_texture_lies_on_the_bev_range(server: viser.ViserServer) -> None:
    grid = BevGrid(rows=40, cols=50, x_range=(-30.0, 50.0), y_range=(-25.0, 25.0))
    view = SceneView(server, grid)
    node = view.heatmap
    size = (node.render_width, node.render_height)
    corner = lambda u, v: _image_point_in_parent(node.wxyz, node.position, size, (u, v))[:2]
    assert np.allclose(corner(0, 0), [50.0, 25.0])  # row 0, col 0: far front, far left
    assert np.allclose(corner(1, 0), [50.0, -25.0])  # last column: far right
    assert np.allclose(corner(0, 1), [-30.0, 25.0])  # last row: far back
    assert node.position[2] > 0
    # A texel's centre lands on its cell's centre.
    row, col = (int(v) for v in grid.ego_to_index(15.0, -7.0))
    texel = ((col + 0.5) / grid.cols, (row + 0.5) / grid.rows)
    texel_ego = _image_point_in_parent(node.wxyz, node.position, size, texel)[:2]
    assert np.allclose(texel_ego, grid.cell_to_ego(row, col))
    assert heatmap_pose(grid).render_height == 80.0
    with pytest.raises(ValueError, match="uint8"):
        view.set_heatmap(np.zeros((4, 4, 3), np.uint8))


def test_pick_box_finds_the_nearest_hit() -> None:
    near, far = _box(10, 0), _box(20, 0)
    boxes = [far, near]
    down = np.array([0.0, 0.0, -1.0])
    assert pick_box(boxes, np.array([10.0, 0.5, 30.0]), down) == 1
    assert pick_box(boxes, np.array([10.0, 5.0, 30.0]), down) is None
    # Along the x axis the ray meets the nearer box first, whichever order the list has.
    assert pick_box(boxes, np.array([0.0, 0.0, 0.8]), np.array([1.0, 0.0, 0.0])) == 1
    assert pick_box(boxes, np.array([0.0, 0.0, 0.8]), np.array([-1.0, 0.0, 0.0])) is None  # pointing away
    assert pick_box(boxes, np.array([20.0, 0.0, 0.8]), np.array([0.0, 1.0, 0.0])) == 0  # starts inside
    # A box turned 90°: 4 m along y, 2 m along x.
    turned = [_box(0, 10, yaw=math.pi / 2)]
    assert pick_box(turned, np.array([0.0, 11.8, 5.0]), down) == 0
    assert pick_box(turned, np.array([1.5, 10.0, 5.0]), down) is None
    assert pick_box([], np.zeros(3), down) is None


def test_clicks_resolve_to_boxes(server: viser.ViserServer, tmp_path: Path) -> None:
    view = SceneView(server, BevGrid())
    boxes = (_box(10, 0, token="a"), _box(-10, 0, token="b"))
    view.show_sample(_sample(tmp_path, "s", boxes), images={})
    assert view.box_of_click(1, (0, 0, 0), (1, 0, 0)).token == "b"  # instance index from the client
    assert view.box_of_click(None, (-10, 0, 30), (0, 0, -1)).token == "b"  # ray fallback
    assert view.box_of_click(None, (0, 30, 30), (0, 0, -1)) is None


def test_describe_box_is_escaped_markdown() -> None:
    text = describe_box(_box(3, 4))
    assert "**car**" in text and "distance: 5.0 m" in text and "speed: 5.0 m/s" in text
    assert "vehicle" in text and "moving" in text
    unknown_velocity = np.array([np.nan, np.nan])
    odd = Box3D("t", np.array([1.0, 0, 0]), np.ones(3), 0.0, "<b>x</b>*_", (), unknown_velocity, "i")
    text = describe_box(odd)
    assert "<b>" not in text and "speed: unknown" in text and "**other**" in text
    assert "\\*" in text and "\\_" in text


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> tuple[NuScenes, GeneratedWorld]:
    """A tiny generated split (one scene, two key frames) and its rebuilt world."""
    root = tmp_path_factory.mktemp("world3d")
    config = default_config("demo", scenes=1, seconds=1.0, scale=0.2, workers=1)
    generate_split(root, config, progress=False)
    dataset = NuScenes(root, config.version)
    world = GeneratedWorld.open(dataset)
    assert isinstance(world, GeneratedWorld), world
    return dataset, world


def _key_frames(dataset: NuScenes) -> list[Sample]:
    scene = dataset.scenes()[0]
    return [dataset.sample(token) for token in dataset.scene_samples(scene.token)]


def test_the_generated_world_follows_the_ego_and_draws_each_object_as_its_class(
    server: viser.ViserServer, generated: tuple[NuScenes, GeneratedWorld]
) -> None:
    dataset, world = generated
    samples = _key_frames(dataset)
    assert len(samples) >= 2 and all(s.boxes for s in samples)
    view = SceneView(server, BevGrid(), world=world)
    view.show_sample(samples[0], images={})
    # Off until asked for: nothing of the world is uploaded, the boxes are solids.
    assert view.has_world and not view.world.visible and not view.world_layers and not view.objects
    assert not view.boxes.wireframe
    view.set_world_visible(True)
    assert view.world.visible
    assert set(view.world_layers) == {"ground", "paint", "props"}
    layers = {name: (node, node.glb_data) for name, node in view.world_layers.items()}
    for sample in samples:
        view.show_sample(sample, images={})
        # The layers' parent carries T_ego_from_global: the ego's global position lands on the origin.
        T_ego_from_global = invert_transform(sample.T_global_from_ego)
        assert np.allclose(quat_to_matrix(view.world.wxyz), T_ego_from_global[:3, :3], atol=1e-6)
        assert np.allclose(view.world.position, T_ego_from_global[:3, 3])
        R, t = quat_to_matrix(view.world.wxyz), view.world.position
        assert np.allclose(R @ sample.T_global_from_ego[:3, 3] + t, 0.0, atol=1e-6)
        # One batched class mesh per class present, one instance per box, on the box.
        shown = {key: node for key, node in view.objects.items() if node.visible}
        assert {key: len(node.batched_positions) for key, node in shown.items()} == Counter(
            class_key(b) for b in sample.boxes
        )
        for key, node in shown.items():
            boxes = [b for b in sample.boxes if class_key(b) == key]
            assert np.allclose(node.batched_positions, [b.center_ego for b in boxes], atol=1e-5)
            assert np.allclose(node.batched_scales, [b.size_lwh for b in boxes], atol=1e-5)
        assert view.boxes.visible and view.boxes.wireframe  # outlines around the meshes
    # The same layer nodes and GLBs: a key frame re-poses the world, it uploads nothing.
    assert {name: (node, node.glb_data) for name, node in view.world_layers.items()} == layers

    view.set_world_visible(False)
    assert not view.world.visible and not any(node.visible for node in view.objects.values())
    assert not view.boxes.wireframe  # translucent solids again, as without a world
    view.set_world_visible(True)
    assert view.world.visible and view.boxes.wireframe


def test_the_ego_drives_on_the_drawn_road(generated: tuple[NuScenes, GeneratedWorld]) -> None:
    dataset, world = generated
    sample = _key_frames(dataset)[0]
    ground = world_meshes(world.scene(sample).network.layout).ground
    corners_ego = transform_points(
        invert_transform(sample.T_global_from_ego), ground.vertices.astype(np.float64)
    )
    triangles = corners_ego.reshape(-1, 3, 3)
    surface = np.isclose(triangles[:, 0, 2], SURFACE_Z, atol=1e-4)
    a, b, c = (triangles[surface, k, :2] for k in range(3))
    side = lambda p, q: (q[:, 0] - p[:, 0]) * (0 - p[:, 1]) - (q[:, 1] - p[:, 1]) * (0 - p[:, 0])  # noqa: E731
    s1, s2, s3 = side(a, b), side(b, c), side(c, a)
    under_ego = ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
    assert under_ego.any()


def test_a_sample_that_does_not_match_its_rebuild_shows_boxes_only(
    server: viser.ViserServer, generated: tuple[NuScenes, GeneratedWorld]
) -> None:
    dataset, world = generated
    sample = _key_frames(dataset)[0]
    moved = sample.T_global_from_ego.copy()
    moved[0, 3] += 5.0
    view = SceneView(server, BevGrid(), world=world)
    view.set_world_visible(True)
    view.show_sample(dataclasses.replace(sample, T_global_from_ego=moved), images={})
    assert not view.has_world and not view.world.visible and view.objects == {}
    assert view.boxes.visible and not view.boxes.wireframe


def test_a_recorded_dataroot_has_no_world_and_lidar_coloured_by_height(
    server: viser.ViserServer, tmp_path: Path
) -> None:
    view = SceneView(server, BevGrid())
    lidar = np.zeros((300, 5))
    lidar[:, 0] = np.linspace(-20, 20, 300)
    lidar[:, 2] = np.linspace(-2.0, 4.0, 300)
    view.show_sample(_sample(tmp_path, "s", (_box(10, 0),), lidar=lidar), images={})
    view.set_lidar_visible(True)
    assert not view.has_world and view.world_layers == {} and view.objects == {}
    assert not view.world.visible and not any("/objects/" in n for n in _scene_node_names(server))
    assert view.boxes.visible and not view.boxes.wireframe
    colors = np.asarray(view.lidar.colors)
    assert view.lidar.visible and len(np.unique(colors, axis=0)) > 50  # low and high points differ

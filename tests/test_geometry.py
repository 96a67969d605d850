"""Rotations, transforms, projection, box corners, the BEV grid and the question semantics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.data.geometry import (
    BOX_EDGES,
    EGO_CENTER_X,
    EGO_SIZE_LWH,
    BevGrid,
    ViewSectors,
    box_corners,
    camera_yaw_in_ego,
    ego_footprints,
    footprints,
    horizontal_fov,
    in_bev_range,
    invert_transform,
    is_moving,
    make_transform,
    matrix_to_quat,
    project_points,
    quat_to_matrix,
    quat_to_yaw,
    rectangles_overlap,
    rot_z,
    transform_points,
    yaw_to_quat,
)
from model.data.rig import FULL_HEIGHT, FULL_WIDTH, make_rig

RNG_SEED = 20260101


def random_unit_quats(n: int) -> np.ndarray:
    q = np.random.default_rng(RNG_SEED).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, :1] < 0, -q, q)  # (n, 4) with w >= 0, matrix_to_quat's convention


# ---------------------------------------------------------------------------------------------
# Rotations and transforms


def test_quat_to_matrix_known_rotation() -> None:
    R = quat_to_matrix(yaw_to_quat(math.pi / 2))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # x turns into y (left)
    np.testing.assert_allclose(R, rot_z(math.pi / 2), atol=1e-12)
    # 90° about x: y turns into z.
    Rx = quat_to_matrix((math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0))
    np.testing.assert_allclose(Rx @ [0, 1, 0], [0, 0, 1], atol=1e-12)


def test_quat_to_matrix_normalises_and_rejects_bad_input() -> None:
    np.testing.assert_allclose(quat_to_matrix((2.0, 0, 0, 2.0)), rot_z(math.pi / 2), atol=1e-12)
    for bad in ((0, 0, 0, 0), (1, 0, 0), (1, math.nan, 0, 0), (math.inf, 0, 0, 0)):
        with pytest.raises(ValueError):
            quat_to_matrix(bad)


def test_quaternion_matrix_round_trip() -> None:
    for q in random_unit_quats(200):
        R = quat_to_matrix(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(matrix_to_quat(R), q, atol=1e-12)


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (0, 1, 1)])
def test_matrix_to_quat_half_turns(axis: tuple[int, ...]) -> None:
    """180° turns have trace -1: the branches of Shepperd's method other than the first."""
    n = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    R = 2 * np.outer(n, n) - np.eye(3)
    q = matrix_to_quat(R)
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-12)
    assert q[0] >= 0


def test_yaw_round_trip_and_wrap() -> None:
    for yaw in np.linspace(-math.pi + 1e-6, math.pi - 1e-6, 37):
        assert quat_to_yaw(yaw_to_quat(yaw)) == pytest.approx(yaw, abs=1e-12)
    assert quat_to_yaw(yaw_to_quat(math.radians(270))) == pytest.approx(math.radians(-90))
    # With pitch, the yaw is still the heading of the rotated x axis (nuScenes' quaternion_yaw).
    R = rot_z(0.7) @ quat_to_matrix((math.cos(0.2), 0, math.sin(0.2), 0))
    assert quat_to_yaw(matrix_to_quat(R)) == pytest.approx(0.7, abs=1e-12)


def test_transforms_compose_and_invert() -> None:
    quats = random_unit_quats(2)
    T_a_from_b = make_transform(quats[0], (1.0, -2.0, 3.0))
    T_b_from_c = make_transform(quat_to_matrix(quats[1]), (0.5, 0.0, -1.0))
    np.testing.assert_allclose(make_transform(quat_to_matrix(quats[0]), (1.0, -2.0, 3.0)), T_a_from_b)
    np.testing.assert_allclose(invert_transform(T_a_from_b) @ T_a_from_b, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(invert_transform(T_a_from_b), np.linalg.inv(T_a_from_b), atol=1e-12)
    points_c = np.random.default_rng(RNG_SEED).normal(size=(5, 3)) * 10
    via_b = transform_points(T_a_from_b, transform_points(T_b_from_c, points_c))
    np.testing.assert_allclose(transform_points(T_a_from_b @ T_b_from_c, points_c), via_b, atol=1e-12)
    # A pure translation moves points; a yaw turns x into y.
    np.testing.assert_allclose(
        transform_points(make_transform(np.eye(3), (1, 2, 3)), [[0, 0, 0]]), [[1, 2, 3]]
    )
    turned = transform_points(make_transform(rot_z(math.pi / 2), (0, 0, 0)), [[1, 0, 0]])
    np.testing.assert_allclose(turned, [[0, 1, 0]], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Cameras


def test_projection_of_the_front_camera() -> None:
    cam = make_rig(1.0)["CAM_FRONT"]
    mount = cam.T_ego_from_cam[:3, 3]
    cx, cy = cam.K[0, 2], cam.K[1, 2]
    points_ego = np.array(
        [
            mount + (10.0, 0.0, 0.0),  # straight ahead: the principal point
            mount + (10.0, 1.0, 0.0),  # to the left: smaller u
            mount + (10.0, 0.0, 1.0),  # above: smaller v
            mount + (-10.0, 0.0, 0.0),  # behind the camera
            mount + (10.0, -100.0, 0.0),  # in front but far outside the image
        ]
    )
    proj = project_points(points_ego, cam.K, cam.T_ego_from_cam, cam.width, cam.height)
    np.testing.assert_allclose(proj.uv[0], (cx, cy), atol=1e-9)
    np.testing.assert_allclose(proj.depth, [10, 10, 10, -10, 10], atol=1e-9)
    assert proj.uv[1, 0] == pytest.approx(cx - cam.K[0, 0] * 0.1) and proj.uv[1, 1] == pytest.approx(cy)
    assert proj.uv[2, 1] == pytest.approx(cy - cam.K[1, 1] * 0.1) and proj.uv[2, 0] == pytest.approx(cx)
    assert proj.in_front.tolist() == [True, True, True, False, True]
    assert proj.in_image.tolist() == [True, True, True, False, False]


def test_projection_image_bounds_and_min_depth() -> None:
    K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 25.0], [0.0, 0.0, 1.0]])
    T_ego_from_cam = np.eye(4)  # camera frame = ego frame here, so depth is z
    # u = 50 + 100 x / z: x = -0.5 gives u = 0 (inside), x = 0.5 gives u = 100 = width (outside).
    points = np.array([[-0.5, 0.0, 1.0], [0.5, 0.0, 1.0], [0.0, -0.25, 1.0], [0.0, 0.25, 1.0], [0, 0, 0.05]])
    proj = project_points(points, K, T_ego_from_cam, width=100, height=50)
    np.testing.assert_allclose(proj.uv[:4], [[0, 25], [100, 25], [50, 0], [50, 50]], atol=1e-9)
    assert proj.in_image.tolist() == [True, False, True, False, True]
    deeper = project_points(points, K, T_ego_from_cam, width=100, height=50, min_depth=0.1)
    assert deeper.in_front.tolist() == [True, True, True, True, False]
    assert not deeper.in_image[4]


def test_rig_fields_of_view_and_headings() -> None:
    rig = make_rig(0.5)
    assert {(c.width, c.height) for c in rig.values()} == {(FULL_WIDTH // 2, FULL_HEIGHT // 2)}
    fov = {name: math.degrees(horizontal_fov(c.K, c.width)) for name, c in rig.items()}
    assert fov == pytest.approx({**dict.fromkeys(rig, 70.0), "CAM_BACK": 110.0})
    yaws = {name: math.degrees(camera_yaw_in_ego(c.T_ego_from_cam)) for name, c in rig.items()}
    expected = {
        "CAM_FRONT": 0.0,
        "CAM_FRONT_LEFT": 55.0,
        "CAM_FRONT_RIGHT": -55.0,
        "CAM_BACK": 180.0,
        "CAM_BACK_LEFT": 110.0,
        "CAM_BACK_RIGHT": -110.0,
    }
    assert yaws == pytest.approx(expected)
    for cam in rig.values():  # cameras look level: their y axis (image down) is ego -z
        np.testing.assert_allclose(cam.T_ego_from_cam[:3, 1], [0, 0, -1], atol=1e-12)
    with pytest.raises(ValueError):
        make_rig(3.0)


# ---------------------------------------------------------------------------------------------
# Boxes


def test_box_corners_follow_the_devkit_order() -> None:
    # nuscenes-devkit Box.corners(): x = l/2 [1,1,1,1,-1,-1,-1,-1], y = w/2 [1,-1,-1,1,1,-1,-1,1],
    # z = h/2 [1,1,-1,-1,1,1,-1,-1]; so 0-3 is the front face and 0, 1, 4, 5 the top.
    corners = box_corners(np.array([10.0, 5.0, 1.0]), np.array([4.0, 2.0, 1.5]), 0.0)
    expected = np.array(
        [
            [12, 6, 1.75],
            [12, 4, 1.75],
            [12, 4, 0.25],
            [12, 6, 0.25],
            [8, 6, 1.75],
            [8, 4, 1.75],
            [8, 4, 0.25],
            [8, 6, 0.25],
        ]
    )
    np.testing.assert_allclose(corners, expected)
    # Turned to face +y, the front face is the one with the largest y.
    turned = box_corners(np.zeros(3), np.array([4.0, 2.0, 1.5]), math.pi / 2)
    np.testing.assert_allclose(turned[0], [-1.0, 2.0, 0.75], atol=1e-12)
    assert np.all(turned[:4, 1] > turned[4:, 1])


def test_box_edges_are_the_twelve_edges() -> None:
    corners = box_corners(np.zeros(3), np.array([4.0, 2.0, 1.5]), 0.3)
    assert len(set(BOX_EDGES)) == 12
    lengths = sorted(round(float(np.linalg.norm(corners[a] - corners[b])), 9) for a, b in BOX_EDGES)
    assert lengths == [1.5] * 4 + [2.0] * 4 + [4.0] * 4


# ---------------------------------------------------------------------------------------------
# The BEV grid


def test_bev_grid_orientation() -> None:
    grid = BevGrid()
    assert grid.cell_x == pytest.approx(2.048) and grid.cell_y == pytest.approx(2.048)
    assert grid.num_cells == 2500
    x, y = grid.cell_to_ego(0, 0)  # far front, far left
    assert (float(x), float(y)) == pytest.approx((51.2 - 1.024, 51.2 - 1.024))
    x, y = grid.cell_to_ego(49, 49)  # far back, far right
    assert (float(x), float(y)) == pytest.approx((-51.2 + 1.024, -51.2 + 1.024))
    # 30 m ahead, 10 m left: row 10 spans x in [28.672, 30.72], column 20 spans y in [8.192, 10.24].
    row, col = grid.ego_to_index(30.0, 10.0)
    assert (int(row), int(col)) == (10, 20)
    assert grid.ego_to_index(30.0, -10.0)[1] > 25 > grid.ego_to_index(30.0, 10.0)[1]  # right = larger col
    assert grid.ego_to_index(-30.0, 0.0)[0] > 25 > grid.ego_to_index(30.0, 0.0)[0]  # behind = larger row
    centers = grid.cell_centers_ego()
    assert centers.shape == (50, 50, 2)
    np.testing.assert_allclose(centers[10, 20], grid.cell_to_ego(10, 20))


def test_bev_grid_round_trip() -> None:
    grid = BevGrid(rows=40, cols=25, x_range=(-30.0, 50.0), y_range=(-20.0, 20.0))
    rc = np.random.default_rng(RNG_SEED).uniform(-0.5, 39.5, size=(100, 2))
    rc[:, 1] = rc[:, 1] * 25 / 40
    x, y = grid.cell_to_ego(rc[:, 0], rc[:, 1])
    row, col = grid.ego_to_cell(x, y)
    np.testing.assert_allclose(np.stack([row, col], 1), rc, atol=1e-9)
    # Every cell centre maps back to its own index.
    rr, cc = np.meshgrid(np.arange(40), np.arange(25), indexing="ij")
    ri, ci = grid.ego_to_index(*grid.cell_to_ego(rr, cc))
    assert np.array_equal(ri, rr) and np.array_equal(ci, cc)
    coarse = BevGrid().with_cells(25, 25)
    assert coarse.cell_x == pytest.approx(4.096) and coarse.x_range == BevGrid().x_range


def test_bev_grid_contains() -> None:
    grid = BevGrid()
    inside = grid.contains(np.array([0.0, 51.2, -51.2, 51.3, 0.0]), np.array([0.0, 51.2, -51.2, 0.0, -51.21]))
    assert inside.tolist() == [True, True, True, False, False]


# ---------------------------------------------------------------------------------------------
# The question semantics


@pytest.fixture(scope="module")
def sectors() -> ViewSectors:
    rig = make_rig(0.25)
    return ViewSectors.from_calibration({n: (c.K, c.T_ego_from_cam, c.width) for n, c in rig.items()})


@pytest.mark.parametrize(
    ("angle_deg", "view"),
    [
        (0, "front"),
        (34, "front"),
        (-34, "front"),
        (36, "front left"),
        (60, "front left"),
        (82, "front left"),  # nearer 55° than 110°
        (83, "back left"),
        (100, "back left"),
        (124, "back left"),
        (126, "back"),  # the back camera owns 180° ± 55°
        (180, "back"),
        (-180, "back"),
        (-126, "back"),
        (-100, "back right"),
        (-90, "back right"),
        (-60, "front right"),
        (-36, "front right"),
        (360, "front"),
    ],
)
def test_view_sectors_of_make_rig(sectors: ViewSectors, angle_deg: float, view: str) -> None:
    a = math.radians(angle_deg)
    assert sectors.view_of_point(20 * math.cos(a), 20 * math.sin(a)) == view


def test_view_sector_masks_partition_the_grid(sectors: ViewSectors) -> None:
    grid = BevGrid(rows=12, cols=12)
    views = ("front", "front left", "front right", "back", "back left", "back right")
    masks = np.stack([sectors.sector_mask(grid, v) for v in views])  # (6, 12, 12)
    assert np.all(masks.sum(axis=0) == 1)
    assert masks[0, 0, 5] and masks[0, 0, 6]  # the far-front middle cells are "front"
    assert masks[3, 11, 5]  # the far-back middle is "back"
    assert masks[1, 0, 0] and masks[2, 0, 11]  # far front-left / front-right corners


def test_view_sectors_need_all_six_cameras() -> None:
    rig = make_rig(0.25)
    cams = {n: (c.K, c.T_ego_from_cam, c.width) for n, c in rig.items() if n != "CAM_BACK_LEFT"}
    with pytest.raises(ValueError, match="CAM_BACK_LEFT"):
        ViewSectors.from_calibration(cams)


def test_is_moving() -> None:
    assert is_moving((0.3, 0.0))
    assert is_moving(np.array([-0.15, 0.15]))  # 0.21 m/s
    assert not is_moving((0.1, 0.1))  # 0.14 m/s
    assert not is_moving((0.2, 0.0))  # the threshold itself is not moving
    assert not is_moving((math.nan, math.nan))
    assert not is_moving((0.0, 0.1, 5.0))  # only the planar part counts


def test_in_bev_range() -> None:
    assert in_bev_range(51.2, -51.2)
    assert in_bev_range(0.0, 0.0)
    assert not in_bev_range(51.3, 0.0)
    assert not in_bev_range(0.0, -60.0)
    assert in_bev_range(20.0, 25.0, limit=30.0) and not in_bev_range(31.0, 0.0, limit=30.0)


# ---------------------------------------------------------------------------------------------
# Footprints and the overlap test


def test_footprints_corners_and_the_ego_footprint() -> None:
    corners = footprints(np.array([1.0, 2.0]), math.pi / 2, 4.0, 2.0)  # heading +y
    np.testing.assert_allclose(corners, [[2.0, 0.0], [2.0, 4.0], [0.0, 4.0], [0.0, 0.0]], atol=1e-12)
    length, width, _ = EGO_SIZE_LWH
    ego = ego_footprints(np.zeros(2), 0.0)  # rear axle at the origin, heading +x
    np.testing.assert_allclose(ego.min(axis=0), [EGO_CENTER_X - length / 2, -width / 2], atol=1e-12)
    np.testing.assert_allclose(ego.max(axis=0), [EGO_CENTER_X + length / 2, width / 2], atol=1e-12)
    grown = ego_footprints(np.zeros((3, 2)), np.zeros(3), margin=0.5)  # batches, grown on every side
    assert grown.shape == (3, 4, 2)
    np.testing.assert_allclose(grown[0].max(axis=0) - ego.max(axis=0), [0.5, 0.5], atol=1e-12)


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def _convex_polygons_overlap(p: np.ndarray, q: np.ndarray) -> bool:
    """Brute force for counter-clockwise convex polygons: some pair of edges cross, or a corner of one
    lies inside the other."""
    for i in range(len(p)):
        a, b = p[i], p[(i + 1) % len(p)]
        for j in range(len(q)):
            c, d = q[j], q[(j + 1) % len(q)]
            if _cross(a, b, c) * _cross(a, b, d) < 0 and _cross(c, d, a) * _cross(c, d, b) < 0:
                return True

    def inside(point: np.ndarray, poly: np.ndarray) -> bool:
        return all(_cross(poly[k], poly[(k + 1) % len(poly)], point) > 0 for k in range(len(poly)))

    return inside(q[0], p) or inside(p[0], q)


def test_rectangles_overlap_agrees_with_brute_force() -> None:
    rng = np.random.default_rng(RNG_SEED)
    n = 3000
    a = footprints(rng.uniform(-1, 1, (n, 2)), rng.uniform(-np.pi, np.pi, n), *rng.uniform(0.2, 5.0, (2, n)))
    b = footprints(rng.uniform(-4, 4, (n, 2)), rng.uniform(-np.pi, np.pi, n), *rng.uniform(0.2, 5.0, (2, n)))
    got = rectangles_overlap(a, b)  # (n,)
    expected = np.array([_convex_polygons_overlap(a[k], b[k]) for k in range(n)])
    assert 0.2 < expected.mean() < 0.8  # both outcomes are well represented
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(rectangles_overlap(b, a), expected)  # symmetric
    # Broadcasting: one rectangle against all of them, and all against all.
    np.testing.assert_array_equal(rectangles_overlap(a[0], b), [_convex_polygons_overlap(a[0], q) for q in b])
    pairwise = rectangles_overlap(a[:20, None], b[None, :30])
    assert pairwise.shape == (20, 30)
    assert pairwise.tolist() == [[_convex_polygons_overlap(p, q) for q in b[:30]] for p in a[:20]]


def test_rectangles_that_only_touch_do_not_overlap() -> None:
    unit = footprints(np.zeros(2), 0.0, 2.0, 2.0)
    assert not rectangles_overlap(unit, footprints(np.array([2.0, 0.0]), 0.0, 2.0, 2.0))
    assert rectangles_overlap(unit, footprints(np.array([1.999, 0.0]), 0.0, 2.0, 2.0))
    # Axis-aligned hulls overlap, the rectangles do not (only SAT's rotated axes see the gap).
    diamond = footprints(np.array([2.3, 2.3]), math.pi / 4, 2.0, 2.0)
    assert not rectangles_overlap(unit, diamond)

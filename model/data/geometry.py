"""Geometry shared by every part of BEVLM Viewer: rotations, rigid transforms, camera projection,
box corners, the ego footprint and the one rectangle-overlap test every collision check uses, the BEV
grid, and the paper's question semantics (view sectors, moving status, range).

Frames follow nuScenes: *global* (world), *ego* (x forward, y left, z up, origin at the rear axle
on the ground), *cam* (x right, y down, z forward). A transform named ``T_a_from_b`` is a (4, 4)
matrix that maps homogeneous points in frame b to frame a. Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# ---------------------------------------------------------------------------------------------
# Rotations and rigid transforms


def quat_to_matrix(q_wxyz: np.ndarray | tuple[float, ...]) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) -> (3, 3) rotation matrix. The quaternion is normalised."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"quaternion must be 4 finite numbers (w, x, y, z), got {q_wxyz!r}")
    n = np.linalg.norm(q)
    if n < 1e-12:
        raise ValueError(f"quaternion has zero norm: {q_wxyz!r}")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def yaw_to_quat(yaw: float) -> np.ndarray:
    """Rotation about +z by ``yaw`` radians -> (w, x, y, z)."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def quat_to_yaw(q_wxyz: np.ndarray | tuple[float, ...]) -> float:
    """Heading (radians, about +z) of the rotated x axis, as nuScenes' ``quaternion_yaw``."""
    R = quat_to_matrix(q_wxyz)
    return math.atan2(R[1, 0], R[0, 0])


def rot_z(yaw: float) -> np.ndarray:
    """(3, 3) rotation about +z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_transform(rotation: np.ndarray, translation: np.ndarray | tuple[float, ...]) -> np.ndarray:
    """Rotation ((3, 3) matrix or (4,) quaternion wxyz) and (3,) translation -> (4, 4) transform."""
    rotation = np.asarray(rotation, dtype=np.float64)
    R = quat_to_matrix(rotation) if rotation.shape == (4,) else rotation
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform without a general matrix inverse."""
    R, t = T[:3, :3], T[:3, 3]
    T_inv = np.eye(4)
    T_inv[:3, :3] = R.T
    T_inv[:3, 3] = -R.T @ t
    return T_inv


def transform_points(T_a_from_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points in frame b -> (N, 3) points in frame a."""
    points_b = np.asarray(points_b, dtype=np.float64)
    return points_b @ T_a_from_b[:3, :3].T + T_a_from_b[:3, 3]


# ---------------------------------------------------------------------------------------------
# Cameras


@dataclass(frozen=True)
class Projection:
    """Result of projecting N points into one camera."""

    uv: np.ndarray  # (N, 2) pixel coordinates, origin top-left, x right, y down
    depth: np.ndarray  # (N,) z in the camera frame (metres)
    in_front: np.ndarray  # (N,) bool: depth > min_depth
    in_image: np.ndarray  # (N,) bool: in front and 0 <= u < width and 0 <= v < height


def project_points(
    points_ego: np.ndarray,
    K: np.ndarray,
    T_ego_from_cam: np.ndarray,
    width: int,
    height: int,
    min_depth: float = 1e-5,
) -> Projection:
    """Project (N, 3) ego-frame points through a pinhole camera with intrinsics K (3, 3)."""
    points_cam = transform_points(invert_transform(T_ego_from_cam), points_ego)
    depth = points_cam[:, 2]
    in_front = depth > min_depth
    safe_depth = np.where(in_front, depth, 1.0)
    uvw = points_cam @ np.asarray(K, dtype=np.float64).T
    uv = uvw[:, :2] / safe_depth[:, None]
    in_image = in_front & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    return Projection(uv=uv, depth=depth, in_front=in_front, in_image=in_image)


def horizontal_fov(K: np.ndarray, width: int) -> float:
    """Horizontal field of view (radians) of a pinhole camera centred at cx."""
    fx, cx = float(K[0, 0]), float(K[0, 2])
    return math.atan2(cx, fx) + math.atan2(width - cx, fx)


def camera_yaw_in_ego(T_ego_from_cam: np.ndarray) -> float:
    """Heading (radians) of the camera's optical axis (+z_cam) in the ego x-y plane."""
    axis_ego = T_ego_from_cam[:3, 2]
    return math.atan2(axis_ego[1], axis_ego[0])


# ---------------------------------------------------------------------------------------------
# Boxes


def box_corners(center: np.ndarray, size_lwh: np.ndarray, yaw: float) -> np.ndarray:
    """(8, 3) corners of a z-up box in nuScenes' order (``Box.corners()``).

    Corners 0-3 face forward (+x of the box), 4-7 face backward; 0,1,4,5 are the top.
    ``size_lwh`` is (length along heading, width, height).
    """
    l, w, h = (float(v) for v in size_lwh)
    x = l / 2 * np.array([1, 1, 1, 1, -1, -1, -1, -1])
    y = w / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1])
    z = h / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1])
    corners_box = np.stack([x, y, z], axis=1)
    return corners_box @ rot_z(yaw).T + np.asarray(center, dtype=np.float64)


# nuScenes' edges for a wireframe drawing of ``box_corners``: front face, back face, the four sides.
BOX_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 0),
    (4, 5), (5, 6), (6, 7), (7, 4),
    (0, 4), (1, 5), (2, 6), (3, 7),
)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# The ego footprint and collisions

# nuScenes' ego (a Renault Zoe, about 4.08 x 1.85 x 1.56 m) and where its box centre sits ahead of the
# ego origin, the rear axle. 1.30 m is the value the generated world (the logged ego's clearances, the
# closed-loop scenarios' reference impacts) was built with; every collision test uses it.
EGO_SIZE_LWH: tuple[float, float, float] = (4.08, 1.85, 1.56)
EGO_CENTER_X = 1.30


def footprints(
    center_xy: np.ndarray, yaw: np.ndarray | float, length: np.ndarray | float, width: np.ndarray | float
) -> np.ndarray:
    """(..., 4, 2) corners of rectangles with ``length`` along heading ``yaw``, counter-clockwise from
    the rear right. The arguments broadcast: (..., 2) centres, (...) headings, lengths and widths."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    fwd = np.stack([c, s], axis=-1) * (np.asarray(length, dtype=np.float64) / 2)[..., None]
    left = np.stack([-s, c], axis=-1) * (np.asarray(width, dtype=np.float64) / 2)[..., None]
    signs_f = np.array([-1, 1, 1, -1])[:, None]
    signs_l = np.array([-1, -1, 1, 1])[:, None]
    center = np.asarray(center_xy, dtype=np.float64)[..., None, :]
    return center + signs_f * fwd[..., None, :] + signs_l * left[..., None, :]


def ego_footprints(rear_axle_xy: np.ndarray, yaw: np.ndarray | float, margin: float = 0.0) -> np.ndarray:
    """(..., 4, 2) the ego's footprint at (..., 2) rear-axle positions with (...) headings, grown by
    ``margin`` on every side."""
    yaw = np.asarray(yaw, dtype=np.float64)
    heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    center = np.asarray(rear_axle_xy, dtype=np.float64) + EGO_CENTER_X * heading
    return footprints(center, yaw, EGO_SIZE_LWH[0] + 2 * margin, EGO_SIZE_LWH[1] + 2 * margin)


def rectangles_overlap(corners_a: np.ndarray, corners_b: np.ndarray) -> np.ndarray:
    """Separating-axis test for batches of rectangles (``footprints``' corners): (..., 4, 2) and
    (..., 4, 2), broadcast -> (...) bool. Rectangles that only touch do not overlap."""
    a, b = np.broadcast_arrays(np.asarray(corners_a, np.float64), np.asarray(corners_b, np.float64))
    overlap = np.ones(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        for i in (0, 1):  # a rectangle has two edge directions; their normals are the candidate axes
            edge = poly[..., i + 1, :] - poly[..., i, :]
            axis = np.stack([-edge[..., 1], edge[..., 0]], axis=-1)[..., None, :]  # (..., 1, 2)
            pa, pb = np.sum(a * axis, axis=-1), np.sum(b * axis, axis=-1)  # (..., 4)
            overlap &= (pa.max(-1) > pb.min(-1)) & (pb.max(-1) > pa.min(-1))
    return overlap


# ---------------------------------------------------------------------------------------------
# The BEV grid


@dataclass(frozen=True)
class BevGrid:
    """A square-celled grid over the ego x-y plane, used by the encoder, tokens, heatmaps and probes.

    Orientation, fixed once for the whole project: the grid reads like a top-down image with the ego
    facing up. Row 0 is the far front (largest x), column 0 is the far left (largest y). So
    ``x = x_max - (row + 0.5) * cell_x`` and ``y = y_max - (col + 0.5) * cell_y``.
    """

    rows: int = 50
    cols: int = 50
    x_range: tuple[float, float] = (-51.2, 51.2)  # metres, ego x (forward)
    y_range: tuple[float, float] = (-51.2, 51.2)  # metres, ego y (left)
    # Metres, the pillar heights the encoder samples. BEVFormer's [-5, 3] is a LiDAR-frame range (origin
    # ~1.8 m above the road); in this ego frame the road is z = 0, so it puts two of four anchors
    # underground. The shipped checkpoints were trained with it; a config may set e.g. [-0.5, 3.5].
    z_range: tuple[float, float] = (-5.0, 3.0)

    @property
    def cell_x(self) -> float:
        """Metres per row (along ego x)."""
        return (self.x_range[1] - self.x_range[0]) / self.rows

    @property
    def cell_y(self) -> float:
        """Metres per column (along ego y)."""
        return (self.y_range[1] - self.y_range[0]) / self.cols

    @property
    def num_cells(self) -> int:
        return self.rows * self.cols

    def with_cells(self, rows: int, cols: int) -> BevGrid:
        """The same metric extent at another resolution (e.g. the token grid after pooling)."""
        return BevGrid(rows, cols, self.x_range, self.y_range, self.z_range)

    def cell_to_ego(self, row: np.ndarray | float, col: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Cell (row, col), fractional allowed, -> ego (x, y) of the cell centre."""
        row, col = np.asarray(row, dtype=np.float64), np.asarray(col, dtype=np.float64)
        x = self.x_range[1] - (row + 0.5) * self.cell_x
        y = self.y_range[1] - (col + 0.5) * self.cell_y
        return x, y

    def ego_to_cell(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Ego (x, y) -> fractional cell (row, col); floor it for the index of the containing cell."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        row = (self.x_range[1] - x) / self.cell_x - 0.5
        col = (self.y_range[1] - y) / self.cell_y - 0.5
        return row, col

    def ego_to_index(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Ego (x, y) -> integer (row, col) of the containing cell (may be outside the grid)."""
        row, col = self.ego_to_cell(x, y)
        return np.floor(row + 0.5).astype(int), np.floor(col + 0.5).astype(int)

    def contains(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """True where ego (x, y) lies inside the grid's extent."""
        x, y = np.asarray(x), np.asarray(y)
        return (
            (x >= self.x_range[0]) & (x <= self.x_range[1]) & (y >= self.y_range[0]) & (y <= self.y_range[1])
        )

    def cell_centers_ego(self) -> np.ndarray:
        """(rows, cols, 2) ego (x, y) of every cell centre."""
        rr, cc = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        x, y = self.cell_to_ego(rr, cc)
        return np.stack([x, y], axis=-1)


# ---------------------------------------------------------------------------------------------
# The paper's question semantics

VIEW_NAMES: dict[str, str] = {
    "CAM_FRONT": "front",
    "CAM_FRONT_LEFT": "front left",
    "CAM_FRONT_RIGHT": "front right",
    "CAM_BACK": "back",
    "CAM_BACK_LEFT": "back left",
    "CAM_BACK_RIGHT": "back right",
}
CAMERA_OF_VIEW: dict[str, str] = {v: k for k, v in VIEW_NAMES.items()}

MOVING_SPEED_MPS = 0.2  # nuScenes: an object is moving when |v| > 0.2 m/s
BEV_RANGE_M = 51.2  # the paper keeps objects with |x| and |y| within 51.2 m


def _wrap(angle: float | np.ndarray) -> float | np.ndarray:
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class ViewSectors:
    """Six view sectors around the ego, derived from a camera rig's calibration.

    The front and back cameras own their full field of view (nuScenes: front [-35°, 35°], back
    110°); the remaining angles on each side go to the nearer side camera by optical-axis heading.
    """

    yaw_by_camera: dict[str, float]  # radians, optical-axis heading in the ego frame
    half_fov_front: float
    half_fov_back: float

    @staticmethod
    def from_calibration(cameras: dict[str, tuple[np.ndarray, np.ndarray, int]]) -> ViewSectors:
        """``cameras``: name -> (K (3, 3), T_ego_from_cam (4, 4), image width)."""
        missing = set(VIEW_NAMES) - set(cameras)
        if missing:
            raise ValueError(f"view sectors need all six cameras; missing {sorted(missing)}")
        yaws = {name: camera_yaw_in_ego(T) for name, (_, T, _) in cameras.items() if name in VIEW_NAMES}
        K_f, _, w_f = cameras["CAM_FRONT"]
        K_b, _, w_b = cameras["CAM_BACK"]
        return ViewSectors(yaws, horizontal_fov(K_f, w_f) / 2, horizontal_fov(K_b, w_b) / 2)

    def camera_of_angle(self, angle: float) -> str:
        """Ego-frame heading (radians, 0 = forward, + = left) -> camera name of its view sector."""
        if abs(_wrap(angle - self.yaw_by_camera["CAM_FRONT"])) <= self.half_fov_front:
            return "CAM_FRONT"
        if abs(_wrap(angle - self.yaw_by_camera["CAM_BACK"])) <= self.half_fov_back:
            return "CAM_BACK"
        sides = ("CAM_FRONT_LEFT", "CAM_BACK_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT")
        return min(sides, key=lambda name: abs(_wrap(angle - self.yaw_by_camera[name])))

    def view_of_point(self, x: float, y: float) -> str:
        """Ego (x, y) -> view name ('front', 'front left', ...)."""
        return VIEW_NAMES[self.camera_of_angle(math.atan2(y, x))]

    def sector_mask(self, grid: BevGrid, view: str) -> np.ndarray:
        """(rows, cols) bool mask of the BEV cells whose centre lies in ``view`` (for region probes)."""
        centers = grid.cell_centers_ego()
        angles = np.arctan2(centers[..., 1], centers[..., 0])
        target = CAMERA_OF_VIEW[view]
        flat = [self.camera_of_angle(float(a)) == target for a in angles.ravel()]
        return np.array(flat, dtype=bool).reshape(grid.rows, grid.cols)


def is_moving(velocity_xy: np.ndarray | tuple[float, float]) -> bool:
    """nuScenes' moving status: planar speed above 0.2 m/s (NaN velocity counts as not moving)."""
    v = np.asarray(velocity_xy, dtype=np.float64)[:2]
    return bool(np.all(np.isfinite(v)) and np.hypot(v[0], v[1]) > MOVING_SPEED_MPS)


def in_bev_range(x: float, y: float, limit: float = BEV_RANGE_M) -> bool:
    """The paper's filter: keep objects with |x| <= 51.2 m and |y| <= 51.2 m in the ego frame."""
    return abs(x) <= limit and abs(y) <= limit

"""The demo world's sensors: six RGB cameras, instance-id maps and a spinning LIDAR, each a pure function
of (world state, sensor poses), so the closed-loop evaluation can re-render at every simulated step.

Cameras: a sky gradient; the ground (grass, roads, lane markings, curbs, sidewalks, zebra crossings) as
polygons clipped against the near plane and filled with OpenCV, textured by world-anchored noise; soft
contact shadows; agents and props as convex-part meshes (``meshes.py``) with Lambert shading, drawn
with the painter's algorithm in an order made exact by separating planes: between an object's convex
parts (``PolyMesh.part_order``) and between objects, which stand on the ground with disjoint footprints
(vertical planes from the separating-axis test; overlapping footprints fall back to distance). The
ground is drawn first: objects stand on it. Haze from per-pixel depth blends to the horizon colour.

LIDAR: 32 beams at the HDL-32E elevations, ray-cast against the ground (sidewalk tops at their height),
the boxes of every mesh part (ellipsoids for heads and tree crowns) of agents and props, up to 70 m.

Frames: global (x east, y north, z up), ego from ``state.T_global_from_ego``, cameras from
``RigCamera.T_ego_from_cam`` (x right, y down, z forward). Pixel (col, row) covers [col, col + 1) in u.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from model.data.geometry import invert_transform, rot_z
from model.data.rig import RigCamera
from model.data.sample import CATEGORY_TO_DETECTION, DataError
from model.data.world.meshes import PolyMesh, agent_mesh, draw_order, prop_mesh
from model.data.world.state import AgentState, Layout, PerLayout, WorldState

MAX_RANGE_M = 120.0  # cameras cull objects whose centre is farther than this
LIDAR_RANGE_M = 70.0
HDL32E_ELEVATION_DEG = (-30.67, 10.67)  # lowest and highest beam; beams are evenly spaced between

GROUND_KINDS = ("grass", "road", "sidewalk", "crosswalk")
DEFAULT_GROUND_RGB = (92, 118, 66)  # grass beyond the layout's polygons

_NEAR_OBJECT = 0.1  # metres; near plane for meshes
_NEAR_GROUND = 0.5  # metres; the ground within 0.5 m of a camera's plane is never in view
_FOG_DISTANCE = 95.0  # metres; haze = 1 - exp(-(depth / d)^2)
_SHIFT = 4  # sub-pixel bits for OpenCV polygon filling
_ONE = 1 << _SHIFT
_MAX_COORD = float(1 << (30 - _SHIFT))  # keeps fixed-point coordinates inside int32
_SHADOW = 0.55  # ground brightness under an object
_TINY_PX = 64  # objects whose screen box is smaller are drawn without ordering their parts
_DASH_M, _GAP_M = 3.0, 6.0
_STRIPE_M, _STRIPE_GAP_M = 0.5, 0.5

# Texture: world-anchored luminance noise, fine grain (asphalt) and large patches (grass, wear).
_FINE_TEXEL_M, _COARSE_TEXEL_M = 0.05, 0.8
_FINE_AMPLITUDE, _COARSE_AMPLITUDE = 0.10, 0.08
_FINE_FADE_M = 30.0  # fine grain fades out with distance, where it would only alias


def _noise_tile(seed: int, sigma: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tile = rng.standard_normal((256, 256)).astype(np.float32)
    # Blur a 3x3 repeat and keep the centre so the tile stays seamless (OpenCV blurs lack BORDER_WRAP).
    tile = cv2.GaussianBlur(np.tile(tile, (3, 3)), (0, 0), sigma)[256:512, 256:512]
    return np.clip(tile / tile.std(), -2.5, 2.5) / 2.5


_FINE_NOISE = _noise_tile(20240601, 0.7)
_COARSE_NOISE = _noise_tile(20240602, 3.0)

# Ground codes for the LIDAR's surface map, and their reflectivity (nuScenes intensity scale).
_CODE_NONE, _CODE_GRASS, _CODE_ROAD, _CODE_SIDEWALK, _CODE_PAINT = 0, 1, 2, 3, 4
_GROUND_INTENSITY = np.array([9.0, 9.0, 14.0, 26.0, 95.0], dtype=np.float32)
_CODE_OF_KIND = {
    "grass": _CODE_GRASS,
    "road": _CODE_ROAD,
    "sidewalk": _CODE_SIDEWALK,
    "crosswalk": _CODE_ROAD,
}
_LIDAR_CELL_M = 0.1


@dataclass(frozen=True)
class LidarSweep:
    """One LIDAR sweep as nuScenes' ``.pcd.bin`` stores it, plus what each point hit."""

    # (N, 5) float32: x, y, z (lidar frame), intensity 0..255, ring (0 = lowest beam)
    points_lidar: np.ndarray
    hit_agent: np.ndarray  # (N,) int32 index into state.agents, -1 = ground or prop


# ---------------------------------------------------------------------------------------------
# Light


@dataclass(frozen=True)
class _Light:
    sun_global: np.ndarray  # (3,) unit vector towards the sun
    ambient: float
    diffuse: float
    tint: np.ndarray  # (3,) colour of the light
    sky_zenith: np.ndarray  # (3,) RGB in [0, 1]
    sky_horizon: np.ndarray  # (3,) RGB in [0, 1]; also the haze colour

    def shade(self, normals_global: np.ndarray) -> np.ndarray:
        """(N, 3) unit normals -> (N, 3) light factor (Lambert sun + sky ambient brighter from above)."""
        lambert = np.maximum(normals_global @ self.sun_global, 0.0)
        sky = self.ambient * (0.8 + 0.2 * normals_global[:, 2])
        return (sky + self.diffuse * lambert)[:, None] * self.tint[None, :]


def _light(time_of_day: float) -> _Light:
    if not 0.0 <= time_of_day <= 1.0:
        raise DataError(f"world state: time_of_day must be in [0, 1], got {time_of_day}")
    t = float(time_of_day)
    elevation = math.radians(22.0 + 38.0 * t)
    azimuth = math.radians(140.0)
    sun = np.array(
        [
            math.cos(elevation) * math.cos(azimuth),
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
        ]
    )
    lerp = lambda a, b: np.asarray(a) + (np.asarray(b) - np.asarray(a)) * t
    return _Light(
        sun_global=sun,
        ambient=0.55 + 0.07 * t,
        diffuse=0.5,
        tint=lerp((1.0, 0.86, 0.72), (1.0, 1.0, 1.0)),
        sky_zenith=lerp((0.22, 0.30, 0.55), (0.30, 0.50, 0.86)),
        sky_horizon=lerp((0.93, 0.74, 0.56), (0.80, 0.86, 0.93)),
    )


# ---------------------------------------------------------------------------------------------
# Scene objects and the static layout's geometry (built once per Layout object)


@dataclass(frozen=True)
class _Object:
    mesh: PolyMesh
    R_global_from_box: np.ndarray  # (3, 3)
    center_global: np.ndarray  # (3,)
    half_lw: tuple[float, float]  # half the box's length and width (its footprint)
    agent: int  # index into state.agents; -1 for a prop


@dataclass(frozen=True)
class _GroundLayer:
    """Ground items drawn in one pass: large polygons (any shape) and small convex quads."""

    polygons: tuple[np.ndarray, ...]  # each (N, 3) global
    polygon_rgb: tuple[tuple[int, int, int], ...]
    quads: np.ndarray  # (Q, 4, 3) global
    quad_rgb: np.ndarray  # (Q, 3) float
    quad_normals: np.ndarray | None  # (Q, 3) for vertical quads (curbs), culled when facing away
    code: int  # LIDAR surface code of this layer's items


@dataclass(frozen=True)
class _LayoutGeometry:
    layers: tuple[_GroundLayer, ...]
    props: tuple[_Object, ...]
    prop_shadows: tuple[np.ndarray, ...]  # (8, 3) footprints under tree crowns


def _as_polygon(points: np.ndarray, what: str, min_points: int) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < min_points or not np.all(np.isfinite(pts)):
        raise DataError(
            f"layout {what}: expected ({'N' if min_points > 2 else 'N>=2'}, 2) finite points, got {pts.shape}"
        )
    return pts


def _signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _polyline_quads(xy: np.ndarray, width: float) -> np.ndarray:
    """(N, 2) polyline -> (N-1, 4, 2) quads of a strip ``width`` wide, mitred at the joints."""
    seg = np.diff(xy, axis=0)
    length = np.linalg.norm(seg, axis=1, keepdims=True)
    seg_normal = np.stack([-seg[:, 1], seg[:, 0]], axis=1) / np.maximum(length, 1e-9)
    vertex_normal = np.concatenate([seg_normal[:1], seg_normal[:-1] + seg_normal[1:], seg_normal[-1:]])
    vertex_normal /= np.maximum(np.linalg.norm(vertex_normal, axis=1, keepdims=True), 1e-9)
    # Mitre: stretch the offset so the strip keeps its width at a bend (capped for sharp bends).
    cos_half = np.concatenate([[1.0], np.sum(seg_normal[:-1] * vertex_normal[1:-1], axis=1), [1.0]])
    offset = vertex_normal * (width / 2 / np.clip(cos_half, 0.5, 1.0))[:, None]
    left, right = xy + offset, xy - offset
    return np.stack([left[:-1], left[1:], right[1:], right[:-1]], axis=1)


def _dashes(xy: np.ndarray) -> list[np.ndarray]:
    """Cut a polyline into dash polylines (_DASH_M on, _GAP_M off) along its arc length."""
    seg_len = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg_len)])
    period = _DASH_M + _GAP_M
    pieces = []
    start = 0.0
    while start < arc[-1]:
        end = min(start + _DASH_M, arc[-1])
        inner = (arc > start) & (arc < end)
        s = np.concatenate([[start], arc[inner], [end]])
        pts = np.stack([np.interp(s, arc, xy[:, 0]), np.interp(s, arc, xy[:, 1])], axis=1)
        if end - start > 0.05:
            pieces.append(pts)
        start += period
    return pieces


def _clip_convex(poly: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Clip a (N, 2) polygon by a counter-clockwise convex (M, 2) polygon (Sutherland-Hodgman)."""
    out = poly
    for i in range(len(clip)):
        a, b = clip[i], clip[(i + 1) % len(clip)]
        edge = b - a
        side = edge[0] * (out[:, 1] - a[1]) - edge[1] * (out[:, 0] - a[0])  # >= 0: inside (left of edge)
        result = []
        for k in range(len(out)):
            p, q, sp, sq = out[k], out[(k + 1) % len(out)], side[k], side[(k + 1) % len(out)]
            if sp >= 0:
                result.append(p)
            if (sp >= 0) != (sq >= 0):
                result.append(p + (q - p) * (sp / (sp - sq)))
        if len(result) < 3:
            return np.zeros((0, 2))
        out = np.array(result)
    return out


def _zebra_stripes(xy: np.ndarray) -> list[np.ndarray]:
    """Stripes across a crosswalk polygon: bars along its short side, repeated along its long side."""
    center = xy.mean(axis=0)
    _, _, vt = np.linalg.svd(xy - center)
    long_axis, short_axis = vt[0], vt[1]
    a = (xy - center) @ long_axis
    b = (xy - center) @ short_axis
    ccw = xy if _signed_area(xy) > 0 else xy[::-1]
    stripes = []
    s = a.min() + _STRIPE_GAP_M / 2
    while s + _STRIPE_M <= a.max() + 1e-6:
        corners = [(s, b.min()), (s + _STRIPE_M, b.min()), (s + _STRIPE_M, b.max()), (s, b.max())]
        rect = np.array([center + u * long_axis + v * short_axis for u, v in corners])
        clipped = _clip_convex(rect, ccw)
        if len(clipped) >= 3:
            stripes.append(clipped)
        s += _STRIPE_M + _STRIPE_GAP_M
    return stripes


def _quads_from(polys: list[np.ndarray], z: float) -> np.ndarray:
    """Convex polygons of up to 4+ vertices -> (Q, 4, 3) quads (longer ones are fanned into quads)."""
    quads = []
    for p in polys:
        for k in range(1, len(p) - 1, 2):
            idx = [0, k, k + 1, min(k + 2, len(p) - 1)]
            quads.append(np.concatenate([p[idx], np.full((4, 1), z)], axis=1))
    return np.array(quads).reshape(-1, 4, 3)


def _build_layout_geometry(layout: Layout) -> _LayoutGeometry:
    by_kind: dict[str, list[tuple[np.ndarray, tuple[int, int, int], float]]] = {k: [] for k in GROUND_KINDS}
    for i, g in enumerate(layout.ground):
        if g.kind not in GROUND_KINDS:
            raise DataError(
                f"layout ground polygon {i}: unknown kind {g.kind!r}; expected one of {GROUND_KINDS}"
            )
        xy = _as_polygon(g.polygon_xy, f"ground polygon {i} ({g.kind})", 3)
        by_kind[g.kind].append((xy, g.color_rgb, float(g.height)))

    def flat_layer(kind: str) -> _GroundLayer:
        items = by_kind[kind]
        polys = tuple(np.concatenate([xy, np.full((len(xy), 1), h)], axis=1) for xy, _, h in items)
        return _GroundLayer(
            polys,
            tuple(c for _, c, _ in items),
            np.zeros((0, 4, 3)),
            np.zeros((0, 3)),
            None,
            _CODE_OF_KIND[kind],
        )

    def quad_layer(quads: list[np.ndarray], rgb: list, normals: np.ndarray | None, code: int) -> _GroundLayer:
        q = np.concatenate(quads) if quads else np.zeros((0, 4, 3))
        return _GroundLayer((), (), q, np.array(rgb, dtype=np.float64).reshape(-1, 3), normals, code)

    line_quads, line_rgb = [], []
    for i, line in enumerate(layout.lane_lines):
        xy = _as_polygon(line.polyline_xy, f"lane line {i}", 2)
        pieces = _dashes(xy) if line.dashed else [xy]
        for piece in pieces:
            q2 = _polyline_quads(piece, float(line.width))
            line_quads.append(np.concatenate([q2, np.zeros((*q2.shape[:2], 1))], axis=2))
            line_rgb += [line.color_rgb] * len(q2)

    curb_quads, curb_rgb, curb_normals = [], [], []
    for xy, rgb, h in by_kind["sidewalk"]:
        if h <= 0:
            continue
        ccw = xy if _signed_area(xy) > 0 else xy[::-1]
        a, b = ccw, np.roll(ccw, -1, axis=0)
        edge = b - a
        outward = np.stack([edge[:, 1], -edge[:, 0], np.zeros(len(edge))], axis=1)
        outward /= np.maximum(np.linalg.norm(outward, axis=1, keepdims=True), 1e-9)
        z0, z1 = np.zeros((len(a), 1)), np.full((len(a), 1), h)
        quads = np.stack(
            [np.hstack([a, z0]), np.hstack([b, z0]), np.hstack([b, z1]), np.hstack([a, z1])], axis=1
        )
        curb_quads.append(quads)
        curb_rgb += [tuple(0.72 * c for c in rgb)] * len(quads)
        curb_normals.append(outward)

    stripe_quads, stripe_rgb = [], []
    for xy, rgb, h in by_kind["crosswalk"]:
        q = _quads_from(_zebra_stripes(xy), h)
        stripe_quads.append(q)
        stripe_rgb += [rgb] * len(q)

    layers = (
        flat_layer("grass"),
        flat_layer("road"),
        quad_layer(line_quads, line_rgb, None, _CODE_PAINT),
        quad_layer(
            curb_quads, curb_rgb, np.concatenate(curb_normals) if curb_normals else None, _CODE_SIDEWALK
        ),
        flat_layer("sidewalk"),
        quad_layer(stripe_quads, stripe_rgb, None, _CODE_PAINT),
    )
    layers = tuple(layer for layer in layers if layer.polygons or len(layer.quads))

    props, shadows = [], []
    for i, p in enumerate(layout.props):
        try:
            mesh = prop_mesh(p.kind, p.size_lwh, p.color_rgb)
        except ValueError as e:
            raise DataError(f"layout prop {i}: {e}") from e
        center = np.array([p.center_xy[0], p.center_xy[1], float(p.size_lwh[2]) / 2])
        props.append(_Object(mesh, rot_z(float(p.yaw)), center, (p.size_lwh[0] / 2, p.size_lwh[1] / 2), -1))
        if p.kind == "tree":
            shadows.append(_octagon(center[:2], 0.32 * min(p.size_lwh[0], p.size_lwh[1])))
    return _LayoutGeometry(layers, tuple(props), tuple(shadows))


# The layout's drawable geometry, cached per Layout object (a scene's frames share one).
_layout_geometry: PerLayout[_LayoutGeometry] = PerLayout(_build_layout_geometry)


def _octagon(center_xy: np.ndarray, radius: float, z: float = 0.02) -> np.ndarray:
    a = np.arange(8) * (np.pi / 4)
    return np.stack(
        [center_xy[0] + radius * np.cos(a), center_xy[1] + radius * np.sin(a), np.full(8, z)], axis=1
    )


def _agent_objects(state: WorldState) -> list[_Object]:
    objects = []
    for i, a in enumerate(state.agents):
        center = np.asarray(a.center_global, dtype=np.float64)
        if center.shape != (3,) or not np.all(np.isfinite(center)) or not math.isfinite(a.yaw_global):
            raise DataError(f"world state: agent {i} ({a.spec.instance_token}) has a non-finite pose")
        try:
            mesh = agent_mesh(a.spec.category, a.spec.size_lwh, a.spec.color_rgb, a.spec.has_rider)
        except ValueError as e:
            raise DataError(f"world state: agent {i} ({a.spec.instance_token}): {e}") from e
        objects.append(
            _Object(
                mesh, rot_z(float(a.yaw_global)), center, (a.spec.size_lwh[0] / 2, a.spec.size_lwh[1] / 2), i
            )
        )
    return objects


def _agent_shadow(agent: AgentState) -> np.ndarray:
    """(N, 3) ground footprint that darkens the ground under an agent (at the box's bottom)."""
    L, W, H = (float(v) for v in agent.spec.size_lwh)
    kind = CATEGORY_TO_DETECTION.get(agent.spec.category)
    center = np.asarray(agent.center_global, dtype=np.float64)
    z = center[2] - H / 2 + 0.02
    if kind in ("pedestrian", "traffic_cone"):
        return _octagon(center[:2], 0.38 * min(L, W), z)
    if kind in ("bicycle", "motorcycle"):
        W *= 0.5
    corners = np.array([[L, W], [-L, W], [-L, -W], [L, -W]]) / 2 * 1.03
    xy = corners @ rot_z(float(agent.yaw_global))[:2, :2].T + center[:2]
    return np.concatenate([xy, np.full((4, 1), z)], axis=1)


@dataclass
class _Scene:
    """Per-state data shared by all cameras of one call."""

    state: WorldState
    light: _Light
    layout: _LayoutGeometry
    objects: list[_Object]
    centers: np.ndarray  # (O, 3)
    radii: np.ndarray  # (O,)
    axes: np.ndarray  # (O, 2, 2) each box's x and y axes in the global x-y plane
    half_lw: np.ndarray  # (O, 2)
    agent_of_object: np.ndarray  # (O,) int32
    colors: dict[int, np.ndarray] = field(default_factory=dict)  # object -> (P, 3) uint8 shaded RGB

    def shaded(self, index: int) -> np.ndarray:
        if index not in self.colors:
            o = self.objects[index]
            normals_global = o.mesh.normals @ o.R_global_from_box.T
            rgb = o.mesh.albedo * self.light.shade(normals_global)
            self.colors[index] = np.clip(rgb * 255.0 + 0.5, 0.0, 255.0).astype(np.uint8)
        return self.colors[index]


def _scene(state: WorldState) -> _Scene:
    T = np.asarray(state.T_global_from_ego, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise DataError(f"world state: T_global_from_ego must be a finite (4, 4) matrix, got {T.shape}")
    layout = _layout_geometry(state.layout)
    objects = _agent_objects(state) + list(layout.props)
    centers = np.array([o.center_global for o in objects]).reshape(-1, 3)
    radii = np.array([o.mesh.radius for o in objects])
    axes = np.array([o.R_global_from_box[:2, :2].T for o in objects]).reshape(-1, 2, 2)
    half_lw = np.array([o.half_lw for o in objects], dtype=np.float64).reshape(-1, 2)
    agents = np.array([o.agent for o in objects], dtype=np.int32)
    return _Scene(state, _light(state.time_of_day), layout, objects, centers, radii, axes, half_lw, agents)


# ---------------------------------------------------------------------------------------------
# Per-camera static maps: sky, and where each pixel's ray meets the ground


@dataclass(frozen=True)
class _GroundMaps:
    """Where each pixel's ray meets the ground, for one camera pose relative to the ground plane.

    Texture and shadows are computed at half resolution (``*_lo``) and upsampled: they are smooth.
    """

    ground_lo: np.ndarray  # (3, h, w) float32 camera-frame point where the ray meets z = 0 (0 in the sky)
    fine_amp_lo: np.ndarray  # (h, w) float32 amplitude of the fine grain (fades with distance)
    coarse_amp_lo: np.ndarray  # (h, w) float32
    fog_lo: np.ndarray  # (h, w) float32 haze factor of the ground at the even pixels (0 in the sky)
    is_ground: np.ndarray  # (H, W) bool
    elevation: np.ndarray  # (H, W) float32 ray elevation (radians)


_MAPS_CACHE: dict[tuple, _GroundMaps] = {}
_BACKGROUND_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
_CACHE_LIMIT = 12  # two six-camera rigs


def _camera_key(view: _View) -> tuple:
    # The ground maps depend on the camera's tilt and height over z = 0, not on where the car is (on flat
    # ground a car's yaw leaves that row of the pose exactly unchanged). Exact bytes keep rendering pure.
    return (view.width, view.height, view.K.tobytes(), view.T_global_from_cam[2].tobytes())


def _ray_grid(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) x/z and y/z of the rays through the pixel centres."""
    u = (np.arange(width, dtype=np.float64) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(height, dtype=np.float64) + 0.5 - K[1, 2]) / K[1, 1]
    return np.meshgrid(u, v)


def _ground_hits(
    rx: np.ndarray, ry: np.ndarray, row: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays (rx, ry, 1) vs z_global = 0, with ``row`` the camera's global-z row -> (hit, depth, rise)."""
    rise = row[0] * rx + row[1] * ry + row[2]  # global z change per unit of camera depth
    hit = rise < -1e-9
    depth = np.where(hit, -row[3] / np.where(hit, rise, -1.0), np.inf)
    return hit, depth, rise


def _ground_maps(view: _View, key: tuple) -> _GroundMaps:
    maps = _MAPS_CACHE.get(key)
    if maps is not None:
        return maps
    row = view.T_global_from_cam[2]
    rx, ry = _ray_grid(view.K, view.width, view.height)
    hit, depth, rise = _ground_hits(rx, ry, row)
    fog = np.where(hit, 1.0 - np.exp(-((np.where(hit, depth, 0.0) / _FOG_DISTANCE) ** 2)), 0.0)
    elevation = np.arcsin(np.clip(rise / np.sqrt(rx * rx + ry * ry + 1.0), -1.0, 1.0))
    lo = _half(view)
    rx, ry = _ray_grid(lo.K, lo.width, lo.height)
    hit_lo, depth_lo, _ = _ground_hits(rx, ry, row)
    d = np.where(hit_lo, np.minimum(depth_lo, 4 * MAX_RANGE_M), 0.0)
    ground_lo = np.stack([rx * d, ry * d, d]).astype(np.float32)
    fine = np.where(hit_lo, _FINE_AMPLITUDE * np.exp(-d / _FINE_FADE_M), 0.0).astype(np.float32)
    coarse = np.where(hit_lo, _COARSE_AMPLITUDE, 0.0).astype(np.float32)
    fog_lo = np.ascontiguousarray(fog[::2, ::2], dtype=np.float32)
    maps = _GroundMaps(ground_lo, fine, coarse, fog_lo, hit, elevation.astype(np.float32))
    if len(_MAPS_CACHE) >= _CACHE_LIMIT:
        _MAPS_CACHE.pop(next(iter(_MAPS_CACHE)))
    _MAPS_CACHE[key] = maps
    return maps


def _background(maps: _GroundMaps, light: _Light, key: tuple) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 sky gradient with the default ground below the horizon, and the haze image."""
    full_key = (*key, light.sky_zenith.tobytes(), light.sky_horizon.tobytes(), light.tint.tobytes())
    cached = _BACKGROUND_CACHE.get(full_key)
    if cached is not None:
        return cached
    t = np.clip(maps.elevation / 0.42, 0.0, 1.0) ** 0.65
    sky = (
        light.sky_horizon[None, None, :]
        + (light.sky_zenith - light.sky_horizon)[None, None, :] * t[..., None]
    )
    ground = np.asarray(DEFAULT_GROUND_RGB) / 255.0 * light.shade(np.array([[0.0, 0.0, 1.0]]))[0]
    image = np.where(maps.is_ground[..., None], ground[None, None, :], sky)
    image = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
    haze = np.empty_like(image)
    haze[:] = np.clip(light.sky_horizon * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if len(_BACKGROUND_CACHE) >= _CACHE_LIMIT:
        _BACKGROUND_CACHE.pop(next(iter(_BACKGROUND_CACHE)))
    _BACKGROUND_CACHE[full_key] = (image, haze)
    return image, haze


def _periodic_lookup(
    tile: np.ndarray, texel_m: float, x: np.ndarray, y: np.ndarray, origin: np.ndarray
) -> np.ndarray:
    """Sample a periodic noise tile at global (origin + (x, y)); the origin is reduced by the period
    first so OpenCV's remap sees small coordinates (its wrap-around path is slow)."""
    period = tile.shape[0] * texel_m
    ox, oy = (float(origin[0]) % period) / texel_m, (float(origin[1]) % period) / texel_m
    scale = np.float32(1.0 / texel_m)
    return cv2.remap(
        tile,
        x * scale + np.float32(ox),
        y * scale + np.float32(oy),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )


def _ground_gain(scene: _Scene, view: _View, maps: _GroundMaps) -> np.ndarray:
    """(H, W) float32 brightness factor of the ground: world-anchored texture times contact shadows."""
    lo = _half(view)
    R = view.T_global_from_cam[:2, :3].astype(np.float32)
    g = maps.ground_lo
    x = R[0, 0] * g[0] + R[0, 1] * g[1] + R[0, 2] * g[2]  # global offset from the camera
    y = R[1, 0] * g[0] + R[1, 1] * g[1] + R[1, 2] * g[2]
    origin = view.T_global_from_cam[:2, 3]
    gain = maps.fine_amp_lo * _periodic_lookup(_FINE_NOISE, _FINE_TEXEL_M, x, y, origin)
    gain += maps.coarse_amp_lo * _periodic_lookup(_COARSE_NOISE, _COARSE_TEXEL_M, x, y, origin)
    gain += 1.0
    shadow = np.ones((lo.height, lo.width), dtype=np.float32)
    footprints = [_agent_shadow(a) for a in scene.state.agents] + list(scene.layout.prop_shadows)
    _fill_polygons(shadow, footprints, [_SHADOW] * len(footprints), lo, cv2.LINE_8)
    gain *= cv2.blur(shadow, (3, 3))
    return cv2.resize(gain, (view.width, view.height), interpolation=cv2.INTER_LINEAR)


# ---------------------------------------------------------------------------------------------
# Projection helpers


@dataclass(frozen=True)
class _View:
    """One camera at one instant."""

    K: np.ndarray  # (3, 3)
    width: int
    height: int
    R_cam_from_global: np.ndarray  # (3, 3)
    t_cam_from_global: np.ndarray  # (3,)
    T_global_from_cam: np.ndarray  # (4, 4)

    def to_cam(self, points_global: np.ndarray) -> np.ndarray:
        return points_global @ self.R_cam_from_global.T + self.t_cam_from_global

    def to_pixels(self, points_cam: np.ndarray) -> np.ndarray:
        """(..., 3) camera points in front -> (..., 2) fixed-point pixel coordinates for OpenCV."""
        uvw = points_cam @ self.K.T
        uv = uvw[..., :2] / uvw[..., 2:3]
        # OpenCV puts integer coordinates at pixel centres; ours put them at pixel corners.
        return np.clip((uv - 0.5) * _ONE, -_MAX_COORD, _MAX_COORD).round().astype(np.int32)


def _view(state: WorldState, cam: RigCamera) -> _View:
    T_global_from_cam = np.asarray(state.T_global_from_ego, dtype=np.float64) @ np.asarray(cam.T_ego_from_cam)
    T_cam_from_global = invert_transform(T_global_from_cam)
    K = np.asarray(cam.K, dtype=np.float64)
    return _View(
        K,
        int(cam.width),
        int(cam.height),
        T_cam_from_global[:3, :3],
        T_cam_from_global[:3, 3],
        T_global_from_cam,
    )


def _half(view: _View) -> _View:
    """The same camera at half the resolution (for smooth maps)."""
    width, height = (view.width + 1) // 2, (view.height + 1) // 2
    K = np.diag([width / view.width, height / view.height, 1.0]) @ view.K
    return _View(K, width, height, view.R_cam_from_global, view.t_cam_from_global, view.T_global_from_cam)


def _clip_near(points_cam: np.ndarray, near: float) -> np.ndarray:
    """Clip a (N, 3) camera-frame polygon to z >= near (Sutherland-Hodgman against one plane)."""
    z = points_cam[:, 2]
    inside = z >= near
    if inside.all():
        return points_cam
    out = []
    n = len(points_cam)
    for k in range(n):
        a, b = points_cam[k], points_cam[(k + 1) % n]
        if inside[k]:
            out.append(a)
        if inside[k] != inside[(k + 1) % n]:
            out.append(a + (b - a) * ((near - a[2]) / (b[2] - a[2])))
    return np.array(out) if len(out) >= 3 else np.zeros((0, 3))


def _on_screen(pix: np.ndarray, width: int, height: int) -> np.ndarray:
    """(..., K, 2) fixed-point polygons -> (...,) bool: bounding box overlaps the image."""
    lo, hi = pix.min(axis=-2), pix.max(axis=-2)
    return (hi[..., 0] >= 0) & (lo[..., 0] < width * _ONE) & (hi[..., 1] >= 0) & (lo[..., 1] < height * _ONE)


def _fill_polygons(
    image: np.ndarray, polys_global: list[np.ndarray], colors: list, view: _View, line_type: int
) -> None:
    """Fill large ground polygons (any shape), clipped against the near plane."""
    for poly, color in zip(polys_global, colors, strict=True):
        pc = view.to_cam(poly)
        if pc[:, 2].max() < _NEAR_GROUND:
            continue
        pc = _clip_near(pc, _NEAR_GROUND)
        if len(pc) < 3:
            continue
        pix = view.to_pixels(pc)
        if _on_screen(pix, view.width, view.height):
            cv2.fillPoly(image, [pix], color, line_type, _SHIFT)


def _fill_quads(
    image: np.ndarray,
    quads_global: np.ndarray,
    colors: np.ndarray,
    view: _View,
    line_type: int,
    normals_global: np.ndarray | None = None,
) -> None:
    """Fill many small convex quads (markings, curbs): vectorised projection, near-plane clipping."""
    if not len(quads_global):
        return
    qc = view.to_cam(quads_global.reshape(-1, 3)).reshape(-1, 4, 3)
    # Cull by the nearest corner: a long solid line starts far away but runs right past the camera.
    nearest = np.linalg.norm(qc, axis=2).min(axis=1)
    keep = (qc[..., 2].max(axis=1) >= _NEAR_GROUND) & (nearest < 1.5 * MAX_RANGE_M)
    if normals_global is not None:
        normals_cam = normals_global @ view.R_cam_from_global.T
        keep &= np.einsum("ij,ij->i", normals_cam, qc[:, 0]) < 0
    index = np.flatnonzero(keep)
    if not index.size:
        return
    qc = qc[index]
    whole = qc[..., 2].min(axis=1) >= _NEAR_GROUND
    pix = view.to_pixels(np.where(whole[:, None, None], qc, 1.0))
    visible = whole & _on_screen(pix, view.width, view.height)
    for k in np.flatnonzero(visible):
        cv2.fillConvexPoly(image, pix[k], colors[index[k]].tolist(), line_type, _SHIFT)
    for k in np.flatnonzero(~whole):
        pc = _clip_near(qc[k], _NEAR_GROUND)
        if len(pc) >= 3:
            cv2.fillConvexPoly(image, view.to_pixels(pc), colors[index[k]].tolist(), line_type, _SHIFT)


# ---------------------------------------------------------------------------------------------
# Objects: painter's algorithm between objects (ordered by separating planes), exact inside an object


@dataclass(frozen=True)
class _Projected:
    """One object's front-facing polygons in one view, in the object's own draw order."""

    index: int  # into scene.objects
    polygons: list[np.ndarray]  # each (K, 2) int32 fixed-point pixels
    mesh_polygons: np.ndarray  # (F,) index into the mesh's polygons, same order
    planes: np.ndarray  # (F, 5) depth planes (a, b, c, z_min, z_max): 1/z = a u + b v + c
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 pixels (exclusive), clipped to the image


def _depth_at(planes: np.ndarray, ids: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Depth at pixel centres (u, v) on polygons ``ids``, clamped to each polygon's depth range."""
    p = planes[ids]
    inv_z = p[:, 0] * u + p[:, 1] * v + p[:, 2]
    return np.clip(1.0 / np.maximum(inv_z, 1e-9), p[:, 3], p[:, 4])


def _visible_objects(scene: _Scene, view: _View) -> np.ndarray:
    """Indices of objects whose bounding sphere is within range and meets the view frustum."""
    if not len(scene.objects):
        return np.zeros(0, dtype=np.int64)
    c = view.to_cam(scene.centers)
    r = scene.radii
    fx, fy, cx, cy = view.K[0, 0], view.K[1, 1], view.K[0, 2], view.K[1, 2]
    planes = np.array([[fx, 0, cx], [-fx, 0, view.width - cx], [0, fy, cy], [0, -fy, view.height - cy]])
    planes /= np.linalg.norm(planes, axis=1, keepdims=True)
    inside = np.all(c @ planes.T >= -r[:, None], axis=1)
    ok = inside & (c[:, 2] > _NEAR_OBJECT - r) & (np.linalg.norm(c, axis=1) <= MAX_RANGE_M)
    return np.flatnonzero(ok)


def _boxes_overlap(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(n, 2) lower and upper corners of screen boxes -> (n, n) bool: the boxes overlap."""
    return np.all((lo[:, None, :] < hi[None, :, :]) & (lo[None, :, :] < hi[:, None, :]), axis=2)


def _project_object(scene: _Scene, index: int, view: _View) -> _Projected | None:
    o = scene.objects[index]
    mesh = o.mesh
    R = view.R_cam_from_global @ o.R_global_from_box  # cam from box
    t = view.R_cam_from_global @ o.center_global + view.t_cam_from_global
    verts = mesh.vertices @ R.T + t  # (V, 3)
    normals = mesh.normals @ R.T  # (P, 3)
    offset = np.einsum("ij,ij->i", normals, verts[mesh.polygons[:, 0]])  # (P,) plane n . X = offset
    front = np.flatnonzero(offset < -1e-9)  # facing the camera (which sits at the origin)
    if not front.size:
        return None
    z_poly = verts[:, 2][mesh.polygons[front]]  # (F, K)
    z_min, z_max = z_poly.min(axis=1), z_poly.max(axis=1)
    keep = z_max >= _NEAR_OBJECT
    front, z_min, z_max = front[keep], z_min[keep], z_max[keep]
    if not front.size:
        return None
    in_front = verts[:, 2] >= _NEAR_OBJECT
    pix_verts = view.to_pixels(np.where(in_front[:, None], verts, 1.0))  # (V, 2)
    # Clipping a convex polygon at the near plane adds at most one vertex, so one extra column (a repeat of
    # the last vertex, which draws nothing new) gives every clipped face room.
    pix = pix_verts[mesh.polygons[front]]  # (F, K, 2)
    pix = np.concatenate([pix, pix[:, -1:]], axis=1)  # (F, K + 1, 2)
    K = pix.shape[1]
    valid = np.ones(len(front), dtype=bool)
    for k in np.flatnonzero(z_min < _NEAR_OBJECT):
        # Faces are padded by repeating a vertex; drop the repeats so the clip sees the true polygon.
        face = verts[mesh.polygons[front[k]]]
        face = face[np.r_[True, np.any(face[1:] != face[:-1], axis=1)]]
        clipped = _clip_near(face, _NEAR_OBJECT)
        if len(clipped) < 3:
            valid[k] = False
            continue
        pts = view.to_pixels(clipped)
        pix[k] = np.concatenate([pts, np.repeat(pts[-1:], K - len(pts), axis=0)])
    front, z_min, z_max, pix = front[valid], np.maximum(z_min[valid], _NEAR_OBJECT), z_max[valid], pix[valid]
    if not front.size:
        return None
    lo, hi = pix.min(axis=1) >> _SHIFT, (pix.max(axis=1) >> _SHIFT) + 1  # (F, 2) screen boxes
    x0, y0 = max(int(lo[:, 0].min()), 0), max(int(lo[:, 1].min()), 0)
    x1, y1 = min(int(hi[:, 0].max()) + 1, view.width), min(int(hi[:, 1].max()) + 1, view.height)
    if x1 <= x0 or y1 <= y0:
        return None
    # Inside the object, parts are ordered by their separating planes seen from the camera. Polygons come
    # grouped by part. A few pixels' worth of object needs no order.
    part = mesh.part_of_polygon[front]
    starts = np.flatnonzero(np.diff(part, prepend=-1))
    if len(starts) > 1 and (x1 - x0) * (y1 - y0) > _TINY_PX:
        parts = part[starts]
        overlap = _boxes_overlap(np.minimum.reduceat(lo, starts), np.maximum.reduceat(hi, starts))
        ordered = mesh.part_order(-(R.T @ t), parts, overlap)
        rank = np.empty(mesh.part_of_polygon[-1] + 1, dtype=np.int64)
        rank[ordered] = np.arange(len(ordered))
        order = np.argsort(rank[part], kind="stable")
    else:
        order = np.arange(len(front))
    n_f, d_f, Km = normals[front], offset[front], view.K
    a = n_f[:, 0] / (Km[0, 0] * d_f)
    b = n_f[:, 1] / (Km[1, 1] * d_f)
    c = (n_f[:, 2] - n_f[:, 0] * Km[0, 2] / Km[0, 0] - n_f[:, 1] * Km[1, 2] / Km[1, 1]) / d_f
    planes = np.stack([a, b, c, z_min, z_max], axis=1)
    return _Projected(index, list(pix[order]), front[order], planes[order], (x0, y0, x1, y1))


def _draw_order(scene: _Scene, view: _View, projected: list[_Projected]) -> list[int]:
    """Painter's order (far to near) of the projected objects.

    Objects stand on the ground inside their boxes, so two objects with disjoint footprints are split
    by a vertical plane (found with the separating-axis test on the footprint rectangles): the one on
    the camera's side can only be in front. Objects whose footprints overlap fall back to the distance
    of their centres. Only pairs whose screen boxes overlap constrain the order (a topological sort).
    """
    n = len(projected)
    idx = np.array([p.index for p in projected])
    centers = scene.centers[idx, :2]  # (n, 2)
    axes = np.stack([scene.axes[idx, 0], scene.axes[idx, 1]], axis=1)  # (n, 2, 2): box x, y axes
    half = scene.half_lw[idx]  # (n, 2)
    signs = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    corners = centers[:, None, :] + np.einsum("kc,nc,ncd->nkd", signs, half, axes)  # (n, 4, 2)
    camera = view.T_global_from_cam[:2, 3]
    dist = np.linalg.norm(scene.centers[idx] - view.T_global_from_cam[:3, 3], axis=1)
    # Candidate axes for pair (i, j): both boxes' axes -> (n, n, 4, 2).
    cand = np.concatenate(
        [np.broadcast_to(axes[:, None], (n, n, 2, 2)), np.broadcast_to(axes[None, :], (n, n, 2, 2))], axis=2
    )
    proj_i = np.einsum("ijad,ikd->ijak", cand, corners)  # (n, n, 4, 4)
    proj_j = np.einsum("ijad,jkd->ijak", cand, corners)
    lo_i, hi_i, lo_j, hi_j = proj_i.min(-1), proj_i.max(-1), proj_j.min(-1), proj_j.max(-1)  # (n, n, 4)
    cam_proj = np.einsum("ijad,d->ija", cand, camera)
    i_low = hi_i <= lo_j  # i entirely on the low side of this axis
    j_low = hi_j <= lo_i
    separated = i_low | j_low
    # Camera beyond the gap on j's side -> j may hide i -> i first (and symmetrically).
    i_first_axis = np.where(i_low, cam_proj > (hi_i + lo_j) / 2, cam_proj < (hi_j + lo_i) / 2)
    axis = np.argmax(separated, axis=2)  # first separating axis
    any_sep = np.take_along_axis(separated, axis[..., None], 2)[..., 0]
    i_first = np.where(
        any_sep, np.take_along_axis(i_first_axis, axis[..., None], 2)[..., 0], dist[:, None] > dist[None, :]
    )
    boxes = np.array([p.bbox for p in projected])  # (n, 4)
    before = i_first & _boxes_overlap(boxes[:, :2], boxes[:, 2:])  # [i, j]: i must be drawn before j
    np.fill_diagonal(before, False)
    return [int(k) for k in draw_order(before, dist)]


@dataclass
class _Frame:
    """What the objects left in one view."""

    polygon: np.ndarray  # (H, W) int32 index into ``planes``, -1 where no object
    obj: np.ndarray  # (H, W) int32 index into scene.objects, -1 where no object
    planes: np.ndarray  # (F, 5) depth planes of every drawn polygon
    unoccluded_px: np.ndarray  # (O,) int64 pixels each agent would cover alone (when counted)


def _rasterize_objects(scene: _Scene, view: _View, image: np.ndarray | None, count_alone: bool) -> _Frame:
    """Paint the visible objects far to near into id buffers (and ``image``, when given, in colour)."""
    H, W = view.height, view.width
    polygon_buf = np.full((H, W), -1, dtype=np.int32)
    obj_buf = np.full((H, W), -1, dtype=np.int32)
    unoccluded = np.zeros(len(scene.objects), dtype=np.int64)
    projected = [
        p
        for p in (_project_object(scene, int(i), view) for i in _visible_objects(scene, view))
        if p is not None
    ]
    planes = []
    n_polygons = 0
    for k in _draw_order(scene, view, projected) if projected else []:
        p = projected[k]
        colors = scene.shaded(p.index)[p.mesh_polygons] if image is not None else None
        for f, pts in enumerate(p.polygons):
            cv2.fillConvexPoly(polygon_buf, pts, n_polygons + f, cv2.LINE_8, _SHIFT)
            if colors is not None:
                cv2.fillConvexPoly(image, pts, colors[f].tolist(), cv2.LINE_8, _SHIFT)
        x0, y0, x1, y1 = p.bbox
        region = polygon_buf[y0:y1, x0:x1]
        np.copyto(obj_buf[y0:y1, x0:x1], p.index, where=region >= n_polygons)
        if count_alone and scene.objects[p.index].agent >= 0:
            alone = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
            origin = np.array([x0 * _ONE, y0 * _ONE], dtype=np.int32)
            for pts in p.polygons:
                cv2.fillConvexPoly(alone, pts - origin, 1, cv2.LINE_8, _SHIFT)
            unoccluded[p.index] = int(np.count_nonzero(alone))
        planes.append(p.planes)
        n_polygons += len(p.polygons)
    all_planes = np.concatenate(planes) if planes else np.zeros((0, 5))
    return _Frame(polygon_buf, obj_buf, all_planes, unoccluded)


# ---------------------------------------------------------------------------------------------
# Cameras


def _render_image(scene: _Scene, cam: RigCamera) -> np.ndarray:
    view = _view(scene.state, cam)
    key = _camera_key(view)
    maps = _ground_maps(view, key)
    light = scene.light
    background, haze = _background(maps, light, key)
    image = background.copy()

    ground_light = light.shade(np.array([[0.0, 0.0, 1.0]]))[0]
    for layer in scene.layout.layers:
        colors = [
            tuple(float(min(255.0, c * s)) for c, s in zip(rgb, ground_light, strict=True))
            for rgb in layer.polygon_rgb
        ]
        _fill_polygons(image, list(layer.polygons), colors, view, cv2.LINE_AA)
        if len(layer.quads):
            quad_rgb = np.minimum(layer.quad_rgb * ground_light, 255.0)
            _fill_quads(image, layer.quads, quad_rgb, view, cv2.LINE_AA, layer.quad_normals)
    gain = _ground_gain(scene, view, maps)
    image = cv2.blendLinear(image, np.zeros_like(image), gain, 1.0 - gain)  # image * gain, saturated

    frame = _rasterize_objects(scene, view, image, count_alone=False)
    # Haze from per-pixel depth, computed at half resolution (it is smooth) and upsampled.
    fog_lo = maps.fog_lo.copy()
    ids = frame.polygon[::2, ::2]
    ys, xs = np.nonzero(ids >= 0)
    if ys.size:
        z = _depth_at(frame.planes, ids[ys, xs], 2 * xs + 0.5, 2 * ys + 0.5)
        fog_lo[ys, xs] = 1.0 - np.exp(-np.square(z / _FOG_DISTANCE))
    fog = cv2.resize(fog_lo, (view.width, view.height), interpolation=cv2.INTER_LINEAR)
    return cv2.blendLinear(image, haze, 1.0 - fog, fog)


def render_cameras(state: WorldState, rig: dict[str, RigCamera]) -> dict[str, np.ndarray]:
    """Render every camera of ``rig``: name -> (H, W, 3) uint8 RGB. Deterministic."""
    scene = _scene(state)
    return {name: _render_image(scene, cam) for name, cam in rig.items()}


def _scaled(cam: RigCamera, scale: float) -> RigCamera:
    if not 0.01 <= scale <= 4.0:
        raise ValueError(f"id-map scale must be in [0.01, 4], got {scale}")
    width, height = max(1, round(cam.width * scale)), max(1, round(cam.height * scale))
    S = np.diag([width / cam.width, height / cam.height, 1.0])
    return RigCamera(cam.name, S @ np.asarray(cam.K, dtype=np.float64), cam.T_ego_from_cam, width, height)


def render_instance_ids(
    state: WorldState, rig: dict[str, RigCamera], scale: float = 0.25
) -> dict[str, np.ndarray]:
    """Per camera, (h, w) int32: index into ``state.agents`` of the visible agent, -1 for none/props.

    Rendered at ``scale`` times each camera's size (props occlude agents as in the images).
    """
    scene = _scene(state)
    out = {}
    for name, cam in rig.items():
        frame = _rasterize_objects(scene, _view(state, _scaled(cam, scale)), None, count_alone=False)
        out[name] = np.where(frame.obj >= 0, scene.agent_of_object[np.maximum(frame.obj, 0)], -1).astype(
            np.int32
        )
    return out


def instance_visibility(
    state: WorldState, rig: dict[str, RigCamera], scale: float = 0.25
) -> dict[str, float]:
    """instance_token -> visible fraction in [0, 1] over all cameras: visible pixels / pixels if unoccluded.

    An agent no camera sees at all gets 0.0.
    """
    scene = _scene(state)
    n_agents = len(state.agents)
    visible = np.zeros(n_agents, dtype=np.int64)
    alone = np.zeros(n_agents, dtype=np.int64)
    for cam in rig.values():
        frame = _rasterize_objects(scene, _view(state, _scaled(cam, scale)), None, count_alone=True)
        alone += frame.unoccluded_px[:n_agents]  # agents come first in scene.objects
        ids = frame.obj[frame.obj >= 0]
        visible += np.bincount(ids[ids < n_agents], minlength=n_agents)[:n_agents]
    fraction = np.where(alone > 0, visible / np.maximum(alone, 1), 0.0)
    return {a.spec.instance_token: float(min(1.0, f)) for a, f in zip(state.agents, fraction, strict=True)}


# ---------------------------------------------------------------------------------------------
# LIDAR


def _surface_map(
    layout: _LayoutGeometry, center_xy: np.ndarray, half: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground codes (uint8) and heights (float32) on a grid around ``center_xy``; and its origin (2,)."""
    n = int(math.ceil(2 * half / _LIDAR_CELL_M))
    origin = np.floor(center_xy / _LIDAR_CELL_M) * _LIDAR_CELL_M - half
    codes = np.full((n, n), _CODE_NONE, dtype=np.uint8)
    heights = np.zeros((n, n), dtype=np.float32)
    one = 1 << 2

    def to_cells(points: np.ndarray) -> np.ndarray:
        cells = (points[..., :2] - origin) / _LIDAR_CELL_M - 0.5
        return np.clip(cells * one, -1e8, 1e8).round().astype(np.int32)

    for layer in layout.layers:
        for poly in layer.polygons:
            pts = to_cells(poly)
            cv2.fillPoly(codes, [pts], layer.code, cv2.LINE_8, 2)
            cv2.fillPoly(heights, [pts], float(poly[0, 2]), cv2.LINE_8, 2)
        if len(layer.quads) and layer.quad_normals is None:
            near = np.all(np.abs(layer.quads[..., :2] - center_xy).max(axis=2) < half + 1.0, axis=1)
            for quad in layer.quads[near]:
                pts = to_cells(quad)
                cv2.fillConvexPoly(codes, pts, layer.code, cv2.LINE_8, 2)
                cv2.fillConvexPoly(heights, pts, float(quad[0, 2]), cv2.LINE_8, 2)
    return codes, heights, origin


def _lookup(grid: np.ndarray, origin: np.ndarray, xy: np.ndarray, fill: float) -> np.ndarray:
    n = grid.shape[0]
    col = np.floor((xy[:, 0] - origin[0]) / _LIDAR_CELL_M).astype(np.int64)
    row = np.floor((xy[:, 1] - origin[1]) / _LIDAR_CELL_M).astype(np.int64)
    ok = (col >= 0) & (col < n) & (row >= 0) & (row < n)
    out = np.full(len(xy), fill, dtype=grid.dtype)
    out[ok] = grid[row[ok], col[ok]]
    return out


def _slab(
    o_box: np.ndarray, inv_d: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rays from ``o_box`` (3,) with inverse directions (n, 3) vs boxes (M, 3) -> entry, exit (n, M)."""
    t1 = (lo[None] - o_box) * inv_d[:, None]  # (n, M, 3)
    t2 = (hi[None] - o_box) * inv_d[:, None]
    return np.minimum(t1, t2).max(axis=2), np.maximum(t1, t2).min(axis=2)


def _ray_hits(
    o_box: np.ndarray, d_box: np.ndarray, mesh: PolyMesh, t_limit: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays from ``o_box`` (3,) along ``d_box`` (n, 3), box frame, vs a mesh's parts.

    Returns the rays that hit a part nearer than their ``t_limit`` (n,): (k,) ray indices, distances,
    parts. The mesh's bounding box is tested first, so most rays skip the per-part test.
    """
    inv_d = 1.0 / np.where(np.abs(d_box) < 1e-12, 1e-12, d_box)
    t_in, t_out = _slab(
        o_box, inv_d, mesh.lidar_lo.min(axis=0, keepdims=True), mesh.lidar_hi.max(axis=0, keepdims=True)
    )
    rays = np.flatnonzero((t_out[:, 0] >= np.maximum(t_in[:, 0], 0.0)) & (t_in[:, 0] < t_limit))
    if not rays.size:
        return rays, np.zeros(0), np.zeros(0, dtype=np.int64)
    d_box, inv_d = d_box[rays], inv_d[rays]
    t_near, t_far = _slab(o_box, inv_d, mesh.lidar_lo, mesh.lidar_hi)
    t = np.where((t_far >= t_near) & (t_near > 0), t_near, np.inf)  # (k, M)
    ell = np.flatnonzero(mesh.lidar_is_ellipsoid)
    if ell.size:
        center = (mesh.lidar_lo[ell] + mesh.lidar_hi[ell]) / 2
        radii = (mesh.lidar_hi[ell] - mesh.lidar_lo[ell]) / 2
        q = (o_box - center) / radii  # (E, 3): the unit-sphere frame of each ellipsoid
        e = d_box[:, None] / radii[None]  # (k, E, 3)
        qa = np.einsum("nek,nek->ne", e, e)
        qb = 2 * np.einsum("nek,ek->ne", e, q)
        qc = np.einsum("ek,ek->e", q, q) - 1.0
        disc = qb * qb - 4 * qa * qc
        root = (-qb - np.sqrt(np.maximum(disc, 0.0))) / (2 * qa)
        t[:, ell] = np.where((disc >= 0) & (root > 0), root, np.inf)
    part = np.argmin(t, axis=1)
    t_hit = t[np.arange(len(t)), part]
    closer = t_hit < t_limit[rays]
    return rays[closer], t_hit[closer], part[closer]


def cast_lidar(
    state: WorldState, T_ego_from_lidar: np.ndarray, n_beams: int = 32, n_azimuth: int = 1084
) -> LidarSweep:
    """Ray-cast a spinning LIDAR (HDL-32E elevations) from ``T_ego_from_lidar``; points in the lidar frame.

    Points come in scan order (azimuth-major); rays that hit nothing within 70 m give no point.
    """
    if n_beams < 1 or n_azimuth < 1:
        raise ValueError(f"lidar needs n_beams >= 1 and n_azimuth >= 1, got {n_beams}, {n_azimuth}")
    scene = _scene(state)
    T_global_from_lidar = np.asarray(state.T_global_from_ego, dtype=np.float64) @ np.asarray(
        T_ego_from_lidar, dtype=np.float64
    )
    elevation = np.radians(np.linspace(*HDL32E_ELEVATION_DEG, n_beams))
    azimuth = 2 * np.pi * np.arange(n_azimuth) / n_azimuth
    el, az = np.meshgrid(elevation, azimuth)  # (A, B): azimuth-major scan order
    dirs_lidar = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(
        -1, 3
    )
    ring = np.broadcast_to(np.arange(n_beams), el.shape).reshape(-1)
    origin = T_global_from_lidar[:3, 3]
    dirs = dirs_lidar @ T_global_from_lidar[:3, :3].T  # (N, 3) global
    n_rays = len(dirs)
    best_t = np.full(n_rays, np.inf)
    intensity = np.zeros(n_rays, dtype=np.float32)
    hit_agent = np.full(n_rays, -1, dtype=np.int32)

    # Ground: the z = 0 plane, or the top of a raised polygon (sidewalk) where the ray meets it there.
    down = np.flatnonzero(dirs[:, 2] < -1e-6)
    t0 = -origin[2] / dirs[down, 2]
    near = t0 <= LIDAR_RANGE_M
    down, t0 = down[near], t0[near]
    if down.size:
        codes, heights, grid_origin = _surface_map(scene.layout, origin[:2], LIDAR_RANGE_M + 1.0)
        xy0 = origin[:2] + t0[:, None] * dirs[down, :2]
        h0 = _lookup(heights, grid_origin, xy0, 0.0)
        t_ground = t0.copy()
        raised = np.flatnonzero(h0 > 0)
        if raised.size:
            t1 = (h0[raised] - origin[2]) / dirs[down[raised], 2]
            xy1 = origin[:2] + t1[:, None] * dirs[down[raised], :2]
            on_top = np.abs(_lookup(heights, grid_origin, xy1, 0.0) - h0[raised]) < 1e-3
            t_ground[raised[on_top]] = t1[on_top]
            # The others pass over the road and hit the curb's face: march to where the ray enters it.
            curb = np.flatnonzero(~on_top)
            if curb.size:
                steps = np.linspace(0.0, 1.0, 9)[1:]
                t_step = t1[curb, None] + (t0[raised[curb], None] - t1[curb, None]) * steps  # (c, 8)
                ray = down[raised[curb]]
                xy_step = origin[:2] + t_step[..., None] * dirs[ray, None, :2]
                h_step = _lookup(heights, grid_origin, xy_step.reshape(-1, 2), 0.0).reshape(t_step.shape)
                first = np.argmax(h_step >= h0[raised[curb], None] - 1e-3, axis=1)  # the last step is inside
                t_ground[raised[curb]] = t_step[np.arange(curb.size), first]
        xy = origin[:2] + t_ground[:, None] * dirs[down, :2]
        code = _lookup(codes, grid_origin, xy, _CODE_NONE)
        best_t[down] = t_ground
        # Reflectivity falls off with grazing incidence.
        intensity[down] = _GROUND_INTENSITY[code] * (0.35 + 0.65 * np.abs(dirs[down, 2]))

    # Agents and props: only rays within each object's azimuth window are tested.
    ray_az = np.arctan2(dirs[:, 1], dirs[:, 0])
    by_az = np.argsort(ray_az, kind="stable")
    sorted_az = ray_az[by_az]
    rel = scene.centers - origin
    planar = np.hypot(rel[:, 0], rel[:, 1])
    in_range = np.flatnonzero(planar - scene.radii <= LIDAR_RANGE_M)
    for index in in_range[np.argsort(planar[in_range], kind="stable")]:  # near first: prunes more rays
        o = scene.objects[index]
        if planar[index] <= o.mesh.radius + 0.05:
            candidates = np.arange(n_rays)
        else:
            center_az = math.atan2(rel[index, 1], rel[index, 0])
            half = math.asin(min(1.0, o.mesh.radius / planar[index])) + 1e-3
            lo, hi = center_az - half, center_az + half
            spans = [(lo, hi)]
            if lo < -np.pi:
                spans = [(-np.pi, hi), (lo + 2 * np.pi, np.pi)]
            elif hi > np.pi:
                spans = [(lo, np.pi), (-np.pi, hi - 2 * np.pi)]
            candidates = np.concatenate(
                [
                    by_az[np.searchsorted(sorted_az, a) : np.searchsorted(sorted_az, b, side="right")]
                    for a, b in spans
                ]
            )
        if not candidates.size:
            continue
        R = o.R_global_from_box
        o_box = (origin - o.center_global) @ R  # (3,) the same for every ray
        limit = np.minimum(best_t[candidates], LIDAR_RANGE_M)
        hits, t, part = _ray_hits(o_box, dirs[candidates] @ R, o.mesh, limit)
        rays = candidates[hits]
        best_t[rays] = t
        intensity[rays] = o.mesh.lidar_intensity[part]
        hit_agent[rays] = o.agent

    hit = np.flatnonzero(best_t <= LIDAR_RANGE_M)
    points = np.empty((hit.size, 5), dtype=np.float32)
    points[:, :3] = dirs_lidar[hit] * best_t[hit, None]
    points[:, 3] = np.clip(intensity[hit], 0.0, 255.0)
    points[:, 4] = ring[hit]
    return LidarSweep(points_lidar=points, hit_agent=hit_agent[hit])

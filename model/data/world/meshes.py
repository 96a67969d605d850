"""Low-poly meshes of the demo world's agents and props, built once per (class, size, colour).

Each mesh is a union of convex *parts* made with trimesh primitives (boxes, tapered boxes, cylinders,
frusta, ellipsoids). A part's faces are merged into convex polygons, so one OpenCV ``fillConvexPoly``
draws a whole face. Because every part is convex, its front-facing polygons never overlap each other;
the order *between* parts comes from separating planes computed here once per mesh, which makes the
renderer's painter's algorithm exact inside an object (see ``PolyMesh.part_order``).

Mesh frame = the agent's box frame: centred on the box centre, x along the length (heading), y to the
left, z up; every vertex lies inside ``size_lwh``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import trimesh

from model.data.sample import CATEGORY_TO_DETECTION

RGB = tuple[float, float, float]  # albedo in [0, 1]

# LIDAR reflectivity (nuScenes intensity scale, 0..255) of the surfaces a part can be made of.
REFLECT_PAINT = 45.0
REFLECT_GLASS = 8.0
REFLECT_RUBBER = 4.0
REFLECT_LIGHT = 120.0
REFLECT_CLOTH = 18.0
REFLECT_SKIN = 14.0
REFLECT_RETRO = 200.0  # retro-reflective stripes on cones and barriers
REFLECT_PLASTIC = 60.0
REFLECT_CONCRETE = 30.0
REFLECT_FOLIAGE = 10.0
REFLECT_WOOD = 12.0
REFLECT_METAL = 70.0

_GLASS: RGB = (0.10, 0.13, 0.17)
_TYRE: RGB = (0.06, 0.06, 0.07)
_CHROME: RGB = (0.55, 0.56, 0.58)
_HEADLIGHT: RGB = (1.0, 0.97, 0.85)
_TAILLIGHT: RGB = (1.0, 0.22, 0.08)
_BUMPER: RGB = (0.16, 0.16, 0.17)
_WHITE: RGB = (0.92, 0.92, 0.90)
_SKIN_TONES: tuple[RGB, ...] = (
    (0.93, 0.76, 0.62),
    (0.78, 0.57, 0.42),
    (0.55, 0.38, 0.26),
    (0.36, 0.24, 0.16),
)
_HAIR: tuple[RGB, ...] = ((0.10, 0.07, 0.05), (0.30, 0.20, 0.10), (0.55, 0.42, 0.22), (0.20, 0.20, 0.20))
_TROUSERS: tuple[RGB, ...] = ((0.12, 0.14, 0.22), (0.20, 0.20, 0.22), (0.30, 0.25, 0.18), (0.08, 0.08, 0.09))


@dataclass(frozen=True)
class PolyMesh:
    """A mesh as convex polygons grouped into convex parts, plus the parts' boxes for LIDAR."""

    vertices: np.ndarray  # (V, 3) box frame
    # (P, K) int32 vertex indices of convex faces, each repeating its last index at least once
    polygons: np.ndarray
    normals: np.ndarray  # (P, 3) outward unit normals
    albedo: np.ndarray  # (P, 3) float32 RGB in [0, 1]
    part_of_polygon: np.ndarray  # (P,) int32
    # Separating planes between parts: (n, d) at [i, j] has part i on the side n.x <= d and part j on the
    # side n.x >= d; NaN where the two parts touch in a way no face plane separates.
    part_planes: np.ndarray  # (M, M, 4)
    part_centers: np.ndarray  # (M, 3)
    # What LIDAR sees: the axis-aligned boxes (box frame) of the parts, thin decorations left out.
    lidar_lo: np.ndarray  # (N, 3)
    lidar_hi: np.ndarray  # (N, 3)
    lidar_is_ellipsoid: np.ndarray  # (N,) bool: intersect the box's inscribed ellipsoid instead
    lidar_intensity: np.ndarray  # (N,) float32 reflectivity
    radius: float  # bounding-sphere radius about the box centre

    def part_order(self, camera_box: np.ndarray, parts: np.ndarray, overlap: np.ndarray) -> np.ndarray:
        """Draw order of ``parts`` (indices) seen from ``camera_box`` (3,) in the box frame.

        A ray from the camera crosses a separating plane once, from the camera's side to the other, so
        the part on the camera's side can only be in front: it is drawn after the other one. Only pairs
        whose screen boxes overlap (``overlap``, (n, n) bool) constrain the order.
        """
        if len(parts) == 2:  # most props (trunk and crown, pole and lamp): one plane decides
            i, j = parts
            plane = self.part_planes[i, j]
            if np.isnan(plane[0]):
                i_first = np.linalg.norm(self.part_centers[i] - camera_box) > np.linalg.norm(
                    self.part_centers[j] - camera_box
                )
            else:
                i_first = plane[:3] @ camera_box - plane[3] > 0
            return parts if i_first else parts[::-1]
        planes = self.part_planes[np.ix_(parts, parts)]  # (n, n, 4)
        signed = planes[..., :3] @ camera_box - planes[..., 3]
        dist = np.linalg.norm(self.part_centers[parts] - camera_box, axis=1)  # (n,)
        before = np.where(np.isnan(signed), dist[:, None] > dist[None, :], signed > 0) & overlap
        np.fill_diagonal(before, False)
        return parts[draw_order(before, dist)]


def draw_order(before: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """A painter's order of n items: ``before`` (n, n) bool "i must be drawn before j", ``dist`` (n,)
    breaks ties (far first).

    Longest-path layering of the constraint graph, which respects every constraint. Should the
    constraints form a cycle (possible with the distance fallback, or for items that share a screen
    box without touching on screen), the cycle is broken at its farthest least-constrained item.
    """
    n = len(before)
    level = np.zeros(n, dtype=np.int64)
    for _ in range(n + 1):
        new = np.where(before, level[:, None] + 1, 0).max(axis=0, initial=0)
        if np.array_equal(new, level):
            return np.lexsort((-dist, level))
        level = new
    indegree = before.sum(axis=0)
    remaining = np.ones(n, dtype=bool)
    order = []
    for _ in range(n):
        ready = remaining & (indegree == 0)
        if not ready.any():
            ready = remaining & (indegree == indegree[remaining].min())
        k = int(np.argmax(np.where(ready, dist, -np.inf)))
        order.append(k)
        remaining[k] = False
        indegree -= before[k]
    return np.array(order)


@dataclass(frozen=True)
class _Part:
    mesh: trimesh.Trimesh
    color: RGB
    intensity: float
    top_color: RGB | None = None  # colour of up-facing faces (a car's roof over its glass cabin)
    ellipsoid: bool = False
    lidar: bool = True  # False for thin decorations (window bands, pillars, ribs) LIDAR can skip


# ---------------------------------------------------------------------------------------------
# Primitives (all built in a "ground" frame: z from 0 at the ground to the box height)


def _box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(bounds=np.array([lo, hi], dtype=np.float64))


def _panel(axis: int, at: float, lo: tuple[float, float], hi: tuple[float, float]) -> trimesh.Trimesh:
    """A flat rectangle (a decal: window band, pillar) in the plane ``coordinate[axis] = at``, facing away
    from the box centre; ``lo``/``hi`` bound it along the other two axes in cyclic order (axis+1, axis+2)."""
    a, b = (axis + 1) % 3, (axis + 2) % 3
    corners = np.zeros((4, 3))
    corners[:, axis] = at
    corners[:, a] = [lo[0], hi[0], hi[0], lo[0]]
    corners[:, b] = [lo[1], lo[1], hi[1], hi[1]]  # counter-clockwise about +axis
    faces = np.array([[0, 1, 2], [0, 2, 3]]) if at > 0 else np.array([[0, 2, 1], [0, 3, 2]])
    return trimesh.Trimesh(vertices=corners, faces=faces, process=False)


def _tapered(
    lo: tuple[float, float, float],
    hi: tuple[float, float, float],
    top_x: tuple[float, float],
    top_y: tuple[float, float],
) -> trimesh.Trimesh:
    """A box whose top face is the rectangle ``top_x`` x ``top_y`` (a convex hexahedron)."""
    mesh = _box(lo, hi)
    v = mesh.vertices.copy()
    top = np.isclose(v[:, 2], hi[2])
    v[top, 0] = np.where(np.isclose(v[top, 0], lo[0]), top_x[0], top_x[1])
    v[top, 1] = np.where(np.isclose(v[top, 1], lo[1]), top_y[0], top_y[1])
    mesh.vertices = v
    return mesh


def _beam(
    a: tuple[float, float, float], b: tuple[float, float, float], thick: float, side: float
) -> trimesh.Trimesh:
    """A box from point a to point b: ``side`` wide along y (the box frame's left) and ``thick`` across."""
    a_, b_ = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    x_axis = (b_ - a_) / np.linalg.norm(b_ - a_)
    y_axis = np.array([0.0, 1.0, 0.0]) - x_axis * x_axis[1]
    y_axis /= np.linalg.norm(y_axis)
    z_axis = np.cross(x_axis, y_axis)
    T = np.eye(4)
    T[:3, :3] = np.stack([x_axis, y_axis, z_axis], axis=1)
    T[:3, 3] = (a_ + b_) / 2
    return trimesh.creation.box(extents=(float(np.linalg.norm(b_ - a_)), side, thick), transform=T)


def _cylinder(
    a: tuple[float, float, float], b: tuple[float, float, float], radius: float, sections: int = 10
):
    return trimesh.creation.cylinder(
        radius=radius, segment=np.array([a, b], dtype=np.float64), sections=sections
    )


def _frustum(center_xy: tuple[float, float], z0: float, z1: float, r0: float, r1: float, sections: int = 10):
    mesh = trimesh.creation.cylinder(radius=r0, height=z1 - z0, sections=sections)
    v = mesh.vertices.copy()
    top = v[:, 2] > 0
    v[top, :2] *= r1 / r0
    v += (center_xy[0], center_xy[1], (z0 + z1) / 2)
    mesh.vertices = v
    return mesh


def _ellipsoid(center: tuple[float, float, float], radii: tuple[float, float, float], subdivisions: int = 1):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    mesh.vertices = mesh.vertices * np.asarray(radii) + np.asarray(center)
    return mesh


def _wheel(x: float, y_out: float, y_in: float, radius: float, sections: int = 10) -> trimesh.Trimesh:
    """A wheel whose axle runs along y, from y_in to y_out, touching the ground."""
    return _cylinder((x, y_in, radius), (x, y_out, radius), radius, sections)


def _ring(x: float, z: float, radius: float, tyre: float, width: float, segments: int = 10) -> list:
    """A thin wheel (bicycle) as a ring of short boxes in the x-z plane."""
    parts = []
    for k in range(segments):
        a0, a1 = 2 * math.pi * k / segments, 2 * math.pi * (k + 1) / segments
        r = radius - tyre / 2
        p0 = (x + r * math.cos(a0), 0.0, z + r * math.sin(a0))
        p1 = (x + r * math.cos(a1), 0.0, z + r * math.sin(a1))
        parts.append(_beam(p0, p1, tyre, width))
    return parts


# ---------------------------------------------------------------------------------------------
# Colour helpers


def _rgb(color_rgb: tuple[int, int, int]) -> RGB:
    return (color_rgb[0] / 255.0, color_rgb[1] / 255.0, color_rgb[2] / 255.0)


def _mix(a: RGB, b: RGB, t: float) -> RGB:
    return (a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t)


def _pick(options: tuple[RGB, ...], color_rgb: tuple[int, int, int], salt: int) -> RGB:
    """A secondary colour (skin, hair, trousers) chosen deterministically from the main colour."""
    return options[(color_rgb[0] * 7 + color_rgb[1] * 13 + color_rgb[2] * 31 + salt) % len(options)]


# ---------------------------------------------------------------------------------------------
# Agents. Each builder gets (length, width, height) and returns parts in the ground frame.


def _car(L: float, W: float, H: float, body: RGB) -> list[_Part]:
    r = min(0.34, 0.22 * H, 0.16 * L)
    tyre_w = min(0.24, 0.13 * W)
    xw = 0.30 * L
    belt = min(max(2 * r + 0.25, 0.56 * H), 0.8 * H)
    inner = W / 2 - tyre_w
    parts = [
        _Part(_wheel(x, s * W / 2, s * inner, r), _TYRE, REFLECT_RUBBER) for x in (xw, -xw) for s in (1, -1)
    ]
    # The lower body sits between the wheels (narrower), the upper body spans the full width over them,
    # like fenders; so no two parts intersect and separating planes exist between all of them.
    parts.append(
        _Part(
            _box((-L / 2 + 0.08, -inner, 0.45 * r), (L / 2 - 0.08, inner, 2 * r + 0.02)), body, REFLECT_PAINT
        )
    )
    for sx in (1, -1):  # bumpers
        x0, x1 = sorted((sx * (L / 2 - 0.08), sx * L / 2))
        parts.append(_Part(_box((x0, -inner, 0.45 * r), (x1, inner, 1.3 * r)), _BUMPER, REFLECT_PLASTIC))
    parts.append(
        _Part(_box((-L / 2 + 0.03, -W / 2, 2 * r + 0.02), (L / 2 - 0.03, W / 2, belt)), body, REFLECT_PAINT)
    )
    roof = H - min(0.07, 0.1 * (H - belt))
    top_x, top_y = (-0.255 * L, 0.015 * L), (-0.405 * W, 0.405 * W)
    parts.append(
        _Part(
            _tapered((-0.31 * L, -0.46 * W, belt), (0.17 * L, 0.46 * W, roof), top_x, top_y),
            _GLASS,
            REFLECT_GLASS,
        )
    )
    parts.append(_Part(_box((top_x[0], top_y[0], roof), (top_x[1], top_y[1], H)), body, REFLECT_PAINT))
    lz0, lz1 = belt - min(0.14, 0.4 * (belt - 2 * r)), belt - 0.04
    for s in (1, -1):
        y0, y1 = sorted((s * 0.22 * W, s * 0.44 * W))
        parts.append(_Part(_box((L / 2 - 0.03, y0, lz0), (L / 2, y1, lz1)), _HEADLIGHT, REFLECT_LIGHT))
        parts.append(_Part(_box((-L / 2, y0, lz0), (-L / 2 + 0.03, y1, lz1)), _TAILLIGHT, REFLECT_LIGHT))
    return parts


def _truck(L: float, W: float, H: float, body: RGB) -> list[_Part]:
    r = min(0.52, 0.17 * H, 0.09 * L)
    tyre_w = min(0.32, 0.13 * W)
    inner = W / 2 - tyre_w
    cab_len = min(2.3, 0.32 * L)
    cab_x0 = L / 2 - cab_len
    deck = 2 * r + 0.04
    parts = []
    axles = (L / 2 - 0.5 * cab_len, -L / 2 + 0.22 * L, -L / 2 + 0.22 * L + 2.3 * r)
    for x in axles:
        for s in (1, -1):
            parts.append(_Part(_wheel(x, s * W / 2, s * inner, r), _TYRE, REFLECT_RUBBER))
    parts.append(
        _Part(
            _box((-L / 2 + 0.05, -inner, 0.5 * r), (L / 2 - 0.05, inner, deck)),
            (0.15, 0.15, 0.16),
            REFLECT_METAL,
        )
    )
    cab_mid = deck + 0.45 * (0.86 * H - deck)
    parts.append(_Part(_box((cab_x0, -W / 2, deck), (L / 2 - 0.03, W / 2, cab_mid)), body, REFLECT_PAINT))
    parts.append(
        _Part(
            _tapered(
                (cab_x0, -0.48 * W, cab_mid),
                (L / 2 - 0.05, 0.48 * W, 0.86 * H),
                (cab_x0, L / 2 - 0.35),
                (-0.46 * W, 0.46 * W),
            ),
            _GLASS,
            REFLECT_GLASS,
            top_color=body,
        )
    )
    cargo = _mix(body, _WHITE, 0.65)
    parts.append(_Part(_box((-L / 2, -W / 2, deck), (cab_x0 - 0.15, W / 2, H)), cargo, REFLECT_PAINT))
    for s in (1, -1):
        y0, y1 = sorted((s * 0.28 * W, s * 0.45 * W))
        parts.append(
            _Part(_box((L / 2 - 0.03, y0, deck + 0.05), (L / 2, y1, deck + 0.22)), _HEADLIGHT, REFLECT_LIGHT)
        )
    return parts


def _bus(L: float, W: float, H: float, body: RGB) -> list[_Part]:
    r = min(0.52, 0.15 * H, 0.07 * L)
    tyre_w = min(0.32, 0.12 * W)
    inner = W / 2 - tyre_w
    deck = 2 * r + 0.03
    band0, band1 = max(deck + 0.35, 0.45 * H), 0.86 * H
    parts = []
    for x in (L / 2 - 0.2 * L, -L / 2 + 0.25 * L):
        for s in (1, -1):
            parts.append(_Part(_wheel(x, s * W / 2, s * inner, r), _TYRE, REFLECT_RUBBER))
    parts.append(
        _Part(_box((-L / 2 + 0.1, -inner, 0.45 * r), (L / 2 - 0.1, inner, deck)), body, REFLECT_PAINT)
    )
    parts.append(
        _Part(_box((-L / 2 + 0.03, -W / 2, deck), (L / 2 - 0.03, W / 2, band0)), body, REFLECT_PAINT)
    )
    inset = 0.04
    # The window band is recessed so that the pillars can stand on it without intersecting it.
    parts.append(
        _Part(
            _box((-L / 2 + inset, -W / 2 + inset, band0), (L / 2 - inset, W / 2 - inset, band1)),
            _GLASS,
            REFLECT_GLASS,
        )
    )
    parts.append(_Part(_box((-L / 2, -W / 2, band1), (L / 2, W / 2, H)), body, REFLECT_PAINT))
    n_pillars = max(2, round(L / 1.6))
    for k in range(1, n_pillars):
        x = -L / 2 + k * L / n_pillars
        for s in (1, -1):
            pillar = _panel(1, s * W / 2, (band0, x - 0.07), (band1, x + 0.07))
            parts.append(_Part(pillar, body, REFLECT_PAINT, lidar=False))
    for s in (1, -1):
        y0, y1 = sorted((s * 0.30 * W, s * 0.45 * W))
        parts.append(
            _Part(_box((L / 2 - 0.03, y0, deck + 0.1), (L / 2, y1, deck + 0.25)), _HEADLIGHT, REFLECT_LIGHT)
        )
        parts.append(
            _Part(_box((-L / 2, y0, deck + 0.1), (-L / 2 + 0.03, y1, deck + 0.25)), _TAILLIGHT, REFLECT_LIGHT)
        )
    return parts


def _trailer(L: float, W: float, H: float, body: RGB) -> list[_Part]:
    r = min(0.5, 0.13 * H, 0.06 * L)
    tyre_w = min(0.3, 0.12 * W)
    inner = W / 2 - tyre_w
    floor = 2 * r + 0.25
    inset = 0.03
    parts = []
    for x in (-L / 2 + 0.12 * L, -L / 2 + 0.12 * L + 2.3 * r):
        for s in (1, -1):
            parts.append(_Part(_wheel(x, s * W / 2, s * inner, r), _TYRE, REFLECT_RUBBER))
    frame = (0.18, 0.18, 0.19)
    parts.append(
        _Part(_box((-L / 2 + 0.1, -inner, 2 * r + 0.02), (L / 2 - 0.6, inner, floor)), frame, REFLECT_METAL)
    )
    parts.append(
        _Part(_box((-L / 2, -W / 2 + inset, floor), (L / 2 - 0.6, W / 2 - inset, H)), body, REFLECT_PAINT)
    )
    # Container ribs on both long sides.
    n_ribs = max(2, round(L / 1.3))
    rib = _mix(body, (0.0, 0.0, 0.0), 0.25)
    for k in range(1, n_ribs):
        x = -L / 2 + k * (L - 0.6) / n_ribs
        for s in (1, -1):
            ridge = _panel(1, s * W / 2, (floor + 0.05, x - 0.05), (H - 0.05, x + 0.05))
            parts.append(_Part(ridge, rib, REFLECT_PAINT, lidar=False))
    # Landing legs and the drawbar to the (absent) tractor.
    for s in (1, -1):
        y0, y1 = sorted((s * 0.3 * W, s * 0.36 * W))
        parts.append(
            _Part(
                _box((L / 2 - 0.3 * L, y0, 0.0), (L / 2 - 0.3 * L + 0.15, y1, 2 * r + 0.02)),
                frame,
                REFLECT_METAL,
            )
        )
    parts.append(_Part(_box((L / 2 - 0.6, -0.08, floor - 0.2), (L / 2, 0.08, floor)), frame, REFLECT_METAL))
    return parts


def _construction(L: float, W: float, H: float, body: RGB) -> list[_Part]:
    """An excavator: tracks, a turret with counterweight and cab, and a boom, stick and bucket."""
    track_h = 0.24 * H
    track_w = 0.22 * W
    dark = (0.13, 0.13, 0.14)
    parts = []
    for s in (1, -1):
        y0, y1 = sorted((s * W / 2, s * (W / 2 - track_w)))
        parts.append(
            _Part(
                _tapered((-0.40 * L, y0, 0.0), (0.22 * L, y1, track_h), (-0.46 * L, 0.28 * L), (y0, y1)),
                dark,
                REFLECT_RUBBER,
            )
        )
    parts.append(
        _Part(
            _box((-0.30 * L, -(W / 2 - track_w), 0.05 * H), (0.12 * L, W / 2 - track_w, track_h)),
            dark,
            REFLECT_METAL,
        )
    )
    turret_top = 0.52 * H
    parts.append(
        _Part(_box((-0.46 * L, -0.46 * W, track_h), (0.10 * L, 0.46 * W, turret_top)), body, REFLECT_PAINT)
    )
    parts.append(
        _Part(
            _box((-0.5 * L, -0.44 * W, track_h + 0.05), (-0.46 * L, 0.44 * W, turret_top - 0.05)),
            _mix(body, dark, 0.5),
            REFLECT_PAINT,
        )
    )
    # Cab: a body-coloured base, a glass cabin and a roof.
    cab_x, cab_y = (-0.12 * L, 0.10 * L), (0.06 * W, 0.44 * W)
    cab_mid, cab_roof = turret_top + 0.25 * (0.90 * H - turret_top), 0.87 * H
    parts.append(
        _Part(_box((cab_x[0], cab_y[0], turret_top), (cab_x[1], cab_y[1], cab_mid)), body, REFLECT_PAINT)
    )
    parts.append(
        _Part(
            _box((cab_x[0] + 0.02, cab_y[0] + 0.02, cab_mid), (cab_x[1] - 0.02, cab_y[1] - 0.02, cab_roof)),
            _GLASS,
            REFLECT_GLASS,
        )
    )
    parts.append(
        _Part(_box((cab_x[0], cab_y[0], cab_roof), (cab_x[1], cab_y[1], 0.90 * H)), body, REFLECT_PAINT)
    )
    y_arm = -0.14 * W
    arm_w = 0.18 * W
    shoulder = (0.05 * L, y_arm, turret_top + 0.05)
    elbow = (0.30 * L, y_arm, 0.93 * H)
    wrist = (0.43 * L, y_arm, 0.36 * H)
    parts.append(_Part(_beam(shoulder, elbow, 0.11 * H, arm_w), body, REFLECT_PAINT))
    parts.append(_Part(_beam(elbow, wrist, 0.08 * H, arm_w * 0.8), body, REFLECT_PAINT))
    parts.append(
        _Part(
            _tapered(
                (0.36 * L, y_arm - 0.13 * W, 0.02 * H),
                (0.5 * L, y_arm + 0.13 * W, 0.30 * H),
                (0.40 * L, 0.5 * L),
                (y_arm - 0.14 * W, y_arm + 0.14 * W),
            ),
            dark,
            REFLECT_METAL,
        )
    )
    return parts


def _person(
    L: float,
    W: float,
    H: float,
    jacket: RGB,
    key: tuple[int, int, int],
    child: bool,
) -> list[_Part]:
    """A standing pedestrian facing +x, scaled to height H and kept inside L x W."""
    s = min(H / 1.75, W / 0.62, L / 0.45)
    skin = _pick(_SKIN_TONES, key, 1)
    hair = _pick(_HAIR, key, 2)
    legs = _pick(_TROUSERS, key, 3)
    head_r = (0.075 if child else 0.062) * H  # children have relatively bigger heads
    hip = (0.44 if child else 0.47) * H
    shoulder = H - 2.1 * head_r - 0.04 * s
    half_hip, half_sh = 0.13 * s, 0.165 * s
    depth = 0.11 * s
    parts = []
    for side in (1, -1):
        y0, y1 = sorted((side * 0.015 * s, side * half_hip))
        parts.append(_Part(_box((-0.07 * s, y0, 0.0), (0.07 * s, y1, hip)), legs, REFLECT_CLOTH))
    parts.append(
        _Part(
            _tapered(
                (-depth, -half_hip, hip),
                (depth, half_hip, shoulder),
                (-depth, depth),
                (-half_sh, half_sh),
            ),
            jacket,
            REFLECT_CLOTH,
        )
    )
    arm = 0.055 * s
    hand = 0.07 * s
    sleeve = _mix(jacket, (0.0, 0.0, 0.0), 0.12)
    for side in (1, -1):
        y0, y1 = sorted((side * (half_sh + 0.012 * s), side * (half_sh + 0.012 * s + arm)))
        parts.append(
            _Part(
                _box((-0.045 * s, y0, hip - 0.02 * s), (0.045 * s, y1, shoulder - 0.01 * s)),
                sleeve,
                REFLECT_CLOTH,
            )
        )
        parts.append(
            _Part(
                _box((-0.04 * s, y0, hip - 0.02 * s - hand), (0.04 * s, y1, hip - 0.02 * s)),
                skin,
                REFLECT_SKIN,
            )
        )
    neck_top = H - 1.9 * head_r
    parts.append(
        _Part(
            _box((-0.04 * s, -0.045 * s, shoulder), (0.04 * s, 0.045 * s, neck_top)),
            skin,
            REFLECT_SKIN,
        )
    )
    head_c = (0.0, 0.0, H - head_r * 1.02)
    parts.append(
        _Part(_ellipsoid(head_c, (0.85 * head_r, 0.8 * head_r, head_r)), skin, REFLECT_SKIN, ellipsoid=True)
    )
    # Hair: a slightly larger ellipsoid shifted up and back, so it caps the head from every side.
    parts.append(
        _Part(
            _ellipsoid(
                (-0.12 * head_r, 0.0, H - head_r * 0.95), (0.82 * head_r, 0.84 * head_r, 0.93 * head_r)
            ),
            hair,
            REFLECT_CLOTH,
            ellipsoid=True,
        )
    )
    return parts


def _rider(
    hip: tuple[float, float],
    bar: tuple[float, float],
    foot: tuple[float, float],
    top: float,
    jacket: RGB,
    helmet: RGB,
    key: tuple[int, int, int],
    half_w: float,
    clear_y: float,
) -> list[_Part]:
    """A seated rider: hip (x, z), hands at bar (x, z), feet at foot (x, z), head top at ``top``.

    ``clear_y`` is the half-width of the vehicle the legs straddle (they stay outside it).
    """
    legs = _pick(_TROUSERS, key, 5)
    skin = _pick(_SKIN_TONES, key, 6)
    head_r = min(0.13, 0.09 * top)
    shoulder_z = top - 2.2 * head_r
    shoulder = (hip[0] + 0.35 * (bar[0] - hip[0]), shoulder_z)
    knee = (hip[0] + 0.65 * (bar[0] - hip[0]), hip[1] + 0.02)
    torso_w = min(2 * half_w - 0.02, 0.36)
    parts = []
    for side in (1, -1):
        y = side * (clear_y + 0.06)
        parts.append(
            _Part(_beam((hip[0], y, hip[1]), (knee[0], y, knee[1]), 0.13, 0.11), legs, REFLECT_CLOTH)
        )
        parts.append(
            _Part(_beam((knee[0], y, knee[1]), (foot[0], y, foot[1]), 0.11, 0.10), legs, REFLECT_CLOTH)
        )
        ya = side * (torso_w / 2 + 0.045)
        parts.append(
            _Part(
                _beam((shoulder[0], ya, shoulder[1] - 0.04), (bar[0], ya, bar[1]), 0.08, 0.08),
                jacket,
                REFLECT_CLOTH,
            )
        )
    parts.append(
        _Part(
            _beam((hip[0], 0.0, hip[1] + 0.02), (shoulder[0], 0.0, shoulder[1]), 0.24, torso_w),
            jacket,
            REFLECT_CLOTH,
        )
    )
    head = (shoulder[0] + 0.03, 0.0, top - head_r)
    parts.append(
        _Part(_ellipsoid(head, (head_r, 0.9 * head_r, head_r)), helmet, REFLECT_PAINT, ellipsoid=True)
    )
    parts.append(
        _Part(
            _box(
                (head[0] - 0.4 * head_r, -0.04, shoulder[1]),
                (head[0] + 0.2 * head_r, 0.04, top - 1.8 * head_r),
            ),
            skin,
            REFLECT_SKIN,
        )
    )
    return parts


def _motorcycle(
    L: float, W: float, H: float, body: RGB, has_rider: bool, key: tuple[int, int, int]
) -> list[_Part]:
    bike_h = min(H, 1.15) if has_rider else H
    r = min(0.32, 0.28 * bike_h, 0.16 * L)
    tyre_w = min(0.14, 0.4 * W)
    parts = []
    x_front, x_rear = L / 2 - r, -L / 2 + r
    for x in (x_front, x_rear):
        parts.append(_Part(_wheel(x, tyre_w / 2, -tyre_w / 2, r, sections=12), _TYRE, REFLECT_RUBBER))
    gap = 0.02
    body_x0, body_x1 = x_rear + r + gap, x_front - r - gap
    tank_w = min(0.30, 0.8 * W)
    parts.append(
        _Part(
            _box((body_x0, -0.12, 0.35 * r), (body_x1, 0.12, 2 * r - 0.05)), (0.2, 0.2, 0.22), REFLECT_METAL
        )
    )
    seat_z = min(2 * r + 0.22, 0.85 * bike_h)
    parts.append(
        _Part(
            _tapered(
                (body_x0 - 0.15, -tank_w / 2, 2 * r + 0.02),
                (body_x1, tank_w / 2, seat_z),
                (body_x0, body_x1 - 0.1),
                (-tank_w / 2 + 0.03, tank_w / 2 - 0.03),
            ),
            body,
            REFLECT_PAINT,
        )
    )
    parts.append(
        _Part(
            _box((-L / 2 + 0.05, -0.13, 2 * r + 0.02), (body_x0 - 0.15, 0.13, 2 * r + 0.12)),
            body,
            REFLECT_PAINT,
        )
    )
    bar_z = min(seat_z + 0.2, bike_h - 0.02)
    bar_x = x_front - 0.35 * r
    for side in (1, -1):
        y = side * (tyre_w / 2 + 0.04)
        parts.append(
            _Part(_beam((x_front, y, r), (bar_x, y, bar_z - 0.05), 0.05, 0.04), _CHROME, REFLECT_METAL)
        )
    half_bar = min(W / 2 - 0.01, 0.36)
    parts.append(
        _Part(
            _box((bar_x - 0.03, -half_bar, bar_z - 0.04), (bar_x + 0.03, half_bar, bar_z)),
            (0.1, 0.1, 0.1),
            REFLECT_METAL,
        )
    )
    parts.append(
        _Part(
            _box((x_front - 0.1, -0.09, bar_z - 0.25), (x_front - 0.02, 0.09, bar_z - 0.1)),
            _HEADLIGHT,
            REFLECT_LIGHT,
        )
    )
    if has_rider:
        parts += _rider(
            hip=(body_x0 + 0.05, seat_z + 0.05),
            bar=(bar_x - 0.05, bar_z),
            foot=(0.0, 0.6 * r),
            top=H,
            jacket=_pick(((0.1, 0.1, 0.12), (0.35, 0.1, 0.08), (0.15, 0.2, 0.35)), key, 7),
            helmet=_mix(body, _WHITE, 0.3),
            key=key,
            half_w=W / 2,
            clear_y=tank_w / 2,
        )
    return parts


def _bicycle(
    L: float, W: float, H: float, body: RGB, has_rider: bool, key: tuple[int, int, int]
) -> list[_Part]:
    bike_h = min(H, 1.05) if has_rider else H
    r = min(0.34, 0.33 * bike_h, 0.2 * L)
    parts = []
    x_front, x_rear = L / 2 - r, -L / 2 + r
    for x in (x_front, x_rear):
        parts += [_Part(m, _TYRE, REFLECT_RUBBER) for m in _ring(x, r, r, 0.05, 0.035)]
    bb = (x_rear + 1.1 * r, r * 0.9)
    seat = (x_rear + 0.75 * r, min(2 * r + 0.25, bike_h - 0.08))
    head = (x_front - 0.35 * r, min(2 * r + 0.22, bike_h - 0.12))
    tube = 0.035
    stay_y = 0.04
    parts.append(_Part(_beam((bb[0], 0, bb[1]), (seat[0], 0, seat[1]), tube, tube), body, REFLECT_PAINT))
    parts.append(
        _Part(_beam((bb[0], 0, bb[1]), (head[0], 0, head[1] - 0.05), tube, tube), body, REFLECT_PAINT)
    )
    parts.append(
        _Part(_beam((seat[0], 0, seat[1] - 0.05), (head[0], 0, head[1]), tube, tube), body, REFLECT_PAINT)
    )
    for side in (1, -1):
        y = side * stay_y
        parts.append(_Part(_beam((bb[0], y, bb[1]), (x_rear, y, r), tube * 0.8, 0.02), body, REFLECT_PAINT))
        parts.append(
            _Part(_beam((seat[0], y, seat[1] - 0.05), (x_rear, y, r), tube * 0.8, 0.02), body, REFLECT_PAINT)
        )
        parts.append(
            _Part(_beam((head[0], y, head[1]), (x_front, y, r), tube * 0.8, 0.02), _CHROME, REFLECT_METAL)
        )
    parts.append(
        _Part(
            _box((seat[0] - 0.12, -0.07, seat[1]), (seat[0] + 0.06, 0.07, seat[1] + 0.05)),
            (0.08, 0.08, 0.08),
            REFLECT_CLOTH,
        )
    )
    half_bar = min(W / 2 - 0.01, 0.30)
    bar_z = min(head[1] + 0.12, bike_h)
    parts.append(
        _Part(
            _box((head[0] - 0.03, -half_bar, bar_z - 0.04), (head[0] + 0.03, half_bar, bar_z)),
            (0.1, 0.1, 0.1),
            REFLECT_METAL,
        )
    )
    if has_rider:
        parts += _rider(
            hip=(seat[0] - 0.03, seat[1] + 0.06),
            bar=(head[0] - 0.02, bar_z),
            foot=(bb[0] + 0.05, bb[1] - 0.05),
            top=H,
            jacket=_pick(((0.2, 0.45, 0.3), (0.6, 0.15, 0.12), (0.15, 0.25, 0.5), (0.85, 0.75, 0.2)), key, 8),
            helmet=_pick(((0.9, 0.9, 0.9), (0.1, 0.1, 0.1), (0.8, 0.2, 0.1)), key, 9),
            key=key,
            half_w=W / 2,
            clear_y=0.08,
        )
    return parts


def _cone(L: float, W: float, H: float, body: RGB) -> list[_Part]:
    base_h = 0.05 * H
    r0 = 0.36 * min(L, W)
    r1 = 0.05 * min(L, W)
    parts = [
        _Part(
            _box((-0.48 * L, -0.48 * W, 0.0), (0.48 * L, 0.48 * W, base_h)),
            _mix(body, (0, 0, 0), 0.35),
            REFLECT_PLASTIC,
        )
    ]
    # Orange body with two white retro-reflective bands, as stacked frusta.
    bands = (
        (0.0, 0.40, body, REFLECT_PLASTIC),
        (0.40, 0.55, _WHITE, REFLECT_RETRO),
        (0.55, 0.68, body, REFLECT_PLASTIC),
        (0.68, 0.80, _WHITE, REFLECT_RETRO),
        (0.80, 1.0, body, REFLECT_PLASTIC),
    )
    span = H - base_h
    for f0, f1, color, reflect in bands:
        z0, z1 = base_h + f0 * span, base_h + f1 * span
        ra, rb = r0 + (r1 - r0) * f0, r0 + (r1 - r0) * f1
        parts.append(_Part(_frustum((0.0, 0.0), z0, z1, ra, rb), color, reflect))
    return parts


def _barrier(L: float, W: float, H: float, body: RGB) -> list[_Part]:
    """A jersey barrier: a tapered wall along the longer horizontal side of the box."""
    along_x = L >= W
    t = W if along_x else L
    length = L if along_x else W

    def slab(z0: float, z1: float, t0: float, t1: float, color: RGB, reflect: float) -> _Part:
        if along_x:
            return _Part(
                _tapered(
                    (-length / 2, -t0 / 2, z0),
                    (length / 2, t0 / 2, z1),
                    (-length / 2, length / 2),
                    (-t1 / 2, t1 / 2),
                ),
                color,
                reflect,
            )
        return _Part(
            _tapered(
                (-t0 / 2, -length / 2, z0),
                (t0 / 2, length / 2, z1),
                (-t1 / 2, t1 / 2),
                (-length / 2, length / 2),
            ),
            color,
            reflect,
        )

    stripe = _mix(body, _WHITE, 0.7)
    return [
        slab(0.0, 0.14 * H, t, t, body, REFLECT_CONCRETE),
        slab(0.14 * H, 0.40 * H, t, 0.55 * t, body, REFLECT_CONCRETE),
        slab(0.40 * H, 0.80 * H, 0.55 * t, 0.42 * t, body, REFLECT_CONCRETE),
        slab(0.80 * H, H, 0.42 * t, 0.38 * t, stripe, REFLECT_RETRO),
    ]


def _plain_box(L: float, W: float, H: float, body: RGB) -> list[_Part]:
    return [_Part(_box((-L / 2, -W / 2, 0.0), (L / 2, W / 2, H)), body, REFLECT_PAINT)]


# ---------------------------------------------------------------------------------------------
# Props


def _building(L: float, W: float, H: float, wall: RGB) -> list[_Part]:
    out = 0.05
    body = _box((-L / 2 + out, -W / 2 + out, 0.0), (L / 2 - out, W / 2 - out, H))
    parts = [_Part(body, wall, REFLECT_CONCRETE)]
    floor_h = 3.2
    glass = (0.16, 0.21, 0.28)
    margin = 0.8
    for f in range(max(1, min(12, int(H / floor_h)))):
        z0, z1 = f * floor_h + 1.0, f * floor_h + 2.4
        if z1 > H - 0.3:
            break
        # Ribbon windows on the four facades, just in front of the walls.
        if 2 * margin + 0.5 < L:
            for side in (1, -1):
                band = _panel(1, side * W / 2, (z0, -L / 2 + margin), (z1, L / 2 - margin))
                parts.append(_Part(band, glass, REFLECT_GLASS, lidar=False))
        if 2 * margin + 0.5 < W:
            for side in (1, -1):
                band = _panel(0, side * L / 2, (-W / 2 + margin, z0), (W / 2 - margin, z1))
                parts.append(_Part(band, glass, REFLECT_GLASS, lidar=False))
    return parts


def _tree(L: float, W: float, H: float, leaves: RGB) -> list[_Part]:
    crown_r = (L / 2, W / 2, 0.34 * H)
    crown_c = (0.0, 0.0, H - crown_r[2])
    trunk_top = crown_c[2] - crown_r[2]
    trunk_r = max(0.06, 0.09 * min(L, W))
    bark = (0.33, 0.23, 0.15)
    return [
        _Part(_cylinder((0, 0, 0), (0, 0, trunk_top), trunk_r, sections=6), bark, REFLECT_WOOD),
        _Part(_ellipsoid(crown_c, crown_r, subdivisions=1), leaves, REFLECT_FOLIAGE, ellipsoid=True),
    ]


def _pole(L: float, W: float, H: float, color: RGB) -> list[_Part]:
    r = max(0.04, 0.3 * min(L, W))
    head_h = min(0.3, 0.1 * H)
    return [
        _Part(_cylinder((0, 0, 0), (0, 0, H - head_h), r, sections=6), color, REFLECT_METAL),
        _Part(
            _box((-L / 2, -W / 2, H - head_h), (L / 2, W / 2, H)), _mix(color, (0, 0, 0), 0.4), REFLECT_METAL
        ),
    ]


PROP_KINDS = ("building", "tree", "pole")


# ---------------------------------------------------------------------------------------------
# Assembly


@dataclass(frozen=True)
class _Faces:
    """A convex part's faces as convex polygons, stored flat."""

    normals: np.ndarray  # (G, 3) outward unit normals
    points: np.ndarray  # (S, 3) outline vertices, face after face, each face counter-clockwise
    starts: np.ndarray  # (G + 1,) face g is points[starts[g]:starts[g + 1]]

    @property
    def planes(self) -> np.ndarray:
        """(G, 4) face planes (n, d) with the part inside n.x <= d."""
        return np.concatenate(
            [self.normals, np.einsum("ij,ij->i", self.normals, self.points[self.starts[:-1]])[:, None]],
            axis=1,
        )


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays (np.cross is slow on small arrays)."""
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


def _faces_of(verts: np.ndarray, tris: np.ndarray) -> _Faces:
    """A convex mesh's triangles ((V, 3) vertices, (T, 3) indices) merged into convex polygons.

    Triangles are grouped by their rounded normal: in a convex mesh one normal means one face (a face
    split by rounding becomes two overlapping convex polygons that still cover it). A face's vertices
    are ordered by angle around their centroid, after dropping a vertex at the centroid itself (the
    centre of a cylinder's cap fan), which is the outline for the primitives used here.
    """
    corners = verts[tris]  # (T, 3, 3)
    cross = _cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    valid = norm > 2e-12
    tri_normals, tris = cross[valid] / norm[valid, None], tris[valid]
    _, group = np.unique(np.round(tri_normals * 1e4).astype(np.int64), axis=0, return_inverse=True)
    group = group.reshape(-1)
    n_groups = int(group.max()) + 1
    normals = np.zeros((n_groups, 3))
    np.add.at(normals, group, tri_normals)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    # Unique (face, vertex) pairs, sorted by face.
    pairs = np.unique(np.repeat(group, 3) * len(verts) + tris.reshape(-1))
    face_of, vert_of = pairs // len(verts), pairs % len(verts)
    counts = np.bincount(face_of, minlength=n_groups)
    centroid = np.zeros((n_groups, 3))
    np.add.at(centroid, face_of, verts[vert_of])
    centroid /= counts[:, None]
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = _cross(normals, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = _cross(normals, e1)
    rel = verts[vert_of] - centroid[face_of]
    u, v = np.einsum("ij,ij->i", rel, e1[face_of]), np.einsum("ij,ij->i", rel, e2[face_of])
    radius = np.hypot(u, v)
    scale = np.zeros(n_groups)
    np.maximum.at(scale, face_of, radius)
    keep = radius > 1e-7 * scale[face_of]
    face_of, vert_of, u, v = face_of[keep], vert_of[keep], u[keep], v[keep]
    order = np.lexsort((np.arctan2(v, u), face_of))
    face_of, vert_of = face_of[order], vert_of[order]
    counts = np.bincount(face_of, minlength=n_groups)
    ok = counts >= 3
    if not ok.all():
        keep = ok[face_of]
        face_of, vert_of, normals, counts = face_of[keep], vert_of[keep], normals[ok], counts[ok]
    return _Faces(normals, verts[vert_of], np.concatenate([[0], np.cumsum(counts)]))


def _separating_planes(part_faces: list[_Faces], part_verts: list[np.ndarray]) -> np.ndarray:
    """(M, M, 4) planes (n, d) with part i inside n.x <= d and part j outside; NaN where none is found.

    Candidates are the parts' face planes (enough for the axis-aligned designs here); the result is
    antisymmetric, planes[j, i] = -planes[i, j], so the draw order of a pair is never ambiguous.
    """
    M = len(part_faces)
    all_verts = np.concatenate(part_verts)  # (sum V, 3)
    starts = np.cumsum([0] + [len(v) for v in part_verts[:-1]])
    found = np.zeros((M, M), dtype=bool)
    candidate = np.full((M, M, 4), np.nan)
    for i, faces in enumerate(part_faces):
        planes = faces.planes  # (F, 4)
        gaps = np.minimum.reduceat(all_verts @ planes[:, :3].T - planes[:, 3], starts, axis=0)  # (M, F)
        best = np.argmax(gaps, axis=1)
        found[i] = gaps[np.arange(M), best] >= -1e-6
        candidate[i] = planes[best]
    upper = np.triu(np.ones((M, M), dtype=bool), k=1)
    use_i = upper & found
    use_j = upper & ~found & found.T
    planes = np.full((M, M, 4), np.nan)
    planes[use_i] = candidate[use_i]
    planes[use_j] = -candidate.transpose(1, 0, 2)[use_j]
    lower = upper.T
    planes[lower] = -planes.transpose(1, 0, 2)[lower]
    return planes


def _assemble(parts: list[_Part], size_lwh: tuple[float, float, float]) -> PolyMesh:
    L, W, H = size_lwh
    half = np.array([L / 2, W / 2, H / 2])
    # Ground frame -> box frame. Designs with fixed-size details (a rider's legs, a wheel's width) can
    # overflow an unusually thin box: squeeze such a mesh along the overflowing axes to fit.
    reach = np.max(
        [np.abs(np.asarray(p.mesh.vertices) - (0.0, 0.0, H / 2)).max(axis=0) for p in parts], axis=0
    )
    squeeze = np.minimum(1.0, half / reach)
    part_faces, part_verts = [], []
    for part in parts:
        verts = (np.array(part.mesh.vertices, dtype=np.float64) - (0.0, 0.0, H / 2)) * squeeze
        part_faces.append(_faces_of(verts, np.array(part.mesh.faces, dtype=np.int64)))
        part_verts.append(verts)
    V = np.clip(np.concatenate([f.points for f in part_faces]), -half, half)  # rounding only
    counts = np.concatenate([np.diff(f.starts) for f in part_faces])  # (P,)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    K = int(counts.max()) + 1  # room for the vertex that clipping at a camera's near plane can add
    padded = (first[:, None] + np.minimum(np.arange(K)[None, :], counts[:, None] - 1)).astype(np.int32)
    normals = np.concatenate([f.normals for f in part_faces])
    owner = np.concatenate([np.full(len(f.normals), i, dtype=np.int32) for i, f in enumerate(part_faces)])
    color = np.array([p.color for p in parts], dtype=np.float32)[owner]
    top = np.array([p.top_color if p.top_color is not None else p.color for p in parts], dtype=np.float32)[
        owner
    ]
    albedo = np.where((normals[:, 2] > 0.9)[:, None], top, color)
    lo = np.array([pv.min(axis=0) for pv in part_verts])
    hi = np.array([pv.max(axis=0) for pv in part_verts])
    seen = np.array([p.lidar for p in parts])
    return PolyMesh(
        vertices=V,
        polygons=padded,
        normals=normals,
        albedo=albedo,
        part_of_polygon=owner,
        part_planes=_separating_planes(part_faces, part_verts),
        part_centers=np.array([pv.mean(axis=0) for pv in part_verts]),
        lidar_lo=np.clip(lo[seen], -half, half),
        lidar_hi=np.clip(hi[seen], -half, half),
        lidar_is_ellipsoid=np.array([p.ellipsoid for p in parts])[seen],
        lidar_intensity=np.array([p.intensity for p in parts], dtype=np.float32)[seen],
        radius=float(np.linalg.norm(half)),
    )


def _check_size(what: str, size_lwh: tuple[float, float, float]) -> tuple[float, float, float]:
    size = tuple(float(v) for v in size_lwh)
    if len(size) != 3 or not all(math.isfinite(v) and v > 0 for v in size):
        raise ValueError(f"{what}: size_lwh must be three positive numbers, got {size_lwh!r}")
    return size  # type: ignore[return-value]


@functools.lru_cache(maxsize=512)
def _agent_mesh_cached(
    category: str, size_lwh: tuple[float, float, float], color_rgb: tuple[int, int, int], has_rider: bool
) -> PolyMesh:
    L, W, H = size_lwh
    body = _rgb(color_rgb)
    kind = CATEGORY_TO_DETECTION.get(category)
    if kind is None and category.startswith("vehicle.emergency"):
        kind = "truck" if "ambulance" in category else "car"
    if kind == "car":
        parts = _car(L, W, H, body)
    elif kind == "truck":
        parts = _truck(L, W, H, body)
    elif kind == "bus":
        parts = _bus(L, W, H, body)
    elif kind == "trailer":
        parts = _trailer(L, W, H, body)
    elif kind == "construction_vehicle":
        parts = _construction(L, W, H, body)
    elif kind == "pedestrian":
        parts = _person(L, W, H, body, color_rgb, child=category.endswith("child"))
    elif kind == "motorcycle":
        parts = _motorcycle(L, W, H, body, has_rider, color_rgb)
    elif kind == "bicycle":
        parts = _bicycle(L, W, H, body, has_rider, color_rgb)
    elif kind == "traffic_cone":
        parts = _cone(L, W, H, body)
    elif kind == "barrier":
        parts = _barrier(L, W, H, body)
    else:  # categories outside the ten detection classes (debris, animals, ...) render as a box
        parts = _plain_box(L, W, H, body)
    return _assemble(parts, size_lwh)


def agent_mesh(
    category: str,
    size_lwh: tuple[float, float, float],
    color_rgb: tuple[int, int, int],
    has_rider: bool = False,
) -> PolyMesh:
    """The mesh of a nuScenes-category agent with box size (length, width, height) and body colour."""
    size = _check_size(f"agent of category {category!r}", size_lwh)
    return _agent_mesh_cached(category, size, tuple(int(c) for c in color_rgb), bool(has_rider))


@functools.lru_cache(maxsize=512)
def _prop_mesh_cached(
    kind: str, size_lwh: tuple[float, float, float], color_rgb: tuple[int, int, int]
) -> PolyMesh:
    L, W, H = size_lwh
    color = _rgb(color_rgb)
    if kind == "building":
        return _assemble(_building(L, W, H, color), size_lwh)
    if kind == "tree":
        return _assemble(_tree(L, W, H, color), size_lwh)
    return _assemble(_pole(L, W, H, color), size_lwh)


def prop_mesh(kind: str, size_lwh: tuple[float, float, float], color_rgb: tuple[int, int, int]) -> PolyMesh:
    """The mesh of a roadside prop ("building", "tree" or "pole")."""
    if kind not in PROP_KINDS:
        raise ValueError(f"unknown prop kind {kind!r}; expected one of {PROP_KINDS}")
    size = _check_size(f"prop {kind!r}", size_lwh)
    return _prop_mesh_cached(kind, size, tuple(int(c) for c in color_rgb))

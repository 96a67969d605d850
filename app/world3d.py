"""The generated world as a few light meshes for the 3D view: its static layout (ground, painted lines,
roadside props) in the global frame, and one mesh per object class in a unit box.

Everything comes from the generator's own geometry (``Layout`` and ``meshes.agent_mesh`` /
``meshes.prop_mesh``), turned into flat-coloured triangles. The ground is drawn flat, curbs and all,
a few centimetres below the viewer's grid, so the BEV heatmap (just above the grid) is never hidden
under a raised sidewalk.

Nothing here imports viser.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np
import trimesh

from app.overlays import CLASS_COLORS, OTHER_COLOR
from model.data.sample import Box3D
from model.data.world.meshes import PolyMesh, agent_mesh, prop_mesh
from model.data.world.state import LaneLine, Layout, PerLayout

# Heights of the flattened ground layers (metres): below the grid (z = 0) and the heatmap (z = 0.03),
# a few centimetres apart so that distant layers do not z-fight.
GRASS_Z = -0.12
SURFACE_Z = -0.08  # asphalt, shoulders, sidewalks
PAINT_Z = -0.04  # lane lines, stop lines, crosswalk bars
DASH_M, GAP_M = 3.0, 6.0  # dashed lines as the generator's renderer paints them
ZEBRA_BARS_PER_M = 1.0  # a 0.5 m bar every metre across the road, as the renderer paints them
RIDER_ATTRIBUTE = "cycle.with_rider"
_UP = np.array([0.0, 0.0, 1.0])

# Each class's mesh is built once at a typical size (the generator's, agents.py) and stretched to each
# box: a batched node per class then needs no per-object geometry.
_CLASS_MODELS: dict[str, tuple[str, tuple[float, float, float]]] = {
    "car": ("vehicle.car", (4.6, 1.9, 1.6)),
    "truck": ("vehicle.truck", (7.0, 2.5, 3.0)),
    "bus": ("vehicle.bus.rigid", (11.5, 2.55, 3.2)),
    "trailer": ("vehicle.trailer", (10.5, 2.5, 3.6)),
    "construction_vehicle": ("vehicle.construction", (6.4, 2.6, 3.2)),
    "pedestrian": ("human.pedestrian.adult", (0.7, 0.66, 1.75)),
    "motorcycle": ("vehicle.motorcycle", (2.1, 0.8, 1.2)),
    "motorcycle+rider": ("vehicle.motorcycle", (2.1, 0.8, 1.55)),
    "bicycle": ("vehicle.bicycle", (1.75, 0.6, 1.1)),
    "bicycle+rider": ("vehicle.bicycle", (1.75, 0.6, 1.75)),
    "traffic_cone": ("movable_object.trafficcone", (0.42, 0.42, 0.8)),
    "barrier": ("movable_object.barrier", (0.55, 2.4, 1.0)),
    "other": ("other", (1.0, 1.0, 1.0)),  # outside the ten classes: the generator's plain box
}


@dataclass(frozen=True)
class ColoredMesh:
    """Triangles with one colour per vertex; no vertex is shared, so every face is flat-coloured."""

    vertices: np.ndarray  # (3F, 3) float32
    faces: np.ndarray  # (F, 3) uint32
    vertex_rgb: np.ndarray  # (3F, 3) uint8

    @staticmethod
    def of_triangles(triangles: np.ndarray, rgb: np.ndarray) -> ColoredMesh:
        """(F, 3, 3) triangle corners and (F, 3) uint8 colours."""
        count = len(triangles)
        return ColoredMesh(
            vertices=triangles.reshape(-1, 3).astype(np.float32),
            faces=np.arange(3 * count, dtype=np.uint32).reshape(count, 3),
            vertex_rgb=np.repeat(np.asarray(rgb, dtype=np.uint8).reshape(-1, 3), 3, axis=0),
        )

    @staticmethod
    def concatenate(meshes: list[ColoredMesh]) -> ColoredMesh:
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return ColoredMesh(
            vertices=np.concatenate([m.vertices for m in meshes]).reshape(-1, 3),
            faces=np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)]).reshape(-1, 3),
            vertex_rgb=np.concatenate([m.vertex_rgb for m in meshes]).reshape(-1, 3),
        )

    def to_trimesh(self) -> trimesh.Trimesh:
        rgba = np.concatenate([self.vertex_rgb, np.full((len(self.vertex_rgb), 1), 255, np.uint8)], axis=1)
        return trimesh.Trimesh(self.vertices, self.faces, vertex_colors=rgba, process=False)


@dataclass(frozen=True)
class WorldMeshes:
    """A scene's static world in the global frame, one mesh per layer (one viser node each)."""

    ground: ColoredMesh  # grass, asphalt, shoulders, sidewalks
    paint: ColoredMesh  # lane lines, stop lines, crosswalk bars
    props: ColoredMesh  # buildings, trees, poles


def _build_world_glbs(layout: Layout) -> dict[str, bytes]:
    meshes = world_meshes(layout)
    return {
        name: _glb(mesh)
        for name, mesh in (("ground", meshes.ground), ("paint", meshes.paint), ("props", meshes.props))
        if len(mesh.faces)
    }


# ``world_meshes`` as GLB files by layer name, cached per Layout object: every tab showing a scene sends
# the same bytes, and building them takes seconds (the props' meshes).
world_glbs: PerLayout[dict[str, bytes]] = PerLayout(_build_world_glbs)


def _glb(mesh: ColoredMesh) -> bytes:
    with io.BytesIO() as buffer:
        mesh.to_trimesh().export(buffer, file_type="glb")
        return buffer.getvalue()


def world_meshes(layout: Layout) -> WorldMeshes:
    ground, paint = [], []
    for polygon in layout.ground:
        xy = np.asarray(polygon.polygon_xy, dtype=np.float64)
        z = GRASS_Z if polygon.kind == "grass" else SURFACE_Z
        if polygon.kind == "crosswalk":
            paint += [_flat_polygon(bar, PAINT_Z, polygon.color_rgb) for bar in _zebra_bars(xy)]
        else:
            ground.append(_flat_polygon(xy, z, polygon.color_rgb))
    paint += [_painted_line(line) for line in layout.lane_lines]
    props = []
    for prop in layout.props:
        mesh = prop_mesh(prop.kind, prop.size_lwh, prop.color_rgb)
        center = np.array([prop.center_xy[0], prop.center_xy[1], prop.size_lwh[2] / 2])
        c, s = math.cos(prop.yaw), math.sin(prop.yaw)
        A_global_from_box = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        props.append(_poly_mesh_triangles(mesh, A_global_from_box, center))
    return WorldMeshes(_joined(ground), _joined(paint), _joined(props))


def class_key(box: Box3D) -> str:
    """Which class mesh draws ``box``: its detection class ("other" outside the ten), with "+rider"
    for a ridden cycle."""
    cls = box.detection_class or "other"
    if cls in ("bicycle", "motorcycle") and RIDER_ATTRIBUTE in box.attributes:
        return f"{cls}+rider"
    return cls


def class_mesh(key: str) -> ColoredMesh:
    """The generator's mesh of class ``key`` (``class_key``) in a unit box centred on the origin (x
    forward, z up), its body in the class's colour: scaled by a box's (l, w, h) it fills that box."""
    category, size_lwh = _CLASS_MODELS[key]
    cls = key.removesuffix("+rider")
    body_rgb = CLASS_COLORS.get(cls, OTHER_COLOR)
    mesh = agent_mesh(category, size_lwh, body_rgb, has_rider=key.endswith("+rider"))
    return _poly_mesh_triangles(mesh, np.diag(1.0 / np.asarray(size_lwh)), np.zeros(3))


def _joined(meshes: list[ColoredMesh]) -> ColoredMesh:
    if not meshes:
        return ColoredMesh.of_triangles(np.zeros((0, 3, 3)), np.zeros((0, 3), np.uint8))
    return ColoredMesh.concatenate(meshes)


def _poly_mesh_triangles(mesh: PolyMesh, A_frame_from_box: np.ndarray, t_frame: np.ndarray) -> ColoredMesh:
    """A generator mesh's convex polygons fanned into triangles, each in its polygon's albedo, moved to
    a frame by x -> A x + t (A (3, 3): a rotation, or a positive scaling)."""
    polygons = mesh.polygons  # (P, K), padded by repeating the last index
    first = np.repeat(polygons[:, :1], polygons.shape[1] - 2, axis=1)
    fan = np.stack([first, polygons[:, 1:-1], polygons[:, 2:]], axis=2)  # (P, K - 2, 3)
    real = fan[..., 1] != fan[..., 2]  # a padded corner repeats its neighbour
    owner = np.broadcast_to(np.arange(len(polygons))[:, None], real.shape)[real]
    # Wound to face along the polygon's outward normal: the browser culls back faces.
    corners = _facing(mesh.vertices[fan[real]], mesh.normals[owner])
    corners = corners @ A_frame_from_box.T + t_frame  # orientation-preserving: windings stay
    rgb = np.clip(np.round(mesh.albedo[owner] * 255.0), 0, 255).astype(np.uint8)
    return ColoredMesh.of_triangles(corners, rgb)


def _flat_polygon(xy: np.ndarray, z: float, rgb: tuple[int, int, int]) -> ColoredMesh:
    """A convex polygon (every layout ground polygon is one) fanned into triangles at height z."""
    points = np.concatenate([xy, np.full((len(xy), 1), z)], axis=1)
    k = np.arange(1, len(points) - 1)
    triangles = np.stack([np.broadcast_to(points[0], (len(k), 3)), points[k], points[k + 1]], axis=1)
    return ColoredMesh.of_triangles(_facing(triangles, _UP), np.tile(rgb, (len(k), 1)))


def _painted_line(line: LaneLine) -> ColoredMesh:
    """A lane line as flat strips ``width`` wide, cut into dashes when it is dashed."""
    xy = np.asarray(line.polyline_xy, dtype=np.float64)
    pieces = _dashes(xy) if line.dashed else [xy]
    quads = []
    for piece in pieces:
        a, b = piece[:-1], piece[1:]
        direction = (b - a) / np.maximum(np.linalg.norm(b - a, axis=1, keepdims=True), 1e-9)
        offset = np.stack([-direction[:, 1], direction[:, 0]], axis=1) * (line.width / 2)
        quads.append(np.stack([a - offset, b - offset, b + offset, a + offset], axis=1))  # (S, 4, 2)
    return _quads(np.concatenate(quads) if quads else np.zeros((0, 4, 2)), PAINT_Z, line.color_rgb)


def _dashes(xy: np.ndarray) -> list[np.ndarray]:
    """Cut an (N, 2) polyline into DASH_M-long pieces every DASH_M + GAP_M along its arc length."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    pieces = []
    for start in np.arange(0.0, arc[-1], DASH_M + GAP_M):
        end = min(start + DASH_M, arc[-1])
        s = np.concatenate([[start], arc[(arc > start) & (arc < end)], [end]])
        pieces.append(np.stack([np.interp(s, arc, xy[:, 0]), np.interp(s, arc, xy[:, 1])], axis=1))
    return pieces


def _zebra_bars(xy: np.ndarray) -> list[np.ndarray]:
    """Bars across a four-cornered crosswalk, along its short sides; any other shape is painted whole."""
    if len(xy) != 4:
        return [xy]
    # Corners (p0, p1, p2, p3): the long sides are p0-p3 and p1-p2 or p0-p1 and p3-p2.
    p0, p1, p2, p3 = xy
    if np.linalg.norm(p1 - p0) > np.linalg.norm(p3 - p0):
        p0, p1, p2, p3 = p1, p2, p3, p0
    long_m = float(np.linalg.norm(p3 - p0))
    count = max(1, int(long_m * ZEBRA_BARS_PER_M))
    bars = []
    for k in range(count):
        t0, t1 = k / count, (k + 0.5) / count
        near, far = p0 + t0 * (p3 - p0), p0 + t1 * (p3 - p0)  # along one long side
        bars.append(np.stack([near, p1 + t0 * (p2 - p1), p1 + t1 * (p2 - p1), far]))
    return bars


def _quads(quads_xy: np.ndarray, z: float, rgb: tuple[int, int, int]) -> ColoredMesh:
    """(Q, 4, 2) convex quads at height z, two triangles each."""
    points = np.concatenate([quads_xy, np.full((*quads_xy.shape[:2], 1), z)], axis=2)
    triangles = np.concatenate([points[:, [0, 1, 2]], points[:, [0, 2, 3]]])
    return ColoredMesh.of_triangles(_facing(triangles, _UP), np.tile(rgb, (len(triangles), 1)))


def _facing(triangles: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(F, 3, 3) triangles re-wound where needed so that each faces along its (F, 3) or (3,) normal."""
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    flip = np.sum(cross * normals, axis=-1) < 0
    return np.where(flip[:, None, None], triangles[:, ::-1], triangles)

"""Procedural road layouts for the demo world: straight multi-lane roads, four-way intersections with
turning connectors, and curves, with their markings, sidewalks, grass and roadside props.

Everything is built in a local frame (the ego's road runs along +x) and then moved by one rigid
transform into the global frame, so that global coordinates look like a real map's (arbitrary heading,
hundreds of metres from the origin). Traffic drives on the right.

The result is a ``RoadNetwork``: the renderer's ``Layout`` plus what the traffic simulation needs
(lanes with successors, neighbours, stop lines and signal groups; sidewalks and crosswalks to walk on;
curbside strips to park on).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from model.data.geometry import rectangles_overlap
from model.data.world.state import GroundPolygon, LaneLine, Layout, Prop

CURB_HEIGHT = 0.15  # metres; sidewalks are raised by this much
CROSSWALK_DEPTH = 3.0  # metres along the road
STOP_LINE_GAP = 0.5  # metres between the crosswalk's outer edge and the stop line

_ASPHALT = (72, 74, 78)
_SHOULDER = (82, 83, 86)
_GRASS = (84, 122, 58)
_SIDEWALK = (168, 166, 158)
_WHITE = (236, 236, 230)
_YELLOW = (228, 186, 40)
_BUILDING_COLORS = (
    (196, 180, 150),
    (160, 82, 60),
    (130, 130, 134),
    (222, 218, 206),
    (150, 170, 190),
    (110, 96, 84),
    (206, 196, 170),
    (120, 140, 120),
    (180, 120, 90),
    (90, 100, 115),
)
_TREE_COLORS = ((46, 96, 40), (62, 112, 46), (38, 80, 44), (80, 120, 50))
_POLE_COLOR = (110, 112, 116)


# ---------------------------------------------------------------------------------------------
# Polylines


@dataclass(frozen=True)
class Polyline:
    """A 2D polyline parameterised by arc length. Beyond its ends it extends along the end segments."""

    xy: np.ndarray  # (N, 2)
    s: np.ndarray  # (N,) cumulative arc length, s[0] = 0

    @staticmethod
    def of(points_xy: np.ndarray) -> Polyline:
        """Build from (N, 2) points; consecutive duplicates are dropped."""
        xy = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
        xy = xy[keep]
        if len(xy) < 2:
            raise ValueError("a polyline needs at least two distinct points")
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        return Polyline(xy, s)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def _segment_headings(self) -> np.ndarray:
        d = np.diff(self.xy, axis=0)  # (N-1, 2)
        return np.arctan2(d[:, 1], d[:, 0])

    def _vertex_headings(self) -> np.ndarray:
        """(N,) unwrapped headings at the vertices: the mean of the two adjacent segments'."""
        seg = np.unwrap(self._segment_headings())
        inner = (seg[:-1] + seg[1:]) / 2
        return np.concatenate([[seg[0]], inner, [seg[-1]]])

    def point_at(self, s: np.ndarray | float) -> np.ndarray:
        """(..., 2) points at arc length(s) ``s``."""
        s = np.asarray(s, dtype=np.float64)
        flat = s.reshape(-1)
        out = np.stack(
            [np.interp(flat, self.s, self.xy[:, 0]), np.interp(flat, self.s, self.xy[:, 1])], axis=1
        )
        # Linear extension beyond both ends (np.interp clamps).
        head = self._segment_headings()
        for mask, origin, s_origin, h in (
            (flat < 0, 0, 0.0, head[0]),
            (flat > self.s[-1], -1, self.s[-1], head[-1]),
        ):
            if np.any(mask):
                out[mask] = self.xy[origin] + (flat[mask] - s_origin)[:, None] * np.array(
                    [math.cos(h), math.sin(h)]
                )
        return out.reshape(s.shape + (2,))

    def heading_at(self, s: np.ndarray | float) -> np.ndarray:
        """Heading (radians, unwrapped along the line) at arc length(s), continuous across vertices."""
        return np.interp(np.asarray(s, dtype=np.float64), self.s, self._vertex_headings())

    def offset(self, d: float) -> Polyline:
        """The parallel line ``d`` metres to the left (negative: right)."""
        h = self._vertex_headings()
        normal = np.stack([-np.sin(h), np.cos(h)], axis=1)
        # Mitre correction keeps the offset distance exact across a bend.
        seg = np.unwrap(self._segment_headings())
        half_turn = np.concatenate([[0.0], (seg[1:] - seg[:-1]) / 2, [0.0]])
        return Polyline.of(self.xy + normal * (d / np.cos(half_turn))[:, None])

    def reversed(self) -> Polyline:
        return Polyline.of(self.xy[::-1])

    def slice(self, s0: float, s1: float) -> Polyline:
        """The part between arc lengths s0 < s1 (clamped to the line)."""
        s0, s1 = max(0.0, s0), min(self.length, s1)
        inner = self.xy[(self.s > s0) & (self.s < s1)]
        return Polyline.of(np.concatenate([self.point_at(s0)[None], inner, self.point_at(s1)[None]]))

    def resampled(self, step: float) -> Polyline:
        """Evenly spaced vertices about ``step`` metres apart (end points kept)."""
        n = max(2, int(math.ceil(self.length / step)) + 1)
        return Polyline.of(self.point_at(np.linspace(0.0, self.length, n)))

    def project(self, points_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, 2) points -> (arc length (M,), signed lateral offset (M,), + = left) of the nearest point.

        The lateral offset is measured from the nearest segment's line, so beyond the ends it is the
        offset from the extended end segment, not the distance to the end point (see ``distance``)."""
        s, lateral, _ = self._nearest(points_xy)
        return s, lateral

    def distance(self, points_xy: np.ndarray) -> np.ndarray:
        """(M,) Euclidean distance of (M, 2) points to the polyline (its finite extent)."""
        return self._nearest(points_xy)[2]

    def _nearest(self, points_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        a, b = self.xy[:-1], self.xy[1:]  # (N-1, 2)
        ab = b - a
        seg_len = np.linalg.norm(ab, axis=1)
        t = np.einsum("mnk,nk->mn", p[:, None, :] - a[None], ab) / seg_len**2  # (M, N-1)
        t = np.clip(t, 0.0, 1.0)
        closest = a[None] + t[..., None] * ab[None]  # (M, N-1, 2)
        dist = np.linalg.norm(p[:, None, :] - closest, axis=2)
        k = np.argmin(dist, axis=1)
        rows = np.arange(len(p))
        s = self.s[k] + t[rows, k] * seg_len[k]
        rel = p - a[k]
        lateral = (ab[k, 0] * rel[:, 1] - ab[k, 1] * rel[:, 0]) / seg_len[k]
        return s, lateral, dist[rows, k]

    def transformed(self, R: np.ndarray, t: np.ndarray) -> Polyline:
        return Polyline(self.xy @ R.T + t, self.s.copy())


def bezier(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, n: int = 24) -> Polyline:
    """A cubic Bézier from p0 leaving with heading h0 to p1 arriving with heading h1 (turn connectors)."""
    chord = float(np.linalg.norm(p1 - p0))
    k = 0.55 * chord  # close to a circular arc for a quarter turn
    c0 = p0 + k * np.array([math.cos(h0), math.sin(h0)])
    c1 = p1 - k * np.array([math.cos(h1), math.sin(h1)])
    u = np.linspace(0.0, 1.0, n)[:, None]
    pts = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * c0 + 3 * (1 - u) * u**2 * c1 + u**3 * p1
    return Polyline.of(pts)


def rectangle(center: np.ndarray, length: float, width: float, yaw: float) -> np.ndarray:
    """(4, 2) corners, counter-clockwise, of a rectangle with ``length`` along heading ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    fwd, left = np.array([c, s]) * length / 2, np.array([-s, c]) * width / 2
    center = np.asarray(center, dtype=np.float64)
    return np.stack([center - fwd - left, center + fwd - left, center + fwd + left, center - fwd + left])


def point_in_polygon(points_xy: np.ndarray, polygon_xy: np.ndarray) -> np.ndarray:
    """(M, 2) points inside a simple (N, 2) polygon -> (M,) bool (even-odd rule)."""
    p = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    v = np.asarray(polygon_xy, dtype=np.float64)
    w = np.roll(v, -1, axis=0)
    x, y = p[:, 0:1], p[:, 1:2]  # (M, 1)
    crosses = (v[None, :, 1] > y) != (w[None, :, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = v[None, :, 0] + (y - v[None, :, 1]) * (w[None, :, 0] - v[None, :, 0]) / (
            w[None, :, 1] - v[None, :, 1]
        )
    return np.sum(crosses & (x < x_at), axis=1) % 2 == 1


# ---------------------------------------------------------------------------------------------
# The road network


@dataclass(frozen=True)
class Road:
    """A two-way road around a reference (centre) line. Lanes to the right of the line drive along it
    (``lanes_fwd``), lanes to the left drive against it (``lanes_bwd``); lane 1 is next to the centre."""

    name: str
    ref: Polyline
    lanes_fwd: int
    lanes_bwd: int
    lane_width: float
    shoulder: float  # curbside parking / works strip on both sides
    sidewalk: float

    def half_width(self, side: int) -> float:
        """Carriageway half width (lanes + shoulder) on the right (side=-1) or left (side=+1)."""
        lanes = self.lanes_fwd if side < 0 else self.lanes_bwd
        return lanes * self.lane_width + self.shoulder

    @property
    def max_half_width(self) -> float:
        return max(self.half_width(-1), self.half_width(1))


@dataclass(frozen=True)
class Lane:
    """A lane centre line that traffic follows, in its driving direction."""

    name: str
    path: Polyline
    width: float
    successors: tuple[str, ...] = ()
    left: str | None = None  # neighbouring lane in the same direction (for lane changes)
    right: str | None = None
    stop_s: float | None = None  # arc length of the stop line (front bumper stops here on red)
    signal: str | None = None  # signal group controlling ``stop_s``
    turn: str = ""  # connectors: "straight", "left" or "right"


@dataclass(frozen=True)
class WalkPath:
    """A pedestrian path with the ground height (sidewalk or road) at each vertex."""

    path: Polyline
    z: np.ndarray  # (N,) metres
    road_span: tuple[float, float] | None = None  # crosswalks: the arc lengths of the two curbs

    def z_at(self, s: np.ndarray | float) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=np.float64), self.path.s, self.z)


@dataclass(frozen=True)
class CurbStrip:
    """A curbside shoulder segment where cars park or a works zone sits, in the driving direction of the
    adjacent lanes; ``lane`` is the outermost lane it borders."""

    path: Polyline
    lane: str
    width: float


@dataclass(frozen=True)
class RoadNetwork:
    kind: str  # "straight", "curve" or "intersection"
    layout: Layout
    roads: tuple[Road, ...]
    lanes: dict[str, Lane]
    sidewalks: tuple[WalkPath, ...]  # along the roads, both directions walkable
    crosswalks: tuple[WalkPath, ...]  # curb to curb, starting and ending on the sidewalk
    curbs: tuple[CurbStrip, ...]
    ego_lanes: tuple[str, ...]  # lanes the ego may start on (the "main" approach)
    ego_start_s: tuple[float, float]  # range of arc lengths on those lanes where the ego may start
    signal_groups: tuple[str, ...]  # signal phase order at the intersection; () without signals


def lane_name(road: str, forward: bool, index: int) -> str:
    """Name of lane ``index`` (1 = next to the centre line) of ``road``."""
    return f"{road}:{'f' if forward else 'b'}{index}"


def _road_lanes(road: Road) -> dict[str, Lane]:
    """The straight-through lanes of a road (no successors yet)."""
    lanes = {}
    for forward, count in ((True, road.lanes_fwd), (False, road.lanes_bwd)):
        for i in range(1, count + 1):
            offset = (i - 0.5) * road.lane_width * (-1 if forward else 1)
            path = road.ref.offset(offset)
            if not forward:
                path = path.reversed()
            # In the driving direction, lane i-1 is on the left, lane i+1 on the right.
            left = lane_name(road.name, forward, i - 1) if i > 1 else None
            right = lane_name(road.name, forward, i + 1) if i < count else None
            name = lane_name(road.name, forward, i)
            lanes[name] = Lane(name, path, road.lane_width, left=left, right=right)
    return lanes


def _strip_polygons(ref: Polyline, d_from: float, d_to: float, max_turn_deg: float = 8.0) -> list[np.ndarray]:
    """Quads covering the band between lateral offsets d_from < d_to along ``ref``: one quad per
    straight stretch, split on curves so that every piece stays convex."""
    head = ref.heading_at(ref.s)
    cuts = [0]
    for k in range(1, len(ref.s)):
        if abs(head[k] - head[cuts[-1]]) > math.radians(max_turn_deg) or k == len(ref.s) - 1:
            cuts.append(k)
    lo, hi = ref.offset(d_from), ref.offset(d_to)
    quads = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        idx = np.arange(a, b + 1)
        quads.append(np.concatenate([lo.xy[idx], hi.xy[idx][::-1]]))
    return quads


def _line_between(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    return np.stack([p0, p1])


# ---------------------------------------------------------------------------------------------
# Builders (local frame)


@dataclass
class _Parts:
    """Mutable accumulator while a layout is being built (local frame)."""

    ground: list[GroundPolygon]
    lines: list[LaneLine]
    sidewalks: list[WalkPath]
    crosswalks: list[WalkPath]
    crosswalk_spots: list[tuple[np.ndarray, float]]  # (centre, radius) to keep props away from


def _road_surface(parts: _Parts, road: Road, s0: float, s1: float) -> None:
    """Asphalt, shoulders and raised sidewalks of ``road`` between arc lengths s0 and s1."""
    ref = road.ref.slice(s0, s1)
    right, left = road.half_width(-1), road.half_width(1)
    for quad in _strip_polygons(ref, -right + road.shoulder, left - road.shoulder):
        parts.ground.append(GroundPolygon("road", quad, _ASPHALT))
    for d0, d1 in ((-right, -right + road.shoulder), (left - road.shoulder, left)):
        for quad in _strip_polygons(ref, d0, d1):
            parts.ground.append(GroundPolygon("road", quad, _SHOULDER))
    for d0, d1 in ((-right - road.sidewalk, -right), (left, left + road.sidewalk)):
        for quad in _strip_polygons(ref, d0, d1):
            parts.ground.append(GroundPolygon("sidewalk", quad, _SIDEWALK, height=CURB_HEIGHT))
    for side in (-1, 1):
        d = side * (road.half_width(side) + road.sidewalk / 2)
        walk = ref.offset(d).resampled(10.0)
        parts.sidewalks.append(WalkPath(walk, np.full(len(walk.s), CURB_HEIGHT)))


def _road_markings(parts: _Parts, road: Road, s0: float, s1: float) -> None:
    """Centre double yellow, dashed lane dividers and solid edge lines between arc lengths s0 and s1.

    Vertices every 10 m even on straight roads: consumers cut lines into pieces per segment, and a
    700 m segment is awkward for any of them (clipping, culling, LIDAR lookups)."""
    ref = road.ref.slice(s0, s1).resampled(10.0)
    for d in (-0.12, 0.12):
        parts.lines.append(LaneLine(ref.offset(d).xy, _YELLOW, 0.12, dashed=False))
    for forward, count in ((True, road.lanes_fwd), (False, road.lanes_bwd)):
        sign = -1 if forward else 1
        for k in range(1, count):
            parts.lines.append(LaneLine(ref.offset(sign * k * road.lane_width).xy, _WHITE, 0.12, dashed=True))
        parts.lines.append(
            LaneLine(ref.offset(sign * count * road.lane_width).xy, _WHITE, 0.15, dashed=False)
        )


def _crosswalk(parts: _Parts, road: Road, s_near: float) -> None:
    """A zebra crosswalk across ``road`` covering arc lengths [s_near, s_near + CROSSWALK_DEPTH], and the
    walk path across it, from just behind one curb to just behind the other."""
    s_mid = s_near + CROSSWALK_DEPTH / 2
    right, left = road.half_width(-1), road.half_width(1)
    # One polygon per crosswalk: the renderer paints the zebra bars into it.
    for quad in _strip_polygons(road.ref.slice(s_near, s_near + CROSSWALK_DEPTH), -right + 0.3, left - 0.3):
        parts.ground.append(GroundPolygon("crosswalk", quad, _WHITE))
    p, h = road.ref.point_at(s_mid), float(road.ref.heading_at(s_mid))
    normal = np.array([-math.sin(h), math.cos(h)])
    # From just behind one curb to just behind the other (where people wait, clear of the sidewalk's
    # walkers), stepping down and up over 0.6 m.
    ends = (-(right + 0.35), -(right - 0.25), left - 0.25, left + 0.35)
    path = Polyline.of(np.stack([p + e * normal for e in ends]))
    z = np.array([CURB_HEIGHT, 0.0, 0.0, CURB_HEIGHT])
    span = (float(path.s[0] + 0.35), float(path.s[-1] - 0.35))
    parts.crosswalks.append(WalkPath(path, z, road_span=span))
    parts.crosswalk_spots.append((p, max(right, left) + road.sidewalk + 2.0))


def _stop_line(parts: _Parts, road: Road, s_line: float, forward: bool) -> None:
    """A solid white stop line across the lanes driving along (forward) or against the reference."""
    p, h = road.ref.point_at(s_line), float(road.ref.heading_at(s_line))
    normal = np.array([-math.sin(h), math.cos(h)])
    lanes = road.lanes_fwd if forward else road.lanes_bwd
    far = lanes * road.lane_width * (-1 if forward else 1)
    parts.lines.append(
        LaneLine(_line_between(p + 0.2 * np.sign(far) * normal, p + far * normal), _WHITE, 0.4, False)
    )


def _random_road(
    rng: np.random.Generator, name: str, ref: Polyline, lanes: tuple[int, int] | None = None
) -> Road:
    if lanes is None:
        lanes = ((1, 1), (2, 1), (1, 2), (2, 2))[int(rng.integers(4))]
    return Road(
        name=name,
        ref=ref,
        lanes_fwd=lanes[0],
        lanes_bwd=lanes[1],
        lane_width=float(rng.uniform(3.3, 3.7)),
        shoulder=float(rng.uniform(2.2, 2.8)),
        sidewalk=float(rng.uniform(3.0, 4.2)),
    )


def _curb_strips(road: Road, s0: float, s1: float) -> list[CurbStrip]:
    """The two shoulders of ``road`` between s0 and s1, each in its adjacent lanes' driving direction."""
    ref = road.ref.slice(s0, s1)
    strips = []
    if road.lanes_fwd:
        path = ref.offset(-(road.half_width(-1) - road.shoulder / 2))
        strips.append(CurbStrip(path, lane_name(road.name, True, road.lanes_fwd), road.shoulder))
    if road.lanes_bwd:
        path = ref.offset(road.half_width(1) - road.shoulder / 2).reversed()
        strips.append(CurbStrip(path, lane_name(road.name, False, road.lanes_bwd), road.shoulder))
    return strips


@dataclass(frozen=True)
class _Built:
    parts: _Parts
    roads: list[Road]
    lanes: dict[str, Lane]
    curbs: list[CurbStrip]
    signal_groups: tuple[str, ...]
    ego_lanes: tuple[str, ...]
    ego_start_s: tuple[float, float]


def _build_open_road(rng: np.random.Generator, curve: bool, lanes: tuple[int, int] | None) -> _Built:
    """A straight road (with a midblock crosswalk) or a straight-curve-straight road."""
    if curve:
        radius = float(rng.uniform(60.0, 160.0))
        turn = math.radians(float(rng.uniform(45.0, 100.0)))
        sign = 1.0 if rng.random() < 0.5 else -1.0
        lead_in, lead_out = float(rng.uniform(150.0, 250.0)), 300.0
        # The arc starts at the local origin heading +x and bends left (sign > 0) or right.
        a = np.linspace(0.0, turn, max(8, int(math.degrees(turn) / 3)))
        arc = np.stack([radius * np.sin(a), sign * radius * (1 - np.cos(a))], axis=1)
        end_dir = np.array([math.cos(turn), sign * math.sin(turn)])
        ref = Polyline.of(np.concatenate([[[-lead_in, 0.0]], arc, [arc[-1] + lead_out * end_dir]]))
    else:
        ref = Polyline.of(np.array([[-350.0, 0.0], [350.0, 0.0]]))
    road = _random_road(rng, "main", ref, lanes)
    parts = _Parts([], [], [], [], [])
    _road_surface(parts, road, 0.0, ref.length)
    _road_markings(parts, road, 0.0, ref.length)
    curbs = _curb_strips(road, 0.0, ref.length)
    if not curve:
        # A midblock zebra 40-210 m ahead of the ego's start range below.
        s_cross = float(rng.uniform(200.0, 320.0))
        _crosswalk(parts, road, s_cross)
        curbs = _curb_strips(road, 0.0, s_cross - 10.0) + _curb_strips(
            road, s_cross + CROSSWALK_DEPTH + 10.0, ref.length
        )
    lanes = _road_lanes(road)
    ego_lanes = tuple(lane_name("main", True, i) for i in range(1, road.lanes_fwd + 1))
    # The ego starts 40-140 m before the curve, or 40-210 m before the straight road's zebra.
    start = (max(10.0, lead_in - 140.0), lead_in - 40.0) if curve else (110.0, 160.0)
    return _Built(parts, [road], lanes, curbs, (), ego_lanes, start)


def _build_intersection(rng: np.random.Generator) -> _Built:
    """A signalised four-way intersection at the local origin; the ego approaches from the west arm."""
    arm_length = 320.0
    ew_lanes = ((1, 1), (2, 2), (2, 1), (1, 2))[int(rng.integers(4))]
    ns_lanes = ((1, 1), (2, 2), (1, 1), (2, 1))[int(rng.integers(4))]
    proto_ew = _random_road(rng, "proto", Polyline.of(np.array([[0.0, 0.0], [1.0, 0.0]])), ew_lanes)
    proto_ns = _random_road(rng, "proto", Polyline.of(np.array([[0.0, 0.0], [1.0, 0.0]])), ns_lanes)
    # Eastbound lanes count as the E arm's "fwd" and the W arm's "bwd" lanes (refs point outwards).
    half_ew, half_ns = proto_ew.max_half_width, proto_ns.max_half_width
    arms: dict[str, tuple[float, Road]] = {}
    for arm, angle in (("E", 0.0), ("N", 90.0), ("W", 180.0), ("S", 270.0)):
        proto = proto_ew if arm in "EW" else proto_ns
        start = half_ns if arm in "EW" else half_ew  # the arm begins where the crossing carriageway ends
        out_lanes, in_lanes = (
            (proto.lanes_fwd, proto.lanes_bwd) if arm in "EN" else (proto.lanes_bwd, proto.lanes_fwd)
        )
        d = np.array([math.cos(math.radians(angle)), math.sin(math.radians(angle))])
        ref = Polyline.of(np.stack([d * start, d * (start + arm_length)]))
        arms[arm] = (angle, replace(proto, name=arm, ref=ref, lanes_fwd=out_lanes, lanes_bwd=in_lanes))

    parts = _Parts([], [], [], [], [])
    lanes: dict[str, Lane] = {}
    curbs: list[CurbStrip] = []
    box = np.array([[-half_ns, -half_ew], [half_ns, -half_ew], [half_ns, half_ew], [-half_ns, half_ew]])
    parts.ground.append(GroundPolygon("road", box, _ASPHALT))
    stop_s_from_box = CROSSWALK_DEPTH + 0.5 + STOP_LINE_GAP
    for arm, (_, road) in arms.items():
        _road_surface(parts, road, 0.0, road.ref.length)
        _road_markings(parts, road, stop_s_from_box, road.ref.length)
        _crosswalk(parts, road, 0.5)
        _stop_line(parts, road, stop_s_from_box, forward=False)
        curbs += _curb_strips(road, stop_s_from_box + 15.0, road.ref.length)
        arm_lanes = _road_lanes(road)
        for name, lane in arm_lanes.items():
            if name.split(":")[1].startswith("b"):  # inbound: ends at the box edge, stops at the stop line
                arm_lanes[name] = replace(lane, stop_s=lane.path.length - stop_s_from_box, signal=arm)
        lanes.update(arm_lanes)

    # Turn connectors through the box. From inbound arm A (vehicles heading angle+180): straight exits
    # through the opposite arm, left through the arm at angle-90, right through angle+90.
    order = ("E", "N", "W", "S")
    for arm in order:
        _, road_in = arms[arm]
        k = order.index(arm)
        targets = {"straight": order[(k + 2) % 4], "left": order[(k + 3) % 4], "right": order[(k + 1) % 4]}
        n_in = road_in.lanes_bwd
        for turn, target in targets.items():
            road_out = arms[target][1]
            n_out = road_out.lanes_fwd
            if turn == "straight":
                pairs = [(i, min(i, n_out)) for i in range(1, n_in + 1)]
            elif turn == "left":
                pairs = [(1, 1)]
            else:
                pairs = [(n_in, n_out)]
            for i_in, i_out in pairs:
                lane_in = lanes[lane_name(arm, False, i_in)]
                lane_out = lanes[lane_name(target, True, i_out)]
                p0, p1 = lane_in.path.xy[-1], lane_out.path.xy[0]
                h0 = float(lane_in.path.heading_at(lane_in.path.length))
                h1 = float(lane_out.path.heading_at(0.0))
                path = Polyline.of(np.stack([p0, p1])) if turn == "straight" else bezier(p0, h0, p1, h1)
                name = f"{lane_in.name}>{lane_out.name}"
                lanes[name] = Lane(name, path, lane_in.width, successors=(lane_out.name,), turn=turn)
                lanes[lane_in.name] = replace(
                    lanes[lane_in.name], successors=lanes[lane_in.name].successors + (name,)
                )
    roads = [arms[a][1] for a in order]
    ego_lanes = tuple(lane_name("W", False, i) for i in range(1, arms["W"][1].lanes_bwd + 1))
    # The ego starts 40-120 m before its stop line.
    stop_s = lanes[ego_lanes[0]].stop_s
    # Exclusive phases per approach, starting with the ego's: no conflicting movements share a green.
    return _Built(
        parts, roads, lanes, curbs, ("W", "S", "E", "N"), ego_lanes, (stop_s - 120.0, stop_s - 40.0)
    )


def _place_props(rng: np.random.Generator, roads: list[Road], parts: _Parts, kind: str) -> list[Prop]:
    """Buildings, trees and street lights along every road, kept off all carriageways and sidewalks."""

    def clear_of_roads(points: np.ndarray, extra: float) -> bool:
        for road in roads:
            ref = road.ref
            if kind == "intersection":  # arms reach to the centre so that the box counts as road
                ref = Polyline.of(np.stack([np.zeros(2), ref.xy[-1]]))
            _, lateral, dist = ref._nearest(points)
            half = np.where(lateral < 0, road.half_width(-1), road.half_width(1))
            if np.any(dist < half + road.sidewalk + extra):
                return False
        return True

    props: list[Prop] = []
    footprints: list[np.ndarray] = []
    for road in roads:
        for side in (-1, 1):
            curb = road.half_width(side)
            s = float(rng.uniform(0.0, 10.0))
            while s < road.ref.length - 5.0:
                frontage, depth = float(rng.uniform(10.0, 30.0)), float(rng.uniform(10.0, 22.0))
                setback = float(rng.uniform(1.0, 6.0))
                s_mid = s + frontage / 2
                if rng.random() < 0.85:
                    h = float(road.ref.heading_at(s_mid))
                    normal = np.array([-math.sin(h), math.cos(h)])
                    d = side * (curb + road.sidewalk + setback + depth / 2)
                    center = road.ref.point_at(s_mid) + d * normal
                    corners = rectangle(center, frontage, depth, h)
                    if clear_of_roads(np.concatenate([corners, center[None]]), 0.5) and not (
                        footprints and rectangles_overlap(corners[None], np.stack(footprints)).any()
                    ):
                        footprints.append(corners)
                        height = float(rng.choice([rng.uniform(5.0, 12.0), rng.uniform(12.0, 30.0)]))
                        color = np.array(_BUILDING_COLORS[int(rng.integers(len(_BUILDING_COLORS)))])
                        color = tuple(int(c) for c in np.clip(color + rng.integers(-12, 13, 3), 0, 255))
                        props.append(
                            Prop(
                                "building",
                                (float(center[0]), float(center[1])),
                                (frontage, depth, height),
                                h,
                                color,
                            )
                        )
                s += frontage + float(rng.uniform(2.0, 12.0))
            # Trees near the back of the sidewalk, street lights near the curb.
            for kind_, spacing, d_in, chance in (
                ("tree", (11.0, 20.0), road.sidewalk - 0.45, 0.7),
                ("pole", (28.0, 36.0), 0.4, 1.0),
            ):
                s = float(rng.uniform(0.0, spacing[1]))
                while s < road.ref.length:
                    h = float(road.ref.heading_at(s))
                    normal = np.array([-math.sin(h), math.cos(h)])
                    center = road.ref.point_at(s) + side * (curb + d_in) * normal
                    others_clear = all(
                        other is road
                        or (
                            other.ref.distance(center[None]) > other.max_half_width + other.sidewalk + 0.3
                        ).all()
                        for other in roads
                    ) and all(np.linalg.norm(center - c) > r for c, r in parts.crosswalk_spots)
                    if others_clear and rng.random() < chance:
                        # A few sizes per kind, so that the renderer's mesh cache is reused.
                        if kind_ == "tree":
                            crown = float(rng.choice([3.2, 4.0, 4.8, 5.6]))
                            size = (crown, crown, float(rng.choice([5.5, 7.0, 8.5])))
                            color = _TREE_COLORS[int(rng.integers(len(_TREE_COLORS)))]
                        else:
                            size, color = (0.25, 0.25, float(rng.choice([7.0, 8.0, 9.0]))), _POLE_COLOR
                        props.append(Prop(kind_, (float(center[0]), float(center[1])), size, h, color))
                    s += float(rng.uniform(*spacing))
    return props


# ---------------------------------------------------------------------------------------------
# Public entry point


def make_layout(
    seed: int | np.random.Generator, kind: str | None = None, lanes: tuple[int, int] | None = None
) -> RoadNetwork:
    """A random road network. ``kind`` is "straight", "curve" or "intersection" (None: drawn from the seed);
    ``lanes`` fixes an open road's (forward, backward) lane counts, the ego driving forward.

    The network is built with the ego's approach along local +x and then moved by a random rigid
    transform into the global frame.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if kind is None:
        kind = ("straight", "curve", "intersection", "intersection")[int(rng.integers(4))]
    if kind == "intersection":
        built = _build_intersection(rng)
    elif kind in ("straight", "curve"):
        built = _build_open_road(rng, kind == "curve", lanes)
    else:
        raise ValueError(f"unknown layout kind {kind!r}; expected 'straight', 'curve' or 'intersection'")
    parts = built.parts
    props = _place_props(rng, built.roads, parts, kind)
    extent = 450.0
    grass = np.array([[-extent, -extent], [extent, -extent], [extent, extent], [-extent, extent]])
    ground = [GroundPolygon("grass", grass, _GRASS), *parts.ground]
    # Sidewalks after asphalt and crosswalks last: the renderer paints ground polygons in order.
    ground.sort(key=lambda g: {"grass": 0, "road": 1, "sidewalk": 2, "crosswalk": 3}[g.kind])

    yaw = float(rng.uniform(-math.pi, math.pi))
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    t = rng.uniform(300.0, 1800.0, size=2).round(1)
    move = lambda xy: np.asarray(xy, dtype=np.float64) @ R.T + t  # noqa: E731

    def move_line(p: Polyline) -> Polyline:
        return p.transformed(R, t)

    layout_lanes = {n: replace(lane, path=move_line(lane.path)) for n, lane in built.lanes.items()}
    layout = Layout(
        ground=tuple(replace(g, polygon_xy=move(g.polygon_xy)) for g in ground),
        lane_lines=tuple(replace(line, polyline_xy=move(line.polyline_xy)) for line in parts.lines),
        props=tuple(
            replace(p, center_xy=tuple(float(v) for v in move(p.center_xy)), yaw=p.yaw + yaw) for p in props
        ),
        lanes={n: lane.path.xy for n, lane in layout_lanes.items()},
    )
    return RoadNetwork(
        kind=kind,
        layout=layout,
        roads=tuple(replace(r, ref=move_line(r.ref)) for r in built.roads),
        lanes=layout_lanes,
        sidewalks=tuple(replace(w, path=move_line(w.path)) for w in parts.sidewalks),
        crosswalks=tuple(replace(w, path=move_line(w.path)) for w in parts.crosswalks),
        curbs=tuple(replace(c_, path=move_line(c_.path)) for c_ in built.curbs),
        ego_lanes=built.ego_lanes,
        ego_start_s=built.ego_start_s,
        signal_groups=built.signal_groups,
    )


def prune_props(network: RoadNetwork, points_xy: np.ndarray, radius: float) -> RoadNetwork:
    """The network without the props farther than ``radius`` from every one of (N, 2) ``points_xy``
    (the ego's reach): nothing there is ever seen, and each prop costs the renderer a mesh."""
    props = network.layout.props
    centers = np.array([p.center_xy for p in props]).reshape(-1, 2)
    d2 = np.min(np.sum((centers[:, None] - np.asarray(points_xy)[None]) ** 2, axis=-1), axis=1)
    keep = tuple(p for p, d in zip(props, d2, strict=True) if d <= radius * radius)
    return replace(network, layout=replace(network.layout, props=keep))

"""Traffic of the demo world: the ego's trajectory and agents of all ten nuScenes detection classes.

A ``Scene`` is a road network plus scripted agents whose trajectories are simulated once, in advance,
on a 0.2 s grid. Vehicles follow lanes with the Intelligent Driver Model: they keep their distance to
whatever is in their lane corridor ahead (vehicles, cyclists, pedestrians on the road), stop at red
signals and yield at occupied crosswalks, and slow for curves. Pedestrians walk sidewalks and cross at
crosswalks; parked cars, works zones (cones, barriers, an excavator, a worker) stand still.

The agents never look at the ego: ``Scene.state_at(t, T_global_from_ego)`` can be called with any ego
pose (the closed-loop evaluation decides it) and the world stays the same. The ego's *logged*
trajectory is simulated after the agents, reacting to them. Where an agent would still touch the ego
or another agent, a crossing pedestrian waits longer or the less essential agent is dropped, and the
scene is simulated again, so the logged data is collision-free.
"""

from __future__ import annotations

import enum
import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from model.data.geometry import (
    EGO_CENTER_X,
    EGO_SIZE_LWH,
    MOVING_SPEED_MPS,
    ego_footprints,
    footprints,
    make_transform,
    rectangles_overlap,
    rot_z,
)
from model.data.world.layout import (
    CURB_HEIGHT,
    CurbStrip,
    Polyline,
    RoadNetwork,
    WalkPath,
    make_layout,
    prune_props,
)
from model.data.world.state import AgentSpec, AgentState, WorldState

DT_S = 0.2  # simulation step
EXTRA_HORIZON_S = 10.0  # simulated beyond the logged scene, for closed-loop runs that go on a little

_A_LAT = 2.2  # m/s^2 comfortable lateral acceleration in curves and turns
_B_COMFORT = 2.0  # m/s^2 planned braking for curves
_B_MAX = 7.5  # m/s^2 emergency braking bound
_LOOKAHEAD_M = 80.0
_PATH_STEP_M = 1.0
_WINDOW_STRIDE = 2  # lookahead samples every 2 m
PROP_RANGE_M = 135.0  # props farther than this from the ego's route are left out (cameras cull at 120 m)


# ---------------------------------------------------------------------------------------------
# Trajectories


@dataclass(frozen=True)
class Track:
    """A pose every ``dt_s`` seconds from ``t0_us``. Outside its span the pose holds and velocity is 0."""

    t0_us: int
    dt_s: float
    xy: np.ndarray  # (T, 2) global
    z: np.ndarray  # (T,) box-centre height
    yaw: np.ndarray  # (T,) radians, unwrapped
    velocity: np.ndarray  # (T, 2) m/s global

    @staticmethod
    def from_poses(t0_us: int, dt_s: float, xy: np.ndarray, z: np.ndarray, yaw: np.ndarray) -> Track:
        xy = np.asarray(xy, dtype=np.float64)
        velocity = np.gradient(xy, dt_s, axis=0) if len(xy) > 1 else np.zeros_like(xy)
        return Track(t0_us, dt_s, xy, np.asarray(z, dtype=np.float64), np.unwrap(yaw), velocity)

    @staticmethod
    def static(t0_us: int, steps: int, xy: np.ndarray, z: float, yaw: float) -> Track:
        return Track(
            t0_us,
            DT_S,
            np.repeat(np.asarray(xy, dtype=np.float64)[None], steps, axis=0),
            np.full(steps, float(z)),
            np.full(steps, float(yaw)),
            np.zeros((steps, 2)),
        )

    @property
    def end_us(self) -> int:
        return self.t0_us + round((len(self.xy) - 1) * self.dt_s * 1e6)

    def _index(self, t_us: int) -> tuple[int, float, bool]:
        f = (t_us - self.t0_us) / 1e6 / self.dt_s
        inside = 0.0 <= f <= len(self.xy) - 1
        f = min(max(f, 0.0), len(self.xy) - 1.0)
        i = min(int(f), len(self.xy) - 2) if len(self.xy) > 1 else 0
        return i, f - i, inside

    def pose_at(self, t_us: int) -> tuple[np.ndarray, float, float, np.ndarray]:
        """(xy (2,), z, yaw, velocity (2,)) at ``t_us``, linearly interpolated."""
        if len(self.xy) == 1:
            return self.xy[0].copy(), float(self.z[0]), float(self.yaw[0]), np.zeros(2)
        i, a, inside = self._index(t_us)
        xy = (1 - a) * self.xy[i] + a * self.xy[i + 1]
        z = (1 - a) * self.z[i] + a * self.z[i + 1]
        yaw = (1 - a) * self.yaw[i] + a * self.yaw[i + 1]
        velocity = (1 - a) * self.velocity[i] + a * self.velocity[i + 1] if inside else np.zeros(2)
        return xy, float(z), float(yaw), velocity

    def speed(self) -> np.ndarray:
        """(T,) planar speed."""
        return np.hypot(self.velocity[:, 0], self.velocity[:, 1])


class Motion(enum.Enum):
    """How an agent moves, which with its category decides its nuScenes attribute."""

    DRIVEN = "driven"  # vehicle.moving / vehicle.stopped; ridden cycles: cycle.with_rider
    PARKED = "parked"  # vehicle.parked; cycles: cycle.without_rider
    PEDESTRIAN = "pedestrian"  # pedestrian.moving / pedestrian.standing
    OBJECT = "object"  # cones and barriers: no attribute


_CYCLES = ("vehicle.bicycle", "vehicle.motorcycle")


def attribute_for(spec: AgentSpec, motion: Motion, speed: float) -> str:
    """The nuScenes attribute of an agent moving at ``speed`` m/s."""
    moving = speed > MOVING_SPEED_MPS
    if spec.category in _CYCLES:
        return "cycle.with_rider" if spec.has_rider else "cycle.without_rider"
    if motion is Motion.PEDESTRIAN:
        return "pedestrian.moving" if moving else "pedestrian.standing"
    if motion is Motion.PARKED:
        return "vehicle.parked"
    if motion is Motion.DRIVEN:
        return "vehicle.moving" if moving else "vehicle.stopped"
    return ""


@dataclass(frozen=True)
class ScriptedAgent:
    spec: AgentSpec
    track: Track
    motion: Motion

    def state_at(self, t_us: int) -> AgentState:
        xy, z, yaw, velocity = self.track.pose_at(t_us)
        return AgentState(
            spec=self.spec,
            center_global=np.array([xy[0], xy[1], z]),
            yaw_global=float(math.remainder(yaw, 2 * math.pi)),
            velocity_global=velocity,
            attribute=attribute_for(self.spec, self.motion, float(np.hypot(velocity[0], velocity[1]))),
        )


@dataclass(frozen=True)
class SignalPlan:
    """Exclusive green phases, one approach at a time, in ``groups`` order, cycling."""

    groups: tuple[str, ...]
    first_green_s: float  # when groups[0] turns green, seconds after the scene start (may be < 0)
    green_s: float = 7.0
    clearance_s: float = 3.0  # all red between phases

    def is_green(self, group: str, t_s: float) -> bool:
        phase = self.green_s + self.clearance_s
        k = self.groups.index(group)
        return (t_s - self.first_green_s - k * phase) % (phase * len(self.groups)) < self.green_s


@dataclass(frozen=True)
class Scene:
    """A generated scene: a static layout, scripted agents and the ego's logged trajectory."""

    name: str
    description: str
    network: RoadNetwork
    agents: tuple[ScriptedAgent, ...]
    ego: Track  # the ego origin (rear axle): xy, yaw; z = 0
    start_us: int
    duration_s: float
    time_of_day: float
    signals: SignalPlan | None = None
    hazards: tuple[str, ...] = ()  # instance tokens of scripted safety-critical actors
    seed: int = 0
    ego_plan: EgoPlan | None = None  # the logged ego's lanes, speed and manoeuvres

    def key_frame_times(self, hz: float = 2.0) -> list[int]:
        """Key-frame timestamps (microseconds) over the logged duration."""
        n = max(1, int(round(self.duration_s * hz)))
        return [self.start_us + round(k * 1e6 / hz) for k in range(n)]

    def ego_pose(self, t_us: int) -> np.ndarray:
        """(4, 4) T_global_from_ego of the logged ego at ``t_us``."""
        xy, _, yaw, _ = self.ego.pose_at(t_us)
        return make_transform(rot_z(yaw), (xy[0], xy[1], 0.0))

    def state_at(self, t_us: int, T_global_from_ego: np.ndarray | None = None) -> WorldState:
        """The world at ``t_us`` seen from ``T_global_from_ego`` (default: the logged ego pose).

        The agents do not depend on the ego pose passed in.
        """
        T = (
            self.ego_pose(t_us)
            if T_global_from_ego is None
            else np.asarray(T_global_from_ego, dtype=np.float64)
        )
        return WorldState(
            layout=self.network.layout,
            agents=tuple(agent.state_at(t_us) for agent in self.agents),
            T_global_from_ego=T,
            timestamp=int(t_us),
            time_of_day=self.time_of_day,
        )

    def descriptions(self) -> dict[str, str]:
        """instance_token -> visual description of every agent."""
        return {a.spec.instance_token: a.spec.description for a in self.agents}


# ---------------------------------------------------------------------------------------------
# Appearance: categories, sizes, colours, descriptions

# (name, rgb, weight): common car colours are common.
_VEHICLE_COLORS: tuple[tuple[str, tuple[int, int, int], float], ...] = (
    ("white", (232, 232, 228), 0.22),
    ("black", (24, 24, 27), 0.16),
    ("grey", (108, 110, 114), 0.13),
    ("silver", (178, 180, 184), 0.12),
    ("blue", (34, 68, 150), 0.09),
    ("red", (168, 24, 28), 0.09),
    ("dark green", (28, 78, 50), 0.04),
    ("beige", (198, 184, 148), 0.04),
    ("yellow", (228, 188, 36), 0.03),
    ("orange", (216, 108, 30), 0.03),
    ("brown", (98, 68, 44), 0.03),
    ("light blue", (130, 170, 210), 0.02),
)
_JACKET_COLORS: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("red", (180, 30, 36)),
    ("blue", (36, 70, 160)),
    ("green", (40, 120, 60)),
    ("yellow", (226, 190, 40)),
    ("black", (26, 26, 30)),
    ("white", (225, 225, 222)),
    ("grey", (120, 120, 124)),
    ("orange", (220, 110, 30)),
    ("purple", (110, 50, 140)),
    ("brown", (110, 76, 50)),
    ("pink", (220, 120, 160)),
)
_CAR_BODIES = (
    ("sedan", (4.65, 1.84, 1.46)),
    ("hatchback", (4.10, 1.76, 1.50)),
    ("SUV", (4.80, 1.95, 1.74)),
    ("van", (5.10, 2.00, 1.98)),
    ("station wagon", (4.75, 1.84, 1.52)),
)
_TRUCK_BODIES = (("box truck", (7.6, 2.50, 3.30)), ("delivery truck", (6.4, 2.25, 2.85)))


def _token(seed: int, key: str) -> str:
    """A nuScenes-looking 32-hex token, deterministic in (scene seed, key)."""
    return hashlib.md5(f"bevlm-world/{seed}/{key}".encode()).hexdigest()


def _jitter(
    rng: np.random.Generator, size: tuple[float, float, float], rel: float = 0.05
) -> tuple[float, float, float]:
    return tuple(round(float(v * rng.uniform(1 - rel, 1 + rel)), 3) for v in size)  # type: ignore[return-value]


class _SpecMaker:
    """Makes agent specs for one scene, with distinct descriptions where the palette allows."""

    def __init__(self, rng: np.random.Generator, seed: int) -> None:
        self.rng = rng
        self.seed = seed
        self.count = 0
        self.used: set[str] = set()

    def _vehicle_color(self) -> tuple[str, tuple[int, int, int]]:
        weights = np.array([w for _, _, w in _VEHICLE_COLORS])
        k = int(self.rng.choice(len(_VEHICLE_COLORS), p=weights / weights.sum()))
        return _VEHICLE_COLORS[k][0], _VEHICLE_COLORS[k][1]

    def _jacket_color(self) -> tuple[str, tuple[int, int, int]]:
        return _JACKET_COLORS[int(self.rng.integers(len(_JACKET_COLORS)))]

    def _colored(
        self, template: str, palette: Callable[[], tuple[str, tuple[int, int, int]]]
    ) -> tuple[str, tuple[int, int, int]]:
        """``template`` with "{}" replaced by a colour name; up to five draws for a description not yet
        used in this scene."""
        for _ in range(5):
            name, color = palette()
            text = template.format(name)
            if text not in self.used:
                break
        self.used.add(text)
        return text, color

    def make(self, cls: str, *, rider: bool = False, child: bool = False, role: str = "") -> AgentSpec:
        """A spec for detection class ``cls``. ``role``: "worker" or "police" for pedestrians, "semi" for
        a truck that pulls a trailer."""
        rng = self.rng
        has_rider = False
        if cls == "car":
            body, size = _CAR_BODIES[int(rng.choice(len(_CAR_BODIES), p=(0.38, 0.2, 0.24, 0.08, 0.1)))]
            text, color = self._colored("{} " + body, self._vehicle_color)
            category, size = "vehicle.car", _jitter(rng, size)
        elif cls == "truck":
            body, size = (
                ("semi truck", (6.2, 2.5, 3.5)) if role == "semi" else _TRUCK_BODIES[int(rng.integers(2))]
            )
            text, color = self._colored("{} " + body, self._vehicle_color)
            category, size = "vehicle.truck", _jitter(rng, size)
        elif cls == "bus":
            options = (
                ("white", (230, 230, 226)),
                ("red", (180, 30, 30)),
                ("blue", (40, 80, 170)),
                ("green", (40, 130, 80)),
            )
            if rng.random() < 0.2:
                text, color = "yellow school bus", (232, 180, 20)
            else:
                text, color = self._colored("{} city bus", lambda: options[int(rng.integers(len(options)))])
            category, size = "vehicle.bus.rigid", _jitter(rng, (11.5, 2.55, 3.2), 0.06)
        elif cls == "trailer":
            text, color = self._colored("{} trailer", self._vehicle_color)
            category, size = "vehicle.trailer", _jitter(rng, (10.5, 2.5, 3.6), 0.1)
        elif cls == "construction_vehicle":
            options = (("yellow", (230, 176, 20)), ("orange", (226, 112, 24)))
            text, color = self._colored("{} excavator", lambda: options[int(rng.integers(2))])
            category, size = "vehicle.construction", _jitter(rng, (6.4, 2.6, 3.2))
        elif cls == "motorcycle":
            text, color = self._colored("{} motorcycle", self._vehicle_color)
            category, size = "vehicle.motorcycle", _jitter(rng, (2.1, 0.8, 1.55 if rider else 1.2))
            has_rider = rider
        elif cls == "bicycle":
            text, color = self._colored(
                "cyclist on a {} bicycle" if rider else "parked {} bicycle", self._jacket_color
            )
            category, size = "vehicle.bicycle", _jitter(rng, (1.75, 0.6, 1.75 if rider else 1.1))
            has_rider = rider
        elif cls == "pedestrian" and role == "worker":
            text, color = "construction worker in a high-visibility vest", (240, 150, 20)
            category, size = "human.pedestrian.construction_worker", _jitter(rng, (0.72, 0.68, 1.78), 0.08)
        elif cls == "pedestrian" and role == "police":
            text, color = "police officer", (30, 40, 80)
            category, size = "human.pedestrian.police_officer", _jitter(rng, (0.72, 0.68, 1.8), 0.06)
        elif cls == "pedestrian":
            text, color = self._colored(
                ("child" if child else "pedestrian") + " in a {} jacket", self._jacket_color
            )
            category = "human.pedestrian.child" if child else "human.pedestrian.adult"
            size = _jitter(rng, (0.55, 0.5, 1.2) if child else (0.7, 0.66, 1.75), 0.1)
        elif cls == "traffic_cone":
            text, color, category = "traffic cone", (236, 100, 20), "movable_object.trafficcone"
            size = _jitter(rng, (0.42, 0.42, 0.8), 0.08)
        elif cls == "barrier":
            options = (("concrete", (172, 170, 164)), ("red and white", (200, 40, 36)))
            text, color = self._colored("{} barrier", lambda: options[int(rng.integers(2))])
            # nuScenes barriers are thin along their heading: (l, w) about (0.5, 2.5).
            category, size = "movable_object.barrier", _jitter(rng, (0.55, 2.4, 1.0))
        else:
            raise ValueError(f"unknown detection class {cls!r}")
        self.count += 1
        token = _token(self.seed, f"agent-{self.count}")
        return AgentSpec(token, category, size, tuple(int(c) for c in color), text, has_rider)


# ---------------------------------------------------------------------------------------------
# Routes and paths


def lane_route(
    network: RoadNetwork,
    first: str,
    rng: np.random.Generator,
    turn: str | None = None,
    min_length: float = 450.0,
) -> list[str]:
    """Lane names from ``first`` along successors; at a junction take ``turn`` (or a random one)."""
    route = [first]
    total = network.lanes[first].path.length
    while total < min_length:
        successors = network.lanes[route[-1]].successors
        if not successors:
            break
        options = [s for s in successors if turn is None or network.lanes[s].turn == turn] or list(successors)
        weights = np.array([2.0 if network.lanes[s].turn == "straight" else 1.0 for s in options])
        nxt = options[int(rng.choice(len(options), p=weights / weights.sum()))]
        route.append(nxt)
        total += network.lanes[nxt].path.length
        turn = None
    return route


def route_path(network: RoadNetwork, route: list[str]) -> Polyline:
    """The lanes of ``route`` joined end to end."""
    pts = [network.lanes[route[0]].path.xy]
    pts += [network.lanes[name].path.xy[1:] for name in route[1:]]
    return Polyline.of(np.concatenate(pts))


def lane_change_path(first: Polyline, rest: Polyline, s_start: float, length: float) -> Polyline:
    """Drive ``first`` up to ``s_start``, blend over ``length`` metres (smoothstep) onto the parallel
    line ``rest``, then follow ``rest`` to its end."""
    s_blend = np.arange(s_start, s_start + length + 1e-9, 1.0)
    p_from = first.point_at(s_blend)
    s_on_rest, _ = rest.project(p_from)
    p_to = rest.point_at(s_on_rest)
    u = (s_blend - s_start) / length
    w = (u * u * (3 - 2 * u))[:, None]
    blend = (1 - w) * p_from + w * p_to
    head = first.slice(0.0, s_start).xy[:-1]
    tail = rest.slice(float(s_on_rest[-1]), rest.length).xy[1:]
    return Polyline.of(np.concatenate([head, blend, tail]))


@dataclass
class _Stop:
    """A place on a driver's path where its front bumper must stop: at a signal group's red, at an
    occupied crosswalk, or once for ``dwell_s`` seconds (a bus stop)."""

    s: float
    signal: str | None = None
    crosswalk: int | None = None
    dwell_s: float = 0.0
    waited_s: float = 0.0
    done: bool = False


def _path_stops(network: RoadNetwork, path: Polyline, route: list[str]) -> list[_Stop]:
    """Stop lines of the route's lanes and the crosswalks the path crosses, as arc lengths on ``path``."""
    stops = []
    for name in route:
        lane = network.lanes[name]
        if lane.stop_s is not None:
            s, lateral = path.project(lane.path.point_at(lane.stop_s)[None])
            if abs(lateral[0]) < 1.5:
                stops.append(_Stop(float(s[0]), signal=lane.signal))
    for k, walk in enumerate(network.crosswalks):
        assert walk.road_span is not None
        road_part = Polyline.of(walk.path.point_at(np.array(walk.road_span))).resampled(0.5)
        s, lateral = path.project(road_part.xy)
        hit = np.abs(lateral) < 0.7
        if np.any(hit):
            # The walk line runs through the middle of the 3 m deep zebra: stop 2 m before it.
            stops.append(_Stop(float(s[hit].min()) - 2.0, crosswalk=k))
    return stops


# ---------------------------------------------------------------------------------------------
# Vehicle simulation


@dataclass
class _Driver:
    """One lane-following vehicle in the simulation. ``s`` is the reference point's arc length: the box
    centre for agents, the rear axle for the ego."""

    path: Polyline
    s: float
    v: float
    v_des: float
    front: float  # reference point -> front bumper
    back: float  # reference point -> rear bumper
    width: float
    stops: list[_Stop] = field(default_factory=list)
    a_max: float = 1.6
    b_comfort: float = 2.2
    headway_s: float = 1.4
    min_gap: float = 2.5
    trailer: tuple[float, float, float] | None = None  # (distance behind the centre, length, width)
    ignore: frozenset[int] = frozenset()  # external obstacle indices this driver does not react to


def _dense(path: Polyline, s_from: float, s_to: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M, 2) points, (M,) headings and (M,) speed limits every metre from s_from to s_to."""
    s = np.arange(s_from, s_to + _PATH_STEP_M, _PATH_STEP_M)
    xy = path.point_at(s)
    heading = path.heading_at(s)
    kappa = np.abs(np.gradient(heading, _PATH_STEP_M))
    # The sharpest curvature within 3 m either way: the limit must hold through the whole bend.
    padded = np.pad(kappa, 3, mode="edge")
    kappa = np.max(np.stack([padded[k : k + len(kappa)] for k in range(7)]), axis=0)
    v_lim = np.sqrt(_A_LAT / np.maximum(kappa, 1e-4))
    for k in range(len(v_lim) - 2, -1, -1):  # brake ahead of curves
        v_lim[k] = min(v_lim[k], math.sqrt(v_lim[k + 1] ** 2 + 2 * _B_COMFORT * _PATH_STEP_M))
    return xy, heading, v_lim


@dataclass(frozen=True)
class _SimResult:
    s: np.ndarray  # (T, V) reference arc length per step
    v: np.ndarray  # (T, V) speed


def _simulate(
    drivers: list[_Driver],
    external: np.ndarray,
    signals: SignalPlan | None,
    crosswalk_busy: np.ndarray,
) -> _SimResult:
    """Step all drivers together for ``len(external)`` steps of DT_S.

    ``external``: (T, K, 6) obstacles the drivers react to but do not move: x, y, yaw, length, width,
    speed (NaN rows are absent). ``crosswalk_busy``: (T, C) bool, a pedestrian is on or about to step on
    crosswalk c.
    """
    steps, n = len(external), len(drivers)
    s_lo = min(d.s for d in drivers) - d_max_back(drivers) - 5.0 if n else 0.0
    reach = max((d.s + max(d.v, d.v_des) * steps * DT_S for d in drivers), default=0.0)
    s_hi = reach + _LOOKAHEAD_M + 20.0
    dense = [_dense(d.path, s_lo, s_hi) for d in drivers]
    m = len(dense[0][0]) if n else 0
    dense_xy = np.stack([d[0] for d in dense]) if n else np.zeros((0, 0, 2))  # (V, M, 2)
    dense_h = np.stack([d[1] for d in dense]) if n else np.zeros((0, 0))  # (V, M)
    dense_v = np.stack([d[2] for d in dense]) if n else np.zeros((0, 0))
    rows = np.arange(n)
    window = np.arange(0, int(_LOOKAHEAD_M / _PATH_STEP_M), _WINDOW_STRIDE)  # (W,)
    front = np.array([d.front for d in drivers])
    back = np.array([d.back for d in drivers])
    width = np.array([d.width for d in drivers])
    center_off = (front - back) / 2  # reference point -> box centre along the path
    length = front + back
    s = np.array([d.s for d in drivers], dtype=np.float64)
    v = np.array([d.v for d in drivers], dtype=np.float64)
    v_des = np.array([d.v_des for d in drivers])
    a_max = np.array([d.a_max for d in drivers])
    b_comf = np.array([d.b_comfort for d in drivers])
    headway = np.array([d.headway_s for d in drivers])
    min_gap = np.array([d.min_gap for d in drivers])
    trailer_of = [i for i, d in enumerate(drivers) if d.trailer is not None]
    out_s, out_v = np.zeros((steps, n)), np.zeros((steps, n))

    def at(s_query: np.ndarray, which: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f = np.clip((s_query - s_lo) / _PATH_STEP_M, 0, m - 1.001)
        i = f.astype(int)
        a = (f - i)[:, None]
        xy = (1 - a) * dense_xy[which, i] + a * dense_xy[which, i + 1]
        h = (1 - a[:, 0]) * dense_h[which, i] + a[:, 0] * dense_h[which, i + 1]
        return xy, h, dense_v[which, i]

    for k in range(steps):
        out_s[k], out_v[k] = s, v
        if n == 0:
            continue
        t_s = k * DT_S
        c_xy, c_h, _ = at(s + center_off, rows)
        own = np.stack([c_xy[:, 0], c_xy[:, 1], c_h, length, width, v], axis=1)  # (V, 6)
        owner = list(range(n))
        boxes = [own]
        for i in trailer_of:
            dist, t_len, t_wid = drivers[i].trailer  # type: ignore[misc]
            t_xy, t_h, _ = at(np.array([s[i] + center_off[i] - dist]), np.array([i]))
            boxes.append(np.array([[t_xy[0, 0], t_xy[0, 1], t_h[0], t_len, t_wid, v[i]]]))
            owner.append(i)
        ext = external[k]
        present = ~np.isnan(ext[:, 0])
        boxes.append(ext[present])
        ext_index = np.nonzero(present)[0]
        owner += [-1] * int(present.sum())
        obs = np.concatenate(boxes)  # (O, 6)
        owner_arr = np.array(owner)
        is_ext = np.concatenate([np.full(len(obs) - len(ext_index), -1), ext_index])

        # Candidate (driver, obstacle) pairs: roughly ahead and within the lookahead.
        f_xy, f_h, _ = at(s + front, rows)
        rel0 = obs[None, :, :2] - f_xy[:, None]  # (V, O, 2)
        fwd0 = rel0[..., 0] * np.cos(f_h)[:, None] + rel0[..., 1] * np.sin(f_h)[:, None]
        cand = (np.hypot(rel0[..., 0], rel0[..., 1]) < _LOOKAHEAD_M + 12.0) & (fwd0 > -8.0)
        cand &= owner_arr[None, :] != rows[:, None]
        for i, d in enumerate(drivers):
            if d.ignore:
                cand[i] &= ~np.isin(is_ext, list(d.ignore))
        vi, oi = np.nonzero(cand)  # (P,)
        # Nearest lookahead sample of each candidate obstacle on its driver's path.
        base = np.clip(((s + front - s_lo) / _PATH_STEP_M).astype(int), 0, m - 1)
        idx = np.clip(base[vi, None] + window[None], 0, m - 1)  # (P, W)
        win_xy = dense_xy[vi[:, None], idx]  # (P, W, 2)
        d2 = np.sum((obs[oi, None, :2] - win_xy) ** 2, axis=-1)  # (P, W)
        p_idx = idx[np.arange(len(vi)), np.argmin(d2, axis=1)]  # (P,)
        p_h = dense_h[vi, p_idx]
        rel = obs[oi, :2] - dense_xy[vi, p_idx]
        cos_h, sin_h = np.cos(p_h), np.sin(p_h)
        d_long = rel[:, 0] * cos_h + rel[:, 1] * sin_h
        lateral = -rel[:, 0] * sin_h + rel[:, 1] * cos_h
        s_proj = s_lo + p_idx * _PATH_STEP_M + d_long  # arc length of the obstacle centre
        dyaw = obs[oi, 2] - p_h
        half_l, half_w = obs[oi, 3] / 2, obs[oi, 4] / 2
        ext_lat = np.abs(half_l * np.sin(dyaw)) + np.abs(half_w * np.cos(dyaw))
        ext_long = np.abs(half_l * np.cos(dyaw)) + np.abs(half_w * np.sin(dyaw))
        s_front = s[vi] + front[vi]
        mask = (s_proj > s[vi] + front[vi] * 0.5) & (s_proj < s_front + _LOOKAHEAD_M)
        mask &= np.abs(lateral) < width[vi] / 2 + ext_lat + 0.15  # in the lane corridor
        gap = s_proj - ext_long - s_front
        v_lead = obs[oi, 5] * np.cos(dyaw)

        # Virtual obstacles: red signals, occupied crosswalks, dwell stops.
        stop_gap = np.full(n, np.inf)
        for i, d in enumerate(drivers):
            for stop in d.stops:
                if stop.done:
                    continue
                g = stop.s - (s[i] + d.front)
                if g < -0.5:
                    continue
                if stop.dwell_s > 0:
                    if v[i] < 0.1 and g < 1.5:
                        stop.waited_s += DT_S
                        if stop.waited_s >= stop.dwell_s:
                            stop.done = True
                            continue
                    stop_gap[i] = min(stop_gap[i], g)
                    continue
                blocked = (
                    not signals.is_green(stop.signal, t_s)
                    if stop.signal is not None and signals is not None
                    else bool(stop.crosswalk is not None and crosswalk_busy[k, stop.crosswalk])
                )
                # Too close to stop comfortably (the amber dilemma): go on.
                if blocked and g > v[i] ** 2 / (2 * 3.5) - 0.5:
                    stop_gap[i] = min(stop_gap[i], g)

        _, _, v_lim = at(s, rows)
        v0 = np.maximum(np.minimum(v_des, v_lim), 0.5)
        free = 1.0 - (v / v0) ** 4
        sqrt_ab = 2 * np.sqrt(a_max * b_comf)
        vp = v[vi]
        s_star = min_gap[vi] + np.maximum(0.0, vp * headway[vi] + vp * (vp - v_lead) / sqrt_ab[vi])
        inter = np.zeros(n)
        np.maximum.at(inter, vi[mask], (s_star[mask] / np.maximum(gap[mask], 0.1)) ** 2)
        s_star_stop = min_gap * 0.4 + v * headway * 0.5 + v * v / sqrt_ab
        inter_stop = np.where(np.isfinite(stop_gap), (s_star_stop / np.maximum(stop_gap, 0.1)) ** 2, 0.0)
        acc = np.clip(a_max * (free - np.maximum(inter, inter_stop)), -_B_MAX, a_max)
        v_new = np.maximum(0.0, v + acc * DT_S)
        s = s + (v + v_new) / 2 * DT_S
        v = v_new
    return _SimResult(out_s, out_v)


def d_max_back(drivers: list[_Driver]) -> float:
    """The farthest any driver's box or trailer reaches behind its reference point."""
    return max(d.back + (d.trailer[0] + d.trailer[1] / 2 if d.trailer else 0.0) for d in drivers)


def _driver_track(
    d: _Driver, s_hist: np.ndarray, t0_us: int, height: float, reference_center: bool = True
) -> Track:
    """Poses of a simulated driver's box centre (or reference point) along its path."""
    s = s_hist + ((d.front - d.back) / 2 if reference_center else 0.0)
    xy = d.path.point_at(s)
    return Track.from_poses(t0_us, DT_S, xy, np.full(len(s), height / 2), d.path.heading_at(s))


def _trailer_track(d: _Driver, s_hist: np.ndarray, t0_us: int, height: float) -> Track:
    dist = d.trailer[0]  # type: ignore[index]
    s = s_hist + (d.front - d.back) / 2 - dist
    return Track.from_poses(
        t0_us, DT_S, d.path.point_at(s), np.full(len(s), height / 2), d.path.heading_at(s)
    )


# ---------------------------------------------------------------------------------------------
# Pedestrians


def _walk_track(
    walk: WalkPath,
    s0: float,
    direction: int,
    lateral: float,
    speed: float,
    steps: int,
    t0_us: int,
    height: float,
    start_s: float = 0.0,
    pauses: tuple[tuple[float, float], ...] = (),
) -> Track:
    """A walker along ``walk`` from arc length ``s0`` (direction +1/-1), ``lateral`` metres to its left,
    walking from ``start_s`` seconds on at ``speed`` except during ``pauses`` (start, duration)."""
    t = np.arange(steps) * DT_S
    walking = t >= start_s
    for p0, dur in pauses:
        walking &= ~((t >= p0) & (t < p0 + dur))
    # Start, stop and arrive at the path's end with bounded acceleration (1.5 m/s^2).
    s = np.empty(steps)
    s_k, v_k, acc = s0, (speed if walking[0] else 0.0), 1.5
    end = walk.path.length if direction > 0 else 0.0
    for k in range(steps):
        s[k] = s_k
        target = speed if walking[k] else 0.0
        target = min(target, math.sqrt(2 * acc * max(abs(end - s_k) - 0.05, 0.0)))
        v_k = min(max(target, v_k - acc * DT_S), v_k + acc * DT_S)
        s_k += direction * v_k * DT_S
    heading = walk.path.heading_at(s) + (0.0 if direction > 0 else math.pi)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    xy = walk.path.point_at(s) + lateral * normal
    z = walk.z_at(s) + height / 2
    return Track.from_poses(t0_us, DT_S, xy, z, heading)


# ---------------------------------------------------------------------------------------------
# Collisions


def agent_footprints(agent: ScriptedAgent, margin: float = 0.0) -> np.ndarray:
    """(T, 4, 2) an agent's footprint along its track."""
    l, w, _ = agent.spec.size_lwh
    return footprints(agent.track.xy, agent.track.yaw, l + 2 * margin, w + 2 * margin)


def first_ego_contact(
    ego: Track, agents: tuple[ScriptedAgent, ...] | list[ScriptedAgent], margin: float = 0.0
) -> tuple[int, int] | None:
    """(step, agent index) of the first overlap between the ego's and an agent's footprints, or None."""
    ego_fp = ego_footprints(ego.xy, ego.yaw, margin)
    first: tuple[int, int] | None = None
    for i, agent in enumerate(agents):
        steps = min(len(ego_fp), len(agent.track.xy))
        hit = np.nonzero(rectangles_overlap(ego_fp[:steps], agent_footprints(agent)[:steps]))[0]
        if len(hit) and (first is None or hit[0] < first[0]):
            first = (int(hit[0]), i)
    return first


def agent_conflicts(
    agents: list[ScriptedAgent] | tuple[ScriptedAgent, ...], stride: int = 2
) -> list[tuple[int, int]]:
    """Index pairs (i < j) of agents whose footprints overlap at some step, at least one of them moving.
    Pedestrians may brush past each other: pairs of two pedestrians are not reported."""
    fps = [agent_footprints(a)[::stride] for a in agents]
    moving = [bool(a.track.speed().max() > 0.05) for a in agents]
    radius = [float(np.hypot(*a.spec.size_lwh[:2])) / 2 for a in agents]
    pairs = []
    for i in range(len(agents)):
        for j in range(i + 1, len(agents)):
            if not (moving[i] or moving[j]):
                continue
            if agents[i].motion == Motion.PEDESTRIAN and agents[j].motion == Motion.PEDESTRIAN:
                continue
            d = np.linalg.norm(agents[i].track.xy[::stride] - agents[j].track.xy[::stride], axis=1)
            if d.min() > radius[i] + radius[j]:  # cheap reject on the centres' distance
                continue
            if np.any(rectangles_overlap(fps[i], fps[j])):
                pairs.append((i, j))
    return pairs


# ---------------------------------------------------------------------------------------------
# Scene assembly


@dataclass(frozen=True)
class EgoPlan:
    """What the logged ego does: which lane, where it starts, how fast, where it turns or changes lane."""

    start_lane: str
    start_s: float
    speed: float  # desired, m/s
    route: tuple[str, ...]  # lanes driven, from the start lane (or, with a lane change, the target lane)
    turn: str | None = None  # at the intersection: "straight", "left", "right"
    change_to: str | None = None  # neighbour lane to change into
    change_at_s: float = 0.0  # arc length on the start lane where the lane change begins
    change_length: float = 40.0
    # The intent: "fast", "slow", "lane_change", "yield" (to pedestrians at a zebra), "cruise", or at
    # the intersection "stop on red" / "through on green". The scene description says what happened.
    behaviour: str = "cruise"


@dataclass(frozen=True)
class _WalkPlan:
    """A pedestrian's walk, kept so that a crossing can be retimed."""

    walk: WalkPath
    s0: float
    direction: int
    lateral: float
    speed: float
    height: float
    start_s: float = 0.0
    pauses: tuple[tuple[float, float], ...] = ()

    def track(self, steps: int, t0_us: int) -> Track:
        return _walk_track(
            self.walk,
            self.s0,
            self.direction,
            self.lateral,
            self.speed,
            steps,
            t0_us,
            self.height,
            self.start_s,
            self.pauses,
        )


@dataclass
class _Placed:
    """An agent before simulation."""

    spec: AgentSpec
    motion: Motion
    driver: _Driver | None = None  # lane-following vehicles
    track: Track | None = None  # everything else, scripted
    walk: _WalkPlan | None = None
    crosses: int | None = None  # crosswalk index for walkers that cross
    retimed: int = 0  # how often the crossing was postponed to let a vehicle pass


class TrafficBuilder:
    """Places agents on a network and simulates them; one per generated scene."""

    def __init__(
        self, network: RoadNetwork, rng: np.random.Generator, seed: int, steps: int, t0_us: int
    ) -> None:
        self.net = network
        self.rng = rng
        self.seed = seed
        self.steps = steps
        self.t0_us = t0_us
        self.specs = _SpecMaker(rng, seed)
        self.placed: list[_Placed] = []
        self.occupied: dict[str, list[tuple[float, float]]] = {}  # lane or curb key -> [s0, s1] intervals

    # -- bookkeeping

    def _free(self, key: str, s0: float, s1: float, margin: float) -> bool:
        return all(s1 + margin <= a or s0 - margin >= b for a, b in self.occupied.get(key, []))

    def _occupy(self, key: str, s0: float, s1: float) -> None:
        self.occupied.setdefault(key, []).append((s0, s1))

    # -- vehicles on lanes

    def add_lane_vehicle(
        self,
        cls: str,
        lane: str,
        s: float,
        speed: float,
        *,
        turn: str | None = None,
        dwell: tuple[float, float] | None = None,
        lateral: float = 0.0,
        with_trailer: bool = False,
        margin: float = 6.0,
    ) -> bool:
        """A vehicle of class ``cls`` centred at arc length ``s`` of ``lane``, if there is room."""
        rider = cls in ("motorcycle", "bicycle")
        spec = self.specs.make(cls, rider=rider, role="semi" if with_trailer else "")
        l, w, h = spec.size_lwh
        trailer_spec = self.specs.make("trailer") if with_trailer else None
        reach_back = l / 2 + (1.0 + trailer_spec.size_lwh[0] if trailer_spec else 0.0)
        if not self._free(lane, s - reach_back, s + l / 2, margin):
            return False
        self._occupy(lane, s - reach_back, s + l / 2)
        route = lane_route(self.net, lane, self.rng, turn)
        path = route_path(self.net, route)
        if lateral:
            path = path.offset(lateral)
        driver = _Driver(
            path=path,
            s=s,
            v=speed,
            v_des=speed,
            front=l / 2,
            back=l / 2,
            width=w,
            stops=_path_stops(self.net, path, route),
            a_max={"bus": 1.2, "truck": 1.2, "bicycle": 1.0}.get(cls, 1.7),
            trailer=(
                l / 2 + 1.0 + trailer_spec.size_lwh[0] / 2,
                trailer_spec.size_lwh[0],
                trailer_spec.size_lwh[1],
            )
            if trailer_spec
            else None,
        )
        if dwell is not None:
            driver.stops.append(_Stop(s + dwell[0], dwell_s=dwell[1]))
        motion = Motion.DRIVEN
        self.placed.append(_Placed(spec, motion, driver=driver))
        if trailer_spec is not None:
            self.placed.append(_Placed(trailer_spec, Motion.DRIVEN))
        return True

    def fill_lanes(
        self, lanes: list[str], density: float, keep_clear: dict[str, float], near: np.ndarray, radius: float
    ) -> None:
        """Cars (now and then a truck or motorcycle) along ``lanes`` with random headways, within
        ``radius`` of ``near``; on a lane in ``keep_clear`` only ahead of that arc length (so that
        nothing starts behind the ego)."""
        for name in lanes:
            lane = self.net.lanes[name]
            s = lane.path.length - float(self.rng.uniform(5.0, 40.0))
            while s > 10.0:
                if np.linalg.norm(lane.path.point_at(s) - near) > radius:
                    s -= 10.0
                    continue
                cls = str(self.rng.choice(["car", "truck", "motorcycle"], p=[0.86, 0.08, 0.06]))
                speed = (
                    float(self.rng.uniform(7.5, 13.0))
                    if cls != "truck"
                    else float(self.rng.uniform(6.5, 10.5))
                )
                if lane.stop_s is not None and s > lane.stop_s - 40.0:
                    speed = min(speed, math.sqrt(2 * 2.0 * max(0.0, lane.stop_s - s - 3.0)))  # a queue forms
                if s > keep_clear.get(name, -np.inf):
                    self.add_lane_vehicle(cls, name, s, speed, margin=5.0 + speed * 1.2)
                s -= float(self.rng.uniform(12.0, 35.0)) / density + 6.0

    # -- curbside

    def _curb_pose(
        self, strip: CurbStrip, s: float, width: float, lateral_bias: float
    ) -> tuple[np.ndarray, float]:
        h = float(strip.path.heading_at(s))
        normal = np.array([-math.sin(h), math.cos(h)])
        # Negative lateral = towards the curb (the strip runs in the traffic direction, curb on the right).
        # 0.15 m from the curb; what is wider than the strip stands on the sidewalk, not in the lane.
        half = strip.width / 2
        lateral = min(-(half - width / 2 - 0.15), half - 0.1 - width / 2) + lateral_bias
        return strip.path.point_at(s) + lateral * normal, h

    def add_static(
        self, spec: AgentSpec, xy: np.ndarray, yaw: float, motion: Motion, ground_z: float = 0.0
    ) -> None:
        track = Track.static(self.t0_us, self.steps, xy, ground_z + spec.size_lwh[2] / 2, yaw)
        self.placed.append(_Placed(spec, motion, track=track))

    def add_scripted(self, spec: AgentSpec, track: Track, motion: Motion) -> None:
        """An agent that moves on its own clock (a scenario's actor); vehicles react to it."""
        if len(track.xy) != self.steps or track.t0_us != self.t0_us or track.dt_s != DT_S:
            raise ValueError(f"{spec.description}: a scripted track must have {self.steps} steps of {DT_S} s")
        self.placed.append(_Placed(spec, motion, track=track))

    def park_along(
        self, strip_index: int, density: float, near: np.ndarray, radius: float, budget: int
    ) -> int:
        """Up to ``budget`` parked cars (sometimes a motorcycle or truck) on one curb strip, within
        ``radius`` of ``near``; returns how many."""
        strip = self.net.curbs[strip_index]
        key = f"curb{strip_index}"
        s = float(self.rng.uniform(2.0, 10.0))
        count = 0
        while s < strip.path.length - 3.0 and count < budget:
            cls = str(self.rng.choice(["car", "motorcycle", "truck"], p=[0.9, 0.05, 0.05]))
            spec = self.specs.make(cls, rider=False)
            l, w, _ = spec.size_lwh
            if cls == "truck" and w > strip.width + 0.2:
                spec = self.specs.make("car")
                l, w, _ = spec.size_lwh
            xy, h = self._curb_pose(strip, s + l / 2, w, 0.0)
            if (
                np.linalg.norm(xy - near) < radius
                and self._free(key, s, s + l, 1.0)
                and self.rng.random() < density
            ):
                yaw = h + float(self.rng.normal(0.0, 0.03))
                self.add_static(spec, xy, yaw, Motion.PARKED)
                self._occupy(key, s, s + l)
                count += 1
                s += l + float(self.rng.uniform(1.0, 3.0))
            else:
                s += float(self.rng.uniform(3.0, 9.0))
        return count

    def park_one(self, cls: str, near: np.ndarray, motion: Motion) -> bool:
        """One vehicle of class ``cls`` standing at a curb near ``near`` (a fallback for the rare classes:
        a bus at a stop, a parked trailer or motorcycle)."""
        spec = self.specs.make(cls, rider=False)
        l, w, _ = spec.size_lwh
        order = sorted(
            range(len(self.net.curbs)), key=lambda k: float(self.net.curbs[k].path.distance(near[None])[0])
        )
        for k in order:
            strip = self.net.curbs[k]
            s_near, _ = strip.path.project(near[None])
            for s in s_near[0] + np.array([0.0, 15.0, -15.0, 30.0, -30.0, 45.0, 60.0]):
                if 2.0 < s < strip.path.length - l - 2.0 and self._free(f"curb{k}", s, s + l, 1.0):
                    xy, h = self._curb_pose(strip, s + l / 2, w, 0.0)
                    self.add_static(spec, xy, h, motion)
                    self._occupy(f"curb{k}", s, s + l)
                    return True
        return False

    def works_zone(self, strip_index: int, s0: float) -> bool:
        """A works zone on a curb strip from ``s0``: barriers at both ends, cones along the lane edge, an
        excavator and a worker inside."""
        strip = self.net.curbs[strip_index]
        length = float(self.rng.uniform(16.0, 24.0))
        key = f"curb{strip_index}"
        if s0 + length > strip.path.length - 2 or not self._free(key, s0, s0 + length, 2.0):
            return False
        self._occupy(key, s0, s0 + length)
        half = strip.width / 2
        for s_end in (s0, s0 + length):
            spec = self.specs.make("barrier")
            xy, h = self._curb_pose(strip, s_end, spec.size_lwh[1], 0.0)
            xy = strip.path.point_at(s_end)  # barriers span the strip, centred on it
            self.add_static(spec, xy, h, Motion.OBJECT)
        # Cones just inside the lane's edge line, every ~3 m, and a taper before the zone.
        for s in np.arange(s0 - 6.0, s0 + length + 0.1, 3.0):
            h = float(strip.path.heading_at(s))
            normal = np.array([-math.sin(h), math.cos(h)])
            taper = min(1.0, max(0.0, (s - (s0 - 6.0)) / 6.0))
            xy = strip.path.point_at(s) + (half - 0.4 + 0.45 * taper) * normal
            self.add_static(self.specs.make("traffic_cone"), xy, h, Motion.OBJECT)
        spec = self.specs.make("construction_vehicle")
        s_mid = s0 + length * float(self.rng.uniform(0.35, 0.6))
        xy, h = self._curb_pose(strip, s_mid, spec.size_lwh[1], 0.0)
        self.add_static(spec, xy, h + (math.pi if self.rng.random() < 0.5 else 0.0), Motion.PARKED)
        worker = self.specs.make("pedestrian", role="worker")
        s_w = s_mid + (spec.size_lwh[0] / 2 + 1.5) * (1 if self.rng.random() < 0.5 else -1)
        xy, h = self._curb_pose(strip, s_w, 0.7, 0.3)
        self.add_static(worker, xy, h + float(self.rng.uniform(-math.pi, math.pi)), Motion.PEDESTRIAN)
        if self.rng.random() < 0.4:  # a police officer watching the traffic at the zone's start
            officer = self.specs.make("pedestrian", role="police")
            xy, h = self._curb_pose(strip, s0 + 1.2, 0.7, 0.2)
            self.add_static(officer, xy, h + math.pi / 2, Motion.PEDESTRIAN)
        return True

    # -- pedestrians

    def _add_walk(self, spec: AgentSpec, plan: _WalkPlan, crossing: int | None = None) -> None:
        self.placed.append(
            _Placed(
                spec, Motion.PEDESTRIAN, track=plan.track(self.steps, self.t0_us), walk=plan, crosses=crossing
            )
        )

    def add_sidewalk_walker(self, walk: WalkPath, s0: float, standing: bool = False) -> None:
        """A pedestrian on a sidewalk keeping to the right, sometimes pausing, sometimes with a child;
        or one standing still."""
        rng = self.rng
        spec = self.specs.make("pedestrian")
        if standing:
            side = 1.0 if rng.random() < 0.5 else -1.0
            plan = _WalkPlan(walk, s0, 1, side * float(rng.uniform(0.2, 0.9)), 0.0, spec.size_lwh[2])
            yaw = float(walk.path.heading_at(s0)) + float(
                rng.choice([0.0, math.pi / 2, -math.pi / 2, math.pi])
            )
            track = replace(plan.track(self.steps, self.t0_us), yaw=np.full(self.steps, yaw))
            self.placed.append(_Placed(spec, Motion.PEDESTRIAN, track=track))
            return
        pauses: tuple[tuple[float, float], ...] = ()
        if rng.random() < 0.3:
            pauses = ((float(rng.uniform(0.0, 12.0)), float(rng.uniform(2.0, 6.0))),)
        direction = 1 if rng.random() < 0.5 else -1
        lateral = -float(rng.uniform(0.15, 0.45))
        speed = float(rng.uniform(1.0, 1.6))
        self._add_walk(spec, _WalkPlan(walk, s0, direction, lateral, speed, spec.size_lwh[2], 0.0, pauses))
        if rng.random() < 0.2:
            child = self.specs.make("pedestrian", child=True)
            self._add_walk(
                child, _WalkPlan(walk, s0, direction, lateral - 0.7, speed, child.size_lwh[2], 0.0, pauses)
            )

    def add_crossers(self, crossing: int, start_s: float) -> None:
        """One or two people (now and then with a child) crossing crosswalk ``crossing`` from
        ``start_s`` seconds on, waiting side by side at the curb until then."""
        rng = self.rng
        walk = self.net.crosswalks[crossing]
        slots = list(rng.permutation([-0.9, 0.0, 0.9]))
        people = [self.specs.make("pedestrian") for _ in range(int(rng.integers(1, 3)))]
        if rng.random() < 0.25:
            people.append(self.specs.make("pedestrian", child=True))
        speed = float(rng.uniform(1.1, 1.5))
        for spec, lateral in zip(people, slots, strict=False):
            start = start_s + float(rng.uniform(0.0, 0.8))
            lateral += float(rng.uniform(-0.1, 0.1))
            self._add_walk(spec, _WalkPlan(walk, 0.0, 1, lateral, speed, spec.size_lwh[2], start), crossing)

    # -- simulation

    def simulate(self, placed: list[_Placed], signals: SignalPlan | None) -> list[ScriptedAgent]:
        """Run the lane vehicles among the scripted agents; returns every agent with its track."""
        scripted = [p for p in placed if p.track is not None]
        ext = np.full((self.steps, len(scripted), 6), np.nan)
        for k, p in enumerate(scripted):
            tr = p.track
            ext[:, k, 0:2] = tr.xy  # type: ignore[union-attr]
            ext[:, k, 2] = tr.yaw  # type: ignore[union-attr]
            ext[:, k, 3], ext[:, k, 4] = p.spec.size_lwh[0], p.spec.size_lwh[1]
            ext[:, k, 5] = tr.speed()  # type: ignore[union-attr]
        busy = _crosswalk_busy(
            self.net, [p.track.xy for p in scripted if p.motion == Motion.PEDESTRIAN], self.steps
        )  # type: ignore[union-attr]
        drivers = [p.driver for p in placed if p.driver is not None]
        for d in drivers:
            for stop in d.stops:
                stop.waited_s, stop.done = 0.0, False
        result = _simulate(drivers, ext, signals, busy)
        agents: list[ScriptedAgent] = []
        k = 0
        for i, p in enumerate(placed):
            if p.driver is not None:
                s_hist = result.s[:, k]
                agents.append(
                    ScriptedAgent(
                        p.spec, _driver_track(p.driver, s_hist, self.t0_us, p.spec.size_lwh[2]), p.motion
                    )
                )
                if p.driver.trailer is not None:
                    trailer = placed[i + 1]
                    agents.append(
                        ScriptedAgent(
                            trailer.spec,
                            _trailer_track(p.driver, s_hist, self.t0_us, trailer.spec.size_lwh[2]),
                            trailer.motion,
                        )
                    )
                k += 1
            elif p.track is not None:
                agents.append(ScriptedAgent(p.spec, p.track, p.motion))
        return agents


def _crosswalk_busy(
    net: RoadNetwork, walkers_xy: list[np.ndarray], steps: int, lead_s: float = 1.5
) -> np.ndarray:
    """(T, C) True while a pedestrian is on the road part of crosswalk c or will step on it within
    ``lead_s``; ``walkers_xy``: (T, 2) positions of every pedestrian."""
    busy = np.zeros((steps, len(net.crosswalks)), dtype=bool)
    lead = int(round(lead_s / DT_S))
    for c, walk in enumerate(net.crosswalks):
        for xy in walkers_xy:
            s, lateral = walk.path.project(xy[:steps])
            lo, hi = walk.road_span  # type: ignore[misc]
            on = (np.abs(lateral) < 2.0) & (s > lo - 0.3) & (s < hi + 0.3)
            if on.any():
                # any(on[k : k + lead]) for every k, from a cumulative sum
                cs = np.concatenate([[0], np.cumsum(on), np.full(lead, on.sum())])
                busy[:, c] |= (cs[lead : lead + steps] - cs[:steps]) > 0
    return busy


def ego_path(net: RoadNetwork, plan: EgoPlan) -> Polyline:
    """The path of the ego's origin (lane change blended in); ``plan.start_s`` is an arc length on it."""
    path = route_path(net, list(plan.route))
    if plan.change_to is None:
        return path
    return lane_change_path(net.lanes[plan.start_lane].path, path, plan.change_at_s, plan.change_length)


def _ego_driver(net: RoadNetwork, plan: EgoPlan) -> _Driver:
    """The ego as a driver along its planned path."""
    path = ego_path(net, plan)
    l, w, _ = EGO_SIZE_LWH
    return _Driver(
        path=path,
        s=plan.start_s,
        v=plan.speed,
        v_des=plan.speed,
        front=EGO_CENTER_X + l / 2,
        back=l / 2 - EGO_CENTER_X,
        width=w,
        stops=_path_stops(net, path, list(plan.route)),
        a_max=1.8,
        b_comfort=2.5,
    )


def _agents_external(agents: list[ScriptedAgent], steps: int) -> np.ndarray:
    ext = np.full((steps, len(agents), 6), np.nan)
    for k, a in enumerate(agents):
        ext[:, k, 0:2] = a.track.xy[:steps]
        ext[:, k, 2] = a.track.yaw[:steps]
        ext[:, k, 3], ext[:, k, 4] = a.spec.size_lwh[0], a.spec.size_lwh[1]
        ext[:, k, 5] = a.track.speed()[:steps]
    return ext


def simulate_ego(
    net: RoadNetwork,
    plan: EgoPlan,
    agents: list[ScriptedAgent],
    signals: SignalPlan | None,
    steps: int,
    t0_us: int,
    ignore: tuple[int, ...] = (),
) -> Track:
    """The logged ego: IDM along its planned path among the (already simulated) agents, obeying the
    signals and yielding at busy crosswalks. Agents listed in ``ignore`` are not reacted to (scenario
    hazards: the logged ego takes no action, as NeuroNCAP's reference run)."""
    driver = _ego_driver(net, plan)
    driver.ignore = frozenset(ignore)
    ext = _agents_external(agents, steps)
    busy = _crosswalk_busy(net, [a.track.xy[:steps] for a in agents if a.motion == Motion.PEDESTRIAN], steps)
    result = _simulate([driver], ext, signals, busy)
    s = result.s[:, 0]
    return Track.from_poses(t0_us, DT_S, driver.path.point_at(s), np.zeros(steps), driver.path.heading_at(s))


def _route_points(net: RoadNetwork, plan: EgoPlan, ahead: float) -> np.ndarray:
    """(N, 2) points every 5 m along the ego's path from 30 m behind its start to ``ahead`` metres on."""
    return ego_path(net, plan).point_at(np.arange(plan.start_s - 30.0, plan.start_s + ahead, 5.0))


def _plan_ego(net: RoadNetwork, rng: np.random.Generator, seconds: float) -> tuple[EgoPlan, float | None]:
    """An ego plan for the network, and (intersection only) when its approach turns green."""
    lanes = list(net.ego_lanes)
    s_lo, s_hi = net.ego_start_s
    if net.kind == "intersection":
        turn = str(rng.choice(["straight", "left", "right"], p=[0.4, 0.3, 0.3]))
        need = {"left": lanes[0], "right": lanes[-1]}.get(turn)
        start_lane = str(rng.choice(lanes))
        speed = float(rng.uniform(8.0, 12.0))
        change_to = None
        stop_s = net.lanes[start_lane].stop_s
        assert stop_s is not None
        # Reach the stop line within the first ~55 % of the scene, so that what happens there is logged.
        s_lo = min(s_hi, max(s_lo, stop_s - 3.4 - speed * 0.55 * seconds))
        if need is not None and need != start_lane:
            change_to = need
            s_lo = s_hi = min(s_lo, stop_s - 75.0)  # leave room for the change before the stop line
        start_s = float(rng.uniform(s_lo, s_hi))
        arrival = (stop_s - start_s - 3.4) / speed
        if rng.random() < 0.55:  # red on arrival: stops and waits
            green = arrival + float(rng.uniform(2.0, max(2.5, min(9.0, seconds - arrival - 4.0))))
            behaviour = "stop on red"
        else:
            green = arrival - float(rng.uniform(0.5, 4.5))
            behaviour = "through on green"
        route = tuple(lane_route(net, change_to or start_lane, rng, turn))
        change_at = start_s + float(rng.uniform(5.0, 12.0))
        plan = EgoPlan(start_lane, start_s, speed, route, turn, change_to, change_at, 35.0, behaviour)
        return plan, green
    options = ["fast", "slow"] + (["lane_change"] * 2 if len(lanes) > 1 else [])
    if net.kind == "straight":
        options.append("yield")
    behaviour = str(rng.choice(options))
    start_lane = str(rng.choice(lanes))
    start_s = float(rng.uniform(s_lo, s_hi))
    speed = {"fast": (11.5, 15.0), "slow": (3.0, 6.0)}.get(behaviour, (8.0, 12.5))
    if behaviour != "lane_change":
        route = tuple(lane_route(net, start_lane, rng))
        return EgoPlan(start_lane, start_s, float(rng.uniform(*speed)), route, behaviour=behaviour), None
    lane = net.lanes[start_lane]
    target = lane.left if lane.left is not None else lane.right
    assert target is not None
    plan = EgoPlan(
        start_lane,
        start_s,
        float(rng.uniform(*speed)),
        tuple(lane_route(net, target, rng)),
        change_to=target,
        change_at_s=start_s + float(rng.uniform(20.0, 70.0)),
        change_length=float(rng.uniform(35.0, 55.0)),
        behaviour=behaviour,
    )
    return plan, None


_DESCRIBE_KIND = {
    "straight": "Straight multi-lane road",
    "curve": "Curved road",
    "intersection": "Signalised four-way intersection",
}


def ego_behaviour(ego: Track, seconds: float, plan: EgoPlan) -> list[str]:
    """What the logged ego visibly does within its first ``seconds``, in words, from its track."""
    n = max(2, int(seconds / DT_S) + 1)
    speed, yaw = ego.speed()[:n], ego.yaw[:n]
    words = []
    turn = float(yaw[-1] - yaw[0])
    if abs(turn) > 0.6:
        words.append(f"ego turns {'left' if turn > 0 else 'right'}")
    elif plan.change_to is not None and plan.change_at_s < ego_path_s(ego, n, plan):
        words.append("ego changes lanes")
    else:
        words.append("ego goes straight")
    if speed.min() < 0.3:
        reason = {"yield": "for pedestrians at a zebra crossing"}.get(plan.behaviour, "")
        if not reason:
            reason = "at a red light" if plan.turn is not None else "behind traffic"
        words.append(f"stops {reason}")
    pace = "fast" if speed.max() > 11.0 else "slowly" if speed.max() < 6.5 else "at moderate speed"
    words.append(f"drives {pace}")
    return words


def ego_path_s(ego: Track, n: int, plan: EgoPlan) -> float:
    """Arc length on the ego's path reached after ``n`` steps."""
    return plan.start_s + float(np.sum(ego.speed()[: n - 1]) * DT_S)


def _describe(
    net: RoadNetwork,
    plan: EgoPlan,
    ego: Track,
    seconds: float,
    agents: list[ScriptedAgent],
    time_of_day: float,
) -> str:
    classes = {a.spec.category for a in agents}
    parts = [_DESCRIBE_KIND[net.kind], *ego_behaviour(ego, seconds, plan)]
    if any(a.motion == Motion.PEDESTRIAN and a.track.speed().max() > 0.5 for a in agents):
        parts.append("pedestrians")
    if "movable_object.trafficcone" in classes:
        parts.append("works zone with cones and barriers")
    if any(a.motion == Motion.PARKED for a in agents):
        parts.append("parked cars")
    if "vehicle.bus.rigid" in classes:
        parts.append("bus")
    if any(a.spec.category == "vehicle.bicycle" and a.spec.has_rider for a in agents):
        parts.append("cyclist")
    parts.append("dusk" if time_of_day < 0.45 else "daytime")
    return ", ".join(parts)


def make_scene(
    seed: int,
    seconds: float = 20.0,
    name: str = "scene-0000",
    kind: str | None = None,
    start_us: int | None = None,
) -> Scene:
    """A random scene: a layout, agents of all ten detection classes and the ego's logged trajectory.

    Deterministic in its arguments. ``kind`` fixes the layout ("straight", "curve", "intersection").
    """
    if seconds <= 0:
        raise ValueError(f"scene length must be positive, got {seconds} s")
    rng = np.random.default_rng(np.random.SeedSequence([7, seed]))
    net = make_layout(rng, kind)
    steps = int(round((seconds + EXTRA_HORIZON_S) / DT_S)) + 1
    if start_us is None:
        # 2024-01-01 plus a seed-dependent offset: nuScenes-like absolute microsecond timestamps.
        start_us = (
            1_704_067_200_000_000 + (seed % 100_000) * 3_600_000_000 + int(rng.integers(0, 3_000_000_000))
        )
    plan, green = _plan_ego(net, rng, seconds)
    signals = SignalPlan(net.signal_groups, green) if green is not None else None
    net = prune_props(net, _route_points(net, plan, 16.0 * (seconds + EXTRA_HORIZON_S)), PROP_RANGE_M)
    time_of_day = float(rng.uniform(0.35, 1.0))

    b = TrafficBuilder(net, rng, seed, steps, start_us)
    ego_lane = net.lanes[plan.start_lane]
    route_xy = _route_points(net, plan, 260.0)
    focus = route_xy[min(len(route_xy) - 1, 12)]  # ~30 m ahead of the start

    # Keep the ego's lanes clear behind it (agents do not react to the ego).
    keep_clear: dict[str, float] = {plan.start_lane: plan.start_s + 20.0}
    if plan.change_to is not None:
        keep_clear[plan.change_to] = plan.start_s + 25.0
    road_lanes = [n for n in net.lanes if ">" not in n]

    # The rare classes first, near the ego's route, so that every scene shows all ten.
    others = [
        n
        for n in road_lanes
        if n not in keep_clear
        and np.min(np.linalg.norm(route_xy[:, None] - net.lanes[n].path.resampled(5.0).xy[None], axis=2))
        < 15.0
    ]
    lanes_near = others or road_lanes

    def place_near(cls: str, lanes: list[str], **kw: object) -> None:
        for _ in range(12):
            lane = str(rng.choice(lanes))
            path = net.lanes[lane].path
            s, _ = path.project(focus[None])
            s_try = float(s[0] + rng.uniform(-40.0, 90.0))
            if 15.0 < s_try < path.length - 15.0 and b.add_lane_vehicle(cls, lane, s_try, **kw):  # type: ignore[arg-type]
                return

    place_near(
        "bus",
        lanes_near,
        speed=float(rng.uniform(6.0, 9.0)),
        dwell=(float(rng.uniform(20.0, 60.0)), float(rng.uniform(4.0, 9.0))) if rng.random() < 0.5 else None,
    )
    place_near("truck", lanes_near, speed=float(rng.uniform(6.5, 10.0)), with_trailer=rng.random() < 0.6)
    place_near("motorcycle", lanes_near, speed=float(rng.uniform(8.0, 13.0)))
    outer = [n for n in lanes_near if net.lanes[n].right is None]
    if outer and rng.random() < 0.7:  # a cyclist near the curb; otherwise a parked bicycle below
        place_near("bicycle", outer, speed=float(rng.uniform(3.5, 6.0)), lateral=-0.9)
    b.fill_lanes(road_lanes, float(rng.uniform(0.45, 0.9)), keep_clear, focus, 140.0)

    # Curbside: a works zone beside the ego's route 35-120 m ahead (where it will drive past), then
    # parked cars.
    strips = list(range(len(net.curbs)))
    rng.shuffle(strips)
    placed_zone = False
    reach = max(40.0, min(120.0, 0.6 * plan.speed * seconds))
    for ahead in rng.uniform(35.0, reach, size=8):
        point = route_xy[min(len(route_xy) - 1, int((30.0 + ahead) / 5.0))]  # route_xy starts 30 m back
        for k in strips:
            s, lateral = net.curbs[k].path.project(point[None])
            if abs(lateral[0]) < 12.0 and b.works_zone(k, float(s[0]) - 8.0):
                placed_zone = True
                break
        if placed_zone:
            break
    if not placed_zone and net.curbs:  # anywhere near the route
        for k in strips:
            if b.works_zone(k, float(rng.uniform(10.0, net.curbs[k].path.length - 30.0))):
                break
    parked_density = float(rng.uniform(0.15, 0.4))
    parked_budget = int(rng.integers(6, 16))
    for k in strips:
        parked_budget -= b.park_along(k, parked_density, focus, 120.0, parked_budget)

    # Every scene has all ten classes: what could not drive stands at a curb.
    present = {p.spec.category for p in b.placed}
    for cls, category, motion in (
        ("bus", "vehicle.bus.rigid", Motion.DRIVEN),
        ("truck", "vehicle.truck", Motion.PARKED),
        ("trailer", "vehicle.trailer", Motion.PARKED),
        ("motorcycle", "vehicle.motorcycle", Motion.PARKED),
    ):
        if category not in present:
            b.park_one(cls, focus, motion)

    # Pedestrians: walkers and standers on sidewalks near the route, crossers at crosswalks.
    near_walks = [w for w in net.sidewalks if np.min(w.path.distance(route_xy)) < 25.0]
    for _ in range(int(rng.integers(6, 12))):
        walk = near_walks[int(rng.integers(len(near_walks)))]
        s, _ = walk.path.project(focus[None])
        s0 = float(np.clip(s[0] + rng.uniform(-50.0, 120.0), 1.0, walk.path.length - 1.0))
        b.add_sidewalk_walker(walk, s0, standing=rng.random() < 0.3)
    for c, walk in enumerate(net.crosswalks):
        if np.min(np.linalg.norm(route_xy[:, None] - walk.path.xy[None], axis=2)) > 40.0:
            continue
        if plan.behaviour == "yield":  # step onto the zebra 3-5 s before the ego would reach it
            s_cross, _ = ego_lane.path.project(walk.path.xy[1:2])
            b.add_crossers(
                c, max(0.0, (s_cross[0] - plan.start_s) / plan.speed - float(rng.uniform(3.0, 5.0)))
            )
        elif rng.random() < 0.6:
            b.add_crossers(c, float(rng.uniform(0.0, 12.0)))
    # A parked bicycle on a sidewalk when no cyclist rides.
    if not any(p.spec.category == "vehicle.bicycle" for p in b.placed):
        walk = near_walks[int(rng.integers(len(near_walks)))]
        s, _ = walk.path.project(focus[None])
        s_b = float(np.clip(s[0] + rng.uniform(0.0, 40.0), 1.0, walk.path.length - 1.0))
        h = float(walk.path.heading_at(s_b))
        normal = np.array([-math.sin(h), math.cos(h)])
        _, lateral = walk.path.project(focus[None])  # the road is on the side of the ego's route
        spec = b.specs.make("bicycle", rider=False)
        xy = walk.path.point_at(s_b) + 1.1 * math.copysign(1.0, lateral[0]) * normal
        b.add_static(spec, xy, h, Motion.PARKED, CURB_HEIGHT)

    return finish_scene(b, net, plan, signals, name, seconds, start_us, time_of_day, seed)


_COMFORT_DECEL = 4.0  # m/s^2; a logged ego braking harder than this re-plans its lane change


def _settle_ego(
    net: RoadNetwork,
    plan: EgoPlan,
    agents: list[ScriptedAgent],
    signals: SignalPlan | None,
    steps: int,
    t0_us: int,
    ignore: tuple[int, ...],
    seconds: float,
) -> tuple[EgoPlan, Track]:
    """The ego's logged run; a lane change that would squeeze it in behind a slower vehicle (hard
    braking) or touch someone moves later or earlier, or is dropped (then a turn becomes straight)."""

    def run(p: EgoPlan) -> tuple[Track, bool]:
        ego = simulate_ego(net, p, agents, signals, steps, t0_us, ignore)
        n = int(seconds / DT_S) + 1
        braking = np.gradient(ego.speed()[:n], DT_S).min() if n > 2 else 0.0
        others = [a for i, a in enumerate(agents) if i not in ignore]
        return ego, bool(braking > -_COMFORT_DECEL and first_ego_contact(ego, others, margin=0.3) is None)

    ego, ok = run(plan)
    if ok or plan.change_to is None:
        return plan, ego
    first = net.lanes[plan.start_lane]
    latest = (first.stop_s if first.stop_s is not None else first.path.length) - plan.change_length - 15.0
    for shift in (15.0, -10.0, 30.0, 45.0):
        change_at = plan.change_at_s + shift
        if plan.start_s + 5.0 <= change_at <= latest:
            candidate = replace(plan, change_at_s=change_at)
            ego_c, ok = run(candidate)
            if ok:
                return candidate, ego_c
    turn = None if plan.turn is None else "straight"
    route = tuple(lane_route(net, plan.start_lane, np.random.default_rng(0), turn))
    keep = replace(
        plan, change_to=None, turn=turn, route=route, behaviour="cruise" if turn is None else plan.behaviour
    )
    return keep, run(keep)[0]


def finish_scene(
    b: TrafficBuilder,
    net: RoadNetwork,
    plan: EgoPlan,
    signals: SignalPlan | None,
    name: str,
    seconds: float,
    start_us: int,
    time_of_day: float,
    seed: int,
    hazards: tuple[str, ...] = (),
    description: str | None = None,
) -> Scene:
    """Simulate; where two agents or an agent and the ego would touch, retime the crossing pedestrian
    or drop the less essential agent, and simulate again. Then build the Scene."""
    placed = list(b.placed)
    hazard_set = set(hazards)
    for _ in range(8):
        agents = b.simulate(placed, signals)  # agents[k] is placed[k]
        ignore = tuple(i for i, a in enumerate(agents) if a.spec.instance_token in hazard_set)
        plan, ego = _settle_ego(net, plan, agents, signals, b.steps, start_us, ignore, seconds)
        pairs = [(i, j) for i, j in agent_conflicts(agents) if i not in ignore and j not in ignore]
        if not pairs:
            others = [i for i in range(len(agents)) if i not in ignore]
            hit = first_ego_contact(ego, [agents[i] for i in others], margin=0.3)
            if hit is None:
                break
            pairs = [(others[hit[1]], others[hit[1]])]
        retime: set[int] = set()
        drop: set[str] = set()
        for i, j in pairs:
            crossers = [k for k in (i, j) if placed[k].crosses is not None and placed[k].retimed < 4]
            if crossers:  # the pedestrian waits for the vehicle instead of walking into it
                retime.add(crossers[0])
                continue
            moving = [bool(agents[k].track.speed().max() > 0.05) for k in (i, j)]
            rank = {
                k: (agents[k].motion == Motion.PEDESTRIAN, m, k) for k, m in zip((i, j), moving, strict=True)
            }
            drop.add(agents[max(rank, key=rank.__getitem__)].spec.instance_token)
        for k in retime:
            p = placed[k]
            assert p.walk is not None
            walk = replace(p.walk, start_s=p.walk.start_s + 3.0)
            placed[k] = replace(p, walk=walk, track=walk.track(b.steps, start_us), retimed=p.retimed + 1)
        placed = _without(placed, drop)
    else:  # still touching after all rounds: leave those agents out
        bad = {k for pair in agent_conflicts(agents) for k in pair if k not in ignore}
        agents = [a for k, a in enumerate(agents) if k not in bad]
    if description is None:
        description = _describe(net, plan, ego, seconds, agents, time_of_day)
    return Scene(
        name,
        description,
        net,
        tuple(agents),
        ego,
        start_us,
        seconds,
        time_of_day,
        signals,
        hazards,
        seed,
        plan,
    )


def _without(placed: list[_Placed], tokens: set[str]) -> list[_Placed]:
    out: list[_Placed] = []
    skip_next = False
    for i, p in enumerate(placed):
        if skip_next:
            skip_next = False
            continue
        tow = p.driver is not None and p.driver.trailer is not None
        pair = {p.spec.instance_token} | ({placed[i + 1].spec.instance_token} if tow else set())
        if pair & tokens:
            skip_next = tow
            continue
        out.append(p)
    return out

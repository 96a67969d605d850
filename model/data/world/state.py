"""The generated world at one instant: what the renderer, the LIDAR caster, the dataset writer and the
closed-loop simulator exchange. Everything here is in the *global* frame (x east, y north, z up).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class AgentSpec:
    """What does not change about an agent over a scene."""

    instance_token: str
    category: str  # nuScenes category, e.g. "vehicle.car", "human.pedestrian.adult"
    size_lwh: tuple[float, float, float]  # metres: length (heading), width, height
    color_rgb: tuple[int, int, int]  # main body colour, 0..255
    description: str  # e.g. "white sedan", "pedestrian in a red jacket"
    has_rider: bool = False  # bicycles and motorcycles


@dataclass(frozen=True)
class AgentState:
    """An agent at one instant."""

    spec: AgentSpec
    center_global: np.ndarray  # (3,) box centre, z = height / 2 on flat ground
    yaw_global: float  # radians
    velocity_global: np.ndarray  # (2,) m/s
    attribute: str  # nuScenes attribute, e.g. "vehicle.moving", "pedestrian.standing", "" for none


@dataclass(frozen=True)
class GroundPolygon:
    """A flat region on the ground (z = 0 unless ``height`` lifts it, e.g. a curb-high sidewalk)."""

    kind: str  # "grass", "road", "sidewalk", "crosswalk"
    polygon_xy: np.ndarray  # (N, 2) counter-clockwise
    color_rgb: tuple[int, int, int]
    height: float = 0.0


@dataclass(frozen=True)
class LaneLine:
    """A painted line on the road."""

    polyline_xy: np.ndarray  # (N, 2)
    color_rgb: tuple[int, int, int]
    width: float  # metres
    dashed: bool


@dataclass(frozen=True)
class Prop:
    """Static roadside context."""

    kind: str  # "building", "tree", "pole"
    center_xy: tuple[float, float]
    size_lwh: tuple[float, float, float]
    yaw: float
    color_rgb: tuple[int, int, int]


@dataclass(frozen=True)
class Layout:
    """The static world of one scene."""

    ground: tuple[GroundPolygon, ...]
    lane_lines: tuple[LaneLine, ...]
    props: tuple[Prop, ...]
    # Lane centre lines the ego and agents drive along: name -> (N, 2) polyline.
    lanes: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class WorldState:
    """Everything the sensors see at one instant."""

    layout: Layout
    agents: tuple[AgentState, ...]
    T_global_from_ego: np.ndarray  # (4, 4)
    timestamp: int  # microseconds
    time_of_day: float = 0.5  # 0 = dusk-ish light, 1 = bright noon; tints sky and shading

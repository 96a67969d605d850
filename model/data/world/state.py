"""The generated world at one instant: what the renderer, the LIDAR caster, the dataset writer and the
closed-loop simulator exchange. Everything here is in the *global* frame (x east, y north, z up).
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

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


T = TypeVar("T")


class PerLayout(Generic[T]):
    """``build(layout)`` cached per Layout object: a scene's frames share one Layout, and a Layout (it holds
    arrays) cannot key a dict by value. Keyed by identity with a weak reference, so an entry goes once its
    Layout is collected; one lock, so a value is built once even when several threads ask at once."""

    def __init__(self, build: Callable[[Layout], T]) -> None:
        self._build = build
        self._entries: dict[int, tuple[weakref.ref, T]] = {}
        self._lock = threading.Lock()

    def __call__(self, layout: Layout) -> T:
        with self._lock:
            entry = self._entries.get(id(layout))
            if entry is not None and entry[0]() is layout:
                return entry[1]
            for key in [k for k, (ref, _) in self._entries.items() if ref() is None]:
                del self._entries[key]
            value = self._build(layout)
            self._entries[id(layout)] = (weakref.ref(layout), value)
            return value


@dataclass(frozen=True)
class WorldState:
    """Everything the sensors see at one instant."""

    layout: Layout
    agents: tuple[AgentState, ...]
    T_global_from_ego: np.ndarray  # (4, 4)
    timestamp: int  # microseconds
    time_of_day: float = 0.5  # 0 = dusk-ish light, 1 = bright noon; tints sky and shading

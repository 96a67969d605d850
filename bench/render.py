"""Time the demo world's renderer on one core; prints JSON.

    .venv/bin/python bench/render.py [--frames 12] [--repeats 3] [--mosaic /tmp/render_mosaic.png]

A hand-built street (four-lane road, sidewalks, a zebra crossing, buildings, trees, poles) with one agent
of each of the ten detection classes around the ego. Each frame moves the ego 0.5 m forward and renders
all six cameras; figures are images per second at 800x450 and 1600x900 (cameras only), LIDAR sweeps
per second (32 x 1084 rays) and instance-id passes per second (six cameras at 0.25 x 800x450), each
per wall-clock second and per CPU second of this process (the one-core figure on a busy machine),
medians over ``--repeats`` passes over the frames.
``--mosaic`` also writes the six 800x450 images of the first frame as a 2x3 mosaic (front row:
FRONT_LEFT, FRONT, FRONT_RIGHT; back row: BACK_LEFT, BACK, BACK_RIGHT).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the dataset writer will use

import argparse
import functools
import json
import math
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from model.data.geometry import make_transform, rot_z
from model.data.rig import LIDAR_MOUNT_EGO, make_rig
from model.data.world.render import cast_lidar, render_cameras, render_instance_ids
from model.data.world.state import AgentSpec, AgentState, GroundPolygon, LaneLine, Layout, Prop, WorldState

MOSAIC_ORDER = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def street_layout() -> Layout:
    """A straight four-lane road along global x with sidewalks, a crossing and roadside props."""
    x0, x1 = -160.0, 260.0
    ground = (
        GroundPolygon("grass", _rect(x0, x1, -80.0, 80.0), (84, 120, 58)),
        GroundPolygon("road", _rect(x0, x1, -7.0, 7.0), (72, 72, 76)),
        GroundPolygon("sidewalk", _rect(x0, x1, 7.0, 10.5), (165, 160, 152), height=0.15),
        GroundPolygon("sidewalk", _rect(x0, x1, -10.5, -7.0), (165, 160, 152), height=0.15),
        GroundPolygon("crosswalk", _rect(27.0, 31.0, -6.8, 6.8), (232, 232, 228)),
    )
    xs = np.linspace(x0, x1, 43)
    line = lambda y: np.stack([xs, np.full_like(xs, y)], axis=1)
    white, yellow = (232, 232, 232), (226, 184, 48)
    lane_lines = (
        LaneLine(line(-6.8), white, 0.15, dashed=False),
        LaneLine(line(6.8), white, 0.15, dashed=False),
        LaneLine(line(-3.5), white, 0.15, dashed=True),
        LaneLine(line(3.5), white, 0.15, dashed=True),
        LaneLine(line(-0.12), yellow, 0.12, dashed=False),
        LaneLine(line(0.12), yellow, 0.12, dashed=False),
    )
    props = []
    rng = np.random.default_rng(7)
    walls = ((200, 190, 170), (170, 120, 100), (150, 160, 170), (215, 205, 180), (120, 110, 105))
    for side in (1, -1):
        x = x0
        while x < x1:
            length = float(rng.uniform(14, 26))
            props.append(
                Prop(
                    "building",
                    (x + length / 2, side * float(rng.uniform(19, 24))),
                    (length - 2.0, float(rng.uniform(10, 14)), float(rng.uniform(9, 26))),
                    0.0,
                    walls[int(rng.integers(len(walls)))],
                )
            )
            x += length
        for x in np.arange(x0 + 5, x1, 13.0):
            g = int(rng.integers(95, 140))
            props.append(
                Prop(
                    "tree",
                    (float(x), side * 12.5),
                    (3.6, 3.6, float(rng.uniform(5.5, 8.0))),
                    0.0,
                    (40, g, 45),
                )
            )
        for x in np.arange(x0 + 11, x1, 32.0):
            props.append(
                Prop("pole", (float(x), side * 7.7), (1.2, 0.3, 7.5), math.pi / 2 * side, (110, 112, 118))
            )
    return Layout(ground=ground, lane_lines=lane_lines, props=tuple(props))


# token, category, size (l, w, h), colour, (x, y), yaw, speed, has_rider
_STREET_AGENTS = (
    ("car", "vehicle.car", (4.6, 1.9, 1.6), (200, 30, 35), (14.0, -1.75), 0.0, 8.0, False),
    ("car2", "vehicle.car", (4.4, 1.85, 1.55), (225, 225, 228), (4.5, 5.25), math.pi, 7.0, False),
    ("truck", "vehicle.truck", (7.5, 2.5, 3.2), (40, 80, 160), (32.0, 5.25), math.pi, 6.0, False),
    ("bus", "vehicle.bus.rigid", (11.5, 2.9, 3.4), (235, 190, 40), (50.0, 1.75), math.pi, 5.0, False),
    ("trailer", "vehicle.trailer", (11.0, 2.8, 3.8), (210, 210, 215), (-20.0, 5.25), math.pi, 0.0, False),
    ("excavator", "vehicle.construction", (6.5, 2.8, 3.2), (240, 170, 20), (26.0, -5.0), 0.4, 0.0, False),
    ("adult", "human.pedestrian.adult", (0.7, 0.65, 1.75), (30, 90, 170), (5.0, -9.0), -1.6, 1.2, False),
    ("child", "human.pedestrian.child", (0.5, 0.45, 1.2), (220, 60, 90), (5.7, -9.6), -1.6, 1.0, False),
    ("walker", "human.pedestrian.adult", (0.7, 0.65, 1.8), (240, 240, 240), (27.5, 2.0), 1.57, 1.3, False),
    ("stroller", "human.pedestrian.adult", (0.7, 0.65, 1.7), (120, 50, 40), (-4.0, 9.0), 0.0, 1.1, False),
    ("moto", "vehicle.motorcycle", (2.1, 0.8, 1.55), (20, 20, 25), (-11.0, -1.75), 0.0, 7.0, True),
    ("bike", "vehicle.bicycle", (1.7, 0.6, 1.75), (30, 150, 80), (9.0, -5.3), 0.05, 4.0, True),
    ("parked_bike", "vehicle.bicycle", (1.7, 0.6, 1.05), (200, 40, 40), (-5.0, -8.6), 0.0, 0.0, False),
    ("cone0", "movable_object.trafficcone", (0.4, 0.4, 0.75), (250, 110, 20), (16.0, -5.3), 0.0, 0.0, False),
    ("cone1", "movable_object.trafficcone", (0.4, 0.4, 0.75), (250, 110, 20), (18.0, -5.3), 0.0, 0.0, False),
    ("cone2", "movable_object.trafficcone", (0.4, 0.4, 0.75), (250, 110, 20), (20.0, -5.3), 0.0, 0.0, False),
    ("barrier", "movable_object.barrier", (2.4, 0.6, 1.0), (205, 200, 190), (-9.0, -5.4), 0.0, 0.0, False),
)


def make_agent(token, category, size, color, xy, yaw, speed=0.0, rider=False) -> AgentState:
    """An agent standing on the ground at ``xy`` (global), heading ``yaw``, moving at ``speed``."""
    spec = AgentSpec(token, category, size, color, token, has_rider=rider)
    center = np.array([xy[0], xy[1], size[2] / 2])
    velocity = speed * np.array([math.cos(yaw), math.sin(yaw)])
    return AgentState(spec, center, yaw, velocity, "")


def street_agents() -> tuple[AgentState, ...]:
    """Agents of all ten detection classes (pedestrians: adults and a child) around the ego."""
    return tuple(make_agent(*row) for row in _STREET_AGENTS)


def street_state(ego_x: float = 0.0, time_of_day: float = 0.8, layout: Layout | None = None) -> WorldState:
    T = make_transform(rot_z(0.0), (ego_x, -1.75, 0.0))
    return WorldState(layout or street_layout(), street_agents(), T, timestamp=int(ego_x * 1e6))


def mosaic(images: dict[str, np.ndarray]) -> np.ndarray:
    rows = [np.concatenate([images[name] for name in row], axis=1) for row in MOSAIC_ORDER]
    return np.concatenate(rows, axis=0)


def _rates(fn, inputs: list, items_per_call: int = 1) -> tuple[float, float]:
    """Call ``fn`` on each input -> (items per wall-clock second, items per CPU second of this process);
    the second is the one-core figure on a machine shared with other work."""
    wall, cpu = time.perf_counter(), time.process_time()
    for x in inputs:
        fn(x)
    count = len(inputs) * items_per_call
    return count / (time.perf_counter() - wall), count / (time.process_time() - cpu)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=3, help="timed passes over the frames")
    parser.add_argument("--mosaic", type=Path, default=None)
    parser.add_argument("--json-out", type=Path, help="also write the JSON object to this file")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    layout = street_layout()
    states = [street_state(0.5 * k, layout=layout) for k in range(args.frames)]
    T_ego_from_lidar = make_transform(rot_z(-math.pi / 2), LIDAR_MOUNT_EGO)
    rates: dict[str, list[float]] = {}
    for label, scale, frames in (
        ("800x450", 0.5, states),
        ("1600x900", 1.0, states[: max(1, args.frames // 3)]),
    ):
        rig = make_rig(scale)
        images = render_cameras(frames[0], rig)  # warms the mesh and ground-map caches, as a writer would
        if label == "800x450" and args.mosaic is not None:
            cv2.imwrite(str(args.mosaic), cv2.cvtColor(mosaic(images), cv2.COLOR_RGB2BGR))
        for _ in range(args.repeats):
            wall, cpu = _rates(functools.partial(render_cameras, rig=rig), frames, len(rig))
            rates.setdefault(f"images_per_s_{label}", []).append(wall)
            rates.setdefault(f"images_per_cpu_s_{label}", []).append(cpu)
    cast_lidar(states[0], T_ego_from_lidar)
    id_rig = make_rig(0.5)
    for _ in range(args.repeats):
        wall, cpu = _rates(functools.partial(cast_lidar, T_ego_from_lidar=T_ego_from_lidar), states)
        rates.setdefault("lidar_sweeps_per_s", []).append(wall)
        rates.setdefault("lidar_sweeps_per_cpu_s", []).append(cpu)
        wall, cpu = _rates(functools.partial(render_instance_ids, rig=id_rig), states)
        rates.setdefault("id_passes_per_s", []).append(wall)
        rates.setdefault("id_passes_per_cpu_s", []).append(cpu)
    result: dict[str, float | int] = {"frames": args.frames, "repeats": args.repeats}
    result |= {key: round(statistics.median(values), 2) for key, values in rates.items()}
    result["lidar_points_per_sweep"] = len(cast_lidar(states[0], T_ego_from_lidar).points_lidar)
    print(json.dumps(result))
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(result))


if __name__ == "__main__":
    main()

"""The open-loop plan check, the closed-loop contact check, the generated planning answers and the
world generator test collisions with one ego footprint and one overlap function
(``model.data.geometry``), so a plan and a drive that put the ego in the same place agree."""

from __future__ import annotations

import math

import numpy as np

from model.data import geometry
from model.data.world import agents, layout, questions
from model.data.world.state import AgentSpec, AgentState
from model.drive import closed_loop, planning
from model.drive.closed_loop import EgoState, ego_touches
from model.drive.planning import OrientedBoxes, plan_collisions


def test_every_collision_check_uses_the_one_footprint_and_overlap_test():
    for module in (planning, closed_loop, questions, agents, layout):
        assert module.rectangles_overlap is geometry.rectangles_overlap, module.__name__
    for module in (planning, questions, agents):
        assert module.ego_footprints is geometry.ego_footprints, module.__name__
    assert closed_loop.footprints is geometry.footprints
    assert closed_loop.EGO_CENTER_X is geometry.EGO_CENTER_X
    assert closed_loop.EGO_SIZE_LWH is geometry.EGO_SIZE_LWH


def test_open_and_closed_loop_agree_on_random_boxes():
    """The ego's rear axle at one waypoint, heading along the step to it: the open-loop check of that
    plan and the closed-loop check of an ego standing there give the same verdict for every box."""
    rng = np.random.default_rng(5)
    verdicts = []
    for _ in range(400):
        waypoint = rng.uniform(-8.0, 8.0, 2)
        if np.hypot(*waypoint) < 1.0:  # a shorter step keeps the previous heading (standing still)
            continue
        heading = math.atan2(waypoint[1], waypoint[0])
        center = waypoint + rng.uniform(-4.0, 4.0, 2)
        yaw, length, width = rng.uniform(-math.pi, math.pi), rng.uniform(0.5, 5.0), rng.uniform(0.5, 2.5)
        box = OrientedBoxes(center[None], np.array([yaw]), np.array([[length, width]]))
        spec = AgentSpec("t", "vehicle.car", (length, width, 1.5), (0, 0, 0), "car")
        agent = AgentState(spec, np.array([center[0], center[1], 0.75]), yaw, np.zeros(2), "vehicle.stopped")
        open_loop = bool(plan_collisions(waypoint[None], [box])[0])
        assert open_loop == ego_touches(EgoState(waypoint, heading, 0.0), agent), (waypoint, center, yaw)
        verdicts.append(open_loop)
    assert 0.1 < np.mean(verdicts) < 0.9  # hits and misses both tested

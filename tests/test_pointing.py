"""The pointing game and the map statistics on hand-made maps: a map on the object hits, a position
prior does not, chance is the share of the sector near the object, opposite maps of a prior correlate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.data.geometry import BevGrid
from model.eval.pointing import (
    MappedQuestion,
    PointingScores,
    best_method,
    map_correlation,
    pointing_hit,
    pointing_scores,
    random_hit_rate,
    sector_mass_ratio,
)
from model.lm.attribution import MapMethod

GRID = BevGrid(rows=10, cols=10)  # 10.24 m cells over ±51.2 m


def cell_of(x: float, y: float) -> tuple[int, int]:
    row, col = GRID.ego_to_cell(x, y)  # fractional, integers at cell centres
    return int(math.floor(float(row) + 0.5)), int(math.floor(float(col) + 0.5))


def peaked(x: float, y: float) -> np.ndarray:
    heat = np.full((10, 10), 0.01)
    heat[cell_of(x, y)] = 1.0
    return heat


FRONT = GRID.cell_centers_ego()[..., 0] > np.abs(GRID.cell_centers_ego()[..., 1])  # a front wedge


CAR_XY = (26.6, 6.1)  # 1.4 m from the centre of its 10.24 m cell (25.6, 5.12)


def test_a_map_on_the_object_hits_and_a_prior_misses():
    car = np.array([CAR_XY])
    assert pointing_hit(peaked(*CAR_XY), GRID, car, 4.0)
    # On 10 m cells even the right cell misses an object 5 m from its centre: the grid's limit.
    assert not pointing_hit(peaked(30.0, 3.0), GRID, np.array([[30.0, 3.0]]), 4.0)
    prior = np.zeros((10, 10))
    prior[0, 0] = 1.0  # the first token in raster order: the far front-left corner
    assert not pointing_hit(prior, GRID, car, 4.0)
    with pytest.raises(ValueError, match="target"):
        pointing_hit(prior, GRID, np.zeros((0, 2)), 4.0)


def test_chance_is_the_share_of_the_sector_near_a_target():
    car = np.array(GRID.cell_centers_ego()[2, 5])[None]  # exactly on a cell centre in front
    rate = random_hit_rate(FRONT, GRID, car, 4.0)
    assert rate == pytest.approx(1 / FRONT.sum())  # only that cell's centre is within 4 m
    assert random_hit_rate(FRONT, GRID, car, 100.0) == 1.0


def test_sector_mass_ratio_and_opposite_correlation():
    uniform = np.ones((10, 10))
    assert sector_mass_ratio(uniform, FRONT) == pytest.approx(1.0)  # no preference
    in_front = FRONT.astype(float)
    assert sector_mass_ratio(in_front, FRONT) == pytest.approx(1 / FRONT.mean())
    assert math.isnan(sector_mass_ratio(np.zeros((10, 10)), FRONT))
    assert map_correlation(in_front, in_front) == pytest.approx(1.0)
    assert map_correlation(in_front, in_front[::-1]) < 0.5
    assert math.isnan(map_correlation(uniform, in_front))


def test_scores_pair_opposite_views_once_and_count_yes_questions_only():
    car = np.array([CAR_XY])
    prior = np.zeros((10, 10))
    prior[0, 0] = 1.0
    prior[0, 1] = 0.5
    questions = [
        MappedQuestion("f1", "car", "front", True, peaked(*CAR_XY), FRONT, car),
        MappedQuestion("f1", "car", "back", False, prior, FRONT[::-1], np.zeros((0, 2))),
        MappedQuestion("f2", "car", "front", True, prior, FRONT, car),
        MappedQuestion("f2", "car", "back", False, prior, FRONT[::-1], np.zeros((0, 2))),
    ]
    scores = pointing_scores(questions, GRID)
    assert scores.hits == (True, False) and scores.hit_units == ("f1", "f2")
    assert scores.hit_rate == 0.5 and 0 < scores.random_rate < 0.1
    assert len(scores.opposite_correlations) == 2  # one front/back pair per frame
    assert scores.opposite_correlations[1] == pytest.approx(1.0)  # the prior is the same map both ways
    assert len(scores.mass_ratios) == 4


def _rates(hits: int, chance: float, n: int = 10) -> PointingScores:
    return PointingScores(
        hits=tuple(i < hits for i in range(n)),
        random_hits=(chance,) * n,
        hit_units=tuple(f"frame-{i}" for i in range(n)),
        mass_ratios=(),
        opposite_correlations=(),
        tolerance_m=4.0,
    )


def test_the_default_method_must_point_better_than_a_random_cell():
    below = {
        MapMethod.MEAN: _rates(0, 0.2),
        MapMethod.TAM: _rates(1, 0.2),
        MapMethod.ROLLOUT: _rates(2, 0.25),
    }
    # TAM and rollout beat mean attention but not chance: no evidence for either, so mean attention.
    assert best_method({"distilled": below}) is MapMethod.MEAN
    above = {**below, MapMethod.RELEVANCY: _rates(5, 0.2), MapMethod.TAM: _rates(7, 0.2)}
    assert best_method({"distilled": above, "baseline": below}) is MapMethod.TAM  # the judge decides
    assert best_method({"baseline": above}) is MapMethod.TAM  # no judge: the first model scored
    tie = {MapMethod.ROLLOUT: _rates(5, 0.2), MapMethod.RELEVANCY: _rates(5, 0.2)}
    assert best_method({"distilled": tie}) is min(tie, key=list(MapMethod).index)
    assert best_method({}) is MapMethod.MEAN

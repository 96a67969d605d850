"""Where an answer looked, scored: the pointing game and the statistics that tell a question-specific
map from a position prior.

For an existence question ("Are there cars to the front left of the ego car?") each of the four maps
(``attribution.MapMethod``) of the model's answer is scored, carried back from the LLM's token grid to
the BEV grid (``TokenDownsampler.carry_back``), against the annotations the question's truth is
computed from (``model.data.existence_query.matching_objects``: its class, status and view sector).
The method that points best, if better than a random cell of the asked sector, is the default
(:func:`best_method`).

- **Pointing game** (Zhang et al., "Top-down Neural Attention by Excitation Backprop"; TorchRay's
  ``pointing_game`` is the reference): on the questions whose true answer is Yes, a hit is when the
  centre of the map's most-attended cell lies within ``POINTING_TOLERANCE_M`` of a matching object's
  centre, in BEV metres. The chance level is a uniform-random cell of the asked sector: its hit
  probability is the share of the sector's cells within the tolerance of a matching object.
- **Sector mass ratio**: the map's share of mass inside the asked sector over that sector's share of
  the cells (1 = no preference; a map that looks where it is asked scores well above 1).
- **Opposite sectors**: on one key frame, the maps of the same class asked about opposite sectors
  (front/back, front left/back right, front right/back left); a map that follows the question
  correlates little with its opposite, a position prior correlates near 1.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from model.data.geometry import BevGrid
from model.lm.attribution import MapMethod

POINTING_TOLERANCE_M = 4.0
OPPOSITE_VIEW = {
    "front": "back",
    "back": "front",
    "front left": "back right",
    "back right": "front left",
    "front right": "back left",
    "back left": "front right",
}


def pointing_hit(heat: np.ndarray, grid: BevGrid, targets_xy: np.ndarray, tolerance_m: float) -> bool:
    """Whether ``heat`` (rows, cols)'s most-attended cell centre lies within ``tolerance_m`` of one of
    ``targets_xy`` (M, 2) ego metres. Ties go to the first cell in raster order, as argmax does."""
    if len(targets_xy) == 0:
        raise ValueError("the pointing game needs at least one target object")
    row, col = np.unravel_index(int(np.argmax(heat)), heat.shape)
    peak = grid.cell_centers_ego()[row, col]  # (2,)
    return bool(np.min(np.linalg.norm(np.asarray(targets_xy) - peak, axis=1)) <= tolerance_m)


def random_hit_rate(sector: np.ndarray, grid: BevGrid, targets_xy: np.ndarray, tolerance_m: float) -> float:
    """The hit probability of a uniform-random cell of ``sector`` (rows, cols) bool."""
    centres = grid.cell_centers_ego()[sector]  # (S, 2)
    if len(centres) == 0:
        return math.nan
    d = np.linalg.norm(centres[:, None, :] - np.asarray(targets_xy)[None], axis=2)  # (S, M)
    return float((d.min(axis=1) <= tolerance_m).mean())


def sector_mass_ratio(heat: np.ndarray, sector: np.ndarray) -> float:
    """Share of the map's mass in ``sector`` over the sector's share of the cells (NaN for an empty map)."""
    total = float(heat.sum())
    if total <= 0 or not sector.any():
        return math.nan
    return (float(heat[sector].sum()) / total) / float(sector.mean())


def map_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of two maps' cells (NaN when one is constant)."""
    x, y = a.ravel().astype(np.float64), b.ravel().astype(np.float64)
    if x.std() == 0 or y.std() == 0:
        return math.nan
    return float(np.corrcoef(x, y)[0, 1])


@dataclass(frozen=True)
class MappedQuestion:
    """One existence question with what the pointing statistics need."""

    sample_token: str
    cls: str
    view: str
    answer: bool  # the ground truth
    heat: np.ndarray  # (rows, cols) the default map of the model's answer
    sector: np.ndarray  # (rows, cols) bool: the cells of the asked view
    targets_xy: np.ndarray  # (M, 2) matching objects' centres (empty when the answer is No)


@dataclass(frozen=True)
class PointingScores:
    hits: tuple[bool, ...]  # per Yes question with targets
    random_hits: tuple[float, ...]  # chance of each of those
    hit_units: tuple[str, ...]  # their key frames (the bootstrap's units)
    mass_ratios: tuple[float, ...]  # per question
    opposite_correlations: tuple[float, ...]  # per (frame, class, opposite pair)
    tolerance_m: float

    @property
    def hit_rate(self) -> float:
        return float(np.mean(self.hits)) if self.hits else math.nan

    @property
    def random_rate(self) -> float:
        return float(np.mean(self.random_hits)) if self.random_hits else math.nan

    @property
    def median_mass_ratio(self) -> float:
        finite = [r for r in self.mass_ratios if math.isfinite(r)]
        return float(np.median(finite)) if finite else math.nan

    @property
    def median_opposite_correlation(self) -> float:
        finite = [r for r in self.opposite_correlations if math.isfinite(r)]
        return float(np.median(finite)) if finite else math.nan


def pointing_scores(
    questions: Sequence[MappedQuestion], grid: BevGrid, tolerance_m: float = POINTING_TOLERANCE_M
) -> PointingScores:
    hits, chance, units = [], [], []
    for q in questions:
        if q.answer and len(q.targets_xy):
            hits.append(pointing_hit(q.heat, grid, q.targets_xy, tolerance_m))
            chance.append(random_hit_rate(q.sector, grid, q.targets_xy, tolerance_m))
            units.append(q.sample_token)
    by_key = {(q.sample_token, q.cls, q.view): q for q in questions}
    correlations = []
    for (token, cls, view), q in by_key.items():
        other = by_key.get((token, cls, OPPOSITE_VIEW[view]))
        if other is not None and view < OPPOSITE_VIEW[view]:  # each pair once
            correlations.append(map_correlation(q.heat, other.heat))
    return PointingScores(
        hits=tuple(hits),
        random_hits=tuple(chance),
        hit_units=tuple(units),
        mass_ratios=tuple(sector_mass_ratio(q.heat, q.sector) for q in questions),
        opposite_correlations=tuple(correlations),
        tolerance_m=tolerance_m,
    )


def best_method(scores: dict[str, dict[MapMethod, PointingScores]], judge: str = "distilled") -> MapMethod:
    """The map method with the highest pointing hit rate for ``judge`` (else the first model scored)
    among those whose rate is above a random cell of the asked sector; mean attention when none is.

    A method that points no better than chance is no evidence for itself, and mean attention comes
    with the answer at no extra cost. Ties keep ``MapMethod``'s order."""
    by_method = scores.get(judge) or next(iter(scores.values()), {})
    rated = [(m, by_method[m]) for m in MapMethod if m in by_method]
    above = [(m, s.hit_rate) for m, s in rated if math.isfinite(s.hit_rate) and s.hit_rate > s.random_rate]
    if not above:
        return MapMethod.MEAN
    return max(above, key=lambda mr: mr[1])[0]  # max keeps the first of equal rates

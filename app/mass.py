"""Where it looked, in words: each ground-truth object's share of a BEV map's mass.

A cell belongs to a box when the cell's centre lies inside the box's footprint (its length x width
rectangle on the ground, ego frame). A box smaller than a cell still gets the cell that holds its
centre, so a pedestrian or a cone is never left with no cells at all. Where footprints overlap, a cell
goes to the box whose centre is nearest, so every cell has at most one owner and the shares plus "no
object" sum to 1.

Signed maps: only positive values count as mass; negative and non-finite cells count as zero. A
relevancy or attribution map says what the answer drew on where it is positive; a negative cell
argued against the answer, which is not "looking at" it. (The maps' BEV share, ``_bev_maps`` in
``model.lm.attribution``, clamps at zero for the same reason.) A map with no positive cell has no
mass to share out: :func:`mass_shares` returns None.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from app.chat import escape_markdown
from model.data.geometry import BevGrid, ViewSectors
from model.data.sample import Box3D

TOP_OBJECTS = 5  # the panel names this many objects, then "no object"


@dataclass(frozen=True)
class BoxShare:
    box: Box3D
    share: float  # of the map's positive mass, in [0, 1]


@dataclass(frozen=True)
class MassShares:
    boxes: tuple[BoxShare, ...]  # every given box, largest share first
    no_object: float  # the mass on cells of no box; with ``boxes`` it sums to 1


def box_cells(grid: BevGrid, boxes: Sequence[Box3D]) -> np.ndarray:
    """(rows, cols) int: the index in ``boxes`` of each cell's owner, -1 for cells of no box."""
    if not boxes:
        return np.full((grid.rows, grid.cols), -1)
    centers = grid.cell_centers_ego()  # (rows, cols, 2)
    # Distance from each cell centre to each box centre where the box covers the cell, else inf.
    distance = np.full((len(boxes), grid.rows, grid.cols), np.inf)
    for i, box in enumerate(boxes):
        center = np.asarray(box.center_ego[:2], dtype=np.float64)
        offset = centers - center
        c, s = np.cos(box.yaw_ego), np.sin(box.yaw_ego)
        along = offset[..., 0] * c + offset[..., 1] * s
        across = -offset[..., 0] * s + offset[..., 1] * c
        length, width = float(box.size_lwh[0]), float(box.size_lwh[1])
        inside = (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)
        row, col = grid.ego_to_index(center[0], center[1])
        if 0 <= row < grid.rows and 0 <= col < grid.cols:
            inside[row, col] = True  # the centre cell, for boxes that cover no cell centre
        distance[i][inside] = np.hypot(offset[..., 0], offset[..., 1])[inside]
    owner = np.argmin(distance, axis=0)
    return np.where(np.isfinite(distance.min(axis=0)), owner, -1)


def mass_shares(bev_map: np.ndarray, grid: BevGrid, boxes: Sequence[Box3D]) -> MassShares | None:
    """Each box's share of ``bev_map``'s positive mass (``bev_map`` is (rows, cols) on ``grid``), largest
    first, and the share on no box. None when the map has no positive cell (see the module docstring)."""
    bev_map = np.asarray(bev_map, dtype=np.float64)
    if bev_map.shape != (grid.rows, grid.cols):
        raise ValueError(f"a {grid.rows}x{grid.cols} grid needs a map of that shape, got {bev_map.shape}")
    mass = np.where(np.isfinite(bev_map) & (bev_map > 0), bev_map, 0.0)
    total = float(mass.sum())
    if total <= 0:
        return None
    owner = box_cells(grid, boxes)
    shares = [BoxShare(box, float(mass[owner == i].sum()) / total) for i, box in enumerate(boxes)]
    shares.sort(key=lambda s: -s.share)
    return MassShares(tuple(shares), float(mass[owner < 0].sum()) / total)


def object_name(box: Box3D, sectors: ViewSectors) -> str:
    """'car 12 m front left': class (the nuScenes category's last part outside the detection classes),
    distance from the ego and the view sector of its centre."""
    cls = box.detection_class or box.category.rsplit(".", 1)[-1]
    view = sectors.view_of_point(float(box.center_ego[0]), float(box.center_ego[1]))
    return f"{cls.replace('_', ' ')} {box.distance:.0f} m {view}"


def mass_markdown(shares: MassShares | None, sectors: ViewSectors, top: int = TOP_OBJECTS) -> str:
    """'car 12 m front left: 31 % · truck 25 m back: 9 % · no object: 48 %': the ``top`` objects with
    any mass, largest first, then the mass on no object."""
    if shares is None:
        return "no positive mass on the map"
    named = [
        f"{escape_markdown(object_name(s.box, sectors))}: {_percent(s.share)}"
        for s in shares.boxes[:top]
        if s.share > 0
    ]
    return " · ".join([*named, f"no object: {_percent(shares.no_object)}"])


def _percent(share: float) -> str:
    # A box with a sliver of the mass should not read as "0 %", which looks like none.
    return "<1 %" if 0 < share < 0.005 else f"{100 * share:.0f} %"

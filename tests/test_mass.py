"""Each object's share of a BEV map's mass (app.mass): the map panel's "where it looked, in words"."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_panels import backend, hold_heatmaps, ui, wait_for  # noqa: F401  (backend, ui: the panel fixtures)

from app.mass import box_cells, mass_markdown, mass_shares, object_name
from app.panels import CAPTION_PX, STALE_FAILED, stale_caption, stale_card
from app.session import SessionError
from model.data.geometry import BevGrid, ViewSectors
from model.data.sample import Box3D

GRID = BevGrid(rows=20, cols=20, x_range=(-20.0, 20.0), y_range=(-20.0, 20.0))  # 2 m cells
# nuScenes-like headings: front / back own 70° / 110°, the side cameras the rest.
SECTORS = ViewSectors(
    {
        "CAM_FRONT": 0.0,
        "CAM_FRONT_LEFT": math.radians(55),
        "CAM_FRONT_RIGHT": math.radians(-55),
        "CAM_BACK": math.pi,
        "CAM_BACK_LEFT": math.radians(110),
        "CAM_BACK_RIGHT": math.radians(-110),
    },
    half_fov_front=math.radians(35),
    half_fov_back=math.radians(55),
)


def make_box(
    token: str,
    x: float,
    y: float,
    length: float = 4.0,
    width: float = 2.0,
    yaw: float = 0.0,
    category: str = "vehicle.car",
) -> Box3D:
    return Box3D(
        token=token,
        center_ego=np.array([x, y, 0.8]),
        size_lwh=np.array([length, width, 1.6]),
        yaw_ego=yaw,
        category=category,
        attributes=(),
        velocity_ego=np.array([0.0, 0.0]),
        instance_token=f"inst-{token}",
    )


def cells_of(grid: BevGrid, box: Box3D) -> np.ndarray:
    return box_cells(grid, [box]) == 0


def test_shares_and_no_object_sum_to_one_and_are_sorted_descending():
    rng = np.random.default_rng(0)
    bev = rng.random((GRID.rows, GRID.cols))
    boxes = [make_box("a", 10, 5), make_box("b", -8, -6, 8, 3), make_box("c", 3, -12, yaw=0.7)]
    shares = mass_shares(bev, GRID, boxes)
    assert shares is not None
    total = sum(s.share for s in shares.boxes) + shares.no_object
    assert total == pytest.approx(1.0)
    values = [s.share for s in shares.boxes]
    assert values == sorted(values, reverse=True) and len(values) == 3
    assert shares.boxes[0].box.token == "b"  # the largest footprint on a uniform-ish map


def test_a_map_on_one_box_gives_it_all_the_mass():
    target, other = make_box("target", 10, 6), make_box("other", -10, -6)
    bev = np.where(cells_of(GRID, target), 1.0, 0.0)
    shares = mass_shares(bev, GRID, [other, target])
    assert shares is not None
    assert shares.boxes[0].box.token == "target" and shares.boxes[0].share == pytest.approx(1.0)
    assert shares.boxes[1].share == 0.0 and shares.no_object == pytest.approx(0.0)


def test_a_box_smaller_than_a_cell_gets_the_cell_holding_its_centre():
    # A cone off the cell centres: its footprint contains none of them.
    cone = make_box("cone", 5.3, -3.3, 0.4, 0.4, category="movable_object.trafficcone")
    row, col = GRID.ego_to_index(5.3, -3.3)
    cells = cells_of(GRID, cone)
    assert cells.sum() == 1 and cells[row, col]
    bev = np.zeros((GRID.rows, GRID.cols))
    bev[row, col] = 2.0
    bev[0, 0] = 2.0
    shares = mass_shares(bev, GRID, [cone])
    assert shares is not None and shares.boxes[0].share == pytest.approx(0.5)
    assert shares.no_object == pytest.approx(0.5)


def test_overlapping_footprints_share_no_cell():
    a, b = make_box("a", 0, 5, 10, 4), make_box("b", 4, 5, 10, 4)
    owner = box_cells(GRID, [a, b])
    covered = cells_of(GRID, a) | cells_of(GRID, b)
    assert np.array_equal(owner >= 0, covered)
    shares = mass_shares(np.ones((GRID.rows, GRID.cols)), GRID, [a, b])
    assert shares is not None
    assert sum(s.share for s in shares.boxes) + shares.no_object == pytest.approx(1.0)


def test_negative_cells_count_as_no_mass():
    box = make_box("a", 10, 6)
    inside = cells_of(GRID, box)
    bev = np.where(inside, 1.0, -5.0)  # strongly negative everywhere else
    bev[0, 0] = np.nan
    shares = mass_shares(bev, GRID, [box])
    assert shares is not None and shares.boxes[0].share == pytest.approx(1.0)
    assert mass_shares(-np.ones((GRID.rows, GRID.cols)), GRID, [box]) is None
    assert mass_markdown(None, SECTORS) == "no positive mass on the map"


def test_no_boxes_puts_everything_on_no_object():
    shares = mass_shares(np.ones((GRID.rows, GRID.cols)), GRID, [])
    assert shares is not None and shares.boxes == () and shares.no_object == pytest.approx(1.0)


def test_a_map_of_another_shape_is_refused():
    with pytest.raises(ValueError, match="20x20"):
        mass_shares(np.ones((10, 10)), GRID, [])


def test_names_and_the_markdown_list():
    car = make_box("car", 8.5, 8.5)  # 12 m, 45° left
    truck = make_box("truck", -17, 0, 8, 3, category="vehicle.truck")
    cone = make_box("cone", -5, -15, 0.4, 0.4, category="movable_object.trafficcone")
    assert object_name(car, SECTORS) == "car 12 m front left"
    assert object_name(truck, SECTORS) == "truck 17 m back"
    assert object_name(cone, SECTORS) == "traffic cone 16 m back right"
    bev = np.zeros((GRID.rows, GRID.cols))
    bev[cells_of(GRID, car)] = 3.0 / cells_of(GRID, car).sum()
    bev[cells_of(GRID, truck)] = 1.0 / cells_of(GRID, truck).sum()
    bev[0, 10] = 6.0
    text = mass_markdown(mass_shares(bev, GRID, [truck, cone, car]), SECTORS)
    # The cone has no mass and is left out.
    assert text == "car 12 m front left: 30 % · truck 17 m back: 10 % · no object: 60 %"


def test_the_list_stops_after_the_top_objects():
    boxes = [make_box(str(i), -18 + 6 * i, 0) for i in range(7)]
    text = mass_markdown(mass_shares(np.ones((GRID.rows, GRID.cols)), GRID, boxes), SECTORS, top=5)
    parts = text.split(" · ")
    assert len(parts) == 6 and parts[-1].startswith("no object: ")


# -- the map panel ----------------------------------------------------------------------------


def test_the_map_panel_lists_objects_and_marks_a_recomputing_map_stale(ui, monkeypatch):  # noqa: F811
    ui.drivelm_dropdown.value = ui.drivelm_dropdown.options[1]
    ui.ask_button.value = True
    wait_for(lambda: ui.map_objects.visible and "computing" not in ui.faithfulness.content)
    text = ui.map_objects.content
    assert text.startswith("**distilled** on objects: ") and "no object: " in text
    fresh = ui.map_image.image.copy()

    # Hold the recompute in the worker: the old map stays up, dimmed, its caption counting the wait.
    release = hold_heatmaps(ui, monkeypatch)
    label = ui.map_image.label
    ui.method_dropdown.value = "rollout"
    assert np.array_equal(ui.map_image.image, stale_card(fresh, stale_caption("rollout", 0)))
    assert ui.map_image.label == label  # it still describes the map shown
    assert ui.map_image.image[CAPTION_PX:].std() < fresh[CAPTION_PX:].std()  # dimmed
    # The banner counts the wait (1 s, or more on a loaded machine).
    counted = [stale_card(fresh, stale_caption("rollout", k)) for k in range(1, 30)]
    wait_for(lambda: any(np.array_equal(ui.map_image.image, c) for c in counted))
    release.set()
    wait_for(lambda: ui.map_image.label.startswith("distilled: rollout"))
    assert np.array_equal(ui.map_image.image, ui._map_card)  # the new card, not dimmed

    # A recompute that fails leaves the old map dimmed and says so instead of counting forever.
    def failing_heatmap(*args, **kwargs):
        raise SessionError("no such map")

    monkeypatch.setattr(ui.session, "heatmap", failing_heatmap)
    ui.method_dropdown.value = "relevancy"
    wait_for(lambda: "no such map" in ui.status.content)
    wait_for(lambda: np.array_equal(ui.map_image.image, stale_card(ui._map_card, STALE_FAILED)))

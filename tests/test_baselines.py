"""The existence baselines on tiny synthetic inputs: majority class, region probe, detection rule,
occupancy readout."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.bev.detection import OCCUPANCY_CHANNELS, DetectedBox
from model.data.existence_query import VIEWS, ExistenceQuery
from model.data.geometry import BevGrid, ViewSectors
from model.data.rig import make_rig
from model.data.sample import DETECTION_CLASSES
from model.eval.baselines import (
    MajorityClass,
    OccupancyReadout,
    ProbeConfig,
    detection_rule,
    fit_detection_threshold,
    masked_max_pool,
    occupancy_score,
    pool_view_features,
    pool_view_occupancy,
    probe_predict,
    question_features,
    train_region_probe,
    view_masks,
)

SECTORS = ViewSectors.from_calibration(
    {n: (c.K, c.T_ego_from_cam, c.width) for n, c in make_rig(0.25).items()}
)
GRID = BevGrid(rows=20, cols=20)


def test_majority_class_matches_the_training_counts():
    classes = ["car"] * 4 + ["pedestrian"] * 3 + ["bus"] * 2
    answers = [True, True, True, False] + [True, False, False] + [True, False]
    baseline = MajorityClass.fit(classes, answers)
    assert baseline.counts == {"car": (3, 1), "bus": (1, 1), "pedestrian": (1, 2)}
    assert baseline.predict("car") is True and baseline.predict("pedestrian") is False
    assert baseline.predict("bus") is False  # ties go to "No"
    assert baseline.fallback is True and baseline.predict("trailer") is True  # 5 yes vs 4 no overall
    with pytest.raises(ValueError, match="needs training questions"):
        MajorityClass.fit([], [])


def test_view_masks_partition_the_grid_and_pooling_sees_only_its_view():
    masks = view_masks(SECTORS, GRID)  # (6, 20, 20)
    assert masks.shape == (6, 20, 20) and (masks.sum(axis=0) == 1).all()
    bev = torch.zeros(1, 3, 20, 20)
    row, col = GRID.ego_to_index(30.0, 30.0)  # ahead and to the left: front left
    bev[0, 1, int(row), int(col)] = 5.0
    pooled = pool_view_features(bev, SECTORS, GRID)  # (1, 6, 3)
    assert pooled[0, VIEWS.index("front left"), 1] == 5.0
    assert (pooled[0, [i for i, v in enumerate(VIEWS) if v != "front left"], 1] == 0).all()
    with pytest.raises(ValueError, match="differ"):
        masked_max_pool(bev, torch.from_numpy(masks[:, :10]))


def _synthetic_split(n_samples: int, seed: int):
    """BEV grids where an object of class c in view v is a spike in channel c in v's sector."""
    rng = np.random.default_rng(seed)
    masks = view_masks(SECTORS, GRID)
    bev = torch.from_numpy(
        rng.normal(0.0, 0.1, (n_samples, len(DETECTION_CLASSES), 20, 20)).astype(np.float32)
    )
    present = rng.random((n_samples, len(DETECTION_CLASSES), len(VIEWS))) < 0.3
    for i, c, v in zip(*np.nonzero(present), strict=True):
        cells = np.argwhere(masks[v])
        r, k = cells[rng.integers(len(cells))]
        bev[i, c, r, k] = 2.0
    view_features = pool_view_features(bev, SECTORS, GRID)  # (N, 6, C)
    classes, views, labels, sample_index = [], [], [], []
    for i in range(n_samples):
        for c, cls in enumerate(DETECTION_CLASSES):
            for v, view in enumerate(VIEWS):
                classes.append(cls)
                views.append(view)
                labels.append(bool(present[i, c, v]))
                sample_index.append(i)
    pooled = question_features(view_features[sample_index], views)  # (Q, C)
    return pooled, classes, labels


@pytest.fixture
def one_thread():
    # A probe step is ~1 ms of work; on a busy 2-core machine two OpenMP threads wait on each other
    # for far longer than that.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_region_probe_learns_a_separable_case_deterministically(one_thread):
    train, test = _synthetic_split(24, seed=0), _synthetic_split(8, seed=1)
    config = ProbeConfig(epochs=30, lr=3e-2, seed=5)
    probe = train_region_probe(*train, config)
    predicted = probe_predict(probe, test[0], test[1])
    accuracy = np.mean([p == t for p, t in zip(predicted, test[2], strict=True)])
    majority = max(np.mean(test[2]), 1 - np.mean(test[2]))
    assert accuracy > 0.97 and accuracy > majority + 0.2
    again = train_region_probe(*train, config)
    assert torch.equal(probe.weight, again.weight) and torch.equal(probe.bias, again.bias)
    init_5, init_6 = (train_region_probe(*train, ProbeConfig(epochs=0, seed=s)) for s in (5, 6))
    assert not torch.equal(init_5.weight, init_6.weight)  # the seed alone sets the initialisation


def _box(cls: str, x: float, y: float, speed: float = 0.0, score: float = 0.9) -> DetectedBox:
    return DetectedBox(
        center_ego=np.array([x, y, 0.8]),
        size_lwh=np.array([4.5, 1.9, 1.6]),
        yaw=0.0,
        velocity=np.array([speed, 0.0]),
        detection_class=cls,
        score=score,
    )


@pytest.mark.parametrize(
    ("query", "boxes", "expected"),
    [
        (ExistenceQuery("car", "moving", "front"), [_box("car", 15.0, 0.0, speed=3.0)], True),
        (ExistenceQuery("car", "parked", "front"), [_box("car", 15.0, 0.0, speed=3.0)], False),
        (ExistenceQuery("car", "parked", "front"), [_box("car", 15.0, 0.0, speed=0.2)], True),  # not > 0.2
        (ExistenceQuery("car", "moving", "front"), [_box("car", 15.0, 0.0, speed=0.21)], True),
        (ExistenceQuery("car", "", "back"), [_box("car", 15.0, 0.0)], False),  # wrong view
        (ExistenceQuery("car", "", "front"), [_box("truck", 15.0, 0.0)], False),  # wrong class
        (ExistenceQuery("car", "", "front"), [_box("car", 60.0, 0.0)], False),  # beyond ±51.2 m
        (ExistenceQuery("car", "", "front"), [_box("car", 15.0, 0.0, score=0.2)], False),  # below threshold
        (ExistenceQuery("bicycle", "with_rider", "front left"), [_box("bicycle", 8.0, 9.0)], True),
        (ExistenceQuery("pedestrian", "standing", "back"), [_box("pedestrian", -9.0, 0.0, speed=1.0)], False),
        (ExistenceQuery("car", "", "front"), [], False),
    ],
)
def test_detection_rule_on_hand_made_boxes(query, boxes, expected):
    assert detection_rule(query, boxes, SECTORS, min_score=0.3) is expected


def test_detection_threshold_is_fit_on_training_answers():
    query = ExistenceQuery("car", "", "front")
    # A weak false positive (0.2) on a "No." and a strong true box (0.8) on a "Yes.".
    boxes = [[_box("car", 15.0, 0.0, score=0.2)], [_box("car", 15.0, 0.0, score=0.8)]]
    threshold = fit_detection_threshold([query, query], [False, True], boxes, [SECTORS, SECTORS])
    assert threshold == pytest.approx(0.25)  # the lowest candidate that rejects 0.2 and keeps 0.8


def test_view_occupancy_pools_each_class_and_its_moving_share_per_sector():
    masks = torch.from_numpy(view_masks(SECTORS, GRID))
    occupancy = torch.zeros(1, len(OCCUPANCY_CHANNELS), 20, 20)
    row, col = (int(i) for i in GRID.ego_to_index(30.0, 30.0))  # front left
    car, moving = DETECTION_CLASSES.index("car"), OCCUPANCY_CHANNELS.index("moving")
    occupancy[0, car, row, col] = 0.9
    occupancy[0, moving, row, col] = 0.3
    pooled = pool_view_occupancy(occupancy, masks)[0]  # (6, 2, 10)
    front_left = VIEWS.index("front left")
    assert pooled.shape == (6, 2, len(DETECTION_CLASSES))
    assert pooled[front_left, 0, car] == pytest.approx(0.9)
    assert pooled[front_left, 1, car] == pytest.approx(0.3)
    assert float(pooled.sum()) == pytest.approx(1.2)  # nothing outside front left, nothing of other classes
    assert occupancy_score(ExistenceQuery("car", "", "front left"), pooled) == pytest.approx(0.9)
    assert occupancy_score(ExistenceQuery("car", "moving", "front left"), pooled) == pytest.approx(0.3)
    assert occupancy_score(ExistenceQuery("car", "parked", "back"), pooled) == 0.0
    with pytest.raises(ValueError, match="differ"):
        pool_view_occupancy(occupancy, masks[:, :10])


def test_occupancy_readout_learns_where_the_score_tells_and_keeps_the_prior_where_it_does_not():
    """Cars: "Yes" exactly when the score is high. Buses: the score is noise and "No" is the prior. A
    readout that ignored the score would say the same for every car; one that ignored the class would
    follow the bus's noise."""
    rng = np.random.default_rng(0)
    car, bus = ExistenceQuery("car", "", "front"), ExistenceQuery("bus", "", "back")
    car_yes = rng.random(200) < 0.5
    car_scores = np.where(car_yes, rng.uniform(0.6, 0.95, 200), rng.uniform(0.01, 0.3, 200))
    bus_yes = rng.random(200) < 0.15
    bus_scores = rng.uniform(0.01, 0.95, 200)
    queries = [car] * 200 + [bus] * 200
    scores = [*car_scores, *bus_scores]
    answers = [*car_yes, *bus_yes]
    readout = OccupancyReadout.fit(queries, scores, answers)
    again = OccupancyReadout.fit(queries, scores, answers)
    assert torch.equal(readout.weight, again.weight)  # deterministic
    assert readout.predict([car, car], [0.9, 0.05]) == [True, False]
    assert readout.predict([bus, bus], [0.9, 0.05]) == [False, False]
    assert readout.predict([], []) == []
    with pytest.raises(ValueError, match="non-empty"):
        OccupancyReadout.fit([], [], [])

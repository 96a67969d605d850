"""The forward projection (``model.bev.lift``): frustum points land in the cells their rays reach, the
splat moves a pixel's features there by its depth, and the encoder starts its queries from it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from model.bev.encoder import BevEncoder
from model.bev.lift import frustum_cells, splat
from model.data.geometry import BevGrid
from tests.test_bev import TINY, rig_batch

GRID = BevGrid(rows=20, cols=20, x_range=(-40.0, 40.0), y_range=(-40.0, 40.0), z_range=(-0.5, 3.5))
LIFT = dataclasses.replace(TINY, depth_bins=12, depth_range=(1.0, 25.0), forward_lift=True)


def test_frustum_points_fall_in_the_cell_their_ego_position_names() -> None:
    batch = rig_batch((48, 80))
    bins, depth_range, feature_hw = 16, (1.0, 33.0), (6, 10)
    cells = frustum_cells(batch.image_from_ego(), batch.image_hw, feature_hw, depth_range, bins, GRID)
    assert cells.shape == (1, 6, bins, *feature_hw)
    # Recompute one camera's frustum points by hand and name their cells with BevGrid.
    K, T = batch.K[0, 0].double().numpy(), batch.T_ego_from_cam[0, 0].double().numpy()
    edges = np.linspace(*depth_range, bins + 1)
    z = (edges[:-1] + edges[1:]) / 2
    h, w = feature_hw
    H, W = batch.image_hw
    for b, r, c in [(0, 3, 5), (5, 4, 2), (10, 2, 8), (15, 5, 9)]:
        uv1 = np.array([(c + 0.5) * W / w, (r + 0.5) * H / h, 1.0])
        p_cam = np.linalg.solve(K, uv1) * z[b]
        x, y, height = (T @ np.append(p_cam, 1.0))[:3]
        row, col = GRID.ego_to_index(x, y)
        inside = 0 <= row < GRID.rows and 0 <= col < GRID.cols and -0.5 <= height <= 3.5
        assert int(cells[0, 0, b, r, c]) == (row * GRID.cols + col if inside else -1)
    # Both the ground below the pillars and the sky above them drop out somewhere.
    assert bool((cells == -1).any()) and bool((cells >= 0).any())


def test_splat_puts_a_pixel_where_its_depth_says_and_splits_it_by_probability() -> None:
    b, n, c, bins, h, w = 1, 6, 3, 4, 2, 2
    features = torch.zeros(b, n, c, h, w)
    features[0, 2, :, 1, 0] = torch.tensor([1.0, 2.0, 3.0])  # one pixel of camera 2 carries features
    cells = torch.full((b, n, bins, h, w), -1, dtype=torch.long)
    cells[0, 2, :, 1, 0] = torch.tensor([7, 8, -1, 9])  # its ray: cells 7, 8, (outside), 9
    prob = torch.zeros(b, n, bins, h, w)
    prob[0, 2, :, 1, 0] = torch.tensor([0.25, 0.5, 0.2, 0.05])
    summed, mass = splat(features, prob, cells, num_cells=12)
    expect = torch.zeros(12, c)
    expect[7], expect[8], expect[9] = (
        0.25 * features[0, 2, :, 1, 0],
        0.5 * features[0, 2, :, 1, 0],
        0.05 * features[0, 2, :, 1, 0],
    )
    torch.testing.assert_close(summed[0], expect)
    torch.testing.assert_close(mass[0, [7, 8, 9]], torch.tensor([0.25, 0.5, 0.05]))
    assert float(mass.sum()) == pytest.approx(0.8)  # the out-of-grid bin is dropped, not moved


def test_splat_sends_gradients_to_the_depth_distribution_and_the_features() -> None:
    batch = rig_batch((48, 80))
    cells = frustum_cells(batch.image_from_ego(), batch.image_hw, (6, 10), (1.0, 33.0), 8, GRID)
    features = torch.randn(1, 6, 4, 6, 10, requires_grad=True)
    logits = torch.randn(1, 6, 8, 6, 10, requires_grad=True)
    summed, _ = splat(features, logits.softmax(2), cells, GRID.num_cells)
    summed.square().sum().backward()
    assert logits.grad is not None and float(logits.grad.abs().sum()) > 0
    assert features.grad is not None and float(features.grad.abs().sum()) > 0


def test_encoder_with_the_lift_starts_from_the_images_and_still_trains_end_to_end() -> None:
    torch.manual_seed(0)
    encoder = BevEncoder(LIFT).eval()
    assert encoder.lift is not None
    batch = rig_batch(LIFT.image_hw, batch_size=2)
    out = encoder.encode(batch)
    assert out.bev.shape == (2, LIFT.embed_dim, LIFT.grid.rows, LIFT.grid.cols)
    # Zeroing the lift's last layer must change the BEV: the lifted evidence reaches the output.
    with torch.no_grad():
        encoder.lift.net[-1].weight.zero_()
        encoder.lift.net[-1].bias.zero_()
    assert not torch.allclose(encoder.encode(batch).bev, out.bev)
    encoder.train()
    encoder.lift.net[-1].weight.data.normal_(0, 0.01)
    out = encoder.encode(batch)
    out.bev.square().mean().backward()
    assert encoder.lift.net[0].weight.grad is not None
    # Without the depth-weighted attention, the depth head's only task gradient comes through the lift.
    assert encoder.depth_head is not None and encoder.depth_head.out.weight.grad is not None
    assert float(encoder.depth_head.out.weight.grad.abs().sum()) > 0


def test_the_lift_needs_depth_bins() -> None:
    with pytest.raises(ValueError, match="forward_lift"):
        dataclasses.replace(TINY, forward_lift=True)

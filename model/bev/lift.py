"""Forward projection (Lift-Splat-Shoot) of the finest image features into the BEV, the starting point
the BEVFormer layers then refine (FB-BEV's forward-backward projection).

Why: BEVFormer's learned BEV queries start as one free vector per cell and must learn from the images
alone which cell a car's features belong to; on a few training scenes they learn the scenes instead
(the detect stage's occupancy AP for cars was 0.54 on train and 0.20 on val, while the image side's
per-pixel class and depth held on val). A forward projection places each pixel's features where its
predicted depth says the surface is, with no per-cell parameters, so what the image side has learned
lands in the right cells on any layout. The spatial cross-attention still reads the cameras (the
backward projection), now from queries that already hold the lifted evidence.

Each pixel of the finest FPN level (B, 6, C, h, w) is a ray; its ``bins`` depth-bin centres are the
frustum points. A point's weight is the pixel's predicted probability of that bin. Points inside the BEV
grid and its pillar height range are summed into their cell: a dense (cells x pixels) weight matrix per
sample, so the splat is one matmul and autograd reaches the depth distribution (as in BEVDepth).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.bev.depth import bin_edges
from model.data.geometry import BevGrid


def frustum_cells(
    image_from_ego: Tensor, image_hw: tuple[int, int], feature_hw: tuple[int, int],
    depth_range: tuple[float, float], bins: int, grid: BevGrid,
) -> Tensor:  # fmt: skip
    """BEV cell of every frustum point -> (B, 6, bins, h, w) long, ``q = row * cols + col``; -1 where the
    point lies outside the grid or its pillar height range.

    image_from_ego (B, 6, 4, 4) maps ego points to (u·z, v·z, z, 1) in input pixels of ``image_hw``;
    ``feature_hw`` is the level the rays start from (its pixel centres, scaled to input pixels)."""
    (H, W), (h, w) = image_hw, feature_hw
    device, dtype = image_from_ego.device, image_from_ego.dtype
    edges = torch.as_tensor(bin_edges(depth_range, bins), dtype=dtype, device=device)
    z = ((edges[:-1] + edges[1:]) / 2).view(bins, 1, 1)  # (bins, 1, 1) bin centres, metres along the axis
    u = ((torch.arange(w, dtype=dtype, device=device) + 0.5) * (W / w)).view(1, 1, w)
    v = ((torch.arange(h, dtype=dtype, device=device) + 0.5) * (H / h)).view(1, h, 1)
    pix = torch.stack(
        [
            (u * z).expand(bins, h, w),
            (v * z).expand(bins, h, w),
            z.expand(bins, h, w),
            torch.ones(bins, h, w, dtype=dtype, device=device),
        ],
        dim=-1,
    ).view(1, 1, bins * h * w, 4)  # (1, 1, P, 4) homogeneous image points
    points_ego = pix @ torch.linalg.inv(image_from_ego).transpose(-1, -2)  # (B, 6, P, 4)
    x, y, height = points_ego[..., 0], points_ego[..., 1], points_ego[..., 2]
    # Row 0 is the far front (x max), column 0 the far left (y max), as in BevGrid.
    row = torch.floor((grid.x_range[1] - x) / (grid.x_range[1] - grid.x_range[0]) * grid.rows).long()
    col = torch.floor((grid.y_range[1] - y) / (grid.y_range[1] - grid.y_range[0]) * grid.cols).long()
    inside = (row >= 0) & (row < grid.rows) & (col >= 0) & (col < grid.cols)
    inside &= (height >= grid.z_range[0]) & (height <= grid.z_range[1])
    cell = torch.where(inside, row * grid.cols + col, torch.full_like(row, -1))
    return cell.view(*image_from_ego.shape[:2], bins, h, w)


def splat(features: Tensor, depth_prob: Tensor, cells: Tensor, num_cells: int) -> tuple[Tensor, Tensor]:
    """Sum every pixel's features into the cells its frustum points fall in, each weighted by its depth
    probability.

    features (B, 6, C, h, w); depth_prob (B, 6, bins, h, w); cells (B, 6, bins, h, w) from
    :func:`frustum_cells` -> (summed features (B, Q, C), depth mass per cell (B, Q))."""
    b, n, c, h, w = features.shape
    bins = depth_prob.shape[2]
    pixels = n * h * w
    # Pixel index of each frustum point, in the (camera, row, column) order of ``flat`` below.
    pixel_of = (
        torch.arange(n, device=cells.device).view(n, 1, 1, 1) * (h * w)
        + torch.arange(h * w, device=cells.device).view(1, 1, h, w)
    ).expand(n, bins, h, w)  # (6, bins, h, w)
    valid = cells >= 0  # (B, 6, bins, h, w)
    index = torch.where(valid, cells * pixels + pixel_of, torch.zeros_like(cells)).flatten(
        1
    )  # (B, 6*bins*h*w)
    weight = (depth_prob * valid).flatten(1)  # (B, 6*bins*h*w)
    # (B, Q, 6*h*w): how much of each pixel lies in each cell; repeated (cell, pixel) pairs add up.
    matrix = weight.new_zeros(b, num_cells * pixels).scatter_add(1, index, weight).view(b, num_cells, pixels)
    flat = features.permute(0, 1, 3, 4, 2).reshape(b, pixels, c)  # (B, 6*h*w, C)
    return matrix @ flat, matrix.sum(-1)


class ForwardLift(nn.Module):
    """Finest FPN features, the depth distribution and the pixel-class probabilities -> a BEV (B, Q, C)
    added to the BEV queries before the first encoder layer.

    The splatted sum is divided by (depth mass + 1): a cell many rays reach holds the depth-weighted mean
    of their features, a cell no surface is predicted in stays near zero, and near cells (which many
    pixels cross) do not drown far ones. log(1 + mass) rides along as one more channel: how much surface
    the cameras put in the cell. Two 3x3 convolutions then mix neighbouring cells (translation-equivariant,
    so still no per-cell parameters)."""

    def __init__(self, channels: int, classes: int, groups: int) -> None:
        super().__init__()
        c_in = channels + classes + 1
        self.net = nn.Sequential(
            nn.Conv2d(c_in, channels, 3, 1, 1, bias=False),
            nn.GroupNorm(groups, channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, 1, 1),
        )

    def forward(
        self, features: Tensor, depth_prob: Tensor, class_prob: Tensor, cells: Tensor, grid: BevGrid
    ) -> Tensor:
        """features (B, 6, C, h, w), depth_prob (B, 6, bins, h, w), class_prob (B, 6, K, h, w),
        cells (B, 6, bins, h, w) -> (B, Q, C)."""
        b = features.shape[0]
        summed, mass = splat(torch.cat([features, class_prob], dim=2), depth_prob, cells, grid.num_cells)
        lifted = torch.cat(
            [summed / (mass[..., None] + 1.0), torch.log1p(mass)[..., None]], dim=-1
        )  # (B, Q, C+K+1)
        bev = lifted.transpose(1, 2).reshape(b, -1, grid.rows, grid.cols)
        return self.net(bev).flatten(2).transpose(1, 2)  # (B, Q, C)

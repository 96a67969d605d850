"""BEVFormer's encoder in pure PyTorch: BEV queries that look into six cameras (spatial cross-attention)
and into the previous key frame's BEV (temporal self-attention), both with deformable attention.

Structure and details follow the public BEVFormer code: post-norm layers of
TSA -> norm -> SCA -> norm -> FFN -> norm; pillar reference points at every BEV cell, projected with
``K @ T_cam_from_ego``; per-camera visibility; outputs averaged over the cameras that see a query.

The BEV grid is the project's ``BevGrid``: query ``q = row * cols + col``, row 0 = far front, col 0 = far
left, and a BEV tensor (B, C, rows, cols) reads like a top-down image with the ego facing up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.bev.backbone import BackboneConfig, ImageBackbone
from model.bev.depth import PIXEL_CLASSES, DepthHead, anchor_depth_weights
from model.bev.inputs import CameraBatch
from model.bev.lift import ForwardLift, frustum_cells
from model.data.geometry import BevGrid
from model.data.sample import CAMERA_NAMES

NUM_CAMERAS = len(CAMERA_NAMES)


@dataclass(frozen=True)
class BevEncoderConfig:
    # BEV cells and metric extent. 50x50 over ±51.2 m is BEVFormer-tiny (2.048 m cells); the paper's
    # UniAD encoder uses 200x200 (0.512 m). z_range spans the pillar reference points.
    grid: BevGrid = field(default_factory=BevGrid)
    # BEV channels. 128 runs on 2 CPU cores; BEVFormer/UniAD use 256.
    embed_dim: int = 128
    # Encoder layers. BEVFormer-tiny: 3, UniAD: 6.
    num_layers: int = 3
    # Attention heads; 32 channels per head as in BEVFormer (256 / 8).
    num_heads: int = 4
    # Pillar heights per BEV cell (BEVFormer: 4 over z in [-5, 3] m).
    num_z_anchors: int = 4
    # Spatial cross-attention points per head, level and height anchor (BEVFormer: 8 over 4 anchors = 2).
    sca_points_per_anchor: int = 2
    # Temporal self-attention points per head and BEV frame (BEVFormer: 4).
    tsa_points: int = 4
    # FFN hidden width (BEVFormer-tiny: 512 for 256 channels: twice the width).
    ffn_dim: int = 256
    # Dropout on attention outputs and in the FFN (BEVFormer: 0.1).
    dropout: float = 0.1
    # Network input (height, width) for ``samples_to_batch``. 224x400 is a quarter of nuScenes' 900x1600
    # on each side; BEVFormer-tiny uses 450x800, UniAD 928x1600. Any size works at run time.
    image_hw: tuple[int, int] = (224, 400)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    # Per-pixel depth bins (and classes) predicted on the finest FPN level, supervised by the LiDAR
    # sweep in the detect stage (``model.bev.depth``); 0 builds no depth head (BEVFormer has none).
    depth_bins: int = 0
    depth_range: tuple[float, float] = (1.0, 61.0)  # metres along the camera axis the bins cover
    # Scale each pillar point's sampled features by the predicted probability of its own depth
    # (``depth.anchor_depth_weights``); needs depth_bins > 0.
    depth_weighted_sca: bool = False
    # Start the BEV queries from a forward projection (Lift-Splat) of the finest features by the predicted
    # depth (``model.bev.lift``; FB-BEV's forward half); needs depth_bins > 0.
    forward_lift: bool = False

    def __post_init__(self) -> None:
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim={self.embed_dim} must be divisible by num_heads={self.num_heads}")
        if self.embed_dim % 2:
            raise ValueError("embed_dim must be even (half row, half column positional embedding)")
        if self.backbone.fpn_channels != self.embed_dim:
            raise ValueError(
                f"backbone.fpn_channels={self.backbone.fpn_channels} must equal embed_dim={self.embed_dim}: "
                "the cross-attention reads FPN features as values"
            )
        if self.depth_bins < 0 or ((self.depth_weighted_sca or self.forward_lift) and self.depth_bins == 0):
            raise ValueError("depth_bins must be >= 0, and > 0 for depth_weighted_sca and forward_lift")
        if not 0.0 <= self.depth_range[0] < self.depth_range[1]:
            raise ValueError(f"depth_range must be (near, far) with 0 <= near < far, got {self.depth_range}")

    @staticmethod
    def paper() -> BevEncoderConfig:
        """UniAD's encoder sizes (BEV 200x200, 256 channels, 6 layers, 8 heads, 4 FPN levels, 928x1600
        input); the backbone is a ResNet-34-sized BasicBlock net where UniAD uses ResNet-101-DCN."""
        return BevEncoderConfig(
            grid=BevGrid(rows=200, cols=200),
            embed_dim=256,
            num_layers=6,
            num_heads=8,
            ffn_dim=512,
            image_hw=(928, 1600),
            backbone=BackboneConfig(
                stem_channels=64,
                stage_channels=(64, 128, 256, 512),
                stage_blocks=(3, 4, 6, 3),
                fpn_stages=(1, 2, 3),
                fpn_channels=256,
                fpn_extra_levels=1,
                norm_groups=32,
            ),
        )


@dataclass(frozen=True, eq=False)  # holds tensors/arrays: compare by identity
class BevEncoderOutput:
    bev: Tensor  # (B, C, rows, cols)
    image_features: list[Tensor]  # per FPN level, finest first: (B, 6, C, h_l, w_l)
    # (B, 6, depth_bins + len(depth.PIXEL_CLASSES), h_0, w_0) on the finest level; None without the head
    depth_logits: Tensor | None = None


# ---------------------------------------------------------------------------------------------
# Geometry on tensors


def bev_to_queries(bev: Tensor) -> Tensor:
    """(B, C, rows, cols) -> (B, rows*cols, C), query index = row * cols + col."""
    return bev.flatten(2).transpose(1, 2)


def queries_to_bev(queries: Tensor, grid: BevGrid) -> Tensor:
    """(B, rows*cols, C) -> (B, C, rows, cols); the inverse of ``bev_to_queries``."""
    b, q, c = queries.shape
    if q != grid.num_cells:
        raise ValueError(f"{q} queries do not fill a {grid.rows}x{grid.cols} grid")
    return queries.transpose(1, 2).reshape(b, c, grid.rows, grid.cols)


def pillar_points_ego(grid: BevGrid, num_z_anchors: int) -> Tensor:
    """(rows*cols, D, 3) ego points: every cell centre at D heights spread evenly (cell-centred) over
    ``grid.z_range``, e.g. -4, -2, 0, 2 m for [-5, 3] and D = 4."""
    centers = torch.from_numpy(grid.cell_centers_ego()).float().reshape(-1, 1, 2)  # (Q, 1, 2)
    z_min, z_max = grid.z_range
    z = z_min + (torch.arange(num_z_anchors, dtype=torch.float32) + 0.5) * (z_max - z_min) / num_z_anchors
    xy = centers.expand(-1, num_z_anchors, -1)  # (Q, D, 2)
    return torch.cat([xy, z.view(1, -1, 1).expand(xy.shape[0], -1, -1)], dim=-1)


def project_reference_points(
    points_ego: Tensor, image_from_ego: Tensor, image_hw: tuple[int, int], eps: float = 1e-5
) -> tuple[Tensor, Tensor]:
    """Project pillar points into every camera (BEVFormer's ``point_sampling``).

    points_ego (Q, D, 3); image_from_ego (B, 6, 4, 4) from ``CameraBatch.image_from_ego``.
    Returns normalised image locations (B, 6, Q, D, 2) as (u / W, v / H), and visibility (B, 6, Q, D):
    depth > eps and 0 < u/W < 1 and 0 < v/H < 1.
    """
    q, d, _ = points_ego.shape
    homog = torch.cat([points_ego, torch.ones_like(points_ego[..., :1])], dim=-1).view(1, 1, q * d, 4)
    cam = homog @ image_from_ego.transpose(-1, -2)  # (B, 6, Q*D, 4): (u·z, v·z, z, 1)
    depth = cam[..., 2:3]  # (B, 6, Q*D, 1)
    uv = cam[..., :2] / depth.clamp(min=eps)  # (B, 6, Q*D, 2) pixels
    h, w = image_hw
    loc = uv / uv.new_tensor([w, h])  # (B, 6, Q*D, 2)
    visible = (depth[..., 0] > eps) & (loc > 0).all(-1) & (loc < 1).all(-1)  # (B, 6, Q*D)
    # Points behind a camera land far outside; clamping keeps grid_sample's arithmetic well conditioned
    # while they still sample only zero padding (an offset would have to cross a whole image).
    loc = loc.clamp(-2.0, 3.0)
    b, n = image_from_ego.shape[:2]
    return loc.view(b, n, q, d, 2), visible.view(b, n, q, d)


def reference_depths(points_ego: Tensor, image_from_ego: Tensor) -> Tensor:
    """Depth along each camera's axis of the pillar points (Q, D, 3) -> (B, 6, Q, D) metres."""
    q, d, _ = points_ego.shape
    homog = torch.cat([points_ego, torch.ones_like(points_ego[..., :1])], dim=-1).view(1, 1, q * d, 4)
    depth = (homog @ image_from_ego.transpose(-1, -2))[..., 2]  # (B, 6, Q*D)
    return depth.view(*image_from_ego.shape[:2], q, d)


def align_prev_bev(prev_bev: Tensor, T_prev_ego_from_cur_ego: Tensor, grid: BevGrid) -> Tensor:
    """Resample the previous key frame's BEV (B, C, rows, cols) onto the current ego frame.

    Each current cell centre is moved into the previous ego frame with ``T_prev_ego_from_cur_ego``
    (B, 4, 4) (rotation and shift in one warp) and read there bilinearly; cells that come from outside
    the previous grid are zero, as in BEVFormer.
    """
    b = prev_bev.shape[0]
    centers = torch.from_numpy(grid.cell_centers_ego()).to(prev_bev)  # (rows, cols, 2)
    homog = torch.cat([centers, torch.zeros_like(centers[..., :1]), torch.ones_like(centers[..., :1])], -1)
    T = T_prev_ego_from_cur_ego.to(prev_bev).expand(b, 4, 4)
    xy_prev = torch.einsum("bij,rcj->brci", T[:, :2, :], homog)  # (B, rows, cols, 2) previous ego x, y
    # grid_sample's (x, y) = (column, row) in [-1, 1] with align_corners=False, i.e. the image edges:
    # column grows as ego y falls from y_max, row grows as ego x falls from x_max.
    gx = (grid.y_range[1] - xy_prev[..., 1]) / (grid.y_range[1] - grid.y_range[0]) * 2 - 1
    gy = (grid.x_range[1] - xy_prev[..., 0]) / (grid.x_range[1] - grid.x_range[0]) * 2 - 1
    sample_grid = torch.stack([gx, gy], dim=-1)  # (B, rows, cols, 2)
    return F.grid_sample(prev_bev, sample_grid, mode="bilinear", padding_mode="zeros", align_corners=False)


# ---------------------------------------------------------------------------------------------
# Deformable attention


def multi_scale_deformable_attention(values: list[Tensor], locations: Tensor, weights: Tensor) -> Tensor:
    """Pure-PyTorch multi-scale deformable attention (BEVFormer's ``multi_scale_deformable_attn_pytorch``).

    values: per level (N*heads, C/heads, h_l, w_l); locations (N, Q, heads, L, P, 2) as (x/W, y/H) in
    [0, 1]; weights (N, Q, heads, L, P), summing to 1 over (L, P) or over P. Returns (N, Q, C).
    """
    n, q, heads, levels, points, _ = locations.shape
    grids = 2 * locations - 1  # grid_sample's [-1, 1] (align_corners=False: the image edges)
    sampled = []
    for level, value in enumerate(values):
        grid = grids[:, :, :, level].permute(0, 2, 1, 3, 4).reshape(n * heads, q, points, 2)
        # (N*heads, C/heads, Q, P): one bilinear read per query and point
        sampled.append(F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False))
    stacked = torch.stack(sampled, dim=-2)  # (N*heads, C/heads, Q, L, P)
    w = weights.permute(0, 2, 1, 3, 4).reshape(n * heads, 1, q, levels, points)
    out = (stacked * w).sum(dim=(-1, -2))  # (N*heads, C/heads, Q)
    return out.view(n, heads * out.shape[1], q).transpose(1, 2)


def _init_sampling_offsets(linear: nn.Linear, heads: int, repeats: int, points: int) -> None:
    """BEVFormer's init: head h starts pointing along angle 2πh/heads, point p at distance p + 1."""
    nn.init.zeros_(linear.weight)
    theta = torch.arange(heads, dtype=torch.float32) * (2 * math.pi / heads)
    direction = torch.stack([theta.cos(), theta.sin()], -1)  # (heads, 2)
    direction = direction / direction.abs().max(-1, keepdim=True).values
    scale = torch.arange(1, points + 1, dtype=torch.float32).view(1, 1, points, 1)
    bias = direction.view(heads, 1, 1, 2) * scale  # (heads, 1, P, 2)
    with torch.no_grad():
        linear.bias.copy_(bias.expand(heads, repeats, points, 2).reshape(-1))


def _init_deformable_projections(module: nn.Module) -> None:
    """BEVFormer's init for a deformable-attention block: zero attention weights (uniform over the
    sampling points at first), Xavier value/output projections."""
    nn.init.zeros_(module.attention_weights.weight)
    nn.init.zeros_(module.attention_weights.bias)
    for linear in (module.value_proj, module.output_proj):
        nn.init.xavier_uniform_(linear.weight)
        nn.init.zeros_(linear.bias)


class SpatialCrossAttention(nn.Module):
    """BEV queries read the camera features around their projected pillar points.

    As BEVFormer does, each camera only processes the queries it sees (gathered and padded to the
    largest count), the per-camera results are summed back and divided by the number of cameras that
    see each query, then projected and added to the input.
    """

    def __init__(
        self, embed_dim: int, num_heads: int, num_levels: int, num_anchors: int, points_per_anchor: int,
        dropout: float,
    ) -> None:  # fmt: skip
        super().__init__()
        self.num_heads, self.num_levels = num_heads, num_levels
        self.num_anchors, self.points_per_anchor = num_anchors, points_per_anchor
        n_points = num_heads * num_levels * num_anchors * points_per_anchor
        self.sampling_offsets = nn.Linear(embed_dim, n_points * 2)
        self.attention_weights = nn.Linear(embed_dim, n_points)
        self.value_proj = nn.Linear(embed_dim, embed_dim)
        self.output_proj = nn.Linear(embed_dim, embed_dim)
        self.dropout = nn.Dropout(dropout)
        _init_sampling_offsets(self.sampling_offsets, num_heads, num_levels * num_anchors, points_per_anchor)
        _init_deformable_projections(self)

    def forward(
        self, query: Tensor, query_pos: Tensor, features: list[Tensor], ref_cam: Tensor, visible: Tensor,
        anchor_weight: Tensor | None = None,
    ) -> Tensor:  # fmt: skip
        """query (B, Q, C), query_pos (Q, C), features per level (B, 6, C, h_l, w_l),
        ref_cam (B, 6, Q, D, 2), visible (B, 6, Q, D), anchor_weight (B, 6, Q, D) or None (the depth
        weighting: each pillar point's sampled values scaled by it) -> (B, Q, C)."""
        b, q, c = query.shape
        n = features[0].shape[1]
        heads, levels = self.num_heads, self.num_levels
        anchors, ppa = self.num_anchors, self.points_per_anchor
        q_in = query + query_pos
        offsets = self.sampling_offsets(q_in).view(b, q, heads, levels, anchors, ppa, 2)
        weights = self.attention_weights(q_in).view(b, q, heads, levels * anchors * ppa).softmax(-1)
        weights = weights.view(b, q, heads, levels, anchors * ppa)

        # Rebatch: per camera, the queries it sees first (stable order), padded to the largest count.
        seen = visible.any(-1)  # (B, 6, Q)
        max_len = max(int(seen.sum(-1).max()), 1)
        idx = torch.argsort((~seen).to(torch.uint8), dim=-1, stable=True)[..., :max_len]  # (B, 6, M)
        valid = torch.gather(seen, -1, idx)  # (B, 6, M)
        batch_idx = torch.arange(b, device=query.device).view(b, 1, 1)
        offsets_r = offsets[batch_idx, idx]  # (B, 6, M, heads, L, D, P, 2)
        weights_r = weights[batch_idx, idx]  # (B, 6, M, heads, L, D*P)
        ref_idx = idx[..., None, None].expand(-1, -1, -1, anchors, 2)  # (B, 6, M, D, 2)
        ref_r = torch.gather(ref_cam, 2, ref_idx)  # (B, 6, M, D, 2)
        if anchor_weight is not None:
            aw_r = torch.gather(anchor_weight, 2, ref_idx[..., 0])  # (B, 6, M, D)
            shape = weights_r.shape
            weights_r = weights_r.view(*shape[:-1], anchors, ppa) * aw_r[:, :, :, None, None, :, None]
            weights_r = weights_r.view(shape)

        # Offsets are in pixels of each level (BEVFormer divides by the level's (w, h)).
        level_wh = torch.tensor([[f.shape[-1], f.shape[-2]] for f in features], dtype=query.dtype)  # (L, 2)
        level_wh = level_wh.to(query.device).view(1, 1, 1, 1, levels, 1, 1, 2)
        locations = ref_r[:, :, :, None, None, :, None, :] + offsets_r / level_wh  # (B, 6, M, H, L, D, P, 2)
        locations = locations.reshape(b * n, max_len, heads, levels, anchors * ppa, 2)
        values = []
        for f in features:
            h_l, w_l = f.shape[-2:]
            v = self.value_proj(f.flatten(3).transpose(2, 3))  # (B, 6, h_l*w_l, C)
            v = v.view(b * n, h_l * w_l, heads, c // heads).permute(0, 2, 3, 1)  # (B*6, H, C/H, h_l*w_l)
            values.append(v.reshape(b * n * heads, c // heads, h_l, w_l))
        out = multi_scale_deformable_attention(
            values, locations, weights_r.reshape(b * n, max_len, heads, levels, -1)
        )
        out = out.view(b, n, max_len, c) * valid[..., None]  # (B, 6, M, C); padding contributes nothing

        slots = query.new_zeros(b, q, c)  # (B, Q, C)
        slots = slots.scatter_add(
            1, idx.reshape(b, n * max_len, 1).expand(-1, -1, c), out.reshape(b, n * max_len, c)
        )
        count = seen.sum(1).clamp(min=1).to(query.dtype)  # (B, Q) cameras that see each query
        return query + self.dropout(self.output_proj(slots / count[..., None]))


class TemporalSelfAttention(nn.Module):
    """BEV queries read the ego-motion-aligned previous BEV and themselves with deformable attention;
    the two results are averaged. Without history both frames are the current queries."""

    FRAMES = 2  # (aligned previous BEV, current queries), BEVFormer's ``num_bev_queue``

    def __init__(self, embed_dim: int, num_heads: int, num_points: int, dropout: float) -> None:
        super().__init__()
        self.num_heads, self.num_points = num_heads, num_points
        # Offsets and weights see the history and the query side by side (BEVFormer: 2C inputs).
        self.sampling_offsets = nn.Linear(2 * embed_dim, num_heads * self.FRAMES * num_points * 2)
        self.attention_weights = nn.Linear(2 * embed_dim, num_heads * self.FRAMES * num_points)
        self.value_proj = nn.Linear(embed_dim, embed_dim)
        self.output_proj = nn.Linear(embed_dim, embed_dim)
        self.dropout = nn.Dropout(dropout)
        _init_sampling_offsets(self.sampling_offsets, num_heads, self.FRAMES, num_points)
        _init_deformable_projections(self)

    def forward(
        self, query: Tensor, query_pos: Tensor, prev_bev: Tensor | None, ref_2d: Tensor, grid: BevGrid
    ) -> Tensor:
        """query (B, Q, C), query_pos (Q, C), prev_bev (B, Q, C) already aligned or None,
        ref_2d (Q, 2) cell centres as (col/cols, row/rows) -> (B, Q, C)."""
        b, q, c = query.shape
        heads, frames, points = self.num_heads, self.FRAMES, self.num_points
        history = query if prev_bev is None else prev_bev  # (B, Q, C)
        q_in = torch.cat([history, query + query_pos], dim=-1)  # (B, Q, 2C)
        offsets = self.sampling_offsets(q_in).view(b, q, heads, frames, 1, points, 2)
        weights = self.attention_weights(q_in).view(b, q, heads, frames, 1, points).softmax(-1)

        value = self.value_proj(torch.stack([history, query], dim=1))  # (B, 2, Q, C)
        value = value.view(b * frames, grid.rows, grid.cols, heads, c // heads).permute(0, 3, 4, 1, 2)
        value = value.reshape(b * frames * heads, c // heads, grid.rows, grid.cols)
        cells_wh = query.new_tensor([grid.cols, grid.rows])
        locations = ref_2d.view(1, q, 1, 1, 1, 1, 2) + offsets / cells_wh  # (B, Q, H, 2, 1, P, 2)
        locations = locations.permute(0, 3, 1, 2, 4, 5, 6).reshape(b * frames, q, heads, 1, points, 2)
        weights = weights.permute(0, 3, 1, 2, 4, 5).reshape(b * frames, q, heads, 1, points)
        out = multi_scale_deformable_attention([value], locations, weights)  # (B*2, Q, C)
        out = out.view(b, frames, q, c).mean(1)  # (B, Q, C)
        return query + self.dropout(self.output_proj(out))


class EncoderLayer(nn.Module):
    """Post-norm: TSA -> norm -> SCA -> norm -> FFN -> norm (BEVFormer's operation order)."""

    def __init__(self, config: BevEncoderConfig) -> None:
        super().__init__()
        c = config.embed_dim
        self.temporal = TemporalSelfAttention(c, config.num_heads, config.tsa_points, config.dropout)
        self.norm1 = nn.LayerNorm(c)
        self.spatial = SpatialCrossAttention(
            c, config.num_heads, config.backbone.num_levels, config.num_z_anchors,
            config.sca_points_per_anchor, config.dropout,
        )  # fmt: skip
        self.norm2 = nn.LayerNorm(c)
        self.ffn = nn.Sequential(
            nn.Linear(c, config.ffn_dim), nn.ReLU(inplace=True), nn.Dropout(config.dropout),
            nn.Linear(config.ffn_dim, c), nn.Dropout(config.dropout),
        )  # fmt: skip
        self.norm3 = nn.LayerNorm(c)
        self.grid = config.grid

    def forward(
        self, query: Tensor, query_pos: Tensor, prev_bev: Tensor | None, ref_2d: Tensor,
        features: list[Tensor], ref_cam: Tensor, visible: Tensor, anchor_weight: Tensor | None = None,
    ) -> Tensor:  # fmt: skip
        query = self.norm1(self.temporal(query, query_pos, prev_bev, ref_2d, self.grid))  # (B, Q, C)
        query = self.norm2(self.spatial(query, query_pos, features, ref_cam, visible, anchor_weight))
        return self.norm3(query + self.ffn(query))


class BevEncoder(nn.Module):
    """Six images (and optionally the previous BEV) -> BEV features (B, C, rows, cols)."""

    def __init__(self, config: BevEncoderConfig) -> None:
        super().__init__()
        self.config = config
        grid, c = config.grid, config.embed_dim
        self.backbone = ImageBackbone(config.backbone)
        self.bev_queries = nn.Parameter(torch.randn(grid.num_cells, c) * 0.02)  # (Q, C)
        # Learned positional embedding: half the channels from the row, half from the column (BEVFormer's
        # LearnedPositionalEncoding), so position is separable and cheap.
        self.row_embed = nn.Parameter(torch.randn(grid.rows, c // 2) * 0.02)  # (rows, C/2)
        self.col_embed = nn.Parameter(torch.randn(grid.cols, c // 2) * 0.02)  # (cols, C/2)
        # Added to the image features so the attention knows which camera and scale a value came from.
        self.camera_embed = nn.Parameter(torch.randn(NUM_CAMERAS, c) * 0.02)  # (6, C)
        self.level_embed = nn.Parameter(torch.randn(config.backbone.num_levels, c) * 0.02)  # (L, C)
        self.layers = nn.ModuleList(EncoderLayer(config) for _ in range(config.num_layers))
        self.depth_head = (
            DepthHead(c, config.depth_bins, config.backbone.norm_groups) if config.depth_bins else None
        )
        self.lift = (
            ForwardLift(c, len(PIXEL_CLASSES), config.backbone.norm_groups) if config.forward_lift else None
        )
        # Derived from the config, so not saved in checkpoints (persistent=False).
        self.register_buffer("pillars_ego", pillar_points_ego(grid, config.num_z_anchors), persistent=False)
        rr, cc = torch.meshgrid(torch.arange(grid.rows), torch.arange(grid.cols), indexing="ij")
        ref_2d = torch.stack(
            [(cc.flatten() + 0.5) / grid.cols, (rr.flatten() + 0.5) / grid.rows], -1
        )  # (Q, 2)
        self.register_buffer("ref_2d", ref_2d.float(), persistent=False)

    def positional_embedding(self) -> Tensor:
        """(Q, C): [row embedding | column embedding] of each cell, row-major."""
        grid = self.config.grid
        rows = self.row_embed[:, None, :].expand(-1, grid.cols, -1)  # (rows, cols, C/2)
        cols = self.col_embed[None, :, :].expand(grid.rows, -1, -1)  # (rows, cols, C/2)
        return torch.cat([rows, cols], dim=-1).reshape(grid.num_cells, -1)

    def image_features(self, images: Tensor) -> list[Tensor]:
        """(B, 6, 3, H, W) -> per FPN level, finest first, (B, 6, C, h_l, w_l)."""
        b, n = images.shape[:2]
        return [f.view(b, n, *f.shape[1:]) for f in self.backbone(images.flatten(0, 1))]

    def camera_reference_points(self, batch: CameraBatch) -> tuple[Tensor, Tensor]:
        """Pillar points of every cell in every camera: locations (B, 6, Q, D, 2), visible (B, 6, Q, D)."""
        return project_reference_points(
            self.pillars_ego, batch.image_from_ego().to(self.pillars_ego), batch.image_hw
        )

    def encode(
        self,
        batch: CameraBatch,
        prev_bev: Tensor | None = None,
        T_prev_ego_from_cur_ego: Tensor | None = None,
    ) -> BevEncoderOutput:
        """BEV features and the FPN features they were read from (for the image-token path).

        ``prev_bev`` (B, C, rows, cols) is the previous key frame's output (BEVFormer computes it without
        gradients); ``T_prev_ego_from_cur_ego`` (B, 4, 4) or (4, 4) from ``inputs.ego_motion``.
        """
        grid, c = self.config.grid, self.config.embed_dim
        b = batch.batch_size
        history = None
        if prev_bev is not None:
            if T_prev_ego_from_cur_ego is None:
                raise ValueError("prev_bev needs T_prev_ego_from_cur_ego to align it to the current frame")
            if tuple(prev_bev.shape) != (b, c, grid.rows, grid.cols):
                raise ValueError(
                    f"prev_bev must be ({b}, {c}, {grid.rows}, {grid.cols}), got {tuple(prev_bev.shape)}"
                )
            history = bev_to_queries(align_prev_bev(prev_bev, T_prev_ego_from_cur_ego, grid))  # (B, Q, C)
        image_features = self.image_features(batch.images)
        values = [
            f + self.camera_embed[None, :, :, None, None] + self.level_embed[lvl][None, None, :, None, None]
            for lvl, f in enumerate(image_features)
        ]  # per level (B, 6, C, h_l, w_l)
        ref_cam, visible = self.camera_reference_points(batch)
        depth_logits = anchor_weight = None
        finest = image_features[0]  # (B, 6, C, h_0, w_0)
        if self.depth_head is not None:
            depth_logits = self.depth_head(finest.flatten(0, 1)).view(
                b, finest.shape[1], -1, *finest.shape[-2:]
            )
            if self.config.depth_weighted_sca:
                ref_depth = reference_depths(self.pillars_ego, batch.image_from_ego().to(self.pillars_ego))
                anchor_weight = anchor_depth_weights(
                    depth_logits[:, :, : self.config.depth_bins], ref_cam, ref_depth, self.config.depth_range
                )  # (B, 6, Q, D)
        query_pos = self.positional_embedding()  # (Q, C)
        query = self.bev_queries[None].expand(b, -1, -1)  # (B, Q, C)
        if self.lift is not None and depth_logits is not None:
            bins = self.config.depth_bins
            cells = frustum_cells(
                batch.image_from_ego().to(query), batch.image_hw, tuple(finest.shape[-2:]),
                self.config.depth_range, bins, grid,
            )  # fmt: skip
            query = query + self.lift(
                finest,
                depth_logits[:, :, :bins].softmax(2),
                depth_logits[:, :, bins:].softmax(2),
                cells,
                grid,
            )
        for layer in self.layers:
            query = layer(query, query_pos, history, self.ref_2d, values, ref_cam, visible, anchor_weight)
        return BevEncoderOutput(
            bev=queries_to_bev(query, grid), image_features=image_features, depth_logits=depth_logits
        )

    def forward(
        self,
        batch: CameraBatch,
        prev_bev: Tensor | None = None,
        T_prev_ego_from_cur_ego: Tensor | None = None,
    ) -> Tensor:
        """-> bev (B, C, rows, cols)."""
        return self.encode(batch, prev_bev, T_prev_ego_from_cur_ego).bev

"""BEV feature map -> LLM tokens: the five token downsamplers of the paper's ablation (Table
"Ablation on BEV Token Downsampling") and InternVL's MLP projector {LayerNorm, Linear, GELU, Linear};
and :class:`TokenSource`, the choice between BEV tokens and image tokens that the projector reads, and
:class:`BevLayout`, how the BEV tokens are laid out in the prompt.

Tokens are the downsampled grid flattened row-major, so token ``i`` is cell ``(i // cols, i % cols)``
of the token grid, with the project's BEV orientation (row 0 = far front, col 0 = far left).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from model.data.geometry import VIEW_NAMES, BevGrid
from model.data.rig import rig_view_sectors

# The prompt's order of the view groups: clockwise from the front, as the cameras sit round the car.
_VIEW_ORDER = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_FRONT_LEFT",
)


class TokenSource(enum.Enum):
    """What the LLM reads about the scene."""

    BEV = "bev"  # the BEV grid through a downsampler (BEVLM)
    IMAGE = "image"  # the encoder's coarsest FPN level of the six cameras (the paper's I_UniAD tokens)


class BevLayout(enum.Enum):
    """Where each BEV token sits in the prompt. Tokens keep their grid order everywhere else (maps,
    knock-out masks, ``tokens_replaced``); only the prompt's order and its text labels differ."""

    RASTER = "raster"  # one block, row-major (token i at the block's i-th place)
    # Grouped by the nominal rig's view sector of the cell centre, each group after its view's name as
    # text ("front left:"), in the question's own words. A frozen LLM can then find the asked view by
    # matching words, as it would in text, instead of learning which sequence places lie front left.
    VIEWS = "views"


def view_groups(token_grid: BevGrid) -> list[tuple[str, np.ndarray]]:
    """(view name, row-major cell indices on ``token_grid``) for each view sector of the generated
    world's rig (nuScenes' mounting) that holds a cell centre, clockwise from the front. Every cell lies in
    exactly one group. A fixed rig, not each sample's calibration: the layout is part of the model."""
    sectors = rig_view_sectors()
    views = [VIEW_NAMES[camera] for camera in _VIEW_ORDER]
    groups = [(view, np.flatnonzero(sectors.sector_mask(token_grid, view).ravel())) for view in views]
    return [(view, cells) for view, cells in groups if cells.size]


class Downsample(enum.Enum):
    MAX_POOL = "max_pool"  # the paper's choice: no parameters, best language scores
    AVG_POOL = "avg_pool"
    CONCAT = "concat"  # pixel unshuffle: r*r neighbours stacked on channels (C -> C*r*r)
    CONV = "conv"  # one Conv2d(C, C, kernel=r, stride=r)
    DEPTHWISE_CONV = "depthwise_conv"  # Conv2d(C, C, kernel=r, stride=r, groups=C)


@dataclass(frozen=True)
class ProjectorConfig:
    downsample: Downsample = Downsample.MAX_POOL
    # Token grid fed to the LLM. The paper uses 50x50 = 2,500 tokens; 25x25 = 625 here because a
    # SmolLM2 forward+backward on 2 CPU cores costs ~12 s at 625 and ~45 s at 2,500.
    token_grid: tuple[int, int] = (25, 25)


class TokenDownsampler(nn.Module):
    """(B, C, H, W) BEV features -> (B, C_out, h, w) on the token grid."""

    def __init__(self, kind: Downsample, channels: int, bev_hw: tuple[int, int], token_grid: tuple[int, int]):
        super().__init__()
        self.kind = kind
        self.bev_hw = bev_hw
        self.token_grid = token_grid
        (H, W), (h, w) = bev_hw, token_grid
        if h > H or w > W:
            raise ValueError(f"token grid {token_grid} is larger than the BEV grid {bev_hw}")
        needs_integer_factor = kind in (Downsample.CONCAT, Downsample.CONV, Downsample.DEPTHWISE_CONV)
        if needs_integer_factor and (H % h or W % w or H // h != W // w):
            raise ValueError(
                f"{kind.value} needs the BEV grid {bev_hw} to be one integer factor "
                f"times the token grid {token_grid}"
            )
        self.factor = H // h
        self.out_channels = channels * self.factor**2 if kind is Downsample.CONCAT else channels
        r = self.factor
        if kind is Downsample.CONV:
            self.conv = nn.Conv2d(channels, channels, kernel_size=r, stride=r)
        elif kind is Downsample.DEPTHWISE_CONV:
            self.conv = nn.Conv2d(channels, channels, kernel_size=r, stride=r, groups=channels)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        if tuple(bev.shape[-2:]) != self.bev_hw:
            raise ValueError(
                f"BEV features have grid {tuple(bev.shape[-2:])}, the downsampler expects {self.bev_hw}"
            )
        if self.kind is Downsample.MAX_POOL:
            return F.adaptive_max_pool2d(bev, self.token_grid)
        if self.kind is Downsample.AVG_POOL:
            return F.adaptive_avg_pool2d(bev, self.token_grid)
        if self.kind is Downsample.CONCAT:
            return F.pixel_unshuffle(bev, self.factor)
        return self.conv(bev)

    @torch.no_grad()
    def cell_weights(self, bev: torch.Tensor) -> torch.Tensor:
        """How each BEV cell shares its token's value when a token-grid map is carried back to the BEV
        grid (:meth:`carry_back`), for one sample's BEV (1, C, H, W) -> (H, W) in [0, 1].

        Max pool: in proportion to how many of the C channels' maxima each cell won, relative to its
        window's top cell (a cell that won no channel told the LLM nothing; the top cell keeps the
        token's value, so a map's peak stays in its peak token's window). The other downsamplers mix
        all cells of a window: 1 everywhere."""
        (H, W) = self.bev_hw
        if tuple(bev.shape[-2:]) != (H, W) or bev.shape[0] != 1:
            raise ValueError(f"cell_weights needs one {H}x{W} BEV, got {tuple(bev.shape)}")
        if self.kind is not Downsample.MAX_POOL:
            return torch.ones(H, W)
        _, argmax = F.adaptive_max_pool2d(bev.float(), self.token_grid, return_indices=True)  # (1, C, h, w)
        votes = torch.bincount(argmax.flatten().cpu(), minlength=H * W).float().reshape(1, 1, H, W)
        # The window's top vote count, painted back over the window's cells (max pool, then nearest).
        top = F.interpolate(F.adaptive_max_pool2d(votes, self.token_grid), size=(H, W), mode="nearest")
        return (votes / top.clamp_min(1.0))[0, 0]

    def carry_back(self, token_map: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """A map on the token grid (h, w) -> the BEV grid (H, W): each cell takes its token's value times
        its :meth:`cell_weights`. The map gains the BEV grid's cells where the LLM read tokens of
        several cells each."""
        (H, W), (h, w) = self.bev_hw, self.token_grid
        if tuple(token_map.shape) != (h, w) or tuple(weights.shape) != (H, W):
            raise ValueError(
                f"carry_back needs a {h}x{w} map and {H}x{W} cell weights, got {tuple(token_map.shape)} "
                f"and {tuple(weights.shape)}"
            )
        spread = F.interpolate(token_map.float().cpu()[None, None], size=(H, W), mode="nearest")[0, 0]
        return spread * weights


class MlpProjector(nn.Module):
    """InternVL's projector: LayerNorm, Linear(in -> hidden), GELU, Linear(hidden -> hidden)."""

    def __init__(self, in_channels: int, llm_hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(in_channels)
        self.fc1 = nn.Linear(in_channels, llm_hidden)
        self.fc2 = nn.Linear(llm_hidden, llm_hidden)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:  # (B, N, C) -> (B, N, hidden)
        return self.fc2(F.gelu(self.fc1(self.norm(tokens))))


def grid_to_tokens(features: torch.Tensor) -> torch.Tensor:
    """(B, C, h, w) -> (B, h*w, C), row-major: token i is cell (i // w, i % w)."""
    return features.flatten(2).transpose(1, 2)


def tokens_replaced(
    tokens: torch.Tensor, token_mask: np.ndarray | torch.Tensor, fill: torch.Tensor
) -> torch.Tensor:
    """``tokens`` (1, N, hidden) with the ``token_mask`` (N,) ones taken from ``fill`` (1, 1 or N,
    hidden): part of the BEV replaced, as training's sector knock-out and swap and the sector test do."""
    if tokens.dim() != 3 or tokens.shape[1] != token_mask.shape[0]:
        raise ValueError(f"a mask of {token_mask.shape[0]} tokens does not fit tokens {tuple(tokens.shape)}")
    mask = torch.as_tensor(token_mask, dtype=torch.bool, device=tokens.device)[None, :, None]  # (1, N, 1)
    return torch.where(mask, fill, tokens)

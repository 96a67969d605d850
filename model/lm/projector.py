"""BEV feature map -> LLM tokens: the five token downsamplers of the paper's ablation (Table
"Ablation on BEV Token Downsampling") and InternVL's MLP projector {LayerNorm, Linear, GELU, Linear};
and :class:`TokenSource`, the choice between BEV tokens and image tokens that the projector reads.

Tokens are the downsampled grid flattened row-major, so token ``i`` is cell ``(i // cols, i % cols)``
of the token grid, with the project's BEV orientation (row 0 = far front, col 0 = far left).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


class TokenSource(enum.Enum):
    """What the LLM reads about the scene."""

    BEV = "bev"  # the BEV grid through a downsampler (BEVLM)
    IMAGE = "image"  # the encoder's coarsest FPN level of the six cameras (the paper's I_UniAD tokens)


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

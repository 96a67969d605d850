"""The paper's I_UniAD tokens: the encoder's own image features before BEV fusion, as LLM tokens.

The lowest-resolution FPN level of all six cameras (UniAD at 928x1600: 15x25 per camera, 2,250
tokens) plus a learned embedding per camera, so the LLM can tell views apart the way BEV tokens carry
position. Channels equal the BEV channels, so the same projector takes either token kind.

On a CPU the full level is too many tokens for the LLM (7x13 per camera = 546 at our 224x400 input), so
each camera's map can be pooled to a small grid first (``pool_hw``), which puts the comparison with the
BEV path at a near-equal token budget.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.data.sample import CAMERA_NAMES


@dataclass(frozen=True)
class ImageTokenConfig:
    # FPN channels = BEV channels (the encoder's embed_dim), so one projector serves both paths.
    channels: int = 128
    # Each camera's coarsest map adaptively max-pooled to (h, w) tokens (max, as the BEV path's
    # max_pool downsampler, the paper's choice there); None: every cell is a token (the paper).
    pool_hw: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.pool_hw is not None and min(self.pool_hw) < 1:
            raise ValueError(f"pool_hw must be positive, got {self.pool_hw}")


class ImageTokenizer(nn.Module):
    """``ImageTokenizer(config)(image_features) -> (B, 6*h*w, C)``.

    ``image_features`` is the encoder's per-level list (B, 6, C, h_l, w_l), finest first
    (``BevEncoderOutput.image_features``); the last, lowest-resolution level is used, pooled to
    ``pool_hw`` per camera when set. Token order: camera-major in ``CAMERA_NAMES`` order, then
    row-major within each camera's (h, w) map.
    """

    def __init__(self, config: ImageTokenConfig) -> None:
        super().__init__()
        self.config = config
        self.camera_embed = nn.Parameter(torch.randn(len(CAMERA_NAMES), config.channels) * 0.02)  # (6, C)

    def forward(self, image_features: list[Tensor]) -> Tensor:
        return self.level_tokens(image_features[-1])

    def level_tokens(self, coarsest: Tensor) -> Tensor:
        """(B, 6, C, h_f, w_f) coarsest FPN level -> (B, 6*h*w, C), (h, w) = ``pool_hw`` or (h_f, w_f)."""
        if (
            coarsest.dim() != 5
            or coarsest.shape[1] != len(CAMERA_NAMES)
            or coarsest.shape[2] != self.config.channels
        ):
            raise ValueError(
                f"expected (B, 6, {self.config.channels}, h, w) features, got {tuple(coarsest.shape)}"
            )
        b, n, c, h_f, w_f = coarsest.shape
        pool = self.config.pool_hw
        maps = coarsest
        if pool is not None:
            if pool[0] > h_f or pool[1] > w_f:
                raise ValueError(f"pool_hw {pool} is larger than the feature map {(h_f, w_f)}")
            maps = F.adaptive_max_pool2d(coarsest.flatten(0, 1), pool).unflatten(0, (b, n))  # (B, 6, C, h, w)
        h, w = maps.shape[3:]
        tokens = maps.flatten(3).transpose(2, 3)  # (B, 6, h*w, C)
        tokens = tokens + self.camera_embed[None, :, None, :]
        return tokens.reshape(b, n * h * w, c)

    def token_grid(self, image_features: list[Tensor]) -> tuple[int, int, int]:
        """(cameras, h, w) of the token sequence, to fold attention back onto the six images."""
        _, n, _, h, w = image_features[-1].shape
        return (n, *self.config.pool_hw) if self.config.pool_hw is not None else (n, h, w)

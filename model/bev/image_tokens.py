"""The paper's I_UniAD tokens: the encoder's own image features before BEV fusion, as LLM tokens.

The lowest-resolution FPN level of all six cameras (UniAD at 928x1600: 15x25 per camera, 2,250
tokens) plus a learned embedding per camera, so the LLM can tell views apart the way BEV tokens carry
position. Channels equal the BEV channels, so the same projector takes either token kind.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from model.data.sample import CAMERA_NAMES


@dataclass(frozen=True)
class ImageTokenConfig:
    # FPN channels = BEV channels (the encoder's embed_dim), so one projector serves both paths.
    channels: int = 128


class ImageTokenizer(nn.Module):
    """``ImageTokenizer(config)(image_features) -> (B, 6*h*w, C)``.

    ``image_features`` is the encoder's per-level list (B, 6, C, h_l, w_l), finest first
    (``BevEncoderOutput.image_features``); the last, lowest-resolution level is used. Token order:
    camera-major in ``CAMERA_NAMES`` order, then row-major within each camera's (h, w) map.
    """

    def __init__(self, config: ImageTokenConfig) -> None:
        super().__init__()
        self.config = config
        self.camera_embed = nn.Parameter(torch.randn(len(CAMERA_NAMES), config.channels) * 0.02)  # (6, C)

    def forward(self, image_features: list[Tensor]) -> Tensor:
        coarsest = image_features[-1]  # (B, 6, C, h, w)
        b, n, c, h, w = coarsest.shape
        if n != len(CAMERA_NAMES) or c != self.config.channels:
            raise ValueError(
                f"expected (B, 6, {self.config.channels}, h, w) features, got {tuple(coarsest.shape)}"
            )
        tokens = coarsest.flatten(3).transpose(2, 3)  # (B, 6, h*w, C)
        tokens = tokens + self.camera_embed[None, :, None, :]
        return tokens.reshape(b, n * h * w, c)

    @staticmethod
    def token_grid(image_features: list[Tensor]) -> tuple[int, int, int]:
        """(cameras, h, w) of the token sequence, to fold attention back onto the six images."""
        _, n, _, h, w = image_features[-1].shape
        return n, h, w

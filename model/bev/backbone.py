"""A small ResNet-style image backbone and an FPN neck, written here because torchvision does not import
beside this machine's torch build. ResNet's layout: a stride-4 stem, then four stages of BasicBlocks at
strides 4, 8, 16, 32; the FPN fuses the chosen stages top-down and can add stride-2 extra levels."""

from __future__ import annotations

from dataclasses import dataclass

import torch.nn.functional as F
from torch import Tensor, nn

STAGE_STRIDES = (4, 8, 16, 32)


@dataclass(frozen=True)
class BackboneConfig:
    # Stem width. ResNet-18/34/101 use 64; 32 keeps the six-camera forward cheap on 2 CPU cores.
    stem_channels: int = 32
    # Output channels of the four stages (strides 4, 8, 16, 32). ResNet-18/34: (64, 128, 256, 512).
    stage_channels: tuple[int, int, int, int] = (32, 64, 128, 256)
    # BasicBlocks per stage. ResNet-18: (2, 2, 2, 2), ResNet-34: (3, 4, 6, 3). One each is enough to
    # train from scratch on a few hundred generated samples.
    stage_blocks: tuple[int, int, int, int] = (1, 1, 1, 1)
    # Stages (0..3 = strides 4..32) the FPN reads. BEVFormer-tiny reads only C5; UniAD reads C3..C5 and
    # adds one extra level. Two levels give the deformable attention a fine and a coarse scale.
    fpn_stages: tuple[int, ...] = (2, 3)
    # FPN output channels. Equal to the BEV width so image features feed the cross-attention and the
    # image-token path without another projection (BEVFormer: 256 = its BEV width).
    fpn_channels: int = 128
    # Extra stride-2 levels on top of the last FPN output (UniAD: 1, giving its 15x25 map at 928x1600).
    fpn_extra_levels: int = 0
    # GroupNorm groups. GroupNorm, not BatchNorm: a batch here is the six images of one or two samples,
    # too few and too correlated for batch statistics, and GroupNorm behaves the same in train and eval.
    norm_groups: int = 8

    def __post_init__(self) -> None:
        if len(self.stage_channels) != 4 or len(self.stage_blocks) != 4:
            raise ValueError("stage_channels and stage_blocks need one entry per stage (4)")
        if not self.fpn_stages or list(self.fpn_stages) != sorted(set(self.fpn_stages)):
            raise ValueError(f"fpn_stages must be increasing stage indices, got {self.fpn_stages}")
        if not all(0 <= s < 4 for s in self.fpn_stages):
            raise ValueError(f"fpn_stages must be in 0..3, got {self.fpn_stages}")
        widths = (self.stem_channels, *self.stage_channels, self.fpn_channels)
        if any(c % self.norm_groups for c in widths):
            raise ValueError(f"every width {widths} must be divisible by norm_groups={self.norm_groups}")

    @property
    def num_levels(self) -> int:
        """Number of feature maps the neck returns."""
        return len(self.fpn_stages) + self.fpn_extra_levels

    @property
    def level_strides(self) -> tuple[int, ...]:
        """Stride of each returned level, finest first."""
        base = tuple(STAGE_STRIDES[s] for s in self.fpn_stages)
        return base + tuple(base[-1] * 2 ** (i + 1) for i in range(self.fpn_extra_levels))

    def level_hw(self, image_hw: tuple[int, int]) -> tuple[tuple[int, int], ...]:
        """(h, w) of each returned level for (H, W) input images, finest first. Every stride-2 layer
        (the 7x7 stem conv, the 3x3 max pool and convs, all padded) maps a side n to ceil(n / 2)."""
        out = []
        for stride in self.level_strides:
            h, w = image_hw
            for _ in range(stride.bit_length() - 1):  # log2(stride) halvings
                h, w = -(-h // 2), -(-w // 2)
            out.append((h, w))
        return tuple(out)


class BasicBlock(nn.Module):
    """ResNet's two-conv residual block; a 1x1 projection on the shortcut when the shape changes."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, groups: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.norm1 = nn.GroupNorm(groups, out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.norm2 = nn.GroupNorm(groups, out_channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
                nn.GroupNorm(groups, out_channels),
            )

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm1(self.conv1(x)))  # (N, C_out, h, w)
        y = self.norm2(self.conv2(y))
        return F.relu(y + self.shortcut(x))


class ImageBackbone(nn.Module):
    """``ImageBackbone(config)(images (N, 3, H, W))`` -> per level ``(N, fpn_channels, H/s, W/s)``."""

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__()
        self.config = config
        g = config.norm_groups
        self.stem = nn.Sequential(
            nn.Conv2d(3, config.stem_channels, 7, 2, 3, bias=False),
            nn.GroupNorm(g, config.stem_channels),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        stages = []
        in_ch = config.stem_channels
        for i, (out_ch, blocks) in enumerate(zip(config.stage_channels, config.stage_blocks, strict=True)):
            stride = 1 if i == 0 else 2  # the stem already reached stride 4
            layers = [BasicBlock(in_ch, out_ch, stride, g)]
            layers += [BasicBlock(out_ch, out_ch, 1, g) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*layers))
            in_ch = out_ch
        # Stages above the last one the FPN reads would be computed for nothing.
        self.stages = nn.ModuleList(stages[: config.fpn_stages[-1] + 1])
        c = config.fpn_channels
        self.lateral = nn.ModuleList(nn.Conv2d(config.stage_channels[s], c, 1) for s in config.fpn_stages)
        self.smooth = nn.ModuleList(nn.Conv2d(c, c, 3, 1, 1) for _ in config.fpn_stages)
        self.extra = nn.ModuleList(nn.Conv2d(c, c, 3, 2, 1) for _ in range(config.fpn_extra_levels))

    def forward(self, images: Tensor) -> list[Tensor]:
        x = self.stem(images)  # (N, stem_channels, H/4, W/4)
        stage_out = []
        for stage in self.stages:
            x = stage(x)
            stage_out.append(x)  # (N, stage_channels[i], H/4/2^i, W/4/2^i)
        laterals = [conv(stage_out[s]) for conv, s in zip(self.lateral, self.config.fpn_stages, strict=True)]
        # Top-down: each coarser map, upsampled to the finer one's size (odd sizes included), is added in.
        for i in range(len(laterals) - 1, 0, -1):
            laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:])
        outs = [conv(lat) for conv, lat in zip(self.smooth, laterals, strict=True)]  # (N, C, h_l, w_l)
        for conv in self.extra:
            outs.append(conv(outs[-1]))  # mmdet's add_extra_convs='on_output'
        return outs

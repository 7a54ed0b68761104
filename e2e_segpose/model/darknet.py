"""Darknet encoders: Darknet-53 of YOLOv3 and a small member of the same family.

An encoder is a 3x3 stem followed by five stages; each stage halves the resolution with a
3x3 stride-2 unit and then applies residual blocks. The outputs of the last three stages
(strides 8, 16 and 32) feed the decoder streams.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace

import torch
from torch import nn

from e2e_segpose.model.blocks import ConvUnit, DarknetBlock, ResidualBlock, blocks_of

__all__ = ["EncoderSpec", "ENCODERS", "DarknetStage", "DarknetEncoder"]


@dataclass(frozen=True)
class EncoderSpec:
    """Widths and depths of a Darknet encoder.

    Attributes:
        stem: output channels of the full-resolution 3x3 stem unit.
        widths: output channels of the five stages (strides 2, 4, 8, 16, 32).
        blocks: residual blocks per stage.
    """

    stem: int
    widths: tuple[int, int, int, int, int]
    blocks: tuple[int, int, int, int, int]


# Darknet-53 at a quarter of its widths with 7 residual blocks instead of 23, for CPU training.
_TINY = EncoderSpec(stem=8, widths=(16, 32, 64, 128, 256), blocks=(1, 1, 2, 2, 1))

ENCODERS: dict[str, EncoderSpec] = {
    # Darknet-53 (YOLOv3), the encoder of the authors' arch-LINEMOD.cfg / arch-YCB.cfg.
    "darknet53": EncoderSpec(stem=32, widths=(64, 128, 256, 512, 1024), blocks=(1, 2, 8, 8, 4)),
    "tiny": _TINY,
    # tiny with 4 residual blocks instead of 2 at stride 8, the resolution of the output grid.
    "tiny-deep8": replace(_TINY, blocks=(1, 1, 4, 2, 1)),
}
"""The Darknet encoders (:data:`e2e_segpose.model.network.BACKBONE_SPECS` pairs them with decoder widths)."""


class DarknetStage(nn.Module):
    """Stride-2 3x3 unit then ``num_blocks`` residual blocks: ``(B, C_in, H, W) -> (B, C, H/2, W/2)``."""

    def __init__(self, in_channels: int, channels: int, num_blocks: int) -> None:
        super().__init__()
        self.down = ConvUnit(in_channels, channels, 3, stride=2)
        self.blocks = nn.Sequential(*(ResidualBlock(channels) for _ in range(num_blocks)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(self.down(x))

    def darknet_blocks(self) -> Iterator[DarknetBlock]:
        yield from blocks_of(self.down, self.blocks)


class DarknetEncoder(nn.Module):
    """Darknet encoder: ``(B, 3, H, W)`` to features at strides 8, 16 and 32.

    Attributes:
        feature_channels: channels ``(C8, C16, C32)`` of the three returned features.
    """

    def __init__(self, spec: EncoderSpec) -> None:
        super().__init__()
        self.stem = ConvUnit(3, spec.stem, 3)
        stages = []
        channels = spec.stem
        for width, num_blocks in zip(spec.widths, spec.blocks):
            stages.append(DarknetStage(channels, width, num_blocks))
            channels = width
        self.stages = nn.ModuleList(stages)
        self.feature_channels: tuple[int, int, int] = spec.widths[2], spec.widths[3], spec.widths[4]

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Features ``(B, C8, H/8, W/8)``, ``(B, C16, H/16, W/16)``, ``(B, C32, H/32, W/32)``."""
        x = self.stem(images)
        features = []
        for stage in self.stages:
            x = stage(x)
            features.append(x)
        return features[2], features[3], features[4]

    def darknet_blocks(self) -> Iterator[DarknetBlock]:
        yield from blocks_of(self.stem, *self.stages)

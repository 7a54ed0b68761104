"""Darknet building blocks: conv-BN-leaky units, residual blocks and YOLOv3-style conv sets.

Every learned layer of the network is a :class:`ConvUnit`, the PyTorch form of one Darknet
``[convolutional]`` or ``[deconvolutional]`` block. Modules built from units describe themselves
in Darknet cfg terms through ``darknet_blocks()``: the sequence of units and of the
parameter-free blocks (``"shortcut"``, ``"route"``, ``"outlayer"``) that the authors' cfg file
lists for them. That sequence is what maps the authors' checkpoint keys onto this network.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Union

import torch
from torch import nn

__all__ = ["LEAKY_SLOPE", "ConvUnit", "ResidualBlock", "DarknetBlock", "conv_set", "blocks_of"]

LEAKY_SLOPE = 0.1
"""Negative slope of Darknet's leaky ReLU."""

DarknetBlock = Union["ConvUnit", str]
"""One Darknet cfg block: a learned unit, or the name of a parameter-free block."""


class ConvUnit(nn.Module):
    """Convolution (or 2x2 stride-2 transposed convolution), optional BN, optional leaky ReLU.

    Maps ``(B, C_in, H, W)`` to ``(B, C_out, H / stride, W / stride)`` (``H * stride`` when
    transposed). With batch norm the convolution has no bias, as in Darknet; padding is
    ``kernel_size // 2`` (Darknet's ``pad=1``) for convolutions and 0 for transposed ones.

    Attributes:
        conv: the ``nn.Conv2d`` or ``nn.ConvTranspose2d``.
        bn: ``nn.BatchNorm2d`` or ``nn.Identity``.
        act: ``nn.LeakyReLU(0.1)`` or ``nn.Identity``.
        transposed: whether ``conv`` is a transposed convolution.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 1,
        stride: int = 1,
        *,
        transposed: bool = False,
        batch_norm: bool = True,
        activation: bool = True,
    ) -> None:
        super().__init__()
        self.transposed = transposed
        if transposed:
            self.conv: nn.Module = nn.ConvTranspose2d(
                in_channels, out_channels, kernel_size, stride, padding=0, bias=not batch_norm
            )
        else:
            self.conv = nn.Conv2d(
                in_channels, out_channels, kernel_size, stride, padding=kernel_size // 2, bias=not batch_norm
            )
        self.bn = nn.BatchNorm2d(out_channels) if batch_norm else nn.Identity()
        self.act = nn.LeakyReLU(LEAKY_SLOPE, inplace=True) if activation else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))

    def darknet_blocks(self) -> Iterator[DarknetBlock]:
        yield self


class ResidualBlock(nn.Module):
    """Darknet-53 residual block: 1x1 conv to ``C/2``, 3x3 conv back to ``C``, plus the input.

    ``(B, C, H, W) -> (B, C, H, W)``.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.reduce = ConvUnit(channels, channels // 2, 1)
        self.expand = ConvUnit(channels // 2, channels, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.expand(self.reduce(x))

    def darknet_blocks(self) -> Iterator[DarknetBlock]:
        yield self.reduce
        yield self.expand
        yield "shortcut"


def conv_set(in_channels: int, width: int, count: int) -> nn.Sequential:
    """YOLOv3-style stack of ``count`` units alternating 1x1 (``width``) and 3x3 (``2 * width``).

    ``(B, in_channels, H, W) -> (B, width or 2 * width, H, W)`` (``width`` when ``count`` is odd).
    """
    units = []
    channels = in_channels
    for i in range(count):
        out, kernel = (width, 1) if i % 2 == 0 else (2 * width, 3)
        units.append(ConvUnit(channels, out, kernel))
        channels = out
    return nn.Sequential(*units)


def blocks_of(*modules: nn.Module) -> Iterator[DarknetBlock]:
    """The Darknet blocks of ``modules`` in order; a ``nn.Sequential`` contributes its children's."""
    for module in modules:
        children = module.children() if isinstance(module, nn.Sequential) else (module,)
        for child in children:
            yield from child.darknet_blocks()  # type: ignore[operator]

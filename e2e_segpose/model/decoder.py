"""The decoder stream: two 2x2 stride-2 upsamplings with encoder skips, down to stride 8.

Layout (channel counts for Darknet-53, ``C8, C16, C32 = 256, 512, 1024``), as in the authors'
``arch-LINEMOD.cfg``::

    f32 ─ conv set (5 units, width C32/2) ─ 1x1 to C32/4 ─ deconv 2x2/2 ─┐ concat f16
        ─ conv set (5 units, width C16/2) ─ 1x1 to C16/4 ─ deconv 2x2/2 ─┐ concat f8
        ─ conv set (6 units, width C8/2) ─ 1x1 linear conv with bias to the output channels

The segmentation and regression streams are two instances with different output widths. The
last conv set, on the output grid, may be given another width (``head_width``; the
``tiny-wide`` backbone doubles it).
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import nn

from e2e_segpose.model.blocks import ConvUnit, DarknetBlock, blocks_of, conv_set

__all__ = ["UpBlock", "DecoderStream"]


class UpBlock(nn.Module):
    """Conv set, 1x1 reduction, 2x2 stride-2 transposed conv, concatenation with a skip feature.

    ``x (B, C_in, H, W)``, ``skip (B, C_skip, 2H, 2W)`` -> ``(B, width/2 + C_skip, 2H, 2W)``
    (upsampled channels first, as Darknet's ``route -1, skip``).
    """

    def __init__(self, in_channels: int, skip_channels: int, width: int) -> None:
        super().__init__()
        self.convs = conv_set(in_channels, width, 5)
        self.reduce = ConvUnit(width, width // 2, 1)
        self.up = ConvUnit(width // 2, width // 2, 2, stride=2, transposed=True)
        self.out_channels = width // 2 + skip_channels

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.up(self.reduce(self.convs(x))), skip], dim=1)

    def darknet_blocks(self) -> Iterator[DarknetBlock]:
        yield from blocks_of(self.convs, self.reduce, self.up)
        yield "route"


class DecoderStream(nn.Module):
    """One decoder stream: encoder features at strides 8, 16, 32 -> ``(B, out_channels, H/8, W/8)``.

    Args:
        feature_channels: ``(C8, C16, C32)``, the encoder's.
        out_channels: channels of the prediction.
        head_width: width of the 1x1 units of the last conv set (its 3x3 units have twice as
            many channels); ``None`` for Darknet's ``C8 / 2``.

    Attributes:
        out: the final linear 1x1 unit (with bias, no BN), the stream's prediction head.
    """

    def __init__(
        self, feature_channels: tuple[int, int, int], out_channels: int, head_width: int | None = None
    ) -> None:
        super().__init__()
        c8, c16, c32 = feature_channels
        head_width = c8 // 2 if head_width is None else head_width
        self.up32 = UpBlock(c32, c16, c32 // 2)
        self.up16 = UpBlock(self.up32.out_channels, c8, c16 // 2)
        self.convs = conv_set(self.up16.out_channels, head_width, 6)
        self.out = ConvUnit(2 * head_width, out_channels, 1, batch_norm=False, activation=False)

    @property
    def hidden_channels(self) -> int:
        """Channels of :meth:`hidden`, the input of :attr:`out`."""
        return int(self.out.conv.in_channels)

    def hidden(self, f8: torch.Tensor, f16: torch.Tensor, f32: torch.Tensor) -> torch.Tensor:
        """The last conv set's features ``(B, hidden_channels, H/8, W/8)``, before :attr:`out`.

        ``f8 (B, C8, H/8, W/8)``, ``f16 (B, C16, H/16, W/16)``, ``f32 (B, C32, H/32, W/32)``.
        """
        return self.convs(self.up16(self.up32(f32, f16), f8))

    def forward(self, f8: torch.Tensor, f16: torch.Tensor, f32: torch.Tensor) -> torch.Tensor:
        """``(B, out_channels, H/8, W/8)`` from the features of :meth:`hidden`."""
        return self.out(self.hidden(f8, f16, f32))

    def darknet_blocks(self) -> Iterator[DarknetBlock]:
        yield from blocks_of(self.up32, self.up16, self.convs, self.out)
        yield "outlayer"

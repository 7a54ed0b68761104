"""Inference copies of a network: batch norm folded into the convolutions, ``channels_last``, no gradients.

:func:`inference_copy` replaces every :class:`ConvUnit` of a deep copy by an
:class:`InferenceConv`: the eval-mode batch norm ``gamma (z - mean) / sqrt(var + eps) + beta`` of
``z = W * x + b`` is one convolution with weight ``W gamma / sqrt(var + eps)`` (per output channel)
and bias ``(b - mean) gamma / sqrt(var + eps) + beta``. The original network, and its training
path with plain batch norm, are left untouched.

On the CPU in float32 an :class:`InferenceConv` runs as one oneDNN primitive with the bias and the
leaky ReLU fused in, except 3x3 stride-1 convolutions of at least ``WINOGRAD_MIN_CHANNELS`` input
channels on maps of at least ``WINOGRAD_MIN_PIXELS`` cells: those run as Winograd F(4x4, 3x3) or
F(2x2, 3x3) (:mod:`e2e_segpose.model.winograd`), whose transformed weights the copy holds besides
the folded ones (16/9 of a filter's size for F(2x2, 3x3), 4 times for F(4x4, 3x3)). Elsewhere (CUDA,
other dtypes) it is ``F.conv2d`` and an in-place leaky ReLU. ``tests/benchmarks/test_bench_network.py``
measures each step against the authors' layer-by-layer forward.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from e2e_segpose.model.blocks import LEAKY_SLOPE, ConvUnit
from e2e_segpose.model.winograd import winograd_conv3x3, winograd_weight

__all__ = [
    "WINOGRAD_MIN_CHANNELS",
    "WINOGRAD_LARGE_TILE_MAX_CHANNELS",
    "WINOGRAD_MIN_PIXELS",
    "fold_batchnorm",
    "InferenceConv",
    "inference_copy",
]

WINOGRAD_MIN_CHANNELS = 64
"""Below this many input channels the Winograd transforms cost more than the multiplications they save."""

WINOGRAD_LARGE_TILE_MAX_CHANNELS = 256
"""Up to this many input channels F(4x4, 3x3); above, F(2x2, 3x3), whose transformed weights are
16/9 of the filters' size instead of 4x (75 MB for 512 -> 1024 channels, read at every call)."""

WINOGRAD_MIN_PIXELS = 16 * 16
"""Below this many cells per map the fixed cost of the Winograd steps outweighs the saving."""


def fold_batchnorm(unit: ConvUnit) -> tuple[torch.Tensor, torch.Tensor]:
    """The weight and bias of ``unit``'s convolution with its eval-mode batch norm folded in.

    Returns:
        ``weight`` shaped as ``unit.conv.weight`` (``(O, C, k, k)``, or ``(C, O, k, k)`` when
        transposed) and ``bias (O,)``, detached, in the weight's dtype (the per-channel scale and
        bias computed in float64).
    """
    if not isinstance(unit, ConvUnit):
        raise ValueError(f"unit must be a ConvUnit, got {type(unit).__name__}")
    weight = unit.conv.weight.detach()
    out_channels = weight.shape[1] if unit.transposed else weight.shape[0]
    bias = unit.conv.bias.detach().double() if unit.conv.bias is not None else weight.new_zeros(out_channels).double()
    bn = unit.bn
    if isinstance(bn, nn.BatchNorm2d):
        scale = bn.weight.detach().double() / torch.sqrt(bn.running_var.double() + bn.eps)
        weight = weight * scale.to(weight.dtype).view((1, -1, 1, 1) if unit.transposed else (-1, 1, 1, 1))
        bias = (bias - bn.running_mean.double()) * scale + bn.bias.detach().double()
    else:
        weight = weight.clone()
    return weight, bias.to(weight.dtype)


def _fast_cpu(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether oneDNN's fused float32 kernels apply: CPU float32 tensors, oneDNN available and enabled."""
    return (
        x.device.type == "cpu"
        and x.dtype == weight.dtype == torch.float32
        and torch.backends.mkldnn.is_available()
        and torch.backends.mkldnn.enabled
    )


class InferenceConv(nn.Module):
    """A :class:`ConvUnit` for inference: ``(B, C_in, H, W) -> (B, C_out, H', W')`` as the unit in eval mode.

    Holds the folded weight (``channels_last``) and bias as buffers and, with ``winograd`` on a
    CPU unit that qualifies, the Winograd transform of the weight (a non-persistent buffer: 4x the
    weight's size for F(4x4, 3x3), 16/9 for F(2x2, 3x3)). It has no training mode: train the
    original network.

    Attributes:
        transposed, stride, padding: the unit's convolution's.
        leaky: whether the leaky ReLU follows.
    """

    weight: torch.Tensor
    bias: torch.Tensor
    winograd: torch.Tensor | None

    def __init__(self, unit: ConvUnit, *, winograd: bool = True) -> None:
        super().__init__()
        weight, bias = fold_batchnorm(unit)
        conv = unit.conv
        self.transposed = unit.transposed
        self.stride: tuple[int, int] = tuple(conv.stride)  # type: ignore[assignment]
        self.padding: tuple[int, int] = tuple(conv.padding)  # type: ignore[assignment]
        self.leaky = isinstance(unit.act, nn.LeakyReLU)
        self.register_buffer("weight", weight.contiguous(memory_format=torch.channels_last))
        self.register_buffer("bias", bias)
        winograd = (
            winograd
            and not self.transposed
            and tuple(weight.shape[2:]) == (3, 3)
            and self.stride == (1, 1)
            and self.padding == (1, 1)
            and weight.shape[1] >= WINOGRAD_MIN_CHANNELS
            and weight.device.type == "cpu"
        )
        tile = 4 if weight.shape[1] <= WINOGRAD_LARGE_TILE_MAX_CHANNELS else 2
        self.register_buffer("winograd", winograd_weight(weight, tile) if winograd else None, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.transposed:
            y = F.conv_transpose2d(x, self.weight, self.bias, self.stride)
        elif not _fast_cpu(x, self.weight):
            y = F.conv2d(x, self.weight, self.bias, self.stride, self.padding)
        elif self.winograd is not None and x.shape[-2] * x.shape[-1] >= WINOGRAD_MIN_PIXELS:
            return winograd_conv3x3(x, self.winograd, self.bias, LEAKY_SLOPE if self.leaky else None)
        else:  # one oneDNN primitive: convolution, bias and leaky ReLU
            unary, scalars = ("leaky_relu", [LEAKY_SLOPE]) if self.leaky else ("none", [])
            return torch.ops.mkldnn._convolution_pointwise(
                x, self.weight, self.bias, list(self.padding), list(self.stride), [1, 1], 1, unary, scalars, None
            )
        return F.leaky_relu_(y, LEAKY_SLOPE) if self.leaky else y

    def extra_repr(self) -> str:
        first, second = self.weight.shape[:2]
        in_channels, out_channels = (first, second) if self.transposed else (second, first)
        parts = [f"{in_channels}, {out_channels}, kernel_size={self.weight.shape[-1]}, stride={self.stride[0]}"]
        parts += ["transposed"] * self.transposed + ["leaky"] * self.leaky
        if self.winograd is not None:
            tile = round(self.winograd.shape[0] ** 0.5) - 2
            parts.append(f"winograd=F({tile}x{tile}, 3x3)")
        return ", ".join(parts)

    def train(self, mode: bool = True) -> InferenceConv:
        if mode:
            raise RuntimeError("an inference copy has its batch norm folded and cannot train: train the original")
        return super().train(False)


def inference_copy(network: nn.Module, *, winograd: bool = True) -> nn.Module:
    """A deep copy of ``network`` in eval mode with every :class:`ConvUnit` an :class:`InferenceConv`.

    The copy computes what ``network.eval()`` computes to 1e-4 in float32
    (``tests/model/test_inference.py``), holds no parameters that require gradients, and keeps its
    activations in ``channels_last``. ``winograd=False`` keeps the transformed weights out (less
    memory, slower 3x3 convolutions).
    """
    if not isinstance(network, nn.Module):
        raise ValueError(f"network must be a torch.nn.Module, got {type(network).__name__}")
    result = copy.deepcopy(network).eval()
    for module in list(result.modules()):
        for name, child in module.named_children():
            if isinstance(child, ConvUnit):
                setattr(module, name, InferenceConv(child, winograd=winograd))
    return result.requires_grad_(False)

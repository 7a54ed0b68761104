"""``SegPoseNet``: the two-stream segmentation-driven pose network of Hu et al. (CVPR 2019).

A Darknet encoder shared by two decoder streams. The segmentation stream predicts, per cell
of the stride-8 grid, logits over ``num_objects + 1`` classes (0 = background); the
regression stream predicts ``3 N`` channels in the authors' order: ``N`` confidence logits,
``N`` x offsets, ``N`` y offsets (offsets from the cell centre, in the paper's [0, 10] units).

Optionally (``pnp_weights=True``, the end-to-end mode's weight head) a 1x1 unit on the regression
stream's last features predicts ``2 N + 1`` more channels per cell: a log-weight per keypoint and
axis for the weighted PnP, added to the log of the (detached) confidence, and a log-scale, the
concentration of the pose distribution (:mod:`e2e_segpose.wpnp`, ``docs/pnp.md``). It starts at
zero, so a network given the head computes what it computed without it; without the head the
network, its checkpoints and the authors' load and run as the paper's.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import nn

from e2e_segpose.model.blocks import ConvUnit, DarknetBlock
from e2e_segpose.model.darknet import ENCODERS, DarknetEncoder, EncoderSpec
from e2e_segpose.model.decoder import DecoderStream
from e2e_segpose.model.inference import inference_copy
from e2e_segpose.model.output import SegPoseOutput
from e2e_segpose.recipe import check_count

__all__ = [
    "SegPoseNet",
    "BackboneSpec",
    "BACKBONE_SPECS",
    "OUTPUT_STRIDE",
    "INPUT_MULTIPLE",
    "SEG_FOREGROUND_PRIOR",
    "split_regression",
]

OUTPUT_STRIDE = 8
"""Input pixels per grid cell."""

INPUT_MULTIPLE = 32
"""Input height and width must be multiples of this (the encoder's total stride)."""

SEG_FOREGROUND_PRIOR = 0.01
"""Initial total foreground probability of the segmentation head (the focal-loss prior of Lin et al.)."""

_HEAD_INIT_STD = 0.01


@dataclass(frozen=True)
class BackboneSpec:
    """What a ``SegPoseNet(backbone=...)`` name builds.

    Attributes:
        encoder: the encoder's widths and depths.
        head_width: width of the 1x1 units of the decoders' last conv set, on the output grid
            (:class:`~e2e_segpose.model.decoder.DecoderStream`); ``None`` for Darknet's ``C8 / 2``.
    """

    encoder: EncoderSpec
    head_width: int | None = None


BACKBONE_SPECS: dict[str, BackboneSpec] = {
    "darknet53": BackboneSpec(ENCODERS["darknet53"]),
    "tiny": BackboneSpec(ENCODERS["tiny"]),
    # tiny with the decoders' last conv set twice as wide (64 / 128 channels for 32 / 64): where
    # the corners are decided (docs/training.md, "Capacity where the corners are decided", has its
    # keypoints; tests/benchmarks/test_bench_train.py times its step).
    "tiny-wide": BackboneSpec(ENCODERS["tiny"], head_width=64),
    # tiny-wide with 4 residual blocks at stride 8 in the encoder (the same section and benchmark);
    # the demo network.
    "tiny-wide-deep8": BackboneSpec(ENCODERS["tiny-deep8"], head_width=64),
}
"""The backbones ``SegPoseNet(backbone=...)`` accepts."""


def split_regression(reg: torch.Tensor, num_keypoints: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Split raw regression channels into confidence logits and offsets.

    Args:
        reg: ``(B, 3N, S_h, S_w)`` in the authors' order (N confidences, N x, N y).
        num_keypoints: ``N``.

    Returns:
        ``conf_logits (B, N, S_h, S_w)`` and ``kp_offsets (B, N, 2, S_h, S_w)`` (x, y).
    """
    conf_logits = reg[:, :num_keypoints]
    kp_offsets = reg[:, num_keypoints:].unflatten(1, (2, num_keypoints)).transpose(1, 2).contiguous()
    return conf_logits, kp_offsets


class SegPoseNet(nn.Module):
    """Two-stream network: images ``(B, 3, H, W)`` in [0, 1] RGB -> :class:`SegPoseOutput`.

    ``H`` and ``W`` must be multiples of 32; the output grid is ``(H / 8, W / 8)``. The model
    does not resize or normalise (the paper feeds RGB in [0, 1], no mean/std).

    Args:
        num_objects: ``K``, number of object classes (the segmentation has ``K + 1`` channels).
        num_keypoints: ``N``, keypoints per object (8 bounding-box corners in the paper).
        backbone: ``"darknet53"`` (the authors' network, 71.3 M parameters for 8 objects) or
            ``"tiny"`` (same family, 2.9 M parameters, for CPU training), ``"tiny-wide"`` (``tiny``
            with the decoders' last conv set twice as wide, 3.2 M parameters) or
            ``"tiny-wide-deep8"`` (``tiny-wide`` with 4 residual blocks at stride 8, 3.3 M).
        pnp_weights: add the weight head (module docstring; :meth:`add_pnp_weight_head`).

    Attributes:
        num_objects, num_keypoints, backbone, pnp_weights: the constructor arguments.
        encoder: the shared :class:`DarknetEncoder`.
        seg_stream, reg_stream: the two :class:`DecoderStream` s.
        pnp_weight_head: the weight head's linear 1x1 unit, ``2 N + 1`` channels (``None`` without it).
    """

    def __init__(
        self, num_objects: int, num_keypoints: int = 8, backbone: str = "darknet53", pnp_weights: bool = False
    ) -> None:
        super().__init__()
        self.num_objects = check_count("num_objects", num_objects)
        self.num_keypoints = check_count("num_keypoints", num_keypoints)
        if backbone not in BACKBONE_SPECS:
            raise ValueError(f"backbone must be one of {sorted(BACKBONE_SPECS)}, got {backbone!r}")
        self.backbone = backbone
        spec = BACKBONE_SPECS[backbone]
        self.encoder = DarknetEncoder(spec.encoder)
        self.seg_stream = DecoderStream(self.encoder.feature_channels, num_objects + 1, spec.head_width)
        self.reg_stream = DecoderStream(self.encoder.feature_channels, 3 * num_keypoints, spec.head_width)
        self._init_heads()
        if not isinstance(pnp_weights, bool):
            raise ValueError(f"pnp_weights must be a bool, got {pnp_weights!r}")
        self.pnp_weight_head: ConvUnit | None = None
        if pnp_weights:
            self.add_pnp_weight_head()

    @property
    def pnp_weights(self) -> bool:
        """Whether the network has the weight head."""
        return self.pnp_weight_head is not None

    @property
    def architecture(self) -> dict[str, int | str | bool]:
        """``{"num_objects", "num_keypoints", "backbone"}`` (and ``"pnp_weights": True`` with the
        weight head): what rebuilds this network."""
        arch: dict[str, int | str | bool] = {
            "num_objects": self.num_objects,
            "num_keypoints": self.num_keypoints,
            "backbone": self.backbone,
        }
        if self.pnp_weights:
            arch["pnp_weights"] = True
        return arch

    def add_pnp_weight_head(self) -> SegPoseNet:
        """Give the network a weight head initialised to zero (all log-weights and the log-scale 0),
        on the device and in the dtype of the regression head; returns ``self``.

        Raises:
            ValueError: it has one already.
        """
        if self.pnp_weight_head is not None:
            raise ValueError("the network has a weight head already")
        reference = self.reg_stream.out.conv.weight
        head = ConvUnit(
            self.reg_stream.hidden_channels, 2 * self.num_keypoints + 1, 1, batch_norm=False, activation=False
        )
        nn.init.zeros_(head.conv.weight)
        nn.init.zeros_(head.conv.bias)
        self.pnp_weight_head = head.to(reference.device, reference.dtype)
        return self

    def _init_heads(self) -> None:
        """Small head weights; background logit set so foreground starts at ``SEG_FOREGROUND_PRIOR``.

        With logits ``(b, 0, ..., 0)`` the softmax gives background ``e^b / (e^b + K)``; that is
        ``1 - prior`` for ``b = log(K (1 - prior) / prior)``. Regression biases are 0 (offsets at
        the cell centre, confidences 0.5).
        """
        for head in (self.seg_stream.out.conv, self.reg_stream.out.conv):
            nn.init.normal_(head.weight, std=_HEAD_INIT_STD)
            nn.init.zeros_(head.bias)
        prior = SEG_FOREGROUND_PRIOR
        with torch.no_grad():
            self.seg_stream.out.conv.bias[0] = math.log(self.num_objects * (1.0 - prior) / prior)

    def check_images(self, images: torch.Tensor) -> None:
        """Raise ``ValueError`` unless ``images`` is a float ``(B, 3, H, W)`` tensor, H and W multiples of 32."""
        if not isinstance(images, torch.Tensor):
            raise ValueError(f"images must be a torch.Tensor, got {type(images).__name__}")
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must have shape (B, 3, H, W), got {tuple(images.shape)}")
        if not images.is_floating_point():
            raise ValueError(f"images must be a float tensor in [0, 1], got dtype {images.dtype}")
        height, width = images.shape[-2:]
        if height == 0 or width == 0 or height % INPUT_MULTIPLE or width % INPUT_MULTIPLE:
            raise ValueError(
                f"images: height and width must be positive multiples of {INPUT_MULTIPLE}, got {height}x{width} (HxW)"
            )

    def forward(self, images: torch.Tensor) -> SegPoseOutput:
        """Run both streams.

        Args:
            images: ``(B, 3, H, W)`` float RGB in [0, 1], ``H`` and ``W`` multiples of 32.

        Returns:
            ``SegPoseOutput`` with ``seg_logits (B, K+1, H/8, W/8)``,
            ``kp_offsets (B, N, 2, H/8, W/8)`` and ``conf_logits (B, N, H/8, W/8)``, contiguous
            (also from a :meth:`for_inference` copy, whose activations are ``channels_last``);
            with the weight head also ``pnp_logits (B, N, 2, H/8, W/8)`` and
            ``pnp_scale_logits (B, H/8, W/8)``.
        """
        self.check_images(images)
        features = self.encoder(images)
        seg_logits = self.seg_stream(*features).contiguous()
        if self.pnp_weight_head is None:
            conf_logits, kp_offsets = split_regression(self.reg_stream(*features).contiguous(), self.num_keypoints)
            return SegPoseOutput(seg_logits=seg_logits, kp_offsets=kp_offsets, conf_logits=conf_logits)
        hidden = self.reg_stream.hidden(*features)
        conf_logits, kp_offsets = split_regression(self.reg_stream.out(hidden).contiguous(), self.num_keypoints)
        head = self.pnp_weight_head(hidden).contiguous()
        n = self.num_keypoints
        return SegPoseOutput(
            seg_logits=seg_logits,
            kp_offsets=kp_offsets,
            conf_logits=conf_logits,
            pnp_logits=head[:, : 2 * n].unflatten(1, (n, 2)),
            pnp_scale_logits=head[:, 2 * n],
        )

    def for_inference(self, *, winograd: bool = True) -> SegPoseNet:
        """A copy for fast inference: eval mode, batch norm folded into the convolutions, no gradients.

        It returns what ``self.eval()`` returns to 1e-4 in float32, faster (see
        :mod:`e2e_segpose.model.inference`; timings against the authors' forward in
        ``tests/benchmarks/test_bench_network.py``); its activations are ``channels_last``. It cannot
        train, and ``self`` is left as it is. Call it on the device the copy will run on: on the CPU
        it adds the Winograd-transformed weights (16/9 to 4 times the filters they stand for;
        ``winograd=False`` leaves them out).
        """
        return inference_copy(self, winograd=winograd)  # type: ignore[return-value]

    def darknet_blocks(self) -> Iterator[DarknetBlock]:
        """The network as the authors' Darknet cfg lists it (the regression stream opens with a route)."""
        yield from self.encoder.darknet_blocks()
        yield from self.seg_stream.darknet_blocks()
        yield "route"
        yield from self.reg_stream.darknet_blocks()

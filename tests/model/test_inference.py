"""Inference copies: batch norm folded, channels_last, Winograd where it pays; same outputs, training untouched."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from e2e_segpose.estimate import infer
from e2e_segpose.model import SegPoseNet
from e2e_segpose.model.blocks import ConvUnit
from e2e_segpose.model.inference import WINOGRAD_MIN_PIXELS, InferenceConv, fold_batchnorm, inference_copy


def randomise(network: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Give every unit weights ~ N(0, 1/fan_in), a 0.1-scale bias and batch-norm statistics far from the identity.

    With them the outputs are of order 1 (the default heads start near 0), so an absolute
    tolerance of 1e-4 is a relative one.
    """
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for unit in network.modules():
            if not isinstance(unit, ConvUnit):
                continue
            weight = unit.conv.weight
            fan_in = weight[0].numel() if not unit.transposed else weight.shape[0] * 4
            weight.copy_(torch.randn(weight.shape, generator=gen) / fan_in**0.5)
            if unit.conv.bias is not None:
                unit.conv.bias.copy_(0.1 * torch.randn(unit.conv.bias.shape, generator=gen))
            if isinstance(unit.bn, torch.nn.BatchNorm2d):
                channels = unit.bn.num_features
                unit.bn.weight.copy_(0.5 + torch.rand(channels, generator=gen))
                unit.bn.bias.copy_(0.1 * torch.randn(channels, generator=gen))
                unit.bn.running_mean.copy_(0.1 * torch.randn(channels, generator=gen))
                unit.bn.running_var.copy_(0.5 + 1.5 * torch.rand(channels, generator=gen))
    return network.eval()


def outputs(network, images) -> torch.Tensor:
    with torch.inference_mode():
        out = network(images)
    assert all(t.stride()[-1] == 1 and t.stride()[-2] == t.shape[-1] for t in (out.seg_logits, out.conf_logits))
    return torch.cat([out.seg_logits, out.conf_logits, out.kp_offsets.flatten(1, 2)], dim=1)


@pytest.mark.parametrize("transposed", [False, True])
@pytest.mark.parametrize("batch_norm", [True, False])
def test_folding_is_exact_in_float64(transposed, batch_norm):
    unit = ConvUnit(6, 5, 2 if transposed else 3, 2, transposed=transposed, batch_norm=batch_norm)
    unit = randomise(unit, seed=1).double()
    x = torch.randn(2, 6, 8, 10, dtype=torch.float64)
    weight, bias = fold_batchnorm(unit)
    conv = F.conv_transpose2d(x, weight, bias, 2) if transposed else F.conv2d(x, weight, bias, 2, 1)
    with torch.no_grad():
        torch.testing.assert_close(F.leaky_relu(conv, 0.1), unit(x), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "backbone, size, winograd",
    # Winograd on the 16 x 20 maps: 128 input channels (darknet53), 64 (tiny).
    [
        ("darknet53", (128, 160), True),
        ("tiny", (256, 320), True),
        ("tiny", (256, 320), False),
        ("tiny-wide", (256, 320), True),
        ("tiny-wide-deep8", (256, 320), True),
    ],
)
def test_inference_copy_gives_the_eval_outputs_to_1e_4(backbone, size, winograd):
    torch.manual_seed(0)
    network = randomise(SegPoseNet(8, backbone=backbone), seed=2)
    fast = network.for_inference(winograd=winograd)
    assert 16 * 20 >= WINOGRAD_MIN_PIXELS
    assert any(isinstance(m, InferenceConv) and m.winograd is not None for m in fast.modules()) == winograd
    images = torch.rand(1, 3, *size)
    expected, got = outputs(network, images), outputs(fast, images)
    assert expected.abs().amax() > 0.25  # outputs of order 1: 1e-4 is small against them
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-4)


def test_the_generic_path_is_exact_in_float64():
    # float64 leaves the oneDNN and Winograd kernels (float32 only): what CUDA runs, F.conv2d on folded weights.
    network = randomise(SegPoseNet(3, num_keypoints=4, backbone="tiny"), seed=3).double()
    images = torch.rand(2, 3, 64, 96, dtype=torch.float64)
    torch.testing.assert_close(outputs(network.for_inference(), images), outputs(network, images), rtol=0, atol=1e-10)


def test_the_training_network_keeps_its_batch_norm():
    network = randomise(SegPoseNet(3, backbone="tiny"), seed=4)
    before = {k: v.clone() for k, v in network.state_dict().items()}
    fast = network.for_inference()
    assert all(torch.equal(before[k], v) for k, v in network.state_dict().items())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in network.modules())
    assert not any(isinstance(m, (torch.nn.BatchNorm2d, ConvUnit)) for m in fast.modules())
    assert not any(p.requires_grad for p in fast.parameters()) and all(p.requires_grad for p in network.parameters())
    # Training still runs through batch norm: batch statistics, running-stat updates, gradients.
    network.train()
    out = network(torch.rand(2, 3, 64, 64))
    (out.seg_logits.sum() + out.kp_offsets.sum()).backward()
    assert network.encoder.stem.conv.weight.grad is not None
    assert not torch.equal(network.encoder.stem.bn.running_mean, before["encoder.stem.bn.running_mean"])
    with pytest.raises(RuntimeError, match="cannot train"):
        fast.train()
    assert fast.eval() is fast


def test_infer_returns_ordinary_tensors_from_an_inference_copy():
    network = randomise(SegPoseNet(2, backbone="tiny"), seed=5)
    images = torch.rand(1, 3, 64, 64)
    result = infer(network.for_inference(), images, "cpu")
    assert not result.output.seg_logits.is_inference()
    result.output.seg_logits.add_(0.0)  # usable outside inference mode
    torch.testing.assert_close(result.output.seg_logits, infer(network, images, "cpu").output.seg_logits)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="unit must be a ConvUnit"):
        fold_batchnorm(torch.nn.Conv2d(1, 1, 1))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="network must be a torch.nn.Module"):
        inference_copy("net")  # type: ignore[arg-type]

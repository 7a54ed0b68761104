"""SegPoseNet: shapes, channel layout, keypoint decoding, initialisation, gradients, bad input."""

from __future__ import annotations

import math

import pytest
import torch

from e2e_segpose.model import BACKBONES, SegPoseNet
from e2e_segpose.model.network import SEG_FOREGROUND_PRIOR, split_regression


@pytest.fixture(scope="module")
def tiny() -> SegPoseNet:
    torch.manual_seed(0)
    return SegPoseNet(3, num_keypoints=5, backbone="tiny").eval()


def test_output_shapes_on_a_non_square_input(tiny):
    out = tiny(torch.rand(2, 3, 64, 96))
    assert out.seg_logits.shape == (2, 4, 8, 12)
    assert out.kp_offsets.shape == (2, 5, 2, 8, 12)
    assert out.conf_logits.shape == (2, 5, 8, 12)
    assert out.seg_probs().shape == (2, 4, 8, 12) and out.keypoints().shape == (2, 5, 2, 8, 12)
    assert tiny.architecture == {"num_objects": 3, "num_keypoints": 5, "backbone": "tiny"}


def test_split_regression_follows_the_authors_channel_order():
    n = 3
    reg = torch.arange(9.0).view(1, 9, 1, 1).expand(2, 9, 2, 2)
    conf, offsets = split_regression(reg, n)
    assert conf[0, :, 0, 0].tolist() == [0.0, 1.0, 2.0]
    assert offsets[1, :, 0, 1, 1].tolist() == [3.0, 4.0, 5.0]  # x of keypoints 0..2
    assert offsets[1, :, 1, 1, 1].tolist() == [6.0, 7.0, 8.0]  # y of keypoints 0..2


def test_keypoints_are_cell_centre_plus_offset_over_ten():
    model = SegPoseNet(2, num_keypoints=2, backbone="tiny").eval()
    head = model.reg_stream.out.conv
    with torch.no_grad():
        head.weight.zero_()
        head.bias.copy_(torch.tensor([0.0, 2.0, 1.0, -0.5, 0.25, 0.0]))  # conf 0,1; x 0,1; y 0,1
        out = model(torch.rand(1, 3, 32, 64))  # 4 x 8 grid
    kp = out.keypoints()[0]
    # row i = 2, column j = 5: centre ((5.5) / 8 * 10, (2.5) / 4 * 10) in regression units.
    assert kp[0, :, 2, 5].tolist() == pytest.approx([(5.5 / 8 * 10 + 1.0) / 10, (2.5 / 4 * 10 + 0.25) / 10])
    assert kp[1, :, 2, 5].tolist() == pytest.approx([(5.5 / 8 * 10 - 0.5) / 10, (2.5 / 4 * 10 + 0.0) / 10])
    assert out.confidences()[0, :, 0, 0].tolist() == pytest.approx([0.5, 1 / (1 + math.exp(-2.0))])


def test_segmentation_starts_at_the_foreground_prior():
    torch.manual_seed(1)
    model = SegPoseNet(4, backbone="tiny").eval()
    with torch.no_grad():
        probs = model(torch.rand(2, 3, 64, 64)).seg_probs()
        model.seg_stream.out.conv.weight.zero_()
        exact = model(torch.rand(1, 3, 32, 32)).seg_probs()
    torch.testing.assert_close(
        exact[0, :, 0, 0], torch.tensor([1 - SEG_FOREGROUND_PRIOR] + [SEG_FOREGROUND_PRIOR / 4] * 4)
    )
    assert abs(probs[:, 0].mean().item() - (1 - SEG_FOREGROUND_PRIOR)) < 0.01
    assert model.reg_stream.out.conv.bias.abs().max() == 0


def test_batch_items_are_independent_in_eval_mode(tiny):
    images = torch.rand(3, 3, 64, 64)
    together = tiny(images)
    alone = tiny(images[1:2])
    torch.testing.assert_close(together.seg_logits[1:2], alone.seg_logits, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(together.kp_offsets[1:2], alone.kp_offsets, rtol=1e-4, atol=1e-5)


def test_every_parameter_gets_a_gradient_in_training():
    torch.manual_seed(2)
    model = SegPoseNet(2, backbone="tiny").train()
    out = model(torch.rand(2, 3, 64, 64))
    labels = torch.randint(0, 3, out.seg_logits.shape[:1] + out.seg_logits.shape[2:])
    loss = (
        torch.nn.functional.cross_entropy(out.seg_logits, labels)
        + out.kp_offsets.abs().mean()
        + out.confidences().mean()
    )
    loss.backward()
    for name, param in model.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name


def test_tiny_is_small_and_darknet53_has_the_authors_size():
    tiny_params = sum(p.numel() for p in SegPoseNet(8, backbone="tiny").parameters())
    assert 1e6 < tiny_params < 3e6
    full = SegPoseNet(8)
    assert round(sum(p.numel() for p in full.parameters()) / 1e6, 1) == 71.3
    assert full(torch.rand(1, 3, 64, 32)).seg_logits.shape == (1, 9, 8, 4)


def test_tiny_wide_is_tiny_with_the_last_conv_sets_twice_as_wide():
    torch.manual_seed(3)
    tiny, wide = SegPoseNet(6, backbone="tiny"), SegPoseNet(6, backbone="tiny-wide")
    for stream in ("seg_stream", "reg_stream"):
        narrow_convs, wide_convs = getattr(tiny, stream).convs, getattr(wide, stream).convs
        assert [u.conv.out_channels for u in narrow_convs] == [32, 64] * 3
        assert [u.conv.out_channels for u in wide_convs] == [64, 128] * 3
        assert wide_convs[0].conv.in_channels == narrow_convs[0].conv.in_channels
        assert getattr(wide, stream).out.conv.in_channels == 128
    different = {name for name, p in wide.state_dict().items() if p.shape != tiny.state_dict()[name].shape}
    assert different and all(".convs." in name or ".out." in name for name in different)
    assert tiny.encoder.state_dict().keys() == wide.encoder.state_dict().keys()
    assert round(sum(p.numel() for p in wide.parameters()) / 1e6, 2) == 3.22
    out = wide.eval()(torch.rand(1, 3, 64, 96))
    assert out.seg_logits.shape == (1, 7, 8, 12) and out.kp_offsets.shape == (1, 8, 2, 8, 12)


def test_tiny_wide_deep8_is_tiny_wide_with_four_residual_blocks_at_stride_8():
    wide, deep = SegPoseNet(6, backbone="tiny-wide"), SegPoseNet(6, backbone="tiny-wide-deep8")
    assert [len(stage.blocks) for stage in wide.encoder.stages] == [1, 1, 2, 2, 1]
    assert [len(stage.blocks) for stage in deep.encoder.stages] == [1, 1, 4, 2, 1]
    wide_state, deep_state = wide.state_dict(), deep.state_dict()
    added = deep_state.keys() - wide_state.keys()
    new_blocks = ("encoder.stages.2.blocks.2.", "encoder.stages.2.blocks.3.")
    assert added and all(name.startswith(new_blocks) for name in added)
    assert all(deep_state[name].shape == p.shape for name, p in wide_state.items())
    assert round(sum(p.numel() for p in deep.parameters()) / 1e6, 2) == 3.27
    out = deep.eval()(torch.rand(1, 3, 64, 96))
    assert out.seg_logits.shape == (1, 7, 8, 12) and out.kp_offsets.shape == (1, 8, 2, 8, 12)


@pytest.mark.parametrize(
    "images, match",
    [
        (torch.rand(1, 3, 100, 96), r"multiples of 32, got 100x96"),
        (torch.rand(1, 3, 64, 48), r"multiples of 32, got 64x48"),
        (torch.rand(1, 1, 64, 64), r"\(B, 3, H, W\), got \(1, 1, 64, 64\)"),
        (torch.rand(3, 64, 64), r"\(B, 3, H, W\)"),
        (torch.zeros(1, 3, 64, 64, dtype=torch.uint8), r"float tensor.*uint8"),
        (torch.zeros(1, 3, 0, 64), r"got 0x64"),
    ],
    ids=["height", "width", "channels", "unbatched", "dtype", "empty"],
)
def test_bad_images_are_refused(tiny, images, match):
    with pytest.raises(ValueError, match=match):
        tiny(images)


def test_bad_constructor_arguments_are_refused():
    names = r"\['darknet53', 'tiny', 'tiny-wide', 'tiny-wide-deep8'\]"
    with pytest.raises(ValueError, match=rf"backbone must be one of {names}, got 'resnet'"):
        SegPoseNet(8, backbone="resnet")
    with pytest.raises(ValueError, match="num_objects"):
        SegPoseNet(0)
    with pytest.raises(ValueError, match="num_keypoints"):
        SegPoseNet(8, num_keypoints=2.5)  # type: ignore[arg-type]
    assert set(BACKBONES) == {"darknet53", "tiny", "tiny-wide", "tiny-wide-deep8"}

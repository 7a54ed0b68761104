"""The optional weight head: shapes, a zero start that changes nothing, checkpoints with and without it."""

from __future__ import annotations

import pytest
import torch

from e2e_segpose.model import SegPoseNet, load_checkpoint, save_checkpoint
from e2e_segpose.model.checkpoint import Checkpoint, ObjectRecord
from e2e_segpose.recipe import Recipe

IMAGES = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(0))


@pytest.fixture(scope="module")
def base() -> SegPoseNet:
    torch.manual_seed(1)
    net = SegPoseNet(2, num_keypoints=4, backbone="tiny")
    net.train()
    with torch.no_grad():
        net(IMAGES)  # batch-norm statistics that are not the defaults
    return net.eval()


def _with_head(base: SegPoseNet) -> SegPoseNet:
    net = SegPoseNet(2, num_keypoints=4, backbone="tiny", pnp_weights=True)
    missing, unexpected = net.load_state_dict(base.state_dict(), strict=False)
    assert sorted(missing) == ["pnp_weight_head.conv.bias", "pnp_weight_head.conv.weight"] and not unexpected
    return net.eval()


def test_a_network_without_the_head_is_the_papers(base):
    out = base(IMAGES)
    assert out.pnp_logits is None and out.pnp_scale_logits is None
    assert base.architecture == {"num_objects": 2, "num_keypoints": 4, "backbone": "tiny"}
    assert not any(name.startswith("pnp_weight_head") for name in base.state_dict())


def test_the_head_starts_at_zero_and_leaves_the_other_outputs_as_they_were(base):
    net = _with_head(base)
    with torch.no_grad():
        plain, headed = base(IMAGES), net(IMAGES)
    assert headed.pnp_logits.shape == (2, 4, 2, 8, 12) and headed.pnp_scale_logits.shape == (2, 8, 12)
    assert headed.pnp_logits.abs().max() == 0 and headed.pnp_scale_logits.abs().max() == 0
    for name in ("seg_logits", "kp_offsets", "conf_logits"):
        torch.testing.assert_close(getattr(headed, name), getattr(plain, name), rtol=0, atol=0)
    assert net.architecture["pnp_weights"] is True
    with pytest.raises(ValueError, match="has a weight head already"):
        net.add_pnp_weight_head()
    with pytest.raises(ValueError, match="pnp_weights must be a bool"):
        SegPoseNet(2, pnp_weights="yes")


def test_the_head_reads_the_regression_streams_last_features(base):
    """Its channel 2n + a is keypoint n's log-weight on axis a; the last is the log-scale."""
    net = _with_head(base)
    with torch.no_grad():
        net.pnp_weight_head.conv.bias.copy_(torch.arange(9.0))
        hidden = net.reg_stream.hidden(*net.encoder(IMAGES))
        out = net(IMAGES)
    assert hidden.shape[1] == net.reg_stream.hidden_channels
    assert out.pnp_logits[0, 2, 1, 0, 0] == 5.0 and out.pnp_scale_logits[1, 3, 4] == 8.0
    assert net.for_inference()(IMAGES).pnp_logits[0, 3, 0, 1, 1] == pytest.approx(6.0, abs=1e-4)
    torch.testing.assert_close(out.images([1]).pnp_logits, out.pnp_logits[1:])
    assert out.float().pnp_scale_logits.dtype == torch.float32


def test_checkpoints_keep_the_head_and_load_without_it_as_before(base, tmp_path):
    net = _with_head(base)
    with torch.no_grad():
        net.pnp_weight_head.conv.weight.normal_()
    objects = [ObjectRecord(1, "a", False, 0.1, torch.rand(4, 3).double().numpy()) for _ in range(1)]
    objects.append(ObjectRecord(2, "b", False, 0.2, torch.rand(4, 3).double().numpy()))
    recipe = Recipe.from_dict({"model": {"backbone": "tiny", "num_keypoints": 4}})
    loaded = load_checkpoint(save_checkpoint(tmp_path / "head.pt", Checkpoint(net, recipe, objects))).network
    assert loaded.pnp_weights
    torch.testing.assert_close(loaded(IMAGES).pnp_logits, net(IMAGES).pnp_logits)
    plain = load_checkpoint(save_checkpoint(tmp_path / "plain.pt", Checkpoint(base, recipe, objects))).network
    assert not plain.pnp_weights and plain.architecture == base.architecture
    payload = torch.load(tmp_path / "plain.pt", weights_only=True)
    payload["architecture"]["pnp_head"] = True
    torch.save(payload, tmp_path / "typo.pt")
    with pytest.raises(ValueError, match=r"'architecture' has unknown key\(s\) \['pnp_head'\]"):
        load_checkpoint(tmp_path / "typo.pt")

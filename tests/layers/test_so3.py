"""The SO(3) exponential: the bits of kornia's ``axis_angle_to_rotation_matrix``, forward and backward."""

from __future__ import annotations

import pytest
import torch

from e2e_segpose.layers.so3 import SMALL_ANGLE2, axis_angle_to_rotation_matrix

conversions = pytest.importorskip("kornia.geometry.conversions", reason="kornia is the reference here")


def _axis_angles(dtype: torch.dtype, shape: tuple[int, ...]) -> torch.Tensor:
    """Random rotation vectors, a third of them on the Taylor branch, plus the zero vector."""
    g = torch.Generator().manual_seed(0)
    v = torch.randn(*shape, 3, generator=g, dtype=dtype)
    v.view(-1, 3)[::3] *= 0.5 * SMALL_ANGLE2**0.5
    v.view(-1, 3)[-1] = 0
    return v


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("shape", [(64,), (4, 5), ()])
def test_same_bits_as_kornia_forward_and_backward(dtype, shape):
    v = _axis_angles(dtype, shape).requires_grad_()
    probe = torch.randn(*shape, 3, 3, generator=torch.Generator().manual_seed(1), dtype=dtype)
    ours = axis_angle_to_rotation_matrix(v)
    theirs = conversions.axis_angle_to_rotation_matrix(v)
    assert ours.shape == (*shape, 3, 3) and torch.equal(ours, theirs)
    (grad_ours,) = torch.autograd.grad((ours * probe).sum(), v)
    (grad_theirs,) = torch.autograd.grad((theirs * probe).sum(), v)
    assert torch.equal(grad_ours, grad_theirs) and torch.isfinite(grad_ours).all()


def test_rotations_are_orthonormal_and_turn_by_the_right_hand_rule():
    R = axis_angle_to_rotation_matrix(_axis_angles(torch.float64, (32,)))
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(32, 3, 3))
    quarter = axis_angle_to_rotation_matrix(torch.tensor([0.0, 0.0, torch.pi / 2], dtype=torch.float64))
    x_to_y = quarter @ torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(x_to_y, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), rtol=0, atol=1e-15)


@pytest.mark.parametrize("bad", [torch.zeros(4, 2), torch.tensor(1.0), [0.0, 0.0, 1.0]])
def test_wrong_input_raises_value_error_naming_the_argument(bad):
    with pytest.raises(ValueError, match="^axis_angle"):
        axis_angle_to_rotation_matrix(bad)

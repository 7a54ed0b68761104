"""``--device``: the default, and clear errors for names torch does not know or CUDA without a GPU."""

from __future__ import annotations

import pytest
import torch

from e2e_segpose.device import select_device


def test_default_and_explicit_cpu():
    assert select_device("cpu") == torch.device("cpu")
    assert select_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")


def test_a_bogus_name_is_a_value_error_naming_it():
    with pytest.raises(ValueError, match="'bogus' is not a torch device"):
        select_device("bogus")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_says_so():
    with pytest.raises(ValueError, match="CUDA, which is not available"):
        select_device("cuda")

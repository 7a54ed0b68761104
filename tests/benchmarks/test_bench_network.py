"""Network speed on CPU: inference at the paper's 608x608 and at demo size (training: test_bench_train.py).

The paper reports about 30 ms per 608x608 image for the darknet53 network on an NVIDIA TITAN X
(22 FPS with fusion); these CPU numbers are for comparison beside it, not a reproduction.
Run with ``make bench``.
"""

from __future__ import annotations

import pytest
import torch

from e2e_segpose.model import SegPoseNet

PAPER_TITAN_X_MS = 30.0


def _forward(benchmark, backbone: str, size: int, rounds: int) -> None:
    torch.manual_seed(0)
    model = SegPoseNet(8, backbone=backbone).eval()
    images = torch.rand(1, 3, size, size)

    def run():
        with torch.inference_mode():
            return model(images)

    benchmark.extra_info.update(backbone=backbone, input=f"{size}x{size}", batch=1, paper_titan_x_ms=PAPER_TITAN_X_MS)
    out = benchmark.pedantic(run, rounds=rounds, iterations=1, warmup_rounds=1)
    assert out.seg_logits.shape == (1, 9, size // 8, size // 8)


def test_bench_darknet53_forward_608(benchmark):
    _forward(benchmark, "darknet53", 608, rounds=3)


@pytest.mark.parametrize("size", [608, 256])
def test_bench_tiny_forward(benchmark, size):
    _forward(benchmark, "tiny", size, rounds=10)

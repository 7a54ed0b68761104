"""Weighted PnP speed: native layer vs a ``cv2.solvePnP`` loop vs the theseus backend.

Problems as the paper's B-10 fusion produces them: 8 keypoints x 10 candidates (M = 80), 1 px
noise, float64 (as OpenCV). Groups ``pnp-B<batch>`` put the methods side by side:

- ``native-fwd``: ``weighted_pnp`` on inputs without gradient (inference);
- ``native-fwd+bwd``: inputs requiring gradient, forward and backward of a pose loss;
- ``native-f32-fwd`` / ``native-f32-fwd+bwd``: the same in float32;
- ``opencv-loop``: ``cv2.solvePnP(SOLVEPNP_ITERATIVE)`` problem by problem (no weights);
- ``theseus-fwd`` / ``theseus-fwd+bwd``: ``backend="theseus"`` (implicit backward), skipped
  without theseus; one round at B = 1024 (tens of seconds each).

The comparison is per CPU core: torch runs with one thread during these benchmarks (restored
afterwards), as the OpenCV loop uses one core; set ``SEGPOSE_BENCH_THREADS`` to change it.
Run with ``make bench`` or
``python -m pytest tests/benchmarks/test_bench_pnp.py --benchmark-enable --benchmark-only``.
"""

from __future__ import annotations

import importlib.util
import os

import cv2
import pytest
import torch

from e2e_segpose.layers import weighted_pnp
from e2e_segpose.layers.synthetic import random_pnp_problems

BATCHES = (1, 64, 1024)
METHODS = (
    "native-fwd",
    "native-fwd+bwd",
    "native-f32-fwd",
    "native-f32-fwd+bwd",
    "opencv-loop",
    "theseus-fwd",
    "theseus-fwd+bwd",
)
HAS_THESEUS = importlib.util.find_spec("theseus") is not None


@pytest.fixture(autouse=True)
def torch_threads():
    """Run each benchmark with ``SEGPOSE_BENCH_THREADS`` (default 1) torch threads."""
    before = torch.get_num_threads()
    torch.set_num_threads(int(os.environ.get("SEGPOSE_BENCH_THREADS", "1")))
    yield
    torch.set_num_threads(before)


def _layer_call(P, dtype: torch.dtype, backward: bool, backend: str):
    """A closure solving the batch once (and back-propagating a pose loss when ``backward``)."""
    tensors = [v.to(dtype) for v in (P.x3d, P.x2d, P.weight, P.K)]

    def run() -> torch.Tensor:
        inputs = [v.clone().requires_grad_(backward) for v in tensors]
        result = weighted_pnp(*inputs, backend=backend)
        if backward:
            (result.R.sum() + result.t.sum()).backward()
        return result.converged

    return run


def _opencv_call(P):
    x3d, x2d, K = (v.numpy() for v in (P.x3d, P.x2d, P.K))

    def run() -> list:
        return [cv2.solvePnP(x3d[b], x2d[b], K[b], None, flags=cv2.SOLVEPNP_ITERATIVE)[0] for b in range(len(x3d))]

    return run


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("batch", BATCHES)
def test_bench_pnp(benchmark, batch, method):
    if method.startswith("theseus") and not HAS_THESEUS:
        pytest.skip("theseus-ai is not installed (optional extra)")
    P = random_pnp_problems(batch, keypoints=8, candidates=10, noise_px=1.0, seed=batch)
    benchmark.group = f"pnp-B{batch}"
    benchmark.extra_info["per_problem_us"] = None
    if method == "opencv-loop":
        run = _opencv_call(P)
    else:
        backend = "theseus" if method.startswith("theseus") else "native"
        dtype = torch.float32 if "f32" in method else torch.float64
        run = _layer_call(P, dtype, backward=method.endswith("fwd+bwd"), backend=backend)
    run()  # warm-up (theseus builds and caches its objective)
    rounds = 1 if method.startswith("theseus") and batch >= 1024 else (3 if batch >= 1024 else 10)
    out = benchmark.pedantic(run, rounds=rounds, iterations=1)
    if method != "opencv-loop":
        assert bool(out.all()) or batch >= 1024 and float(out.double().mean()) > 0.99
    benchmark.extra_info["per_problem_us"] = 1e6 * benchmark.stats.stats.min / batch

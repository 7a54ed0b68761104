"""Weighted PnP speed: native layer vs a ``cv2.solvePnP`` loop vs the theseus backend.

Problems as the paper's B-10 fusion produces them: 8 keypoints x 10 candidates (M = 80), 1 px
noise, float64 (as OpenCV). Groups ``pnp-B<batch>`` put the methods side by side:

- ``native-fwd``: ``weighted_pnp`` on inputs without gradient (inference);
- ``native-fwd+bwd``: inputs requiring gradient, forward and backward of a pose loss;
- ``native-f32-fwd`` / ``native-f32-fwd+bwd``: the same in float32;
- ``opencv-loop``: ``cv2.solvePnP(SOLVEPNP_ITERATIVE)`` problem by problem (no weights);
- ``theseus-fwd`` / ``theseus-fwd+bwd``: ``backend="theseus"`` (implicit backward), skipped
  without theseus; one round at B = 1024 (tens of seconds each).

Group ``lm-B1024`` (issue 11, goal 2) times the forward at B = 1024, M = 80, float32, against a
straightforward batched Levenberg-Marquardt, :func:`baseline_lm`, written here in the style of
EPro-PnP's ``LMSolver`` (Chen et al., CVPR 2022; not a dependency, so not the same code): a fixed
number of iterations over the whole batch, the explicit ``(B, 2M, 6)`` Jacobian and residuals
evaluated at every trial pose, ``J^T J`` with a Marquardt diagonal scaled by a trust-region
radius (radius update on the gain ratio, halving on failure), ``torch.linalg.solve``, masked
accept/reject, the pose updated on the left with the SO(3) exponential. Both start from the
same pose (this layer's weighted EPnP) with the same iteration budget, :data:`LM_ITERS`, which
the baseline always spends and the layer spends until each problem has converged:

- ``baseline-lm``: :func:`baseline_lm`;
- ``native-lm``: ``weighted_pnp`` from that start (checks, LM, optimality checks, all of it);
  ``extra_info["speedup_vs_baseline"]`` is the baseline's time over its own, and the benchmark
  asserts that both reach the same optimum (median relative cost difference at most 1e-5);
- ``native-epnp-start``: ``weighted_pnp`` with its own weighted EPnP start;
- ``epnp``: that start alone, ``extra_info["share_of_solve"]`` its share of ``native-epnp-start``.

Groups ``wpnp-5-objects-1-images`` and ``-8-images`` (issue 11, goal 1) time the inference
strategies on a batch of one and of eight images of five objects each (the 76 x 76 grid of
``tests/benchmarks/test_bench_fusion.py``, 10 % of each object's cells corrupted), as
``segpose eval --batch-size`` scores them: ``detection`` (the instances, shared by the
strategies), ``B-10``, ``wpnp`` (its default robust refinement over every candidate) and
``wpnp-l2`` (the least-squares refinement over the merged candidates, ``wpnp_kernel="l2"``)
through ``estimate_poses`` (``wpnp`` refines all the batch's instances in one call); their
``extra_info["ratio_to_b10"]`` is the strategy time over B-10's, detection subtracted from both.

The comparison is per CPU core: torch runs with one thread during these benchmarks (restored
afterwards), as the OpenCV loop uses one core; set ``SEGPOSE_BENCH_THREADS`` to change it.
Run with ``make bench`` or
``python -m pytest tests/benchmarks/test_bench_pnp.py --benchmark-enable --benchmark-only``.
"""

from __future__ import annotations

import importlib.util
import os

import cv2
import numpy as np
import pytest
import torch

from e2e_segpose.estimate import estimate_poses
from e2e_segpose.fusion.instances import detect_instances
from e2e_segpose.fusion.types import FusionConfig
from e2e_segpose.layers import weighted_pnp
from e2e_segpose.layers.camera import project_points
from e2e_segpose.layers.epnp import weighted_epnp
from e2e_segpose.layers.so3 import axis_angle_to_rotation_matrix
from e2e_segpose.layers.synthetic import random_pnp_problems

from painted_outputs import painted_scene
from synthetic_outputs import BOX, CAMERA, GRID, IMAGE_SIZE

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


LM_BATCH = 1024
LM_ITERS = 10
"""EPro-PnP's default iteration count."""
LM_METHODS = ("baseline-lm", "native-lm", "native-epnp-start", "epnp")
_minimum: dict[str, float] = {}  # fastest round per LM method, for the ratios


def _skew(v: torch.Tensor) -> torch.Tensor:
    """``[v]_x`` ``(..., 3, 3)``."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).unflatten(-1, (3, 3))


def baseline_lm(x3d, x2d, weight, K, R, t, iters: int = LM_ITERS):
    """A straightforward batched Levenberg-Marquardt: the reference of group ``lm-B1024`` (see the module docstring).

    Args:
        x3d: ``(B, M, 3)``; x2d: ``(B, M, 2)``; weight: ``(B, M)``; K: ``(B, 3, 3)``; R, t: the start.

    Returns:
        ``R (B, 3, 3)`` and ``t (B, 3)`` after ``iters`` iterations.
    """
    B, M = weight.shape
    w = weight[..., None].expand(B, M, 2)
    eye = torch.eye(3, dtype=x3d.dtype).expand(B, M, 3, 3)

    def evaluate(R, t):
        p = x3d @ R.transpose(1, 2) + t[:, None]  # (B, M, 3)
        q = p @ K.transpose(1, 2)
        u = q[..., :2] / q[..., 2:]
        du_dp = (K[:, None, :2] - u[..., None] * K[:, None, 2:]) / q[..., 2:, None]  # (B, M, 2, 3)
        dp_dxi = torch.cat([-_skew(p), eye], -1)  # (B, M, 3, 6): p -> Exp(omega) p + v
        J = (w[..., None] * (du_dp @ dp_dxi)).flatten(1, 2)  # (B, 2M, 6)
        r = (w * (u - x2d)).flatten(1)  # (B, 2M)
        return r, J, 0.5 * r.square().sum(-1)

    r, J, cost = evaluate(R, t)
    radius = torch.full((B,), 1e4, dtype=x3d.dtype)
    shrink = torch.full_like(radius, 2.0)
    for _ in range(iters):
        JtJ = J.transpose(1, 2) @ J
        g = (J.transpose(1, 2) @ r[..., None])[..., 0]
        diag = JtJ.diagonal(dim1=1, dim2=2).clamp(1e-6, 1e32)
        step = -torch.linalg.solve(JtJ + torch.diag_embed(diag / radius[:, None]), g)
        R_new = axis_angle_to_rotation_matrix(step[:, :3]) @ R
        t_new = (axis_angle_to_rotation_matrix(step[:, :3]) @ t[..., None])[..., 0] + step[:, 3:]
        r_new, J_new, cost_new = evaluate(R_new, t_new)
        predicted = -(step * (0.5 * (JtJ @ step[..., None])[..., 0] + g)).sum(-1)
        gain = (cost - cost_new) / predicted
        ok = (gain > 1e-3) & (predicted > 0)
        R, t = torch.where(ok[:, None, None], R_new, R), torch.where(ok[:, None], t_new, t)
        r, J = torch.where(ok[:, None], r_new, r), torch.where(ok[:, None, None], J_new, J)
        cost = torch.where(ok, cost_new, cost)
        radius = torch.where(ok, radius / (1 - (2 * gain - 1) ** 3).clamp_min(1 / 3), radius / shrink)
        shrink = torch.where(ok, 2.0, 2 * shrink)
    return R, t


@pytest.fixture(scope="module")
def lm_problems():
    """B-10-like problems in float32 and the layer's weighted EPnP start for them."""
    P = random_pnp_problems(LM_BATCH, keypoints=8, candidates=10, noise_px=1.0, seed=11)
    x3d, x2d, weight, K = (v.float() for v in (P.x3d, P.x2d, P.weight, P.K))
    R0, t0 = weighted_epnp(x3d, x2d, weight[..., None].expand(-1, -1, 2), K)
    return x3d, x2d, weight, K, R0, t0


def _cost64(x3d, x2d, weight, K, R, t) -> torch.Tensor:
    """The weighted cost of each problem at ``(R, t)``, evaluated in float64."""
    x3d, x2d, weight, K, R, t = (v.double() for v in (x3d, x2d, weight, K, R, t))
    return (weight[..., None] * (project_points(x3d, K, R, t) - x2d)).square().sum((1, 2))


@pytest.mark.parametrize("method", LM_METHODS)
def test_bench_lm_against_a_batched_baseline(benchmark, lm_problems, method):
    x3d, x2d, weight, K, R0, t0 = lm_problems
    benchmark.group = f"lm-B{LM_BATCH}"
    runs = {
        "baseline-lm": lambda: baseline_lm(x3d, x2d, weight, K, R0, t0),
        "native-lm": lambda: weighted_pnp(x3d, x2d, weight, K, R0, t0, max_iters=LM_ITERS),
        "native-epnp-start": lambda: weighted_pnp(x3d, x2d, weight, K, max_iters=LM_ITERS),
        "epnp": lambda: weighted_epnp(x3d, x2d, weight[..., None].expand(-1, -1, 2), K),
    }
    with torch.no_grad():
        out = benchmark.pedantic(runs[method], rounds=5, iterations=1, warmup_rounds=1)
    _minimum[method] = benchmark.stats.stats.min
    benchmark.extra_info["per_problem_us"] = 1e6 * _minimum[method] / LM_BATCH
    if method == "native-lm":
        assert float(out.converged.double().mean()) > 0.99
        ours = _cost64(x3d, x2d, weight, K, out.R, out.t)
        theirs = _cost64(x3d, x2d, weight, K, *runs["baseline-lm"]())
        excess = (ours - theirs) / theirs
        assert excess.median().abs() <= 1e-5 and (-excess).median() <= 1e-5, excess.median()
        benchmark.extra_info["median_cost_excess"] = float(excess.median())
        benchmark.extra_info["speedup_vs_baseline"] = _minimum["baseline-lm"] / _minimum[method]
    if method == "epnp":
        benchmark.extra_info["share_of_solve"] = _minimum[method] / _minimum["native-epnp-start"]


STRATEGY_OBJECTS = [(-0.2, -0.1, 0.9), (0.0, -0.12, 0.8), (0.2, -0.08, 1.0), (-0.1, 0.12, 0.85), (0.15, 0.1, 0.75)]


@pytest.fixture(scope="module")
def strategy_scene():
    """Five objects of five classes in one image (the scene of the fusion benchmarks)."""
    kp3d = np.stack([BOX * (1.0 + 0.1 * k) for k in range(len(STRATEGY_OBJECTS))])
    output, _ = painted_scene(kp3d, CAMERA, STRATEGY_OBJECTS, GRID, IMAGE_SIZE, noise_px=1.0, corrupt_fraction=0.1)
    return output, kp3d


IMAGES_PER_BATCH = 8


@pytest.mark.parametrize("images", [1, IMAGES_PER_BATCH], ids=["1-image", f"{IMAGES_PER_BATCH}-images"])
@pytest.mark.parametrize("strategy", ["detection", "B-10", "wpnp-l2", "wpnp"])
def test_bench_wpnp_against_b10_per_object(benchmark, strategy_scene, strategy, images):
    output, kp3d = strategy_scene
    benchmark.group = f"wpnp-5-objects-{images}-images"
    batch = output.images([0] * images)
    cameras = np.broadcast_to(CAMERA, (images, 3, 3)).copy()
    with torch.no_grad():
        if strategy == "detection":
            found = benchmark.pedantic(detect_instances, (batch, IMAGE_SIZE), rounds=20, warmup_rounds=2)
        else:
            config = FusionConfig(wpnp_kernel="l2") if strategy == "wpnp-l2" else None
            args = (batch, kp3d, cameras, IMAGE_SIZE, strategy.removesuffix("-l2"))
            found = benchmark.pedantic(estimate_poses, args, {"config": config}, rounds=20, warmup_rounds=2)
    assert [len(image) for image in found] == [len(STRATEGY_OBJECTS)] * images
    key = (strategy, images)
    _minimum[key] = benchmark.stats.stats.min
    benchmark.extra_info["ms_per_object"] = 1e3 * _minimum[key] / (images * len(STRATEGY_OBJECTS))
    if strategy.startswith("wpnp"):
        detection = _minimum[("detection", images)]
        benchmark.extra_info["ratio_to_b10"] = (_minimum[key] - detection) / (_minimum[("B-10", images)] - detection)

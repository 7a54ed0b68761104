"""Thread settings on a shared machine: a training step and a small PnP solve, alone and beside a busy process.

Each case runs in a fresh interpreter (the OpenMP wait policy is read when torch loads) with
``OMP_NUM_THREADS`` = 1, 2 or unset (torch's default, one per core) and ``OMP_WAIT_POLICY`` =
``ACTIVE`` (idle threads spin, libgomp's behaviour under torch) or ``PASSIVE`` (they sleep). It
measures the median time of

- ``step_ms``: one demo-recipe training step (tiny network, batch 8 at 320x256, bf16
  channels-last, the paper's losses on random targets);
- ``wpnp_ms``: ``weighted_pnp`` on the 5 problems of one image (M = 80, float64);

first alone, then beside a busy process (one thread of matrix products, as a second training job
would be), and records ``contention_ratio`` (beside / alone) for each. Measured on the 2-core
machine of this project (steps in ms alone -> beside the busy process): one thread 280-318 ->
303-360 (ratio 0.95-1.3); default threads 226 -> 617 (2.7) with ``ACTIVE``, 337 -> 1097 (3.3)
with ``PASSIVE``, which also slows the step alone. Hence the README's advice: ``--threads 1``
(or ``OMP_NUM_THREADS=1``) when other jobs share the cores. Run with ``make bench``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from contextlib import contextmanager

import pytest

PROBE = textwrap.dedent(
    """
    import json, time
    import torch
    from e2e_segpose.layers import weighted_pnp
    from e2e_segpose.layers.synthetic import random_pnp_problems
    from e2e_segpose.losses import SegPoseLoss
    from e2e_segpose.model import SegPoseNet
    from e2e_segpose.train.baseline import make_optimizer, prepare_model, training_forward
    from e2e_segpose.train.recipe_files import load_recipe

    def median_ms(run, rounds):
        run()
        times = []
        for _ in range(rounds):
            tic = time.perf_counter(); run(); times.append(time.perf_counter() - tic)
        return 1e3 * sorted(times)[len(times) // 2]

    recipe = load_recipe("demo")
    torch.manual_seed(0)
    model = prepare_model(SegPoseNet(6, 8, backbone="tiny").train(), recipe.optim)
    optimizer = make_optimizer(model.parameters(), recipe.optim)
    criterion = SegPoseLoss(torch.ones(7))
    images = torch.rand(8, 3, 256, 320)
    labels = torch.randint(0, 7, (8, 32, 40))
    keypoints = torch.rand(8, 32, 40, 8, 2) * 10.0

    def step():
        terms = criterion(training_forward(model, images, recipe.optim), labels, keypoints)
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        optimizer.step()

    P = random_pnp_problems(5, keypoints=8, candidates=10, noise_px=1.0, seed=0)
    solve = lambda: weighted_pnp(P.x3d, P.x2d, P.weight, P.K)
    print(json.dumps({"threads": torch.get_num_threads(), "step_ms": median_ms(step, 5),
                      "wpnp_ms": median_ms(solve, 20)}))
    """
)
BUSY = "import torch; torch.set_num_threads(1); a = torch.rand(512, 512)\nwhile True: a @ a"


@contextmanager
def busy_process():
    """A process keeping one core busy with single-threaded matrix products while inside."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen([sys.executable, "-c", BUSY], env=env)
    try:
        yield
    finally:
        process.kill()
        process.wait()


def _measure(threads: int | None, policy: str) -> dict[str, float]:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    env["OMP_WAIT_POLICY"] = policy
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("policy", ["ACTIVE", "PASSIVE"])
@pytest.mark.parametrize("threads", [1, 2, None], ids=["1-thread", "2-threads", "default-threads"])
def test_bench_threads_alone_and_beside_a_busy_process(benchmark, threads, policy):
    alone = _measure(threads, policy)

    def beside() -> dict[str, float]:
        with busy_process():
            return _measure(threads, policy)

    contended = benchmark.pedantic(beside, rounds=1, iterations=1)
    benchmark.extra_info.update(
        threads=alone["threads"],
        wait_policy=policy,
        alone=alone,
        beside_busy=contended,
        contention_ratio={k: round(contended[k] / alone[k], 2) for k in ("step_ms", "wpnp_ms")},
    )
    assert contended["step_ms"] > 0 and alone["wpnp_ms"] > 0

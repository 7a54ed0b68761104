"""CPU training throughput of the demo recipe: one step of the paper's losses, batch 8 at 320x256.

Side by side in one run: the demo recipe's step as it was (float32, default memory layout), as
it is now (``precision = "bf16"``, ``channels_last = true``), and as it is now with the wider
backbones (``bf16+channels_last+tiny-wide``, ``bf16+channels_last+tiny-wide-deep8``).
``extra_info["images_per_s"]`` is the throughput of the median round; the ratio of two medians
is a speed-up. Run with ``make bench`` (``OMP_NUM_THREADS=1`` pins one core, as when two jobs
share the machine).
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from e2e_segpose.losses import SegPoseLoss
from e2e_segpose.model import SegPoseNet
from e2e_segpose.train.baseline import make_optimizer, prepare_model, training_forward
from e2e_segpose.train.recipe_files import load_recipe

BATCH, HEIGHT, WIDTH, OBJECTS, KEYPOINTS = 8, 256, 320, 6, 8


CASES = [
    ("fp32", "tiny"),
    ("bf16+channels_last", "tiny"),
    ("bf16+channels_last", "tiny-wide"),
    ("bf16+channels_last", "tiny-wide-deep8"),
]


@pytest.mark.parametrize("setting, backbone", CASES, ids=[s if b == "tiny" else f"{s}+{b}" for s, b in CASES])
def test_bench_demo_train_step(benchmark, setting, backbone):
    recipe = load_recipe("demo")
    optim = recipe.optim if setting != "fp32" else replace(recipe.optim, precision="fp32", channels_last=False)
    torch.manual_seed(0)
    model = prepare_model(SegPoseNet(OBJECTS, KEYPOINTS, backbone=backbone).train(), optim)
    optimizer = make_optimizer(model.parameters(), optim)
    criterion = SegPoseLoss(
        torch.ones(OBJECTS + 1), beta=recipe.loss.beta, gamma=recipe.loss.gamma, tau=recipe.loss.tau
    )
    images = torch.rand(BATCH, 3, HEIGHT, WIDTH)
    grid = (HEIGHT // 8, WIDTH // 8)
    labels = torch.randint(0, OBJECTS + 1, (BATCH, *grid))
    keypoints = torch.rand(BATCH, *grid, KEYPOINTS, 2) * 10.0

    def step() -> float:
        terms = criterion(training_forward(model, images, optim), labels, keypoints)
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        optimizer.step()
        return float(terms.total.detach())

    loss = benchmark.pedantic(step, rounds=5, iterations=1, warmup_rounds=2)
    benchmark.extra_info.update(
        setting=setting,
        backbone=backbone,
        input=f"{WIDTH}x{HEIGHT}",
        batch=BATCH,
        threads=torch.get_num_threads(),
    )
    if benchmark.stats is not None:  # None under --benchmark-disable
        benchmark.extra_info["images_per_s"] = round(BATCH / benchmark.stats.stats.median, 2)
    assert torch.isfinite(torch.tensor(loss))

"""The shipped end-to-end checkpoint ``train/pretrained/demo_e2e.pt`` is what ``make compare-network`` trains."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from e2e_segpose.model import load_checkpoint
from e2e_segpose.train.finetune import load_e2e_recipe

REPO_ROOT = Path(__file__).resolve().parents[2]
SHIPPED = REPO_ROOT / "train" / "pretrained" / "demo_e2e.pt"
BASELINE = REPO_ROOT / "train" / "pretrained" / "demo.pt"


def _compare_network_command() -> re.Match:
    target = (REPO_ROOT / "Makefile").read_text().split("\ncompare-network:")[1].split("\n\n")[0]
    command = re.search(
        r"finetune \$\(DEMO_OUT\)/train/checkpoint\.pt (?P<recipe>\S+) (?P<args>[^\n]*(?:\\\n[^\n]*)*)", target
    )
    assert command is not None, target
    assert "export $(COMPARE_NET_OUT)/checkpoint.pt $(COMPARE_NET_OUT)/demo_e2e.pt" in target
    return command


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped fine-tuned checkpoint train/pretrained/demo_e2e.pt")
def test_the_shipped_fine_tuned_checkpoint_is_what_make_compare_network_trains():
    command = _compare_network_command()
    seed = re.search(r"--seed (\d+)", command["args"])
    recipe, config = load_e2e_recipe(command["recipe"])
    if seed is not None:
        recipe = replace(recipe, seed=int(seed[1]))
    shipped = load_checkpoint(SHIPPED)
    assert shipped.recipe == recipe
    assert len(shipped.history) == recipe.optim.epochs and shipped.optimizer is None  # exported: weights only
    assert shipped.network.pnp_weights == config.weight_head
    baseline = load_checkpoint(BASELINE)
    assert Path(shipped.base_checkpoint).name in {BASELINE.name, "checkpoint.pt"}
    assert shipped.class_weights == baseline.class_weights and len(shipped.objects) == len(baseline.objects)
    for ours, theirs in zip(shipped.objects, baseline.objects):
        assert (ours.obj_id, ours.name, ours.symmetric, ours.diameter) == (
            theirs.obj_id,
            theirs.name,
            theirs.symmetric,
            theirs.diameter,
        )
        np.testing.assert_array_equal(ours.keypoints, theirs.keypoints)
    assert shipped.network.backbone == baseline.network.backbone

"""Learning curves and ablations of a training recipe, on a fixed sample budget (docs/training.md).

Trains a ``SegPoseNet`` with a recipe (``--recipe``, default ``demo``; ``--set table.key=value``
overrides any recipe key) for ``--samples`` training samples, with the learning rate set per
step: the recipe's step decay at its milestones *of the sample budget*, or a cosine decay with
linear warm-up (``--schedule cosine``). At each sample count of ``--evals`` (and at the end) it
scores the network on a held-out split with every fusion strategy at the authors' thresholds and
appends a row to ``OUT/log.jsonl``: REP-5px / ADD-0.1d per strategy, keypoint error (mean and
median, px), the fraction of cells above confidence 0.5, and the recent training ``L_pos``. The
report of each evaluation goes to ``OUT/eval_<samples>/``. Intermediate points of one run are
taken at the learning rate of that moment (no decay yet); only the last point has the full
schedule.

Example (the rows of docs/training.md: 1000 training images, the 100-image held-out split of
seed 101; the demo recipe "as it was" is today's with annotated poses)::

    segpose synth --out D --n 1000 --rotations upright --width 320 --height 240
    segpose synth --out VAL --n 100 --heldout --rotations upright --width 320 --height 240 --seed 101
    OMP_NUM_THREADS=1 python tools/learning_curve.py --data D --val VAL --out runs/lc \\
        --samples 40000 --evals 5000,10000,20000 --set data.canonical_symmetric=false
    OMP_NUM_THREADS=1 python tools/learning_curve.py --data D --val VAL --out runs/canon \\
        --samples 10000 --evals 5000

A developer tool: it is not installed with the package.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
import tomllib
from pathlib import Path

import torch
from tqdm import tqdm

from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.evaluate import evaluate
from e2e_segpose.model import SegPoseNet
from e2e_segpose.recipe import Recipe
from e2e_segpose.reports.tables import write_report
from e2e_segpose.train.baseline import (
    epoch_loader,
    make_optimizer,
    paper_loss,
    prepare_model,
    training_class_weights,
    training_forward,
)
from e2e_segpose.train.dataset import TrainingSet
from e2e_segpose.train.recipe_files import load_recipe

STRATEGIES = ("NF", "HC", "B-10", "oracle")


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="BOP root with the recipe's training split")
    p.add_argument("--val", required=True, help="BOP root with a held-out 'test' split")
    p.add_argument("--out", required=True, help="output folder (log.jsonl, eval_<samples>/, weights.pt)")
    p.add_argument("--recipe", default="demo")
    p.add_argument(
        "--set", action="append", default=[], metavar="TABLE.KEY=VALUE", help="recipe override (TOML value)"
    )
    p.add_argument("--samples", type=int, required=True, help="training samples in all")
    p.add_argument("--evals", default="", help="comma-separated sample counts to evaluate at (the end always)")
    p.add_argument("--schedule", choices=("step", "cosine"), default="step")
    p.add_argument("--warmup", type=int, default=0, help="linear warm-up steps (cosine)")
    p.add_argument("--val-images", type=int, default=100)
    return p.parse_args()


def with_overrides(recipe: Recipe, overrides: list[str]) -> Recipe:
    """The recipe with ``table.key=value`` overrides (values parsed as TOML)."""
    raw = recipe.to_dict()
    for item in overrides:
        path, sep, value = item.partition("=")
        table, dot, key = path.partition(".")
        if not sep or not dot or table not in raw or not isinstance(raw[table], dict):
            raise ValueError(f"--set {item!r}: expected TABLE.KEY=VALUE with TABLE one of the recipe's tables")
        raw[table][key] = tomllib.loads(f"v = {value}")["v"]
    return Recipe.from_dict(raw, name=recipe.name)


def learning_rate(step: int, steps: int, recipe: Recipe, schedule: str, warmup: int) -> float:
    """Per-step learning rate: step decay at the recipe's milestones of ``steps``, or warm-up + cosine."""
    optim = recipe.optim
    if schedule == "cosine":
        if step < warmup:
            return optim.lr * (step + 1) / warmup
        return optim.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, steps - warmup))))
    return optim.lr * optim.lr_factor ** sum(step >= m * steps for m in optim.lr_milestones)


def score(network: SegPoseNet, val: list, objects: list, recipe: Recipe, out: Path) -> dict[str, float]:
    """Evaluate on the held-out images, write the report to ``out``; one log row."""
    data = recipe.data
    [evaluation] = evaluate(
        network.eval(),
        val,
        objects,
        input_size=(data.input_width, data.input_height),
        strategies=STRATEGIES,
        canonical_symmetric=data.canonical_symmetric,
    )
    summary = write_report(evaluation, out)
    network.train()
    row = {}
    for entry in summary["strategies"]:
        row[f"{entry['strategy']} REP-5px"] = entry["REP-5px"]
        row[f"{entry['strategy']} ADD-0.1d"] = entry["ADD-0.1d"]
    with (out / "keypoints.csv").open() as f:
        average = [r for r in csv.DictReader(f) if r["object"] == "average"][0]
    row.update(kp_err_px=float(average["kp err px"]), kp_err_px_median=float(average["kp err px median"]))
    row["conf>0.5"] = float(average["conf>0.5"])
    return row


def main() -> None:
    args = parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    recipe = with_overrides(load_recipe(args.recipe), args.set)
    torch.manual_seed(recipe.seed)
    samples = BopDataset(args.data, recipe.data.split)
    objects = samples.objects
    dataset = TrainingSet(samples, objects, recipe)
    criterion = paper_loss(recipe, training_class_weights(dataset, out / "class_weights.json"))
    network = SegPoseNet(len(objects), recipe.model.num_keypoints, backbone=recipe.model.backbone)
    network = prepare_model(network, recipe.optim)
    optimizer = make_optimizer(network.parameters(), recipe.optim)
    held_out = BopDataset(args.val, "test")
    val = [held_out[i] for i in range(min(args.val_images, len(held_out)))]
    evals = sorted({int(x) for x in args.evals.split(",") if x} | {args.samples})
    batch_size = recipe.optim.batch_size
    if any(e % batch_size for e in evals) or len(dataset) < batch_size:
        raise ValueError(
            f"--samples and --evals must be multiples of the batch size {batch_size}, and the training split "
            f"must hold at least one batch (it holds {len(dataset)} images)"
        )
    steps = args.samples // batch_size
    recent_pos: list[float] = []
    make_loader = epoch_loader(dataset, recipe)  # seeded per epoch, as segpose train
    start, step, epoch = time.time(), 0, 0
    with (out / "log.jsonl").open("a") as log, tqdm(total=steps, desc=out.name) as progress:
        while step < steps:
            for batch in make_loader(epoch):
                for group in optimizer.param_groups:
                    group["lr"] = learning_rate(step, steps, recipe, args.schedule, args.warmup)
                terms = criterion(training_forward(network, batch.images, recipe.optim), batch.cls, batch.kp2d)
                optimizer.zero_grad(set_to_none=True)
                terms.total.backward()
                if recipe.optim.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(network.parameters(), recipe.optim.grad_clip)
                optimizer.step()
                recent_pos = (recent_pos + [float(terms.pos.detach())])[-50:]
                step += 1
                progress.update()
                seen = step * batch_size
                if seen in evals:
                    row = {"samples": seen, "seconds": round(time.time() - start, 1)}
                    row.update(score(network, val, objects, recipe, out / f"eval_{seen}"))
                    row["train L_pos"] = sum(recent_pos) / len(recent_pos)
                    log.write(json.dumps(row) + "\n")
                    log.flush()
                if step == steps:
                    break
            epoch += 1
    torch.save(network.state_dict(), out / "weights.pt")


if __name__ == "__main__":
    main()

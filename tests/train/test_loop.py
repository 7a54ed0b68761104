"""Baseline training runs: files written, resume after an interruption, refusals, export."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from processes import alive, children

from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.model import load_checkpoint
from e2e_segpose.recipe import ModelConfig
from e2e_segpose.train import baseline
from e2e_segpose.train.baseline import epoch_loader, train_baseline
from e2e_segpose.train.dataset import TrainingSet
from e2e_segpose.train.loop import export_weights, install_pretrained

REPO_ROOT = Path(__file__).resolve().parents[2]


def _rows(run_dir):
    with (run_dir / "history.csv").open() as f:
        return list(csv.DictReader(f))


def test_interrupted_training_resumes_to_the_same_weights(tiny_root, tiny_recipe, tmp_path, monkeypatch):
    recipe = tiny_recipe(epochs=3)
    train_baseline(recipe, tiny_root, tmp_path / "straight")
    for name in ("checkpoint.pt", "history.csv", "loss.png", "recipe.json", "class_weights.json"):
        assert (tmp_path / "straight" / name).is_file(), name
    assert [int(r["epoch"]) for r in _rows(tmp_path / "straight")] == [1, 2, 3]

    # the same run, killed in the middle of its third epoch
    real_fit = baseline.fit

    def fit_then_die(run, make_loader, step, resume=False):
        calls = {"n": 0}

        def dying_step(batch):
            calls["n"] += 1
            if calls["n"] == 5:  # 2 batches per epoch: this is the first batch of epoch 3
                raise KeyboardInterrupt
            return step(batch)

        return real_fit(run, make_loader, dying_step, resume=resume)

    monkeypatch.setattr(baseline, "fit", fit_then_die)
    with pytest.raises(KeyboardInterrupt):
        train_baseline(recipe, tiny_root, tmp_path / "resumed")
    monkeypatch.setattr(baseline, "fit", real_fit)
    assert [int(r["epoch"]) for r in _rows(tmp_path / "resumed")] == [1, 2]
    with pytest.raises(ValueError, match="--resume"):
        train_baseline(recipe, tiny_root, tmp_path / "resumed")
    train_baseline(recipe, tiny_root, tmp_path / "resumed", resume=True)
    assert [int(r["epoch"]) for r in _rows(tmp_path / "resumed")] == [1, 2, 3]

    a = load_checkpoint(tmp_path / "straight" / "checkpoint.pt")
    b = load_checkpoint(tmp_path / "resumed" / "checkpoint.pt")
    for (name, x), y in zip(a.network.state_dict().items(), b.network.state_dict().values()):
        torch.testing.assert_close(x, y, msg=name)
    assert a.history[-1]["loss"] == pytest.approx(b.history[-1]["loss"])


def test_training_lowers_the_loss_and_checkpoints_are_self_describing(tiny_root, tiny_recipe, tmp_path):
    history = train_baseline(tiny_recipe(epochs=6, lr=3e-3), tiny_root, tmp_path / "run")
    assert history[-1]["loss"] < 0.9 * history[0]["loss"]
    run = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert run.recipe == tiny_recipe(epochs=6, lr=3e-3) and (run.epoch, len(run.history)) == (5, 6)
    assert [o.obj_id for o in run.objects] == [1, 2, 3, 4, 5, 6]
    assert run.objects[0].keypoints.shape == (8, 3) and run.camera.size == (128, 96)
    assert len(run.class_weights) == 7 and run.optimizer is not None and run.init is None

    exported = export_weights(tmp_path / "run" / "checkpoint.pt", tmp_path / "shared.pt")
    assert exported.stat().st_size < 0.4 * (tmp_path / "run" / "checkpoint.pt").stat().st_size  # Adam: a third
    shared = load_checkpoint(exported)
    assert shared.optimizer is None and shared.epoch == 5
    assert (shared.history, shared.class_weights) == (run.history, run.class_weights)
    installed = install_pretrained(exported, tmp_path / "demo", run.recipe)
    assert [int(r["epoch"]) for r in _rows(tmp_path / "demo")] == list(range(1, 7))
    assert (tmp_path / "demo" / "loss.png").is_file() and installed.is_file()
    other = replace(run.recipe, name="other")
    with pytest.raises(ValueError, match="recipe name"):
        install_pretrained(exported, tmp_path / "demo2", other)
    with pytest.raises(ValueError, match="not a resumable"):
        train_baseline(tiny_recipe(epochs=7, lr=3e-3), tiny_root, tmp_path / "demo", resume=True)


def test_images_of_another_size_than_the_recipe_are_refused(tiny_root, tiny_recipe, tmp_path):
    recipe = tiny_recipe(epochs=1)
    recipe = replace(recipe, data=replace(recipe.data, image_width=160))
    with pytest.raises(ValueError, match="128x96.*160x96"):
        train_baseline(recipe, tiny_root, tmp_path / "run")


def test_warm_start_copies_the_weights_and_refuses_other_networks(tiny_root, tiny_recipe, tmp_path):
    from e2e_segpose.data.bop_dataset import BopDataset
    from e2e_segpose.model import SegPoseNet, save_checkpoint
    from e2e_segpose.train.baseline import initial_weights

    first = tmp_path / "first" / "checkpoint.pt"
    train_baseline(tiny_recipe(epochs=1), tiny_root, first.parent)
    source = load_checkpoint(first)
    objects = BopDataset(tiny_root, "train").objects

    model = SegPoseNet(len(objects), backbone="tiny")
    initial_weights(model, first, objects)
    for (name, x), y in zip(model.state_dict().items(), source.network.state_dict().values()):
        torch.testing.assert_close(x, y, msg=name)

    history = train_baseline(tiny_recipe(epochs=1), tiny_root, tmp_path / "warm", init=first)
    assert load_checkpoint(tmp_path / "warm" / "checkpoint.pt").init == str(first) and len(history) == 1
    assert history[0]["loss"] < source.history[0]["loss"]  # starts where the first run ended
    # resuming reads the run's own checkpoint, not the init file, and keeps the record of it
    first.rename(first.with_name("moved.pt"))
    train_baseline(tiny_recipe(epochs=2), tiny_root, tmp_path / "warm", resume=True, init=first)
    train_baseline(tiny_recipe(epochs=3), tiny_root, tmp_path / "warm", resume=True)
    resumed = load_checkpoint(tmp_path / "warm" / "checkpoint.pt")
    assert resumed.init == str(first) and len(resumed.history) == 3
    first.with_name("moved.pt").rename(first)

    other = save_checkpoint(
        tmp_path / "other.pt", replace(source, network=SegPoseNet(len(objects), num_keypoints=4, backbone="tiny"))
    )
    with pytest.raises(ValueError, match="architecture"):
        initial_weights(model, other, objects)
    with pytest.raises(ValueError, match="objects"):
        initial_weights(model, first, objects[::-1])
    with pytest.raises(FileNotFoundError):
        initial_weights(model, tmp_path / "missing.pt", objects)


def test_bf16_channels_last_forward_matches_float32_and_trains(tiny_root, tiny_recipe, tmp_path):
    """The fast CPU settings change the arithmetic, not the network: the convolutions run in bfloat16,
    the outputs come back float32 within bfloat16 rounding of the plain forward pass, and a run
    trains and checkpoints as any other."""
    from e2e_segpose.model import SegPoseNet
    from e2e_segpose.recipe import OptimConfig
    from e2e_segpose.train.baseline import prepare_model, training_forward

    torch.manual_seed(0)
    net = SegPoseNet(3, 8, backbone="tiny").eval()
    images = torch.rand(2, 3, 64, 96)
    plain = training_forward(net, images, OptimConfig())
    fast_optim = OptimConfig(precision="bf16", channels_last=True)
    conv_dtypes = []
    hook = net.encoder.stem.conv.register_forward_hook(lambda module, args, out: conv_dtypes.append(out.dtype))
    fast = training_forward(prepare_model(net, fast_optim), images, fast_optim)
    hook.remove()
    assert conv_dtypes == [torch.bfloat16]
    assert fast.kp_offsets.dtype == torch.float32 and fast.seg_logits.dtype == torch.float32
    assert net.encoder.stem.conv.weight.is_contiguous(memory_format=torch.channels_last)
    for a, b in ((plain.seg_logits, fast.seg_logits), (plain.kp_offsets, fast.kp_offsets)):
        torch.testing.assert_close(b, a, atol=0.05 * a.abs().max().item(), rtol=0.0)

    recipe = tiny_recipe(epochs=2)
    recipe = replace(recipe, optim=replace(recipe.optim, precision="bf16", channels_last=True))
    history = train_baseline(recipe, tiny_root, tmp_path / "fast")
    assert history[-1]["loss"] < history[0]["loss"]
    assert load_checkpoint(tmp_path / "fast" / "checkpoint.pt").recipe.optim.precision == "bf16"


def test_the_shipped_demo_checkpoint_installs_under_the_shipped_demo_recipe(tmp_path):
    """`make demo` installs train/pretrained/demo.pt under train/recipes/demo.toml: they must agree, and
    the checkpoint is what `make demo-network` trains: the demo recipe, resumed to the epochs that its
    last `--resume --epochs N` line names (each line resumes the run to more epochs than the last)."""
    import re
    from pathlib import Path

    from e2e_segpose.train.recipe_files import load_recipe

    root = Path(__file__).resolve().parents[2]
    target = (root / "Makefile").read_text().split("\ndemo-network:")[1].split("\n\n")[0]
    assert "demo --out $(DEMO_NET_OUT) --n-train 6000" in target
    demo = load_recipe("demo")
    stages = [int(n) for n in re.findall(r"train demo .*--resume --epochs (\d+)", target)]
    assert stages and stages == sorted(set(stages)) and stages[0] > demo.optim.epochs, stages
    epochs = stages[-1]
    installed = install_pretrained(root / "train" / "pretrained" / "demo.pt", tmp_path, demo)
    checkpoint = load_checkpoint(installed)
    assert checkpoint.recipe.data.canonical_symmetric and checkpoint.network.backbone == demo.model.backbone
    assert checkpoint.recipe == replace(demo, optim=replace(demo.optim, epochs=epochs))
    assert len(_rows(tmp_path)) == epochs


def test_resuming_with_another_recipe_is_refused_naming_what_differs(tiny_root, tiny_recipe, tmp_path):
    run = tmp_path / "run"
    train_baseline(tiny_recipe(epochs=1), tiny_root, run)
    written = ("checkpoint.pt", "history.csv", "recipe.json")
    before = {name: (run / name).read_bytes() for name in written}
    allowed = r"only optim.epochs and optim.num_workers may change"
    with pytest.raises(ValueError, match=rf"another recipe \(optim.lr 0.001 -> 0.003\): .*{allowed}"):
        train_baseline(tiny_recipe(epochs=2, lr=3e-3), tiny_root, run, resume=True)
    darknet = replace(tiny_recipe(epochs=2), model=ModelConfig(backbone="darknet53"))
    with pytest.raises(ValueError, match=r"\(model.backbone 'tiny' -> 'darknet53'\)"):  # not a state-dict mismatch
        train_baseline(darknet, tiny_root, run, resume=True)
    assert {name: (run / name).read_bytes() for name in written} == before

    # more epochs, another number of loader processes: the same run, continued
    history = train_baseline(tiny_recipe(epochs=2, num_workers=1), tiny_root, run, resume=True)
    assert [row["epoch"] for row in history] == [1, 2] and [int(r["epoch"]) for r in _rows(run)] == [1, 2]
    assert load_checkpoint(run / "checkpoint.pt").recipe == tiny_recipe(epochs=2, num_workers=1)


def test_resume_without_a_checkpoint_says_that_it_starts_a_new_run(tiny_root, tiny_recipe, tmp_path, capsys):
    capsys.readouterr()
    history = train_baseline(tiny_recipe(epochs=1), tiny_root, tmp_path / "fresh", resume=True)
    assert f"no checkpoint.pt in {tmp_path / 'fresh'} to resume; starting a new run" in capsys.readouterr().err
    assert len(history) == 1


class _SigintProbe(TrainingSet):
    """A training set whose items say, in ``indices``, whether the process loading them ignores SIGINT."""

    def __getitem__(self, index):
        item = super().__getitem__(index)
        item["indices"] = torch.tensor(signal.getsignal(signal.SIGINT) is signal.SIG_IGN)
        return item


def test_loader_workers_leave_ctrl_c_to_the_training_process(tiny_root, tiny_recipe):
    samples = BopDataset(tiny_root, "train")
    recipe = tiny_recipe(num_workers=1)
    batch = next(iter(epoch_loader(_SigintProbe(samples, samples.objects, recipe), recipe)(0)))
    assert batch.indices.tolist() == [True, True]
    assert signal.getsignal(signal.SIGINT) is not signal.SIG_IGN  # this process still gets KeyboardInterrupt


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ctrl_c_stops_training_and_its_loader_workers_in_one_line(tiny_root, tiny_recipe, tiny_recipe_file, tmp_path):
    recipe, out = tiny_recipe_file(tmp_path / "tiny.toml", epochs=40, num_workers=2), tmp_path / "run"
    command = [sys.executable, "-m", "e2e_segpose.cli", "train", str(recipe), "--data", str(tiny_root)]
    command += ["--out", str(out)]
    proc = subprocess.Popen(
        command, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
    )
    try:
        workers: set[int] = set()
        deadline = time.monotonic() + 300  # generous: a loaded machine
        while proc.poll() is None and time.monotonic() < deadline:  # an epoch after the first, its workers loading
            workers = children(proc.pid) if (out / "checkpoint.pt").exists() else set()
            if len(workers) >= 2:
                break
            time.sleep(0.005)
        os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C in a terminal: to the whole process group
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    lines = [line.strip() for line in err.decode().replace("\r", "\n").splitlines()]
    messages = [line for line in lines if line and "it/s" not in line and "s/it" not in line]  # not progress bars
    assert len(workers) >= 2
    assert messages == ["segpose train: interrupted; re-run the same command with --resume to resume"], lines
    time.sleep(0.5)
    assert not [pid for pid in workers if alive(pid)]
    done = len(_rows(out))
    history = train_baseline(tiny_recipe(epochs=done + 1), tiny_root, out, resume=True)
    assert [row["epoch"] for row in history] == list(range(1, done + 2))

"""Training on several processes (``torchrun``; gloo on the CPU here): one process's result, resume, refusals.

Why two processes are compared with one process that splits its batch. DistributedDataParallel
averages the gradients of the processes, each computed on its own batch; process ``r``'s ``k``-th
batch holds items ``r, r + 2, ...`` of the ``k``-th batch of one process with twice the batch size
(:func:`e2e_segpose.train.distributed.shard_sampler`). The paper's losses are means over the cells
of a batch (:mod:`e2e_segpose.losses`) and batch normalisation normalises over a batch, so two
processes do not minimise the loss of the combined batch: they minimise the mean of the two
halves' losses, each half through its own batch statistics, which is the paper's one-GPU recipe
applied to each half. The training keeps it so (no SyncBatchNorm, no loss normalised across
processes, which would change the per-GPU recipe and cost a collective per layer), and the
reference here is one process that takes the combined batch, splits it into the two processes'
halves and steps on the mean of their losses. Batch-norm running statistics are process 0's
(DDP broadcasts its buffers before each forward pass): the reference updates them with half 0
only, forwarding half 1 on a copy.

The module also runs as a ``torchrun`` worker script (``__main__`` below): ``segpose`` with
process 1 killed as the second epoch starts, for the resume test.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from dataclasses import fields, replace
from pathlib import Path

import pytest
import torch
from torch.func import functional_call

from e2e_segpose.cli import main
from e2e_segpose.model import load_checkpoint
from e2e_segpose.train import baseline, distributed

REPO_ROOT = Path(__file__).resolve().parents[2]
PROCESSES = 2


def test_the_shards_of_the_processes_together_are_one_process_batches():
    seed, epoch, size = 7, 3, 11
    order = torch.randperm(size, generator=torch.Generator().manual_seed(seed + epoch)).tolist()
    for processes in (1, 2, 3):
        shards = [
            list(distributed.shard_sampler(size, seed, epoch, process=r, processes=processes))
            for r in range(processes)
        ]
        used = order[: size - size % processes]
        assert shards == [used[r::processes] for r in range(processes)]
        batch = 2  # the k-th batches of the processes are the k-th batch of one process with batches of 2N
        for k in range(len(used) // (batch * processes)):
            together = sorted(i for shard in shards for i in shard[k * batch : (k + 1) * batch])
            assert together == sorted(order[k * batch * processes : (k + 1) * batch * processes])
    assert list(distributed.shard_sampler(size, seed, epoch + 1, process=0, processes=1)) != order


def test_the_launch_is_read_from_the_torchrun_environment():
    launch = distributed.launch_from_env
    assert launch({}) is None and launch({"WORLD_SIZE": "1", "RANK": "0", "LOCAL_RANK": "0"}) is None
    assert launch({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1"}) == distributed.Launch(3, 1, 4)
    with pytest.raises(ValueError, match="WORLD_SIZE is 2 but LOCAL_RANK is not set"):
        launch({"WORLD_SIZE": "2", "RANK": "0"})
    with pytest.raises(ValueError, match="RANK must be an integer, got 'x'"):
        launch({"WORLD_SIZE": "2", "RANK": "x", "LOCAL_RANK": "0"})
    with pytest.raises(ValueError, match=r"RANK 2 and LOCAL_RANK 0 must lie in \[0, WORLD_SIZE 2\)"):
        launch({"WORLD_SIZE": "2", "RANK": "2", "LOCAL_RANK": "0"})


def test_a_device_that_does_not_fit_the_process_is_refused(monkeypatch):
    launch = distributed.Launch(rank=1, local_rank=1, world_size=2)
    assert distributed.process_device("cpu", launch) == torch.device("cpu")
    with pytest.raises(ValueError, match="'cuda' \\(backend nccl\\) or 'cpu' \\(backend gloo\\), not 'meta'"):
        distributed.process_device("meta", launch)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert distributed.process_device(None, launch) == distributed.process_device("cuda", launch)
    assert distributed.process_device("cuda", launch) == torch.device("cuda", 1)
    with pytest.raises(ValueError, match="process 1 trains on cuda:LOCAL_RANK = cuda:1; pass --device cuda"):
        distributed.process_device("cuda:0", launch)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ValueError, match="LOCAL_RANK 1: this machine has 1 visible GPU"):
        distributed.process_device("cuda", launch)


def test_a_split_smaller_than_one_step_of_all_processes_is_refused(monkeypatch):
    distributed.check_shard_batch(3, 4)  # one process: a single short batch, as ever
    monkeypatch.setattr(distributed, "world_size", lambda: 2)
    distributed.check_shard_batch(8, 4)
    with pytest.raises(ValueError, match=r"has 7 images, fewer than the 2 processes x \[optim\] batch_size 4"):
        distributed.check_shard_batch(7, 4)


def test_a_running_process_group_that_does_not_fit_the_launch_is_refused(tmp_path, monkeypatch):
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'rendezvous'}", rank=0, world_size=1)
    try:
        monkeypatch.setenv("WORLD_SIZE", "2")
        monkeypatch.setenv("RANK", "0")
        monkeypatch.setenv("LOCAL_RANK", "0")
        with pytest.raises(ValueError, match=r"\('gloo', 1, 0\) does not fit device cpu .*WORLD_SIZE 2, RANK 0"):
            with distributed.process_group("cpu"):
                pass
        assert dist.is_initialized()  # the caller's group is left running
    finally:
        dist.destroy_process_group()


def test_finetuning_refuses_torchrun(tiny_root, tmp_path, monkeypatch):
    from e2e_segpose.train.finetune import finetune, load_e2e_recipe

    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("LOCAL_RANK", "0")
    recipe, config = load_e2e_recipe("e2e_demo")
    with pytest.raises(ValueError, match=r"finetune e2e_demo: this training mode runs in one process, but torchrun"):
        finetune(REPO_ROOT / "train" / "pretrained" / "demo.pt", recipe, config, tiny_root, tmp_path / "run")
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def _shard(batch, process: int):
    """Process ``process``'s part of a combined batch (its items ``process, process + N, ...``)."""
    return type(batch)(**{f.name: getattr(batch, f.name)[process::PROCESSES] for f in fields(batch)})


def _reference(root: Path, recipe, epochs: int, cache: Path) -> list[dict[str, torch.Tensor]]:
    """One process, combined batches split into the processes' halves (module docstring); the weights
    after each epoch."""
    from e2e_segpose.data.bop_dataset import BopDataset
    from e2e_segpose.model import SegPoseNet
    from e2e_segpose.train.baseline import (
        epoch_loader,
        make_optimizer,
        paper_loss,
        step_decay,
        training_class_weights,
        training_forward,
    )
    from e2e_segpose.train.dataset import TrainingSet

    torch.manual_seed(recipe.seed)
    samples = BopDataset(root, recipe.data.split)
    dataset = TrainingSet(samples, samples.objects, recipe)
    criterion = paper_loss(recipe, training_class_weights(dataset, cache))
    model = SegPoseNet(len(samples.objects), recipe.model.num_keypoints, backbone=recipe.model.backbone)
    optimizer = make_optimizer(model.parameters(), recipe.optim)
    combined = replace(recipe, optim=replace(recipe.optim, batch_size=PROCESSES * recipe.optim.batch_size))
    loaders, lr_at, weights = epoch_loader(dataset, combined), step_decay(recipe.optim), []
    for epoch in range(epochs):
        torch.manual_seed(recipe.seed + epoch)
        for group in optimizer.param_groups:
            group["lr"] = lr_at(epoch)
        model.train()
        for batch in loaders(epoch):
            losses = []
            for process in range(PROCESSES):
                part = _shard(batch, process)
                if process == 0:
                    output = training_forward(model, part.images, recipe.optim)
                else:  # batch statistics of its own half; the running statistics stay process 0's
                    state = {**dict(model.named_parameters()), **{k: b.clone() for k, b in model.named_buffers()}}
                    output = functional_call(model, state, (part.images,)).float()
                losses.append(criterion(output, part.cls, part.kp2d).total)
            optimizer.zero_grad()
            (sum(losses) / PROCESSES).backward()  # DistributedDataParallel averages the gradients
            optimizer.step()
        weights.append({k: v.detach().clone() for k, v in model.state_dict().items()})
    return weights


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _torchrun(*program: str, timeout: float = 300) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={PROCESSES}"]
    command += ["--master_addr=127.0.0.1", f"--master_port={_free_port()}", *program]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(command, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def _assert_weights(checkpoint: Path, expected: dict[str, torch.Tensor]) -> None:
    got = load_checkpoint(checkpoint).network.state_dict()
    assert list(got) == list(expected)
    for name, value in expected.items():
        torch.testing.assert_close(got[name], value, rtol=1e-4, atol=1e-5, msg=name)


def test_two_processes_train_as_one_and_resume_after_a_kill(tiny_root, tiny_recipe, tiny_recipe_file, tmp_path):
    """Process 1 is killed as epoch 2 starts (after epoch 1's checkpoint), and the run is resumed.

    The reference (module docstring) is the uninterrupted run: the checkpoint of epoch 1 holds its
    weights after epoch 1, and the resumed run ends with its weights after epoch 2 (one torchrun
    run fewer than also training two processes straight through; on this machine the weights agree
    to the last bit, and one process with the combined batch instead differs by 4e-3).
    """
    # 2 steps per epoch on the 4 images
    recipe_file, out = tiny_recipe_file(tmp_path / "tiny.toml", epochs=2, batch_size=1), tmp_path / "run"
    command = ["train", str(recipe_file), "--data", str(tiny_root), "--out", str(out), "--device", "cpu"]
    recipe = tiny_recipe(epochs=2, batch_size=1)
    reference = _reference(tiny_root, recipe, 2, tmp_path / "class_weights.json")

    killed = _torchrun(__file__, *command)
    assert killed.returncode != 0, killed.stderr
    assert [row["epoch"] for row in load_checkpoint(out / "checkpoint.pt").history] == [1]
    assert (out / "class_weights.json").read_text() == (tmp_path / "class_weights.json").read_text()
    _assert_weights(out / "checkpoint.pt", reference[0])

    resumed = _torchrun("-m", "e2e_segpose.cli", *command, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    _assert_weights(out / "checkpoint.pt", reference[1])
    # the main process alone prints, logs and writes
    assert resumed.stdout.count("train tiny epoch 2/2: loss=") == 1 and "epoch 1/2: loss=" not in resumed.stdout
    assert resumed.stdout.count("trained 2 epochs") == 1
    assert (out / "history.csv").read_text().count("\n") == 3  # header and two epochs


def _kill_process_1_as_epoch_2_starts() -> None:
    """Make ``segpose train`` in process 1 SIGKILL itself when it asks for the second epoch's data."""
    real_fit = baseline.fit

    def fit(run, make_loader, step, resume=False):
        def loader(epoch):
            if epoch == 1 and distributed.rank() == 1:
                os.kill(os.getpid(), signal.SIGKILL)
            return make_loader(epoch)

        return real_fit(run, loader, step, resume=resume)

    baseline.fit = fit


if __name__ == "__main__":  # a torchrun worker: segpose with process 1 killed (the resume test)
    _kill_process_1_as_epoch_2_starts()
    sys.exit(main(sys.argv[1:]))

"""A training run's folder: a full disk, a killed writer's leftovers, a history without its checkpoint,
two runs at once, and refusals that write nothing."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from faults import fill_disk

from e2e_segpose.cli import main
from e2e_segpose.files import LOCK_NAME, TEMP_MARKER, folder_lock

REPO_ROOT = Path(__file__).resolve().parents[2]


def _error_line(capsys) -> str:
    """The one message on stderr (progress bars aside), checked to come without a traceback."""
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [line for line in err.replace("\r", "\n").splitlines() if line.startswith("segpose")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def train_args(tiny_root, tiny_recipe_file, tmp_path):
    """``segpose train`` of one tiny epoch into ``tmp_path/run``: ``(argv, out)``."""
    recipe = tiny_recipe_file(tmp_path / "tiny.toml", epochs=1)
    out = tmp_path / "run"
    return ["train", str(recipe), "--data", str(tiny_root), "--out", str(out)], out


def test_a_full_disk_at_the_first_checkpoint_is_one_line_and_exit_2(train_args, monkeypatch, capsys):
    argv, out = train_args
    fill_disk(monkeypatch, out, budget=20_000)  # room for recipe.json and class_weights.json, not the checkpoint
    assert main(argv) == 2
    full = f"segpose train: error: cannot write {out / 'checkpoint.pt'}: No space left on device"
    assert _error_line(capsys) == full
    assert sorted(p.name for p in out.iterdir()) == ["class_weights.json", "recipe.json"]  # no partial file


def _dead_pid() -> int:
    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    return int(ended.stdout)


def test_a_killed_writers_leftovers_go_and_a_history_without_checkpoint_needs_force(train_args, capsys):
    argv, out = train_args
    out.mkdir()
    (out / f".checkpoint.pt{TEMP_MARKER}{_dead_pid()}-0a1b2c3d").write_bytes(b"half a checkpoint")
    (out / "history.csv").write_text("epoch,lr,seconds,loss\n1,0.001,1.0,2.5\n2,0.001,1.0,2.0\n")
    for extra, why in (([], "a new run would overwrite it"), (["--resume"], "--resume has nothing to resume")):
        assert main(argv + extra) == 2
        assert _error_line(capsys) == (
            f"segpose train: error: {out} holds a training history (history.csv) but no checkpoint.pt: {why}; "
            "pass --force to start a new run over it, or use another --out"
        )
        assert sorted(p.name for p in out.iterdir()) == ["history.csv"]  # the dead writer's file removed
    assert main(argv + ["--resume", "--force"]) == 0
    assert (out / "checkpoint.pt").is_file() and len((out / "history.csv").read_text().splitlines()) == 2
    assert not (out / LOCK_NAME).exists()


def test_a_refused_run_writes_nothing(train_args, tmp_path, capsys):
    argv, out = train_args
    (tmp_path / "not_a_checkpoint.pt").write_bytes(b"just bytes")
    assert main(argv + ["--init", str(tmp_path / "not_a_checkpoint.pt")]) == 2
    assert "is not a checkpoint" in _error_line(capsys)
    assert not out.exists()


def test_two_runs_on_one_out_the_second_is_refused_in_one_line(tiny_root, tiny_recipe_file, tmp_path):
    recipe, out = tiny_recipe_file(tmp_path / "tiny.toml", epochs=1000), tmp_path / "run"
    command = [sys.executable, "-m", "e2e_segpose.cli", "--threads", "1", "train", str(recipe)]
    command += ["--data", str(tiny_root), "--out", str(out)]
    # started together: whichever takes the folder first trains, the other is refused
    runs = [
        subprocess.Popen(
            command + extra, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
        )
        for extra in ([], ["--resume"])
    ]
    try:
        deadline = time.monotonic() + 120
        while all(run.poll() is None for run in runs) and time.monotonic() < deadline:
            time.sleep(0.05)
        refused = next(run for run in runs if run.poll() is not None)
        training = next(run for run in runs if run is not refused)
        err = refused.stderr.read().decode()
        assert refused.returncode == 2 and training.poll() is None, err
        assert err.strip() == (
            f"segpose train: error: {out} is in use by another training run (process {training.pid}); "
            "wait until it ends, or use another folder"
        )
    finally:
        for run in runs:
            if run.poll() is None:
                os.killpg(run.pid, signal.SIGKILL)
            run.wait()
    with folder_lock(out):  # the killed run's lock went with it
        pass

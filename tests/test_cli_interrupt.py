"""Ctrl-C and SIGTERM in a command: one line (with how to resume where the command resumes), exit 130 / 143."""

from __future__ import annotations

import csv
import multiprocessing
import os
import re
import signal
import sys
import time

import pytest

from e2e_segpose.cli import main
from e2e_segpose.synth.generate import ImageMaker
from e2e_segpose.train import baseline


def _interrupted_line(capsys) -> str:
    """The stderr line of the interruption, checked to be the only message (progress bars aside)."""
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("segpose") == 1, err
    line = err[err.index("segpose") :]
    assert line.endswith("\n") and line.count("\n") == 1, repr(err)
    return line.strip()


def _sigterm() -> None:
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(1)  # the handler raises here, at once


def test_train_stopped_by_ctrl_c_then_sigterm_says_how_to_resume_and_resumes(
    tiny_root, tiny_recipe_file, tmp_path, monkeypatch, capsys
):
    tiny_recipe_file(tmp_path / "tiny.toml", epochs=3)
    out = tmp_path / "run"
    argv = ["train", str(tmp_path / "tiny.toml"), "--data", str(tiny_root), "--out", str(out)]
    real_fit = baseline.fit

    def fit_stopped_by(stop, at_step):
        def fit(run, make_loader, step, resume=False):
            calls = {"n": 0}

            def stopping_step(batch):
                calls["n"] += 1
                if calls["n"] == at_step:
                    stop()
                return step(batch)

            return real_fit(run, make_loader, stopping_step, resume=resume)

        return fit

    def ctrl_c():
        raise KeyboardInterrupt

    monkeypatch.setattr(baseline, "fit", fit_stopped_by(ctrl_c, 5))  # 2 batches an epoch: in epoch 3
    assert main(argv) == 130
    assert _interrupted_line(capsys) == "segpose train: interrupted; re-run the same command with --resume to resume"
    monkeypatch.setattr(baseline, "fit", fit_stopped_by(_sigterm, 1))  # epoch 3 again
    assert main(argv + ["--resume"]) == 143
    assert _interrupted_line(capsys) == "segpose train: interrupted; re-run the same command to resume"
    monkeypatch.setattr(baseline, "fit", real_fit)
    assert main(argv + ["--resume"]) == 0
    with (out / "history.csv").open() as f:
        assert [int(row["epoch"]) for row in csv.DictReader(f)] == [1, 2, 3]


def test_synth_stopped_by_sigterm_says_how_to_resume(tmp_path, monkeypatch, capsys):
    real_render = ImageMaker._render

    def render_until_3(self, index):
        if index == 3:
            _sigterm()
        return real_render(self, index)

    monkeypatch.setattr(ImageMaker, "_render", render_until_3)
    argv = ["synth", "--out", str(tmp_path / "s"), "--n", "4", "--width", "64", "--height", "48", "--quiet"]
    assert main(argv) == 143
    assert _interrupted_line(capsys) == "segpose synth: interrupted; re-run the same command to resume"
    monkeypatch.setattr(ImageMaker, "_render", real_render)
    assert main(argv) == 0
    generated, kept = map(int, re.search(r"(\d+) images? generated, (\d+) already", capsys.readouterr().out).groups())
    assert generated + kept == 4 and kept > 0


def test_a_command_that_does_not_resume_says_only_interrupted(tmp_path, monkeypatch, capsys):
    import e2e_segpose.train.loop

    def export_weights(source, destination):
        raise KeyboardInterrupt

    monkeypatch.setattr(e2e_segpose.train.loop, "export_weights", export_weights)
    (tmp_path / "c.pt").write_bytes(b"stubbed")
    assert main(["export", str(tmp_path / "c.pt"), str(tmp_path / "w.pt")]) == 130
    assert _interrupted_line(capsys) == "segpose export: interrupted"


def _exit_with_sigterm_disposition() -> None:
    sys.exit(0 if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL else 1)


def test_a_forked_worker_keeps_the_default_sigterm_and_the_handler_is_restored(tmp_path, monkeypatch):
    import e2e_segpose.train.loop

    before = signal.getsignal(signal.SIGTERM)
    exit_codes = []

    def export_weights(source, destination):  # runs inside main, with its SIGTERM handler
        fork = multiprocessing.get_context("fork")
        for target, args in ((_exit_with_sigterm_disposition, ()), (time.sleep, (30,))):
            worker = fork.Process(target=target, args=args)
            worker.start()
            if target is time.sleep:
                worker.terminate()  # SIGTERM
            worker.join(20)
            exit_codes.append(worker.exitcode)
        return destination

    monkeypatch.setattr(e2e_segpose.train.loop, "export_weights", export_weights)
    (tmp_path / "c.pt").write_bytes(b"stubbed")
    (tmp_path / "w.pt").write_bytes(b"written")
    assert main(["export", str(tmp_path / "c.pt"), str(tmp_path / "w.pt")]) == 0
    assert exit_codes == [0, -signal.SIGTERM]  # SIG_DFL in the child: killed by the signal, no traceback
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.fixture(autouse=True)
def _no_stray_sigterm_handler():
    before = signal.getsignal(signal.SIGTERM)
    yield
    signal.signal(signal.SIGTERM, before)

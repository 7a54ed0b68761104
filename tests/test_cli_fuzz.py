"""Every subcommand's arguments swept with bad values: exit status 2, one line naming the argument, no traceback.

The sweep runs :func:`e2e_segpose.cli.main` in-process. Whatever would start real work (reading a
checkpoint, a dataset, synthesising, training) raises :class:`WorkStarted` instead, so a bad value
must be refused before any of it, and the base command lines are checked to reach that work (so
that each refusal is the bad value's doing). No case may leave its ``--out`` folder behind.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from e2e_segpose.cli import main


class WorkStarted(Exception):
    """Raised where a command would start real work."""


def _refuse(*args, **kwargs):
    raise WorkStarted


@pytest.fixture
def paths(tmp_path, monkeypatch):
    """Placeholder inputs (never read: the work is stubbed) and the output paths of a command line."""
    import e2e_segpose.data.bop_dataset
    import e2e_segpose.model.checkpoint
    import e2e_segpose.reports.authors_report
    import e2e_segpose.reports.checkpoint_eval
    import e2e_segpose.reports.comparison
    import e2e_segpose.reports.demo_report
    import e2e_segpose.synth.generate
    import e2e_segpose.synth.paste
    import e2e_segpose.train.baseline
    import e2e_segpose.train.finetune

    monkeypatch.setattr(e2e_segpose.model.checkpoint, "read_weights_only", _refuse)
    for module in (
        e2e_segpose.data.bop_dataset,
        e2e_segpose.reports.checkpoint_eval,
        e2e_segpose.reports.comparison,
        e2e_segpose.reports.demo_report,
        e2e_segpose.reports.authors_report,
    ):
        monkeypatch.setattr(module, "BopDataset", _refuse)
    monkeypatch.setattr(e2e_segpose.synth.generate, "generate_split", _refuse)
    monkeypatch.setattr(e2e_segpose.synth.paste, "paste_split", _refuse)
    monkeypatch.setattr(e2e_segpose.train.baseline, "train_baseline", _refuse)
    monkeypatch.setattr(e2e_segpose.train.finetune, "finetune", _refuse)
    (tmp_path / "data").mkdir()
    (tmp_path / "ckpt.pt").write_bytes(b"stubbed")
    (tmp_path / "afile").write_text("a file")
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "im.png")
    return {
        "CKPT": str(tmp_path / "ckpt.pt"),
        "DATA": str(tmp_path / "data"),
        "IMG": str(tmp_path / "im.png"),
        "OUT": str(tmp_path / "out"),
        "DEST": str(tmp_path / "out" / "w.pt"),
        "RES": str(tmp_path / "out" / "results.md"),
        "FILE": str(tmp_path / "afile"),
        "MISSING": str(tmp_path / "missing"),
        "UNDER_FILE": str(tmp_path / "afile" / "x"),
        "BOP_CSV": str(tmp_path / "out" / "segpose_lmo-test.csv"),
    }


BASE = {
    "synth": ["--out", "OUT", "--n", "1"],
    "paste": ["--source", "DATA", "--out", "OUT", "--n", "1"],
    "train": ["demo", "--data", "DATA", "--out", "OUT"],
    "finetune": ["CKPT", "e2e_demo", "--data", "DATA", "--out", "OUT"],
    "eval": ["CKPT", "--data", "DATA", "--out", "OUT"],
    "predict": ["CKPT", "IMG", "--out", "OUT"],
    "export": ["CKPT", "DEST"],
    "demo": ["--out", "OUT"],
    "compare": ["--baseline", "CKPT", "--data", "DATA", "--out", "OUT", "--results", "RES"],
}

# bad values by kind of argument; FILE, MISSING, UNDER_FILE... are replaced by paths
POSITIVE = ["", "0", "-1", "1.5", "nan", "x"]
NON_NEGATIVE = ["", "-1", "nan", "x"]
PROBABILITY = ["", "-0.1", "7", "nan", "inf", "x"]
CAMERA = ["", "0,0,160,120", "-300,300,64,48", "nan,300,64,48", "300,300,inf,48", "300,300,64", "a,b,c,d"]
IN_FILE = ["", "MISSING", "DATA"]
IN_DIR = ["", "MISSING", "FILE"]
OUT_DIR = ["", "FILE", "UNDER_FILE"]
OUT_FILE = ["", "DATA", "UNDER_FILE"]
STRATEGIES = ["", ",", "X", "B-0", "NF,nf"]
STRATEGY = ["", "X", "B-0", "oracle", "wpnp-oracle"]
DEVICE = ["", "bogus", "cuda:x"]
RECIPE = ["", "MISSING"]
BOP_CSV = OUT_FILE + ["seg_pose_lmo-test.csv", "segpose.csv", "segpose_lm-o-test.csv"]

SWEEP = {
    "synth": {
        "--out": OUT_DIR,
        "--n": POSITIVE,
        "--seed": NON_NEGATIVE,
        "--workers": POSITIVE,
        "--models": IN_DIR,
        "--backgrounds": IN_DIR,
        "--width": POSITIVE,
        "--height": POSITIVE,
        "--camera": CAMERA,
        "--min-objects": POSITIVE + ["9"],  # 9 > the default --max-objects 8
        "--max-objects": POSITIVE + ["2"],  # 2 < the default --min-objects 3
        "--occlusion": ["", "x"],
        "--rotations": ["", "x"],
        "--image-format": ["", "bmp"],
    },
    "paste": {
        "--source": IN_DIR,
        "--out": OUT_DIR,
        "--n": POSITIVE,
        "--seed": NON_NEGATIVE,
        "--obj-ids": ["", "0", "1,x", "-1"],
        "--unit": ["", "x"],
        "--scale": ["", "1", "0,1", "2,1", "nan,1", "1,inf", "a,b"],
        "--max-angle": ["", "-1", "181", "nan", "x"],
        "--backgrounds": IN_DIR,
        "--width": POSITIVE,
        "--height": POSITIVE,
        "--camera": CAMERA,
        "--min-objects": POSITIVE + ["9"],
        "--max-objects": POSITIVE + ["2"],
        "--image-format": ["", "bmp"],
    },
    "train": {
        0: RECIPE,
        "--data": IN_DIR,
        "--out": OUT_DIR,
        "--device": DEVICE,
        "--epochs": POSITIVE,
        "--seed": NON_NEGATIVE,
        "--init": IN_FILE,
    },
    "finetune": {
        0: IN_FILE,
        1: RECIPE + ["demo"],  # a recipe without an [e2e] table
        "--data": IN_DIR,
        "--out": OUT_DIR,
        "--device": DEVICE,
        "--epochs": POSITIVE,
        "--seed": NON_NEGATIVE,
    },
    "eval": {
        0: IN_FILE,
        "--data": IN_DIR,
        "--out": OUT_DIR,
        "--strategies": STRATEGIES,
        "--max-images": POSITIVE,
        "--device": DEVICE,
        "--seed": NON_NEGATIVE,
        "--conf-threshold": PROBABILITY,
        "--bop-csv": BOP_CSV,
        "--batch-size": POSITIVE,
    },
    "predict": {
        0: IN_FILE,
        1: IN_FILE,
        "--out": OUT_DIR,
        "--strategy": STRATEGY,
        "--camera": CAMERA,
        "--conf-threshold": PROBABILITY,
        "--device": DEVICE,
        "--bop-csv": BOP_CSV + ["BOP_CSV"],  # a good name, but IMG is not a BOP image path
    },
    "export": {0: IN_FILE, 1: OUT_FILE},
    "demo": {
        "--out": OUT_DIR,
        "--recipe": RECIPE,
        "--n-train": POSITIVE,
        "--n-test": POSITIVE,
        "--epochs": POSITIVE,
        "--workers": POSITIVE,
        "--figures": NON_NEGATIVE,
        "--strategies": STRATEGIES,
        "--relaxed-conf": PROBABILITY,
        "--pretrained": IN_FILE,
        "--device": DEVICE,
        "--rotations": ["", "x"],
        "--batch-size": POSITIVE,
    },
    "compare": {
        "--baseline": IN_FILE,
        "--recipe": RECIPE + ["demo"],
        "--data": IN_DIR,
        "--out": OUT_DIR,
        "--results": OUT_FILE,
        "--strategies": STRATEGIES,
        "--conf-threshold": PROBABILITY,
        "--device": DEVICE,
        "--batch-size": POSITIVE,
    },
}

# how the message names an argument where that is not its option: positionals, and the recipe whose
# content (no [e2e] table) is refused when it is read
NAMED_AS = {
    ("compare", "--recipe"): "recipe",
    ("train", 0): "recipe",
    ("finetune", 0): "checkpoint",
    ("finetune", 1): "recipe",
    ("eval", 0): "checkpoint",
    ("predict", 0): "checkpoint",
    ("predict", 1): "images",
    ("export", 0): "checkpoint",
    ("export", 1): "destination",
}

CASES = [
    pytest.param(command, arg, value, id=f"{command} {arg} {value!r}")
    for command, args in SWEEP.items()
    for arg, values in args.items()
    for value in values
]


def _argv(command: str, arg: str | int, value: str, paths: dict[str, str]) -> list[str]:
    argv = list(BASE[command])
    if isinstance(arg, int):  # the base command lines start with their positionals
        argv[arg] = value
    elif arg in argv:
        argv[argv.index(arg) + 1] = value
    else:
        argv += [arg, value]
    return [command] + [paths.get(a, a) for a in argv]


@pytest.mark.parametrize("command", sorted(BASE))
def test_the_base_command_lines_reach_the_work(command, paths, capsys):
    with pytest.raises(WorkStarted):
        main([command] + [paths.get(a, a) for a in BASE[command]])


@pytest.mark.parametrize("command, arg, value", CASES)
def test_a_bad_value_is_one_line_naming_the_argument(command, arg, value, paths, capsys):
    assert main(_argv(command, arg, value, paths)) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert "Traceback" not in captured.err and len(lines) == 1, captured.err
    assert lines[0].startswith(f"segpose {command}: error: "), lines[0]
    assert NAMED_AS.get((command, arg), arg) in lines[0], lines[0]
    assert not Path(paths["OUT"]).exists()

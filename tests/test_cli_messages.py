"""What the command line says about bad files and options, and the options every command shares."""

from __future__ import annotations

import json
import re

import pytest
import torch

from e2e_segpose.cli import build_parser, main
from e2e_segpose.commands._shared import STRATEGY_FORMS
from e2e_segpose.fusion.types import parse_strategy


def _one_error_line(capsys, command: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"segpose {command}: error: "), err
    return err.strip()


class Opaque:  # a class a weights-only load refuses to rebuild
    pass


@pytest.fixture
def image(tmp_path):
    from PIL import Image

    path = tmp_path / "im.png"
    Image.new("RGB", (8, 8)).save(path)
    return path


@pytest.mark.parametrize(
    "kind, words",
    [
        ("random", "is not a checkpoint (not a file written by torch.save)"),
        ("truncated", "is a damaged checkpoint: torch cannot read its zip archive"),
        ("object", "is not a weights-only checkpoint: it holds a Python object (test_cli_messages.Opaque)"),
    ],
)
def test_a_file_that_is_no_checkpoint_is_named_in_one_line_without_unsafe_advice(kind, words, image, tmp_path, capsys):
    path = tmp_path / f"{kind}.pt"
    if kind == "random":
        path.write_bytes(bytes(range(256)) * 8)
    else:
        torch.save({"weights": torch.zeros(1000), "extra": Opaque() if kind == "object" else 1}, path)
        if kind == "truncated":
            path.write_bytes(path.read_bytes()[:2000])
    assert main(["predict", str(path), str(image), "--out", str(tmp_path / "p")]) == 2
    line = _one_error_line(capsys, "predict")
    assert f"{path} {words}" in line
    assert "weights_only" not in line and "file an issue" not in line.lower()


def test_an_undecodable_image_is_named_by_its_path(image, tmp_path, capsys):
    bad = tmp_path / "noise.png"
    bad.write_bytes(b"\x00\x01" * 300)
    assert main(["predict", str(image), str(bad), "--out", str(tmp_path / "p")]) == 2
    line = _one_error_line(capsys, "predict")
    assert f"cannot decode image {bad}: not an image file (600 bytes)" in line and "BytesIO" not in line


def test_synth_names_its_own_options(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "s"), "--n", "0"]) == 2
    line = _one_error_line(capsys, "synth")
    assert "argument --n: must be at least 1, got 0" in line and "flush_every" not in line
    assert main(["synth", "--out", str(tmp_path / "s"), "--n", "1", "--min-objects", "4", "--max-objects", "3"]) == 2
    assert "--min-objects 4 is more than --max-objects 3" in _one_error_line(capsys, "synth")


def test_synth_and_predict_take_one_camera_format(image, tmp_path):
    out = tmp_path / "s"
    argv = ["--camera", "200,210,31.5,23.5"]
    synth = build_parser().parse_args(["synth", "--out", str(out), "--n", "1", *argv])
    predict = build_parser().parse_args(["predict", str(image), str(image), "--out", str(out), *argv])
    assert synth.camera == predict.camera == (200.0, 210.0, 31.5, 23.5)
    assert main(["synth", "--out", str(out), "--n", "1", "--width", "64", "--height", "48", "--quiet", *argv]) == 0
    [camera] = json.loads((out / "train" / "000000" / "scene_camera.json").read_text()).values()
    assert camera["cam_K"] == [200.0, 0.0, 31.5, 0.0, 210.0, 23.5, 0.0, 0.0, 1.0]


@pytest.mark.parametrize("command", ["eval", "predict", "demo", "compare"])
def test_the_help_lists_the_valid_strategies(command, capsys):
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
    assert info.value.code == 0
    assert STRATEGY_FORMS.replace(" ", "") in "".join(capsys.readouterr().out.split())  # argparse wraps the help


def test_every_strategy_form_the_help_lists_parses():
    pattern = r"(?<![\w-])(NF|HC|B-<n>|oracle|wpnp-oracle-<n>|wpnp-oracle|wpnp-<n>|wpnp)(?![\w-])"
    forms = re.findall(pattern, STRATEGY_FORMS)
    expected = ["B-<n>", "HC", "NF", "oracle", "wpnp", "wpnp-<n>", "wpnp-oracle", "wpnp-oracle-<n>"]
    assert sorted(set(forms)) == expected
    examples = [form.replace("<n>", "3") for form in forms]
    assert [str(parse_strategy(name)) for name in examples] == examples


def test_errors_are_one_line_without_the_usage_block(capsys):
    assert main(["eval"]) == 2
    assert "the following arguments are required: checkpoint, --data, --out" in _one_error_line(capsys, "eval")
    assert main(["frobnicate"]) == 2
    assert capsys.readouterr().err.startswith("segpose: error: argument COMMAND: invalid choice: 'frobnicate'")


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_on_a_machine_without_it_is_blamed_on_the_device_not_the_checkpoint(image, tmp_path, capsys):
    assert main(["predict", str(image), str(image), "--out", str(tmp_path / "p"), "--device", "cuda"]) == 2
    line = _one_error_line(capsys, "predict")
    assert "argument --device: 'cuda' asks for CUDA, which is not available" in line and str(image) not in line

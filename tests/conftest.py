"""Shared fixtures: the authors' reference folder, seeded generators, embedded objects."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch  # noqa: E402

# The tests run many small tensor ops; on a 2-core machine a second intra-op thread mostly
# adds contention (and oversubscribes the cores when anything else runs beside the tests).
torch.set_num_threads(int(os.environ.get("SEGPOSE_TEST_THREADS", "1")))

from e2e_segpose.geometry import intrinsics_matrix  # noqa: E402
from e2e_segpose.recipe import Recipe  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]


def pytest_configure(config: pytest.Config) -> None:
    """Let Ctrl-C reach the tests that send it: a shell starts background jobs with SIGINT ignored,
    and an ignored signal stays ignored in every process the tests start."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def reference_dir() -> Path:
    """``../shared/reference`` beside the checkout (or ``$SEGPOSE_REFERENCE``)."""
    return Path(os.environ.get("SEGPOSE_REFERENCE", REPO_ROOT.parent / "shared" / "reference"))


@pytest.fixture(scope="session")
def reference() -> Path:
    """The authors' reference files; the test is skipped, with the reason, when absent."""
    path = reference_dir()
    if not (path / "README.md").is_file():
        pytest.skip(f"authors' reference folder not found at {path} (set SEGPOSE_REFERENCE)")
    return path


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def objects():
    from e2e_segpose.synth.embedded import embedded_objects

    return embedded_objects()


# a tiny rendered BOP dataset shared by the training, evaluation and CLI tests

TINY_SIZE = {"image_width": 128, "image_height": 96, "input_width": 128, "input_height": 96}


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    """``root/train``: 4 rendered 128x96 images with two embedded objects each."""
    from e2e_segpose.synth.generate import SynthSettings, generate_split

    root = tmp_path_factory.mktemp("tiny_bop")
    K = intrinsics_matrix(300.0, 300.0, 63.5, 47.5)
    settings = SynthSettings(seed=3, width=128, height=96, K=K, min_objects=2, max_objects=2)
    generate_split(root, settings, n=4, progress=False)
    return root


def _tiny_recipe_dict(**optim) -> dict:
    return {
        "name": "tiny",
        "model": {"backbone": "tiny"},
        "data": TINY_SIZE,
        "optim": {"batch_size": 2, "optimizer": "adam", "lr": 1e-3, **optim},
        "augment": {name: {"p": 0.0} for name in ("affine", "erasing", "luminance", "noise")},
    }


def _tiny_recipe(**optim) -> Recipe:
    return Recipe.from_dict(_tiny_recipe_dict(**optim))


def _write_tiny_recipe(path: Path, **optim) -> Path:
    """``_tiny_recipe(**optim)`` as a TOML file at ``path`` (scalars only: JSON spells them as TOML does)."""
    lines = []
    for key, value in _tiny_recipe_dict(**optim).items():
        if not isinstance(value, dict):
            lines.append(f"{key} = {json.dumps(value)}")
            continue
        lines.append(f"[{key}]")
        for name, entry in value.items():
            if isinstance(entry, dict):
                entry = "{" + ", ".join(f"{k} = {json.dumps(v)}" for k, v in entry.items()) + "}"
            else:
                entry = json.dumps(entry)
            lines.append(f"{name} = {entry}")
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def tiny_recipe():
    """``tiny_recipe(**optim)``: the tiny backbone on the tiny images, batch 2, Adam, no augmentation."""
    return _tiny_recipe


@pytest.fixture
def tiny_recipe_file():
    """``tiny_recipe_file(path, **optim)``: writes ``tiny_recipe(**optim)`` as a TOML file, returns ``path``."""
    return _write_tiny_recipe

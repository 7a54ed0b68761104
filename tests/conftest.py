"""Shared fixtures: the authors' reference folder, seeded generators, embedded objects."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

REPO_ROOT = Path(__file__).resolve().parents[1]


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
    from e2e_segpose.data.embedded import embedded_objects

    return embedded_objects()

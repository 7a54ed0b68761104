"""The README's "Use it from Python" example runs as written, from any working directory, and prints poses."""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = re.compile(r"<!-- python-example -->\s*```python\n(.*?)```\s*<!-- /python-example -->", re.DOTALL)
MAX_RELATIVE_TRANSLATION_ERROR = 0.25
"""A printed pose's translation error over the true distance: it is the object in the scene, about where it is."""
MAX_PNP_ERROR_M = 0.05
"""The weighted PnP's translation error on the example's synthetic problems (1 px noise, 0.6 to 1.2 m away)."""


def readme_example() -> str:
    """The Python code between ``<!-- python-example -->`` and ``<!-- /python-example -->`` in README.md."""
    found = EXAMPLE.findall((REPO_ROOT / "README.md").read_text())
    assert len(found) == 1, (
        "README.md must hold one ```python block between <!-- python-example --> and <!-- /python-example -->, "
        f"found {len(found)}"
    )
    return found[0]


def assert_rigid_pose(R: np.ndarray, t: np.ndarray, name: str) -> None:
    """``R`` a finite rotation (orthonormal, determinant +1) and ``t`` a finite point in front of the camera."""
    assert R.shape == (3, 3) and t.shape == (3,), f"{name}: R {R.shape}, t {t.shape}"
    assert np.isfinite(R).all() and np.isfinite(t).all(), f"{name}: R or t not finite"
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5, err_msg=f"{name}: R is not orthonormal")
    assert abs(np.linalg.det(R) - 1.0) < 1e-5, f"{name}: det R = {np.linalg.det(R)}"
    assert t[2] > 0, f"{name}: t = {t} is behind the camera"


def test_readme_example_runs_and_prints_its_poses(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the shipped checkpoint is found wherever the example runs
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the example's scene lands in tmp_path
    namespace = {"__name__": "readme_example"}
    exec(compile(readme_example(), "README.md (python-example)", "exec"), namespace)
    printed = capsys.readouterr().out.splitlines()

    predictor, sample, truth = namespace["predictor"], namespace["sample"], namespace["truth"]
    poses = predictor.predict(sample.image, strategy="B-10")  # the same call, once more: the same poses
    assert poses, "the example's scene must give at least one pose"
    assert len(printed) == len(poses) + 1, f"one line per pose, then the PnP errors; printed {printed}"
    for line, pose in zip(printed, poses):
        name, score, rest = line.split(" ", 2)
        assert (name, score) == (pose["name"], str(pose["score"])), f"printed {line!r}, predicted {pose}"
        assert rest.startswith(str(pose["t"])), f"printed {line!r}, predicted t {pose['t']}"
        R, t = np.asarray(pose["R"], dtype=float), np.asarray(pose["t"], dtype=float)
        assert_rigid_pose(R, t, pose["name"])
        assert np.isfinite(pose["score"]), f"{pose['name']}: score {pose['score']}"
        assert pose["obj_id"] in truth, f"{pose['name']} is posed but not in the scene"
        error = np.linalg.norm(t - truth[pose["obj_id"]]) / np.linalg.norm(truth[pose["obj_id"]])
        assert error < MAX_RELATIVE_TRANSLATION_ERROR, f"{pose['name']}: t {t}, truth {truth[pose['obj_id']]}"

    problems, result = namespace["problems"], namespace["result"]
    errors = torch.linalg.norm(result.t - problems.t, dim=-1)
    assert printed[-1] == str(errors), f"the last line is the PnP's translation errors, got {printed[-1]!r}"
    assert torch.isfinite(errors).all() and (errors < MAX_PNP_ERROR_M).all(), errors
    for R, t in zip(result.R, result.t):
        assert_rigid_pose(R.numpy(), t.numpy(), "weighted PnP")

"""``layers/`` and ``train/`` import as ``e2e_segpose.layers`` and ``e2e_segpose.train``, and nothing else of the tree.

Each check runs a fresh interpreter (:data:`PROBE`) in one of the ways the package is used: a bare
source checkout (the repository root on ``sys.path``, no install), the environment's install
(editable or not) from another directory, and a wheel built from the tree.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
NOT_PACKAGES = [
    "e2e_segpose.tests",
    "e2e_segpose.tests.processes",
    "e2e_segpose.e2e_segpose",
    "e2e_segpose.e2e_segpose.geometry",
    "e2e_segpose.docs",
]
"""Folders and modules of the repository that must not import as part of the package."""
SHIPPED_FOLDERS = ["e2e_segpose", "layers", "train"]
"""The source folders a wheel ships (``layers`` and ``train`` inside ``e2e_segpose``)."""

PROBE = """
import importlib, json, sys
if sys.argv[1] == "drop-editable":  # a bare checkout: no installed finder may help
    sys.meta_path[:] = [f for f in sys.meta_path if not getattr(f, "__module__", "").startswith("__editable__")]
import e2e_segpose, e2e_segpose.layers.pnp, e2e_segpose.train.finetune
from e2e_segpose import layers, weighted_pnp
from e2e_segpose.layers import WeightedPnP, pnp
from e2e_segpose.train.pretrained import pretrained_checkpoint
importable = {}
for name in json.loads(sys.argv[2]):
    try:
        importlib.import_module(name)
        importable[name] = True
    except ModuleNotFoundError:
        importable[name] = False
reached = [pnp, layers.pnp, importlib.import_module("e2e_segpose.layers.pnp"),
           sys.modules[weighted_pnp.__module__], sys.modules[WeightedPnP.__module__]]
print(json.dumps({
    "package": list(e2e_segpose.__path__),
    "layers": list(e2e_segpose.layers.__path__),
    "train": list(e2e_segpose.train.__path__),
    "pnp": e2e_segpose.layers.pnp.__file__,
    "finetune": e2e_segpose.train.finetune.__file__,
    "checkpoint": str(pretrained_checkpoint("demo")),
    "pnp_objects": len({id(m) for m in reached}),
    "importable": importable,
    "modules": sorted(m for m in sys.modules if m.startswith("e2e_segpose.")),
}))
"""
"""Imports the package the ways a user reaches it; prints what it found as JSON."""


def probe(cwd: Path, mode: str = "keep", pythonpath: Path | None = None) -> dict:
    """Run :data:`PROBE` in a fresh interpreter in ``cwd``; ``mode`` ``"drop-editable"`` removes installed finders."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"OMP_NUM_THREADS": "1"}
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    done = subprocess.run(
        [sys.executable, "-c", PROBE, mode, json.dumps(NOT_PACKAGES)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def assert_one_tree(found: dict, package_dir: Path, aliased_root: Path) -> None:
    """The package from ``package_dir``, its ``layers`` and ``train`` from ``aliased_root``, nothing else aliased."""
    assert found["package"] == [str(package_dir)]
    assert found["layers"] == [str(aliased_root / "layers")]
    assert found["train"] == [str(aliased_root / "train")]
    assert Path(found["pnp"]) == aliased_root / "layers" / "pnp.py"
    assert Path(found["finetune"]) == aliased_root / "train" / "finetune.py"
    assert Path(found["checkpoint"]) == aliased_root / "train" / "pretrained" / "demo.pt"
    assert found["pnp_objects"] == 1, "e2e_segpose.layers.pnp is one module object however it is reached"
    assert not any(found["importable"].values()), found["importable"]
    parts = {name.split(".")[1] for name in found["modules"]}
    assert parts <= {p.stem for p in package_dir.iterdir()} | {"layers", "train"}, parts


def test_a_source_checkout_aliases_exactly_layers_and_train():
    found = probe(REPO_ROOT, "drop-editable")
    assert_one_tree(found, REPO_ROOT / "e2e_segpose", REPO_ROOT)


def test_the_installed_package_aliases_exactly_layers_and_train(tmp_path):
    found = subprocess.run(
        [sys.executable, "-c", "import e2e_segpose; print(e2e_segpose.__file__)"], cwd=tmp_path, capture_output=True
    )
    if found.returncode != 0:
        pytest.skip("e2e_segpose is not installed in this environment")
    package_dir = Path(found.stdout.decode().strip()).parent
    aliased_root = package_dir.parent if (package_dir.parent / "pyproject.toml").is_file() else package_dir
    assert_one_tree(probe(tmp_path), package_dir, aliased_root)


@pytest.mark.slow
def test_a_wheel_ships_the_package_its_recipes_and_the_pretrained_checkpoint(tmp_path):
    pytest.importorskip("setuptools", minversion="77")
    tree = tmp_path / "tree"
    for name in SHIPPED_FOLDERS:
        shutil.copytree(REPO_ROOT / name, tree / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO_ROOT / name, tree / name)
    build = [sys.executable, "-m", "pip", "wheel", str(tree), "--no-deps", "--no-build-isolation", "-w", tmp_path]
    subprocess.run(build, check=True, capture_output=True, timeout=300)
    [wheel] = tmp_path.glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())

    assert {n.split("/")[0] for n in names} == {"e2e_segpose", "e2e_segpose-0.1.0.dist-info"}
    for name in SHIPPED_FOLDERS:
        inside = "e2e_segpose" if name == "e2e_segpose" else f"e2e_segpose/{name}"
        shipped = [p for p in (REPO_ROOT / name).rglob("*") if p.is_file() and p.suffix in {".py", ".toml", ".pt"}]
        missing = [str(p) for p in shipped if f"{inside}/{p.relative_to(REPO_ROOT / name).as_posix()}" not in names]
        assert not missing, f"not in the wheel: {missing}"

    site = tmp_path / "site"
    install = [sys.executable, "-m", "pip", "install", "--no-deps", "--target", site, wheel]
    subprocess.run(install, check=True, capture_output=True, timeout=300)
    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    assert_one_tree(probe(run_dir, pythonpath=site), site / "e2e_segpose", site / "e2e_segpose")

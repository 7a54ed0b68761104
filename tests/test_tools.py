"""The developer tools in ``tools/`` still import and parse their arguments (they are not part of the package)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
TOOLS = ["e2e_ablation.py", "gpu_check.py", "learning_curve.py", "wpnp_choice.py"]


@pytest.mark.parametrize("tool", TOOLS)
def test_the_tool_prints_its_help(tool):
    done = subprocess.run(
        [sys.executable, str(REPO_ROOT / "tools" / tool), "--help"], cwd=REPO_ROOT, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.startswith("usage:"), done.stdout[:200]


def _tool_module(name: str):
    """``tools/NAME.py`` imported as a module (the tools are scripts, not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, REPO_ROOT / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_ablation_summary_averages_each_recipe_over_its_seeds_and_states_the_headroom_it_closes():
    ablation = _tool_module("e2e_ablation")
    assert ablation.headroom_closed(30.0, 20.0, 40.0) == 50.0
    assert ablation.headroom_closed(18.0, 20.0, 40.0) == -10.0  # below the start: a negative share
    assert ablation.headroom_closed(25.0, 20.0, 20.0) is None  # no gap to close
    rows = [
        {"model": "baseline", "strategy": "B-10", "REP-5px": 50.0, "ADD-0.1d": 20.0},
        {"model": "baseline", "strategy": "wpnp", "REP-5px": 51.0, "ADD-0.1d": 22.0},
        {"model": "recipe a", "strategy": "B-10", "REP-5px": 49.0, "ADD-0.1d": 21.0},
        {"model": "recipe a", "strategy": "wpnp", "REP-5px": 52.0, "ADD-0.1d": 24.0},
        {"model": "recipe b", "strategy": "wpnp", "REP-5px": 53.0, "ADD-0.1d": 30.0},
        {"model": "recipe a", "strategy": "wpnp", "REP-5px": 51.0, "ADD-0.1d": 26.0},
    ]
    summary = ablation.seed_summary(rows, 20.0, 40.0)
    assert [row["model"] for row in summary] == ["recipe a", "recipe b"]
    a, b = summary
    assert (a["seeds"], a["wpnp ADD-0.1d per seed"], a["wpnp ADD-0.1d mean"]) == (2, "24 / 26", 25.0)
    assert (a["wpnp REP-5px mean"], a["gain over baseline B-10"], a["headroom closed %"]) == (51.5, 5.0, 25.0)
    assert (b["seeds"], b["wpnp ADD-0.1d mean"], b["headroom closed %"]) == (1, 30.0, 50.0)

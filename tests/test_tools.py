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

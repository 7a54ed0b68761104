"""The README's "Use it from Python" example runs as written (from the repository root)."""

from __future__ import annotations

import re
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = re.compile(r"<!-- python-example -->\s*```python\n(.*?)```\s*<!-- /python-example -->", re.DOTALL)


def readme_example() -> str:
    """The Python code between ``<!-- python-example -->`` and ``<!-- /python-example -->`` in README.md."""
    found = EXAMPLE.findall((REPO_ROOT / "README.md").read_text())
    assert len(found) == 1, (
        "README.md must hold one ```python block between <!-- python-example --> and <!-- /python-example -->, "
        f"found {len(found)}"
    )
    return found[0]


def test_readme_example_runs(monkeypatch, capsys):
    code = readme_example()
    monkeypatch.chdir(REPO_ROOT)
    exec(compile(code, "README.md (python-example)", "exec"), {"__name__": "readme_example"})
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) >= 1, "the example prints the poses and the weighted PnP's translation errors"

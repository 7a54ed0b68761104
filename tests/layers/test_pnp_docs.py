"""The usage example of ``docs/pnp.md`` runs."""

from __future__ import annotations

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[2] / "docs" / "pnp.md"


def test_the_documented_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert blocks, f"no python example in {DOC}"
    for block in blocks:
        exec(compile(block, str(DOC), "exec"), {"__name__": "pnp_docs_example"})
    out = capsys.readouterr().out
    assert "gradients: (4, 80, 2) (4, 80)" in out

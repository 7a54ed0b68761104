"""``layers/`` stands alone: torch and the standard library only, imports running one way."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

LAYERS = Path(__file__).resolve().parents[2] / "layers"
ORDER = [
    "types",
    "robust",
    "camera",
    "so3",
    "reprojection",
    "epnp",
    "lm",
    "theseus_backend",
    "pnp",
    "pose_kl",
    "synthetic",
]
"""The modules, bottom first: each may import only those before it."""
OPTIONAL = {"theseus_backend": {"theseus"}}
"""Third-party packages a module may import inside a function (imported on first use)."""


def _is_type_checking(node: ast.stmt) -> bool:
    return isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"


def _imports(tree: ast.Module) -> list[tuple[ast.stmt, str]]:
    """A module's import statements, each with when it runs: ``"import"``, ``"use"`` (in a function) or ``"typing"``.

    Imports under ``if TYPE_CHECKING:`` are for annotations only and never run.
    """
    found = []
    for node in tree.body:
        when = "typing" if _is_type_checking(node) else "use" if isinstance(node, ast.FunctionDef) else "import"
        found += [(n, when) for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom))]
    return found


def test_every_module_is_in_the_order():
    assert sorted(p.stem for p in LAYERS.glob("*.py") if p.stem != "__init__") == sorted(ORDER)


def test_layers_import_only_torch_the_standard_library_and_modules_below():
    for module in ORDER + ["__init__"]:
        below = set(ORDER if module == "__init__" else ORDER[: ORDER.index(module)])
        for node, when in _imports(ast.parse((LAYERS / f"{module}.py").read_text())):
            if isinstance(node, ast.ImportFrom) and node.level > 0:
                assert node.level == 1 and node.module in below, f"{module} imports .{node.module}: not below it"
                continue
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module]
            for name in names:
                root = name.split(".")[0]
                if root == "torch" or root in sys.stdlib_module_names or when == "typing":
                    continue
                assert when == "use" and root in OPTIONAL.get(module, set()), f"{module} imports {name}"

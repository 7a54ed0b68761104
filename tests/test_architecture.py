"""The layering of docs/architecture.md, read from the imports of every module (no module is imported)."""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"e2e_segpose": "e2e_segpose", "layers": "e2e_segpose.layers", "train": "e2e_segpose.train"}
"""Source folder -> the package it is installed as."""

LEVELS = [
    {"layers"},
    {"geometry", "symmetry", "recipe", "files", "device", "interrupts", "frame_alignment"},
    {"objects", "bop_results"},
    {"model"},
    {"data", "losses", "metrics", "fusion"},
    {"synth", "wpnp", "diagnostics", "visualize", "trained", "authors_data", "self_check"},
    {"estimate"},
    {"evaluate", "predict"},
    {"authors_eval"},
    {"reports"},
    {"train"},
    {"commands"},
    {"cli"},
]
"""The parts of the package, bottom first (``e2e_segpose/__init__.py`` lists them): each imports only lower ones."""


@dataclass(frozen=True)
class Import:
    """One import of ``e2e_segpose``: the importing and the imported module, and whether it runs on import."""

    source: str
    target: str
    at_import: bool


def _module_name(path: Path) -> str:
    folder = path.relative_to(REPO_ROOT).parts[0]
    parts = list(path.relative_to(REPO_ROOT / folder).with_suffix("").parts)
    return ".".join([FOLDERS[folder], *(parts[:-1] if parts[-1] == "__init__" else parts)])


def _sources() -> dict[str, Path]:
    paths = [p for folder in FOLDERS for p in (REPO_ROOT / folder).rglob("*.py")]
    return {_module_name(p): p for p in paths}


SOURCES = _sources()


def _statements(body: list[ast.stmt], at_import: bool):
    """Import statements with whether they run on import (not in a function, not under ``TYPE_CHECKING``)."""
    for node in body:
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node, at_import
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield from _statements(node.body, False)
        else:
            for field in ("body", "orelse", "finalbody", "handlers"):
                yield from _statements(getattr(node, field, []), at_import)


def _targets(module: str, node: ast.Import | ast.ImportFrom) -> list[str]:
    """The ``e2e_segpose`` modules an import statement names (``from pkg import submodule`` names the submodule)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.startswith("e2e_segpose")]
    base = node.module or ""
    if node.level:
        package = module.split(".") if SOURCES[module].name == "__init__.py" else module.split(".")[:-1]
        base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
    if not base.startswith("e2e_segpose"):
        return []
    return [f"{base}.{a.name}" if f"{base}.{a.name}" in SOURCES else base for a in node.names]


def _imports() -> list[Import]:
    found = []
    for module, path in SOURCES.items():
        for node, at_import in _statements(ast.parse(path.read_text()).body, True):
            found += [Import(module, target, at_import) for target in _targets(module, node)]
    return found


IMPORTS = _imports()


def _part(module: str) -> str:
    """``e2e_segpose.fusion.ransac`` -> ``fusion``; the package itself -> ``""``."""
    return module.split(".")[1] if "." in module else ""


def test_every_part_has_a_level():
    parts = {_part(m) for m in SOURCES} - {""}
    assert parts == set().union(*LEVELS)


def test_no_import_circle():
    graph: dict[str, set[str]] = {}
    for imp in IMPORTS:
        graph.setdefault(imp.source, set()).add(imp.target)
    done: set[str] = set()

    def visit(module: str, path: list[str]) -> None:
        if module in path:
            raise AssertionError("import circle: " + " -> ".join(path[path.index(module) :] + [module]))
        if module not in done:
            for target in sorted(graph.get(module, ())):
                visit(target, path + [module])
            done.add(module)

    for module in sorted(SOURCES):
        visit(module, [])


def test_no_module_imports_one_above_it():
    level = {part: i for i, parts in enumerate(LEVELS) for part in parts}
    for imp in IMPORTS:
        source, target = _part(imp.source), _part(imp.target)
        if target == "":  # the package itself: only its version, since its public names come from above
            assert imp.source == "e2e_segpose.cli", f"{imp.source} imports from the package's front door"
            continue
        assert source == target or level[target] < level[source], f"{imp.source} imports {imp.target}: not below it"


SYNTH_IMPORTERS = {"synth", "commands"}
"""The parts of the package that may import the synthetic-data generator (tests and tools may too)."""


def test_only_the_commands_import_the_synthetic_data_generator():
    """``synth`` sits beside ``data``, above it: the subcommands run it; the library (training too) never needs it."""
    for imp in IMPORTS:
        if _part(imp.target) == "synth":
            assert _part(imp.source) in SYNTH_IMPORTERS, f"{imp.source} imports {imp.target}"


SYNTH_MODULES = [
    "atlas",
    "render",
    "embedded",
    "backgrounds",
    "scene_sampling",
    "split_writer",
    "generate",
    "paste_source",
    "paste_transforms",
    "paste",
]
"""The generator's modules in the order of ``e2e_segpose/synth/__init__.py``: each imports only those before it."""


def test_the_generator_modules_import_only_those_listed_before_them():
    assert sorted(SYNTH_MODULES) == sorted(m.split(".")[2] for m in SOURCES if m.startswith("e2e_segpose.synth."))
    for imp in IMPORTS:
        if imp.source.startswith("e2e_segpose.synth.") and imp.target.startswith("e2e_segpose.synth."):
            source, target = imp.source.split(".")[2], imp.target.split(".")[2]
            assert SYNTH_MODULES.index(target) < SYNTH_MODULES.index(source), f"{imp.source} imports {imp.target}"


def test_the_front_door_imports_nothing_of_the_package_on_import():
    assert not [imp for imp in IMPORTS if imp.source == "e2e_segpose" and imp.at_import]


def test_the_core_does_not_import_train_on_import():
    for imp in IMPORTS:
        if _part(imp.source) != "train" and imp.at_import:
            assert _part(imp.target) != "train", f"{imp.source} imports {imp.target} at module level"


def test_the_public_names_import_from_the_package():
    import e2e_segpose

    assert sorted(e2e_segpose.__all__) == sorted(e2e_segpose._EXPORTS)
    for name in e2e_segpose.__all__:
        assert getattr(e2e_segpose, name).__name__ == name


def test_strategies_are_told_apart_by_their_registry_entry_in_the_package():
    """Stage 2 and the dispatch read ``Strategy.spec`` (``fusion.strategies``), never compare ``.kind`` to a name."""
    for module, path in SOURCES.items():
        if not module.startswith("e2e_segpose.") or _part(module) in ("layers", "train", "data"):  # data: meshes
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare) and isinstance(node.left, ast.Attribute) and node.left.attr == "kind":
                named = [c for c in node.comparators if isinstance(c, (ast.Constant, ast.Tuple))]
                assert not named, f"{module}:{node.lineno} compares a strategy's kind to a name"

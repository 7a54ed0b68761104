"""The shipped training recipes (``train/recipes/*.toml``) and recipe files, read into a :class:`Recipe`.

The tables, keys and defaults are those of :mod:`e2e_segpose.recipe`; this module only finds
and parses the TOML files.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from e2e_segpose.recipe import Recipe

__all__ = ["load_recipe", "recipe_path"]

RECIPES_DIR = Path(__file__).resolve().parent / "recipes"


def recipe_path(name_or_path: str | Path) -> Path:
    """Resolve a recipe: an existing file path, or the name of a shipped recipe (``demo``, ``lmo``...)."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = RECIPES_DIR / f"{name_or_path}.toml"
    if shipped.is_file():
        return shipped
    available = sorted(p.stem for p in RECIPES_DIR.glob("*.toml"))
    raise FileNotFoundError(f"recipe not found: {name_or_path} (shipped recipes: {available})")


def load_recipe(name_or_path: str | Path, extra_tables: tuple[str, ...] = ()) -> Recipe:
    """Load and validate a recipe file (see :func:`recipe_path` for how names resolve)."""
    path = recipe_path(name_or_path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"recipe {path} is not valid TOML: {exc}") from exc
    return Recipe.from_dict(raw, name=raw.get("name", path.stem), extra_tables=extra_tables)

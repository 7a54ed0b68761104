"""What every BOP reader and writer shares: JSON files, atomic writes and the millimetre unit.

Every file problem (missing, malformed) raises ``FileNotFoundError`` or ``ValueError`` naming the
file. Writers replace files atomically (temporary file in the same folder, then ``os.replace``),
so an interrupted writer never leaves a partial file under a final name; this guards against the
process dying, not against power loss (no ``fsync``). :func:`remove_temp_files` clears what a
killed writer left behind.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["MM_PER_M", "TEMP_MARKER", "atomic_write_bytes", "read_json", "remove_temp_files", "write_json_atomic"]

MM_PER_M = 1000.0
"""BOP files store lengths in millimetres, the library works in metres."""

TEMP_MARKER = ".tmp-"
"""Part of every temporary file name the writers use (``.<name>.tmp-<pid>-<random>``)."""


def read_json(path: str | Path) -> Any:
    """Parse a JSON file.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not valid JSON (message names the file and position).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"BOP file not found: {path}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"malformed JSON in {path}: {exc}") from exc


def write_json_atomic(path: str | Path, data: dict[str, Any]) -> None:
    """Write a dict as JSON atomically, one top-level entry per line (BOP-like layout).

    Floats are written with ``repr`` precision, so they read back bit-identical.
    """
    lines = [f"  {json.dumps(str(key))}: {json.dumps(value)}" for key, value in data.items()]
    text = "{\n" + ",\n".join(lines) + "\n}\n" if lines else "{}\n"
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}{TEMP_MARKER}{os.getpid()}-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def remove_temp_files(folder: str | Path) -> int:
    """Delete the writers' leftover temporary files directly in ``folder``; returns how many."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    stale = [p for p in folder.iterdir() if p.name.startswith(".") and TEMP_MARKER in p.name and p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return len(stale)

"""e2e-segpose: segmentation-driven 6D object pose estimation with a differentiable weighted PnP.

The top-level folders ``layers/`` and ``train/`` are installed as ``e2e_segpose.layers`` and
``e2e_segpose.train``. When the package is imported from a source checkout (for instance by
``python -m pytest`` from the repository root), those folders are not inside this package
directory, so the repository root is appended to ``__path__`` to make them importable.
"""

from __future__ import annotations

from pathlib import Path

__version__ = "0.1.0"

_package_dir = Path(__file__).resolve().parent
_repo_root = _package_dir.parent
if not (_package_dir / "layers").is_dir() and (_repo_root / "layers" / "__init__.py").is_file():
    __path__.append(str(_repo_root))  # type: ignore[name-defined]  # noqa: F821

"""e2e-segpose: segmentation-driven 6D object pose estimation with a differentiable weighted PnP.

What a user calls is exported here (imported on first use, so ``import e2e_segpose`` stays
light and ``e2e_segpose.layers`` can be used without the rest):

- :class:`Predictor` -- a checkpoint ready to predict poses on the images of one camera;
- :func:`load_trained` -- a checkpoint paired with a dataset's object models (``TrainedModel``);
- :func:`estimate_poses` -- network output -> poses of every detected instance, one fusion strategy;
- :class:`FusionConfig` -- the fusion's thresholds and RANSAC settings;
- :class:`SegPoseNet` -- the two-stream network; :func:`load_authors_checkpoint` -- the authors'
  released weights in one;
- :func:`weighted_pnp` -- the batched, differentiable weighted PnP.

The modules, bottom to top; each imports only modules of the lines before its own
(``docs/architecture.md`` draws the same map; ``tests/test_architecture.py`` checks it):

1. ``layers`` (the top-level ``layers/`` folder) -- differentiable layers on torch alone: the
   weighted PnP, the pinhole camera, the SO(3) exponential;
2. ``geometry`` -- projections (from ``layers``), camera and pose matrices, random rotations;
   ``symmetry`` -- continuous symmetries and canonical poses; ``recipe`` -- training recipes;
   ``files`` -- atomic file writes (with the user's umask), the run-folder lock; ``device`` --
   where to run; ``interrupts`` -- Ctrl-C held back through code that would swallow it;
   ``frame_alignment`` -- the rigid transform between two samplings of a surface;
3. ``objects`` -- ``ObjectModel``: mesh, surface points, keypoints, diameter, symmetry;
   ``bop_results`` -- BOP'19 results files;
4. ``model`` -- ``SegPoseNet``, its output ``SegPoseOutput``, the authors' and this project's
   checkpoints (``Checkpoint``);
5. ``data`` -- BOP reading and writing, augmentation, grid targets;
   ``losses`` -- the training losses; ``metrics`` -- REP, ADD, ADD-S, per-object tables;
   ``fusion`` -- the strategy registry (``fusion.strategies``), output -> instances -> correspondences
   -> RANSAC-EPnP;
6. ``synth`` -- the synthetic-data generator beside ``data`` (it writes with ``data``'s BOP writers):
   rendering, scene sampling, the embedded objects, backgrounds, the rendered and the pasted
   splits; in the package only ``commands`` import it;
   ``wpnp`` -- the ``wpnp`` strategy (RANSAC poses refined by the weighted PnP);
   ``diagnostics`` -- keypoint errors; ``visualize`` -- the paper's Fig. 3 rows;
   ``trained`` -- a checkpoint paired with a dataset's objects;
   ``authors_data`` -- the authors' keypoint files in the BOP frames; ``self_check`` -- their
   candidates against the ground truth;
7. ``estimate`` -- ``infer`` (the network once per batch) and ``estimate_all`` (every strategy on its output);
8. ``evaluate`` -- model x dataset -> tables and timings; ``predict`` -- ``Predictor``;
9. ``authors_eval`` -- the authors' released network on a BOP test split;
10. ``reports`` -- an evaluation's tables and BOP'19 files, and the reports of ``eval``, ``compare``,
   ``demo`` and ``eval-authors``;
11. ``train`` (the top-level ``train/`` folder) -- training modes and recipe files; no module above
   imports it at import time;
12. ``commands`` -- the ``segpose`` subcommands, one module each (arguments parsed, then a call);
13. ``cli`` -- the ``segpose`` command line.

Conventions, shared by every module:

- units are metres (mesh files in millimetres are converted on reading);
- a pose maps object to camera coordinates, ``x_cam = R @ X + t``, ``R (3, 3)``, ``t (3,)``;
- the camera is OpenCV's: x right, y down, z forward, ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``,
  pixel centres at integer coordinates;
- network images are float ``(B, 3, H, W)`` RGB in ``[0, 1]`` (dataset images ``(H, W, 3)`` uint8 RGB);
- the network predicts on a grid of stride 8 (``H / 8 x W / 8`` cells);
- keypoints are regressed in units of ``[0, 10]`` over the input width and height.

The top-level folders ``layers/`` and ``train/`` are installed as ``e2e_segpose.layers`` and
``e2e_segpose.train`` (``[tool.setuptools.package-dir]`` in ``pyproject.toml``). When the package
is imported from a source checkout (``python -m pytest`` from the repository root, or the editable
install), those folders are not inside this package directory: a finder at the front of
``sys.meta_path`` then resolves exactly these two names to them, each a package whose search path
is its folder alone, and nothing else of the repository is importable as ``e2e_segpose.<folder>``.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
from collections.abc import Sequence
from importlib.machinery import ModuleSpec
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_TOP_LEVEL_PACKAGES = ("layers", "train")
"""The top-level folders installed as subpackages of ``e2e_segpose`` (``[tool.setuptools.package-dir]``)."""


class _TopLevelFolderFinder(importlib.abc.MetaPathFinder):
    """Finds ``e2e_segpose.layers`` and ``e2e_segpose.train`` in the top-level folders of a source checkout.

    Each is found as a package whose ``submodule_search_locations`` is its folder alone, so its
    modules (``e2e_segpose.layers.pnp``...) are found there by the ordinary path finder; every other
    name is left to the other finders.
    """

    def __init__(self, folders: dict[str, Path]) -> None:
        self.folders = folders
        """Full module name -> the folder holding its ``__init__.py``."""

    def find_spec(
        self, fullname: str, path: Sequence[str] | None = None, target: ModuleType | None = None
    ) -> ModuleSpec | None:
        """The spec of one of the aliased packages; ``None`` for any other name."""
        folder = self.folders.get(fullname)
        if folder is None:
            return None
        return importlib.util.spec_from_file_location(
            fullname, folder / "__init__.py", submodule_search_locations=[str(folder)]
        )


def _alias_top_level_folders() -> None:
    """From a source checkout, put a :class:`_TopLevelFolderFinder` for ``layers/`` and ``train/`` first.

    Installed from a wheel the folders are inside this package and nothing is done. The finder
    goes before the others (an editable install's included), so that the package and its two
    aliased folders always come from the same tree.
    """
    package_dir = Path(__file__).resolve().parent
    repo_root = package_dir.parent
    if any((package_dir / name).is_dir() for name in _TOP_LEVEL_PACKAGES):
        return
    folders = {f"{__name__}.{name}": repo_root / name for name in _TOP_LEVEL_PACKAGES}
    if not all((folder / "__init__.py").is_file() for folder in folders.values()):
        return
    # a reload of this module replaces the finder its previous import installed
    sys.meta_path[:] = [f for f in sys.meta_path if type(f).__module__ != __name__]
    sys.meta_path.insert(0, _TopLevelFolderFinder(folders))


_alias_top_level_folders()

_EXPORTS = {
    "Predictor": "e2e_segpose.predict",
    "load_trained": "e2e_segpose.trained",
    "estimate_poses": "e2e_segpose.estimate",
    "FusionConfig": "e2e_segpose.fusion.types",
    "SegPoseNet": "e2e_segpose.model.network",
    "load_authors_checkpoint": "e2e_segpose.model.authors",
    "weighted_pnp": "e2e_segpose.layers.pnp",
}
"""The public names and the modules that define them (imported on first access)."""

__all__ = [  # literal, so that linters and IDEs read it; a test keeps it equal to _EXPORTS
    "Predictor",
    "load_trained",
    "estimate_poses",
    "FusionConfig",
    "SegPoseNet",
    "load_authors_checkpoint",
    "weighted_pnp",
]

if TYPE_CHECKING:  # pragma: no cover
    from e2e_segpose.estimate import estimate_poses
    from e2e_segpose.fusion.types import FusionConfig
    from e2e_segpose.layers.pnp import weighted_pnp
    from e2e_segpose.model.authors import load_authors_checkpoint
    from e2e_segpose.model.network import SegPoseNet
    from e2e_segpose.predict import Predictor
    from e2e_segpose.trained import load_trained


def __getattr__(name: str) -> Any:
    """Import a public name's module on first access (PEP 562)."""
    if name not in _EXPORTS:
        raise AttributeError(f"module 'e2e_segpose' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})

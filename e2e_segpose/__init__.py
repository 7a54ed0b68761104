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
   where to run; ``frame_alignment`` -- the rigid transform between two samplings of a surface;
3. ``objects`` -- ``ObjectModel``: mesh, surface points, keypoints, diameter, symmetry;
   ``bop_results`` -- BOP'19 results files;
4. ``model`` -- ``SegPoseNet``, its output ``SegPoseOutput``, the authors' and this project's
   checkpoints (``Checkpoint``);
5. ``data`` -- BOP reading and writing, synthetic scenes, rendering, augmentation, grid targets;
   ``losses`` -- the training losses; ``metrics`` -- REP, ADD, ADD-S, per-object tables;
   ``fusion`` -- output -> instances -> correspondences (NF, HC, B-n, oracle) -> RANSAC-EPnP;
6. ``wpnp`` -- the ``wpnp`` strategy (RANSAC poses refined by the weighted PnP);
   ``diagnostics`` -- keypoint errors; ``visualize`` -- the paper's Fig. 3 rows;
   ``trained`` -- a checkpoint paired with a dataset's objects;
   ``authors_data`` -- the authors' keypoint files in the BOP frames; ``self_check`` -- their
   candidates against the ground truth;
7. ``estimate`` -- ``infer`` (the network once per batch) and ``score`` (every strategy on its output);
8. ``evaluate`` -- model x dataset -> tables and timings; ``predict`` -- ``Predictor``;
9. ``authors_eval`` -- the authors' released network on a BOP test split;
10. ``train`` (the top-level ``train/`` folder) -- training modes and recipe files; no module above
   imports it at import time;
11. ``commands`` -- the ``segpose`` subcommands, one module each; 12. ``cli`` -- the ``segpose`` command line.

Conventions, shared by every module:

- units are metres (mesh files in millimetres are converted on reading);
- a pose maps object to camera coordinates, ``x_cam = R @ X + t``, ``R (3, 3)``, ``t (3,)``;
- the camera is OpenCV's: x right, y down, z forward, ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``,
  pixel centres at integer coordinates;
- network images are float ``(B, 3, H, W)`` RGB in ``[0, 1]`` (dataset images ``(H, W, 3)`` uint8 RGB);
- the network predicts on a grid of stride 8 (``H / 8 x W / 8`` cells);
- keypoints are regressed in units of ``[0, 10]`` over the input width and height.

The top-level folders ``layers/`` and ``train/`` are installed as ``e2e_segpose.layers`` and
``e2e_segpose.train``. When the package is imported from a source checkout (for instance by
``python -m pytest`` from the repository root), those folders are not inside this package
directory, so the repository root is appended to ``__path__`` to make them importable.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_package_dir = Path(__file__).resolve().parent
_repo_root = _package_dir.parent
if not (_package_dir / "layers").is_dir() and (_repo_root / "layers" / "__init__.py").is_file():
    __path__.append(str(_repo_root))  # type: ignore[name-defined]  # noqa: F821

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

"""The two-stream segmentation-driven pose network and its checkpoints.

- :class:`SegPoseNet` (``backbone="darknet53"``: the authors' network; ``"tiny"``, ``"tiny-wide"``,
  ``"tiny-wide-deep8"``: CPU-sized),
  returning a :class:`SegPoseOutput`.
- :func:`load_authors_checkpoint`: the authors' released weights in a ``SegPoseNet``.
- :func:`save_checkpoint` / :func:`load_checkpoint`: this project's checkpoints.
"""

from e2e_segpose.model.authors import load_authors_checkpoint
from e2e_segpose.model.checkpoint import load_checkpoint, save_checkpoint
from e2e_segpose.model.network import BACKBONE_SPECS, INPUT_MULTIPLE, OUTPUT_STRIDE, SegPoseNet
from e2e_segpose.model.output import KEYPOINT_SCALE, SegPoseOutput, cell_centres

BACKBONES = tuple(BACKBONE_SPECS)
"""Valid ``backbone`` names."""

__all__ = [
    "SegPoseNet",
    "SegPoseOutput",
    "load_authors_checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "BACKBONES",
    "INPUT_MULTIPLE",
    "OUTPUT_STRIDE",
    "KEYPOINT_SCALE",
    "cell_centres",
]

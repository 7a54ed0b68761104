"""Plausibility checks of the lengths of a BOP dataset: models, diameters and annotated translations.

BOP files are in millimetres. A model or an annotation in another unit (metres, or scaled by
1000) reads without a parse error and gives empty renders or zero scores, so the readers check
three things and raise ``ValueError`` naming the file, the object and the likely unit:

- every ``models_info.json`` diameter lies in ``[MIN_DIAMETER_MM, MAX_DIAMETER_MM]``;
- every mesh's bounding-box diagonal lies in that range too, and within ``EXTENT_RATIO`` of the
  object's diameter (the diagonal of a box holding a solid is between its diameter and
  ``sqrt(3)`` times it);
- every annotated instance is in front of the camera, projects to at least
  ``MIN_PROJECTED_PX`` pixels and is not much closer than its own size (:func:`check_instance_sizes`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from e2e_segpose.data.bop_scene import ImageRecord

__all__ = [
    "EXTENT_RATIO",
    "MAX_DIAMETER_MM",
    "MIN_DIAMETER_MM",
    "MIN_PROJECTED_PX",
    "check_diameter_mm",
    "check_instance_sizes",
    "check_mesh_extent",
]

MIN_DIAMETER_MM = 1.0
"""Smallest object diameter taken for millimetres; below it the file is most likely in metres."""

MAX_DIAMETER_MM = 10_000.0
"""Largest object diameter (10 m) taken for millimetres; above it the file is most likely scaled up."""

EXTENT_RATIO = (0.5, 2.0)
"""Allowed range of ``models_info.json`` diameter / mesh bounding-box diagonal."""

MIN_PROJECTED_PX = 1.0
"""Smallest projected diameter ``fx * diameter / z`` (pixels) of an annotated instance."""

MAX_SIZE_PER_DEPTH = 50.0
"""Largest ``diameter / z`` of an annotated instance: a camera 50 times closer than the object's size
means translations in another unit than the model's."""


def _unit_hint(size_mm: float) -> str:
    return "in metres?" if size_mm < MIN_DIAMETER_MM else "scaled by 1000?"


def check_diameter_mm(path: str | Path, obj_id: int, diameter_mm: float) -> None:
    """Raise ``ValueError`` naming ``path`` and ``obj_id`` unless the diameter is a plausible length in mm."""
    if not MIN_DIAMETER_MM <= diameter_mm <= MAX_DIAMETER_MM:
        raise ValueError(
            f"{path}: object {obj_id} has diameter {diameter_mm:g} mm, outside [{MIN_DIAMETER_MM:g}, "
            f"{MAX_DIAMETER_MM:g}] mm: BOP models_info.json is in millimetres ({_unit_hint(diameter_mm)})"
        )


def check_mesh_extent(path: str | Path, obj_id: int, vertices_mm: np.ndarray, diameter_mm: float) -> None:
    """Raise ``ValueError`` naming the mesh file unless its extent fits millimetres and the object's diameter.

    Args:
        path: the PLY file.
        obj_id: its object id.
        vertices_mm: ``(V, 3)`` vertices as the file stores them (taken for millimetres).
        diameter_mm: the object's ``models_info.json`` diameter, millimetres.
    """
    vertices_mm = np.asarray(vertices_mm, dtype=np.float64)
    diagonal = float(np.linalg.norm(vertices_mm.max(axis=0) - vertices_mm.min(axis=0)))
    if not MIN_DIAMETER_MM <= diagonal <= MAX_DIAMETER_MM * np.sqrt(3.0):
        raise ValueError(
            f"{path}: the mesh of object {obj_id} spans {diagonal:g} mm (bounding-box diagonal): BOP meshes are "
            f"in millimetres ({_unit_hint(diagonal)})"
        )
    ratio = diameter_mm / diagonal
    if not EXTENT_RATIO[0] <= ratio <= EXTENT_RATIO[1]:
        raise ValueError(
            f"{path}: the mesh of object {obj_id} spans {diagonal:g} mm (bounding-box diagonal) but "
            f"models_info.json gives it a diameter of {diameter_mm:g} mm (ratio {ratio:.3g}, expected "
            f"{EXTENT_RATIO[0]:g} to {EXTENT_RATIO[1]:g}): are the mesh and models_info.json both in millimetres?"
        )


def check_instance_sizes(records: Sequence[ImageRecord], diameters: Mapping[int, float]) -> None:
    """Raise ``ValueError`` naming the ``scene_gt.json`` file, image and instance whose annotated
    translation does not fit its object's size and the camera.

    An instance must lie in front of the camera (``z > 0``), project to at least
    :data:`MIN_PROJECTED_PX` pixels (``fx * diameter / z``) and be no closer than
    ``diameter / MAX_SIZE_PER_DEPTH``. Instances of objects without a diameter are not checked.

    Args:
        records: the images of a split as :func:`~e2e_segpose.data.bop_scene.read_scene` parsed them.
        diameters: ``obj_id -> diameter`` in metres.
    """
    for rec in records:
        fx = float(rec.K[0, 0])
        for gt in rec.gts:
            diameter = diameters.get(gt.obj_id)
            if diameter is None:
                continue
            z = float(gt.t[2])
            where = f"{rec.scene_dir / 'scene_gt.json'}: image {rec.im_id} instance {gt.index} (obj_id {gt.obj_id})"
            if z <= 0:
                raise ValueError(f"{where} is behind the camera (cam_t_m2c z = {z * 1000:g} mm); expected z > 0")
            pixels = fx * diameter / z
            if pixels < MIN_PROJECTED_PX or diameter / z > MAX_SIZE_PER_DEPTH:
                raise ValueError(
                    f"{where} at z = {z:.4g} m projects to {pixels:.3g} px for a diameter of {diameter * 1000:g} mm "
                    f"(fx {fx:g}): cam_t_m2c and the models must both be in millimetres"
                )

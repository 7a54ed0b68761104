"""The source of a pasted split: a BOP split's annotated instances, cut out of its images (:mod:`.paste`).

**Masks.** The instances cut out of a source image are cut by their ``mask_visib`` files, or,
where one of them has none (or with ``masks="render"``), by their visible parts in a render of
all the image's annotated instances from their poses (the paper: "the mask inferred from the
ground-truth pose"), clipped to the source image; their ``visib_fract`` is then the visible
part of the whole rendered silhouette.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from e2e_segpose.data.bop_models import read_models
from e2e_segpose.data.bop_scene import GtRecord, ImageRecord, read_scene, scene_dirs
from e2e_segpose.data.image_io import read_image, read_mask
from e2e_segpose.synth.render import Renderer

__all__ = ["MASK_SOURCES", "Cutout", "PasteSource"]

MASK_SOURCES = ("auto", "visib", "render")
"""Where a source instance's mask comes from: ``mask_visib`` if present else rendered, always
``mask_visib``, always rendered from the pose."""


@dataclass(frozen=True)
class Cutout:
    """A patch of a source image: ``rgb (h, w, 3)`` uint8 at source pixel ``(x0, y0)`` and the
    disjoint masks ``(n, h, w)`` bool of the ``n`` instances it shows (one for an object paste),
    instance ``k`` showing the fraction ``visib_fracts[k]`` of its object."""

    x0: int
    y0: int
    rgb: np.ndarray
    masks: np.ndarray
    visib_fracts: tuple[float, ...]

    def centre(self) -> tuple[float, float]:
        """``(x, y)`` source pixel of the mean of the masks' pixels."""
        rows, cols = np.nonzero(self.masks.any(axis=0))
        return self.x0 + float(cols.mean()), self.y0 + float(rows.mean())


class PasteSource:
    """The instances of a BOP split that can be cut out, per object id.

    Args:
        root: the source dataset folder (holds ``models_subdir`` and ``split``).
        split: the source split folder name.
        obj_ids: objects to take (default: every object with a candidate instance).
        min_visib_fract: candidates are the instances at least this visible (``scene_gt_info.json``).
        masks: one of :data:`MASK_SOURCES`.
        models_subdir: the models folder (rendered masks and the output's ``models``).

    Raises:
        FileNotFoundError: the split, a scene file or the models are missing.
        ValueError: no candidate at all, or none of one of ``obj_ids`` (naming it).
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        obj_ids: Sequence[int] | None = None,
        *,
        min_visib_fract: float = 0.5,
        masks: str = "auto",
        models_subdir: str = "models",
    ) -> None:
        if masks not in MASK_SOURCES:
            raise ValueError(f"masks must be one of {MASK_SOURCES}, got {masks!r}")
        self.root, self.split_dir, self.masks = Path(root), Path(root) / split, masks
        self.models_dir = self.root / models_subdir
        self.models = {o.obj_id: o for o in read_models(self.models_dir)}
        wanted = None if obj_ids is None else sorted({int(i) for i in obj_ids})
        unknown = sorted(set(wanted or ()) - set(self.models))
        if unknown:
            raise ValueError(f"objects {unknown} are not in {self.models_dir} (it has {sorted(self.models)})")
        self.items: dict[int, list[tuple[ImageRecord, GtRecord]]] = {}
        for scene in scene_dirs(self.split_dir):
            for rec in read_scene(scene):
                for gt in rec.gts:
                    if (wanted is None or gt.obj_id in wanted) and gt.visib_fract >= min_visib_fract:
                        self.items.setdefault(gt.obj_id, []).append((rec, gt))
        missing = [i for i in wanted or () if i not in self.items]
        if missing or not self.items:
            raise ValueError(
                f"{self.split_dir} has no instance of objects {missing or 'any'} with visib_fract >= {min_visib_fract}"
            )
        self.obj_ids = tuple(sorted(self.items))
        self._renderers: dict[tuple[int, int], Renderer] = {}

    def foregrounds(self, obj_ids: Sequence[int]) -> list[tuple[ImageRecord, tuple[GtRecord, ...]]]:
        """The images with a candidate instance of ``obj_ids``, each with all its instances of them.

        Sorted by ``(scene_id, im_id)``.
        """
        wanted = {int(i) for i in obj_ids}
        records = {(r.scene_id, r.im_id): r for i in sorted(wanted) for r, _ in self.items.get(i, ())}
        return [(rec, tuple(g for g in rec.gts if g.obj_id in wanted)) for _, rec in sorted(records.items())]

    def signature(self, unit: str = "object") -> dict[str, int]:
        """The number of instances a paste ``unit`` takes from and a CRC-32 of their list (scene,
        image, instance, object): the candidates, or all instances of the foregrounds."""
        if unit == "object":
            pairs = [(r, g) for i in self.obj_ids for r, g in self.items[i]]
        else:
            pairs = [(r, g) for r, gts in self.foregrounds(self.obj_ids) for g in gts]
        keys = [(r.scene_id, r.im_id, g.index, g.obj_id) for r, g in pairs]
        return {"instances": len(keys), "crc32": zlib.crc32(repr(keys).encode())}

    def first_camera(self) -> tuple[np.ndarray, tuple[int, int]]:
        """``K (3, 3)`` and image size ``(W, H)`` of the first candidate's image."""
        rec, _ = self.items[self.obj_ids[0]][0]
        return rec.K, read_image(rec.scene_dir / "rgb" / rec.rgb_name).shape[1::-1]

    def cutout(self, rec: ImageRecord, gts: Sequence[GtRecord]) -> Cutout:
        """Cut instances ``gts`` of image ``rec`` out together (by ``mask_visib`` or a render, see
        the module docstring), in the box of their masks' union."""
        image = read_image(rec.scene_dir / "rgb" / rec.rgb_name)
        h, w = image.shape[:2]
        paths = [rec.scene_dir / "mask_visib" / f"{rec.im_id:06d}_{gt.index:06d}.png" for gt in gts]
        if self.masks == "visib" or (self.masks == "auto" and all(path.is_file() for path in paths)):
            masks, visib = np.stack([read_mask(path, (h, w)) for path in paths]), [gt.visib_fract for gt in gts]
        else:
            masks, visib = self._rendered_masks(rec, gts, w, h)
        union = masks.any(axis=0)
        cols, rows = np.flatnonzero(union.any(axis=0)), np.flatnonzero(union.any(axis=1))
        if len(cols) == 0:
            which = ", ".join(f"{gt.index} (obj_id {gt.obj_id})" for gt in gts)
            raise ValueError(f"{rec.scene_dir}: image {rec.im_id}: the masks of instances {which} are empty")
        x0, y0 = max(int(cols[0]) - 1, 0), max(int(rows[0]) - 1, 0)  # 1 px margin for interpolation
        x1, y1 = min(int(cols[-1]) + 2, w), min(int(rows[-1]) + 2, h)
        fracts = tuple(float(min(v, 1.0)) for v in visib)
        return Cutout(x0, y0, image[y0:y1, x0:x1], masks[:, y0:y1, x0:x1], fracts)

    def _rendered_masks(
        self, rec: ImageRecord, gts: Sequence[GtRecord], width: int, height: int
    ) -> tuple[np.ndarray, list[float]]:
        """The visible masks ``(n, H, W)`` bool and fractions of ``gts`` in a render of every annotated
        instance of ``rec`` (those with a model: they occlude each other as in the image)."""
        drawn = [g for g in rec.gts if g.obj_id in self.models]
        items = [(self.models[g.obj_id], g.R, g.t) for g in drawn]
        key = (width, height)
        renderer = self._renderers.get(key) or self._renderers.setdefault(key, Renderer(width, height))
        labels = renderer.render(items, rec.K).labels
        silhouettes = renderer.silhouettes(items, rec.K, labels)
        at = {g.index: k for k, g in enumerate(drawn)}
        masks = np.stack([labels == at[gt.index] for gt in gts])
        return masks, [np.count_nonzero(m) / max(silhouettes[at[gt.index]].area, 1) for m, gt in zip(masks, gts)]

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()

"""A BOP split as :class:`Sample` objects: :class:`BopDataset` reads one, :func:`write_split` writes one.

A split is a folder of scene folders (:mod:`e2e_segpose.data.bop_scene`) next to the dataset's
``models`` folder (:mod:`e2e_segpose.data.bop_models`)::

    ROOT/models/...
    ROOT/<split>/<scene_id:06d>/...
    ROOT/test_targets_bop19.json    optional: the (scene_id, im_id) pairs of a BOP targets file

Units are converted at this boundary: millimetres in the files, metres in :class:`Sample`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from functools import cached_property
from pathlib import Path

import numpy as np
from PIL import Image

from e2e_segpose.data.bop_files import read_json
from e2e_segpose.data.bop_models import model_diameters, read_models
from e2e_segpose.data.bop_scene import (
    ImageRecord,
    SceneWriter,
    gt_entry,
    gt_info_entry,
    read_scene,
    scene_dirs,
    write_image_files,
)
from e2e_segpose.data.checks import check_sample
from e2e_segpose.data.image_io import read_image, read_mask
from e2e_segpose.data.sample import Instance, Sample
from e2e_segpose.data.units import check_instance_sizes
from e2e_segpose.objects import ObjectModel

__all__ = ["BopDataset", "write_split"]


def _read_targets(path: Path) -> set[tuple[int, int]]:
    """``(scene_id, im_id)`` pairs of a BOP targets file (e.g. ``test_targets_bop19.json``)."""
    data = read_json(path)
    if not isinstance(data, list) or not all(isinstance(d, dict) and "scene_id" in d and "im_id" in d for d in data):
        raise ValueError(f"{path} must be a list of objects with 'scene_id' and 'im_id'")
    return {(int(d["scene_id"]), int(d["im_id"])) for d in data}


def _rgb_path(rec: ImageRecord) -> Path:
    """The rgb file of an image record."""
    return rec.scene_dir / "rgb" / rec.rgb_name


class BopDataset(Sequence[Sample]):
    """The images of one BOP split as a sequence of :class:`Sample`, sorted by ``(scene_id, im_id)``.

    The scene JSONs are parsed (and checked) on construction; images and masks are decoded
    when an item is accessed.

    Args:
        root: dataset folder (holds ``models/`` and the split folders).
        split: split folder name, e.g. ``test``, ``train_pbr``, ``train_real``.
        obj_ids: keep only instances of these objects (images are kept even if none remain).
        models_subdir: folder of the models :attr:`objects` reads (``ycbv`` also has
            ``models_eval`` and ``models_fine``).
        symmetric_ids: override of the symmetric object ids (see :func:`read_models`).
        names: optional ``obj_id -> name`` for :attr:`objects`.
        min_visib_fract: drop instances whose ``visib_fract`` is below this.
        targets: optional BOP targets file (e.g. ``ROOT/test_targets_bop19.json``): only the
            images it lists are kept.

    Without ``scene_gt_info.json`` instances get ``visib_fract = 1.0`` (unknown). When the models
    folder has a ``models_info.json``, every annotated translation is checked against its object's
    diameter and the camera (:func:`~e2e_segpose.data.units.check_instance_sizes`). Every image of
    a split has one size: an rgb of another size than the split's first image is refused when it
    is read, and each mask is checked against its rgb.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        obj_ids: Iterable[int] | None = None,
        *,
        models_subdir: str = "models",
        symmetric_ids: set[int] | None = None,
        names: dict[int, str] | None = None,
        min_visib_fract: float = 0.0,
        targets: str | Path | None = None,
    ) -> None:
        self.root = Path(root)
        self.split = split
        self.split_dir = self.root / split
        self.obj_ids = None if obj_ids is None else frozenset(int(i) for i in obj_ids)
        self.models_subdir = models_subdir
        self.symmetric_ids = symmetric_ids
        self.names = names
        self.min_visib_fract = float(min_visib_fract)
        scenes = scene_dirs(self.split_dir)
        if not scenes:
            raise ValueError(f"no scene folders (6-digit names) in {self.split_dir}")
        records = [rec for scene in scenes for rec in read_scene(scene)]
        if targets is not None:
            keep = _read_targets(Path(targets))
            records = [r for r in records if (r.scene_id, r.im_id) in keep]
        models_info = self.root / models_subdir / "models_info.json"
        if models_info.is_file():
            check_instance_sizes(records, model_diameters(models_info.parent))
        self._records = records
        self._shape: tuple[int, int] | None = None  # (H, W) of the first image, once one is read

    @cached_property
    def objects(self) -> list[ObjectModel]:
        """The object models of ``root/models_subdir`` (all of them, in id order)."""
        return read_models(self.root / self.models_subdir, self.symmetric_ids, names=self.names)

    @property
    def image_ids(self) -> list[tuple[int, int]]:
        """``(scene_id, im_id)`` of every item, in order."""
        return [(r.scene_id, r.im_id) for r in self._records]

    def annotated_ids(self, *, visible: bool = False) -> Counter[int]:
        """``obj_id -> number of annotated instances`` over the split's images, as ``scene_gt.json`` lists
        them (``obj_ids`` and ``min_visib_fract`` not applied; no image decoded).

        Args:
            visible: count only the instances with ``visib_fract > 0``.
        """
        return Counter(gt.obj_id for rec in self._records for gt in rec.gts if not visible or gt.visib_fract > 0)

    def __len__(self) -> int:
        return len(self._records)

    def __getitem__(self, index: int) -> Sample:  # type: ignore[override]
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"BopDataset indices must be integers, got {type(index).__name__}")
        n = len(self._records)
        if not -n <= index < n:
            raise IndexError(f"index {index} out of range for {n} images")
        return self._load(self._records[int(index)])

    def _load(self, rec: ImageRecord) -> Sample:
        image = self._read_rgb(rec)
        instances = [
            Instance(
                obj_id=gt.obj_id,
                R=gt.R.copy(),
                t=gt.t.copy(),
                mask_visib=read_mask(
                    rec.scene_dir / "mask_visib" / f"{rec.im_id:06d}_{gt.index:06d}.png", image.shape[:2]
                ),
                visib_fract=gt.visib_fract,
            )
            for gt in rec.gts
            if (self.obj_ids is None or gt.obj_id in self.obj_ids) and gt.visib_fract >= self.min_visib_fract
        ]
        return Sample(image=image, K=rec.K.copy(), instances=instances, scene_id=rec.scene_id, im_id=rec.im_id)

    def _read_rgb(self, rec: ImageRecord) -> np.ndarray:
        """The rgb of ``rec``, checked to have the size of the split's first image.

        The first image's size comes from its header; while that cannot be read (the first image's
        own error is raised when it is read), the others are not checked.

        Raises:
            ValueError: the rgb has another size (the message names both files and sizes).
        """
        image = read_image(_rgb_path(rec))
        first = self._records[0]
        if self._shape is None:
            if rec is first:
                self._shape = image.shape[:2]
            else:
                try:
                    with Image.open(_rgb_path(first)) as header:
                        self._shape = header.height, header.width
                except (OSError, ValueError):
                    return image
        if image.shape[:2] != self._shape:
            (h, w), (first_h, first_w) = image.shape[:2], self._shape
            raise ValueError(
                f"rgb {_rgb_path(rec)} is {w}x{h} (width x height), but the split's first image {_rgb_path(first)} "
                f"is {first_w}x{first_h}: every image of a split has one size"
            )
        return image


def write_split(split_dir: str | Path, samples: Iterable[Sample], image_format: str = "png") -> None:
    """Write samples as a BOP split (scene folders from ``sample.scene_id``), adding to any present.

    ``scene_gt_info.json`` gets ``bbox_visib``, ``px_count_visib`` and ``visib_fract`` (the
    full-silhouette fields need the models; :mod:`e2e_segpose.synth.generate` writes them).
    """
    split_dir = Path(split_dir)
    writers: dict[int, SceneWriter] = {}
    for i, sample in enumerate(samples):
        check_sample(sample, f"samples[{i}]")
        scene_dir = split_dir / f"{sample.scene_id:06d}"
        writer = writers.setdefault(sample.scene_id, SceneWriter(scene_dir))
        masks = [np.asarray(inst.mask_visib, dtype=bool) for inst in sample.instances]
        write_image_files(scene_dir, sample.im_id, sample.image, masks, image_format)
        writer.add(
            sample.im_id,
            sample.K,
            [gt_entry(inst.obj_id, inst.R, inst.t) for inst in sample.instances],
            [gt_info_entry(m, inst.visib_fract) for m, inst in zip(masks, sample.instances)],
        )
    for writer in writers.values():
        writer.flush()

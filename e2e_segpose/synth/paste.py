"""Cut-and-paste training images, written as BOP splits (``segpose paste --source ROOT/SPLIT``).

The paper's training data (Sec. 4.1): the annotated object of real LINEMOD images (BOP ``lm``,
whose real images are its ``test`` split, one annotated object each) is cut out by its mask and
3 to 8 of them are pasted onto a random background (e.g. PASCAL VOC) at random locations,
in-plane rotations and scales; the occlusion state and the masks follow from the paste order.
For YCB-Video the paper pastes the whole foreground of each synthetic image (BOP
``ycbv/train_synt``) onto a random background. Two paste units (:data:`PASTE_UNITS`) make them:

- ``unit="object"`` (the LM-O recipe): every annotated instance of an allowed object that is
  visible enough (``min_visib_fract``) is a candidate; an image gets 3 to 8 of them, each placed
  on its own;
- ``unit="foreground"`` (the YCB-Video recipe): an image takes one source image that has a
  candidate instance and keeps all its annotated instances of the allowed objects together, as
  they occlude each other there (the union of their masks is the foreground; instances of other
  objects are left out, background shows where they were; parts of an instance outside the
  source image stay missing).

Any BOP split can be the source for either.

The job is split three ways: :mod:`e2e_segpose.synth.paste_source` finds the candidate
instances of the source split and cuts them out (by their masks, or rendered ones);
:mod:`e2e_segpose.synth.paste_transforms` gives the pose of a pasted object or foreground and the
homography of its patch, exact for the camera turns, approximate only for a scale; this module
draws each image's pastes, composites them (:class:`PasteMaker`) and writes the split
(:func:`paste_split`, with :mod:`e2e_segpose.synth.split_writer`).

**Occlusion.** The pastes of an image are composited far to near (by the new depth
``t'_z``), so a later paste occludes the earlier ones, consistently with the depths; the
colours are warped premultiplied by the mask, so no source background bleeds in. An
instance's mask is the pixels where its warped mask (bilinear, at least 0.5) is the last one
pasted: the masks are disjoint. A foreground is one paste: its pixels (its warped union mask
at least 0.5) go each to the instance whose warped mask is largest there, so the source's
occlusions carry over. An instance's ``visib_fract`` is the source's (the part of the object
its patch shows) times the fraction of its warped patch that stays visible inside the image.
``scene_gt_info.json`` gets ``bbox_obj``, ``px_count_all`` and ``px_count_valid`` (of the warped
patch, unclipped) only for instances whose source patch showed the whole object
(``visib_fract`` 1); ``bbox_visib``, ``px_count_visib`` and ``visib_fract`` for all.

**Writing, determinism, resuming** are ``segpose synth``'s (both write with
:mod:`e2e_segpose.synth.split_writer`): image ``g`` is drawn from
``SeedSequence([seed, crc32(split), g])`` alone, files are written by the same BOP writers and
checked by the same manifest, and a re-run with the same settings (recorded in
``synth_config.json``, the paste unit among them, with a checksum of the source instances the
unit pastes from) completes the split.
``out_root/models`` gets the source models of the pasted objects, unless present (then its ids
must be those objects', and by default they choose them: pasting into ``lmo``'s root takes its 8).
"""

from __future__ import annotations

from collections.abc import Generator, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from e2e_segpose.data.bop_files import atomic_write_bytes, read_json, write_json_atomic
from e2e_segpose.data.bop_scene import gt_info_entry
from e2e_segpose.data.sample import Instance, Sample
from e2e_segpose.objects import ObjectModel
from e2e_segpose.synth.backgrounds import BackgroundSource, background_source
from e2e_segpose.synth.paste_source import MASK_SOURCES, Cutout, PasteSource
from e2e_segpose.synth.paste_transforms import foreground_transform, paste_transform
from e2e_segpose.synth.render import Silhouette
from e2e_segpose.synth.split_writer import (
    SplitNumbering,
    SynthResult,
    WrittenImage,
    objects_signature,
    open_split,
    prepare_models,
    write_image,
    write_split,
)

__all__ = [
    "PASTE_UNITS",
    "PasteSettings",
    "Paste",
    "PastedImage",
    "PasteMaker",
    "paste_split",
]

PASTE_UNITS = ("object", "foreground")
"""What one paste is: one annotated instance, or the whole foreground of one source image."""

_DEFAULT_SCALE = {"object": (0.8, 1.25), "foreground": (1.0, 1.0)}
"""The image scale range of each unit when none is given (a foreground is never scaled)."""

_PLACEMENT_MARGIN = 0.05
"""New object positions are uniform in the image less this fraction of its size on each side."""


def _sorted_ids(obj_ids: Sequence[int]) -> tuple[int, ...]:
    """Object ids as settings store them: sorted, each once."""
    return tuple(sorted({int(i) for i in obj_ids}))


@dataclass(frozen=True)
class PasteSettings(SplitNumbering):
    """Everything that determines a pasted split's images (recorded in ``synth_config.json``).

    :func:`paste_split` fills in what is left ``None`` from the source (:meth:`for_source`) and
    records the result.

    Attributes:
        source: the source split folder ``ROOT/SPLIT`` (e.g. ``data/lm/test``: the real LINEMOD
            images; ``data/ycbv/train_synt``), its models in ``ROOT/models``; recorded absolute.
        obj_ids: objects to paste (default: those of an existing ``out_root/models``, else every
            source object with candidates), e.g. ``lmo``'s ``1, 5, 6, 8, 9, 10, 11, 12``.
        width, height, K: output image size and camera, row-major (default: the size of the
            first candidate's image, and its camera scaled to the output size).
        split: output split folder name.
        seed: random seed; with ``split`` it determines every image.
        min_objects, max_objects: range of the number of pasted objects per image (``unit="object"``).
        allow_repeats: allow several instances of one object per image (``unit="object"``).
        unit: one of :data:`PASTE_UNITS`: paste objects one by one (the LM-O recipe) or the
            whole foreground of one source image (the YCB-Video recipe, from ``ycbv/train_synt``).
        scale: ``(lo, hi)`` range of the image scale (log-uniform; default ``(0.8, 1.25)`` for
            objects; for foregrounds only ``(1, 1)``: no scale is exact for several objects, see
            :mod:`e2e_segpose.synth.paste_transforms`).
        max_angle: in-plane rotations are uniform in ``[-max_angle, max_angle]`` degrees.
        pan: move a foreground's centre to a random pixel (else it stays on its ray; objects
            always move).
        min_visib_fract: source instances less visible than this are not cut out (foregrounds:
            source images without such an instance are not used; their other instances come
            along however hidden).
        masks: one of :data:`~e2e_segpose.synth.paste_source.MASK_SOURCES`.
        backgrounds: folder of background images, e.g. PASCAL VOC ``JPEGImages`` (stored
            absolute; default: procedural, :mod:`e2e_segpose.synth.backgrounds`).
        image_format, images_per_scene: as :class:`~e2e_segpose.synth.generate.SynthSettings`.

    Raises:
        ValueError: a bad value, naming the field (a scale other than ``(1, 1)`` for foregrounds).
    """

    source: str
    obj_ids: tuple[int, ...] | None = None  # None: paste_split's choice (for_source)
    width: int | None = None  # None: the source's (for_source)
    height: int | None = None
    K: tuple[float, ...] | None = None  # row-major; None: the source's, scaled (for_source)
    split: str = "train"
    seed: int = 0
    min_objects: int = 3
    max_objects: int = 8
    allow_repeats: bool = False
    unit: str = "object"
    scale: tuple[float, float] | None = None  # None: the unit's default, _DEFAULT_SCALE
    max_angle: float = 180.0
    pan: bool = True
    min_visib_fract: float = 0.5
    masks: str = "auto"
    backgrounds: str | None = None
    image_format: str = "jpg"
    images_per_scene: int = 1000

    def __post_init__(self) -> None:
        self.check_split_fields()
        self.store_as(source=str, obj_ids=_sorted_ids, max_angle=float, pan=bool, min_visib_fract=float)
        if self.obj_ids is not None and not self.obj_ids:
            raise ValueError("obj_ids must not be empty")
        if self.K is not None:
            self.store_camera(self.K)
        if self.unit not in PASTE_UNITS:
            raise ValueError(f"unit must be one of {PASTE_UNITS}, got {self.unit!r}")
        lo, hi = (float(v) for v in (_DEFAULT_SCALE[self.unit] if self.scale is None else self.scale))
        if not 0 < lo <= hi:
            raise ValueError(f"scale must be (lo, hi) with 0 < lo <= hi, got {self.scale}")
        if self.unit == "foreground" and (lo, hi) != (1.0, 1.0):
            raise ValueError(
                f"scale must be (1, 1) when pasting whole foregrounds, got {self.scale}: a scale moves several "
                "objects at different depths inconsistently with any pose (only a camera turn is exact)"
            )
        object.__setattr__(self, "scale", (lo, hi))
        if self.unit == "object" and not self.pan:
            raise ValueError("pan=False is for pasting whole foregrounds; pasted objects always move")
        if not 0 <= self.max_angle <= 180:
            raise ValueError(f"max_angle must be in [0, 180] degrees, got {self.max_angle}")
        if not 0 < self.min_visib_fract <= 1:
            raise ValueError(f"min_visib_fract must be in (0, 1], got {self.min_visib_fract}")
        if self.masks not in MASK_SOURCES:
            raise ValueError(f"masks must be one of {MASK_SOURCES}, got {self.masks!r}")

    def for_source(self, source: PasteSource) -> PasteSettings:
        """These settings completed by ``source`` (:class:`PasteSource`), as they are recorded: the
        source folder absolute, its candidates' objects, and where left ``None`` the size of its
        first candidate's image and that image's camera, scaled to the output size."""
        K_src, (w_src, h_src) = source.first_camera()
        width, height = self.width or w_src, self.height or h_src
        K = self.K
        if K is None:
            K = tuple((np.diag([width / w_src, height / h_src, 1.0]) @ K_src).reshape(-1))
        source_dir = str(source.split_dir.resolve())
        return replace(self, source=source_dir, obj_ids=source.obj_ids, width=width, height=height, K=K)


@dataclass(frozen=True)
class Paste:
    """One pasted instance: where it came from, how it was placed, its pose.

    Attributes:
        source: ``(scene_id, im_id, instance)`` in the source split.
        obj_id: the object.
        scale, angle, centre: the image scale, in-plane angle (degrees) and output pixel ``(2,)``
            of the object's origin (a foreground's instances: ``1``, and the angle and new pixel
            of the foreground's centre, the same for all).
        homography: ``(3, 3)`` source pixels -> output pixels (:func:`paste_transform`,
            :func:`foreground_transform`).
        R, t: the written pose (``t`` metres).
        source_visib_fract: the part of the object the source patch shows.
    """

    source: tuple[int, int, int]
    obj_id: int
    scale: float
    angle: float
    centre: tuple[float, float]
    homography: np.ndarray
    R: np.ndarray
    t: np.ndarray
    source_visib_fract: float


@dataclass
class PastedImage:
    """One generated image: the sample, and per instance (same order) its paste and warped patch.

    ``silhouettes[k]`` is the warped patch mask of instance ``k`` before occlusion by later
    pastes, unclipped (for a foreground's instance: its warped source mask).
    """

    sample: Sample
    pastes: list[Paste]
    silhouettes: list[Silhouette]


@dataclass(frozen=True)
class _Layer:
    """A patch warped into the output box whose top left pixel is ``(x0, y0)``: its alpha
    ``(h, w)`` float32, premultiplied colour ``(h, w, 3)`` float32 and the disjoint masks
    ``(h, w)`` bool of its instances (alpha at least 0.5, each pixel to one instance)."""

    x0: int
    y0: int
    alpha: np.ndarray
    premult: np.ndarray
    masks: list[np.ndarray]

    def overlap(self, width: int, height: int) -> tuple[tuple[slice, slice], tuple[slice, slice]] | None:
        """Slices of the box and of a ``width x height`` image where they overlap (``None`` if nowhere)."""
        h, w = self.alpha.shape
        xa, ya, xb, yb = max(self.x0, 0), max(self.y0, 0), min(self.x0 + w, width), min(self.y0 + h, height)
        if xa >= xb or ya >= yb:
            return None
        return (slice(ya - self.y0, yb - self.y0), slice(xa - self.x0, xb - self.x0)), (slice(ya, yb), slice(xa, xb))


def _warp(cut: Cutout, H: np.ndarray) -> _Layer:
    """Warp a patch by ``H`` (source -> output pixels, bilinear) into the output box it covers.

    The alpha is the warped union of the masks; a pixel where it is at least 0.5 goes to the
    instance whose warped mask is largest there.
    """
    h, w = cut.rgb.shape[:2]
    H = H @ np.array([[1.0, 0.0, cut.x0], [0.0, 1.0, cut.y0], [0.0, 0.0, 1.0]])  # from patch pixels
    corners = np.array([[-0.5, -0.5, 1.0], [w - 0.5, -0.5, 1.0], [-0.5, h - 0.5, 1.0], [w - 0.5, h - 0.5, 1.0]])
    uvw = corners @ H.T
    if not (uvw[:, 2] > 0).all():
        raise ValueError("a pasted patch reaches behind the camera; lower max_angle or use a narrower output camera")
    uv = uvw[:, :2] / uvw[:, 2:]
    x0, y0 = (int(v) - 1 for v in np.floor(uv.min(axis=0)))
    x1, y1 = (int(v) + 2 for v in np.ceil(uv.max(axis=0)))
    to_box = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ H

    def warped(image: np.ndarray) -> np.ndarray:
        return cv2.warpPerspective(
            image, to_box, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )

    union = cut.masks.any(axis=0)
    alpha = warped(union.astype(np.float32))
    premult = warped(cut.rgb.astype(np.float32) * union[..., None])
    inside = alpha >= 0.5
    if len(cut.masks) == 1:
        return _Layer(x0, y0, alpha, premult, [inside])
    owner = np.argmax(np.stack([warped(m.astype(np.float32)) for m in cut.masks]), axis=0)
    return _Layer(x0, y0, alpha, premult, [inside & (owner == k) for k in range(len(cut.masks))])


class PasteMaker:
    """Makes (and writes) the images of a pasted split.

    Per image, in this order from the image's generator: the background, then for objects the
    number of objects and per object its id, its source instance, scale, angle and new position;
    for a foreground its source image, angle and (with ``pan``) new position.
    """

    def __init__(self, settings: PasteSettings, source: PasteSource, backgrounds: BackgroundSource | None = None):
        unset = [name for name in ("obj_ids", "width", "height", "K") if getattr(settings, name) is None]
        if unset:
            raise ValueError(f"settings leave {', '.join(unset)} to the source: give settings.for_source(source)")
        absent = sorted(set(settings.obj_ids) - set(source.obj_ids))
        if absent:
            raise ValueError(f"the source has no candidate instances of objects {absent}")
        self.settings, self.source = settings, source
        self.backgrounds = backgrounds if backgrounds is not None else background_source(settings.backgrounds)
        self.foregrounds = source.foregrounds(settings.obj_ids) if settings.unit == "foreground" else []

    def _position(self, rng: np.random.Generator) -> tuple[float, float]:
        """A uniform random output pixel ``(x, y)``, ``_PLACEMENT_MARGIN`` off the borders."""
        s = self.settings
        mx, my = _PLACEMENT_MARGIN * s.width, _PLACEMENT_MARGIN * s.height
        return float(rng.uniform(mx, s.width - 1 - mx)), float(rng.uniform(my, s.height - 1 - my))

    def _plan_objects(self, rng: np.random.Generator) -> list[tuple[list[Paste], Cutout]]:
        """Draw the image's objects, their sources and placements: one paste each, far to near."""
        s, K = self.settings, self.settings.camera
        count = int(rng.integers(s.min_objects, s.max_objects + 1))
        ids = np.asarray(s.obj_ids)
        chosen = rng.choice(ids, size=count if s.allow_repeats else min(count, len(ids)), replace=s.allow_repeats)
        lo, hi = s.scale
        out = []
        for obj_id in chosen:
            candidates = self.source.items[int(obj_id)]
            rec, gt = candidates[int(rng.integers(len(candidates)))]
            scale = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
            angle = float(rng.uniform(-s.max_angle, s.max_angle))
            centre = self._position(rng)
            R, t, H = paste_transform(rec.K, gt.R, gt.t, K, scale, angle, centre)
            cut = self.source.cutout(rec, [gt])
            source = (rec.scene_id, rec.im_id, gt.index)
            out.append(([Paste(source, gt.obj_id, scale, angle, centre, H, R, t, cut.visib_fracts[0])], cut))
        return sorted(out, key=lambda item: -item[0][0].t[2])  # far to near: later pastes occlude earlier ones

    def _plan_foreground(self, rng: np.random.Generator) -> list[tuple[list[Paste], Cutout]]:
        """Draw the image's source image and its camera turn: one paste of all its instances."""
        s = self.settings
        rec, gts = self.foregrounds[int(rng.integers(len(self.foregrounds)))]
        angle = float(rng.uniform(-s.max_angle, s.max_angle))
        cut = self.source.cutout(rec, gts)
        pixel = cut.centre()
        if s.pan:
            centre = self._position(rng)
        else:  # the output pixel on the centre's ray
            u, v, w = s.camera @ np.linalg.solve(rec.K, [pixel[0], pixel[1], 1.0])
            centre = (float(u / w), float(v / w))
        Q, H = foreground_transform(rec.K, pixel, s.camera, angle, centre)
        pastes = [
            Paste((rec.scene_id, rec.im_id, gt.index), gt.obj_id, 1.0, angle, centre, H, Q @ gt.R, Q @ gt.t, visib)
            for gt, visib in zip(gts, cut.visib_fracts)
        ]
        return [(pastes, cut)]

    def make(self, index: int) -> PastedImage:
        """Generate image ``index`` (deterministic) without writing it."""
        s = self.settings
        rng = np.random.default_rng(s.image_seed(index))
        canvas = self.backgrounds(rng, s.width, s.height).astype(np.float32)
        labels = np.full((s.height, s.width), -1, dtype=np.int32)
        pastes, silhouettes = [], []
        plan = self._plan_objects(rng) if s.unit == "object" else self._plan_foreground(rng)
        for group, cut in plan:  # instances pasted together share one homography
            layer = _warp(cut, group[0].homography)
            where = layer.overlap(s.width, s.height)
            if where is not None:
                src, dst = where
                canvas[dst] = layer.premult[src] + (1.0 - layer.alpha[src][..., None]) * canvas[dst]
            for paste, mask in zip(group, layer.masks, strict=True):
                if where is not None:
                    labels[dst][mask[src]] = len(pastes)
                pastes.append(paste)
                silhouettes.append(Silhouette(layer.x0, layer.y0, mask))
        instances = []
        for k, (paste, sil) in enumerate(zip(pastes, silhouettes)):
            visible = labels == k
            fraction = paste.source_visib_fract * np.count_nonzero(visible) / max(sil.area, 1)
            instances.append(Instance(paste.obj_id, paste.R, paste.t, visible, float(min(fraction, 1.0))))
        image = np.clip(canvas + 0.5, 0, 255).astype(np.uint8)
        scene_id, im_id = s.location(index)
        return PastedImage(Sample(image, s.camera, instances, scene_id, im_id), pastes, silhouettes)

    def write(self, index: int, split_dir: Path) -> WrittenImage:
        """Generate image ``index`` and write its rgb and mask files; returns its annotations."""
        made = self.make(index)
        sample, (w, h) = made.sample, made.sample.size
        gt_info = []
        for inst, paste, sil in zip(sample.instances, made.pastes, made.silhouettes):
            whole = paste.source_visib_fract >= 1.0  # the patch is the whole object: its full silhouette is known
            full = {"bbox_obj": sil.bbox(), "px_count_all": sil.area, "px_count_valid": sil.count_in_image(w, h)}
            gt_info.append(gt_info_entry(inst.mask_visib, inst.visib_fract, **(full if whole else {})))
        return write_image(split_dir, index, sample, gt_info, self.settings.image_format)


def _output_ids(out_models: Path, obj_ids: Sequence[int] | None) -> list[int] | None:
    """The objects to paste: ``obj_ids``, else those of an existing ``out_models`` folder, else ``None`` (all)."""
    if obj_ids is not None:
        return sorted({int(i) for i in obj_ids})
    info = out_models / "models_info.json"
    return sorted(int(k) for k in read_json(info)) if info.is_file() else None


def _write_models(source: PasteSource, out_models: Path, objects: list[ObjectModel]) -> None:
    """Give ``out_models`` the source models of ``objects`` (their files and ``models_info.json`` entries)."""
    if (out_models / "models_info.json").is_file() or set(source.models) == {o.obj_id for o in objects}:
        prepare_models(out_models, objects, source.models_dir)  # checks the ids, or copies the whole folder
        return
    info = read_json(source.models_dir / "models_info.json")
    out_models.mkdir(parents=True, exist_ok=True)
    for obj in objects:
        for path in sorted(source.models_dir.glob(f"obj_{obj.obj_id:06d}.*")):
            atomic_write_bytes(out_models / path.name, path.read_bytes())
    write_json_atomic(out_models / "models_info.json", {str(o.obj_id): info[str(o.obj_id)] for o in objects})


def paste_split(
    out_root: str | Path,
    settings: PasteSettings,
    n: int,
    *,
    models_subdir: str = "models",
    flush_every: int = 50,
    progress: bool = True,
) -> SynthResult:
    """Generate (or complete) the pasted BOP split ``out_root/<settings.split>`` of ``n`` images.

    Args:
        out_root: dataset folder of the output; ``out_root/models`` is written unless present.
        settings: what determines the images, the source split among them; what it leaves
            ``None`` is the source's (:meth:`PasteSettings.for_source`).
        n: number of images (image indices ``0 .. n-1``).
        models_subdir: the source's models folder, beside the source split.
        flush_every, progress: as :func:`e2e_segpose.synth.generate.generate_split`.

    Raises:
        ValueError: bad arguments, a source without candidates, an output split equal to the
            source, or one made with other settings or holding more than ``n`` images.
        FileNotFoundError: the source split or models, or ``settings.backgrounds``, do not exist.
    """
    if n < 1 or flush_every < 1:
        raise ValueError(f"n and flush_every must be positive, got {n} and {flush_every}")
    out_root = Path(out_root)
    split_dir = out_root / settings.split
    source_dir = Path(settings.source)
    if split_dir.resolve() == source_dir.resolve():
        raise ValueError(f"the output split {split_dir} is the source split; use another --out or --split")
    source = PasteSource(
        source_dir.parent,
        source_dir.name,
        _output_ids(out_root / "models", settings.obj_ids),
        min_visib_fract=settings.min_visib_fract,
        masks=settings.masks,
        models_subdir=models_subdir,
    )
    settings = settings.for_source(source)
    maker = PasteMaker(settings, source)  # fails now on a bad backgrounds folder
    objects = [source.models[i] for i in settings.obj_ids]
    record: dict[str, Any] = {
        **asdict(settings),
        **{key: list(getattr(settings, key)) for key in ("K", "obj_ids", "scale")},  # as JSON reads them back
        "objects": objects_signature(objects),
        "source_instances": source.signature(settings.unit),
    }
    open_split(split_dir, settings, n, record)
    _write_models(source, out_root / "models", objects)

    def records(todo: list[int]) -> Generator[WrittenImage, None, None]:
        return (maker.write(index, split_dir) for index in todo)

    try:
        return write_split(
            split_dir, settings, n, records, flush_every=flush_every, desc=f"paste {settings.split}", progress=progress
        )
    finally:
        source.close()

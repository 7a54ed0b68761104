"""Synthetic training and test scenes, written as BOP splits (``segpose synth``).

As the paper (Sec. 4.1): 3 to 8 objects at random image locations, orientations and
distances over random backgrounds, so that they occlude each other. Per image, the scene is
drawn by :mod:`e2e_segpose.synth.scene_sampling` (objects, poses, occlusion profile, lighting),
rendered (:mod:`e2e_segpose.synth.render`: the occlusion state and the visible masks come from
its label map) and composited over a background (:mod:`e2e_segpose.synth.backgrounds`). This
module runs those jobs (:class:`ImageMaker`, in ``workers`` processes) and writes the split
(with :mod:`e2e_segpose.synth.split_writer`, which ``segpose paste`` shares).

Every rendered instance is annotated, however hidden: ``scene_gt_info.json`` records its
``visib_fract`` (visible pixels over the pixels of its full projected silhouette, counted in
and out of the image as the BOP toolkit does), and readers filter, e.g.
``BopDataset(..., min_visib_fract=0.1)``.

Determinism and resuming: image ``g`` of a split is drawn from
``SeedSequence([seed, crc32(split), g])`` alone, so the output does not depend on
``workers`` and a re-run regenerates exactly what is missing. Images are BOP-numbered
``scene = g // images_per_scene``, ``im_id = g % images_per_scene``. Every file is written to a
temporary name and moved into place; a scene's JSONs are rewritten (atomically) every
``flush_every`` images and at the end, and ``synth_manifest.json`` (last) lists the CRC-32 of
every file of every complete image. A re-run with the same settings (``synth_config.json``)
skips the images whose files all match the manifest and regenerates the rest; a run with
different settings into the same split is refused, and so is a run asking for fewer images than
the split holds (it is never truncated).
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Generator, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from e2e_segpose.data.bop_models import read_models
from e2e_segpose.data.bop_scene import gt_info_entry
from e2e_segpose.data.sample import Instance, Sample
from e2e_segpose.data.workers import quiet_worker, starting_workers
from e2e_segpose.geometry import intrinsics_matrix
from e2e_segpose.objects import ObjectModel
from e2e_segpose.synth.backgrounds import BackgroundSource, background_source
from e2e_segpose.synth.embedded import embedded_objects
from e2e_segpose.synth.render import Renderer, Rendering, Silhouette
from e2e_segpose.synth.scene_sampling import OCCLUSION_PROFILES, ROTATION_SAMPLERS, SceneSpec, sample_scene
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
    "DEFAULT_K",
    "default_intrinsics",
    "SynthSettings",
    "SynthImage",
    "ImageMaker",
    "generate_split",
]

DEFAULT_K = intrinsics_matrix(572.4114, 573.57043, 325.2611, 242.04899)
"""LINEMOD / Occluded-LINEMOD intrinsics (640 x 480)."""


def default_intrinsics(width: int, height: int) -> np.ndarray:
    """:data:`DEFAULT_K` scaled from 640 x 480 to ``width x height`` (same field of view)."""
    sx, sy = width / 640.0, height / 480.0
    return intrinsics_matrix(DEFAULT_K[0, 0] * sx, DEFAULT_K[1, 1] * sy, DEFAULT_K[0, 2] * sx, DEFAULT_K[1, 2] * sy)


@dataclass(frozen=True)
class SynthSettings(SplitNumbering):
    """Everything that determines a synthetic split's images (recorded in ``synth_config.json``).

    Attributes:
        split: split folder name.
        seed: random seed; with ``split`` it determines every image.
        width, height, K: image size and camera, row-major (any 9 numbers, e.g. a ``(3, 3)``
            array, stored as a tuple; default: :data:`DEFAULT_K`, scaled to the image size by
            :func:`default_intrinsics`).
        min_objects, max_objects: range of the number of objects per image.
        occlusion: ``"normal"`` or ``"heavy"`` (see
            :data:`~e2e_segpose.synth.scene_sampling.OCCLUSION_PROFILES`).
        allow_repeats: allow several instances of one object per image.
        rotations: ``"uniform"`` on SO(3) (the paper) or ``"upright"`` tabletop views
            (:func:`~e2e_segpose.synth.scene_sampling.upright_rotation`).
        backgrounds: folder of background images (stored absolute; default: procedural backgrounds).
        image_format: ``"jpg"`` (quality 95, as BOP's PBR splits) or ``"png"``.
        images_per_scene: images per BOP scene folder.

    Raises:
        ValueError: a bad value, naming the field.
    """

    split: str = "train"
    seed: int = 0
    width: int = 640
    height: int = 480
    K: tuple[float, ...] | None = None  # row-major; None: default_intrinsics(width, height)
    min_objects: int = 3
    max_objects: int = 8
    occlusion: str = "normal"
    allow_repeats: bool = False
    rotations: str = "uniform"
    backgrounds: str | None = None
    image_format: str = "jpg"
    images_per_scene: int = 1000

    def __post_init__(self) -> None:
        self.check_split_fields()
        self.store_camera(default_intrinsics(self.width, self.height) if self.K is None else self.K)
        if self.occlusion not in OCCLUSION_PROFILES:
            raise ValueError(f"occlusion must be one of {sorted(OCCLUSION_PROFILES)}, got {self.occlusion!r}")
        if self.rotations not in ROTATION_SAMPLERS:
            raise ValueError(f"rotations must be one of {sorted(ROTATION_SAMPLERS)}, got {self.rotations!r}")


@dataclass
class SynthImage:
    """One generated image: the sample and each instance's full silhouette."""

    sample: Sample
    silhouettes: list[Silhouette]


@dataclass
class _Rendered:
    """Image ``index`` after its GL work; ``rng`` continues where the scene sampling stopped."""

    index: int
    rng: np.random.Generator
    spec: SceneSpec
    rendering: Rendering
    silhouettes: list[Silhouette]


class ImageMaker:
    """Makes (and writes) the images of a synthetic split; holds one :class:`Renderer`.

    An image is made in two stages: the GL stage (scene sampling, render, silhouettes) and the
    CPU stage (background, compositing, masks, encoding, files). :meth:`write_many` runs the CPU
    stage of one image in a helper thread while this thread renders the next (OpenCV, zlib,
    NumPy and file writes release the GIL); the images do not depend on it.
    """

    def __init__(
        self, settings: SynthSettings, objects: Sequence[ObjectModel], backgrounds: BackgroundSource | None = None
    ) -> None:
        if not objects:
            raise ValueError("objects must not be empty")
        self.settings = settings
        self.objects = list(objects)
        self.backgrounds = backgrounds if backgrounds is not None else background_source(settings.backgrounds)
        self._renderer: Renderer | None = None

    @property
    def renderer(self) -> Renderer:
        if self._renderer is None:
            self._renderer = Renderer(self.settings.width, self.settings.height)
        return self._renderer

    def scene(self, rng: np.random.Generator) -> SceneSpec:
        """Sample one scene with this split's settings."""
        s = self.settings
        return sample_scene(
            rng, self.objects, s.camera, s.width, s.height,
            min_objects=s.min_objects, max_objects=s.max_objects, occlusion=s.occlusion, allow_repeats=s.allow_repeats,
            rotations=s.rotations,
        )  # fmt: skip

    def _render(self, index: int) -> _Rendered:
        """GL stage: sample the scene, render it and the objects' full silhouettes."""
        s = self.settings
        rng = np.random.default_rng(s.image_seed(index))
        spec = self.scene(rng)
        rendering = self.renderer.render(spec.objects_and_poses, s.camera, spec.lighting)
        silhouettes = self.renderer.silhouettes(spec.objects_and_poses, s.camera, rendering.labels)
        return _Rendered(index, rng, spec, rendering, silhouettes)

    def _finish(self, rendered: _Rendered) -> SynthImage:
        """CPU stage: draw the background, composite, and build the instances."""
        s = self.settings
        background = self.backgrounds(rendered.rng, s.width, s.height)
        instances = []
        for i, ((model, R, t), full) in enumerate(zip(rendered.spec.objects_and_poses, rendered.silhouettes)):
            visible = rendered.rendering.labels == i
            fraction = float(np.count_nonzero(visible)) / full.area if full.area else 0.0
            instances.append(Instance(model.obj_id, R, t, visible, min(fraction, 1.0)))
        scene_id, im_id = s.location(rendered.index)
        sample = Sample(rendered.rendering.composite(background), s.camera, instances, scene_id, im_id)
        return SynthImage(sample, rendered.silhouettes)

    def make(self, index: int) -> SynthImage:
        """Generate image ``index`` (deterministic) without writing it."""
        return self._finish(self._render(index))

    def _save(self, index: int, made: SynthImage, split_dir: Path) -> WrittenImage:
        """Write an image's rgb and mask files; returns its annotations."""
        sample, (w, h) = made.sample, made.sample.size
        gt_info = [
            gt_info_entry(
                inst.mask_visib,
                inst.visib_fract,
                bbox_obj=full.bbox(),
                px_count_all=full.area,
                px_count_valid=full.count_in_image(w, h),
            )  # fmt: skip
            for inst, full in zip(sample.instances, made.silhouettes)
        ]
        return write_image(split_dir, index, sample, gt_info, self.settings.image_format)

    def _finish_and_save(self, rendered: _Rendered, split_dir: Path) -> WrittenImage:
        return self._save(rendered.index, self._finish(rendered), split_dir)

    def write(self, index: int, split_dir: Path) -> WrittenImage:
        """Generate image ``index`` and write its files (no pipelining); returns its annotations."""
        return self._finish_and_save(self._render(index), split_dir)

    def write_many(self, indices: Sequence[int], split_dir: Path) -> Iterator[WrittenImage]:
        """Generate and write images, pipelined (see the class docstring); yields in order.

        If rendering fails or is interrupted, the image being finished is still written (but
        not yielded) before the exception propagates.
        """
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="synth-write") as pool:
            pending = None
            for index in indices:
                rendered = self._render(index)
                if pending is not None:
                    yield pending.result()
                pending = pool.submit(self._finish_and_save, rendered, split_dir)
            if pending is not None:
                yield pending.result()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


_WORKER: ImageMaker | None = None


def _init_worker(settings: SynthSettings, objects: list[ObjectModel]) -> None:
    global _WORKER
    quiet_worker()  # Ctrl-C is the parent's to handle: it terminates the pool
    _WORKER = ImageMaker(settings, objects)


def _work(job: tuple[list[int], Path]) -> list[WrittenImage]:
    assert _WORKER is not None
    return list(_WORKER.write_many(*job))


def _records(
    maker_args: tuple[SynthSettings, list[ObjectModel]], todo: list[int], split_dir: Path, workers: int
) -> Generator[WrittenImage, None, None]:
    """Generate and write the images, in this process or in ``workers`` spawned processes.

    The pool is terminated (its workers stopped and joined) when this generator ends, is closed
    or raises, e.g. on ``KeyboardInterrupt`` in this process; the workers ignore SIGINT
    (:func:`~e2e_segpose.data.workers.quiet_worker`).
    """
    if workers == 1:
        maker = ImageMaker(*maker_args)
        try:
            yield from maker.write_many(todo, split_dir)
        finally:
            maker.close()
        return
    size = max(1, min(8, len(todo) // (4 * workers)))  # chunks keep each worker's pipeline busy
    jobs = [(todo[i : i + size], split_dir) for i in range(0, len(todo), size)]
    # spawn, not fork: each worker needs its own fresh OpenGL context
    pool = None
    try:
        with starting_workers():  # a Ctrl-C now waits until the workers ignore it
            pool = multiprocessing.get_context("spawn").Pool(workers, _init_worker, maker_args)
        for records in pool.imap_unordered(_work, jobs):
            yield from records
    finally:
        if pool is not None:
            pool.terminate()  # stops and joins the workers


def generate_split(
    out_root: str | Path,
    settings: SynthSettings | None = None,
    n: int = 1000,
    objects: Sequence[ObjectModel] | None = None,
    *,
    models_dir: str | Path | None = None,
    workers: int = 1,
    flush_every: int = 50,
    progress: bool = True,
) -> SynthResult:
    """Generate (or complete) a synthetic BOP split ``out_root/<settings.split>`` of ``n`` images.

    Args:
        out_root: dataset folder; ``out_root/models`` is written too unless present.
        settings: what determines the images (default: ``SynthSettings()``, a ``train`` split).
        n: number of images (image indices ``0 .. n-1``).
        objects: models to render (default: the embedded objects).
        models_dir: a BOP ``models`` folder to render instead (copied to ``out_root/models``).
        workers: processes generating images in parallel (results do not depend on it).
        flush_every: images between two atomic rewrites of the scene JSONs.
        progress: show a tqdm progress bar.

    Raises:
        ValueError: bad arguments, or the split exists with different settings or holds more
            than ``n`` images.
        FileNotFoundError: ``models_dir`` or ``settings.backgrounds`` does not exist.
    """
    settings = SynthSettings() if settings is None else settings
    if n < 1 or workers < 1 or flush_every < 1:
        raise ValueError(f"n, workers and flush_every must be positive, got {n}, {workers}, {flush_every}")
    if objects is not None and models_dir is not None:
        raise ValueError("give objects or models_dir, not both")
    models_path = Path(models_dir) if models_dir is not None else None
    if models_path is not None:
        objects = read_models(models_path)
    objects = embedded_objects() if objects is None else list(objects)
    if not objects:
        raise ValueError("objects must not be empty")
    if len({o.obj_id for o in objects}) != len(objects):
        raise ValueError(f"objects have repeated ids: {[o.obj_id for o in objects]}")
    background_source(settings.backgrounds)  # fail now, in this process, on a bad folder
    out_root = Path(out_root)
    split_dir = out_root / settings.split
    record = {**asdict(settings), "K": list(settings.K), "objects": objects_signature(objects)}
    open_split(split_dir, settings, n, record)
    prepare_models(out_root / "models", objects, models_path)

    def records(todo: list[int]) -> Generator[WrittenImage, None, None]:
        return _records((settings, objects), todo, split_dir, min(workers, max(len(todo), 1)))

    return write_split(
        split_dir, settings, n, records, flush_every=flush_every, desc=f"synth {settings.split}", progress=progress
    )

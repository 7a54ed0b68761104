"""The split writer that ``segpose synth`` and ``segpose paste`` share (:mod:`.generate`, :mod:`.paste`).

A generated split (rendered or pasted) is written the same way. Before any image,
:func:`open_split` records its settings (a frozen dataclass mixing in :class:`SplitNumbering`) in
``synth_config.json``, or checks them on a re-run (:func:`check_or_write_config`), and refuses to
truncate the split (:func:`check_no_images_beyond`). Image ``g`` is drawn from
``SeedSequence([seed, crc32(split), g])`` alone and numbered ``scene = g // images_per_scene``,
``im_id = g % images_per_scene``; its files go through ``data``'s BOP writers
(:func:`write_image`); per scene, the annotations and ``synth_manifest.json`` (the CRC-32 of every
file of every complete image) are rewritten every ``flush_every`` images (:class:`SceneBook`,
:class:`SplitBooks`); :func:`write_split` runs a maker's images into the split, skipping those
already complete.
"""

from __future__ import annotations

import hashlib
import zlib
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from e2e_segpose.data.bop_files import read_json, remove_temp_files, write_json_atomic
from e2e_segpose.data.bop_models import copy_models, write_models
from e2e_segpose.data.bop_scene import SceneWriter, gt_entry, scene_dirs, write_image_files
from e2e_segpose.data.checks import check_intrinsics
from e2e_segpose.data.sample import Sample
from e2e_segpose.objects import ObjectModel

__all__ = [
    "CONFIG_FILE",
    "MANIFEST_FILE",
    "SplitNumbering",
    "WrittenImage",
    "SynthResult",
    "SETTINGS_ADDED_LATER",
    "objects_signature",
    "check_or_write_config",
    "prepare_models",
    "check_no_images_beyond",
    "open_split",
    "write_image",
    "SceneBook",
    "SplitBooks",
    "write_split",
]

CONFIG_FILE = "synth_config.json"
MANIFEST_FILE = "synth_manifest.json"


class SplitNumbering:
    """What the settings of a generated split share (``generate.SynthSettings``, ``paste.PasteSettings``):
    the camera, per-image seeds and the numbering of images into scenes.

    Reads the fields below of the frozen dataclass it is mixed into (``K`` row-major; ``width``,
    ``height`` and ``K`` may be left ``None`` for the source of a pasted split to fill in); the
    helpers of this module take either settings as a ``SplitNumbering``.
    """

    split: str
    seed: int
    width: int | None
    height: int | None
    K: tuple[float, ...] | None
    min_objects: int
    max_objects: int
    allow_repeats: bool
    backgrounds: str | None
    image_format: str
    images_per_scene: int

    def store_as(self, **kinds: Callable[[Any], Any]) -> None:
        """Store each named field converted by its function (``seed=int``...), as JSON writes it; ``None`` stays."""
        for name, kind in kinds.items():
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, kind(value))

    def check_split_fields(self) -> None:
        """Store the fields above as JSON writes them (``backgrounds`` as an absolute path), then check
        them: :meth:`check_numbering`, an image size of at least 8 x 8, ``1 <= min_objects <= max_objects``.

        ``K`` is the settings' to store (:meth:`store_camera`): its default depends on them.
        """
        self.store_as(
            seed=int,
            width=int,
            height=int,
            min_objects=int,
            max_objects=int,
            allow_repeats=bool,
            backgrounds=lambda folder: str(Path(folder).resolve()),
            images_per_scene=int,
        )
        self.check_numbering()
        if any(side is not None and side < 8 for side in (self.width, self.height)):
            raise ValueError(f"width and height must be at least 8, got {self.width} x {self.height}")
        if not 1 <= self.min_objects <= self.max_objects:
            raise ValueError(f"need 1 <= min_objects <= max_objects, got {self.min_objects} and {self.max_objects}")

    def store_camera(self, K: Any) -> None:
        """Store ``K`` (any 9 numbers, e.g. a ``(3, 3)`` array) as the row-major tuple recorded, or raise
        ``ValueError`` naming ``K``."""
        object.__setattr__(self, "K", tuple(float(v) for v in check_intrinsics(np.reshape(K, (3, 3)), "K").flat))

    def check_numbering(self) -> None:
        """Raise ``ValueError`` for a negative seed, a split that is not a plain folder name, an unknown
        image format or a scene size below 1."""
        if self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed}")
        if not self.split or "/" in self.split or self.split in (".", ".."):
            raise ValueError(f"split must be a plain folder name, got {self.split!r}")
        if self.image_format not in ("jpg", "png"):
            raise ValueError(f"image_format must be 'jpg' or 'png', got {self.image_format!r}")
        if self.images_per_scene < 1:
            raise ValueError(f"images_per_scene must be positive, got {self.images_per_scene}")

    @property
    def camera(self) -> np.ndarray:
        """The ``(3, 3)`` camera matrix of the written images."""
        return np.reshape(np.asarray(self.K, dtype=np.float64), (3, 3))

    def image_seed(self, index: int) -> np.random.SeedSequence:
        """The seed of image ``index`` of the split (independent of any other image)."""
        return np.random.SeedSequence([self.seed, zlib.crc32(self.split.encode()), index])

    def location(self, index: int) -> tuple[int, int]:
        """``(scene_id, im_id)`` of image ``index``."""
        return divmod(index, self.images_per_scene)


@dataclass(frozen=True)
class WrittenImage:
    """What a maker (or a worker process) sends back for one written image: its annotations and file checksums."""

    index: int
    K: np.ndarray
    gt: list[dict[str, Any]]
    gt_info: list[dict[str, Any]]
    files: dict[str, int]


@dataclass(frozen=True)
class SynthResult:
    """Outcome of ``generate_split`` and ``paste_split`` (:func:`write_split`)."""

    split_dir: Path
    generated: int
    skipped: int


def objects_signature(objects: Sequence[ObjectModel]) -> list[dict[str, Any]]:
    """Per object: id, name, symmetry and a SHA-1 of the mesh (vertices, faces)."""
    out = []
    for o in objects:
        digest = hashlib.sha1(np.ascontiguousarray(o.mesh.vertices, dtype=np.float64).tobytes())
        digest.update(np.ascontiguousarray(o.mesh.faces, dtype=np.int64).tobytes())
        out.append({"obj_id": o.obj_id, "name": o.name, "symmetric": o.symmetric, "mesh_sha1": digest.hexdigest()})
    return out


SETTINGS_ADDED_LATER = {"rotations": "uniform"}
"""Settings absent from older ``synth_config.json`` files, with the value those splits were made with.

A key holding this value compares as if absent (:func:`check_or_write_config`): a rendered split
made before ``rotations`` existed had uniform rotations, and pasted splits of earlier versions
recorded ``rotations: uniform`` too, where it meant nothing (pasting has no rotation sampler).
"""


def _compared(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` less the keys that hold their :data:`SETTINGS_ADDED_LATER` value."""
    return {k: v for k, v in config.items() if k not in SETTINGS_ADDED_LATER or SETTINGS_ADDED_LATER[k] != v}


def check_or_write_config(split_dir: Path, record: dict[str, Any]) -> None:
    """Write ``record`` as the split's ``synth_config.json``, or refuse a split recorded with other settings.

    Raises:
        ValueError: the recorded settings differ (naming the keys that do).
    """
    path = split_dir / CONFIG_FILE
    if path.is_file():
        old = read_json(path)
        new = _compared(record)
        if isinstance(old, dict):
            old = _compared(old)
        if old != new:
            keys = (
                sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k)) if isinstance(old, dict) else ["*"]
            )
            raise ValueError(
                f"{path}: this split was generated with other settings ({', '.join(keys)} differ); "
                "use another --out or --split, or delete the split"
            )
    else:
        split_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, record)


def prepare_models(models_out: Path, objects: Sequence[ObjectModel], models_dir: Path | None) -> None:
    """Write the split's ``models/`` folder unless it exists; check its ids when it does."""
    info = models_out / "models_info.json"
    if info.is_file():
        ids = read_json(info)
        if not isinstance(ids, dict) or sorted(int(k) for k in ids) != sorted(o.obj_id for o in objects):
            raise ValueError(f"{info} lists other objects than the ones being rendered; use another --out")
    elif models_dir is not None:
        copy_models(models_dir, models_out)
    else:
        write_models(objects, models_out)


def check_no_images_beyond(split_dir: Path, settings: SplitNumbering, n: int) -> None:
    """Refuse a split that already holds images of index ``n`` or above (a split is never truncated)."""
    held = []
    for scene_dir in scene_dirs(split_dir):
        first = int(scene_dir.name) * settings.images_per_scene
        if first + settings.images_per_scene <= n:
            continue  # every image this scene can hold is wanted
        for name in ("scene_gt.json", MANIFEST_FILE):
            path = scene_dir / name
            data = read_json(path) if path.is_file() else {}
            if not isinstance(data, dict):
                raise ValueError(f"{path} must map image ids to entries")
            held += [first + int(key) for key in data if str(key).isdigit()]
    beyond = sorted({index for index in held if index >= n})
    if beyond:
        raise ValueError(
            f"{split_dir} already holds images up to index {beyond[-1]}, more than the {n} asked for (--n); "
            f"re-run with --n {beyond[-1] + 1} or more to complete it, or use another --out or --split"
        )


def open_split(split_dir: Path, settings: SplitNumbering, n: int, record: dict[str, Any]) -> None:
    """Before any image of a split is made: record its settings (``record``, what ``synth_config.json``
    holds) or check them (:func:`check_or_write_config`), then refuse to truncate it
    (:func:`check_no_images_beyond`)."""
    check_or_write_config(split_dir, record)
    check_no_images_beyond(split_dir, settings, n)


def write_image(
    split_dir: Path, index: int, sample: Sample, gt_info: list[dict[str, Any]], image_format: str
) -> WrittenImage:
    """Write image ``index``'s rgb and mask files into its scene folder; returns its record.

    ``sample`` is the image (its scene and image ids, its instances' poses and masks), ``gt_info``
    its instances' ``scene_gt_info.json`` entries.
    """
    scene_dir = split_dir / f"{sample.scene_id:06d}"
    masks = [inst.mask_visib for inst in sample.instances]
    files = write_image_files(scene_dir, sample.im_id, sample.image, masks, image_format)
    gt = [gt_entry(inst.obj_id, inst.R, inst.t) for inst in sample.instances]
    return WrittenImage(index, sample.K, gt, gt_info, files)


class SceneBook:
    """One scene's annotations (``SceneWriter``) and manifest of verified image files."""

    def __init__(self, scene_dir: Path) -> None:
        self.scene_dir = scene_dir
        for folder in (scene_dir, scene_dir / "rgb", scene_dir / "mask_visib"):
            remove_temp_files(folder)
        self.writer = SceneWriter(scene_dir)
        path = scene_dir / MANIFEST_FILE
        data = read_json(path) if path.is_file() else {}
        if not isinstance(data, dict):
            raise ValueError(f"{path} must map image ids to file checksums")
        self.manifest: dict[int, dict[str, int]] = {int(k): v for k, v in data.items()}
        self.pending = 0

    def is_complete(self, im_id: int) -> bool:
        """Whether the image is annotated and every file it lists is present with its checksum."""
        files = self.manifest.get(im_id)
        if files is None or im_id not in self.writer.complete_ids():
            return False
        if len(files) != len(self.writer.gt[im_id]) + 1:  # rgb + one mask per instance
            return False
        for rel, crc in files.items():
            path = self.scene_dir / rel
            if not path.is_file() or zlib.crc32(path.read_bytes()) != crc:
                return False
        return True

    def add(self, im_id: int, record: WrittenImage) -> None:
        self.writer.add(im_id, record.K, record.gt, record.gt_info)
        self.manifest[im_id] = record.files
        self.pending += 1

    def flush(self) -> None:
        """Write the scene JSONs, then the manifest (which is what marks images complete)."""
        if self.pending:
            self.writer.flush()
            write_json_atomic(self.scene_dir / MANIFEST_FILE, {k: self.manifest[k] for k in sorted(self.manifest)})
            self.pending = 0


class SplitBooks:
    """The :class:`SceneBook` of every scene holding images ``0 .. n - 1`` of a split, and which of
    those images are still to be made (``todo``, in index order: not complete on disk)."""

    def __init__(self, split_dir: Path, numbering: SplitNumbering, n: int, flush_every: int) -> None:
        self.numbering = numbering
        self.flush_every = flush_every
        self.books: dict[int, SceneBook] = {}
        self.todo: list[int] = []
        for index in range(n):
            scene_id, im_id = numbering.location(index)
            if scene_id not in self.books:
                self.books[scene_id] = SceneBook(split_dir / f"{scene_id:06d}")
            book = self.books[scene_id]
            if not book.is_complete(im_id):
                self.todo.append(index)

    def add(self, index: int, record: WrittenImage) -> None:
        """Record image ``index``; its scene's files are rewritten every ``flush_every`` images."""
        scene_id, im_id = self.numbering.location(index)
        book = self.books[scene_id]
        book.add(im_id, record)
        if book.pending >= self.flush_every:
            book.flush()

    def flush(self) -> None:
        """Write what every scene has pending."""
        for book in self.books.values():
            book.flush()


def write_split(
    split_dir: Path,
    numbering: SplitNumbering,
    n: int,
    records: Callable[[list[int]], Generator[WrittenImage, None, None]],
    *,
    flush_every: int,
    desc: str,
    progress: bool,
) -> SynthResult:
    """Make and record images ``0 .. n - 1`` of a split, but those already complete on disk.

    ``records(todo)`` makes and writes the images of the indices ``todo`` (in index order, not
    complete on disk) and yields their records, in any order. It is closed when this returns or
    raises (e.g. on ``KeyboardInterrupt``: workers stop now, not when it is collected), and what
    every scene has pending is flushed either way; ``desc`` names the tqdm progress bar.
    """
    books = SplitBooks(split_dir, numbering, n, flush_every)
    todo = books.todo
    skipped = n - len(todo)
    bar = tqdm(total=n, initial=skipped, unit="img", desc=desc, disable=not progress, dynamic_ncols=True)
    made = records(todo)
    try:
        for record in made:
            books.add(record.index, record)
            bar.update(1)
    finally:
        made.close()
        bar.close()
        books.flush()
    return SynthResult(split_dir=split_dir, generated=len(todo), skipped=skipped)

"""BOP-format datasets: read splits and object models, write them back.

The layout (https://bop.felk.cvut.cz/datasets/, as used by ``lmo`` and ``ycbv``)::

    ROOT/models/models_info.json, obj_000001.ply, ...   PLY in millimetres
    ROOT/<split>/<scene_id:06d>/scene_camera.json        per image: cam_K (row-major), depth_scale
                               scene_gt.json             per image: [{obj_id, cam_R_m2c, cam_t_m2c (mm)}]
                               scene_gt_info.json        per image and instance: visib_fract, bboxes, ...
                               rgb/<im_id:06d>.png|.jpg
                               mask_visib/<im_id:06d>_<instance:06d>.png

Units are converted at this boundary: millimetres in the files, metres in :class:`Sample`.
Every file problem (missing, malformed, undecodable, wrong size) raises ``FileNotFoundError``
or ``ValueError`` naming the file. Writers replace files atomically (temporary file in the same
folder, then ``os.replace``), so an interrupted writer never leaves a partial file under a
final name; this guards against the process dying, not against power loss (no ``fsync``).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image

from e2e_segpose.data.sample import Instance, Sample
from e2e_segpose.objects import DEFAULT_NUM_POINTS, ObjectModel

__all__ = [
    "IMAGE_EXTENSIONS",
    "TEMP_MARKER",
    "BopDataset",
    "SceneWriter",
    "atomic_write_bytes",
    "check_intrinsics",
    "check_pose",
    "check_sample",
    "copy_models",
    "encode_image",
    "encode_mask",
    "gt_entry",
    "gt_info_entry",
    "mask_bbox",
    "read_image",
    "read_json",
    "read_mask",
    "read_models",
    "remove_temp_files",
    "scene_dirs",
    "write_image_files",
    "write_json_atomic",
    "write_models",
    "write_sample",
    "write_split",
]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
"""RGB image extensions looked for in ``rgb/``, in this order."""

TEMP_MARKER = ".tmp-"
"""Part of every temporary file name the writers use (``.<name>.tmp-<pid>-<random>``)."""

_MM = 1000.0


def mask_bbox(mask: np.ndarray, x0: int = 0, y0: int = 0) -> tuple[int, int, int, int]:
    """BOP box ``(x, y, width, height)`` of the true pixels of ``mask (h, w)`` offset by ``(x0, y0)``.

    Returns ``(-1, -1, -1, -1)`` for an empty mask, as the BOP toolkit does.
    """
    cols = np.flatnonzero(mask.any(axis=0))
    if len(cols) == 0:
        return (-1, -1, -1, -1)
    rows = np.flatnonzero(mask.any(axis=1))
    return (int(cols[0]) + x0, int(rows[0]) + y0, int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1))


def check_intrinsics(K: np.ndarray, name: str = "K") -> np.ndarray:
    """Return ``K`` as a float64 ``(3, 3)`` camera matrix, or raise ValueError naming ``name``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"{name} must be a finite (3, 3) camera matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"{name} must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
    return K


def check_pose(R: np.ndarray, t: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Return ``R (3, 3)`` and ``t (3,)`` as float64, or raise ValueError naming ``name``."""
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise ValueError(f"{name}: R must be finite (3, 3) and t finite (3,), got {R.shape} and {t.shape}")
    return R, t


# ---------------------------------------------------------------------------------------------
# Low-level file I/O
# ---------------------------------------------------------------------------------------------


def read_json(path: str | Path) -> Any:
    """Parse a JSON file.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not valid JSON (message names the file and position).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"BOP file not found: {path}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"malformed JSON in {path}: {exc}") from exc


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}{TEMP_MARKER}{os.getpid()}-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json_atomic(path: str | Path, data: dict[str, Any]) -> None:
    """Write a dict as JSON atomically, one top-level entry per line (BOP-like layout).

    Floats are written with ``repr`` precision, so they read back bit-identical.
    """
    lines = [f"  {json.dumps(str(key))}: {json.dumps(value)}" for key, value in data.items()]
    text = "{\n" + ",\n".join(lines) + "\n}\n" if lines else "{}\n"
    atomic_write_bytes(path, text.encode("utf-8"))


def remove_temp_files(folder: str | Path) -> int:
    """Delete the writers' leftover temporary files directly in ``folder``; returns how many."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    stale = [p for p in folder.iterdir() if p.name.startswith(".") and TEMP_MARKER in p.name and p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return len(stale)


def _open_image(path: Path) -> Image.Image:
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    try:
        im = Image.open(io.BytesIO(path.read_bytes()))
        im.load()  # decode now: truncated or corrupt files fail here
    except Exception as exc:
        raise ValueError(f"cannot decode image {path}: {exc}") from exc
    return im


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB (grey, palette and RGBA are converted)."""
    im = _open_image(Path(path))
    return np.asarray(im.convert("RGB") if im.mode != "RGB" else im, dtype=np.uint8)


def read_mask(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a mask PNG as ``(H, W)`` bool (non-zero = inside); check its ``shape`` if given."""
    path = Path(path)
    im = _open_image(path)
    mask = np.asarray(im.convert("L") if im.mode not in ("L", "1") else im) > 0
    if shape is not None and mask.shape != tuple(shape):
        raise ValueError(f"mask {path} has size {mask.shape[::-1]} (W, H), expected {tuple(shape)[::-1]}")
    return mask


def encode_image(image: np.ndarray, image_format: str = "png", jpeg_quality: int = 95) -> bytes:
    """Encode ``(H, W, 3)`` uint8 RGB as PNG (lossless) or JPEG (``jpg``, like BOP's PBR splits)."""
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if image_format == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    elif image_format == "jpg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        raise ValueError(f"image_format must be 'png' or 'jpg', got {image_format!r}")
    if not ok:
        raise ValueError(f"could not encode a {image.shape} image as {image_format}")
    return buf.tobytes()


def encode_mask(mask: np.ndarray) -> bytes:
    """Encode an ``(H, W)`` bool mask as an 8-bit PNG of 0 / 255 (the BOP convention)."""
    params = [
        cv2.IMWRITE_PNG_COMPRESSION, 1,
        cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE,
        cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
    ]  # fmt: skip
    ok, buf = cv2.imencode(".png", np.asarray(mask, dtype=bool).view(np.uint8) * np.uint8(255), params)
    if not ok:
        raise ValueError(f"could not encode a {mask.shape} mask")
    return buf.tobytes()


# ---------------------------------------------------------------------------------------------
# Object models
# ---------------------------------------------------------------------------------------------


def _model_info_entry(path: Path, key: str, value: Any) -> tuple[int, float, bool]:
    """Validate one ``models_info.json`` entry; returns ``(obj_id, diameter_mm, has_symmetries)``."""
    try:
        obj_id = int(key)
    except ValueError:
        raise ValueError(f"{path}: object key {key!r} is not an integer id") from None
    if not isinstance(value, dict):
        raise ValueError(f"{path}: entry of object {obj_id} must be an object, got {type(value).__name__}")
    diameter = value.get("diameter")
    if not isinstance(diameter, (int, float)) or not np.isfinite(diameter) or diameter <= 0:
        raise ValueError(f"{path}: object {obj_id} needs a positive 'diameter' (mm), got {diameter!r}")
    sym = []
    for name in ("symmetries_discrete", "symmetries_continuous"):
        entries = value.get(name, [])
        if not isinstance(entries, list):
            raise ValueError(f"{path}: object {obj_id}: {name!r} must be a list")
        sym.extend(entries)
    return obj_id, float(diameter), bool(sym)


def read_models(
    models_dir: str | Path,
    symmetric_ids: set[int] | None = None,
    *,
    names: dict[int, str] | None = None,
    num_points: int = DEFAULT_NUM_POINTS,
) -> list[ObjectModel]:
    """Read a BOP ``models`` folder: ``obj_XXXXXX.ply`` (mm) and ``models_info.json``.

    Args:
        models_dir: the folder.
        symmetric_ids: ids treated as symmetric; ``None`` takes the objects with any
            ``symmetries_discrete`` or ``symmetries_continuous`` in ``models_info.json``.
        names: optional ``obj_id -> name`` (default: the entry's ``name`` key, which
            :func:`write_models` adds and BOP tools ignore, else ``obj_XXXXXX``).
        num_points: surface points sampled per object for the metrics.

    Returns:
        Models in metres, sorted by id; diameters from ``models_info.json``.

    Raises:
        FileNotFoundError: the folder, ``models_info.json`` or a PLY file is missing.
        ValueError: ``models_info.json`` is malformed or a PLY is unreadable.
    """
    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise FileNotFoundError(f"models folder not found: {models_dir}")
    info_path = models_dir / "models_info.json"
    info = read_json(info_path)
    if not isinstance(info, dict) or not info:
        raise ValueError(f"{info_path} must map object ids to model info, got {type(info).__name__}")
    entries = sorted(_model_info_entry(info_path, key, value) for key, value in info.items())
    stored_names = {int(key): str(value["name"]) for key, value in info.items() if isinstance(value.get("name"), str)}
    models = []
    for obj_id, diameter_mm, has_sym in entries:
        symmetric = has_sym if symmetric_ids is None else obj_id in symmetric_ids
        name = (names or {}).get(obj_id) or stored_names.get(obj_id, f"obj_{obj_id:06d}")
        models.append(
            ObjectModel.load(
                models_dir / f"obj_{obj_id:06d}.ply",
                obj_id,
                name,
                unit_scale=1.0 / _MM,
                symmetric=symmetric,
                diameter=diameter_mm / _MM,
                num_points=num_points,
            )
        )
    return models


def _ply_bytes(obj: ObjectModel, texture_name: str) -> tuple[bytes, bytes | None]:
    """PLY (mm) of a model's mesh and, for textured meshes, its texture as PNG bytes."""
    mesh = obj.mesh.copy()
    mesh.apply_scale(_MM)
    texture = None
    image = getattr(getattr(mesh.visual, "material", None), "image", None) if mesh.visual.kind == "texture" else None
    if image is not None:
        buf = io.BytesIO()
        image.save(buf, format="png")
        texture = buf.getvalue()
    data = mesh.export(file_type="ply")
    if texture is not None:
        data = data.replace(b"end_header", f"comment TextureFile {texture_name}\nend_header".encode(), 1)
    return data, texture


def write_models(objects: Sequence[ObjectModel], models_dir: str | Path) -> None:
    """Write models as a BOP ``models`` folder.

    Each mesh goes to ``obj_XXXXXX.ply`` in millimetres with its vertex colours (or UVs plus
    ``obj_XXXXXX.png`` for textured meshes); ``models_info.json`` gets the diameter,
    ``min_x/y/z`` and ``size_x/y/z`` in mm, the object's ``name`` (an extra key) and, for symmetric objects,
    ``symmetries_continuous = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]``: the axis is a guess
    that holds for the embedded solids of revolution (made about z), not for arbitrary objects.
    """
    if not objects:
        raise ValueError("objects must not be empty")
    ids = [o.obj_id for o in objects]
    if len(set(ids)) != len(ids):
        raise ValueError(f"objects have repeated ids: {ids}")
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    info: dict[str, Any] = {}
    for obj in sorted(objects, key=lambda o: o.obj_id):
        stem = f"obj_{obj.obj_id:06d}"
        ply, texture = _ply_bytes(obj, f"{stem}.png")
        if texture is not None:
            atomic_write_bytes(models_dir / f"{stem}.png", texture)
        atomic_write_bytes(models_dir / f"{stem}.ply", ply)
        lo, hi = obj.mesh.vertices.min(axis=0) * _MM, obj.mesh.vertices.max(axis=0) * _MM
        entry: dict[str, Any] = {"diameter": obj.diameter * _MM, "name": obj.name}
        entry.update({f"min_{a}": float(v) for a, v in zip("xyz", lo)})
        entry.update({f"size_{a}": float(v) for a, v in zip("xyz", hi - lo)})
        if obj.symmetric:
            entry["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
        info[str(obj.obj_id)] = entry
    write_json_atomic(models_dir / "models_info.json", info)


def copy_models(src: str | Path, dst: str | Path) -> None:
    """Copy a BOP ``models`` folder's files to ``dst``, ``models_info.json`` last (so that its
    presence means the copy is complete)."""
    src, dst = Path(src), Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    files = sorted((p for p in src.iterdir() if p.is_file()), key=lambda p: (p.name == "models_info.json", p.name))
    for path in files:
        atomic_write_bytes(dst / path.name, path.read_bytes())


# ---------------------------------------------------------------------------------------------
# Annotations: one BOP scene's JSON entries
# ---------------------------------------------------------------------------------------------


def gt_entry(obj_id: int, R: np.ndarray, t: np.ndarray) -> dict[str, Any]:
    """A ``scene_gt.json`` instance: ``R (3, 3)`` row-major, ``t (3,)`` metres written in mm."""
    return {
        "cam_R_m2c": [float(v) for v in np.asarray(R, dtype=np.float64).reshape(9)],
        "cam_t_m2c": [float(v) * _MM for v in np.asarray(t, dtype=np.float64).reshape(3)],
        "obj_id": int(obj_id),
    }


def gt_info_entry(
    mask_visib: np.ndarray,
    visib_fract: float,
    *,
    bbox_obj: tuple[int, int, int, int] | None = None,
    px_count_all: int | None = None,
    px_count_valid: int | None = None,
) -> dict[str, Any]:
    """A ``scene_gt_info.json`` instance from the visible mask ``(H, W)`` bool.

    The full-silhouette fields (``bbox_obj``, ``px_count_all``, ``px_count_valid``) are written
    when given: the BOP toolkit counts ``px_count_all`` and ``bbox_obj`` over the whole projected
    object, inside the image or not (it renders into a larger canvas), and ``px_count_valid``
    over its pixels with valid depth.
    """
    entry: dict[str, Any] = {}
    if bbox_obj is not None:
        entry["bbox_obj"] = [int(v) for v in bbox_obj]
    if px_count_all is not None:
        entry["px_count_all"] = int(px_count_all)
    if px_count_valid is not None:
        entry["px_count_valid"] = int(px_count_valid)
    entry["bbox_visib"] = list(mask_bbox(mask_visib))
    entry["px_count_visib"] = int(np.count_nonzero(mask_visib))
    entry["visib_fract"] = float(visib_fract)
    return entry


def scene_dirs(split_dir: str | Path) -> list[Path]:
    """The scene folders (6-digit names) of a split, sorted by scene id."""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise FileNotFoundError(f"BOP split folder not found: {split_dir}")
    return sorted((p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))


class SceneWriter:
    """Collects one scene's annotations and writes its three JSON files atomically.

    Existing ``scene_camera.json`` / ``scene_gt.json`` / ``scene_gt_info.json`` are loaded
    first, so images can be added to a scene over several runs; :meth:`flush` writes all three,
    images sorted by id.
    """

    FILES = ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")

    def __init__(self, scene_dir: str | Path) -> None:
        self.scene_dir = Path(scene_dir)
        self.camera: dict[int, dict[str, Any]] = {}
        self.gt: dict[int, list[dict[str, Any]]] = {}
        self.gt_info: dict[int, list[dict[str, Any]]] = {}
        for name, table in zip(self.FILES, (self.camera, self.gt, self.gt_info)):
            path = self.scene_dir / name
            if path.is_file():
                data = read_json(path)
                if not isinstance(data, dict):
                    raise ValueError(f"{path} must map image ids to entries")
                table.update({_image_key(path, k): v for k, v in data.items()})

    def complete_ids(self) -> set[int]:
        """Ids of the images present in all three tables."""
        return set(self.camera) & set(self.gt) & set(self.gt_info)

    def add(self, im_id: int, K: np.ndarray, gt: list[dict[str, Any]], gt_info: list[dict[str, Any]]) -> None:
        """Record one image: camera ``K (3, 3)`` and per-instance entries (same order)."""
        if len(gt) != len(gt_info):
            raise ValueError(f"image {im_id}: {len(gt)} gt entries but {len(gt_info)} gt_info entries")
        self.camera[im_id] = {
            "cam_K": [float(v) for v in np.asarray(K, dtype=np.float64).reshape(9)],
            "depth_scale": 1.0,
        }
        self.gt[im_id] = gt
        self.gt_info[im_id] = gt_info

    def flush(self) -> None:
        """Write the three JSON files (each atomically)."""
        self.scene_dir.mkdir(parents=True, exist_ok=True)
        for name, table in zip(self.FILES, (self.camera, self.gt, self.gt_info)):
            write_json_atomic(self.scene_dir / name, {k: table[k] for k in sorted(table)})


def _image_key(path: Path, key: str) -> int:
    try:
        return int(key)
    except ValueError:
        raise ValueError(f"{path}: image key {key!r} is not an integer id") from None


def write_image_files(
    scene_dir: str | Path, im_id: int, image: np.ndarray, masks: Sequence[np.ndarray], image_format: str = "png"
) -> dict[str, int]:
    """Write ``rgb/<im_id>.<ext>`` and ``mask_visib/<im_id>_<k>.png`` atomically.

    Returns:
        ``{path relative to scene_dir: CRC-32 of its bytes}`` for every file written.
    """
    scene_dir = Path(scene_dir)
    ext = "jpg" if image_format == "jpg" else "png"
    files = {f"rgb/{im_id:06d}.{ext}": encode_image(image, image_format)}
    files.update({f"mask_visib/{im_id:06d}_{k:06d}.png": encode_mask(m) for k, m in enumerate(masks)})
    for folder in ("rgb", "mask_visib"):
        (scene_dir / folder).mkdir(parents=True, exist_ok=True)
    for rel, data in files.items():
        atomic_write_bytes(scene_dir / rel, data)
    return {rel: zlib.crc32(data) for rel, data in files.items()}


def check_sample(sample: Sample, name: str = "sample") -> None:
    """Raise ValueError (naming the field) unless ``sample`` is well-formed for writing."""
    image = sample.image
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(
            f"{name}.image must be uint8 (H, W, 3), got {getattr(image, 'dtype', None)} {getattr(image, 'shape', None)}"
        )
    check_intrinsics(sample.K, f"{name}.K")
    hw = image.shape[:2]
    for k, inst in enumerate(sample.instances):
        where = f"{name}.instances[{k}]"
        check_pose(inst.R, inst.t, where)
        mask = np.asarray(inst.mask_visib)
        if mask.shape != hw:
            raise ValueError(f"{where}.mask_visib must have the image's shape {hw}, got {mask.shape}")
        if not 0.0 <= inst.visib_fract <= 1.0:
            raise ValueError(f"{where}.visib_fract must be in [0, 1], got {inst.visib_fract}")
        if int(inst.obj_id) != inst.obj_id or inst.obj_id < 1:
            raise ValueError(f"{where}.obj_id must be a positive integer, got {inst.obj_id}")


def write_split(split_dir: str | Path, samples: Iterable[Sample], image_format: str = "png") -> None:
    """Write samples as a BOP split (scene folders from ``sample.scene_id``), adding to any present.

    ``scene_gt_info.json`` gets ``bbox_visib``, ``px_count_visib`` and ``visib_fract`` (the
    full-silhouette fields need the models; :mod:`e2e_segpose.data.synth` writes them).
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


def write_sample(split_dir: str | Path, sample: Sample, image_format: str = "png") -> None:
    """Write one sample into a BOP split (re-writes its scene's JSONs; use :func:`write_split` for many)."""
    write_split(split_dir, [sample], image_format)


# ---------------------------------------------------------------------------------------------
# Reading a split
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _GtRecord:
    index: int  # position in scene_gt.json (names the mask file)
    obj_id: int
    R: np.ndarray
    t: np.ndarray  # metres
    visib_fract: float


@dataclass(frozen=True)
class _ImageRecord:
    scene_id: int
    im_id: int
    scene_dir: Path
    rgb_name: str
    K: np.ndarray
    gts: tuple[_GtRecord, ...] = field(default_factory=tuple)


def _numbers(path: Path, where: str, value: Any, count: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64) if isinstance(value, list) else None
    if arr is None or arr.shape != (count,) or not np.isfinite(arr).all():
        raise ValueError(f"{path}: {where} must be a list of {count} finite numbers, got {value!r:.80}")
    return arr


def _table(path: Path) -> dict[int, Any]:
    data = read_json(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path} must map image ids to entries, got {type(data).__name__}")
    return {_image_key(path, k): v for k, v in data.items()}


def _parse_gts(path: Path, info_path: Path, im_id: int, gts: Any, infos: Any) -> list[_GtRecord]:
    """Check one image's ``scene_gt.json`` entries (and its ``scene_gt_info.json`` ones, if any)."""
    if not isinstance(gts, list):
        raise ValueError(f"{path}: image {im_id} must have a list of instances")
    poses = []
    for k, gt in enumerate(gts):
        where = f"image {im_id} instance {k}"
        if not isinstance(gt, dict) or not isinstance(gt.get("obj_id"), int):
            raise ValueError(f"{path}: {where} needs an integer 'obj_id'")
        R = _numbers(path, f"{where} cam_R_m2c", gt.get("cam_R_m2c"), 9).reshape(3, 3)
        t = _numbers(path, f"{where} cam_t_m2c", gt.get("cam_t_m2c"), 3) / _MM
        poses.append((gt["obj_id"], R, t))
    if infos is None:
        return [_GtRecord(k, obj_id, R, t, 1.0) for k, (obj_id, R, t) in enumerate(poses)]
    if not isinstance(infos, list) or len(infos) != len(gts):
        raise ValueError(f"{info_path}: image {im_id} must list one entry per instance of {path.name} ({len(gts)})")
    out = []
    for k, ((obj_id, R, t), info) in enumerate(zip(poses, infos)):
        value = info.get("visib_fract") if isinstance(info, dict) else None
        if not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
            raise ValueError(f"{info_path}: image {im_id} instance {k} needs 'visib_fract' in [0, 1], got {value!r}")
        out.append(_GtRecord(k, obj_id, R, t, float(value)))
    return out


def _rgb_names(scene_dir: Path) -> dict[int, str]:
    """``im_id -> file name`` of a scene's ``rgb/`` images (``.png`` before ``.jpg`` if both)."""
    rgb_dir = scene_dir / "rgb"
    if not rgb_dir.is_dir():
        raise FileNotFoundError(f"BOP rgb folder not found: {rgb_dir}")
    names: dict[int, str] = {}
    for ext in IMAGE_EXTENSIONS:
        for path in rgb_dir.glob(f"*{ext}"):
            if path.stem.isdigit():
                names.setdefault(int(path.stem), path.name)
    return names


def _scan_scene(scene_dir: Path) -> list[_ImageRecord]:
    """Parse one scene folder's JSONs into image records (images are not decoded)."""
    scene_id = int(scene_dir.name)
    cam_path, gt_path, info_path = (scene_dir / n for n in SceneWriter.FILES)
    cameras, gts = _table(cam_path), _table(gt_path)
    infos = _table(info_path) if info_path.is_file() else None
    rgb = _rgb_names(scene_dir)
    records = []
    for im_id in sorted(gts):
        if im_id not in cameras:
            raise ValueError(f"{cam_path}: no camera for image {im_id} of {gt_path.name}")
        if infos is not None and im_id not in infos:
            raise ValueError(f"{info_path}: no entry for image {im_id} of {gt_path.name}")
        cam = cameras[im_id]
        if not isinstance(cam, dict):
            raise ValueError(f"{cam_path}: image {im_id} must be an object with 'cam_K'")
        K = _numbers(cam_path, f"image {im_id} cam_K", cam.get("cam_K"), 9).reshape(3, 3)
        if im_id not in rgb:
            raise FileNotFoundError(f"image not found: {scene_dir / 'rgb' / f'{im_id:06d}'}.png|.jpg")
        parsed = _parse_gts(gt_path, info_path, im_id, gts[im_id], None if infos is None else infos[im_id])
        records.append(_ImageRecord(scene_id, im_id, scene_dir, rgb[im_id], K, tuple(parsed)))
    return records


def _read_targets(path: Path) -> set[tuple[int, int]]:
    """``(scene_id, im_id)`` pairs of a BOP targets file (e.g. ``test_targets_bop19.json``)."""
    data = read_json(path)
    if not isinstance(data, list) or not all(isinstance(d, dict) and "scene_id" in d and "im_id" in d for d in data):
        raise ValueError(f"{path} must be a list of objects with 'scene_id' and 'im_id'")
    return {(int(d["scene_id"]), int(d["im_id"])) for d in data}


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

    Without ``scene_gt_info.json`` instances get ``visib_fract = 1.0`` (unknown).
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
        records = [rec for scene in scenes for rec in _scan_scene(scene)]
        if targets is not None:
            keep = _read_targets(Path(targets))
            records = [r for r in records if (r.scene_id, r.im_id) in keep]
        self._records = records

    @cached_property
    def objects(self) -> list[ObjectModel]:
        """The object models of ``root/models_subdir`` (all of them, in id order)."""
        return read_models(self.root / self.models_subdir, self.symmetric_ids, names=self.names)

    @property
    def image_ids(self) -> list[tuple[int, int]]:
        """``(scene_id, im_id)`` of every item, in order."""
        return [(r.scene_id, r.im_id) for r in self._records]

    def __len__(self) -> int:
        return len(self._records)

    def __getitem__(self, index: int) -> Sample:  # type: ignore[override]
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"BopDataset indices must be integers, got {type(index).__name__}")
        n = len(self._records)
        if not -n <= index < n:
            raise IndexError(f"index {index} out of range for {n} images")
        return self._load(self._records[int(index)])

    def _load(self, rec: _ImageRecord) -> Sample:
        image = read_image(rec.scene_dir / "rgb" / rec.rgb_name)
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

"""One BOP scene folder: its three JSON files and its image files, each written and read here.

The layout (https://bop.felk.cvut.cz/datasets/, as used by ``lmo`` and ``ycbv``)::

    ROOT/<split>/<scene_id:06d>/scene_camera.json     per image: cam_K (row-major), depth_scale
                                scene_gt.json         per image: [{obj_id, cam_R_m2c, cam_t_m2c (mm)}]
                                scene_gt_info.json    per image and instance: visib_fract, bboxes, ...
                                rgb/<im_id:06d>.png|.jpg
                                mask_visib/<im_id:06d>_<instance:06d>.png

The JSON entries come in pairs: :func:`gt_entry` and :func:`gt_info_entry` build what
:class:`SceneWriter` writes, and :func:`read_scene` parses and checks what it (or any BOP tool)
wrote; likewise for the camera entries. :func:`write_image_files` writes an image's ``rgb/`` and
``mask_visib/`` files (:mod:`e2e_segpose.data.image_io` encodes and decodes them). Translations
are millimetres in the files and metres in memory. Every problem raises ``FileNotFoundError`` or
``ValueError`` naming the file; files are written atomically (:mod:`e2e_segpose.data.bop_files`).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from e2e_segpose.data.bop_files import MM_PER_M, atomic_write_bytes, read_json, write_json_atomic
from e2e_segpose.data.image_io import IMAGE_EXTENSIONS, encode_image, encode_mask
from e2e_segpose.geometry import check_camera_matrix

__all__ = [
    "GtRecord",
    "ImageRecord",
    "SceneWriter",
    "gt_entry",
    "gt_info_entry",
    "mask_bbox",
    "read_scene",
    "scene_dirs",
    "write_image_files",
]


def mask_bbox(mask: np.ndarray, x0: int = 0, y0: int = 0) -> tuple[int, int, int, int]:
    """BOP box ``(x, y, width, height)`` of the true pixels of ``mask (h, w)`` offset by ``(x0, y0)``.

    Returns ``(-1, -1, -1, -1)`` for an empty mask, as the BOP toolkit does.
    """
    cols = np.flatnonzero(mask.any(axis=0))
    if len(cols) == 0:
        return (-1, -1, -1, -1)
    rows = np.flatnonzero(mask.any(axis=1))
    return (int(cols[0]) + x0, int(rows[0]) + y0, int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1))


def scene_dirs(split_dir: str | Path) -> list[Path]:
    """The scene folders (6-digit names) of a split, sorted by scene id."""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise FileNotFoundError(f"BOP split folder not found: {split_dir}")
    return sorted((p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))


# ---------------------------------------------------------------------------------------------
# JSON entries: built for writing, parsed and checked when reading
# ---------------------------------------------------------------------------------------------


def _camera_entry(K: np.ndarray) -> dict[str, Any]:
    """A ``scene_camera.json`` image: ``K (3, 3)`` row-major (no depth images: ``depth_scale`` 1)."""
    return {"cam_K": [float(v) for v in np.asarray(K, dtype=np.float64).reshape(9)], "depth_scale": 1.0}


def _parse_camera(path: Path, im_id: int, cam: Any) -> np.ndarray:
    """The ``(3, 3)`` pinhole camera matrix of one ``scene_camera.json`` image (other keys are ignored)."""
    if not isinstance(cam, dict):
        raise ValueError(f"{path}: image {im_id} must be an object with 'cam_K'")
    K = _numbers(path, f"image {im_id} cam_K", cam.get("cam_K"), 9).reshape(3, 3)
    return check_camera_matrix(K, f"{path}: image {im_id} cam_K")


def gt_entry(obj_id: int, R: np.ndarray, t: np.ndarray) -> dict[str, Any]:
    """A ``scene_gt.json`` instance: ``R (3, 3)`` row-major, ``t (3,)`` metres written in mm."""
    return {
        "cam_R_m2c": [float(v) for v in np.asarray(R, dtype=np.float64).reshape(9)],
        "cam_t_m2c": [float(v) * MM_PER_M for v in np.asarray(t, dtype=np.float64).reshape(3)],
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


@dataclass(frozen=True)
class GtRecord:
    """One instance as read from ``scene_gt.json`` (and ``scene_gt_info.json``)."""

    index: int  # position in scene_gt.json (names the mask file)
    obj_id: int
    R: np.ndarray
    t: np.ndarray  # metres
    visib_fract: float


def _parse_gts(path: Path, info_path: Path, im_id: int, gts: Any, infos: Any) -> list[GtRecord]:
    """Check one image's ``scene_gt.json`` entries (and its ``scene_gt_info.json`` ones, if any)."""
    if not isinstance(gts, list):
        raise ValueError(f"{path}: image {im_id} must have a list of instances")
    poses = []
    for k, gt in enumerate(gts):
        where = f"image {im_id} instance {k}"
        if not isinstance(gt, dict) or not isinstance(gt.get("obj_id"), int):
            raise ValueError(f"{path}: {where} needs an integer 'obj_id'")
        R = _rotation(path, f"{where} (obj_id {gt['obj_id']}) cam_R_m2c", gt.get("cam_R_m2c"))
        t = _numbers(path, f"{where} cam_t_m2c", gt.get("cam_t_m2c"), 3) / MM_PER_M
        poses.append((gt["obj_id"], R, t))
    if infos is None:
        return [GtRecord(k, obj_id, R, t, 1.0) for k, (obj_id, R, t) in enumerate(poses)]
    if not isinstance(infos, list) or len(infos) != len(gts):
        raise ValueError(f"{info_path}: image {im_id} must list one entry per instance of {path.name} ({len(gts)})")
    out = []
    for k, ((obj_id, R, t), info) in enumerate(zip(poses, infos)):
        value = info.get("visib_fract") if isinstance(info, dict) else None
        if not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
            raise ValueError(f"{info_path}: image {im_id} instance {k} needs 'visib_fract' in [0, 1], got {value!r}")
        out.append(GtRecord(k, obj_id, R, t, float(value)))
    return out


def _numbers(path: Path, where: str, value: Any, count: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64) if isinstance(value, list) else None
    if arr is None or arr.shape != (count,) or not np.isfinite(arr).all():
        raise ValueError(f"{path}: {where} must be a list of {count} finite numbers, got {value!r:.80}")
    return arr


ROTATION_TOLERANCE = 1e-3
"""Largest ``|R R^T - I|`` entry a ``cam_R_m2c`` may have: BOP prints rotations with 6 to 8
significant digits (errors near 1e-7), while a scaled or sheared matrix is off by far more."""


def _rotation(path: Path, where: str, value: Any) -> np.ndarray:
    """``value`` as a ``(3, 3)`` rotation: orthonormal within :data:`ROTATION_TOLERANCE`, determinant +1."""
    R = _numbers(path, where, value, 9).reshape(3, 3)
    error = float(np.abs(R @ R.T - np.eye(3)).max())
    if error > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        raise ValueError(
            f"{path}: {where} is not a rotation matrix (|R R^T - I| = {error:.3g}, det {np.linalg.det(R):.3g}; "
            f"need orthonormal within {ROTATION_TOLERANCE} and det +1)"
        )
    return R


def _image_key(path: Path, key: str) -> int:
    try:
        return int(key)
    except ValueError:
        raise ValueError(f"{path}: image key {key!r} is not an integer id") from None


# ---------------------------------------------------------------------------------------------
# A scene folder: written by SceneWriter and write_image_files, read by read_scene
# ---------------------------------------------------------------------------------------------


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
        self.camera[im_id] = _camera_entry(K)
        self.gt[im_id] = gt
        self.gt_info[im_id] = gt_info

    def flush(self) -> None:
        """Write the three JSON files (each atomically)."""
        self.scene_dir.mkdir(parents=True, exist_ok=True)
        for name, table in zip(self.FILES, (self.camera, self.gt, self.gt_info)):
            write_json_atomic(self.scene_dir / name, {k: table[k] for k in sorted(table)})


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


@dataclass(frozen=True)
class ImageRecord:
    """One image of a scene as :func:`read_scene` parsed it (the image itself is not decoded)."""

    scene_id: int
    im_id: int
    scene_dir: Path
    rgb_name: str
    K: np.ndarray
    gts: tuple[GtRecord, ...] = field(default_factory=tuple)


def _table(path: Path) -> dict[int, Any]:
    data = read_json(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path} must map image ids to entries, got {type(data).__name__}")
    return {_image_key(path, k): v for k, v in data.items()}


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


def read_scene(scene_dir: str | Path) -> list[ImageRecord]:
    """Parse and check one scene folder's JSONs into image records, sorted by image id.

    The images of ``scene_gt.json`` must have a camera, an ``rgb/`` file and, when
    ``scene_gt_info.json`` exists, its entries; without it instances get ``visib_fract = 1.0``.
    """
    scene_dir = Path(scene_dir)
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
        K = _parse_camera(cam_path, im_id, cameras[im_id])
        if im_id not in rgb:
            raise FileNotFoundError(f"image not found: {scene_dir / 'rgb' / f'{im_id:06d}'}.png|.jpg")
        parsed = _parse_gts(gt_path, info_path, im_id, gts[im_id], None if infos is None else infos[im_id])
        records.append(ImageRecord(scene_id, im_id, scene_dir, rgb[im_id], K, tuple(parsed)))
    return records

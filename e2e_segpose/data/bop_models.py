"""BOP object models: read and write a ``models`` folder (PLY in millimetres plus ``models_info.json``).

The layout (https://bop.felk.cvut.cz/datasets/)::

    ROOT/models/models_info.json          per object: diameter, min_x/y/z, size_x/y/z (mm), symmetries
                obj_000001.ply, ...       mesh in millimetres, vertex colours or a texture
                obj_000001.png            the texture of a textured mesh

Models are in metres in memory (:class:`~e2e_segpose.objects.ObjectModel`). Problems raise
``FileNotFoundError`` or ``ValueError`` naming the file; files are written atomically
(:mod:`e2e_segpose.data.bop_files`).
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from e2e_segpose.data.bop_files import MM_PER_M, atomic_write_bytes, read_json, write_json_atomic
from e2e_segpose.data.units import check_diameter_mm, check_mesh_extent
from e2e_segpose.objects import DEFAULT_NUM_POINTS, ObjectModel
from e2e_segpose.symmetry import Symmetry, SymmetryAxis

__all__ = ["copy_models", "model_diameters", "read_models", "write_models"]


def _continuous_axes(path: Path, obj_id: int, entries: list) -> tuple[SymmetryAxis, ...]:
    """The ``symmetries_continuous`` entries as :class:`SymmetryAxis` objects (offset mm -> m)."""
    axes = []
    for entry in entries:
        try:
            axis = np.asarray(entry["axis"], dtype=np.float64)
            axes.append(SymmetryAxis(direction=axis, origin=np.asarray(entry["offset"], dtype=np.float64) / MM_PER_M))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: object {obj_id}: bad 'symmetries_continuous' entry {entry!r} ({exc})") from None
    return tuple(axes)


def _discrete_transforms(path: Path, obj_id: int, entries: list) -> np.ndarray:
    """The ``symmetries_discrete`` entries (16 numbers, row-major 4x4, translation mm) as ``(S, 4, 4)``, metres."""
    try:
        transforms = np.asarray(entries, dtype=np.float64).reshape(len(entries), 4, 4)
    except (TypeError, ValueError):
        raise ValueError(
            f"{path}: object {obj_id}: 'symmetries_discrete' must be a list of 16-number (4x4) transforms"
        ) from None
    transforms[:, :3, 3] /= MM_PER_M
    return transforms


def _symmetry(path: Path, obj_id: int, value: dict[str, Any]) -> Symmetry | None:
    """The object's :class:`Symmetry` from its ``models_info.json`` entry (``None`` if it lists none)."""
    axes = _continuous_axes(path, obj_id, value.get("symmetries_continuous", []))
    discrete = _discrete_transforms(path, obj_id, value.get("symmetries_discrete", []))
    if not axes and not len(discrete):
        return None
    try:
        return Symmetry(axes=axes, discrete=discrete)
    except ValueError as exc:
        raise ValueError(f"{path}: object {obj_id}: {exc}") from None


def _model_info_entry(path: Path, key: str, value: Any) -> tuple[int, float, Symmetry | None]:
    """Validate one ``models_info.json`` entry: ``(obj_id, diameter_mm, symmetry)``."""
    try:
        obj_id = int(key)
    except ValueError:
        raise ValueError(f"{path}: object key {key!r} is not an integer id") from None
    if not isinstance(value, dict):
        raise ValueError(f"{path}: entry of object {obj_id} must be an object, got {type(value).__name__}")
    diameter = value.get("diameter")
    if not isinstance(diameter, (int, float)) or not np.isfinite(diameter) or diameter <= 0:
        raise ValueError(f"{path}: object {obj_id} needs a positive 'diameter' (mm), got {diameter!r}")
    check_diameter_mm(path, obj_id, float(diameter))
    for name in ("symmetries_discrete", "symmetries_continuous"):
        if not isinstance(value.get(name, []), list):
            raise ValueError(f"{path}: object {obj_id}: {name!r} must be a list")
    return obj_id, float(diameter), _symmetry(path, obj_id, value)


def _model_info(models_dir: Path) -> tuple[Path, dict[str, Any]]:
    """The path of ``models_dir/models_info.json`` and its table (a non-empty mapping)."""
    info_path = models_dir / "models_info.json"
    info = read_json(info_path)
    if not isinstance(info, dict) or not info:
        raise ValueError(f"{info_path} must map object ids to model info, got {type(info).__name__}")
    return info_path, info


def model_diameters(models_dir: str | Path) -> dict[int, float]:
    """``obj_id -> diameter`` in metres from ``models_dir/models_info.json`` (checked; meshes not read)."""
    info_path, info = _model_info(Path(models_dir))
    return {e[0]: e[1] / MM_PER_M for e in (_model_info_entry(info_path, k, v) for k, v in info.items())}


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
        ValueError: ``models_info.json`` is malformed, a PLY is unreadable, or a diameter or a mesh is not
            a plausible size in millimetres (:mod:`e2e_segpose.data.units`).
    """
    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise FileNotFoundError(f"models folder not found: {models_dir}")
    info_path, info = _model_info(models_dir)
    entries = sorted((_model_info_entry(info_path, key, value) for key, value in info.items()), key=lambda e: e[0])
    stored_names = {int(key): str(value["name"]) for key, value in info.items() if isinstance(value.get("name"), str)}
    models = []
    for obj_id, diameter_mm, symmetry in entries:
        symmetric = symmetry is not None if symmetric_ids is None else obj_id in symmetric_ids
        name = (names or {}).get(obj_id) or stored_names.get(obj_id, f"obj_{obj_id:06d}")
        path = models_dir / f"obj_{obj_id:06d}.ply"
        model = ObjectModel.load(
            path,
            obj_id,
            name,
            unit_scale=1.0 / MM_PER_M,
            symmetric=symmetric,
            symmetry=symmetry,
            diameter=diameter_mm / MM_PER_M,
            num_points=num_points,
        )
        check_mesh_extent(path, obj_id, model.mesh.vertices * MM_PER_M, diameter_mm)
        models.append(model)
    return models


def _ply_bytes(obj: ObjectModel, texture_name: str) -> tuple[bytes, bytes | None]:
    """PLY (mm) of a model's mesh and, for textured meshes, its texture as PNG bytes."""
    mesh = obj.mesh.copy()
    mesh.apply_scale(MM_PER_M)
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
    ``min_x/y/z`` and ``size_x/y/z`` in mm, the object's ``name`` (an extra key) and
    the object's :class:`~e2e_segpose.symmetry.Symmetry`: ``symmetries_continuous`` (offsets in mm) and
    ``symmetries_discrete`` (translations in mm), or, for a symmetric object without one,
    ``symmetries_continuous = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]``, a guess.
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
        lo, hi = obj.mesh.vertices.min(axis=0) * MM_PER_M, obj.mesh.vertices.max(axis=0) * MM_PER_M
        entry: dict[str, Any] = {"diameter": obj.diameter * MM_PER_M, "name": obj.name}
        entry.update({f"min_{a}": float(v) for a, v in zip("xyz", lo)})
        entry.update({f"size_{a}": float(v) for a, v in zip("xyz", hi - lo)})
        symmetry = obj.symmetry
        if symmetry is not None and len(symmetry.discrete):
            discrete = symmetry.discrete.copy()
            discrete[:, :3, 3] *= MM_PER_M
            entry["symmetries_discrete"] = [m.reshape(16).tolist() for m in discrete]
        if symmetry is not None and symmetry.axes:
            entry["symmetries_continuous"] = [
                {"axis": a.direction.tolist(), "offset": (a.origin * MM_PER_M).tolist()} for a in symmetry.axes
            ]
        elif obj.symmetric and symmetry is None:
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

"""This project's checkpoints, typed: weights, architecture, recipe, objects and training record.

On disk a checkpoint is a plain dict saved with ``torch.save`` and readable with
``torch.load(weights_only=True)``::

    {"format": "e2e-segpose-checkpoint", "format_version": 1,
     "architecture": {"num_objects": K, "num_keypoints": N, "backbone": one of model.BACKBONES
                      [, "pnp_weights": True, a network with the end-to-end weight head]},
     "state_dict": {name: tensor}, "recipe": Recipe.to_dict(),
     "objects": [{"obj_id": int, "name": str, "symmetric": bool, "diameter": float, "keypoints": N x 3}, ...],
     "extra": {"class_weights": [K + 1 floats], "camera": {"K": 3 x 3, "width": int, "height": int},
               "history": [{column: number}, ...], "epoch": int, "optimizer": {...},
               "init": str, "base_checkpoint": str}}

Every entry of ``extra`` is optional. :func:`load_checkpoint` reads a file into a
:class:`Checkpoint` and :func:`save_checkpoint` writes one; a recipe key absent from an older
file takes its default (:meth:`e2e_segpose.recipe.Recipe.from_dict`). The history and the
optimiser state may hold only tensors, str, int, float, bool, None, lists, tuples and dicts
with str or int keys (an optimiser's ``state_dict()`` qualifies).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from e2e_segpose.device import select_device
from e2e_segpose.files import atomic_write
from e2e_segpose.model.network import SegPoseNet
from e2e_segpose.objects import ObjectModel
from e2e_segpose.recipe import Recipe

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "Camera",
    "Checkpoint",
    "ObjectRecord",
    "save_checkpoint",
    "load_checkpoint",
    "check_state_dict",
    "read_weights_only",
    "expected_shapes",
]

CHECKPOINT_FORMAT = "e2e-segpose-checkpoint"
CHECKPOINT_VERSION = 1

_PLAIN_SCALARS = (str, int, float, bool, type(None))


@dataclass(frozen=True, eq=False)
class ObjectRecord:
    """What a checkpoint keeps of one of its objects: enough to predict poses without the mesh.

    Attributes:
        obj_id: BOP ``obj_id``.
        name: human-readable name.
        symmetric: whether the metrics treat the object as symmetric (ADD-S).
        diameter: metres.
        keypoints: ``(N, 3)`` float64 3D keypoints, metres.
    """

    obj_id: int
    name: str
    symmetric: bool
    diameter: float
    keypoints: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        if type(self.obj_id) is not int or not isinstance(self.name, str):
            raise ValueError(f"an object needs an int obj_id and a str name, got {self.obj_id!r} and {self.name!r}")
        keypoints = np.asarray(self.keypoints, dtype=np.float64)
        if keypoints.ndim != 2 or keypoints.shape[1] != 3 or len(keypoints) == 0:
            raise ValueError(f"object {self.obj_id}: keypoints must have shape (N, 3), got {keypoints.shape}")
        object.__setattr__(self, "keypoints", keypoints)

    @classmethod
    def of(cls, obj: ObjectModel) -> "ObjectRecord":
        """The record of ``obj`` (its symmetry flag as the dataset or recipe set it)."""
        return cls(obj.obj_id, obj.name, obj.symmetric, obj.diameter, obj.keypoints)

    def to_dict(self) -> dict[str, Any]:
        """The plain form a checkpoint file holds (``keypoints`` as an N x 3 list)."""
        return {
            "obj_id": self.obj_id,
            "name": self.name,
            "symmetric": self.symmetric,
            "diameter": self.diameter,
            "keypoints": self.keypoints.tolist(),
        }

    @classmethod
    def from_dict(cls, raw: Any) -> "ObjectRecord":
        """Read :meth:`to_dict`'s form; ``ValueError`` naming a missing or unknown key."""
        return cls(**_fields_of(raw, cls, "an object"))


@dataclass(frozen=True, eq=False)
class Camera:
    """The camera of a checkpoint's training images (``segpose predict``'s default).

    Attributes:
        K: ``(3, 3)`` float64 intrinsics of ``width x height`` images.
        width: image width, pixels.
        height: image height, pixels.
    """

    K: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"camera K must have shape (3, 3), got {K.shape}")
        if not all(type(v) is int and v > 0 for v in (self.width, self.height)):
            raise ValueError(f"camera width and height must be positive ints, got {self.width!r} and {self.height!r}")
        object.__setattr__(self, "K", K)

    @property
    def size(self) -> tuple[int, int]:
        """Image ``(W, H)``, pixels."""
        return self.width, self.height

    def to_dict(self) -> dict[str, Any]:
        """The plain form a checkpoint file holds (``K`` as a 3 x 3 list)."""
        return {"K": self.K.tolist(), "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, raw: Any) -> "Camera":
        """Read :meth:`to_dict`'s form; ``ValueError`` naming a missing or unknown key."""
        return cls(**_fields_of(raw, cls, "a camera"))


@dataclass
class Checkpoint:
    """A network with what it was trained with and on.

    Attributes:
        network: the ``SegPoseNet`` (in eval mode when read by :func:`load_checkpoint`).
        recipe: its training recipe.
        objects: one record per class ``1..K`` of the network, in class order.
        class_weights: the ``K + 1`` median-frequency weights of the segmentation loss
            (background first), if stored (training writes them; fine-tuning needs them).
        camera: the training images' camera, if stored.
        history: one dict per finished epoch (``epoch``, ``lr``, ``seconds`` and the mean of
            each logged loss, ``e2e_segpose.train.loop``).
        epoch: the last finished epoch (0-based), if a training run wrote the checkpoint.
        optimizer: the optimiser's ``state_dict()``, if kept (what ``--resume`` needs; an
            exported checkpoint has none).
        init: the checkpoint a warm start began from (``segpose train --init``), if any.
        base_checkpoint: the baseline checkpoint a fine-tuning run began from, if any.
    """

    network: SegPoseNet
    recipe: Recipe
    objects: list[ObjectRecord]
    class_weights: list[float] | None = None
    camera: Camera | None = None
    history: list[dict[str, float]] = field(default_factory=list)
    epoch: int | None = None
    optimizer: dict[str, Any] | None = None
    init: str | None = None
    base_checkpoint: str | None = None


_EXTRA_KEYS = ("class_weights", "camera", "history", "epoch", "optimizer", "init", "base_checkpoint")
"""The :class:`Checkpoint` fields a file keeps in its ``extra`` entry."""


def _fields_of(raw: Any, cls: type, what: str) -> dict[str, Any]:
    """``raw`` as keyword arguments of the dataclass ``cls``: a dict with exactly its fields as keys."""
    names = [f.name for f in fields(cls)]
    if not isinstance(raw, Mapping) or set(raw) != set(names):
        got = list(raw) if isinstance(raw, Mapping) else type(raw).__name__
        raise ValueError(f"{what} must be a dict with the keys {names}, got {got}")
    return dict(raw)


def check_state_dict(state: Mapping[str, Any], expected: Mapping[str, torch.Size], source: str) -> None:
    """Raise ``ValueError`` naming the first key of ``state`` that does not fit ``expected``.

    Args:
        state: ``{key: tensor}`` to check.
        expected: ``{key: shape}`` in the architecture's order.
        source: what ``state`` came from, for the message.
    """
    for key, shape in expected.items():
        if key not in state:
            raise ValueError(f"{source}: missing key {key!r} (expected shape {tuple(shape)})")
        value = state[key]
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{source}: {key!r} is a {type(value).__name__}, not a tensor")
        if value.shape != shape:
            raise ValueError(
                f"{source}: {key!r} has shape {tuple(value.shape)}, the architecture expects {tuple(shape)}"
            )
    for key in state:
        if key not in expected:
            raise ValueError(f"{source}: unexpected key {key!r} (not part of the architecture)")


def expected_shapes(model: torch.nn.Module) -> dict[str, torch.Size]:
    """``{key: shape}`` of ``model.state_dict()``, in order."""
    return {key: value.shape for key, value in model.state_dict().items()}


def read_weights_only(path: str | os.PathLike, map_location: Any = "cpu") -> Any:
    """``torch.load(path, weights_only=True)``; ``FileNotFoundError`` if missing, ``ValueError`` if unreadable.

    A ``map_location`` that names a device is checked first (:func:`~e2e_segpose.device.select_device`):
    ``"cuda"`` on a machine without CUDA is a ``ValueError`` saying so, not an unreadable file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if isinstance(map_location, (str, torch.device)):
        select_device(str(map_location))
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, ... for foreign files
        raise ValueError(f"{path} {_why_unreadable(path, exc)}") from exc


def _why_unreadable(path: Path, exc: Exception) -> str:
    """One line on why ``torch.load`` refused ``path``, without torch's advice to load it unsafely."""
    refused = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
    if refused:
        return (
            f"is not a weights-only checkpoint: it holds a Python object ({refused.group(1)}), which is not "
            "loaded as it could run code from the file"
        )
    with path.open("rb") as f:
        is_zip = f.read(4) == b"PK\x03\x04"  # torch.save's format is a zip archive
    if is_zip:
        return "is a damaged checkpoint: torch cannot read its zip archive (a truncated or partial copy?)"
    return "is not a checkpoint (not a file written by torch.save)"


def _to_plain(value: Any, where: str) -> Any:
    """A copy of ``value`` with mappings as plain dicts; ``ValueError`` naming any entry of another type.

    Only exact ``str``, ``int``, ``float``, ``bool`` and ``None`` pass as scalars (``numpy.float64``
    or an ``IntEnum`` would not load with ``weights_only=True``), ``str`` or ``int`` as dict keys
    (an optimiser's ``state_dict()`` has int keys); tensors are detached, lists and tuples kept.
    """
    if isinstance(value, Mapping):
        plain = {}
        for key, item in value.items():
            if type(key) not in (str, int):
                raise ValueError(f"{where}: keys must be str or int, got {key!r}")
            plain[key] = _to_plain(item, f"{where}[{key!r}]")
        return plain
    if isinstance(value, (list, tuple)):
        return type(value)(_to_plain(item, f"{where}[{i}]") for i, item in enumerate(value))
    if isinstance(value, torch.Tensor):
        return value.detach()
    if type(value) not in _PLAIN_SCALARS:
        raise ValueError(
            f"{where} is a {type(value).__name__}; checkpoints hold only tensors, str, int, float, "
            "bool, None, lists, tuples and dicts (convert it, e.g. with float() or .tolist())"
        )
    return value


def _plain_objects(objects: Any, num_objects: int) -> list[dict[str, Any]]:
    """``objects`` as plain dicts; they must be ``num_objects`` records with distinct ``obj_id``."""
    if not isinstance(objects, (list, tuple)) or len(objects) != num_objects:
        size = len(objects) if isinstance(objects, (list, tuple)) else type(objects).__name__
        raise ValueError(f"objects must be a list of {num_objects} records (one per class of the model), got {size}")
    for i, obj in enumerate(objects):
        if not isinstance(obj, ObjectRecord):
            raise ValueError(f"objects[{i}] must be an ObjectRecord, got {type(obj).__name__}")
    ids = [obj.obj_id for obj in objects]
    if len(set(ids)) != len(ids):
        raise ValueError(f"objects: obj_id values must be distinct, got {ids}")
    return _to_plain([obj.to_dict() for obj in objects], "objects")


def _plain_extra(checkpoint: Checkpoint) -> dict[str, Any]:
    """The ``extra`` entry of ``checkpoint``'s file: the fields of :data:`_EXTRA_KEYS` that are set."""
    extra = {key: getattr(checkpoint, key) for key in _EXTRA_KEYS}
    if checkpoint.camera is not None:
        extra["camera"] = checkpoint.camera.to_dict()
    return _to_plain({key: value for key, value in extra.items() if value is not None}, "extra")


def save_checkpoint(path: str | os.PathLike, checkpoint: Checkpoint) -> Path:
    """Write ``checkpoint`` to ``path`` atomically.

    The file is written to a temporary file in the same folder, synced and moved into place with
    ``os.replace`` (:func:`e2e_segpose.files.atomic_write`), so a reader never sees a partial
    checkpoint; it gets the user's umask, as any file. Missing parent folders are created.

    Args:
        path: destination file.
        checkpoint: the network with its recipe, objects and training record.

    Returns:
        ``path`` as a ``Path``.

    Raises:
        ValueError: ``checkpoint`` holds something else than its fields' types, objects that
            are not one record per class, or data ``weights_only`` could not load (naming it).
    """
    if not isinstance(checkpoint, Checkpoint):
        raise ValueError(f"checkpoint must be a Checkpoint, got {type(checkpoint).__name__}")
    network = checkpoint.network
    if not isinstance(network, SegPoseNet):
        raise ValueError(f"checkpoint.network must be a SegPoseNet, got {type(network).__name__}")
    if not isinstance(checkpoint.recipe, Recipe):
        raise ValueError(f"checkpoint.recipe must be a Recipe, got {type(checkpoint.recipe).__name__}")
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "architecture": network.architecture,
        "state_dict": {key: value.detach().cpu() for key, value in network.state_dict().items()},
        "recipe": _to_plain(checkpoint.recipe.to_dict(), "recipe"),
        "objects": _plain_objects(checkpoint.objects, network.num_objects),
        "extra": _plain_extra(checkpoint),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda handle: torch.save(payload, handle), durable=True)


def _architecture_of(payload: Mapping[str, Any], source: str) -> dict[str, Any]:
    """The ``architecture`` entry of a checkpoint, checked to have the constructor's fields
    (``pnp_weights``, the weight head, is optional: absent in checkpoints of networks without it)."""
    arch = payload.get("architecture")
    fields = ("num_objects", "num_keypoints", "backbone")
    if not isinstance(arch, Mapping) or any(field not in arch for field in fields):
        raise ValueError(f"{source}: 'architecture' must be a dict with {list(fields)}, got {arch!r}")
    unknown = set(arch) - {*fields, "pnp_weights"}
    if unknown:
        raise ValueError(f"{source}: 'architecture' has unknown key(s) {sorted(unknown)}")
    return {field: arch[field] for field in (*fields, "pnp_weights") if field in arch}


def _recipe_of(payload: Mapping[str, Any], source: str) -> Recipe:
    """The ``recipe`` entry of a checkpoint as a :class:`Recipe` (absent keys take their defaults)."""
    raw = payload.get("recipe")
    if not isinstance(raw, Mapping):
        raise ValueError(f"{source}: 'recipe' must be a dict, got {type(raw).__name__}")
    try:
        return Recipe.from_dict(dict(raw), name=str(raw.get("name", "recipe")))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: bad recipe: {exc}") from exc


def _objects_of(payload: Mapping[str, Any], num_objects: int, source: str) -> list[ObjectRecord]:
    """The ``objects`` entry of a checkpoint: one :class:`ObjectRecord` per class of the network."""
    raw = payload.get("objects")
    if not isinstance(raw, (list, tuple)) or len(raw) != num_objects:
        size = len(raw) if isinstance(raw, (list, tuple)) else type(raw).__name__
        raise ValueError(f"{source}: 'objects' must list {num_objects} objects (one per class), got {size}")
    records = []
    for i, rec in enumerate(raw):
        try:
            records.append(ObjectRecord.from_dict(rec))
        except ValueError as exc:
            raise ValueError(f"{source}: objects[{i}]: {exc}") from exc
    return records


def _extra_of(payload: Mapping[str, Any], source: str) -> dict[str, Any]:
    """The ``extra`` entry of a checkpoint as :class:`Checkpoint` keyword arguments."""
    extra = payload.get("extra")
    if not isinstance(extra, Mapping):
        raise ValueError(f"{source}: 'extra' must be a dict, got {type(extra).__name__}")
    unknown = [key for key in extra if key not in _EXTRA_KEYS]
    if unknown:
        raise ValueError(f"{source}: unknown 'extra' entries {unknown} (a checkpoint keeps {list(_EXTRA_KEYS)})")
    values = dict(extra)
    if "camera" in values:
        try:
            values["camera"] = Camera.from_dict(values["camera"])
        except ValueError as exc:
            raise ValueError(f"{source}: camera: {exc}") from exc
    return values


def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the checkpoint file.
        map_location: where the tensors go (``torch.load``'s argument); the network is moved
            there when it is a device name or ``torch.device``.

    Returns:
        The :class:`Checkpoint`, its network in eval mode.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not one of this project's checkpoints, its state dict does not
            fit its architecture (the message names the first mismatching key), or its recipe,
            objects or ``extra`` entry cannot be read (naming the entry), or ``map_location``
            is not a device of this machine (``"cuda"`` without CUDA: said so).
    """
    source = str(path)
    payload = read_weights_only(path, map_location)
    if not isinstance(payload, Mapping) or payload.get("format") != CHECKPOINT_FORMAT:
        hint = ""
        if isinstance(payload, Mapping) and any(str(key).startswith("models.") for key in payload):
            hint = " (it looks like the authors' release: use load_authors_checkpoint)"
        raise ValueError(f"{source} is not an e2e-segpose checkpoint{hint}")
    version = payload.get("format_version")
    if version != CHECKPOINT_VERSION:
        raise ValueError(
            f"{source}: unsupported checkpoint format_version {version!r} (this code reads {CHECKPOINT_VERSION})"
        )
    arch = _architecture_of(payload, source)
    try:
        network = SegPoseNet(**arch)
    except ValueError as exc:
        raise ValueError(f"{source}: bad architecture: {exc}") from exc
    state = payload.get("state_dict")
    if not isinstance(state, Mapping):
        raise ValueError(f"{source}: 'state_dict' must be a dict of tensors, got {type(state).__name__}")
    check_state_dict(state, expected_shapes(network), source)
    network.load_state_dict(state)
    if isinstance(map_location, (str, torch.device)):
        network.to(map_location)
    return Checkpoint(
        network=network.eval(),
        recipe=_recipe_of(payload, source),
        objects=_objects_of(payload, network.num_objects, source),
        **_extra_of(payload, source),
    )

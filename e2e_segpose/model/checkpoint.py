"""This project's checkpoints: weights, architecture, training recipe and object list.

A checkpoint is a plain dict saved with ``torch.save`` and readable with
``torch.load(weights_only=True)``::

    {"format": "e2e-segpose-checkpoint", "format_version": 1,
     "architecture": {"num_objects": K, "num_keypoints": N, "backbone": "darknet53" | "tiny"},
     "state_dict": {name: tensor}, "recipe": {...}, "objects": [{"obj_id": int, "name": str}, ...],
     "extra": {...}}

``recipe``, ``objects`` and ``extra`` may hold only tensors, str, int, float, bool, None,
lists, tuples and dicts with str or int keys (saved as plain dicts); an optimiser's
``state_dict()`` qualifies.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from e2e_segpose.model.network import SegPoseNet

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "save_checkpoint",
    "load_checkpoint",
    "check_state_dict",
    "read_weights_only",
    "expected_shapes",
]

CHECKPOINT_FORMAT = "e2e-segpose-checkpoint"
CHECKPOINT_VERSION = 1

_PLAIN_SCALARS = (str, int, float, bool, type(None))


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
    """``torch.load(path, weights_only=True)``; ``FileNotFoundError`` if missing, ``ValueError`` if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, ... for foreign files
        raise ValueError(f"{path} cannot be read as a weights-only torch file: {exc}") from exc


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
    """``objects`` as plain dicts; they must be ``num_objects`` with distinct int ``obj_id`` and str ``name``."""
    if not isinstance(objects, (list, tuple)) or len(objects) != num_objects:
        size = len(objects) if isinstance(objects, (list, tuple)) else type(objects).__name__
        raise ValueError(f"objects must be a list of {num_objects} dicts (one per class of the model), got {size}")
    for i, obj in enumerate(objects):
        if not isinstance(obj, Mapping):
            raise ValueError(f"objects[{i}] must be a dict with 'obj_id' and 'name', got {type(obj).__name__}")
        obj_id, name = obj.get("obj_id"), obj.get("name")
        if type(obj_id) is not int or not isinstance(name, str):
            raise ValueError(f"objects[{i}] needs an int 'obj_id' and a str 'name', got {dict(obj)!r}")
    ids = [obj["obj_id"] for obj in objects]
    if len(set(ids)) != len(ids):
        raise ValueError(f"objects: obj_id values must be distinct, got {ids}")
    return _to_plain(list(objects), "objects")


def save_checkpoint(
    path: str | os.PathLike,
    model: SegPoseNet,
    *,
    recipe: dict,
    objects: list[dict],
    extra: dict | None = None,
) -> Path:
    """Write ``model`` with its recipe and object list to ``path`` atomically.

    The file is written to a temporary file in the same folder and moved into place with
    ``os.replace``, so a reader never sees a partial checkpoint. Missing parent folders are
    created.

    Args:
        path: destination file.
        model: the network to save.
        recipe: training settings (plain types only).
        objects: one ``{"obj_id": int, "name": str}`` per class ``1..K`` of the model, in order.
        extra: anything else to keep (epoch, metrics, ...), plain types only.

    Returns:
        ``path`` as a ``Path``.
    """
    if not isinstance(model, SegPoseNet):
        raise ValueError(f"model must be a SegPoseNet, got {type(model).__name__}")
    if not isinstance(recipe, Mapping):
        raise ValueError(f"recipe must be a dict, got {type(recipe).__name__}")
    extra = {} if extra is None else extra
    if not isinstance(extra, Mapping):
        raise ValueError(f"extra must be a dict or None, got {type(extra).__name__}")
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "architecture": model.architecture,
        "state_dict": {key: value.detach().cpu() for key, value in model.state_dict().items()},
        "recipe": _to_plain(recipe, "recipe"),
        "objects": _plain_objects(objects, model.num_objects),
        "extra": _to_plain(extra, "extra"),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            torch.save(payload, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path


def _architecture_of(payload: Mapping[str, Any], source: str) -> dict[str, Any]:
    """The ``architecture`` entry of a checkpoint, checked to have the constructor's fields."""
    arch = payload.get("architecture")
    fields = ("num_objects", "num_keypoints", "backbone")
    if not isinstance(arch, Mapping) or any(field not in arch for field in fields):
        raise ValueError(f"{source}: 'architecture' must be a dict with {list(fields)}, got {arch!r}")
    return {field: arch[field] for field in fields}


def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> tuple[SegPoseNet, dict[str, Any]]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the checkpoint file.
        map_location: where the tensors go (``torch.load``'s argument); the model is moved
            there when it is a device name or ``torch.device``.

    Returns:
        The network, in eval mode, and ``meta``: ``{"format_version", "architecture",
        "recipe", "objects", "extra"}``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not one of this project's checkpoints, or its state dict does
            not fit its architecture (the message names the first mismatching key).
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
        model = SegPoseNet(**arch)
    except ValueError as exc:
        raise ValueError(f"{source}: bad architecture: {exc}") from exc
    state = payload.get("state_dict")
    if not isinstance(state, Mapping):
        raise ValueError(f"{source}: 'state_dict' must be a dict of tensors, got {type(state).__name__}")
    check_state_dict(state, expected_shapes(model), source)
    model.load_state_dict(state)
    if isinstance(map_location, (str, torch.device)):
        model.to(map_location)
    meta = {key: payload.get(key) for key in ("format_version", "recipe", "objects", "extra")}
    meta["architecture"] = arch
    return model.eval(), meta

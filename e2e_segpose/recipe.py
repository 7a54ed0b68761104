"""Training recipes, validated into dataclasses: the paper's hyper-parameters and ours.

A recipe has five tables; every key is optional and defaults to the paper's value (Sec. 4 of
Hu et al. 2019):

```toml
[model]    backbone = "darknet53", num_keypoints = 8
[data]     input_width = 608, input_height = 608, split = "train", image_width = 640, image_height = 480,
           symmetric_ids = [10, 11]   (optional: overrides the symmetries of models_info.json),
           canonical_symmetric = false   (true: keypoint targets of objects with a continuous symmetry
           axis from their canonical pose, ``e2e_segpose.symmetry``; ours, not the paper's)
[optim]    epochs = 300, batch_size = 8, optimizer = "sgd", lr = 1e-3, momentum = 0.9, weight_decay = 5e-4,
           lr_milestones = [0.5, 0.75, 0.9], lr_factor = 0.1, grad_clip = 0.0, num_workers = 0,
           precision = "fp32" (or "bf16": autocast of the forward pass), channels_last = false
           (batch_size and num_workers are per process under torchrun; neither they nor lr are scaled)
[loss]     beta = 1.0, gamma = 1.0, tau = 2.0, focal_gamma = 2.0   (the paper gives no values; ours)
[augment]  probabilities and ranges passed to ``e2e_segpose.data.augment.Augmenter``
seed = 0
```

``image_width`` / ``image_height`` are the size of the dataset's images (the camera ``K`` is
for that size); ``input_width`` / ``input_height`` the network input, to which images are
resized. Unknown tables or keys are errors, so a typo cannot silently fall back to a default,
and every value is checked against its field's type annotation (:func:`check_field_types`), so
``lr = "fast"`` is refused on reading, naming ``[optim] lr``.
A checkpoint stores its recipe as :meth:`Recipe.to_dict` and reads it back with
:meth:`Recipe.from_dict`, so a key added after the checkpoint was written takes its default.
The shipped recipe files (``train/recipes/``) are read by ``e2e_segpose.train.recipe_files``.
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import asdict, dataclass, field, fields
from typing import Any

__all__ = ["Recipe", "ModelConfig", "DataConfig", "OptimConfig", "LossConfig", "check_field_types", "check_count"]

OPTIMIZERS = ("sgd", "adam")
"""``sgd`` (the paper's: momentum and weight decay) or ``adam`` (momentum = beta1; CPU demos)."""
PRECISIONS = ("fp32", "bf16")
"""Training forward pass in float32 (the paper), or under bfloat16 autocast (the losses stay float32)."""


class _Mismatch(Exception):
    """A value that does not fit a type annotation (caught by :func:`check_field_types`)."""


def _conform(value: Any, hint: Any) -> Any:
    """``value`` as the annotation ``hint`` holds it (lists become tuples, ints floats), or :class:`_Mismatch`.

    Understands what the recipe tables use: ``bool``, ``int``, ``float``, ``str``, ``None``,
    ``tuple[X, ...]``, ``dict[...]``, unions (``X | None``) and ``Any``. A bool is not a number.
    """
    origin = typing.get_origin(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(hint):
            try:
                return _conform(value, option)
            except _Mismatch:
                continue
        raise _Mismatch
    if origin is tuple:
        item = typing.get_args(hint)[0]
        if not isinstance(value, (list, tuple)):
            raise _Mismatch
        return tuple(_conform(v, item) for v in value)
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise _Mismatch
        return value
    if hint is type(None):
        if value is not None:
            raise _Mismatch
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise _Mismatch
        return float(value)
    if hint is int and isinstance(value, bool):
        raise _Mismatch
    if not isinstance(value, hint):
        raise _Mismatch
    return value


def _describe(hint: Any) -> str:
    """The annotation ``hint`` in a recipe writer's words: ``"a number"``, ``"a list of integers"``..."""
    words = {bool: "true or false", int: "an integer", float: "a finite number", str: "a string"}
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(h) for h in typing.get_args(hint) if h is not type(None))
    if origin is tuple:
        item = _describe(typing.get_args(hint)[0])
        return "a list of " + {"an integer": "integers", "a finite number": "finite numbers"}.get(item, item)
    if origin is dict or hint is dict:
        return "a table"
    return words.get(hint, getattr(hint, "__name__", str(hint)))


def check_field_types(config: Any, where: str) -> None:
    """Check every field of the dataclass instance ``config`` against its type annotation.

    Values are stored as their annotation holds them (a list as a tuple, an integer as a
    float where a float is asked for), so a recipe file's ``lr = 1`` is the float ``1.0``.

    Args:
        config: a (frozen) dataclass instance.
        where: how the message names its table, e.g. ``"recipe [optim]"``.

    Raises:
        ValueError: a field's value has another type, naming ``where``, the key, the type
            expected and the value (``recipe [optim] lr must be a finite number, got 'fast'``).
    """
    hints = typing.get_type_hints(type(config))
    for f in fields(config):
        value = getattr(config, f.name)
        try:
            conformed = _conform(value, hints[f.name])
        except _Mismatch:
            raise ValueError(f"{where} {f.name} must be {_describe(hints[f.name])}, got {value!r}") from None
        object.__setattr__(config, f.name, conformed)


def check_count(name: str, value: object, minimum: int = 1, note: str = "") -> int:
    """``value`` if it is an int (not a bool) of at least ``minimum``: a count or an iteration cap.

    Raises:
        ValueError: naming ``name`` and the value, with ``note`` after the bound
            (``wpnp_top must be an int >= 0 (0: every candidate), got -1``).
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}{note}, got {value!r}")
    return value


@dataclass(frozen=True)
class ModelConfig:
    backbone: str = "darknet53"
    num_keypoints: int = 8

    def __post_init__(self) -> None:
        check_field_types(self, "recipe [model]")


@dataclass(frozen=True)
class DataConfig:
    input_width: int = 608
    input_height: int = 608
    image_width: int = 640
    image_height: int = 480
    split: str = "train"
    symmetric_ids: tuple[int, ...] | None = None
    canonical_symmetric: bool = False

    def __post_init__(self) -> None:
        check_field_types(self, "recipe [data]")
        for name in ("input_width", "input_height"):
            value = getattr(self, name)
            if value <= 0 or value % 32:
                raise ValueError(f"recipe [data] {name} must be a positive multiple of 32, got {value}")
        for name in ("image_width", "image_height"):
            if getattr(self, name) <= 0:
                raise ValueError(f"recipe [data] {name} must be positive, got {getattr(self, name)}")

    @property
    def input_size(self) -> tuple[int, int]:
        """Network input ``(W, H)``, pixels."""
        return self.input_width, self.input_height

    @property
    def image_size(self) -> tuple[int, int]:
        """The dataset's image ``(W, H)``, pixels (the size its camera ``K`` is for)."""
        return self.image_width, self.image_height


@dataclass(frozen=True)
class OptimConfig:
    epochs: int = 300
    batch_size: int = 8
    optimizer: str = "sgd"
    lr: float = 1e-3
    momentum: float = 0.9
    weight_decay: float = 5e-4
    lr_milestones: tuple[float, ...] = (0.5, 0.75, 0.9)
    lr_factor: float = 0.1
    grad_clip: float = 0.0
    num_workers: int = 0
    precision: str = "fp32"
    channels_last: bool = False

    def __post_init__(self) -> None:
        check_field_types(self, "recipe [optim]")
        if self.epochs <= 0 or self.batch_size <= 0:
            raise ValueError(
                f"recipe [optim] epochs and batch_size must be positive, got {self.epochs}, {self.batch_size}"
            )
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"recipe [optim] optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"recipe [optim] precision must be one of {PRECISIONS}, got {self.precision!r}")
        if any(not 0.0 < m <= 1.0 for m in self.lr_milestones):
            raise ValueError(f"recipe [optim] lr_milestones must be fractions in (0, 1], got {self.lr_milestones}")

    def milestone_epochs(self) -> list[int]:
        """Epoch indices after which the learning rate is multiplied by ``lr_factor``."""
        return sorted({max(1, round(m * self.epochs)) for m in self.lr_milestones})


@dataclass(frozen=True)
class LossConfig:
    beta: float = 1.0
    gamma: float = 1.0
    tau: float = 2.0
    focal_gamma: float = 2.0

    def __post_init__(self) -> None:
        check_field_types(self, "recipe [loss]")


@dataclass(frozen=True)
class Recipe:
    """A complete training recipe (see the module docstring for the TOML layout)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    augment: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    name: str = "recipe"

    def __post_init__(self) -> None:
        check_field_types(self, "recipe")

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (TOML/JSON-serialisable; stored in checkpoints)."""
        out = asdict(self)
        out["optim"]["lr_milestones"] = list(self.optim.lr_milestones)
        if self.data.symmetric_ids is not None:
            out["data"]["symmetric_ids"] = list(self.data.symmetric_ids)
        else:
            del out["data"]["symmetric_ids"]
        return out

    @classmethod
    def from_dict(cls, raw: dict[str, Any], name: str = "recipe", extra_tables: tuple[str, ...] = ()) -> "Recipe":
        """Validate a parsed TOML/JSON mapping. Tables named in ``extra_tables`` go to ``extra``."""
        sections = {"model": ModelConfig, "data": DataConfig, "optim": OptimConfig, "loss": LossConfig}
        known = set(sections) | {"augment", "seed", "name", "extra", *extra_tables}
        unknown = set(raw) - known
        if unknown:
            raise ValueError(f"recipe {name!r}: unknown table(s) {sorted(unknown)}; expected {sorted(known)}")
        kwargs: dict[str, Any] = {}
        for key, config_cls in sections.items():
            table = raw.get(key, {})
            if not isinstance(table, dict):
                raise ValueError(f"recipe {name!r}: [{key}] must be a table")
            allowed = {f.name for f in fields(config_cls)}
            bad = set(table) - allowed
            if bad:
                raise ValueError(
                    f"recipe {name!r}: unknown key(s) {sorted(bad)} in [{key}]; allowed {sorted(allowed)}"
                )
            kwargs[key] = config_cls(**table)
        extra = raw.get("extra", {})
        if isinstance(extra, dict):  # anything else is refused by the type check
            extra = {**extra, **{t: raw[t] for t in extra_tables if t in raw}}
        return cls(
            augment=raw.get("augment", {}), extra=extra, seed=raw.get("seed", 0), name=raw.get("name", name), **kwargs
        )

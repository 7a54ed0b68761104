"""Pose error metrics, thresholded accuracies and per-object result tables.

Definitions (``X`` the model points ``(P, 3)``, ``proj`` the pinhole projection with ``K``):

- **ADD** (Hinterstoisser et al., ACCV 2012), metres:
  ``mean_p || (R_est X_p + t_est) - (R_gt X_p + t_gt) ||``.
- **ADD-S** (ADI; Hinterstoisser et al. 2012), for symmetric objects, metres: the mean, over the
  ground-truth transformed points, of the distance to the nearest estimated transformed point
  (``mean_p min_q || (R_gt X_p + t_gt) - (R_est X_q + t_est) ||``, as bop_toolkit's ``adi``).
- **REP**, the 2D projection error (Brachmann et al., CVPR 2016), pixels:
  ``mean_p || proj(R_est X_p + t_est) - proj(R_gt X_p + t_gt) ||``.
- **symmetric REP**: for each projected *estimated* point, the distance to the nearest projected
  *ground-truth* point, averaged (``mean_q min_p || proj_est(X_q) - proj_gt(X_p) ||``); it is
  never larger than REP.

A pose is correct under **REP-5px** when REP < 5 px and under **ADD-0.1d** when ADD < 0.1 times
the object diameter; as in the paper, symmetric objects use the symmetric version of both
(ADD-S and symmetric REP). A ground-truth instance without an estimate (missed detection) counts
as a failure for both. The per-object table reports the percentage of correct instances per
object and an ``Average`` row that is the mean over objects (as the paper's Tables 1 and 3),
not over instances.

Distances use ``scipy.spatial.cKDTree`` for the nearest-neighbour searches. A point at zero depth
projects to infinity; REP is then ``inf`` (a failure), never NaN.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree

from e2e_segpose.geometry import project, transform_points
from e2e_segpose.objects import ObjectModel

__all__ = [
    "add",
    "adds",
    "rep",
    "REP_THRESHOLD_PX",
    "ADD_THRESHOLD_FRACTION",
    "is_correct",
    "InstanceResult",
    "evaluate_instance",
    "TableRow",
    "ResultsTable",
    "results_table",
    "table_number",
    "median_depth_ratio",
    "PairedComparison",
    "paired_comparison",
    "write_table_csv",
    "write_table_markdown",
    "markdown_table",
]

REP_THRESHOLD_PX = 5.0
"""REP-5px: a pose is correct when its (symmetric) REP is below 5 pixels."""

ADD_THRESHOLD_FRACTION = 0.1
"""ADD-0.1d: a pose is correct when its ADD (ADD-S) is below 10% of the object diameter."""


# --------------------------------------------------------------------------- validation


def _rotation(name: str, R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.isfinite(R).all():
        raise ValueError(f"{name} must be a finite (3, 3) array, got shape {R.shape}")
    return R


def _translation(name: str, t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.shape not in ((3,), (3, 1)) or not np.isfinite(t).all():
        raise ValueError(f"{name} must be a finite (3,) array, got shape {t.shape}")
    return t.reshape(3)


def _points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0 or not np.isfinite(points).all():
        raise ValueError(f"points must be a finite (P, 3) array with P > 0, got shape {points.shape}")
    return points


def _intrinsics(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"K must be a finite (3, 3) array, got shape {K.shape}")
    return K


def _posed_points(R_est, t_est, R_gt, t_gt, points) -> tuple[np.ndarray, np.ndarray]:
    """Validated model points in the camera frame under the estimated and the GT pose, ``(P, 3)`` each."""
    X = _points(points)
    est = transform_points(_rotation("R_est", R_est), _translation("t_est", t_est), X)
    gt = transform_points(_rotation("R_gt", R_gt), _translation("t_gt", t_gt), X)
    return est, gt


def _mean_nearest_distance(queries: np.ndarray, targets: np.ndarray) -> float:
    """Mean over ``queries (P, D)`` of the distance to the nearest of ``targets (Q, D)``."""
    distances, _ = cKDTree(targets).query(queries, k=1)
    return float(np.mean(distances))


# --------------------------------------------------------------------------- errors


def add(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD in metres: mean distance between corresponding model points ``(P, 3)`` under both poses."""
    est, gt = _posed_points(R_est, t_est, R_gt, t_gt, points)
    return float(np.linalg.norm(est - gt, axis=1).mean())


def adds(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD-S in metres: mean over GT-posed points of the distance to the nearest estimated-posed point."""
    est, gt = _posed_points(R_est, t_est, R_gt, t_gt, points)
    return _mean_nearest_distance(gt, est)


def rep(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    K: np.ndarray,
    points: np.ndarray,
    symmetric: bool = False,
) -> float:
    """2D projection error in pixels of model points ``(P, 3)`` with camera ``K (3, 3)``.

    ``symmetric=True`` matches each projected estimated point to its nearest projected GT point.
    Returns ``inf`` when a point projects to infinity (zero depth).
    """
    K = _intrinsics(K)
    est, gt = _posed_points(R_est, t_est, R_gt, t_gt, points)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv_est, uv_gt = project(est, K), project(gt, K)
    if not (np.isfinite(uv_est).all() and np.isfinite(uv_gt).all()):
        return math.inf
    if symmetric:
        return _mean_nearest_distance(uv_est, uv_gt)
    return float(np.linalg.norm(uv_est - uv_gt, axis=1).mean())


# --------------------------------------------------------------------------- accuracies


def is_correct(error: float | None, threshold: float) -> bool:
    """Whether ``error < threshold``; a missing error (``None``, no estimate) is a failure."""
    return error is not None and bool(error < threshold)


@dataclass(frozen=True)
class InstanceResult:
    """The errors of one ground-truth instance.

    Attributes:
        obj_id: object id.
        rep_px: REP in pixels (symmetric REP for symmetric objects); ``None`` = no estimate.
        add_m: ADD in metres (ADD-S for symmetric objects); ``None`` = no estimate.
        diameter: object diameter in metres (ADD-0.1d threshold = 0.1 * diameter).
        symmetric: whether the symmetric metrics were used.
        depth_ratio: estimated over true depth of the object's origin (``t_est[2] / t_gt[2]``);
            above 1 the estimate is too far, below 1 too near; ``None`` = no estimate.
    """

    obj_id: int
    rep_px: float | None
    add_m: float | None
    diameter: float
    symmetric: bool = False
    depth_ratio: float | None = None

    def __post_init__(self) -> None:
        for name in ("rep_px", "add_m"):
            value = getattr(self, name)
            if value is not None and (math.isnan(value) or value < 0):
                raise ValueError(f"InstanceResult {name} must be None or a non-negative number, got {value}")
        if not (math.isfinite(self.diameter) and self.diameter > 0):
            raise ValueError(f"InstanceResult diameter must be positive, got {self.diameter}")

    @property
    def detected(self) -> bool:
        """Whether the instance received an estimate."""
        return self.rep_px is not None or self.add_m is not None

    @property
    def rep_correct(self) -> bool:
        """REP-5px success."""
        return is_correct(self.rep_px, REP_THRESHOLD_PX)

    @property
    def add_correct(self) -> bool:
        """ADD-0.1d success (ADD-S for symmetric objects)."""
        return is_correct(self.add_m, ADD_THRESHOLD_FRACTION * self.diameter)


def evaluate_instance(
    model: ObjectModel,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    K: np.ndarray,
    R_est: np.ndarray | None = None,
    t_est: np.ndarray | None = None,
) -> InstanceResult:
    """Errors of one estimate against the ground truth, with the object's metric variants.

    Uses ``model.points``, ``model.diameter`` and ``model.symmetric`` (symmetric REP and ADD-S
    for symmetric objects). ``R_est = t_est = None`` records a missed detection.
    """
    if (R_est is None) != (t_est is None):
        raise ValueError("R_est and t_est must both be given or both be None")
    if R_est is None:
        return InstanceResult(model.obj_id, None, None, model.diameter, model.symmetric)
    distance = adds if model.symmetric else add
    return InstanceResult(
        obj_id=model.obj_id,
        rep_px=rep(R_est, t_est, R_gt, t_gt, K, model.points, symmetric=model.symmetric),
        add_m=distance(R_est, t_est, R_gt, t_gt, model.points),
        diameter=model.diameter,
        symmetric=model.symmetric,
        depth_ratio=float(
            np.asarray(t_est, dtype=np.float64).reshape(3)[2] / np.asarray(t_gt, dtype=np.float64).reshape(3)[2]
        ),
    )


def median_depth_ratio(results: Sequence[InstanceResult]) -> float | None:
    """Median of ``depth_ratio`` over the detected instances (``None`` if there are none).

    A systematic bias of the estimated distance shows here long before ADD-0.1d rises above 0:
    keypoints drawn towards the object's centre make its projection look smaller, hence farther.
    """
    ratios = [r.depth_ratio for r in results if r.depth_ratio is not None]
    return float(np.median(ratios)) if ratios else None


@dataclass(frozen=True)
class PairedComparison:
    """Two methods on the same ground-truth instances, by one criterion (e.g. ADD-0.1d).

    Attributes:
        gained: instances the second method gets right and the first wrong.
        lost: instances the first gets right and the second wrong.
        p_value: exact two-sided McNemar test of ``gained`` against ``lost`` (the binomial test
            of the discordant pairs at 1/2; 1 when there are none).
    """

    gained: int
    lost: int
    p_value: float

    @property
    def p_shown(self) -> float:
        """``p_value`` to two significant digits, as the tables print it (a small p stays non-zero)."""
        return float(f"{self.p_value:.2g}")


def paired_comparison(
    first: Sequence[InstanceResult], second: Sequence[InstanceResult], criterion: str = "ADD-0.1d"
) -> PairedComparison:
    """Instances gained and lost from ``first`` to ``second`` and McNemar's exact p-value.

    McNemar (1947): under the null hypothesis that both methods are equally accurate, each
    discordant instance (right by one method only) is gained or lost with probability 1/2, so
    ``p = min(1, 2 P[Binomial(gained + lost, 1/2) <= min(gained, lost)])``.

    Args:
        first, second: the errors of the same ground-truth instances in the same order (the
            same evaluation split), e.g. :attr:`e2e_segpose.evaluate.StrategyResults.results`.
        criterion: ``"ADD-0.1d"`` (ADD or ADD-S below 10 % of the diameter) or ``"REP-5px"``.

    Raises:
        ValueError: the lists differ in length or in their objects, or an unknown criterion.
    """
    if len(first) != len(second) or any(a.obj_id != b.obj_id for a, b in zip(first, second)):
        raise ValueError("paired_comparison needs the results of the same instances, in the same order")
    if criterion == "ADD-0.1d":
        right = [
            (
                is_correct(a.add_m, ADD_THRESHOLD_FRACTION * a.diameter),
                is_correct(b.add_m, ADD_THRESHOLD_FRACTION * b.diameter),
            )
            for a, b in zip(first, second)
        ]
    elif criterion == "REP-5px":
        right = [
            (is_correct(a.rep_px, REP_THRESHOLD_PX), is_correct(b.rep_px, REP_THRESHOLD_PX))
            for a, b in zip(first, second)
        ]
    else:
        raise ValueError(f"criterion must be 'ADD-0.1d' or 'REP-5px', got {criterion!r}")
    gained = sum(1 for a, b in right if b and not a)
    lost = sum(1 for a, b in right if a and not b)
    n = gained + lost
    tail = sum(math.comb(n, k) for k in range(min(gained, lost) + 1)) / 2.0**n
    return PairedComparison(gained, lost, min(1.0, 2.0 * tail))


# --------------------------------------------------------------------------- tables


@dataclass(frozen=True)
class TableRow:
    """One row of a results table; percentages in 0..100."""

    label: str
    obj_id: int | None
    symmetric: bool
    instances: int
    detected: int
    rep_5px: float
    add_01d: float


@dataclass(frozen=True)
class ResultsTable:
    """Per-object rows (sorted by ``obj_id``) and the ``Average`` row (mean over objects)."""

    rows: tuple[TableRow, ...]
    average: TableRow

    COLUMNS = ("object", "obj_id", "symmetric", "instances", "detected", "REP-5px", "ADD-0.1d")

    def records(self) -> list[tuple]:
        """All rows, ``Average`` last, as tuples in ``COLUMNS`` order (``obj_id`` empty for Average)."""
        return [
            (r.label, "" if r.obj_id is None else r.obj_id, r.symmetric, r.instances, r.detected, r.rep_5px, r.add_01d)
            for r in (*self.rows, self.average)
        ]

    def to_markdown(self) -> str:
        """A Markdown table: symmetric objects starred, percentages with one decimal."""
        columns = ["Object", "obj_id", "Instances", "Detected", "REP-5px (%)", "ADD-0.1d (%)"]
        rows = [
            [
                f"{r.label}*" if r.symmetric else r.label,
                "" if r.obj_id is None else r.obj_id,
                r.instances,
                r.detected,
                f"{r.rep_5px:.1f}",
                f"{r.add_01d:.1f}",
            ]
            for r in (*self.rows, self.average)
        ]
        return markdown_table(columns, rows, align="l" + "r" * 5)


def _object_row(label: str, obj_id: int, results: Sequence[InstanceResult]) -> TableRow:
    n = len(results)
    return TableRow(
        label=label,
        obj_id=obj_id,
        symmetric=any(r.symmetric for r in results),
        instances=n,
        detected=sum(r.detected for r in results),
        rep_5px=100.0 * sum(r.rep_correct for r in results) / n,
        add_01d=100.0 * sum(r.add_correct for r in results) / n,
    )


def results_table(results: Iterable[InstanceResult], names: Mapping[int, str] | None = None) -> ResultsTable:
    """Build the per-object table from per-instance results.

    Args:
        results: one :class:`InstanceResult` per ground-truth instance (missed ones included).
        names: optional ``obj_id -> name`` for the row labels (default ``obj_<id>``).

    Raises:
        ValueError: ``results`` is empty, or the records of one object disagree on symmetry.
    """
    by_object: dict[int, list[InstanceResult]] = {}
    for r in results:
        by_object.setdefault(r.obj_id, []).append(r)
    if not by_object:
        raise ValueError("results must not be empty")
    names = names or {}
    for obj_id, group in by_object.items():
        if len({r.symmetric for r in group}) > 1:
            raise ValueError(f"results for obj_id {obj_id} disagree on 'symmetric'")
    rows = tuple(_object_row(names.get(i, f"obj_{i}"), i, by_object[i]) for i in sorted(by_object))
    average = TableRow(
        label="Average",
        obj_id=None,
        symmetric=False,
        instances=sum(r.instances for r in rows),
        detected=sum(r.detected for r in rows),
        rep_5px=float(np.mean([r.rep_5px for r in rows])),
        add_01d=float(np.mean([r.add_01d for r in rows])),
    )
    return ResultsTable(rows=rows, average=average)


def write_table_csv(table: ResultsTable, path: str | Path) -> Path:
    """Write ``table`` as CSV (header ``ResultsTable.COLUMNS``, percentages to 4 decimals); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(ResultsTable.COLUMNS)
        for row in table.records():
            writer.writerow([*row[:5], f"{row[5]:.4f}", f"{row[6]:.4f}"])
    return path


def table_number(value: object) -> object:
    """A number as a table shows it: floats to 3 decimals below 1 and 2 above; anything else unchanged."""
    if isinstance(value, float):
        return round(value, 3 if abs(value) < 1.0 else 2)
    return value


def markdown_table(columns: Sequence[str], rows: Iterable[Sequence[object]], align: str | None = None) -> str:
    """A Markdown table of ``rows`` under ``columns``; ``align`` holds one ``l`` or ``r`` per column."""
    rule = ["---:" if a == "r" else "---" for a in (align or "l" * len(columns))]
    lines = [columns, rule, *([str(v) for v in row] for row in rows)]
    return "".join("| " + " | ".join(line) + " |\n" for line in lines)


def write_table_markdown(table: ResultsTable, path: str | Path) -> Path:
    """Write ``table.to_markdown()`` to ``path``; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(table.to_markdown())
    return path

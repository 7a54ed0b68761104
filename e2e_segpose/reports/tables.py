"""An evaluation's tables and timings (``write_report``) and its BOP'19 results files (``write_bop_files``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from e2e_segpose.bop_results import with_method_suffix, write_bop_results
from e2e_segpose.diagnostics import write_keypoint_table
from e2e_segpose.evaluate import Evaluation
from e2e_segpose.files import atomic_write_bytes, atomic_write_csv, atomic_write_path
from e2e_segpose.metrics import (
    markdown_table,
    median_depth_ratio,
    results_table,
    write_table_csv,
    write_table_markdown,
)

__all__ = ["write_report", "write_bop_files", "strategy_slug"]


def strategy_slug(strategy: str) -> str:
    """``B-10`` -> ``B10``: a strategy's name in file names."""
    return strategy.replace("-", "")


def write_bop_files(evaluation: Evaluation, path: str | Path) -> list[Path]:
    """Write the BOP'19 rows of ``evaluation`` (gathered with ``evaluate(..., bop_rows=True)``), one
    file per strategy, as the BOP toolkit scores one method per file: ``path`` itself
    (``DIR/METHOD_DATASET-SPLIT.csv``) for a single strategy; for several, the strategy's name
    without ``-`` appended to ``METHOD`` (``DIR/METHOD-B10_DATASET-SPLIT.csv``). Returns the paths.

    Raises:
        ValueError: no rows were gathered, or ``path`` is not named ``METHOD_DATASET-SPLIT.csv``
            with a BOP method name.
    """
    if evaluation.bop_rows is None:
        raise ValueError("evaluation holds no BOP rows: evaluate with bop_rows=True")
    several = len(evaluation.bop_rows) > 1
    paths = {
        name: with_method_suffix(path, strategy_slug(name)) if several else Path(path) for name in evaluation.bop_rows
    }
    for name, rows in evaluation.bop_rows.items():
        write_bop_results(paths[name], rows)
    return list(paths.values())


def _rounded_or_blank(value: float | None) -> float | str:
    return "" if value is None else round(value, 3)


def write_report(evaluation: Evaluation, out_dir: str | Path) -> dict[str, object]:
    """Write the tables and timings of ``evaluation`` to ``out_dir``; returns the summary.

    Files: ``table_<strategy>.csv`` / ``.md`` (per-object, as the paper's Tables 1 and 4),
    ``summary.csv`` / ``summary.md`` (one row per strategy: average REP-5px, ADD-0.1d, fusion ms
    per object (the strategy's selection and PnP), instances, detected instances and the median
    estimated-over-true depth), ``timings.json`` (network ms per image, instance detection ms per
    image and per object, each strategy's fusion ms per object) and
    ``keypoints.csv`` / ``.md`` (per-object keypoint errors and confidences, see
    :mod:`e2e_segpose.diagnostics`).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = {o.obj_id: o.name for o in evaluation.objects}
    rows = []
    for name, scores in evaluation.strategies.items():
        table = results_table(scores.results, names)
        slug = strategy_slug(name)
        for suffix, write in (("csv", write_table_csv), ("md", write_table_markdown)):
            atomic_write_path(out / f"table_{slug}.{suffix}", lambda tmp, write=write, table=table: write(table, tmp))
        rows.append(
            {
                "strategy": name,
                "REP-5px": round(table.average.rep_5px, 2),
                "ADD-0.1d": round(table.average.add_01d, 2),
                "fusion ms/object": round(scores.fusion_ms_per_object, 2),
                "instances": table.average.instances,
                "detected": table.average.detected,
                "depth est/gt": _rounded_or_blank(median_depth_ratio(scores.results)),
            }
        )
    atomic_write_csv(out / "summary.csv", rows)
    atomic_write_bytes(out / "summary.md", markdown_table(list(rows[0]), [list(r.values()) for r in rows]).encode())
    timings = {
        "images": evaluation.images,
        "network_ms_per_image_mean": float(np.mean(evaluation.network_ms)),
        "network_ms_per_image_median": float(np.median(evaluation.network_ms)),
        "detection_ms_per_image": 1000.0 * evaluation.detection_seconds / evaluation.images,
        "detection_ms_per_object": round(evaluation.detection_ms_per_object, 2),
        "fusion_ms_per_object": {row["strategy"]: row["fusion ms/object"] for row in rows},
        "images_without_keypoint_targets": evaluation.keypoints.skipped if evaluation.keypoints is not None else 0,
    }
    atomic_write_bytes(out / "timings.json", json.dumps(timings, indent=2).encode("utf-8"))
    keypoints = evaluation.keypoints.rows() if evaluation.keypoints is not None else []
    if keypoints:
        write_keypoint_table(keypoints, out)
    return {"strategies": rows, "timings": timings, "keypoints": keypoints}

"""``segpose eval-authors``'s report: the authors' released network on a BOP test split.

:func:`write_authors_report` reads the authors' keypoint files, aligns their model frames to the
BOP models (``alignment.csv``), runs :func:`~e2e_segpose.authors_eval.evaluate_authors` with its
self-check (``self_check.md``), then writes what ``segpose eval`` writes for one strategy
(:func:`~e2e_segpose.reports.tables.write_report`), the per-object table beside the paper's
(:func:`write_paper_table`) and, when asked, the BOP'19 results file.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from torch.utils.data import Subset

from e2e_segpose.authors_data import (
    ALIGNMENT_WARN_MM,
    AUTHORS_DATASETS,
    AuthorsDataset,
    authors_objects,
    read_authors_files,
)
from e2e_segpose.authors_eval import AuthorsRun, SelfCheckFailed, evaluate_authors
from e2e_segpose.bop_results import results_filename, write_bop_results
from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.device import select_device
from e2e_segpose.metrics import ResultsTable, markdown_table
from e2e_segpose.model import load_authors_checkpoint
from e2e_segpose.reports.tables import write_report
from e2e_segpose.self_check import DEFAULT_SELF_CHECK_PX, SelfCheck

__all__ = ["AuthorsSetup", "write_authors_report", "write_paper_table"]


@dataclass(frozen=True)
class AuthorsSetup:
    """What ``segpose eval-authors`` evaluates and how.

    Attributes:
        dataset: ``"lmo"`` or ``"ycbv"`` (:data:`~e2e_segpose.authors_data.AUTHORS_DATASETS`).
        weights: the authors' ``.pth`` file; ``authors_data`` the ``data/`` folder of their repository.
        data: the BOP dataset root; ``split`` its split folder; ``targets`` a BOP targets file
            (only its images) or None.
        out: the report folder (None: ``eval-authors-<BOP name>``).
        max_images: only the first images (None: all).
        bop_method: also write ``OUT/METHOD_DATASET-test.csv`` with this method name (None: not).
        self_check_images, self_check_px: the self-check's images and threshold.
        evaluate_anyway: evaluate every image even when the self-check fails.
        input_size: the network input's side, pixels.
        seed: RANSAC seed; ``device``: where the network runs (None: CUDA when there is one).
    """

    dataset: str
    weights: str | Path
    authors_data: str | Path
    data: str | Path
    split: str = "test"
    targets: str | Path | None = None
    out: str | Path | None = None
    max_images: int | None = None
    bop_method: str | None = None
    self_check_images: int = 5
    self_check_px: float = DEFAULT_SELF_CHECK_PX
    evaluate_anyway: bool = False
    input_size: int = 608
    seed: int = 0
    device: str | None = None


def write_authors_report(setup: AuthorsSetup, say: Callable[[str], None] = print) -> AuthorsRun | None:
    """Evaluate the authors' network as ``setup`` says and write its report; ``say`` prints the progress.

    Returns:
        The run, or None when the self-check failed and ``setup.evaluate_anyway`` is false (the
        other images are then not evaluated).

    Raises:
        FileNotFoundError: the split folder is missing.
        ValueError: ``setup.weights`` is not the authors' network of the dataset.
    """
    spec = AUTHORS_DATASETS[setup.dataset]
    out = Path(setup.out or f"eval-authors-{spec.bop_name}")
    csv_name = None if setup.bop_method is None else results_filename(setup.bop_method, spec.bop_name, "test")
    files = read_authors_files(setup.authors_data, spec)
    split_dir = Path(setup.data) / setup.split
    if not split_dir.is_dir():
        raise FileNotFoundError(
            f"--data {setup.data}: the split folder {split_dir} is missing (unzip BOP's {spec.bop_name} test images "
            f"into ROOT/{setup.split}, or name the split with --split)"
        )
    dataset = BopDataset(
        setup.data,
        setup.split,
        spec.obj_ids,
        symmetric_ids=set(spec.symmetric_ids),
        names=spec.names,
        targets=setup.targets,
    )
    try:
        network = load_authors_checkpoint(setup.weights, spec.num_objects)
    except ValueError as exc:
        raise ValueError(f"--weights is not the authors' {spec.title} network ({spec.weights_name}): {exc}") from None
    objects, alignments = authors_objects(spec, files, dataset.objects)
    rows = [
        (o.name, o.obj_id, a.start, round(a.start_residual * 1000, 3), round(a.residual * 1000, 3))
        for o, a in zip(objects, alignments)
    ]
    out.mkdir(parents=True, exist_ok=True)
    with (out / "alignment.csv").open("w", newline="") as f:
        csv.writer(f).writerows([("object", "obj_id", "start", "start residual mm", "residual mm"), *rows])
    alignment = markdown_table(["object", "obj_id", "start", "start mm", "residual mm"], rows, align="lrlrr")
    large = [f"{name} ({mm} mm)" for name, _, _, _, mm in rows if mm > ALIGNMENT_WARN_MM]

    def report(check: SelfCheck) -> None:
        text = check.report()
        (out / "self_check.md").write_text(text + "\n")
        say(text)
        say(f"\nThe authors' model points against the BOP models ({spec.bop_name}), after alignment:\n{alignment}")
        if large:
            say(f"warning: alignment residual above {ALIGNMENT_WARN_MM:g} mm for {', '.join(large)}")
        if not check.passed and setup.evaluate_anyway:
            say("--no-self-check: evaluating all images anyway.")

    limit = setup.max_images
    samples = dataset if limit is None else Subset(dataset, range(min(limit, len(dataset))))
    try:
        run = evaluate_authors(
            network,
            samples,
            objects,
            input_size=(setup.input_size, setup.input_size),
            device=select_device(setup.device),
            seed=setup.seed,
            check_images=setup.self_check_images,
            check_threshold_px=setup.self_check_px,
            stop_on_failure=not setup.evaluate_anyway,
            on_check=report,
        )
    except SelfCheckFailed:
        return None
    write_report(run.evaluation, out)
    write_paper_table(run.table(), spec, out)
    if csv_name is not None:
        write_bop_results(out / csv_name, run.bop_rows)
    say("")
    say((out / "paper_table.md").read_text())
    network_ms = sum(run.evaluation.network_ms) / max(len(run.evaluation.network_ms), 1)
    say(f"{run.evaluation.images} images, network {network_ms:.1f} ms/image; tables in {out}")
    return run


def write_paper_table(table: ResultsTable, spec: AuthorsDataset, out_dir: str | Path) -> list[Path]:
    """Write ``table`` beside the paper's figures as ``paper_table.csv`` and ``paper_table.md``.

    Columns: object, obj_id, instances, REP-5px and the paper's, ADD-0.1d and the paper's (%);
    rows in class order, then the average over objects; symmetric objects starred in the Markdown.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ours = {row.obj_id: row for row in table.rows}
    rows: list[list[object]] = []
    for k, obj_id in enumerate(spec.obj_ids):
        row = ours.get(obj_id)  # None: the split has no instance of the object
        instances, rep, add = ("", "", "") if row is None else (row.instances, row.rep_5px, row.add_01d)
        rows.append([spec.class_names[k], obj_id, instances, rep, spec.paper_rep_5px[k], add, spec.paper_add_01d[k]])
    average = table.average
    paper_rep, paper_add = spec.paper_average
    rows.append(["Average", "", average.instances, average.rep_5px, paper_rep, average.add_01d, paper_add])
    header = ["object", "obj_id", "instances", "REP-5px", "paper REP-5px", "ADD-0.1d", "paper ADD-0.1d"]
    csv_path, md_path = out / "paper_table.csv", out / "paper_table.md"
    with csv_path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows([[f"{v:.4f}" if isinstance(v, float) else v for v in row] for row in rows])
    shown = [
        [f"{row[0]}*" if row[1] in spec.symmetric_ids else row[0]]
        + [f"{v:.1f}" if isinstance(v, float) else v for v in row[1:]]
        for row in rows
    ]
    title = (
        f"{spec.title} (BOP {spec.bop_name}): the authors' weights on {table.average.instances} instances here, "
        f"beside the paper's figures on its {spec.test_images} test images (%)\n\n"
    )
    md_path.write_text(title + markdown_table(header, shown, align="lrrrrrr"))
    return [csv_path, md_path]

"""Reports: an evaluation written as tables and Markdown, and the sequences that produce them.

One module each, imported from the modules (this ``__init__`` imports nothing):

- :mod:`~e2e_segpose.reports.tables` -- ``write_report``: an :class:`~e2e_segpose.evaluate.Evaluation`
  as per-object and summary tables, timings and keypoint diagnostics; ``write_bop_files``: its
  BOP'19 results files;
- :mod:`~e2e_segpose.reports.checkpoint_eval` -- ``evaluate_trained``: a trained checkpoint
  evaluated with its recipe's input size and keypoint targets; ``evaluate_checkpoint``: checkpoint
  x BOP split -> written report (``segpose eval``);
- :mod:`~e2e_segpose.reports.comparison` -- baseline against fine-tuned checkpoints, with the
  paired comparison of their instances, and the Markdown page of it (``segpose compare``);
- :mod:`~e2e_segpose.reports.demo_report` -- the demo's report folder: both thresholds' tables,
  Fig. 3 rows and its ``README.md`` (``segpose demo``);
- :mod:`~e2e_segpose.reports.authors_report` -- the authors' released network: alignment, self-check,
  tables beside the paper's, BOP'19 rows (``segpose eval-authors``).

The commands parse their arguments and call these; the training a command runs first
(``demo``, ``compare``) stays in the command, since nothing below ``commands`` imports ``train``.
Each module imports only those before it in the order ``tables``, ``checkpoint_eval``,
``comparison``, ``demo_report``, ``authors_report``.
"""

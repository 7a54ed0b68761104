"""Inference fusion: network output -> instances -> 2D-3D correspondences -> RANSAC-EPnP poses.

Three stages, each usable on its own (the end-to-end mode reuses the first two and replaces
the third by the differentiable weighted PnP), one module each:

1. :mod:`~e2e_segpose.fusion.instances` -- ``detect_instances``: the grid's cells clustered
   into object instances (``InstanceCells``);
2. :mod:`~e2e_segpose.fusion.selection` -- ``select_correspondences``: per instance, the
   candidates a strategy (NF, HC, B-n, oracle) chooses (``Correspondences``); ``correspondences``
   runs stages 1 and 2 on a batch;
3. :mod:`~e2e_segpose.fusion.ransac` -- ``ransac_epnp``: seeded ``cv2.solvePnPRansac`` with EPnP
   (``PnPSolution``, ``PoseEstimate``).

Beside them: :mod:`~e2e_segpose.fusion.strategies` (the strategy registry, ``Strategy``,
``parse_strategy``), :mod:`~e2e_segpose.fusion.types` (``FusionConfig`` and the stages' results),
:mod:`~e2e_segpose.fusion.ground_truth` (the oracle's projected and matched ground truth) and
:mod:`~e2e_segpose.fusion.checks` (argument checks). Each module imports only those before it in
the order ``strategies``, ``types``, ``checks``, ``instances``, ``ground_truth``, ``selection``,
``ransac``. This ``__init__`` imports nothing: import from the modules.

The strategy dispatch, ``estimate_poses`` (all stages on a batch, including the ``wpnp``
refinement of :mod:`e2e_segpose.wpnp`), sits above this package in :mod:`e2e_segpose.estimate`.
Keypoint positions are expressed in pixels of the image the poses refer to: normalised network
keypoints are multiplied by ``image_size = (W, H)``, so a network input resized from a
``W x H`` image gives poses for the ``W x H`` image and its camera matrix.
"""

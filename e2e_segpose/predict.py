"""Poses for new images from a trained checkpoint, written as JSON and Fig. 3 rows (PNG)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from e2e_segpose.data.resize import resize_intrinsics
from e2e_segpose.data.tensors import image_to_tensor
from e2e_segpose.estimate import estimate_all, infer
from e2e_segpose.files import atomic_write_bytes
from e2e_segpose.fusion.types import FusionConfig
from e2e_segpose.geometry import check_camera_matrix
from e2e_segpose.model import SegPoseNet, load_checkpoint
from e2e_segpose.model.checkpoint import ObjectRecord
from e2e_segpose.objects import bbox_corners
from e2e_segpose.visualize import TruthOutline, figure_row

__all__ = ["Predictor"]


def _check_image_size(image_size: object) -> tuple[int, int]:
    """``image_size`` as ``(W, H)`` positive integers, or ``ValueError`` naming it."""
    try:
        width, height = image_size  # type: ignore[misc]
        valid = all(int(v) == v and v > 0 for v in (width, height))
    except (TypeError, ValueError):
        valid = False
    if not valid:
        raise ValueError(f"image_size must be (W, H), two positive integers, got {image_size!r}")
    return int(width), int(height)


@dataclass
class Predictor:
    """A checkpoint ready to predict poses on images of one camera.

    Attributes:
        network: the trained ``SegPoseNet`` as :meth:`SegPoseNet.for_inference` gives it (batch norm folded).
        objects: the checkpoint's object records, class ``k`` = ``objects[k - 1]``.
        input_size: network input ``(W, H)``.
        K: ``(3, 3)`` camera of the images.
        image_size: ``(W, H)`` the images must have (the camera's).
        device: where the network runs.
    """

    network: SegPoseNet
    objects: list[ObjectRecord]
    input_size: tuple[int, int]
    K: np.ndarray
    image_size: tuple[int, int]
    device: torch.device

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        K: np.ndarray | None = None,
        image_size: tuple[int, int] | None = None,
        device: str = "cpu",
    ) -> "Predictor":
        """Load ``path``; the camera defaults to the training images' (stored in the checkpoint).

        Args:
            path: one of our checkpoints.
            K: ``(3, 3)`` pinhole camera of the images (:func:`e2e_segpose.geometry.check_camera_matrix`).
            image_size: ``(W, H)`` of the images ``K`` refers to, positive integers.
            device: where the network runs.

        Raises:
            ValueError: ``K`` is not a pinhole camera matrix, ``image_size`` is not two positive
                integers, or only one of them is given.
        """
        checkpoint = load_checkpoint(path, map_location=device)
        if K is None:
            if image_size is not None:
                raise ValueError(
                    "image_size is only used with K; without K the checkpoint's camera and its size are used"
                )
            if checkpoint.camera is None:
                raise ValueError(f"{path} stores no camera: pass one (--camera fx,fy,cx,cy)")
            K, image_size = checkpoint.camera.K, checkpoint.camera.size
        if image_size is None:
            raise ValueError("image_size: give the (W, H) the camera K refers to")
        return cls(
            checkpoint.network.to(device).for_inference(),
            list(checkpoint.objects),
            checkpoint.recipe.data.input_size,
            check_camera_matrix(K, "K"),
            _check_image_size(image_size),
            torch.device(device),
        )

    @property
    def keypoints_3d(self) -> np.ndarray:
        """``(K, N, 3)`` keypoints of the classes, metres."""
        return np.stack([o.keypoints for o in self.objects])

    def check_image(self, image: np.ndarray, name: str = "image") -> None:
        """Raise ``ValueError`` naming ``name`` unless ``image`` is ``(H, W, 3)`` uint8 RGB of the camera's size."""
        if not isinstance(image, np.ndarray):
            hint = " (convert it with .cpu().numpy())" if isinstance(image, torch.Tensor) else ""
            raise ValueError(f"{name} must be a (H, W, 3) uint8 RGB numpy array, got a {type(image).__name__}{hint}")
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"{name} must be a (H, W, 3) uint8 RGB array, got {image.shape} {image.dtype}")
        h, w = image.shape[:2]
        if (w, h) != self.image_size:
            raise ValueError(
                f"{name} is {w}x{h}, but the camera is for {self.image_size[0]}x{self.image_size[1]} images"
            )

    def predict(
        self,
        image: np.ndarray,
        strategy: str = "B-10",
        figure: str | Path | None = None,
        title: str = "",
        ground_truth: Sequence[Sequence[Any]] | None = None,
        config: FusionConfig | None = None,
    ) -> list[dict[str, Any]]:
        """Poses in ``image (H, W, 3)`` uint8 RGB, as JSON-ready dicts (:meth:`predict_timed` without the time)."""
        return self.predict_timed(image, strategy, figure, title, ground_truth, config)[0]

    def predict_timed(
        self,
        image: np.ndarray,
        strategy: str = "B-10",
        figure: str | Path | None = None,
        title: str = "",
        ground_truth: Sequence[Sequence[Any]] | None = None,
        config: FusionConfig | None = None,
    ) -> tuple[list[dict[str, Any]], float]:
        """Poses in ``image (H, W, 3)`` uint8 RGB, as JSON-ready dicts, and the seconds they took
        (the network, the instance detection and the strategy's selection and PnP; the resizing
        and the figure excluded), as a BOP'19 results file times an image.

        The network runs once and the fusion once; with ``figure``, the Fig. 3 row PNG written
        there shows that fusion's instances and selected candidates, and outlines the optional
        ``ground_truth`` poses in green beside the estimates in red.

        Args:
            image: ``(H, W, 3)`` uint8 RGB of the camera's size (``image_size``).
            strategy: the fusion strategy (``"oracle"`` selects with ``ground_truth``, ``"wpnp-oracle"``
                weighs with it).
            figure: where to write the figure (PNG), if anywhere.
            title: the figure's title.
            ground_truth: ``(obj_id, R (3, 3), t (3,))`` or ``(obj_id, R, t, visible)`` per
                instance (:class:`e2e_segpose.visualize.TruthOutline`); hidden ones are dashed.
                ``None``: not known (the oracle strategies then raise); an empty list: an image
                without annotated instances (``oracle`` then poses nothing, ``wpnp-oracle``
                keeps the B-10 poses unrefined).
            config: the fusion's thresholds (default: the authors').

        Raises:
            ValueError: ``image`` is not such an array (the message gives the input's shape), or
                ``oracle`` / ``wpnp-oracle`` without ``ground_truth``.
        """
        import cv2

        self.check_image(image)
        h, w = image.shape[:2]
        small = cv2.resize(image, self.input_size, interpolation=cv2.INTER_LINEAR)
        K_small = resize_intrinsics(self.K, self.input_size[0] / w, self.input_size[1] / h)
        ids = [o.obj_id for o in self.objects]
        truth = [TruthOutline(*item) for item in ground_truth or ()]
        inference = infer(self.network, image_to_tensor(small)[None], self.device)
        output = inference.output
        [scored] = estimate_all(
            output,
            self.keypoints_3d,
            K_small,
            self.input_size,
            [strategy],
            configs=[config],
            obj_ids=ids,
            ground_truth=None if ground_truth is None else [truth],
        )
        [[estimates]] = scored.poses.values()
        [fusion_seconds] = scored.seconds.values()
        seconds = inference.network_ms / 1000.0 + scored.detection_seconds + fusion_seconds
        if figure is not None:
            [[selections]] = scored.selections.values()
            labels = output.seg_logits[0].argmax(0).numpy()
            outlines = {o.obj_id: bbox_corners(o.keypoints) for o in self.objects}
            figure_row(
                small,
                labels,
                len(ids) + 1,
                selections,
                estimates,
                outlines,
                K_small,
                figure,
                ground_truth=truth,
                title=title,
            )
        names = {o.obj_id: o.name for o in self.objects}
        poses = [
            {
                "obj_id": e.obj_id,
                "name": names[e.obj_id],
                "R": e.R.tolist(),
                "t": e.t.tolist(),
                "score": e.score,
                "correspondences": e.num_correspondences,
                "inliers": int(len(e.inliers)),
            }
            for e in estimates
        ]
        return poses, seconds


def write_predictions(predictions: dict[str, Sequence[dict[str, Any]]], path: str | Path) -> None:
    """Write ``{image name: [pose dicts]}`` as indented JSON (atomically)."""
    atomic_write_bytes(path, json.dumps(predictions, indent=2).encode("utf-8"))

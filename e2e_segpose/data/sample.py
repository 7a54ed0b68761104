"""The in-memory form of one annotated image, shared by the BOP reader, the synthetic
generator, the target builder, augmentation and evaluation."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Instance", "Sample"]


@dataclass
class Instance:
    """One annotated object instance in an image.

    Attributes:
        obj_id: object id (BOP ``obj_id``).
        R: ``(3, 3)`` float64 object-to-camera rotation.
        t: ``(3,)`` float64 object-to-camera translation, metres.
        mask_visib: ``(H, W)`` bool mask of the visible (unoccluded) pixels of the instance.
        visib_fract: visible fraction of the projected object (BOP ``visib_fract``), in [0, 1].
    """

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    mask_visib: np.ndarray
    visib_fract: float = 1.0


@dataclass
class Sample:
    """One RGB image with its camera and instances.

    Attributes:
        image: ``(H, W, 3)`` uint8 RGB image.
        K: ``(3, 3)`` float64 camera matrix.
        instances: annotated instances, in the order of the annotation file.
        scene_id: BOP scene id.
        im_id: BOP image id within the scene.
    """

    image: np.ndarray
    K: np.ndarray
    instances: list[Instance] = field(default_factory=list)
    scene_id: int = 0
    im_id: int = 0

    @property
    def size(self) -> tuple[int, int]:
        """Image size ``(W, H)``."""
        return int(self.image.shape[1]), int(self.image.shape[0])

"""Scene sampling for synthetic images: which objects, where, how rotated, how lit.

As the paper (Sec. 4.1): 3 to 8 objects at random image locations, orientations and
distances, so that they occlude each other. Per image (:func:`sample_scene`):

- the number of objects is uniform in ``[min_objects, max_objects]``; without
  ``allow_repeats`` each object appears at most once, so the number is capped at the number
  of distinct objects; with it, objects are drawn with replacement (several cans);
- the first object's box centre goes to a uniform random image location (5% margin), and
  each later one either anywhere too or, with probability ``attach``, next to a random earlier
  object, at an image distance of ``offset`` times the sum of their projected radii (below 1
  they overlap); depths are uniform, rotations uniform on SO(3) (``rotations="uniform"``, the
  paper's random orientations) or tabletop views (``"upright"``, :func:`upright_rotation`); a
  position whose bounding sphere (half the diameter) would cut an earlier object's is redrawn
  (up to 25 times, then kept), so objects overlap in the image but rarely interpenetrate;
- ``occlusion="normal"``: ``attach`` 0.6, ``offset`` 0.5 to 1.3, depth 0.5 to 1.2 m (with
  the embedded objects: mean visible fraction 0.85, 19% of instances 30-70% visible);
  ``"heavy"`` (the held-out test profile): at least 6 objects, all attached, ``offset`` 0.35
  to 0.65 (mean visible fraction 0.65, 29% of instances 30-70% visible, 8% below 10%);
- lighting: ambient 0.25 to 0.6, one directional light of random direction (from the camera
  side), intensity 1.5 to 4.5 and a slight colour tint.

Every draw comes from the ``rng`` passed in, in a fixed order, so a scene is a function of the
generator's state; :mod:`e2e_segpose.synth.generate` renders, composites and writes the scenes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from e2e_segpose.geometry import random_rotation
from e2e_segpose.objects import ObjectModel
from e2e_segpose.synth.render import Lighting, ObjectPose

__all__ = [
    "OCCLUSION_PROFILES",
    "OcclusionProfile",
    "ROTATION_SAMPLERS",
    "UPRIGHT_ELEVATION_DEG",
    "UPRIGHT_ROLL_DEG",
    "upright_rotation",
    "SceneSpec",
    "sample_scene",
    "sample_lighting",
]


@dataclass(frozen=True)
class OcclusionProfile:
    """How objects are placed relative to each other, hence how much they occlude each other.

    Attributes:
        attach: probability that an object (after the first) is placed next to an earlier one
            rather than anywhere in the image.
        offset: ``(lo, hi)`` range of the image distance between an attached object and its
            anchor, in units of the sum of their projected radii (below 1 they overlap).
        depth: ``(near, far)`` range of object distances in metres.
        min_objects: lower bound on the number of objects (on top of ``min_objects``).
    """

    attach: float
    offset: tuple[float, float]
    depth: tuple[float, float]
    min_objects: int = 0


OCCLUSION_PROFILES = {
    "normal": OcclusionProfile(attach=0.6, offset=(0.5, 1.3), depth=(0.5, 1.2)),
    "heavy": OcclusionProfile(attach=1.0, offset=(0.35, 0.65), depth=(0.5, 1.2), min_objects=6),
}


@dataclass(frozen=True)
class SceneSpec:
    """One sampled scene: the objects with their poses and the lighting."""

    objects_and_poses: list[ObjectPose]
    lighting: Lighting


def sample_lighting(rng: np.random.Generator) -> Lighting:
    """Random ambient level, light direction (from the camera side), intensity and tint."""
    direction = np.array([rng.normal(0.0, 0.5), rng.normal(0.0, 0.5), 1.0])
    return Lighting(
        ambient=float(rng.uniform(0.25, 0.6)),
        direction=tuple(float(v) for v in direction / np.linalg.norm(direction)),
        intensity=float(rng.uniform(1.5, 4.5)),
        colour=tuple(float(v) for v in 1.0 - rng.uniform(0.0, 0.2, size=3)),
    )


UPRIGHT_ELEVATION_DEG = (5.0, 80.0)
"""Range of the camera's elevation above the object's xy plane in :func:`upright_rotation`."""

UPRIGHT_ROLL_DEG = 15.0
"""Largest in-plane tilt of the object's z axis away from the image's up direction."""


def upright_rotation(rng: np.random.Generator) -> np.ndarray:
    """Object-to-camera rotation ``(3, 3)`` of a tabletop view (LINEMOD-like viewpoints).

    The object stands on its xy plane (z up, as the embedded objects and most BOP models); the
    camera looks at it from azimuth uniform in [0, 360) degrees and elevation uniform in
    :data:`UPRIGHT_ELEVATION_DEG`, with the object's z axis pointing up in the image up to a roll
    uniform in +-:data:`UPRIGHT_ROLL_DEG`. With roll 0 the object's z axis is
    ``(0, -cos(elevation), -sin(elevation))`` in camera coordinates.
    """
    azimuth = rng.uniform(0.0, 2.0 * np.pi)
    elevation = np.deg2rad(rng.uniform(*UPRIGHT_ELEVATION_DEG))
    roll = np.deg2rad(rng.uniform(-UPRIGHT_ROLL_DEG, UPRIGHT_ROLL_DEG))
    towards_camera = np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    z_cam = -towards_camera  # the optical axis, in object coordinates
    up = np.array([0.0, 0.0, 1.0])
    y_cam = -(up - up.dot(z_cam) * z_cam)
    y_cam /= np.linalg.norm(y_cam)
    x_cam = np.cross(y_cam, z_cam)
    view = np.stack([x_cam, y_cam, z_cam])  # rows: camera axes in object coordinates
    c, s = np.cos(roll), np.sin(roll)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ view


ROTATION_SAMPLERS = {"uniform": random_rotation, "upright": upright_rotation}
"""``rotations=`` of the scene sampling: uniform on SO(3) (the paper) or tabletop views."""


def _box_centre(model: ObjectModel) -> np.ndarray:
    """Centre ``(3,)`` of the model's bounding box, object frame."""
    v = model.mesh.vertices
    return (v.min(axis=0) + v.max(axis=0)) / 2.0


def sample_scene(
    rng: np.random.Generator,
    objects: Sequence[ObjectModel],
    K: np.ndarray,
    width: int,
    height: int,
    *,
    min_objects: int = 3,
    max_objects: int = 8,
    occlusion: str = "normal",
    allow_repeats: bool = False,
    rotations: str = "uniform",
) -> SceneSpec:
    """Draw objects, poses and lighting for one image (see the module docstring).

    An object is never placed nearer than its diameter, so that it lies in front of the camera.
    """
    if occlusion not in OCCLUSION_PROFILES:
        raise ValueError(f"occlusion must be one of {sorted(OCCLUSION_PROFILES)}, got {occlusion!r}")
    if rotations not in ROTATION_SAMPLERS:
        raise ValueError(f"rotations must be one of {sorted(ROTATION_SAMPLERS)}, got {rotations!r}")
    if not objects:
        raise ValueError("objects must not be empty")
    if not 1 <= min_objects <= max_objects:
        raise ValueError(f"need 1 <= min_objects <= max_objects, got {min_objects} and {max_objects}")
    profile = OCCLUSION_PROFILES[occlusion]
    lo = max(min_objects, profile.min_objects)
    count = int(rng.integers(min(lo, max_objects), max_objects + 1))
    if not allow_repeats:
        count = min(count, len(objects))
    chosen = rng.choice(len(objects), size=count, replace=allow_repeats)
    K_inv = np.linalg.inv(K)
    focal = float(np.sqrt(K[0, 0] * K[1, 1]))
    lo_px, hi_px = np.array([0.05 * width, 0.05 * height]), np.array([0.95 * width, 0.95 * height])
    placed: list[tuple[np.ndarray, np.ndarray, float]] = []  # (image centre, camera-frame centre, radius)
    out: list[ObjectPose] = []
    for k in chosen:
        model = objects[int(k)]
        radius = model.diameter / 2.0
        attach = bool(placed) and rng.random() < profile.attach
        for _ in range(25):
            z = max(rng.uniform(*profile.depth), model.diameter)
            if attach:
                anchor_uv, anchor, anchor_radius = placed[int(rng.integers(len(placed)))]
                reach = focal * (radius / z + anchor_radius / anchor[2]) * rng.uniform(*profile.offset)
                angle = rng.uniform(0.0, 2.0 * np.pi)
                uv = np.clip(anchor_uv + reach * np.array([np.cos(angle), np.sin(angle)]), lo_px, hi_px)
            else:
                uv = rng.uniform(lo_px, hi_px)
            position = z * (K_inv @ np.array([uv[0], uv[1], 1.0]))
            if all(np.linalg.norm(position - c) >= radius + r for _, c, r in placed):
                break
        R = ROTATION_SAMPLERS[rotations](rng)
        placed.append((uv, position, radius))
        out.append((model, R, position - R @ _box_centre(model)))
    return SceneSpec(out, sample_lighting(rng))

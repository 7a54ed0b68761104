"""The embedded default objects: six procedural, vertex-coloured meshes made in code.

They stand in for Occluded-LINEMOD when no real dataset is at hand (``make demo`` uses them).
Sizes are of Occluded-LINEMOD's order (diameters 10 to 25 cm); each has its own colour and
shape. ``can`` and ``bowl`` are solids of revolution about their z axis with rotationally
symmetric colouring, so they are flagged symmetric (ADD-S) with that axis; the other four are
asymmetric in shape and colour.

| id | name   | shape                              | symmetric |
|----|--------|------------------------------------|-----------|
| 1  | can    | red cylinder with white bands       | yes       |
| 2  | bowl   | green hemispherical shell           | yes       |
| 3  | carton | box with a different colour per face| no        |
| 4  | drill  | orange body, grey handle and chuck  | no        |
| 5  | duck   | yellow body, head and orange beak   | no        |
| 6  | mug    | blue cup with a side handle         | no        |
"""

from __future__ import annotations

from functools import lru_cache
from typing import Callable

import numpy as np

from e2e_segpose.interrupts import deferred_sigint
from e2e_segpose.objects import DEFAULT_NUM_POINTS, ObjectModel
from e2e_segpose.symmetry import SymmetryAxis

with deferred_sigint():  # trimesh's optional imports catch BaseException: a Ctrl-C there would be lost
    import trimesh

__all__ = ["EMBEDDED_OBJECTS", "embedded_objects"]


def _painted(mesh: trimesh.Trimesh, rgb: tuple[int, int, int]) -> trimesh.Trimesh:
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile([*rgb, 255], (len(mesh.vertices), 1)))
    return mesh


def _banded(
    mesh: trimesh.Trimesh, base: tuple[int, int, int], band: tuple[int, int, int], period: float
) -> trimesh.Trimesh:
    """Colour vertices by height: ``band`` where ``floor(z / period)`` is odd, else ``base``."""
    odd = (np.floor(mesh.vertices[:, 2] / period).astype(int) % 2) == 1
    colours = np.where(odd[:, None], np.array([*band, 255]), np.array([*base, 255]))
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=colours.astype(np.uint8))
    return mesh


def _revolved(profile: np.ndarray, sections: int = 48) -> trimesh.Trimesh:
    """Solid of revolution about z of a ``(n, 2)`` profile of ``(radius, z)`` points."""
    return trimesh.creation.revolve(np.asarray(profile, dtype=np.float64), sections=sections)


def _can() -> trimesh.Trimesh:
    radius, height = 0.033, 0.12
    zs = np.linspace(0.0, height, 25)
    profile = np.concatenate([[[0.0, 0.0]], np.stack([np.full_like(zs, radius), zs], 1), [[0.0, height]]])
    mesh = _revolved(profile)
    mesh.apply_translation([0, 0, -height / 2])
    return _banded(mesh, base=(200, 30, 30), band=(235, 235, 235), period=0.02)


def _bowl() -> trimesh.Trimesh:
    outer, inner, depth = 0.08, 0.074, 0.055
    a = np.linspace(0.0, np.pi / 2, 16)
    outer_arc = np.stack([outer * np.sin(a), depth - depth * np.cos(a)], 1)
    b = a[::-1]
    inner_arc = np.stack([inner * np.sin(b), depth + 0.006 - (depth - 0.002) * np.cos(b)], 1)
    profile = np.concatenate([outer_arc, inner_arc])
    profile[0, 0] = profile[-1, 0] = 0.0
    mesh = _revolved(profile)
    mesh.apply_translation([0, 0, -depth / 2])
    return _banded(mesh, base=(40, 160, 60), band=(230, 210, 60), period=0.012)


def _carton() -> trimesh.Trimesh:
    mesh = trimesh.creation.box((0.14, 0.05, 0.20))
    mesh.unmerge_vertices()
    palette = np.array(
        [[230, 120, 20], [40, 90, 200], [240, 240, 240], [30, 30, 30], [180, 40, 160], [90, 200, 200]],
        dtype=np.uint8,
    )
    face_normal_axis = np.argmax(np.abs(mesh.face_normals), axis=1) * 2 + (mesh.face_normals.max(axis=1) > 0.5)
    face_colours = np.concatenate([palette[face_normal_axis], np.full((len(mesh.faces), 1), 255, np.uint8)], 1)
    vertex_colours = np.repeat(face_colours, 3, axis=0)[np.argsort(mesh.faces.reshape(-1))]
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=vertex_colours)
    return mesh


def _drill() -> trimesh.Trimesh:
    body = _painted(trimesh.creation.box((0.16, 0.05, 0.06)), (240, 130, 20))
    body.apply_translation([0.0, 0.0, 0.05])
    handle = _painted(trimesh.creation.box((0.045, 0.045, 0.12)), (60, 60, 60))
    handle.apply_translation([-0.045, 0.0, -0.035])
    chuck = _painted(trimesh.creation.cylinder(radius=0.012, height=0.05, sections=24), (190, 190, 200))
    chuck.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    chuck.apply_translation([0.105, 0.0, 0.05])
    return trimesh.util.concatenate([body, handle, chuck])


def _duck() -> trimesh.Trimesh:
    body = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    body.apply_scale([0.05, 0.034, 0.032])
    _painted(body, (245, 215, 40))
    head = _painted(trimesh.creation.icosphere(subdivisions=3, radius=0.022), (250, 230, 70))
    head.apply_translation([0.034, 0.0, 0.042])
    beak = _painted(trimesh.creation.cone(radius=0.009, height=0.025, sections=16), (240, 110, 20))
    beak.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    beak.apply_translation([0.052, 0.0, 0.04])
    tail = _painted(trimesh.creation.cone(radius=0.012, height=0.03, sections=16), (200, 170, 30))
    tail.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2 - 0.5, [0, 1, 0]))
    tail.apply_translation([-0.045, 0.0, 0.01])
    return trimesh.util.concatenate([body, head, beak, tail])


def _mug() -> trimesh.Trimesh:
    radius, height = 0.04, 0.095
    zs = np.linspace(0.0, height, 12)
    profile = np.concatenate([[[0.0, 0.0]], np.stack([np.full_like(zs, radius), zs], 1), [[0.0, height]]])
    cup = _revolved(profile)
    cup.apply_translation([0, 0, -height / 2])
    _banded(cup, base=(30, 60, 190), band=(30, 60, 190), period=1.0)
    top = cup.vertices[:, 2] > height / 2 - 0.012
    cup.visual.vertex_colors[top] = [245, 245, 245, 255]
    handle = _painted(trimesh.creation.torus(major_radius=0.026, minor_radius=0.007), (20, 30, 110))
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([radius + 0.012, 0.0, 0.0])
    return trimesh.util.concatenate([cup, handle])


EMBEDDED_OBJECTS: tuple[tuple[int, str, Callable[[], trimesh.Trimesh], bool], ...] = (
    (1, "can", _can, True),
    (2, "bowl", _bowl, True),
    (3, "carton", _carton, False),
    (4, "drill", _drill, False),
    (5, "duck", _duck, False),
    (6, "mug", _mug, False),
)
"""``(obj_id, name, mesh builder, symmetric)`` for each embedded object, in id order."""


_Z_AXIS = SymmetryAxis(direction=np.array([0.0, 0.0, 1.0]), origin=np.zeros(3))
"""The symmetry axis of the solids of revolution (made about z through the origin)."""


@lru_cache(maxsize=4)
def _build(num_points: int) -> tuple[ObjectModel, ...]:
    return tuple(
        ObjectModel.from_mesh(
            build(),
            obj_id,
            name,
            symmetric=symmetric,
            symmetry_axis=_Z_AXIS if symmetric else None,
            num_points=num_points,
        )
        for obj_id, name, build, symmetric in EMBEDDED_OBJECTS
    )


def embedded_objects(num_points: int = DEFAULT_NUM_POINTS) -> list[ObjectModel]:
    """The six embedded objects, in id order (1..6), with ``num_points`` surface points each."""
    if num_points <= 0:
        raise ValueError(f"num_points must be positive, got {num_points}")
    return list(_build(int(num_points)))

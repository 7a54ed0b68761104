"""3D object models: mesh, surface points, keypoints, diameter and symmetry.

An :class:`ObjectModel` is everything the rest of the library needs to know about one object:
the mesh to render (metres, optionally coloured), a fixed set of surface points for the ADD /
REP metrics, the 3D keypoints whose projections the network regresses, the diameter (for
ADD-0.1d) and whether the object is symmetric (ADD-S / symmetric REP).

Keypoints default to the 8 corners of the axis-aligned bounding box, in this order:
corner ``i`` takes ``x = max if i & 4 else min``, ``y = max if i & 2 else min`` and
``z = max if i & 1 else min``, i.e. ``(---), (--+), (-+-), (-++), (+--), (+-+), (++-), (+++)``
(the z coordinate alternates fastest, as in the authors' YCB-Video keypoint file).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from e2e_segpose.interrupts import deferred_sigint
from e2e_segpose.symmetry import Symmetry, SymmetryAxis

with deferred_sigint():  # trimesh's optional imports catch BaseException: a Ctrl-C there would be lost
    import trimesh

__all__ = ["ObjectModel", "bbox_corners", "mesh_diameter", "DEFAULT_NUM_POINTS"]

DEFAULT_NUM_POINTS = 2000
"""Surface points sampled per object for the metrics when none are given."""


def bbox_corners(vertices: np.ndarray) -> np.ndarray:
    """The 8 corners ``(8, 3)`` of the axis-aligned bounding box of ``vertices (V, 3)``.

    Order: bit 2 of the index selects x (0 = min, 1 = max), bit 1 selects y, bit 0 selects z.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise ValueError(f"vertices must have shape (V, 3) with V > 0, got {vertices.shape}")
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    bits = (np.arange(8)[:, None] >> np.array([2, 1, 0])[None, :]) & 1
    return np.where(bits == 1, hi[None, :], lo[None, :])


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices ``(V, 3)`` (computed on the convex hull)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if len(vertices) >= 4:
        try:
            vertices = trimesh.convex.convex_hull(vertices).vertices
        except Exception:  # degenerate (flat) point sets: fall back to all vertices
            pass
    d = vertices[:, None, :] - vertices[None, :, :]
    return float(np.sqrt((d**2).sum(-1)).max())


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """One rigid object.

    Attributes:
        obj_id: stable integer id (BOP ``obj_id``; segmentation class ``k`` is the k-th object
            of the list the network was built for, not the id).
        name: human-readable name.
        mesh: triangle mesh in metres, object frame (colours in ``mesh.visual`` if any).
        points: ``(P, 3)`` float64 surface points in metres used by ADD / REP.
        keypoints: ``(N, 3)`` float64 3D keypoints in metres (default: bbox corners).
        diameter: largest distance between two model points, metres.
        symmetric: whether the metrics treat the object as symmetric (ADD-S).
        symmetry_axis: the axis of a continuous rotational symmetry, if the object has one
            (``None`` otherwise, and always ``None`` when ``symmetric`` is false); training may then
            use canonical poses
            (:func:`e2e_segpose.symmetry.canonical_pose`).
        symmetry: every symmetry training may remove with canonical poses: continuous axes,
            discrete transforms (:class:`~e2e_segpose.symmetry.Symmetry`); built from
            ``symmetry_axis`` when not given, and ``symmetry_axis`` is its first axis. ``None``
            when ``symmetric`` is false.
    """

    obj_id: int
    name: str
    mesh: trimesh.Trimesh = field(repr=False)
    points: np.ndarray = field(repr=False)
    keypoints: np.ndarray = field(repr=False)
    diameter: float
    symmetric: bool = False
    symmetry_axis: SymmetryAxis | None = None
    symmetry: Symmetry | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for name in ("points", "keypoints"):
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
                got = getattr(arr, "shape", type(arr).__name__)
                raise ValueError(f"ObjectModel {self.name!r}: {name} must be an array (P, 3), got {got}")
        if not np.isfinite(self.diameter) or self.diameter <= 0:
            raise ValueError(f"ObjectModel {self.name!r}: diameter must be positive, got {self.diameter}")
        if not self.symmetric:  # a symmetry only means something if symmetric
            object.__setattr__(self, "symmetry_axis", None)
            object.__setattr__(self, "symmetry", None)
        elif self.symmetry_axis is None:
            if self.symmetry is not None and self.symmetry.axes:
                object.__setattr__(self, "symmetry_axis", self.symmetry.axes[0])
        elif self.symmetry is None:
            object.__setattr__(self, "symmetry", Symmetry(axes=(self.symmetry_axis,)))
        elif not self.symmetry.axes or self.symmetry.axes[0] is not self.symmetry_axis:  # a new first axis
            axes = (self.symmetry_axis, *self.symmetry.axes[1:])
            object.__setattr__(self, "symmetry", Symmetry(axes=axes, discrete=self.symmetry.discrete))

    @property
    def num_keypoints(self) -> int:
        """Number N of 3D keypoints."""
        return int(self.keypoints.shape[0])

    @classmethod
    def from_mesh(
        cls,
        mesh: trimesh.Trimesh,
        obj_id: int,
        name: str | None = None,
        *,
        symmetric: bool = False,
        symmetry_axis: SymmetryAxis | None = None,
        symmetry: Symmetry | None = None,
        diameter: float | None = None,
        keypoints: np.ndarray | None = None,
        num_points: int = DEFAULT_NUM_POINTS,
        seed: int = 0,
    ) -> "ObjectModel":
        """Build a model from a mesh already in metres.

        Surface points are sampled area-uniformly with a fixed ``seed``, so the same mesh always
        gives the same points. ``diameter`` defaults to the mesh's vertex diameter and
        ``keypoints (N, 3)`` to :func:`bbox_corners`.
        """
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"object {obj_id}: mesh must be a non-empty trimesh.Trimesh")
        points, _ = trimesh.sample.sample_surface(mesh, num_points, seed=seed)
        kps = bbox_corners(mesh.vertices) if keypoints is None else np.asarray(keypoints, dtype=np.float64)
        return cls(
            obj_id=int(obj_id),
            name=name if name is not None else f"obj_{obj_id:06d}",
            mesh=mesh,
            points=np.asarray(points, dtype=np.float64),
            keypoints=kps,
            diameter=float(diameter) if diameter is not None else mesh_diameter(mesh.vertices),
            symmetric=bool(symmetric),
            symmetry_axis=symmetry_axis,
            symmetry=symmetry,
        )

    @classmethod
    def load(
        cls,
        path: str | Path,
        obj_id: int,
        name: str | None = None,
        *,
        unit_scale: float = 0.001,
        **kwargs,
    ) -> "ObjectModel":
        """Load a PLY/OBJ mesh file; ``unit_scale`` converts file units to metres (BOP: mm -> 0.001).

        Extra keyword arguments (``symmetric``, ``symmetry_axis``, ``symmetry``, ``diameter`` in metres, ``keypoints``,
        ``num_points``, ``seed``) go to :meth:`from_mesh`.

        Raises:
            FileNotFoundError: ``path`` does not exist.
            ValueError: the file is not a readable triangle mesh.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"mesh file not found: {path}")
        try:
            mesh = trimesh.load(path, force="mesh", process=False)
        except Exception as exc:
            raise ValueError(f"cannot read mesh {path}: {exc}") from exc
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"mesh file {path} holds no triangles")
        mesh.apply_scale(unit_scale)
        return cls.from_mesh(mesh, obj_id, name if name is not None else path.stem, **kwargs)

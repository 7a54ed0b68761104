"""Headless rendering of object models: RGB, depth, instance labels and full silhouettes.

:class:`Renderer` wraps pyrender (``pyrender-maintained``) offscreen rendering. The OpenGL
platform is chosen when this module is imported, before PyOpenGL loads: ``$PYOPENGL_PLATFORM``
if set, else EGL (Mesa's software EGL works without a GPU), else OSMesa when only
``libOSMesa`` is installed.

Conventions (``docs/datasets.md``): poses are object-to-camera ``x_cam = R @ X + t`` in metres,
the camera is OpenCV's (x right, y down, z forward) with pixel centres at integer coordinates.
OpenGL puts pixel centres at ``+0.5`` and looks along ``-z`` with y up, so the GL camera gets
``cx + 0.5, cy + 0.5`` and the world frame is the OpenCV camera frame seen through a camera
node rotated by pi about x.

One render makes two passes over the composite scene:

- a lit, 4x multisampled colour pass: ``rgb`` (premultiplied over black) and ``alpha`` (the
  antialiased coverage, to composite onto a background);
- a non-antialiased segmentation pass: ``labels`` (index into the input list, ``-1`` for
  background) and ``depth``, both sampled at pixel centres, so every labelled pixel has the
  depth of the object it names and occlusion is exact.

:meth:`Renderer.silhouettes` gives each object's full (unoccluded, untruncated) silhouette.
Rather than one full-frame pass per object, the objects' silhouette boxes (from the projected
convex hull, 1 px margin) are packed into a small square atlas page (128 to 512 px, a pass
costs about its pixel count; :mod:`e2e_segpose.synth.atlas` lays them out) and rendered in one
segmentation pass; moving an object's image by an integer pixel offset ``(du, dv)`` is the
linear map ``inv(K_atlas) @ K_shifted`` of the camera frame (a shear that keeps depth), applied
in the node's model matrix, and integer offsets leave rasterisation, hence the mask, unchanged.
Given the composite's labels, objects that nothing can occlude and that lie inside the image
are not rendered again at all.

GL contexts are pooled per size for the process's lifetime (see :func:`_offscreen`).
"""

from __future__ import annotations

import atexit
import ctypes.util
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def _select_gl_platform() -> str:
    """Set ``$PYOPENGL_PLATFORM`` (EGL, or OSMesa when only OSMesa is installed) and return it."""
    if not os.environ.get("PYOPENGL_PLATFORM"):
        has_egl = ctypes.util.find_library("EGL") is not None
        has_osmesa = ctypes.util.find_library("OSMesa") is not None
        os.environ["PYOPENGL_PLATFORM"] = "osmesa" if has_osmesa and not has_egl else "egl"
    return os.environ["PYOPENGL_PLATFORM"]


GL_PLATFORM = _select_gl_platform()
"""The PyOpenGL platform this process renders with (``egl`` or ``osmesa``)."""

import pyrender  # noqa: E402  (the platform must be chosen before PyOpenGL is imported)

from e2e_segpose.data.bop_scene import mask_bbox  # noqa: E402
from e2e_segpose.data.checks import check_intrinsics, check_pose  # noqa: E402
from e2e_segpose.geometry import intrinsics_matrix, pose_matrix, project, transform_points  # noqa: E402
from e2e_segpose.interrupts import deferred_sigint  # noqa: E402
from e2e_segpose.objects import ObjectModel  # noqa: E402
from e2e_segpose.synth.atlas import Placement, Tile, atlas_pages, page_size  # noqa: E402

with deferred_sigint():  # trimesh's optional imports catch BaseException: a Ctrl-C there would be lost
    import trimesh

__all__ = ["GL_PLATFORM", "Lighting", "Rendering", "Silhouette", "Renderer", "ObjectPose"]

ObjectPose = tuple[ObjectModel, np.ndarray, np.ndarray]
"""``(model, R (3, 3), t (3,))``: one object placed in the camera frame."""

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
"""Pose of the OpenGL camera in the OpenCV camera frame (a rotation by pi about x)."""

_MAX_INSTANCES = 65535
"""Segmentation colours encode ``index + 1`` in 16 bits (red = low byte, green = high byte)."""


@dataclass(frozen=True)
class Lighting:
    """Scene lighting: white ambient light plus one directional light.

    Attributes:
        ambient: ambient intensity (0 = none).
        direction: ``(3,)`` direction the light travels, in the OpenCV camera frame (the default
            comes from the upper left, slightly from the camera side).
        intensity: directional light intensity (pyrender units).
        colour: ``(3,)`` RGB colour of the directional light in [0, 1].
    """

    ambient: float = 0.45
    direction: tuple[float, float, float] = (0.35, 0.45, 1.0)
    intensity: float = 3.0
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass
class Rendering:
    """The output of :meth:`Renderer.render` for ``H x W`` images.

    Attributes:
        rgb: ``(H, W, 3)`` uint8 colour, premultiplied by ``alpha`` over a black background.
        alpha: ``(H, W)`` float32 antialiased coverage in [0, 1].
        depth: ``(H, W)`` float32 camera-frame z in metres at pixel centres, 0 where empty.
        labels: ``(H, W)`` int32 index into the rendered list of the object seen at each pixel
            centre, ``-1`` for background.
    """

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    labels: np.ndarray

    def composite(self, background: np.ndarray) -> np.ndarray:
        """Blend the render over ``background (H, W, 3)`` uint8; returns ``(H, W, 3)`` uint8."""
        if background.shape != self.rgb.shape or background.dtype != np.uint8:
            raise ValueError(f"background must be uint8 {self.rgb.shape}, got {background.dtype} {background.shape}")
        out = background.copy()
        x, y, w, h = mask_bbox(self.alpha > 0)
        if w > 0:  # blend only the box the objects cover
            region = (slice(y, y + h), slice(x, x + w))
            keep = 1.0 - self.alpha[region][..., None]
            out[region] = np.clip(self.rgb[region] + background[region] * keep + 0.5, 0, 255).astype(np.uint8)
        return out


@dataclass(frozen=True)
class Silhouette:
    """The full silhouette of one object, as a box of the image plane that may leave the image.

    Attributes:
        x0: image column of ``mask[:, 0]`` (may be negative or beyond the image).
        y0: image row of ``mask[0, :]``.
        mask: ``(h, w)`` bool, the pixels whose centres the object covers.
    """

    x0: int
    y0: int
    mask: np.ndarray

    @property
    def area(self) -> int:
        """Number of pixels of the whole silhouette, inside the image or not."""
        return int(np.count_nonzero(self.mask))

    def bbox(self) -> tuple[int, int, int, int]:
        """BOP box ``(x, y, width, height)`` of the silhouette pixels; ``(-1, -1, -1, -1)`` if empty."""
        return mask_bbox(self.mask, self.x0, self.y0)

    def in_image(self, width: int, height: int) -> np.ndarray:
        """The part inside a ``width x height`` image, as an ``(height, width)`` bool mask."""
        full = np.zeros((height, width), dtype=bool)
        src, dst = self._overlap(width, height)
        if src is not None:
            full[dst] = self.mask[src]
        return full

    def count_in_image(self, width: int, height: int) -> int:
        """Number of silhouette pixels inside a ``width x height`` image."""
        src, _ = self._overlap(width, height)
        return 0 if src is None else int(np.count_nonzero(self.mask[src]))

    def _overlap(self, width: int, height: int) -> tuple[tuple[slice, slice] | None, tuple[slice, slice] | None]:
        """Slices of ``mask`` and of the image where they overlap (``None`` if they do not)."""
        h, w = self.mask.shape
        xa, ya = max(self.x0, 0), max(self.y0, 0)
        xb, yb = min(self.x0 + w, width), min(self.y0 + h, height)
        if xa >= xb or ya >= yb:
            return None, None
        src = (slice(ya - self.y0, yb - self.y0), slice(xa - self.x0, xb - self.x0))
        return src, (slice(ya, yb), slice(xa, xb))


def _check_poses(objects_and_poses: Sequence[ObjectPose]) -> list[tuple[ObjectModel, np.ndarray]]:
    """Validate ``(model, R, t)`` items; return ``(model, T (4, 4))`` pairs."""
    if len(objects_and_poses) > _MAX_INSTANCES:
        raise ValueError(
            f"objects_and_poses: at most {_MAX_INSTANCES} objects per render, got {len(objects_and_poses)}"
        )
    out = []
    for i, item in enumerate(objects_and_poses):
        if len(item) != 3 or not isinstance(item[0], ObjectModel):
            raise ValueError(f"objects_and_poses[{i}] must be (ObjectModel, R (3, 3), t (3,))")
        model, R, t = item
        out.append((model, pose_matrix(*check_pose(R, t, f"objects_and_poses[{i}]"))))
    return out


def _seg_colour(index: int) -> tuple[int, int, int]:
    """Segmentation colour of list ``index``: ``index + 1`` in 16 bits over red and green."""
    code = index + 1
    return (code & 255, code >> 8, 0)


def _decode_labels(seg: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8 segmentation colours -> ``(H, W)`` int32 indices, ``-1`` for background."""
    return (seg[..., 0].astype(np.int32) | (seg[..., 1].astype(np.int32) << 8)) - 1


def _light_pose(direction: Sequence[float]) -> np.ndarray:
    """Pose ``(4, 4)`` of a pyrender directional light whose ``-z`` axis is ``direction``."""
    d = np.asarray(direction, dtype=np.float64)
    norm = np.linalg.norm(d)
    if d.shape != (3,) or not np.isfinite(norm) or norm == 0:
        raise ValueError(f"lighting.direction must be a non-zero (3,) vector, got {direction}")
    z = -d / norm
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return T


def _to_pyrender(mesh: trimesh.Trimesh, double_sided: bool) -> pyrender.Mesh:
    """A pyrender mesh of ``mesh``, drawn opaque; back faces are culled unless ``double_sided``."""
    out = pyrender.Mesh.from_trimesh(mesh)
    for primitive in out.primitives:
        primitive.material.alphaMode = "OPAQUE"
        primitive.material.doubleSided = double_sided
    return out


_CONTEXTS: dict[tuple[int, int], pyrender.OffscreenRenderer] = {}

_MAX_CACHED_MESHES = 64
"""Models whose meshes a stage keeps uploaded (least recently used ones are dropped)."""


def _offscreen(width: int, height: int) -> pyrender.OffscreenRenderer:
    """The process's offscreen GL context of one size, created on first use and never deleted.

    pyrender's EGL contexts share one EGL display and deleting any context terminates it,
    breaking every other context of the process; so contexts are pooled per size and live as
    long as the process. Renderers of the same size share one.
    """
    key = (int(width), int(height))
    if key not in _CONTEXTS:
        try:
            _CONTEXTS[key] = pyrender.OffscreenRenderer(*key)
        except Exception as exc:  # no usable EGL / OSMesa: say how to fix it
            raise RuntimeError(
                f"cannot create a {GL_PLATFORM} OpenGL context for headless rendering ({exc}); install Mesa's "
                "EGL (libegl1, libgl1) or set PYOPENGL_PLATFORM=osmesa with libosmesa6 installed"
            ) from exc
    return _CONTEXTS[key]


@atexit.register
def _release_contexts() -> None:
    """Free the pooled contexts while the interpreter is whole.

    Otherwise pyrender's finalisers run during interpreter teardown, when PyOpenGL can no longer
    import what it needs and prints errors. Deleting one context terminates the shared EGL
    display, so the later deletes may fail: the process is ending, its contexts go with it.
    """
    for renderer in _CONTEXTS.values():
        try:
            renderer.delete()
        except Exception:
            pass
        renderer.delete = lambda: None  # type: ignore[method-assign]  # its finaliser calls delete() again
    _CONTEXTS.clear()


class _Stage:
    """A scene rendered by the pooled GL context of one size, with a per-object mesh cache.

    Each cached model (up to :data:`_MAX_CACHED_MESHES`) keeps a resident node in the scene, so
    its GPU buffers stay uploaded (pyrender frees the buffers of meshes that leave the rendered
    scene); models not used by the current render are hidden with ``Mesh.is_visible``.
    Repeated instances of a model get extra nodes for the duration of one render.
    """

    def __init__(self, width: int, height: int, znear: float, zfar: float, double_sided: bool) -> None:
        self.renderer = _offscreen(width, height)
        self.width, self.height = width, height
        self.scene = pyrender.Scene(bg_color=(0.0, 0.0, 0.0, 0.0), ambient_light=(0.0, 0.0, 0.0))
        self.camera = pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=znear, zfar=zfar)
        self.scene.add(self.camera, pose=_GL_FROM_CV)
        self.light = pyrender.DirectionalLight()
        self.light_node = self.scene.add(self.light, pose=np.eye(4))
        self._resident: dict[ObjectModel, pyrender.Node] = {}
        self._double_sided = double_sided

    def set_camera(self, fx: float, fy: float, cx: float, cy: float) -> None:
        """Set the GL camera from OpenCV intrinsics (pixel centres at integers)."""
        self.camera.fx, self.camera.fy = fx, fy
        self.camera.cx, self.camera.cy = cx + 0.5, cy + 0.5

    def place(self, models: Sequence[ObjectModel], matrices: Sequence[np.ndarray]) -> list[pyrender.Node]:
        """Show exactly ``models`` with node matrices ``(4, 4)``; returns their nodes, in order.

        Call :meth:`release` with the result after rendering.
        """
        used = set(models)
        for model in used:  # most recently used last; add the new ones
            node = self._resident.pop(model, None)
            self._resident[model] = (
                node if node is not None else self.scene.add(_to_pyrender(model.mesh, self._double_sided))
            )
        while len(self._resident) > max(_MAX_CACHED_MESHES, len(used)):
            self.scene.remove_node(self._resident.pop(next(iter(self._resident))))
        for model, node in self._resident.items():
            node.mesh.is_visible = model in used
        nodes, seen = [], set()
        for model, matrix in zip(models, matrices):
            if model in seen:
                node = self.scene.add(self._resident[model].mesh, pose=matrix)
            else:
                node = self._resident[model]
                node.matrix = matrix
                seen.add(model)
            nodes.append(node)
        return nodes

    def release(self, nodes: Sequence[pyrender.Node]) -> None:
        """Remove the extra (repeated-instance) nodes that :meth:`place` added."""
        resident = {id(n) for n in self._resident.values()}
        for node in nodes:
            if id(node) not in resident:
                self.scene.remove_node(node)

    def segment(self, nodes: Sequence[pyrender.Node]) -> tuple[np.ndarray, np.ndarray]:
        """Non-antialiased pass: labels ``(H, W)`` int32 (index into ``nodes``) and depth ``(H, W)``."""
        seg_map = {node: _seg_colour(i) for i, node in enumerate(nodes)}
        seg, depth = self.renderer.render(self.scene, flags=pyrender.RenderFlags.SEG, seg_node_map=seg_map)
        return _decode_labels(seg), depth

    def shade(self, lighting: Lighting) -> np.ndarray:
        """Lit, multisampled pass: ``(H, W, 4)`` uint8 RGBA (premultiplied colour, coverage)."""
        self.scene.ambient_light = np.full(3, float(lighting.ambient))
        self.light.color = np.asarray(lighting.colour, dtype=np.float64)
        self.light.intensity = float(lighting.intensity)
        self.light_node.matrix = _light_pose(lighting.direction)
        rgba, _ = self.renderer.render(self.scene, flags=pyrender.RenderFlags.RGBA)
        return rgba

    def clear(self) -> None:
        """Drop the cached meshes (their GPU buffers go with the context's next render)."""
        for node in self._resident.values():
            self.scene.remove_node(node)
        self._resident.clear()


def _shear(K_target: np.ndarray, K_gl: np.ndarray) -> np.ndarray:
    """``(4, 4)`` camera-frame map that makes a camera with ``K_gl`` image points as ``K_target`` would.

    ``K_gl @ M == K_target`` for the 3x3 block ``M = inv(K_gl) @ K_target``; it leaves z alone.
    """
    M = np.eye(4)
    M[:3, :3] = np.linalg.solve(K_gl, K_target)
    return M


@dataclass(frozen=True)
class _Footprint:
    """An object's silhouette box ``[x0, x0 + w) x [y0, y0 + h)`` and its depth range (metres)."""

    x0: int
    y0: int
    w: int
    h: int
    zmin: float
    zmax: float


def _boxes_overlap(a: _Footprint, b: _Footprint) -> bool:
    return b.x0 < a.x0 + a.w and a.x0 < b.x0 + b.w and b.y0 < a.y0 + a.h and a.y0 < b.y0 + b.h


class Renderer:
    """Offscreen renderer of ``width x height`` images (reuse one: contexts and meshes are cached).

    Args:
        width, height: image size in pixels.
        znear, zfar: clipping planes in metres.
        atlas_size: fixed ``(width, height)`` of the pages that full silhouettes are packed
            into (default: the smallest square page of 128 to 512 px that holds them all).
        double_sided: draw back faces too, for open meshes (slower: the software rasteriser
            shades both sides); closed meshes look the same either way.
    """

    def __init__(
        self,
        width: int,
        height: int,
        *,
        znear: float = 0.01,
        zfar: float = 100.0,
        atlas_size: tuple[int, int] | None = None,
        double_sided: bool = False,
    ) -> None:
        if int(width) != width or int(height) != height or width < 1 or height < 1:
            raise ValueError(f"width and height must be positive integers, got {width} x {height}")
        if not 0 < znear < zfar:
            raise ValueError(f"need 0 < znear < zfar, got znear={znear}, zfar={zfar}")
        self.width, self.height = int(width), int(height)
        self.znear, self.zfar = float(znear), float(zfar)
        if atlas_size is not None and (len(atlas_size) != 2 or min(atlas_size) < 8):
            raise ValueError(f"atlas_size must be (width, height) of at least 8 x 8, got {atlas_size}")
        self.atlas_size = None if atlas_size is None else (int(atlas_size[0]), int(atlas_size[1]))
        self.double_sided = bool(double_sided)
        self._main = _Stage(self.width, self.height, self.znear, self.zfar, self.double_sided)
        self._atlas: dict[tuple[int, int], _Stage] = {}
        self._hulls: dict[ObjectModel, np.ndarray] = {}

    def render(
        self, objects_and_poses: Sequence[ObjectPose], K: np.ndarray, lighting: Lighting | None = None
    ) -> Rendering:
        """Render objects ``[(model, R (3, 3), t (3,)), ...]`` seen by camera ``K (3, 3)``.

        Returns:
            A :class:`Rendering`; ``labels`` index ``objects_and_poses``.
        """
        K = check_intrinsics(K)
        items = _check_poses(objects_and_poses)
        stage = self._main
        K_gl = intrinsics_matrix(K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        stage.set_camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        skew = _shear(K, K_gl)
        nodes = stage.place([m for m, _ in items], [skew @ T for _, T in items])
        try:
            rgba = stage.shade(lighting if lighting is not None else Lighting())
            labels, depth = stage.segment(nodes)
        finally:
            stage.release(nodes)
        alpha = rgba[..., 3].astype(np.float32) * np.float32(1.0 / 255.0)
        rgb = np.ascontiguousarray(rgba[..., :3])
        return Rendering(rgb=rgb, alpha=alpha, depth=np.ascontiguousarray(depth), labels=labels)

    def silhouettes(
        self, objects_and_poses: Sequence[ObjectPose], K: np.ndarray, labels: np.ndarray | None = None
    ) -> list[Silhouette]:
        """Each object's full silhouette, alone (no occlusion) and not clipped to the image.

        Args:
            objects_and_poses: ``[(model, R (3, 3), t (3,)), ...]``.
            K: ``(3, 3)`` camera matrix.
            labels: optional ``(H, W)`` labels of :meth:`render` for the same list and camera;
                an object inside the image that no other object occludes (no pixel of its box
                shows an object reaching nearer) then takes its silhouette from ``labels``
                instead of being rendered again (same result).

        Raises:
            ValueError: bad input, or an object not entirely in front of the camera (beyond
                ``znear``), whose silhouette would be unbounded.
        """
        K = check_intrinsics(K)
        items = _check_poses(objects_and_poses)
        prints = [self._footprint(i, model, T, K) for i, (model, T) in enumerate(items)]
        masks = [np.zeros((fp.h, fp.w), dtype=bool) for fp in prints]
        todo = list(range(len(items)))
        if labels is not None:
            if labels.shape != (self.height, self.width):
                raise ValueError(f"labels must have shape {(self.height, self.width)}, got {labels.shape}")
            free = [i for i in todo if self._unoccludable(i, prints, labels)]
            for i in free:
                fp = prints[i]
                masks[i] = labels[fp.y0 : fp.y0 + fp.h, fp.x0 : fp.x0 + fp.w] == i
            todo = [i for i in todo if i not in free]
        tiles = [Tile(i, prints[i].x0, prints[i].y0, prints[i].w, prints[i].h) for i in todo]
        for page in atlas_pages(tiles, self.atlas_size):
            page_labels = self._render_page(page, items, K)
            for k, (tile, ax, ay) in enumerate(page):
                fp = prints[tile.index]
                dst = masks[tile.index][
                    tile.y0 - fp.y0 : tile.y0 - fp.y0 + tile.h, tile.x0 - fp.x0 : tile.x0 - fp.x0 + tile.w
                ]
                dst |= page_labels[ay : ay + tile.h, ax : ax + tile.w] == k
        return [Silhouette(x0=fp.x0, y0=fp.y0, mask=m) for fp, m in zip(prints, masks)]

    def _unoccludable(self, i: int, prints: list[_Footprint], labels: np.ndarray) -> bool:
        """Whether object ``i``'s full silhouette is its labelled pixels.

        True when its box lies inside the image and no pixel of the box is labelled with an
        object that reaches nearer than ``i``'s farthest point: any pixel of ``i`` hidden by
        another object is inside ``i``'s box and labelled with that (nearer) object.
        """
        a = prints[i]
        if a.x0 < 0 or a.y0 < 0 or a.x0 + a.w > self.width or a.y0 + a.h > self.height:
            return False
        nearer = [j for j, b in enumerate(prints) if j != i and b.zmin < a.zmax and _boxes_overlap(a, b)]
        return not nearer or not np.isin(labels[a.y0 : a.y0 + a.h, a.x0 : a.x0 + a.w], nearer).any()

    def _footprint(self, index: int, model: ObjectModel, T: np.ndarray, K: np.ndarray) -> _Footprint:
        """Image box holding every pixel the object can cover (1 px margin) and its depth range."""
        hull = self._hull(model)
        cam = transform_points(T[:3, :3], T[:3, 3], hull)
        if cam[:, 2].min() <= self.znear:
            raise ValueError(
                f"objects_and_poses[{index}] (obj_id {model.obj_id}) is not entirely in front of the camera "
                f"(nearest z {cam[:, 2].min():.4f} m <= znear {self.znear} m)"
            )
        uv = project(cam, K)
        lo = np.floor(uv.min(axis=0)).astype(int) - 1
        hi = np.ceil(uv.max(axis=0)).astype(int) + 1
        return _Footprint(
            int(lo[0]),
            int(lo[1]),
            int(hi[0] - lo[0] + 1),
            int(hi[1] - lo[1] + 1),
            float(cam[:, 2].min()),
            float(cam[:, 2].max()),
        )

    def _hull(self, model: ObjectModel) -> np.ndarray:
        """Convex hull vertices ``(V, 3)`` of a model (its projection bounds the silhouette)."""
        if model not in self._hulls:
            try:
                self._hulls[model] = np.asarray(trimesh.convex.convex_hull(model.mesh.vertices).vertices)
            except Exception:  # flat or degenerate meshes: all vertices bound it as well
                self._hulls[model] = np.asarray(model.mesh.vertices, dtype=np.float64)
        return self._hulls[model]

    def _render_page(
        self, page: list[Placement], items: list[tuple[ObjectModel, np.ndarray]], K: np.ndarray
    ) -> np.ndarray:
        """One atlas segmentation pass on the smallest page holding ``page``; labels index ``page``."""
        size = page_size(page, self.atlas_size)
        if size not in self._atlas:
            self._atlas[size] = _Stage(*size, self.znear, self.zfar, self.double_sided)
        stage = self._atlas[size]
        fx, fy = K[0, 0], K[1, 1]
        K_gl = intrinsics_matrix(fx, fy, 0.0, 0.0)
        stage.set_camera(fx, fy, 0.0, 0.0)
        matrices = []
        for tile, ax, ay in page:
            K_shift = K.copy()
            K_shift[0, 2] += ax - tile.x0
            K_shift[1, 2] += ay - tile.y0
            matrices.append(_shear(K_shift, K_gl) @ items[tile.index][1])
        nodes = stage.place([items[tile.index][0] for tile, _, _ in page], matrices)
        try:
            labels, _ = stage.segment(nodes)
        finally:
            stage.release(nodes)
        return labels

    def close(self) -> None:
        """Drop the cached meshes; the renderer stays usable (GL contexts are pooled per process)."""
        for stage in (self._main, *self._atlas.values()):
            stage.clear()
        self._hulls.clear()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

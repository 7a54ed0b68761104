"""Renderer: pixel convention against geometry.project, exact labels, depth ordering, silhouettes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from e2e_segpose.geometry import intrinsics_matrix, project_points, random_rotation
from e2e_segpose.objects import ObjectModel
from e2e_segpose.synth.render import Renderer

W, H = 128, 96


def _box(extents, colour=(200, 40, 40), obj_id: int = 1) -> ObjectModel:
    mesh = trimesh.creation.box(extents)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile([*colour, 255], (len(mesh.vertices), 1)))
    return ObjectModel.from_mesh(mesh, obj_id, num_points=50)


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(W, H)


K_PLAIN = intrinsics_matrix(150.0, 140.0, 61.3, 45.8)
K_SKEW = np.array([[150.0, 12.0, 60.7], [0.0, 140.0, 47.2], [0.0, 0.0, 1.0]])


def _inside_quad(quad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every pixel centre: inside the convex polygon ``quad (P, 2)``, and clear of its edges."""
    hull = cv2.convexHull(quad.astype(np.float32)).reshape(-1, 2)
    ys, xs = np.mgrid[0:H, 0:W]
    centres = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    a, b = hull, np.roll(hull, -1, axis=0)
    edge = b - a
    # signed distance of each centre to each edge line (positive inside for this orientation)
    cross = edge[None, :, 0] * (centres[:, None, 1] - a[None, :, 1]) - edge[None, :, 1] * (
        centres[:, None, 0] - a[None, :, 0]
    )
    dist = cross / np.linalg.norm(edge, axis=1)[None, :]
    dist *= np.sign(np.sum(dist, axis=1, keepdims=True).mean())  # orientation-free
    inside = (dist > 0).all(axis=1).reshape(H, W)
    clear = (np.abs(dist) > 1e-3).all(axis=1).reshape(H, W)
    return inside, clear


@pytest.mark.parametrize("K", [K_PLAIN, K_SKEW], ids=["plain", "skew"])
def test_labels_are_the_pixel_centres_inside_the_projection(renderer, K, rng):
    box = _box((0.05, 0.03, 0.04))
    for _ in range(3):
        R = random_rotation(rng)
        t = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.35, 0.5)])
        out = renderer.render([(box, R, t)], K)
        corners = project_points(box.keypoints, K, R, t)
        inside, clear = _inside_quad(corners)  # a box projects to the convex hull of its corners
        assert inside.sum() > 200
        np.testing.assert_array_equal((out.labels == 0)[clear], inside[clear])
        assert set(np.unique(out.labels)) == {-1, 0}


def test_a_projected_point_lands_where_geometry_projects_it(renderer, rng):
    """The coverage-weighted centre of a 4 mm cube matches project_points of its centre."""
    cube = _box((0.004, 0.004, 0.004))
    for _ in range(6):
        R = random_rotation(rng)
        t = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06), rng.uniform(0.25, 0.4)])
        out = renderer.render([(cube, R, t)], K_PLAIN)
        ys, xs = np.mgrid[0:H, 0:W]
        weight = out.alpha.astype(np.float64)
        centroid = np.array([(weight * xs).sum(), (weight * ys).sum()]) / weight.sum()
        expected = project_points(np.zeros((1, 3)), K_PLAIN, R, t)[0]
        assert np.linalg.norm(centroid - expected) < 0.25


def test_depth_of_a_fronto_parallel_face_is_its_distance(renderer):
    plate = _box((0.15, 0.12, 0.002))  # its front face is the plane z = 0.42 - 0.001
    out = renderer.render([(plate, np.eye(3), np.array([0.01, -0.005, 0.42]))], K_PLAIN)
    inside = out.labels == 0
    assert inside.sum() > 1500
    np.testing.assert_allclose(out.depth[inside], 0.419, atol=2e-5)
    assert (out.depth[~inside] == 0).all()


def test_labels_follow_per_object_depth(renderer):
    """Two plates crossing like an X seen from above: each pixel is labelled by the nearer one."""
    a = _box((0.1, 0.06, 0.002), (220, 30, 30), obj_id=1)
    b = _box((0.1, 0.05, 0.002), (30, 30, 220), obj_id=2)
    scene = [
        (a, cv2.Rodrigues(np.array([0.0, 0.5, 0.0]))[0], np.array([0.0, 0.0, 0.4])),
        (b, cv2.Rodrigues(np.array([0.0, -0.5, 0.0]))[0], np.array([0.003, 0.01, 0.4])),
    ]
    both = renderer.render(scene, K_PLAIN)
    da, db = (np.where(r.labels == 0, r.depth, np.inf) for r in (renderer.render([item], K_PLAIN) for item in scene))
    overlap = np.isfinite(da) & np.isfinite(db)
    decided = overlap & (np.abs(np.where(overlap, da, 0.0) - np.where(overlap, db, 0.0)) > 1e-4)
    assert (decided & (da < db)).sum() > 100 and (decided & (db < da)).sum() > 100
    np.testing.assert_array_equal(both.labels[decided], np.where(da < db, 0, 1)[decided])
    np.testing.assert_allclose(both.depth[decided], np.minimum(da, db)[decided], atol=1e-5)
    np.testing.assert_array_equal(both.labels >= 0, np.isfinite(da) | np.isfinite(db))


def test_colour_alpha_and_compositing(renderer):
    box = _box((0.05, 0.05, 0.05), (230, 20, 20))
    out = renderer.render([(box, random_rotation(np.random.default_rng(3)), np.array([0.0, 0.0, 0.4]))], K_PLAIN)
    inside = cv2.erode((out.labels == 0).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    outside = cv2.dilate((out.labels == 0).astype(np.uint8), np.ones((5, 5), np.uint8)) == 0
    assert (out.alpha[inside] == 1).all() and (out.alpha[outside] == 0).all()
    red = out.rgb[inside].astype(int)
    assert (red[:, 0] > red[:, 1] + 40).all() and (red[:, 0] > red[:, 2] + 40).all()
    background = np.full((H, W, 3), 90, np.uint8)
    image = out.composite(background)
    np.testing.assert_array_equal(image[outside], background[outside])
    np.testing.assert_array_equal(image[inside], out.rgb[inside])
    with pytest.raises(ValueError, match="background"):
        out.composite(np.zeros((H, W), np.uint8))


def _scene(rng, objects, count):
    return [
        (
            objects[i % len(objects)],
            random_rotation(rng),
            np.array([rng.uniform(-0.09, 0.09), rng.uniform(-0.06, 0.06), rng.uniform(0.35, 0.6)]),
        )
        for i in range(count)
    ]


@pytest.mark.parametrize("atlas_size", [None, (24, 20)], ids=["adaptive", "tiled"])
def test_silhouettes_equal_single_object_renders(renderer, objects, rng, atlas_size):
    """Atlas silhouettes (including cut into tiles) are the objects' lone renders, pixel for pixel."""
    r = renderer if atlas_size is None else Renderer(W, H, atlas_size=atlas_size)
    scene = _scene(rng, objects, 5)
    scene.append((objects[0], np.eye(3), np.array([0.13, 0.0, 0.4])))  # cut by the right border
    composite = r.render(scene, K_PLAIN)
    fast = r.silhouettes(scene, K_PLAIN, composite.labels)
    plain = r.silhouettes(scene, K_PLAIN)
    for i, item in enumerate(scene):
        alone = r.render([item], K_PLAIN).labels == 0
        np.testing.assert_array_equal(plain[i].in_image(W, H), alone)
        np.testing.assert_array_equal(fast[i].in_image(W, H), alone)
        assert fast[i].area == plain[i].area >= alone.sum()
        assert plain[i].count_in_image(W, H) == alone.sum()
        visible = composite.labels == i
        assert not (visible & ~alone).any()  # visible pixels are part of the full silhouette
    assert plain[-1].area > plain[-1].count_in_image(W, H) > 0  # the cut object extends outside
    x, y, w, h = plain[-1].bbox()
    assert x + w > W


def test_repeated_instances_of_one_model(renderer):
    box = _box((0.03, 0.03, 0.03))
    scene = [(box, np.eye(3), np.array([-0.04, 0.0, 0.4])), (box, np.eye(3), np.array([0.04, 0.0, 0.4]))]
    out = renderer.render(scene, K_PLAIN)
    sil = renderer.silhouettes(scene, K_PLAIN)
    for i, item in enumerate(scene):
        alone = renderer.render([item], K_PLAIN).labels == 0
        assert alone.sum() > 50
        np.testing.assert_array_equal(out.labels == i, alone)
        np.testing.assert_array_equal(sil[i].in_image(W, H), alone)


def test_bad_input_is_rejected_with_names(renderer):
    box = _box((0.03, 0.03, 0.03))
    good = (box, np.eye(3), np.array([0.0, 0.0, 0.4]))
    with pytest.raises(ValueError, match="K"):
        renderer.render([good], np.eye(2))
    with pytest.raises(ValueError, match="K"):
        renderer.render([good], np.array([[100.0, 0, 50], [0, 100, 40], [0, 1, 1]]))
    with pytest.raises(ValueError, match=r"objects_and_poses\[1\]"):
        renderer.render([good, (box, np.eye(3), np.zeros(4))], K_PLAIN)
    with pytest.raises(ValueError, match=r"objects_and_poses\[0\]"):
        renderer.render([("box", np.eye(3), np.zeros(3))], K_PLAIN)
    with pytest.raises(ValueError, match="in front of the camera"):
        renderer.silhouettes([(box, np.eye(3), np.array([0.0, 0.0, 0.005]))], K_PLAIN)
    with pytest.raises(ValueError, match="width and height"):
        Renderer(0, 10)

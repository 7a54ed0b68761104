"""Canonical poses of continuously symmetric objects: same image, keypoints fixed by the image."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from e2e_segpose.data.sample import Instance, Sample
from e2e_segpose.data.targets import make_grid_targets
from e2e_segpose.evaluate import oracle_truth
from e2e_segpose.geometry import project, transform_points
from e2e_segpose.symmetry import Symmetry, SymmetryAxis, canonical_pose, canonical_poses, canonical_symmetric_pose
from e2e_segpose.synth.embedded import embedded_objects


@pytest.fixture
def axis() -> SymmetryAxis:
    rng = np.random.default_rng(3)
    return SymmetryAxis(direction=rng.normal(size=3), origin=rng.normal(size=3) * 0.05)


def _poses(count: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    R = Rotation.random(count, random_state=seed).as_matrix()
    return R, rng.normal(size=(count, 3)) * 0.1 + np.array([0.0, 0.0, 1.0])


def _symmetric_equivalent(R, t, axis, angle):
    S = Rotation.from_rotvec(angle * axis.direction).as_matrix()
    return R @ S, t + R @ (axis.origin - S @ axis.origin)


def test_canonical_pose_renders_the_same(axis):
    """Points on the axis, and every rotation of a point about it, land where they did."""
    R, t = _poses(6)
    R_c, t_c = canonical_pose(R, t, axis)
    on_axis = axis.origin + np.outer(np.linspace(-0.1, 0.1, 5), axis.direction)
    np.testing.assert_allclose(
        transform_points(R_c[:, None], t_c[:, None], on_axis),
        transform_points(R[:, None], t[:, None], on_axis),
        atol=1e-12,
    )
    np.testing.assert_allclose(np.linalg.det(R_c), 1.0, atol=1e-12)
    relative = np.transpose(R, (0, 2, 1)) @ R_c  # a rotation about the axis: keeps its direction
    np.testing.assert_allclose(relative @ axis.direction, np.broadcast_to(axis.direction, (6, 3)), atol=1e-12)


def test_equivalent_poses_share_one_canonical_pose(axis):
    R, t = _poses(6)
    R_c, t_c = canonical_pose(R, t, axis)
    for angle in (0.3, -2.0, np.pi):
        R_c2, t_c2 = canonical_pose(*_symmetric_equivalent(R, t, axis, angle), axis)
        np.testing.assert_allclose(R_c2, R_c, atol=1e-12)
        np.testing.assert_allclose(t_c2, t_c, atol=1e-12)


def test_camera_lands_on_the_reference_half_plane(axis):
    R, t = _poses(6)
    R_c, t_c = canonical_pose(R, t, axis)
    camera = -np.einsum("ikj,ik->ij", R_c, t_c) - axis.origin
    off_axis = camera - (camera @ axis.direction)[:, None] * axis.direction
    np.testing.assert_allclose(np.cross(off_axis, axis.reference), 0.0, atol=1e-12)
    assert (off_axis @ axis.reference > 0).all()


def test_camera_on_the_axis_keeps_the_pose():
    axis = SymmetryAxis(direction=np.array([0.0, 0.0, 1.0]), origin=np.zeros(3))
    R, t = np.eye(3)[None], np.array([[0.0, 0.0, 1.0]])
    R_c, t_c = canonical_pose(R, t, axis)
    np.testing.assert_allclose(R_c, R)
    np.testing.assert_allclose(t_c, t)


@pytest.mark.parametrize(
    "direction, origin, match",
    [
        (np.zeros(3), np.zeros(3), "direction"),
        (np.array([np.nan, 0.0, 1.0]), np.zeros(3), "direction"),
        (np.ones(2), np.zeros(3), "3 elements"),
        (np.ones(3), np.array([0.0, np.inf, 0.0]), "origin"),
    ],
)
def test_bad_axis_is_refused(direction, origin, match):
    with pytest.raises(ValueError, match=match):
        SymmetryAxis(direction=direction, origin=origin)


def test_canonical_poses_change_only_the_instances_with_an_axis(axis):
    R, t = _poses(4)
    other = SymmetryAxis(direction=np.array([0.0, 0.0, 1.0]), origin=np.zeros(3))
    R_c, t_c = canonical_poses(R, t, [axis, None, other, axis])
    for i, a in ((0, axis), (2, other), (3, axis)):
        R_i, t_i = canonical_pose(R[i : i + 1], t[i : i + 1], a)
        np.testing.assert_allclose(R_c[i], R_i[0])
        np.testing.assert_allclose(t_c[i], t_i[0])
    np.testing.assert_array_equal(R_c[1], R[1])
    np.testing.assert_array_equal(t_c[1], t[1])
    with pytest.raises(ValueError, match="symmetries: expected one per instance"):
        canonical_poses(R, t, [axis])


def test_canonical_pose_checks_shapes(axis):
    with pytest.raises(ValueError, match="R must be"):
        canonical_pose(np.eye(3), np.zeros(3), axis)


TARGET_R = Rotation.from_euler("xz", [100, 30], degrees=True).as_matrix()
TARGET_T = np.array([0.01, -0.02, 0.6])


def _target_pairs(model, R2: np.ndarray, t2: np.ndarray):
    """Grid targets of one instance of ``model`` posed ``(TARGET_R, TARGET_T)`` and ``(R2, t2)`` in one
    128 x 160 image: ``(plain, canonical)``, each a pair, and the foreground cells."""
    K = np.array([[300.0, 0, 80], [0, 300, 64], [0, 0, 1]])
    centre = project(TARGET_T[None], K)[0]
    mask = np.zeros((128, 160), bool)
    mask[int(centre[1]) - 20 : int(centre[1]) + 20, int(centre[0]) - 12 : int(centre[0]) + 12] = True

    def targets(rotation, translation, canonical):
        instance = Instance(obj_id=model.obj_id, R=rotation, t=translation, mask_visib=mask)
        sample = Sample(image=np.zeros((128, 160, 3), np.uint8), K=K, instances=[instance])
        return make_grid_targets(sample, [model], canonical_symmetric=canonical)

    plain = [targets(TARGET_R, TARGET_T, False), targets(R2, t2, False)]
    canonical = [targets(TARGET_R, TARGET_T, True), targets(R2, t2, True)]
    return plain, canonical, plain[0].cls > 0


def test_grid_targets_of_a_symmetric_object_follow_the_image():
    """Two annotations of one image of the can (poses a symmetry apart) give one set of targets
    with ``canonical_symmetric``, two different ones without."""
    can = embedded_objects(num_points=200)[0]
    assert can.symmetric and can.symmetry_axis is not None
    R2, t2 = _symmetric_equivalent(TARGET_R[None], TARGET_T[None], can.symmetry_axis, 1.1)
    plain, canonical, fg = _target_pairs(can, R2[0], t2[0])
    assert fg.sum() > 4
    assert np.abs(plain[0].kp2d[fg] - plain[1].kp2d[fg]).max() > 0.05  # regression units
    np.testing.assert_allclose(canonical[0].kp2d[fg], canonical[1].kp2d[fg], atol=1e-5)
    np.testing.assert_array_equal(canonical[0].cls, plain[0].cls)


def test_oracle_truth_poses_symmetric_objects_canonically():
    objects = embedded_objects(num_points=200)
    can, carton = objects[0], objects[2]
    R = Rotation.from_euler("xz", [70, 40], degrees=True).as_matrix()
    t = np.array([0.0, 0.0, 0.7])
    mask = np.zeros((8, 8), bool)
    sample = Sample(
        image=np.zeros((8, 8, 3), np.uint8),
        K=np.eye(3),
        instances=[Instance(obj_id=o.obj_id, R=R, t=t, mask_visib=mask) for o in (can, carton)],
    )
    plain = oracle_truth(sample, objects, canonical=False)
    canonical = oracle_truth(sample, objects, canonical=True)
    R_can, t_can = canonical_pose(R[None], t[None], can.symmetry_axis)
    np.testing.assert_allclose(canonical[0][1], R_can[0])
    np.testing.assert_allclose(canonical[0][2], t_can[0])
    assert not np.allclose(canonical[0][1], R)
    for _, R_i, t_i in (plain[0], plain[1], canonical[1]):  # the asymmetric carton keeps its pose
        np.testing.assert_allclose(R_i, R)
        np.testing.assert_allclose(t_i, t)


# ---------------------------------------------------------------------------------------------
# discrete and full rotational symmetries


def _transform(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


FLIP_Z = _transform(Rotation.from_euler("z", 180, degrees=True).as_matrix(), [0.0, 0.0, 0.0])
FLIP_X_SHIFTED = _transform(Rotation.from_euler("x", 180, degrees=True).as_matrix(), [0.0, 0.0, 0.02])
BOX_GROUP = np.stack([FLIP_Z, FLIP_X_SHIFTED, FLIP_Z @ FLIP_X_SHIFTED])  # the whole group but the identity, as BOP
Z = SymmetryAxis(direction=np.array([0.0, 0.0, 1.0]), origin=np.array([0.0, 0.0, 0.01]))
X = SymmetryAxis(direction=np.array([1.0, 0.0, 0.0]), origin=np.array([0.0, 0.0, 0.01]))


def _apply(R, t, T):
    """The pose ``(R R_s, t + R t_s)`` that renders as ``(R, t)`` under the symmetry ``T = [R_s | t_s]``."""
    return R @ T[:3, :3], t + R @ T[:3, 3]


def test_discrete_canonical_pose_is_the_equivalent_rotation_closest_to_the_identity():
    R, t = _poses(20)
    symmetry = Symmetry(discrete=BOX_GROUP)
    R_c, t_c = canonical_symmetric_pose(R, t, symmetry)
    for T in BOX_GROUP:
        R2, t2 = _apply(R, t, T)
        R2_c, t2_c = canonical_symmetric_pose(R2, t2, symmetry)
        np.testing.assert_allclose(R2_c, R_c, atol=1e-12)
        np.testing.assert_allclose(t2_c, t_c, atol=1e-12)
    traces = [np.trace(_apply(R, t, T)[0], axis1=1, axis2=2) for T in (np.eye(4), *BOX_GROUP)]
    np.testing.assert_allclose(np.trace(R_c, axis1=1, axis2=2), np.max(traces, axis=0))


def test_full_rotational_symmetry_keeps_the_centre_and_drops_the_rotation():
    R, t = _poses(6)
    sphere = Symmetry(axes=(Z, X))
    assert sphere.full and not Symmetry(axes=(Z, Z)).full
    R_c, t_c = canonical_symmetric_pose(R, t, sphere)
    np.testing.assert_allclose(R_c, np.broadcast_to(np.eye(3), R.shape))
    np.testing.assert_allclose(t_c + Z.origin, R @ Z.origin + t)  # the centre stays where it was seen
    other = Rotation.random(6, random_state=5).as_matrix()  # any rotation about the centre renders alike
    R2, t2 = R @ other, t + np.einsum("iab,ib->ia", R, Z.origin - other @ Z.origin)
    np.testing.assert_allclose(canonical_symmetric_pose(R2, t2, sphere)[1], t_c, atol=1e-12)


def test_an_axis_with_a_flip_of_its_ends_takes_one_canonical_pose():
    R, t = _poses(10)
    can = Symmetry(axes=(Z,), discrete=FLIP_X_SHIFTED[None])
    R_c, t_c = canonical_symmetric_pose(R, t, can)
    for angle in (0.0, 1.3):
        R_s, t_s = _symmetric_equivalent(*_apply(R, t, FLIP_X_SHIFTED), Z, angle)
        R2_c, t2_c = canonical_symmetric_pose(R_s, t_s, can)
        np.testing.assert_allclose(R2_c, R_c, atol=1e-9)
        np.testing.assert_allclose(t2_c, t_c, atol=1e-9)


@pytest.mark.parametrize(
    ("symmetry", "equivalent"),
    [
        (Symmetry(discrete=FLIP_Z[None]), lambda R, t: _apply(R, t, FLIP_Z)),
        (Symmetry(axes=(Z, X)), lambda R, t: (R @ Rotation.from_euler("xy", [40, 75], degrees=True).as_matrix(), t)),
    ],
    ids=["discrete", "full"],
)
def test_grid_targets_of_discrete_and_fully_symmetric_objects_follow_the_image(symmetry, equivalent):
    carton = embedded_objects(num_points=200)[2]
    centred = Symmetry(axes=tuple(replace(a, origin=np.zeros(3)) for a in symmetry.axes), discrete=symmetry.discrete)
    model = replace(carton, symmetric=True, symmetry=centred)
    plain, canonical, fg = _target_pairs(model, *equivalent(TARGET_R, TARGET_T))
    assert np.abs(plain[0].kp2d[fg] - plain[1].kp2d[fg]).max() > 0.05
    np.testing.assert_allclose(canonical[0].kp2d[fg], canonical[1].kp2d[fg], atol=1e-5)

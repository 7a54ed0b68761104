import numpy as np
import pytest
import trimesh

from e2e_segpose.data.sample import Instance, Sample
from e2e_segpose.data.targets import (
    class_pixel_frequencies,
    make_grid_targets,
    median_frequency_weights,
    pixel_class_map,
)
from e2e_segpose.geometry import intrinsics_matrix
from e2e_segpose.objects import ObjectModel

H, W = 32, 48  # 4 x 6 grid at stride 8
K = intrinsics_matrix(100.0, 120.0, 24.0, 16.0)


def _units(X: np.ndarray) -> list[float]:
    """Pinhole projection of a camera-frame point with K written out, in regression units."""
    return [(100.0 * X[0] / X[2] + 24.0) / W * 10, (120.0 * X[1] / X[2] + 16.0) / H * 10]


def _box(obj_id: int, size=(0.02, 0.04, 0.06)) -> ObjectModel:
    return ObjectModel.from_mesh(trimesh.creation.box(size), obj_id, num_points=50)


def _mask(rows: slice, cols: slice) -> np.ndarray:
    m = np.zeros((H, W), dtype=bool)
    m[rows, cols] = True
    return m


def _sample(*instances: Instance) -> Sample:
    return Sample(image=np.zeros((H, W, 3), np.uint8), K=K, instances=list(instances))


def _instance(obj_id: int, mask: np.ndarray, t=(0.0, 0.0, 1.0)) -> Instance:
    return Instance(obj_id=obj_id, R=np.eye(3), t=np.array(t), mask_visib=mask)


@pytest.fixture
def two_boxes():
    return [_box(7), _box(3, (0.05, 0.05, 0.05))]


@pytest.fixture
def overlapping(two_boxes):
    """Instance 0 (obj 7, class 1) is a rectangle partly hidden by instance 1 (obj 3, class 2)."""
    back = _mask(slice(0, 16), slice(0, 24))
    front = _mask(slice(8, 24), slice(12, 40))
    return _sample(_instance(7, back & ~front), _instance(3, front, t=(0.01, -0.02, 0.8)))


def test_occluder_wins_where_visible_and_majority_rule(overlapping, two_boxes):
    g = make_grid_targets(overlapping, two_boxes)
    assert g.cls.shape == g.instance.shape == (4, 6) and g.cls.dtype == g.instance.dtype == np.int64
    # cell (1, 1): 32 pixels of each -> tie -> first instance; cell (2, 1): front covers exactly half
    expected_cls = np.array(
        [
            [1, 1, 1, 0, 0, 0],
            [1, 1, 2, 2, 2, 0],
            [0, 2, 2, 2, 2, 0],
            [0, 0, 0, 0, 0, 0],
        ]
    )
    np.testing.assert_array_equal(g.cls, expected_cls)
    np.testing.assert_array_equal(g.instance, np.where(expected_cls == 0, -1, expected_cls - 1))
    np.testing.assert_array_equal(g.foreground, expected_cls > 0)


@pytest.mark.parametrize(
    "min_coverage, expected",
    [
        (0.5, [0, 1, 1, 0, 0]),
        (1.0, [0, 1, 0, 0, 0]),
        (1 / 64, [1, 1, 1, 1, 0]),
        (0.3, [0, 1, 1, 0, 0]),
        (0.2, [1, 1, 1, 0, 0]),
    ],
)
def test_min_coverage_on_a_handmade_mask(two_boxes, min_coverage, expected):
    m = np.zeros((H, W), dtype=bool)
    m[0:2, 0:8] = True  # cell (0, 0): 16 / 64 = 0.25
    m[0:8, 8:16] = True  # cell (0, 1): full
    m[0:8, 16:20] = True  # cell (0, 2): 32 / 64 = 0.5
    m[3, 27] = True  # cell (0, 3): one pixel
    g = make_grid_targets(_sample(_instance(7, m)), two_boxes, min_coverage=min_coverage)
    np.testing.assert_array_equal(g.cls[0, :5], expected)
    assert not g.cls[1:].any()


def test_coverage_counts_the_union_of_instances(two_boxes):
    # 24 + 16 = 40 of 64 pixels are covered: foreground, labelled by the larger share
    s = _sample(_instance(7, _mask(slice(0, 2), slice(0, 8))), _instance(3, _mask(slice(2, 5), slice(0, 8))))
    g = make_grid_targets(s, two_boxes, min_coverage=0.5)
    assert g.cls[0, 0] == 2 and g.instance[0, 0] == 1


def test_keypoints_in_regression_units_by_hand(overlapping, two_boxes):
    g = make_grid_targets(overlapping, two_boxes)
    assert g.kp2d.shape == (4, 6, 8, 2) and g.kp2d.dtype == np.float32
    # front instance: box of side 0.05 at t = (0.01, -0.02, 0.8); corner 7 = (+, +, +)
    X = np.array([0.025 + 0.01, 0.025 - 0.02, 0.025 + 0.8])
    u, v = 100.0 * X[0] / X[2] + 24.0, 120.0 * X[1] / X[2] + 16.0
    np.testing.assert_allclose(g.kp2d[2, 2, 7], [u / W * 10, v / H * 10], rtol=1e-6)
    # corner 0 = (-, -, -)
    X0 = np.array([-0.025 + 0.01, -0.025 - 0.02, -0.025 + 0.8])
    np.testing.assert_allclose(g.kp2d[1, 3, 0], _units(X0), rtol=1e-6)
    # every cell of an instance carries the same keypoints; background is zero
    front = g.kp2d[g.instance == 1]
    np.testing.assert_array_equal(front, np.broadcast_to(g.kp2d[2, 2], front.shape))
    assert not g.kp2d[g.cls == 0].any()
    # back instance at the origin of the camera axis: its (---) corner by hand
    Xb = np.array([-0.01, -0.02, 1.0 - 0.03])
    np.testing.assert_allclose(g.kp2d[0, 0, 0], _units(Xb), rtol=1e-6)


def test_unknown_objects_are_background_and_class_follows_list_order(two_boxes):
    mask = _mask(slice(0, 8), slice(0, 8))
    s = _sample(_instance(99, _mask(slice(8, 16), slice(8, 16))), _instance(3, mask))
    g = make_grid_targets(s, two_boxes)
    assert g.cls[0, 0] == 2 and g.instance[0, 0] == 1  # obj 3 is the second of the list; index 1 in instances
    assert g.cls[1, 1] == 0 and g.instance[1, 1] == -1  # obj 99 is not a network class
    assert (g.cls > 0).sum() == 1


def test_empty_sample_is_all_background(two_boxes):
    g = make_grid_targets(_sample(), two_boxes)
    assert not g.cls.any() and (g.instance == -1).all() and not g.kp2d.any()


def test_target_arrays_are_what_the_training_set_stacks(overlapping, two_boxes):
    """``(S_h, S_w)`` int64 labels and ``(S_h, S_w, N, 2)`` float32 keypoints, as ``TrainingSet`` batches them."""
    for g in (make_grid_targets(overlapping, two_boxes), make_grid_targets(_sample(), two_boxes)):
        assert g.grid_size == (4, 6) and g.cls.shape == g.instance.shape == (4, 6)
        assert g.cls.dtype == np.int64 and g.instance.dtype == np.int64
        assert g.kp2d.shape == (4, 6, 8, 2) and g.kp2d.dtype == np.float32


def test_validation(overlapping, two_boxes):
    bad = Sample(np.zeros((30, 48, 3), np.uint8), K, [])
    with pytest.raises(ValueError, match="multiple of the stride"):
        make_grid_targets(bad, two_boxes)
    with pytest.raises(ValueError, match=r"instances\[0\].mask_visib"):
        make_grid_targets(_sample(_instance(7, np.zeros((8, 8), bool))), two_boxes)
    with pytest.raises(ValueError, match="min_coverage"):
        make_grid_targets(overlapping, two_boxes, min_coverage=0.0)
    with pytest.raises(ValueError, match="distinct obj_id"):
        make_grid_targets(overlapping, [two_boxes[0], two_boxes[0]])
    with pytest.raises(ValueError, match="behind the camera"):
        make_grid_targets(_sample(_instance(7, _mask(slice(0, 8), slice(0, 8)), t=(0, 0, -1.0))), two_boxes)
    odd = ObjectModel.from_mesh(trimesh.creation.box((0.1, 0.1, 0.1)), 5, keypoints=np.zeros((3, 3)), num_points=10)
    with pytest.raises(ValueError, match="same number of keypoints"):
        make_grid_targets(overlapping, [*two_boxes, odd])


def test_any_number_of_keypoints(overlapping):
    cube = trimesh.creation.box((0.1, 0.1, 0.1))
    objs = [ObjectModel.from_mesh(cube, i, keypoints=np.eye(3) * 0.01, num_points=10) for i in (7, 3)]
    g = make_grid_targets(overlapping, objs)
    assert g.kp2d.shape == (4, 6, 3, 2)
    X = np.array([0.0 + 0.01, 0.01 - 0.02, 0.8])  # keypoint (0, 0.01, 0) of the front instance
    np.testing.assert_allclose(g.kp2d[2, 2, 1], _units(X), rtol=1e-6)


def test_pixel_frequencies_and_median_weights_by_hand(two_boxes):
    # image A (1536 px): class 1 covers 128 px, class 2 covers 64 px; image B: class 1 only, 256 px
    a = _sample(_instance(7, _mask(slice(0, 8), slice(0, 16))), _instance(3, _mask(slice(16, 24), slice(0, 8))))
    b = _sample(_instance(7, _mask(slice(0, 16), slice(0, 16))))
    # an unseen third class
    objs = [*two_boxes, _box(11)]
    freqs = class_pixel_frequencies(iter([a, b]), objs)
    total = H * W
    expected = np.array([(2 * total - 128 - 64 - 256) / (2 * total), (128 + 256) / (2 * total), 64 / total, 0.0])
    np.testing.assert_allclose(freqs, expected)
    weights = median_frequency_weights(freqs)
    median = np.median(expected[:3])  # over the classes that occur
    np.testing.assert_allclose(weights, [median / expected[0], median / expected[1], median / expected[2], 1.0])
    assert weights[0] < 1 and weights[2] > 1  # background is down-weighted, the rarest class up-weighted


def test_pixel_class_map_overlap_takes_first(two_boxes):
    m = _mask(slice(0, 8), slice(0, 8))
    labels = pixel_class_map(_sample(_instance(3, m), _instance(7, m)), two_boxes)
    assert labels.dtype == np.int64 and (labels[m] == 2).all() and (labels[~m] == 0).all()


def test_median_frequency_weights_validation():
    with pytest.raises(ValueError, match="freqs"):
        median_frequency_weights(np.zeros(3))
    with pytest.raises(ValueError, match="freqs"):
        median_frequency_weights(np.array([0.5, -0.1]))
    with pytest.raises(ValueError, match="freqs"):
        median_frequency_weights(np.ones((2, 2)))

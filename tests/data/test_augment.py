import cv2
import numpy as np
import pytest

from e2e_segpose.data.augment import (
    DEFAULT_AUGMENTATION,
    Augmenter,
    add_noise,
    augment,
    erase_rectangle,
    gaussian_noise,
    random_affine,
    random_erasing,
    random_luminance,
    scale_luminance,
    similarity_matrix,
    warp_similarity,
)
from e2e_segpose.data.sample import Instance, Sample
from e2e_segpose.geometry import intrinsics_matrix, project_points

H, W = 96, 128
K = intrinsics_matrix(300.0, 310.0, 61.3, 50.2)
# a flat square of side 6 cm facing the camera, at 0.5 m, off the optical axis
SQUARE = np.array([[-0.03, -0.03, 0.0], [0.03, -0.03, 0.0], [0.03, 0.03, 0.0], [-0.03, 0.03, 0.0]])
R0, T0 = np.eye(3), np.array([0.02, -0.01, 0.5])


def _painted_sample(visib_fract: float = 0.9) -> Sample:
    """A grey background with the projected square painted bright and its mask set."""
    rng = np.random.default_rng(5)
    image = rng.integers(40, 80, (H, W, 3), dtype=np.uint8)
    corners = project_points(SQUARE, K, R0, T0)
    mask = np.zeros((H, W), np.uint8)
    cv2.fillPoly(mask, [np.round(corners).astype(np.int32)], 1)
    image[mask > 0] = (220, 200, 180)
    other = np.zeros((H, W), bool)
    other[5:15, 100:120] = True
    return Sample(
        image=image,
        K=K.copy(),
        instances=[
            Instance(1, R0, T0, mask > 0, visib_fract),
            Instance(2, np.eye(3), np.array([0.1, -0.1, 0.6]), other, 1.0),
        ],
    )


def _assert_same(a: Sample, b: Sample) -> None:
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.K, b.K)
    for ia, ib in zip(a.instances, b.instances):
        np.testing.assert_array_equal(ia.mask_visib, ib.mask_visib)
        assert ia.visib_fract == ib.visib_fract


def test_similarity_moves_projections_exactly_with_the_new_K():
    s = _painted_sample()
    out = warp_similarity(s, 1.23, (7.5, -4.25))
    A = similarity_matrix((W, H), 1.23, (7.5, -4.25))
    np.testing.assert_allclose(out.K, A @ K)
    np.testing.assert_allclose(out.K[2], [0, 0, 1])
    np.testing.assert_array_equal([out.K[0, 1], out.K[1, 0]], [0, 0])
    old = project_points(SQUARE, K, R0, T0)
    moved = old @ A[:2, :2].T + A[:2, 2]
    np.testing.assert_allclose(project_points(SQUARE, out.K, R0, T0), moved, atol=1e-6)
    # the image centre is the fixed point of the scaling
    centre = [(W - 1) / 2, (H - 1) / 2, 1]
    np.testing.assert_allclose(similarity_matrix((W, H), 2.0, (0, 0)) @ centre, centre)


def test_integer_shift_moves_pixels_exactly():
    s = _painted_sample()
    out = warp_similarity(s, 1.0, (3.0, -2.0))
    np.testing.assert_array_equal(out.image[0 : H - 2, 3:], s.image[2:, : W - 3])
    np.testing.assert_array_equal(out.instances[0].mask_visib[0 : H - 2, 3:], s.instances[0].mask_visib[2:, : W - 3])
    assert not out.image[:, :3].any() and not out.image[H - 2 :].any()  # black outside
    np.testing.assert_allclose(out.K[:2, 2], K[:2, 2] + [3.0, -2.0])


@pytest.mark.parametrize("scale, shift", [(1.3, (5.5, -3.2)), (0.75, (-10.0, 6.7)), (1.0, (0.4, 0.6))])
def test_warped_mask_and_image_stay_on_the_projections(scale, shift):
    s = _painted_sample()
    out = warp_similarity(s, scale, shift)
    mask = out.instances[0].mask_visib
    corners = project_points(SQUARE, out.K, R0, T0)
    centre = project_points(np.zeros((1, 3)), out.K, R0, T0)[0]
    ys, xs = np.nonzero(mask)
    # tolerances: painting the polygon rounds its corners (0.5 px), nearest-neighbour resampling
    # picks the nearest source pixel (0.5 source px = 0.5 * scale output px)
    paint, resample = 0.5, 0.5 * max(scale, 1.0)
    # the projected centre lies inside the warped mask, the mask centroid on the projection
    assert mask[int(round(centre[1])), int(round(centre[0]))]
    np.testing.assert_allclose([xs.mean(), ys.mean()], centre, atol=paint + resample)
    # the mask spans the projected square up to the boundary pixels
    np.testing.assert_allclose([xs.min(), ys.min()], corners.min(axis=0), atol=paint + 2 * resample)
    np.testing.assert_allclose([xs.max(), ys.max()], corners.max(axis=0), atol=paint + 2 * resample)
    # and the warped mask is the old one moved by A, to within the resampling
    old_ys, old_xs = np.nonzero(s.instances[0].mask_visib)
    A = similarity_matrix((W, H), scale, shift)
    moved = A[:2, :2] @ [old_xs.mean(), old_ys.mean()] + A[:2, 2]
    np.testing.assert_allclose([xs.mean(), ys.mean()], moved, atol=resample)
    # the painted (bright) pixels of the warped image agree with the warped mask
    bright = out.image[..., 0] > 150
    assert (bright & mask).sum() / mask.sum() > 0.9 and (bright & ~mask).sum() / mask.sum() < 0.1


def test_affine_visib_fract_counts_pixels_pushed_out_of_frame():
    s = _painted_sample(visib_fract=0.8)
    kept = warp_similarity(s, 1.0, (2.0, 1.0)).instances[0]
    assert kept.visib_fract == pytest.approx(0.8)
    half = warp_similarity(s, 1.0, (-75.0, 0.0)).instances[0]  # the square straddles the left border
    ratio = half.mask_visib.sum() / s.instances[0].mask_visib.sum()
    assert 0.0 < ratio < 1.0 and half.visib_fract == pytest.approx(0.8 * ratio)
    scaled = warp_similarity(s, 1.5, (0.0, 0.0)).instances[0]
    assert scaled.visib_fract == pytest.approx(0.8, abs=0.05)  # scaling alone keeps the fraction


def test_random_affine_is_deterministic_and_leaves_input_untouched():
    s = _painted_sample()
    before = _painted_sample()
    a = random_affine(s, np.random.default_rng(3), max_translation=0.2, scale_range=(0.7, 1.4))
    b = random_affine(s, np.random.default_rng(3), max_translation=0.2, scale_range=(0.7, 1.4))
    _assert_same(a, b)
    _assert_same(s, before)
    assert not np.allclose(a.K, K)
    scale = a.K[0, 0] / K[0, 0]
    assert 0.7 <= scale <= 1.4 and a.K[1, 1] / K[1, 1] == pytest.approx(scale)


def test_erase_rectangle_occludes_masks():
    s = _painted_sample(visib_fract=0.9)
    fill = np.full((20, 10, 3), 7, np.uint8)
    corners = project_points(SQUARE, K, R0, T0)
    x0, y0 = int(corners[:, 0].min()), int(corners[:, 1].min())
    out = erase_rectangle(s, x0, y0, fill)
    assert (out.image[y0 : y0 + 20, x0 : x0 + 10] == 7).all()
    before, after = s.instances[0].mask_visib, out.instances[0].mask_visib
    assert not after[y0 : y0 + 20, x0 : x0 + 10].any()
    np.testing.assert_array_equal(after[:, x0 + 10 :], before[:, x0 + 10 :])
    assert out.instances[0].visib_fract == pytest.approx(0.9 * after.sum() / before.sum())
    assert after.sum() < before.sum()
    np.testing.assert_array_equal(out.instances[1].mask_visib, s.instances[1].mask_visib)  # not touched
    assert out.instances[1].visib_fract == 1.0
    with pytest.raises(ValueError, match="does not fit"):
        erase_rectangle(s, W - 5, 0, fill)


def test_random_erasing_deterministic_shrinks_masks_and_follows_parameters():
    s = _painted_sample()
    a = random_erasing(s, np.random.default_rng(11), area_range=(0.1, 0.1), aspect_range=(1.0, 1.0))
    b = random_erasing(s, np.random.default_rng(11), area_range=(0.1, 0.1), aspect_range=(1.0, 1.0))
    _assert_same(a, b)
    changed = np.any(a.image != s.image, axis=2)
    ys, xs = np.nonzero(changed)
    side = int(round(np.sqrt(0.1 * H * W)))
    assert ys.max() - ys.min() + 1 <= side and xs.max() - xs.min() + 1 <= side
    assert changed.sum() > 0.9 * side * side  # random fill differs from the original almost everywhere
    for old, new in zip(s.instances, a.instances):
        assert (new.mask_visib <= old.mask_visib).all() and new.visib_fract <= old.visib_fract


def test_luminance_direction_and_dtype():
    s = _painted_sample()
    brighter, darker = scale_luminance(s, 1.3), scale_luminance(s, 0.6)
    for out in (brighter, darker):
        assert out.image.shape == s.image.shape and out.image.dtype == np.uint8
    mean = s.image.astype(float).mean()
    assert brighter.image.astype(float).mean() > mean > darker.image.astype(float).mean()
    np.testing.assert_allclose(darker.image.astype(float), np.rint(s.image * 0.6), atol=0)
    _assert_same(random_luminance(s, np.random.default_rng(1)), random_luminance(s, np.random.default_rng(1)))
    ratio = random_luminance(s, np.random.default_rng(1), max_factor=1.2).image.astype(float).mean() / mean
    assert 1 / 1.2 - 0.01 <= ratio <= 1.2 + 0.01 and ratio != 1.0


def test_noise_increases_variance_on_a_flat_image():
    flat = Sample(np.full((H, W, 3), 128, np.uint8), K, [])
    out = gaussian_noise(flat, np.random.default_rng(2), max_sigma=10.0)
    assert out.image.shape == (H, W, 3) and out.image.dtype == np.uint8
    assert out.image.std() > 0.5 and abs(out.image.astype(float).mean() - 128) < 0.5
    _assert_same(out, gaussian_noise(flat, np.random.default_rng(2), max_sigma=10.0))
    sigma = 6.0
    noisy = add_noise(flat, np.random.default_rng(0).normal(0, sigma, (H, W, 3)))
    assert noisy.image.astype(float).std() == pytest.approx(sigma, rel=0.05)
    assert not flat.image.std()  # input untouched


def test_augmenter_probabilities_and_config():
    s = _painted_sample()
    none = Augmenter({name: {"p": 0.0} for name in DEFAULT_AUGMENTATION})(s, np.random.default_rng(0))
    _assert_same(none, s)
    assert none is not s and none.image is not s.image
    full = {name: {"p": 1.0} for name in DEFAULT_AUGMENTATION}
    full["affine"]["scale_range"] = [1.1, 1.2]
    out1 = augment(s, np.random.default_rng(4), **full)
    out2 = Augmenter(full)(s, np.random.default_rng(4))
    _assert_same(out1, out2)
    assert 1.1 <= out1.K[0, 0] / K[0, 0] <= 1.2
    assert out1.instances[0].mask_visib.sum() != s.instances[0].mask_visib.sum()
    assert Augmenter().config["noise"] == DEFAULT_AUGMENTATION["noise"]
    with pytest.raises(ValueError, match="unknown augmentation"):
        Augmenter({"blur": {"p": 1.0}})
    with pytest.raises(ValueError, match="unknown parameter"):
        Augmenter({"noise": {"sigma": 1.0}})
    with pytest.raises(ValueError, match="p must be"):
        Augmenter({"noise": {"p": 1.5}})


def test_augmented_keypoints_match_mask_after_full_pipeline():
    s = _painted_sample()
    rng = np.random.default_rng(8)
    for _ in range(5):
        out = augment(s, rng, affine={"p": 1.0}, erasing={"p": 0.0})
        mask = out.instances[0].mask_visib
        centre = project_points(np.zeros((1, 3)), out.K, R0, T0)[0]
        c = np.round(centre).astype(int)
        assert 0 <= c[0] < W and 0 <= c[1] < H  # default shifts (10%) keep the square in view
        assert mask[c[1], c[0]]


def test_validation():
    s = _painted_sample()
    with pytest.raises(ValueError, match="sample.image"):
        scale_luminance(Sample(np.zeros((H, W, 3), np.float32), K, []), 1.0)
    with pytest.raises(ValueError, match="rng"):
        random_affine(s, 0)
    with pytest.raises(ValueError, match="scale_range"):
        random_affine(s, np.random.default_rng(0), scale_range=(1.2, 0.8))
    with pytest.raises(ValueError, match="noise"):
        add_noise(s, np.zeros((H, W)))
    with pytest.raises(ValueError, match=r"instances\[0\].mask_visib"):
        warp_similarity(Sample(s.image, K, [Instance(1, R0, T0, np.zeros((4, 4), bool))]), 1.0, (0, 0))

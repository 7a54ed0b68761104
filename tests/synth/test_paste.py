"""Cut-and-paste training images (``synth.paste``, ``paste_source``, ``paste_transforms``): the pose model,
re-rendered masks and keypoints, occlusion, determinism, resuming and the source's masks, for pasted objects and
whole foregrounds.

The sources are small splits the tests render themselves: one embedded object per image, as the
central object of a LINEMOD image, and 3 or 4 occluding ones, as a synthetic YCB-Video image.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from itertools import permutations
from pathlib import Path

import cv2
import numpy as np
import pytest

from e2e_segpose.cli import main
from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.geometry import intrinsics_matrix, project_points, random_rotation
from e2e_segpose.synth import paste as paste_module
from e2e_segpose.synth.generate import SynthSettings, generate_split
from e2e_segpose.synth.paste import PasteMaker, PasteSettings, paste_split
from e2e_segpose.synth.paste_source import PasteSource
from e2e_segpose.synth.paste_transforms import paste_transform
from e2e_segpose.synth.render import Renderer
from e2e_segpose.synth.split_writer import SynthResult

W, H, N = 160, 120, 6
K_SRC = intrinsics_matrix(220.0, 222.0, 79.5, 59.5)
PASTE = {"n": N, "seed": 0, "min_objects": 3, "max_objects": 4, "min_visib_fract": 1.0, "image_format": "png"}
"""The pasted split of these tests: only wholly visible sources, so every patch is a whole object."""
FOREGROUNDS = {"n": 10, "seed": 0, "unit": "foreground", "image_format": "png"}
"""The pasted foregrounds of these tests: the default random turns."""


def _files(root: Path, skip: tuple[str, ...] = ()) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file() and p.name not in skip
    }


def _paste(root: Path, out: Path, n: int, source_split: str = "train", **settings) -> SynthResult:
    """``paste_split`` of ``n`` images from ``root/source_split`` into ``out``, no progress bar."""
    return paste_split(out, PasteSettings(source=str(root / source_split), **settings), n, progress=False)


def _homography(Hm: np.ndarray, uv: np.ndarray) -> np.ndarray:
    xyw = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ Hm.T
    return xyw[:, :2] / xyw[:, 2:]


def _rendered(root: Path, n: int, seed: int, objects: tuple[int, int]) -> Path:
    """``root/train``: ``n`` rendered 160x120 PNG images of ``objects`` (fewest, most) embedded objects each."""
    lo, hi = objects
    settings = SynthSettings(seed=seed, width=W, height=H, K=K_SRC, min_objects=lo, max_objects=hi, image_format="png")
    generate_split(root, settings, n=n, progress=False)
    return root


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """``root/train``: 16 rendered 160x120 images of one embedded object each."""
    return _rendered(tmp_path_factory.mktemp("paste_source"), n=16, seed=5, objects=(1, 1))


def _maker(out: Path, source: Path, min_visib_fract: float) -> PasteMaker:
    """A maker of the images of the pasted split ``out/train``, from its recorded settings."""
    config = json.loads((out / "train" / "synth_config.json").read_text())
    fields = set(PasteSettings.__dataclass_fields__)
    settings = PasteSettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in config.items() if k in fields})
    return PasteMaker(settings, PasteSource(source, "train", settings.obj_ids, min_visib_fract=min_visib_fract))


@pytest.fixture(scope="module")
def pasted(source, tmp_path_factory) -> tuple[Path, PasteMaker]:
    """The pasted split (one uninterrupted run) and a maker of the same images."""
    out = tmp_path_factory.mktemp("pasted")
    result = _paste(source, out, **PASTE)
    assert (result.generated, result.skipped) == (N, 0)
    return out, _maker(out, source, min_visib_fract=1.0)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> Path:
    """``root/train``: 6 rendered 160x120 images of 3 or 4 occluding embedded objects each."""
    return _rendered(tmp_path_factory.mktemp("paste_scenes"), n=6, seed=7, objects=(3, 4))


@pytest.fixture(scope="module")
def foregrounds(scenes, tmp_path_factory) -> tuple[Path, PasteMaker]:
    """Whole foregrounds of ``scenes`` pasted with random turns (in-plane and pan), and their maker."""
    out = tmp_path_factory.mktemp("foregrounds")
    _paste(scenes, out, **FOREGROUNDS)
    return out, _maker(out, scenes, min_visib_fract=0.5)


def test_the_pose_model_is_exact_for_rotation_and_translation_and_close_for_scale(rng):
    K_src, K_out = intrinsics_matrix(572.4, 573.6, 325.3, 242.0), intrinsics_matrix(500.0, 520.0, 300.0, 250.0)
    R, t = random_rotation(rng), np.array([0.2, -0.1, 0.8])
    ray = t / np.linalg.norm(t)
    offsets = rng.uniform(-0.1, 0.1, size=(300, 3))  # camera-frame offsets R @ X of a 20 cm object
    across = offsets - (offsets @ ray)[:, None] * ray  # the same, flattened across the viewing ray
    for scale, angle, centre in [(1.0, 37.0, (50.0, 400.0)), (1.25, -120.0, (600.0, 30.0)), (0.8, 5.0, (320, 240))]:
        R2, t2, Hm = paste_transform(K_src, R, t, K_out, scale, angle, centre)
        np.testing.assert_allclose(R2 @ R2.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R2) == pytest.approx(1.0)
        np.testing.assert_allclose(project_points(np.zeros((1, 3)), K_out, R2, t2)[0], centre, atol=1e-9)
        assert np.linalg.norm(t2) == pytest.approx(np.linalg.norm(t) / scale)
        X, X_across = offsets @ R, across @ R  # object points whose offsets R @ X these are
        err = np.linalg.norm(
            project_points(X, K_out, R2, t2) - _homography(Hm, project_points(X, K_src, R, t)), axis=1
        )
        gap = project_points(X_across, K_out, R2, t2) - _homography(Hm, project_points(X_across, K_src, R, t))
        assert np.abs(gap).max() < 1e-8  # the plane across the ray: exact at any scale (weak perspective)
        if scale == 1.0:
            assert err.max() < 1e-8  # turning the camera only: a homography, exact
        else:  # off by f s |1 - s| |x d| / ((|t| + s d) (|t| + d)), d along the ray, x across it
            d, x = offsets @ ray, np.linalg.norm(across, axis=1)
            norm = np.linalg.norm(t)
            first_order = 520.0 * scale * abs(1 - scale) * np.abs(x * d) / ((norm + scale * d) * (norm + d))
            assert err.max() > 0.5  # not exact
            assert (err <= 2.5 * first_order + 1e-9).all()  # 2.5: the output camera's stretch off its axis


def test_the_split_reads_back_as_made(pasted):
    out, maker = pasted
    ds = BopDataset(out, "train")
    assert ds.image_ids == [(0, i) for i in range(N)]
    assert [o.obj_id for o in ds.objects] == list(maker.settings.obj_ids)  # the pasted objects' models
    for i, got in enumerate(ds):
        want = maker.make(i).sample
        np.testing.assert_array_equal(got.image, want.image)
        np.testing.assert_array_equal(got.K, K_SRC)  # default: the source camera
        assert 3 <= len(got.instances) <= 4
        for g, w in zip(got.instances, want.instances, strict=True):
            assert g.obj_id == w.obj_id
            np.testing.assert_allclose(g.R, w.R, atol=1e-12)
            np.testing.assert_allclose(g.t, w.t, atol=1e-12)
            np.testing.assert_array_equal(g.mask_visib, w.mask_visib)
            assert g.visib_fract == pytest.approx(w.visib_fract)


def test_masks_and_keypoints_agree_with_the_written_poses(pasted, source):
    """Re-render each pasted object at its written pose: its silhouette, less what later pastes
    cover, is the written mask; its projected keypoints are the warped source keypoints."""
    out, maker = pasted
    models = {o.obj_id: o for o in BopDataset(out, "train").objects}
    src = {(s.scene_id, s.im_id): s for s in BopDataset(source, "train")}
    renderer = Renderer(W, H)
    ious, errors = [], []
    for i in range(N):
        made = maker.make(i)
        masks = [inst.mask_visib for inst in made.sample.instances]
        for k, (inst, paste) in enumerate(zip(made.sample.instances, made.pastes)):
            model = models[inst.obj_id]
            alone = renderer.render([(model, inst.R, inst.t)], made.sample.K).labels == 0
            expected = alone & ~np.any(masks[k + 1 :], axis=0) if k + 1 < len(masks) else alone
            if expected.sum() >= 100:
                ious.append((expected & masks[k]).sum() / (expected | masks[k]).sum())
            s = src[paste.source[:2]].instances[paste.source[2]]
            warped = _homography(paste.homography, project_points(model.keypoints, K_SRC, s.R, s.t))
            written = project_points(model.keypoints, made.sample.K, inst.R, inst.t)
            errors.append(np.linalg.norm(written - warped, axis=1))
    ious, errors = np.array(ious), np.concatenate(errors)
    assert len(ious) >= 10 and ious.min() > 0.9 and np.median(ious) > 0.95, ious
    # the scale's weak-perspective error only: about a pixel at most for 15-25 cm objects at 0.5-1.2 m, f = 220
    assert errors.max() < 2.0 and np.median(errors) < 0.5, (errors.max(), np.median(errors))


def test_later_pastes_occlude_earlier_ones(pasted):
    _, maker = pasted
    occluded = 0
    for i in range(N):
        made = maker.make(i)
        insts = made.sample.instances
        depths = [inst.t[2] for inst in insts]
        assert depths == sorted(depths, reverse=True)  # pasted far to near
        assert np.sum([m.mask_visib for m in insts], axis=0).max() <= 1  # disjoint masks
        inside = [sil.in_image(W, H) for sil in made.silhouettes]
        for k, (inst, sil) in enumerate(zip(insts, made.silhouettes)):
            later = np.any(inside[k + 1 :], axis=0) if k + 1 < len(insts) else np.zeros((H, W), bool)
            np.testing.assert_array_equal(inst.mask_visib, inside[k] & ~later)
            assert inst.visib_fract == pytest.approx(inst.mask_visib.sum() / sil.area)
            if (inside[k] & later).any():
                assert inst.visib_fract < 1.0
                occluded += 1
    assert occluded >= 3  # the pastes do occlude each other


def test_deterministic_per_seed(pasted, source, tmp_path):
    out, _ = pasted
    again = tmp_path / "again"
    _paste(source, again, **PASTE)
    assert _files(again) == _files(out)
    other = tmp_path / "other"
    _paste(source, other, **{**PASTE, "n": 1, "seed": 1})
    rgb = "train/000000/rgb/000000.png"
    assert (other / rgb).read_bytes() != (out / rgb).read_bytes()


def test_an_interrupted_run_resumes_to_the_same_files(pasted, source, tmp_path, monkeypatch):
    out, _ = pasted
    cut = tmp_path / "cut"
    real_write = PasteMaker.write

    def dies_at_3(self, index, split_dir):
        if index == 3:
            raise KeyboardInterrupt
        return real_write(self, index, split_dir)

    monkeypatch.setattr(PasteMaker, "write", dies_at_3)
    with pytest.raises(KeyboardInterrupt):
        _paste(source, cut, **PASTE)
    monkeypatch.setattr(PasteMaker, "write", real_write)
    assert BopDataset(cut, "train").image_ids == [(0, 0), (0, 1), (0, 2)]
    result = _paste(source, cut, **PASTE)
    assert (result.generated, result.skipped) == (N - 3, 3)
    assert _files(cut) == _files(out)
    with pytest.raises(ValueError, match="other settings"):
        _paste(source, cut, **{**PASTE, "max_angle": 30.0})


def test_the_config_records_no_rotations_and_a_config_that_did_still_resumes(pasted, source, tmp_path):
    out, _ = pasted
    config = json.loads((out / "train" / "synth_config.json").read_text())
    assert "rotations" not in config  # a rendered split's setting: pasting samples no rotations
    older = tmp_path / "older"
    shutil.copytree(out, older)
    path = older / "train" / "synth_config.json"
    path.write_text(json.dumps({"rotations": "uniform", **config}))  # as earlier versions wrote it
    result = _paste(source, older, **PASTE)
    assert (result.generated, result.skipped) == (0, N)
    path.write_text(json.dumps({**config, "rotations": "upright"}))
    with pytest.raises(ValueError, match=r"other settings \(rotations differ\)"):
        _paste(source, older, **PASTE)


def test_without_mask_visib_the_masks_are_rendered_from_the_poses(pasted, source, tmp_path):
    out, _ = pasted
    bare = tmp_path / "bare"
    shutil.copytree(source, bare)
    for folder in (bare / "train").glob("*/mask_visib"):
        shutil.rmtree(folder)
    _paste(bare, tmp_path / "out", **PASTE)
    # the synthetic source's masks are its renderer's: rendering them again gives the same split
    assert _files(tmp_path / "out", skip=("synth_config.json",)) == _files(out, skip=("synth_config.json",))
    with pytest.raises(FileNotFoundError, match="mask_visib"):
        _paste(bare, tmp_path / "strict", **{**PASTE, "masks": "visib"})


def test_an_existing_models_folder_chooses_the_objects(source, tmp_path):
    root = tmp_path / "lmo_like"
    _paste(source, root, n=1, split="first", obj_ids=[3, 5], min_visib_fract=1.0)
    assert sorted(json.loads((root / "models" / "models_info.json").read_text())) == ["3", "5"]
    _paste(source, root, n=2, split="second", min_visib_fract=1.0)
    assert {i.obj_id for s in BopDataset(root, "second") for i in s.instances} == {3, 5}
    with pytest.raises(ValueError, match="other objects"):
        _paste(source, root, n=1, split="third", obj_ids=[1, 3, 5], min_visib_fract=1.0)


def test_bad_input_is_named(source, tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        _paste(source, tmp_path / "a", n=1, source_split="nowhere")
    with pytest.raises(ValueError, match=r"objects \[99\] are not in"):
        _paste(source, tmp_path / "b", n=1, obj_ids=[99])
    with pytest.raises(ValueError, match="is the source split"):
        _paste(source, source, n=1)
    with pytest.raises(ValueError, match="scale"):
        _paste(source, tmp_path / "c", n=1, scale=(1.2, 0.8))


def test_segpose_paste_writes_the_same_split_as_the_library(pasted, source, tmp_path, capsys, monkeypatch):
    out, _ = pasted
    cli_out = tmp_path / "cli"
    argv = ["paste", "--source", str(source / "train"), "--out", str(cli_out), "--n", str(N), "--seed", "0"]
    argv += [
        "--width",
        str(W),
        "--height",
        str(H),
        "--min-objects",
        "3",
        "--max-objects",
        "4",
        "--image-format",
        "png",
    ]
    argv += ["--quiet"]
    library_call = paste_module.paste_split  # the fixture's call also asked for wholly visible sources only
    monkeypatch.setattr(
        paste_module, "paste_split", lambda out, s, n, **k: library_call(out, replace(s, min_visib_fract=1.0), n, **k)
    )
    assert main(argv) == 0, capsys.readouterr().err
    assert _files(cli_out) == _files(out)
    for rendering_only in (["--heldout"], ["--workers", "2"], ["--models", str(source / "models")]):
        assert main([*argv, *rendering_only]) == 2
        assert f"error: unrecognized arguments: {rendering_only[0]}" in capsys.readouterr().err
    # pasting is its own command now: synth renders only
    assert main(["synth", *argv[1:]]) == 2
    assert "unrecognized arguments: --source" in capsys.readouterr().err


def _in_frame(Hm: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(height, width)`` bool: the output pixels that ``Hm`` (source -> output) maps a source pixel to."""
    rows, cols = np.mgrid[0:height, 0:width]
    uv = _homography(np.linalg.inv(Hm), np.stack([cols.ravel(), rows.ravel()], axis=1).astype(float))
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < height - 0.5)
    return inside.reshape(height, width)


def _foreground_images(out: Path, maker: PasteMaker, scenes: Path):
    """``(written sample, its source sample, homography)`` per image of a pasted-foreground split."""
    src = {(s.scene_id, s.im_id): s for s in BopDataset(scenes, "train")}
    for i, got in enumerate(BopDataset(out, "train")):
        pastes = maker.make(i).pastes
        assert len({p.source[:2] for p in pastes}) == 1  # one source image per output image
        was = src[pastes[0].source[:2]]
        assert [p.source[2] for p in pastes] == list(range(len(was.instances)))  # all its instances, in order
        yield got, was, pastes[0].homography


def test_foreground_poses_masks_and_keypoints_agree_with_a_render(foregrounds, scenes):
    """One camera turn moves every pose; re-rendered at the written poses, the instances' keypoints
    are the warped source keypoints and their masks, within the turned source frame, the written ones."""
    out, maker = foregrounds
    models = {o.obj_id: o for o in BopDataset(out, "train").objects}
    renderer = Renderer(W, H)
    ious, errors, fractions = [], [], []
    for got, was, Hm in _foreground_images(out, maker, scenes):
        assert [g.obj_id for g in got.instances] == [w.obj_id for w in was.instances]
        Q = got.instances[0].R @ was.instances[0].R.T
        items = [(models[g.obj_id], g.R, g.t) for g in got.instances]
        labels = renderer.render(items, got.K).labels
        silhouettes = renderer.silhouettes(items, got.K, labels)
        frame = _in_frame(Hm, W, H)  # what the source image saw
        for k, (g, w) in enumerate(zip(got.instances, was.instances, strict=True)):
            np.testing.assert_allclose(g.R, Q @ w.R, atol=1e-12)
            np.testing.assert_allclose(g.t, Q @ w.t, atol=1e-12)
            keypoints = models[g.obj_id].keypoints
            warped = _homography(Hm, project_points(keypoints, K_SRC, w.R, w.t))
            errors.append(np.abs(project_points(keypoints, got.K, g.R, g.t) - warped).max())
            expected = (labels == k) & frame
            if expected.sum() >= 100:
                ious.append((expected & g.mask_visib).sum() / (expected | g.mask_visib).sum())
                fractions.append((g.visib_fract, expected.sum() / silhouettes[k].area))
    assert max(errors) < 1e-6  # a camera turn is exact, whatever the depths
    assert len(ious) >= 10 and min(ious) > 0.9 and np.median(ious) > 0.95, ious
    written, rendered = np.array(fractions).T
    assert np.abs(written - rendered).max() < 0.05, fractions  # visib_fract: the part the image shows
    assert (written < 1).sum() >= 5  # occluded, cut by the image border or by the source's


def test_foreground_keeps_the_source_occlusions(foregrounds, scenes):
    """An instance hidden by another in the source is hidden by the same one, as much, once turned;
    no instance hides one it did not hide in the source."""
    out, maker = foregrounds
    models = {o.obj_id: o for o in BopDataset(out, "train").objects}
    renderer = Renderer(W, H)
    kept = 0
    for got, was, Hm in _foreground_images(out, maker, scenes):
        assert np.sum([g.mask_visib for g in got.instances], axis=0).max() <= 1  # disjoint masks
        alone_src = renderer.silhouettes([(models[w.obj_id], w.R, w.t) for w in was.instances], K_SRC)
        alone_out = renderer.silhouettes([(models[g.obj_id], g.R, g.t) for g in got.instances], got.K)
        for a, b in permutations(range(len(got.instances)), 2):
            hidden_src = alone_src[a].in_image(W, H) & was.instances[b].mask_visib  # a's pixels b covers
            hidden_out = alone_out[a].in_image(W, H) & got.instances[b].mask_visib
            rows, cols = np.nonzero(hidden_src)
            uv = np.rint(_homography(Hm, np.stack([cols, rows], axis=1).astype(float)))
            expected = np.count_nonzero((uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H))
            if expected >= 30:
                assert 0.75 < hidden_out.sum() / expected < 1.33, (hidden_out.sum(), expected)
                assert got.instances[a].visib_fract < 1.0
                kept += 1
            elif not hidden_src.any():  # at most resampled pixels of a shared boundary: none inside b's mask
                inner = cv2.erode(got.instances[b].mask_visib.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
                assert not (hidden_out & inner).any()
    assert kept >= 3


def test_a_foreground_without_a_turn_is_the_source_foreground(scenes, tmp_path):
    out = tmp_path / "same"
    _paste(scenes, out, **{**FOREGROUNDS, "n": 3, "max_angle": 0.0, "pan": False})
    maker = _maker(out, scenes, min_visib_fract=0.5)
    for got, was, Hm in _foreground_images(out, maker, scenes):
        np.testing.assert_allclose(Hm, np.eye(3), atol=1e-12)
        foreground = np.any([w.mask_visib for w in was.instances], axis=0)
        np.testing.assert_array_equal(got.image[foreground], was.image[foreground])
        for g, w in zip(got.instances, was.instances, strict=True):
            np.testing.assert_allclose(g.R, w.R, atol=1e-12)
            np.testing.assert_allclose(g.t, w.t, atol=1e-12)
            np.testing.assert_array_equal(g.mask_visib, w.mask_visib)
            assert g.visib_fract == pytest.approx(w.visib_fract)


def test_foregrounds_refuse_a_scale_and_a_resume_in_another_unit(scenes, tmp_path):
    with pytest.raises(ValueError, match=r"scale must be \(1, 1\) when pasting whole foregrounds"):
        _paste(scenes, tmp_path / "a", **{**FOREGROUNDS, "scale": (0.8, 1.25)})
    assert not (tmp_path / "a").exists()
    with pytest.raises(ValueError, match="pan=False is for pasting whole foregrounds"):
        _paste(scenes, tmp_path / "b", n=1, pan=False)
    _paste(scenes, tmp_path / "c", n=1)  # objects
    with pytest.raises(ValueError, match=r"other settings \(.*unit"):
        _paste(scenes, tmp_path / "c", **{**FOREGROUNDS, "n": 1})


def test_segpose_paste_unit_foreground_writes_the_same_split_as_the_library(foregrounds, scenes, tmp_path, capsys):
    out, _ = foregrounds
    argv = ["paste", "--source", str(scenes / "train"), "--n", str(FOREGROUNDS["n"]), "--unit", "foreground"]
    argv += ["--width", str(W), "--height", str(H), "--image-format", "png", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "cli")]) == 0, capsys.readouterr().err
    assert _files(tmp_path / "cli") == _files(out)
    assert main([*argv, "--out", str(tmp_path / "still"), "--n", "1", "--max-angle", "0", "--no-pan"]) == 0
    config = json.loads((tmp_path / "still" / "train" / "synth_config.json").read_text())
    assert (config["unit"], config["max_angle"], config["pan"]) == ("foreground", 0.0, False)
    assert main([*argv, "--out", str(tmp_path / "scaled"), "--scale", "0.8,1.25"]) == 2
    assert "scale must be (1, 1) when pasting whole foregrounds" in capsys.readouterr().err
    for paste_only in (["--unit", "foreground"], ["--no-pan"], ["--scale", "1,1"], ["--max-angle", "0"]):
        assert main(["synth", "--out", str(tmp_path / "rendered"), "--n", "1", *paste_only]) == 2
        assert f"error: unrecognized arguments: {paste_only[0]}" in capsys.readouterr().err

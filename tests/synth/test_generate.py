"""`segpose synth`: round trip through the BOP reader, determinism, workers, resuming, options."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from processes import alive, children

from e2e_segpose.cli import main
from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.data.bop_models import read_models, write_models
from e2e_segpose.data.bop_scene import mask_bbox
from e2e_segpose.objects import ObjectModel
from e2e_segpose.synth.generate import ImageMaker, SynthSettings, default_intrinsics, generate_split
from e2e_segpose.synth.render import Renderer

REPO_ROOT = Path(__file__).resolve().parents[2]
W, H, N = 128, 96, 6
ARGS = ["--width", str(W), "--height", str(H), "--image-format", "png", "--seed", "3", "--quiet"]


def _synth(out: Path, *extra: str, n: int = N) -> int:
    return main(["synth", "--out", str(out), "--n", str(n), *ARGS, *extra])


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def ref_split(tmp_path_factory) -> Path:
    """A split made in one uninterrupted CLI run (module-wide; tests copy it before changing it)."""
    out = tmp_path_factory.mktemp("synth") / "ref"
    assert _synth(out) == 0
    return out


def test_split_reads_back_with_the_poses_and_masks_rendered(ref_split, objects):
    ds = BopDataset(ref_split, "train")
    assert ds.image_ids == [(0, i) for i in range(N)]
    assert [o.obj_id for o in ds.objects] == [1, 2, 3, 4, 5, 6]
    maker = ImageMaker(
        SynthSettings(seed=3, width=W, height=H, K=tuple(default_intrinsics(W, H).reshape(9)), image_format="png"),
        objects,
    )
    renderer = Renderer(W, H)
    by_id = {o.obj_id: o for o in objects}
    info = json.loads((ref_split / "train" / "000000" / "scene_gt_info.json").read_text())
    for i, got in enumerate(ds):
        want = maker.make(i).sample
        np.testing.assert_array_equal(got.image, want.image)
        np.testing.assert_array_equal(got.K, default_intrinsics(W, H))
        assert 3 <= len(got.instances) <= 6
        assert [g.obj_id for g in got.instances] == [w.obj_id for w in want.instances]
        assert len({g.obj_id for g in got.instances}) == len(got.instances)  # no repeats by default
        for g, w in zip(got.instances, want.instances):
            np.testing.assert_array_equal(g.R, w.R)
            np.testing.assert_allclose(g.t, w.t, rtol=1e-15, atol=0)
            np.testing.assert_array_equal(g.mask_visib, w.mask_visib)
        # the masks are the label map of the poses read back
        labels = renderer.render([(by_id[g.obj_id], g.R, g.t) for g in got.instances], got.K).labels
        for k, (g, entry) in enumerate(zip(got.instances, info[str(i)])):
            np.testing.assert_array_equal(g.mask_visib, labels == k)
            assert entry["px_count_visib"] == g.mask_visib.sum() <= entry["px_count_valid"] <= entry["px_count_all"]
            assert g.visib_fract == pytest.approx(entry["px_count_visib"] / entry["px_count_all"])
            assert entry["bbox_visib"] == list(mask_bbox(g.mask_visib))
    assert any(g.visib_fract < 0.9 for s in ds for g in s.instances)  # objects do occlude each other


def test_deterministic_and_independent_of_workers(ref_split, tmp_path):
    assert _synth(tmp_path / "w2", "--workers", "2") == 0
    assert _files(tmp_path / "w2") == _files(ref_split)
    assert _synth(tmp_path / "s4", "--seed", "4", n=2) == 0
    assert (tmp_path / "s4" / "train/000000/rgb/000000.png").read_bytes() != (
        ref_split / "train/000000/rgb/000000.png"
    ).read_bytes()


def test_interrupted_run_keeps_complete_images_and_resumes(ref_split, tmp_path, monkeypatch, capsys):
    out = tmp_path / "cut"
    real_render = ImageMaker._render

    def dies_at_3(self, index):
        if index == 3:
            raise KeyboardInterrupt
        return real_render(self, index)

    monkeypatch.setattr(ImageMaker, "_render", dies_at_3)
    with pytest.raises(KeyboardInterrupt):
        generate_split(out, SynthSettings(seed=3, width=W, height=H, image_format="png"), n=N, progress=False)
    monkeypatch.setattr(ImageMaker, "_render", real_render)
    # images 0 and 1 were recorded; image 2's files were written but never recorded
    assert (out / "train/000000/rgb/000002.png").is_file()
    assert BopDataset(out, "train").image_ids == [(0, 0), (0, 1)]  # consistent as it stands
    capsys.readouterr()
    assert _synth(out) == 0
    assert "4 images generated, 2 already complete" in capsys.readouterr().out
    assert _files(out) == _files(ref_split)


SMALL = ["--n", "64", "--width", "64", "--height", "48", "--image-format", "png", "--seed", "3", "--quiet"]
"""A split of many small images: the workers are busy for a second or two after the first is written."""


@pytest.fixture(scope="module")
def small_split(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("small") / "ref"
    assert main(["synth", "--out", str(out), *SMALL]) == 0
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("signum, to_group", [(signal.SIGINT, True), (signal.SIGTERM, False)], ids=["ctrl-c", "kill"])
def test_interrupted_workers_stop_with_their_parent_silently_and_the_split_resumes(
    small_split, tmp_path, capsys, signum, to_group
):
    """Ctrl-C reaches the whole process group (as from a terminal), ``kill`` the parent alone: either way
    one line on stderr, no worker traceback, no worker left running, and a re-run completes the split."""
    out = tmp_path / "cut"
    command = [sys.executable, "-m", "e2e_segpose.cli", "synth", "--out", str(out), *SMALL, "--workers", "2"]
    proc = subprocess.Popen(
        command, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
    )
    try:
        # 20 images written: a worker has sent its first chunk of 8 (the parent records it), 44 are to come
        deadline = time.monotonic() + 300  # generous: a loaded machine
        while len(list(out.glob("train/*/rgb/*.png"))) < 20 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        workers = children(proc.pid)
        if to_group:
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
        _, err = proc.communicate(timeout=120)  # returns once every process holding stderr has closed it
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    stderr = err.decode()
    assert len(workers) >= 2  # the pool's workers (and multiprocessing's resource tracker)
    for word in ("Traceback", "UnpicklingError", "BrokenPipeError", "SpawnPoolWorker"):
        assert word not in stderr, stderr
    assert len(stderr.strip().splitlines()) == 1 and "interrupted" in stderr, stderr
    assert proc.returncode != 0
    time.sleep(0.5)
    assert not [pid for pid in workers if alive(pid)]

    capsys.readouterr()
    assert main(["synth", "--out", str(out), *SMALL]) == 0
    generated, skipped = map(
        int, re.search(r"(\d+) images? generated, (\d+) already", capsys.readouterr().out).groups()
    )
    # interrupted before the end; whether the parent had recorded a worker's first chunk by then is a race
    assert generated > 0 and generated + skipped == 64
    assert _files(out) == _files(small_split)


def test_a_split_holding_more_images_than_asked_for_is_refused(ref_split, tmp_path, capsys):
    out = tmp_path / "more"
    shutil.copytree(ref_split, out)
    capsys.readouterr()
    assert _synth(out, n=N - 2) == 2
    err = capsys.readouterr().err
    assert f"already holds images up to index {N - 1}, more than the {N - 2} asked for" in err
    assert f"--n {N}" in err
    assert _files(out) == _files(ref_split)
    assert _synth(out) == 0 and f"0 images generated, {N} already complete" in capsys.readouterr().out


def test_files_get_the_users_umask(tmp_path):
    old = os.umask(0o022)
    try:
        generate_split(tmp_path, SynthSettings(seed=3, width=W, height=H, image_format="png"), n=1, progress=False)
    finally:
        os.umask(old)
    modes = {str(p.relative_to(tmp_path)): stat.S_IMODE(p.stat().st_mode) for p in tmp_path.rglob("*") if p.is_file()}
    assert set(modes.values()) == {0o644}, modes
    assert {"train/000000/rgb/000000.png", "train/000000/scene_gt.json", "models/models_info.json"} <= set(modes)


def test_damaged_or_partial_files_are_regenerated(ref_split, tmp_path):
    out = tmp_path / "damaged"
    shutil.copytree(ref_split, out)
    scene = out / "train" / "000000"
    rgb = scene / "rgb" / "000001.png"
    rgb.write_bytes(rgb.read_bytes()[:100])  # truncated image
    (scene / "mask_visib" / "000004_000001.png").unlink()  # missing mask
    (scene / "rgb" / ".000005.png.tmp-999-x").write_bytes(b"half an image")  # a writer's leftover
    gt = json.loads((scene / "scene_gt.json").read_text())
    del gt["2"]  # annotation lost
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    result = generate_split(out, SynthSettings(seed=3, width=W, height=H, image_format="png"), n=N, progress=False)
    assert (result.generated, result.skipped) == (3, 3)
    assert _files(out) == _files(ref_split)


def test_other_settings_into_the_same_split_are_refused(ref_split, tmp_path, capsys):
    out = tmp_path / "other"
    shutil.copytree(ref_split, out)
    assert _synth(out, "--seed", "5") == 2  # the later --seed wins
    assert "synth_config.json" in capsys.readouterr().err
    assert _files(out) == _files(ref_split)
    assert _synth(out, "--rotations", "upright") == 2
    assert "rotations differ" in capsys.readouterr().err

    # a split written before the rotations setting existed was made with uniform rotations
    config_path = out / "train" / "synth_config.json"
    config = json.loads(config_path.read_text())
    del config["rotations"]
    config_path.write_text(json.dumps(config))
    assert _synth(out) == 0 and "0 images generated" in capsys.readouterr().out
    assert _synth(out, "--rotations", "upright") == 2


def test_heldout_split_is_heavily_occluded(tmp_path, ref_split):
    assert _synth(tmp_path, "--heldout", n=3) == 0
    config = json.loads((tmp_path / "test" / "synth_config.json").read_text())
    assert config["occlusion"] == "heavy" and config["split"] == "test"
    test = BopDataset(tmp_path, "test")
    assert all(len(s.instances) == 6 for s in test)  # at least 6 objects, 6 distinct ones exist
    heavy = np.mean([i.visib_fract for s in test for i in s.instances])
    normal = np.mean([i.visib_fract for s in BopDataset(ref_split, "train") for i in s.instances])
    assert heavy < normal


def test_repeated_instances(tmp_path):
    assert _synth(tmp_path, "--allow-repeats", "--min-objects", "8", "--max-objects", "8", n=2) == 0
    for sample in BopDataset(tmp_path, "train"):
        ids = [i.obj_id for i in sample.instances]
        assert len(ids) == 8 and len(set(ids)) < 8
        assert len({tuple(np.round(i.t, 6)) for i in sample.instances}) == 8  # repeats are placed apart


def _coloured_box(obj_id: int, extents, colour) -> ObjectModel:
    mesh = trimesh.creation.box(extents)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile([*colour, 255], (len(mesh.vertices), 1)))
    return ObjectModel.from_mesh(mesh, obj_id, num_points=50)


def test_user_models_and_background_images(tmp_path):
    models = tmp_path / "my_models"
    write_models(
        [_coloured_box(11, (0.1, 0.05, 0.08), (250, 0, 0)), _coloured_box(12, (0.06, 0.06, 0.15), (0, 0, 250))], models
    )
    backgrounds = tmp_path / "bg"
    backgrounds.mkdir()
    for name, colour in (("a.png", (0, 200, 0)), ("b.jpg", (200, 200, 200))):
        cv2.imwrite(str(backgrounds / name), np.full((60, 80, 3), colour[::-1], np.uint8))
    out = tmp_path / "out"
    assert _synth(out, "--models", str(models), "--backgrounds", str(backgrounds), n=3) == 0
    assert _files(out / "models") == _files(models)
    assert [m.obj_id for m in read_models(out / "models")] == [11, 12]
    for sample in BopDataset(out, "train"):
        assert {i.obj_id for i in sample.instances} <= {11, 12}
        covered = np.any([i.mask_visib for i in sample.instances], axis=0)
        far = cv2.dilate(covered.astype(np.uint8), np.ones((5, 5), np.uint8)) == 0
        colours = {tuple(c) for c in sample.image[far].reshape(-1, 3)}
        assert colours <= {(0, 200, 0), (200, 200, 200)} | {(199, 199, 199), (201, 201, 201)}


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--backgrounds", "{tmp}/empty"], "no images"),
        (["--backgrounds", "{tmp}/missing"], "argument --backgrounds: folder not found"),
        (["--models", "{tmp}/missing"], "argument --models: folder not found"),
        (["--min-objects", "5", "--max-objects", "3"], "--min-objects 5 is more than --max-objects 3"),
        (["--width", "4"], "width"),
    ],
)
def test_bad_arguments_give_clear_errors(tmp_path, capsys, extra, message):
    (tmp_path / "empty").mkdir()
    assert _synth(tmp_path / "out", *[e.format(tmp=tmp_path) for e in extra], n=1) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out" / "train" / "000000").exists()


def test_n_must_be_positive(tmp_path, capsys):
    assert _synth(tmp_path, n=0) == 2
    assert "argument --n: must be at least 1, got 0" in capsys.readouterr().err


def test_settings_name_a_bad_occlusion_or_rotations():
    with pytest.raises(ValueError, match="rotations"):
        SynthSettings(rotations="sideways")
    with pytest.raises(ValueError, match="occlusion"):
        SynthSettings(occlusion="light")


def test_unreadable_background_image_is_named(tmp_path, capsys):
    backgrounds = tmp_path / "bg"
    backgrounds.mkdir()
    (backgrounds / "broken.jpg").write_bytes(b"not a jpeg")
    assert _synth(tmp_path / "out", "--backgrounds", str(backgrounds), n=1) == 2
    assert "broken.jpg" in capsys.readouterr().err
    assert not (tmp_path / "out" / "train" / "000000" / "scene_gt.json").exists()

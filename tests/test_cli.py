"""Train -> eval -> predict through the command line, and what bad input gets back."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
import torch

from e2e_segpose.bop_results import read_bop_results
from e2e_segpose.cli import main


@pytest.fixture(scope="module")
def trained(tiny_root, tmp_path_factory):
    """A one-epoch tiny checkpoint on the tiny dataset (enough to exercise the commands)."""
    from e2e_segpose.data.bop_dataset import BopDataset
    from e2e_segpose.recipe import Recipe
    from e2e_segpose.train.baseline import train_baseline

    # the tiny images' own size, unresized (``from conftest import`` would find tests/data/conftest.py)
    h, w = BopDataset(tiny_root, "train")[0].image.shape[:2]
    size = {"image_width": w, "image_height": h, "input_width": w, "input_height": h}
    out = tmp_path_factory.mktemp("run")
    recipe = Recipe.from_dict(
        {"model": {"backbone": "tiny"}, "data": size, "optim": {"epochs": 1, "batch_size": 2}, "name": "tiny"}
    )
    train_baseline(recipe, tiny_root, out)
    return out / "checkpoint.pt"


@pytest.fixture(scope="module")
def seeing(trained, tmp_path_factory):
    """``trained`` made to see objects everywhere (one epoch leaves every cell background): poses to write."""
    from e2e_segpose.model import load_checkpoint, save_checkpoint

    checkpoint = load_checkpoint(trained)
    torch.manual_seed(0)
    with torch.no_grad():
        checkpoint.network.seg_stream.out.conv.bias[0] = -10.0
        checkpoint.network.seg_stream.out.conv.weight.normal_(0.0, 10.0)
    path = tmp_path_factory.mktemp("seeing") / "checkpoint.pt"
    save_checkpoint(path, checkpoint)
    return path


def test_eval_writes_tables_for_every_strategy(trained, tiny_root, tmp_path, capsys):
    out = tmp_path / "eval"
    args = ["eval", str(trained), "--data", str(tiny_root), "--split", "train", "--out", str(out)]
    assert main(args + ["--strategies", "NF,B-10,wpnp,oracle"]) == 0
    tables = ("table_NF.csv", "table_B10.md", "table_wpnp.csv", "table_oracle.md", "keypoints.md")
    for name in ("summary.csv", "summary.md", "timings.json", *tables):
        assert (out / name).is_file(), name
    with (out / "keypoints.csv").open() as f:
        keypoints = {row["object"]: row for row in csv.DictReader(f)}
    cells = sum(int(row["cells"]) for name, row in keypoints.items() if name != "average")
    assert cells > 0 and int(keypoints["average"]["cells"]) == cells
    timings = json.loads((out / "timings.json").read_text())
    assert timings["images"] == 4 and timings["network_ms_per_image_mean"] > 0
    assert timings["detection_ms_per_image"] > 0  # timed apart from each strategy's fusion
    assert set(timings["fusion_ms_per_object"]) == {"NF", "B-10", "wpnp", "oracle"}
    summary = (out / "summary.csv").read_text().splitlines()
    assert summary[0] == "strategy,REP-5px,ADD-0.1d,fusion ms/object,instances,detected,depth est/gt"
    assert len(summary) == 5
    assert "| B-10 |" in capsys.readouterr().out


def test_predict_writes_poses_and_figures(trained, tiny_root, tmp_path):
    image = sorted((tiny_root / "train" / "000000" / "rgb").iterdir())[0]
    out = tmp_path / "pred"
    assert main(["predict", str(trained), str(image), "--out", str(out)]) == 0
    poses = json.loads((out / "poses.json").read_text())
    assert list(poses) == [image.name]
    assert (out / f"{image.stem}_fig3.png").stat().st_size > 1000


def _raw_rows(path) -> dict[tuple[int, int], list[tuple[int, np.ndarray, np.ndarray]]]:
    """``(scene_id, im_id) -> [(obj_id, R (9,), t (3,) mm)]`` of a BOP'19 file, read as its text lays it out."""
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    rows = {}
    for line in lines[1:]:
        scene_id, im_id, obj_id, _, R, t, time = line.split(",")
        assert float(time) > 0
        rows.setdefault((int(scene_id), int(im_id)), []).append(
            (int(obj_id), np.array(R.split(" "), float), np.array(t.split(" "), float))
        )
    return rows


def test_eval_and_predict_write_the_same_estimates_as_bop_results_files(seeing, tiny_root, tmp_path, capsys):
    bop = tmp_path / "bop"
    args = ["eval", str(seeing), "--data", str(tiny_root), "--split", "train", "--out", str(tmp_path / "e")]
    args += ["--conf-threshold", "0", "--strategies", "NF,B-10", "--bop-csv", str(bop / "segpose_tiny-test.csv")]
    assert main(args) == 0
    assert sorted(p.name for p in bop.iterdir()) == ["segpose-B10_tiny-test.csv", "segpose-NF_tiny-test.csv"]
    assert "segpose-B10_tiny-test.csv" in capsys.readouterr().out
    with (tmp_path / "e" / "summary.csv").open() as f:
        detected = {row["strategy"]: int(row["detected"]) for row in csv.DictReader(f)}
    for name in ("NF", "B10"):
        rows = read_bop_results(bop / f"segpose-{name}_tiny-test.csv")
        assert len(rows) >= max(detected[name.replace("B", "B-")], 1)  # every estimate, matched or not
        assert {(r.scene_id, r.im_id) for r in rows} <= {(0, im) for im in range(4)}
    evaluated = _raw_rows(bop / "segpose-B10_tiny-test.csv")

    # predict on the same images, copied to other scene and image ids
    ims = [12, 3, 40, 7]
    images = []
    for im, source in zip(ims, sorted((tiny_root / "train" / "000000" / "rgb").iterdir())):
        images.append(tmp_path / "split" / "000007" / "rgb" / f"{im:06d}{source.suffix}")
        images[-1].parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, images[-1])
    out, results = tmp_path / "pred", tmp_path / "pred" / "segpose_tiny-test.csv"
    predict = ["predict", str(seeing), *map(str, images), "--out", str(out), "--strategy", "B-10"]
    assert main(predict + ["--conf-threshold", "0", "--bop-csv", str(results)]) == 0
    predicted = _raw_rows(results)
    assert set(predicted) <= {(7, im) for im in ims}
    poses = json.loads((out / "poses.json").read_text())
    for i, (im, image) in enumerate(zip(ims, images)):
        expected = [(p["obj_id"], np.reshape(p["R"], 9), 1000.0 * np.array(p["t"])) for p in poses[image.name]]
        for (obj, R, t), (obj_p, R_p, t_p), (obj_e, R_e, t_e) in zip(
            predicted.get((7, im), []), expected, evaluated.get((0, i), []), strict=True
        ):
            assert obj == obj_p == obj_e
            np.testing.assert_allclose(R, R_p, rtol=0, atol=1e-12)
            np.testing.assert_allclose(t, t_p, rtol=1e-12, atol=1e-9)
            # eval's network has its batch norm folded (``load_trained``): float32 rounding apart
            np.testing.assert_allclose(R, R_e, rtol=0, atol=1e-3)
            np.testing.assert_allclose(t, t_e, rtol=1e-4)
    assert sum(map(len, predicted.values())) > 0


def test_predict_with_bop_csv_needs_bop_image_paths(trained, tiny_root, tmp_path, capsys):
    plain = tmp_path / "x.png"
    shutil.copyfile(sorted((tiny_root / "train" / "000000" / "rgb").iterdir())[0], plain)
    args = ["predict", str(trained), str(plain), "--out", str(tmp_path / "p")]
    args += ["--bop-csv", str(tmp_path / "a_b-test.csv")]
    assert main(args) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--bop-csv needs BOP-layout image paths" in lines[0] and "x.png" in lines[0]
    same = [tmp_path / d / "000001" / "rgb" / "000002.png" for d in ("a", "b")]
    for path in same:
        path.parent.mkdir(parents=True)
        shutil.copyfile(plain, path)
    args[2:3] = map(str, same)
    assert main(args) == 2
    assert "are both scene 1 image 2" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


def test_bad_input_is_a_clear_error(trained, tiny_root, tmp_path, capsys):
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG not really")
    assert main(["predict", str(trained), str(corrupt), "--out", str(tmp_path / "p")]) == 2
    assert "corrupt.png" in capsys.readouterr().err
    wrong = tmp_path / "wrong.png"
    from PIL import Image

    Image.fromarray(np.zeros((50, 70, 3), np.uint8)).save(wrong)
    assert main(["predict", str(trained), str(wrong), "--out", str(tmp_path / "p")]) == 2
    assert "70x50" in capsys.readouterr().err
    args = ["eval", str(trained), "--data", str(tiny_root), "--split", "train", "--out", str(tmp_path / "e")]
    assert main(args + ["--strategies", "B-ten"]) == 2
    assert "B-ten" in capsys.readouterr().err
    args[1] = str(tmp_path / "nope.pt")
    assert main(args) == 2
    assert "nope.pt" in capsys.readouterr().err


def test_a_dataset_of_other_objects_is_refused(trained, tiny_root, tmp_path, capsys):
    other = tmp_path / "other"
    shutil.copytree(tiny_root, other)
    info_path = other / "models" / "models_info.json"
    info = json.loads(info_path.read_text())
    info["7"] = info.pop("1")
    info_path.write_text(json.dumps(info))
    (other / "models" / "obj_000001.ply").rename(other / "models" / "obj_000007.ply")
    assert main(["eval", str(trained), "--data", str(other), "--split", "train", "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "checkpoint's object" in err and "1 (can)" in err


def test_a_dataset_whose_meshes_are_swapped_is_refused_naming_the_object(trained, tiny_root, tmp_path, capsys):
    other = tmp_path / "swapped"
    shutil.copytree(tiny_root, other)
    info_path = other / "models" / "models_info.json"
    info = json.loads(info_path.read_text())
    first, second = sorted(info, key=int)[:2]
    info[first], info[second] = info[second], info[first]
    info_path.write_text(json.dumps(info))
    plys = [other / "models" / f"obj_{int(i):06d}.ply" for i in (first, second)]
    plys[0].rename(other / "models" / "swap.ply")
    plys[1].rename(plys[0])
    (other / "models" / "swap.ply").rename(plys[1])
    out = tmp_path / "e"
    assert main(["eval", str(trained), "--data", str(other), "--split", "train", "--out", str(out)]) == 2
    assert f"error: object {first} (" in capsys.readouterr().err
    assert not out.exists()


def test_eval_warns_once_per_annotated_id_without_a_model(trained, tiny_root, tmp_path):
    other = tmp_path / "unknown"
    shutil.copytree(tiny_root, other)
    [gt_path] = (other / "train").glob("*/scene_gt.json")
    gt = json.loads(gt_path.read_text())
    for instances in gt.values():
        instances[0]["obj_id"] = 99
    gt_path.write_text(json.dumps(gt))
    args = ["eval", str(trained), "--data", str(other), "--split", "train", "--out", str(tmp_path / "e")]
    with pytest.warns(UserWarning, match=f"{len(gt)} instance\\(s\\) of obj_id 99 have no model") as caught:
        assert main(args + ["--strategies", "NF"]) == 0
    assert len([w for w in caught if "obj_id 99" in str(w.message)]) == 1


def test_compare_writes_the_table_the_keypoints_and_the_fine_tuning_log(trained, tiny_root, tmp_path, capsys):
    recipe = tmp_path / "e2e_tiny.toml"
    recipe.write_text(
        'name = "e2e_tiny"\n[model]\nbackbone = "tiny"\n'
        "[data]\nimage_width = 128\nimage_height = 96\ninput_width = 128\ninput_height = 96\n"
        '[optim]\nepochs = 1\nbatch_size = 2\noptimizer = "adam"\nlr = 1e-5\n'
        "[e2e]\nmin_cells = 2\nloss_cap = 1e-9\n"  # every used instance capped: pose_capped == pose_used
    )
    results = tmp_path / "results.md"
    args = ["compare", "--baseline", str(trained), "--recipe", str(recipe), "--data", str(tiny_root)]
    args += ["--split", "train"]
    assert main(args + ["--out", str(tmp_path / "cmp"), "--results", str(results), "--conf-threshold", "0"]) == 0
    text = results.read_text()
    for label in ("| baseline | B-10 |", "| baseline | wpnp |", "| fine-tuned | B-10 |", "| fine-tuned | wpnp |"):
        assert label in text, label
    assert "| model | seg acc | kp err px |" in text
    assert (tmp_path / "cmp" / "eval_fine-tuned" / "keypoints.md").is_file()
    with (tmp_path / "cmp" / "finetune" / "history.csv").open() as f:
        (log,) = list(csv.DictReader(f))
    assert float(log["pose_capped"]) == float(log["pose_used"]) > 0
    assert "| epoch | loss_pose | pose_seen | pose_used | pose_capped |" in text
    assert 'name = "e2e_tiny"' in text
    assert (
        "| baseline | B-10 |" in text
        and "| model | strategy | REP-5px | ADD-0.1d | gained | lost | McNemar p |" in text
    )
    reference = next(line for line in text.splitlines() if line.startswith("| baseline | B-10 |"))
    assert reference.split("|")[5:8] == [" 0 ", " 0 ", " 1.0 "]  # B-10 against itself
    # a given fine-tuned checkpoint is evaluated as it is: no second fine-tuning, its own log
    shipped = tmp_path / "cmp" / "finetune" / "checkpoint.pt"
    again = tmp_path / "again.md"
    from e2e_segpose.reports.comparison import ablation_block, with_ablation_block

    again.write_text(with_ablation_block("an old page\n", "## Ablation\n\n| kept |\n"))  # compare keeps it
    args = ["compare", "--baseline", str(trained), "--finetuned", str(shipped), "--data", str(tiny_root)]
    args += ["--split", "train", "--out", str(tmp_path / "cmp2"), "--results", str(again), "--conf-threshold", "0"]
    assert main(args + ["--strategies", "B-10,wpnp,wpnp-oracle"]) == 0  # as `make compare` runs it
    assert not (tmp_path / "cmp2" / "finetune").exists()
    rerun = again.read_text()
    assert f"fine-tuned checkpoint `{shipped}`" in rerun and "| fine-tuned | wpnp |" in rerun
    assert "| baseline | wpnp-oracle |" in rerun and "| fine-tuned | wpnp-oracle |" in rerun
    assert table_rows(rerun) == table_rows(text)
    assert ablation_block(rerun) == "## Ablation\n\n| kept |\n" and "an old page" not in rerun


def table_rows(text: str) -> list[str]:
    """The B-10 and wpnp rows of the first Markdown table of ``text`` without the timing column."""
    lines = [
        line
        for line in text.splitlines()
        if line.startswith(("| baseline |", "| fine-tuned |")) and line.split("|")[2].strip() in ("B-10", "wpnp")
    ]
    return ["|".join(cell for k, cell in enumerate(line.split("|")) if k != 8) for line in lines[:4]]


def test_counts_are_worded_in_the_right_number():
    from e2e_segpose.commands._shared import counted

    assert (counted(1, "pose"), counted(0, "image"), counted(3, "epoch")) == ("1 pose", "0 images", "3 epochs")


def test_predict_keys_images_of_one_name_by_their_folders(trained, tiny_root, tmp_path):
    rgb = sorted((tiny_root / "train" / "000000" / "rgb").iterdir())
    for folder, source in (("a", rgb[0]), ("b", rgb[1])):
        (tmp_path / folder).mkdir()
        shutil.copyfile(source, tmp_path / folder / "x.jpg")
    out = tmp_path / "pred"
    assert (
        main(["predict", str(trained), str(tmp_path / "a/x.jpg"), str(tmp_path / "b/x.jpg"), "--out", str(out)]) == 0
    )
    assert list(json.loads((out / "poses.json").read_text())) == ["a/x.jpg", "b/x.jpg"]
    assert (out / "a" / "x_fig3.png").is_file() and (out / "b" / "x_fig3.png").is_file()


def test_predict_passes_its_conf_threshold_to_the_fusion(trained, tiny_root, tmp_path, monkeypatch):
    import e2e_segpose.predict

    seen = []
    real_estimate_all = e2e_segpose.predict.estimate_all

    def spy(*args, configs, **kwargs):
        seen.extend(c.conf_threshold for c in configs)
        return real_estimate_all(*args, configs=configs, **kwargs)

    monkeypatch.setattr(e2e_segpose.predict, "estimate_all", spy)
    image = sorted((tiny_root / "train" / "000000" / "rgb").iterdir())[0]
    assert main(["predict", str(trained), str(image), "--out", str(tmp_path / "p"), "--conf-threshold", "0.2"]) == 0
    assert seen == [0.2]


def test_a_failed_predict_leaves_no_out_folder(trained, tmp_path, capsys):
    from PIL import Image

    wrong = tmp_path / "wrong.png"
    Image.fromarray(np.zeros((50, 70, 3), np.uint8)).save(wrong)
    assert main(["predict", str(trained), str(wrong), "--out", str(tmp_path / "p" / "q")]) == 2
    assert "70x50" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


TINY_TOML = (
    'name = "tiny"\n[model]\nbackbone = "tiny"\n'
    "[data]\nimage_width = 128\nimage_height = 96\ninput_width = 128\ninput_height = 96\n"
    "[optim]\nepochs = 1\nbatch_size = 2\n"
)


def test_a_training_error_starts_on_a_line_of_its_own(tiny_root, tmp_path, capsys):
    data = tmp_path / "data"
    shutil.copytree(tiny_root, data)
    image = sorted((data / "train" / "000000" / "rgb").iterdir())[-1]
    image.write_bytes(image.read_bytes()[:300])  # read in the middle of a progress bar
    (tmp_path / "tiny.toml").write_text(TINY_TOML)
    assert main(["train", str(tmp_path / "tiny.toml"), "--data", str(data), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("segpose train: error:") == 1
    before = err[: err.index("segpose train: error:")]
    assert before == "" or before[-1] in "\r\n", repr(err)  # not glued to the bar's text
    assert f"cannot decode image {image}" in err
    assert not (tmp_path / "run").exists()


def test_demo_with_a_pretrained_checkpoint_reports_what_it_ran(trained, tmp_path, capsys):
    recipe = tmp_path / "tiny.toml"
    recipe.write_text(TINY_TOML)
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--recipe", str(recipe), "--n-train", "2", "--n-test", "1", "--workers", "1"]
    assert main(args + ["--pretrained", str(trained), "--strategies", "NF,oracle", "--figures", "1"]) == 0
    assert sorted(p.name for p in (out / "report" / "figures").iterdir()) == [
        "test_0000_NF.png",
        "test_0000_oracle.png",
    ]
    readme = (out / "report" / "README.md").read_text()
    assert "2 synthetic images" not in readme and f"installed from `{trained}`" in readme

    from e2e_segpose.model import load_checkpoint, save_checkpoint

    other = load_checkpoint(trained)
    with torch.no_grad():
        next(other.network.parameters()).add_(1.0)
    save_checkpoint(tmp_path / "other.pt", other)
    capsys.readouterr()
    assert main(args + ["--pretrained", str(tmp_path / "other.pt")]) == 2
    assert "already holds other weights" in capsys.readouterr().err


def test_eval_on_a_full_disk_is_one_line_and_leaves_no_empty_table(trained, tiny_root, tmp_path, monkeypatch, capsys):
    from faults import fill_disk

    out = tmp_path / "eval"
    fill_disk(monkeypatch, out)
    args = ["eval", str(trained), "--data", str(tiny_root), "--split", "train", "--out", str(out)]
    assert main(args + ["--strategies", "NF"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and f"cannot write {out / 'table_NF.csv'}: No space left on device" in err
    assert not out.exists() or not any(out.iterdir())  # no file at all, so no empty one


def test_a_second_predict_into_one_out_removes_the_first_ones_figures_only(trained, tiny_root, tmp_path, capsys):
    first, second = sorted((tiny_root / "train" / "000000" / "rgb").iterdir())[:2]
    out = tmp_path / "pred"
    assert main(["predict", str(trained), str(first), "--out", str(out)]) == 0
    (out / "notes.txt").write_text("the user's")
    assert main(["predict", str(trained), str(second), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(["notes.txt", "poses.json", f"{second.stem}_fig3.png"])
    assert list(json.loads((out / "poses.json").read_text())) == [second.name]
    assert "removed the 1 figure of the previous predict" in capsys.readouterr().out


def test_the_ablation_block_of_a_results_page_survives_a_rewrite(tmp_path):
    from e2e_segpose.reports.comparison import ABLATION_MARKERS, ablation_block, with_ablation_block

    page = with_ablation_block("# Baseline vs end-to-end fine-tuning\n\ntable\n", "## Ablation\n\n| a |\n")
    assert page.count(ABLATION_MARKERS[0]) == 1 and ablation_block(page) == "## Ablation\n\n| a |\n"
    again = with_ablation_block(page.replace("table", "new table"), "## Ablation\n\n| b |\n")
    assert "new table" in again and "| a |" not in again and ablation_block(again) == "## Ablation\n\n| b |\n"
    assert ablation_block("no block here") is None


def test_finetune_seed_and_epochs_override_the_recipe(tmp_path, monkeypatch):
    """`--seed` and `--epochs` reach the training as the recipe's values (saved with it beside the checkpoint)."""
    import e2e_segpose.train.finetune

    seen = {}

    def capture(checkpoint, recipe, config, data_root, out_dir, **kwargs):
        seen["recipe"] = recipe
        return [{"epoch": 1, "loss": 0.0}]

    monkeypatch.setattr(e2e_segpose.train.finetune, "finetune", capture)
    (tmp_path / "base.pt").write_bytes(b"")
    (tmp_path / "data").mkdir()
    args = ["finetune", str(tmp_path / "base.pt"), "e2e_demo", "--data", str(tmp_path / "data")]
    assert main([*args, "--out", str(tmp_path / "a"), "--seed", "7", "--epochs", "1"]) == 0
    assert (seen["recipe"].seed, seen["recipe"].optim.epochs) == (7, 1)
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    assert (seen["recipe"].seed, seen["recipe"].optim.epochs) == (0, 2)  # e2e_demo.toml's own

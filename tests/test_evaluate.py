"""Evaluation: estimates matched to the ground truth, and several fusion settings scored on one network pass."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from e2e_segpose.bop_results import read_bop_results
from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.evaluate import Evaluation, evaluate, match_estimates
from e2e_segpose.fusion.types import FusionConfig, PoseEstimate
from e2e_segpose.model import SegPoseNet
from e2e_segpose.reports.tables import write_bop_files


def test_estimates_are_matched_to_the_right_instances(tiny_root):
    dataset = BopDataset(tiny_root, "train")
    sample, objects = dataset[0], dataset.objects
    # perfect estimates listed in reverse order, plus one spurious estimate of an absent object
    present = {inst.obj_id for inst in sample.instances}
    absent = next(o.obj_id for o in objects if o.obj_id not in present)
    estimates = [
        PoseEstimate(i.obj_id, i.R.copy(), i.t.copy(), 1.0, 1, 8, np.arange(8)) for i in reversed(sample.instances)
    ]
    # a worse second estimate of the first instance's object, listed first: the better one must win
    first = sample.instances[0]
    estimates.insert(0, PoseEstimate(first.obj_id, first.R.copy(), first.t + 0.05, 1.0, 1, 8, np.arange(8)))
    estimates.append(PoseEstimate(absent, np.eye(3), np.array([0, 0, 1.0]), 1.0, 1, 8, np.arange(8)))
    results = match_estimates(sample, estimates, objects)
    assert [r.obj_id for r in results] == [i.obj_id for i in sample.instances]
    assert all(r.add_m == pytest.approx(0, abs=1e-12) and r.rep_px == pytest.approx(0, abs=1e-9) for r in results)
    missed = match_estimates(sample, estimates[1:2], objects)
    assert sum(r.detected for r in missed) == 1 and len(missed) == len(sample.instances)


def _seeing_model(num_objects: int) -> SegPoseNet:
    torch.manual_seed(0)
    model = SegPoseNet(num_objects, backbone="tiny")
    with torch.no_grad():  # untrained, it calls every cell background: make it see random objects instead
        model.seg_stream.out.conv.bias[0] = -10.0
        model.seg_stream.out.conv.weight.mul_(100.0)
    return model


def test_settings_scored_on_one_network_pass_equal_settings_evaluated_apart(tiny_root):
    """The demo's two keypoint-confidence thresholds (and a third setting that detects otherwise)."""
    dataset = BopDataset(tiny_root, "train")
    objects, samples = dataset.objects, [dataset[0], dataset[1]]
    model = _seeing_model(len(objects))
    configs = [
        FusionConfig(class_threshold=0.0),
        FusionConfig(class_threshold=0.0, conf_threshold=0.0),
        FusionConfig(class_threshold=0.1, conf_threshold=0.0),
    ]
    strategies = ["NF", "B-10", "oracle"]
    calls = []
    model.register_forward_hook(lambda *_: calls.append(1))
    together = evaluate(model, samples, objects, input_size=(128, 96), strategies=strategies, configs=configs)
    assert len(calls) == len(samples)  # one network pass per image for all three settings
    assert together[0].network_ms == together[1].network_ms
    assert sum(r.detected for r in together[1].strategies["NF"].results) > 0
    for config, scored in zip(configs, together):
        [alone] = evaluate(model, samples, objects, input_size=(128, 96), strategies=strategies, configs=[config])
        assert scored.images == alone.images == len(samples)
        assert scored.keypoints.rows() == alone.keypoints.rows()
        for name in strategies:
            assert scored.strategies[name].results == alone.strategies[name].results, (config, name)
    with pytest.raises(ValueError, match="configs"):
        evaluate(model, samples, objects, input_size=(128, 96), configs=[])


@pytest.mark.parametrize("strategies, match", [([], "at least one"), (["NF", "nf"], "duplicates")])
def test_strategy_lists_are_checked_before_any_work(tiny_root, strategies, match):
    dataset = BopDataset(tiny_root, "train")
    model = SegPoseNet(len(dataset.objects), backbone="tiny")
    with pytest.raises(ValueError, match=match):
        evaluate(model, [dataset[0]], dataset.objects, input_size=(128, 96), strategies=strategies)


def test_bop_rows_are_each_strategys_estimates_timed_per_image(tiny_root, tmp_path, monkeypatch):
    import e2e_segpose.evaluate

    dataset = BopDataset(tiny_root, "train")
    objects, samples = dataset.objects, [dataset[0], dataset[1]]
    scored = []
    real_score = e2e_segpose.evaluate.estimate_all

    def spy(*args, **kwargs):
        scored.append(real_score(*args, **kwargs))
        return scored[-1]

    monkeypatch.setattr(e2e_segpose.evaluate, "estimate_all", spy)
    configs = [FusionConfig(class_threshold=0.0, conf_threshold=0.0), FusionConfig(class_threshold=0.0)]
    strategies = ["NF", "B-10"]
    evaluations = evaluate(
        _seeing_model(len(objects)),
        samples,
        objects,
        input_size=(128, 96),
        strategies=strategies,
        configs=configs,
        bop_rows=True,
    )
    assert len(scored) == len(samples)
    for c, evaluation in enumerate(evaluations):
        assert list(evaluation.bop_rows) == strategies
        for name, rows in evaluation.bop_rows.items():
            expected = [
                (sample, pose, 1e-3 * network_ms + image[c].detection_seconds + image[c].seconds[name])
                for sample, image, network_ms in zip(samples, scored, evaluation.network_ms)
                for pose in image[c].poses[name][0]
            ]
            assert len(rows) == len(expected) > 0, (c, name)
            for row, (sample, pose, seconds) in zip(rows, expected):
                assert (row.scene_id, row.im_id, row.obj_id) == (sample.scene_id, sample.im_id, pose.obj_id)
                assert row.score == pose.score and row.time == seconds > 0
                np.testing.assert_array_equal(row.R, pose.R)
                np.testing.assert_array_equal(row.t, pose.t)

    written = write_bop_files(evaluations[0], tmp_path / "segpose_tiny-test.csv")
    assert [p.name for p in written] == ["segpose-NF_tiny-test.csv", "segpose-B10_tiny-test.csv"]
    for path, name in zip(written, strategies):
        back = read_bop_results(path)
        assert [(r.im_id, r.obj_id, r.time) for r in back] == [
            (r.im_id, r.obj_id, r.time) for r in evaluations[0].bop_rows[name]
        ]
        np.testing.assert_allclose([r.t for r in back], [r.t for r in evaluations[0].bop_rows[name]], atol=1e-15)
    alone = Evaluation(objects, {}, bop_rows={"B-10": evaluations[0].bop_rows["B-10"]})
    assert write_bop_files(alone, tmp_path / "one_tiny-test.csv") == [tmp_path / "one_tiny-test.csv"]
    with pytest.raises(ValueError, match="bop_rows=True"):
        write_bop_files(Evaluation(objects, {}), tmp_path / "none_tiny-test.csv")


def test_batches_of_images_score_as_one_image_at_a_time(tiny_root):
    """One network pass per batch; the tables, keypoint diagnostics and hook calls of batch size 1."""
    dataset = BopDataset(tiny_root, "train")
    objects, samples = dataset.objects, [dataset[i] for i in range(3)]
    model = _seeing_model(len(objects))
    calls, seen = [], {1: [], 2: []}
    model.register_forward_hook(lambda _m, inputs, _o: calls.append(len(inputs[0])))
    strategies, config = ["B-10", "wpnp", "oracle"], [FusionConfig(class_threshold=0.0)]
    runs = {
        size: evaluate(
            model,
            samples,
            objects,
            input_size=(128, 96),
            strategies=strategies,
            configs=config,
            batch_size=size,
            on_image=lambda i, small, selections, size=size: seen[size].append(
                (i, small.image.shape, {name: len(c) for name, c in selections.items()})
            ),
        )[0]
        for size in (1, 2)
    }
    assert calls == [1, 1, 1, 2, 1]
    assert seen[1] == seen[2] and [i for i, *_ in seen[2]] == [0, 1, 2] and seen[2][0][1] == (96, 128, 3)
    one, two = runs[1], runs[2]
    assert two.images == 3 and len(two.network_ms) == 3 and two.network_ms[0] == two.network_ms[1]
    assert sum(r.detected for r in two.strategies["B-10"].results) > 0
    for name in strategies:
        a, b = one.strategies[name].results, two.strategies[name].results
        assert [r.detected for r in a] == [r.detected for r in b], name
        errors = [(r.add_m, r.rep_px) for r in a if r.detected], [(r.add_m, r.rep_px) for r in b if r.detected]
        np.testing.assert_allclose(errors[1], errors[0], rtol=1e-4, atol=1e-6)
    for row_one, row_two in zip(one.keypoints.rows(), two.keypoints.rows(), strict=True):
        assert row_two["cells"] == row_one["cells"]
        assert row_two["kp err px"] == pytest.approx(row_one["kp err px"], rel=1e-4)
    with pytest.raises(ValueError, match="batch_size"):
        evaluate(model, samples, objects, input_size=(128, 96), batch_size=0)

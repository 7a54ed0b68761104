"""This project's checkpoints: round trip, weights-only format, atomic writes, refusals."""

from __future__ import annotations

import pickle
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from e2e_segpose.model import SegPoseNet, load_checkpoint, save_checkpoint

OBJECTS = [{"obj_id": 1, "name": "ape"}, {"obj_id": 5, "name": "can"}, {"obj_id": 8, "name": "driller"}]
RECIPE = {"lr": 1e-3, "epochs": 300, "milestones": [0.5, 0.75, 0.9], "augment": {"noise": True, "erase": 0.5}}


@pytest.fixture(scope="module")
def model() -> SegPoseNet:
    torch.manual_seed(3)
    net = SegPoseNet(3, num_keypoints=4, backbone="tiny")
    # Give batch-norm buffers non-default values so the round trip checks them too.
    net.train()
    with torch.no_grad():
        net(torch.rand(2, 3, 64, 64))
    return net.eval()


@pytest.fixture
def saved(model, tmp_path) -> Path:
    return save_checkpoint(tmp_path / "run" / "model.pt", model, recipe=RECIPE, objects=OBJECTS, extra={"epoch": 7})


def test_round_trip_restores_weights_outputs_and_meta(model, saved):
    loaded, meta = load_checkpoint(saved)
    assert not loaded.training
    assert (loaded.num_objects, loaded.num_keypoints, loaded.backbone) == (3, 4, "tiny")
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    images = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        torch.testing.assert_close(loaded(images).kp_offsets, model(images).kp_offsets, rtol=0, atol=0)
    assert meta == {
        "format_version": 1,
        "architecture": {"num_objects": 3, "num_keypoints": 4, "backbone": "tiny"},
        "recipe": RECIPE,
        "objects": OBJECTS,
        "extra": {"epoch": 7},
    }


def _plain_types(value) -> set[type]:
    if isinstance(value, dict):
        assert all(type(key) in (str, int) for key in value)
        return {dict}.union(*(_plain_types(item) for item in value.values()))
    if isinstance(value, (list, tuple)):
        return {type(value)}.union(*(_plain_types(item) for item in value))
    return {type(value)}


def test_file_is_a_plain_weights_only_dict(saved):
    payload = torch.load(saved, weights_only=True)
    assert type(payload) is dict
    assert set(payload) == {"format", "format_version", "architecture", "state_dict", "recipe", "objects", "extra"}
    assert _plain_types(payload) <= {dict, list, tuple, str, int, float, bool, type(None), torch.Tensor}
    assert len(payload["state_dict"]) == len(SegPoseNet(3, 4, "tiny").state_dict())


def test_mappings_become_dicts_and_optimiser_state_round_trips(tmp_path):
    model = SegPoseNet(3, num_keypoints=4, backbone="tiny")
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.reg_stream.out.conv.bias.grad = torch.ones(12)
    optimizer.step()
    recipe = OrderedDict(size=(256, 256), weights=torch.nn.Parameter(torch.ones(2)))
    path = save_checkpoint(tmp_path / "m.pt", model, recipe=recipe, objects=OBJECTS, extra={"optimizer": optimizer.state_dict()})
    payload = torch.load(path, weights_only=True)
    assert type(payload["recipe"]) is dict and payload["recipe"]["size"] == (256, 256)
    assert type(payload["recipe"]["weights"]) is torch.Tensor and payload["recipe"]["weights"].tolist() == [1.0, 1.0]
    restored = torch.optim.Adam(model.parameters(), lr=1e-3)
    restored.load_state_dict(load_checkpoint(path)[1]["extra"]["optimizer"])
    index = [p is model.reg_stream.out.conv.bias for p in model.parameters()].index(True)
    torch.testing.assert_close(restored.state_dict()["state"][index]["exp_avg"], optimizer.state_dict()["state"][index]["exp_avg"])


def test_write_is_atomic(model, saved, monkeypatch):
    before = saved.read_bytes()

    def failing_save(obj, handle):
        handle.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(saved, model, recipe=RECIPE, objects=OBJECTS)
    assert saved.read_bytes() == before
    assert sorted(p.name for p in saved.parent.iterdir()) == ["model.pt"]


def test_overwrite_replaces_the_file(model, saved):
    save_checkpoint(saved, model, recipe={"lr": 0.5}, objects=OBJECTS)
    assert load_checkpoint(saved)[1]["recipe"] == {"lr": 0.5}
    assert sorted(p.name for p in saved.parent.iterdir()) == ["model.pt"]


def _rewrite(path: Path, edit) -> Path:
    payload = torch.load(path, weights_only=True)
    edit(payload)
    torch.save(payload, path)
    return path


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda p: p["architecture"].update(num_objects=4), r"'seg_stream\.out\.conv\.weight' has shape \(4, 64, 1, 1\).*\(5, 64, 1, 1\)"),
        (lambda p: p["architecture"].update(backbone="darknet53"), r"missing key 'encoder\.stem\.conv\.weight'|has shape"),
        (lambda p: p["state_dict"].pop("reg_stream.up16.up.bn.running_mean"), r"missing key 'reg_stream\.up16\.up\.bn\.running_mean'"),
        (lambda p: p["state_dict"].update(extra_head=torch.zeros(2)), r"unexpected key 'extra_head'"),
        (lambda p: p["architecture"].update(backbone="vgg"), r"bad architecture: backbone must be one of"),
        (lambda p: p.update(format_version=99), r"unsupported checkpoint format_version 99"),
        (lambda p: p.pop("format"), r"is not an e2e-segpose checkpoint"),
    ],
    ids=["num_objects", "backbone", "missing", "unexpected", "unknown-backbone", "version", "no-format"],
)
def test_inconsistent_checkpoints_are_refused_naming_the_key(saved, edit, match):
    with pytest.raises(ValueError, match=match):
        load_checkpoint(_rewrite(saved, edit))


def test_foreign_files_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        load_checkpoint(tmp_path / "nothing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="garbage.pt"):
        load_checkpoint(garbage)
    pickled = tmp_path / "pickled.pt"
    pickled.write_bytes(pickle.dumps(np.random.default_rng(0), protocol=2))  # arbitrary objects are not weights-only
    with pytest.raises(ValueError, match="weights-only"):
        load_checkpoint(pickled)
    authors = tmp_path / "occluded-linemod.pth"
    torch.save({"models.0.conv1.weight": torch.zeros(32, 3, 3, 3)}, authors)
    with pytest.raises(ValueError, match="load_authors_checkpoint"):
        load_checkpoint(authors)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"recipe": {"lr": np.float64(0.1)}}, r"recipe\['lr'\] is a float64"),
        ({"extra": {"hist": [1, {"a": object()}]}}, r"extra\['hist'\]\[1\]\['a'\] is a object"),
        ({"recipe": {1.5: 2}}, r"recipe: keys must be str or int"),
        ({"objects": OBJECTS[:2]}, r"list of 3 dicts"),
        ({"objects": [OBJECTS[0]] * 3}, r"distinct"),
        ({"objects": [{"obj_id": "1", "name": "ape"}] + OBJECTS[1:]}, r"objects\[0\] needs an int 'obj_id'"),
    ],
    ids=["numpy-scalar", "object", "key", "count", "duplicate", "id-type"],
)
def test_save_refuses_what_weights_only_cannot_load(model, tmp_path, kwargs, match):
    args = {"recipe": RECIPE, "objects": OBJECTS, **kwargs}
    with pytest.raises(ValueError, match=match):
        save_checkpoint(tmp_path / "bad.pt", model, **args)
    assert list(tmp_path.iterdir()) == []


def test_save_refuses_other_models(tmp_path):
    with pytest.raises(ValueError, match="SegPoseNet"):
        save_checkpoint(tmp_path / "bad.pt", torch.nn.Linear(2, 2), recipe={}, objects=[])  # type: ignore[arg-type]

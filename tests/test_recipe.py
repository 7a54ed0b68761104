"""Recipes as dataclasses: the paper's defaults, validation, the plain-dict round trip of checkpoints."""

import re
from dataclasses import fields

import pytest

from e2e_segpose.recipe import DataConfig, LossConfig, ModelConfig, OptimConfig, Recipe


def test_paper_defaults():
    r = Recipe()
    assert r.data.input_size == (608, 608) and r.data.image_size == (640, 480)
    assert r.optim.lr == 1e-3 and r.optim.momentum == 0.9 and r.optim.weight_decay == 5e-4 and r.optim.batch_size == 8


def test_plain_dict_round_trip_and_absent_keys_take_their_defaults():
    r = Recipe.from_dict({"data": {"symmetric_ids": [10, 11], "input_width": 320}, "optim": {"lr_milestones": [0.5]}})
    assert r.data.symmetric_ids == (10, 11) and r.data.input_size == (320, 608) and r.optim.lr_milestones == (0.5,)
    assert Recipe.from_dict(r.to_dict()) == r
    older = r.to_dict()
    del older["data"]["canonical_symmetric"], older["optim"]["precision"], older["loss"]
    assert Recipe.from_dict(older) == r


def test_unknown_keys_and_bad_sizes_are_errors():
    with pytest.raises(ValueError, match="lrr"):
        Recipe.from_dict({"optim": {"lrr": 1.0}})
    with pytest.raises(ValueError, match="unknown table"):
        Recipe.from_dict({"optimiser": {}})
    with pytest.raises(ValueError, match="input_width"):
        Recipe.from_dict({"data": {"input_width": 600}})


@pytest.mark.parametrize(
    "table, key, value",
    [("optim", "precision", "fp16"), ("optim", "channels_last", "yes"), ("data", "canonical_symmetric", 1)],
)
def test_bad_compute_and_target_settings_are_errors(table, key, value):
    with pytest.raises(ValueError, match=key):
        Recipe.from_dict({table: {key: value}})


def _every_field():
    """``(table, key, wrong value)`` of every recipe field (``table`` None at the top level): a number
    for a string, a string for anything else."""
    tables = {"model": ModelConfig, "data": DataConfig, "optim": OptimConfig, "loss": LossConfig}
    for f in fields(Recipe):
        keys = [(f.name, key) for key in fields(tables[f.name])] if f.name in tables else [(None, f)]
        yield from ((table, key.name, 1 if key.type == "str" else "fast") for table, key in keys)


@pytest.mark.parametrize("table, key, wrong", list(_every_field()))
def test_a_value_of_the_wrong_type_is_refused_naming_its_key(table, key, wrong):
    raw = {key: wrong} if table is None else {table: {key: wrong}}
    where = "recipe" if table is None else f"recipe [{table}]"
    with pytest.raises(ValueError, match=re.escape(f"{where} {key} must be ") + ".*" + re.escape(f"got {wrong!r}")):
        Recipe.from_dict(raw)


def test_values_are_stored_as_their_annotation_holds_them():
    r = Recipe.from_dict({"optim": {"lr": 1, "lr_milestones": [1]}, "data": {"symmetric_ids": [3]}})
    assert isinstance(r.optim.lr, float) and r.optim.lr_milestones == (1.0,) and r.data.symmetric_ids == (3,)
    with pytest.raises(ValueError, match=r"\[model\] num_keypoints must be an integer, got True"):
        Recipe.from_dict({"model": {"num_keypoints": True}})
    with pytest.raises(ValueError, match=r"\[loss\] tau must be a finite number, got nan"):
        Recipe.from_dict({"loss": {"tau": float("nan")}})

"""Recipes as dataclasses: the paper's defaults, validation, the plain-dict round trip of checkpoints."""

import pytest

from e2e_segpose.recipe import Recipe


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

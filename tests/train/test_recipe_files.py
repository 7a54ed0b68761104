"""The shipped recipe files and recipe files on disk; the paper's learning-rate schedule."""

import pytest

from e2e_segpose.recipe import OptimConfig, Recipe
from e2e_segpose.train.baseline import step_decay
from e2e_segpose.train.recipe_files import load_recipe


def test_step_decay_divides_by_ten_at_50_75_90_percent():
    lr = step_decay(OptimConfig(epochs=300))
    assert lr(0) == pytest.approx(1e-3) and lr(149) == pytest.approx(1e-3)
    assert lr(150) == pytest.approx(1e-4) and lr(224) == pytest.approx(1e-4)
    assert lr(225) == pytest.approx(1e-5)
    assert lr(270) == pytest.approx(1e-6) and lr(299) == pytest.approx(1e-6)


@pytest.mark.parametrize(
    "name, epochs, backbone", [("lmo", 300, "darknet53"), ("ycbv", 30, "darknet53"), ("demo", None, "tiny-wide-deep8")]
)
def test_shipped_recipes_load(name, epochs, backbone):
    r = load_recipe(name)
    assert r.model.backbone == backbone
    if epochs is not None:
        assert r.optim.epochs == epochs and (r.data.input_width, r.data.input_height) == (608, 608)
    assert Recipe.from_dict(r.to_dict()) == r


def test_bad_and_missing_files_are_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[optim\nlr = ")
    with pytest.raises(ValueError, match="bad.toml"):
        load_recipe(bad)
    with pytest.raises(FileNotFoundError, match="nope"):
        load_recipe("nope")


def test_paper_recipes_keep_the_paper_settings():
    """Float32, plain memory layout and annotated poses, unless a recipe asks otherwise."""
    for name in ("lmo", "ycbv"):
        r = load_recipe(name)
        assert (r.optim.precision, r.optim.channels_last, r.data.canonical_symmetric) == ("fp32", False, False)

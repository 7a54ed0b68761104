"""Strategy names and fusion settings."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from e2e_segpose.fusion.types import FusionConfig, Strategy, parse_strategy


def test_strategy_names_parse_case_insensitively():
    assert parse_strategy("NF") == Strategy("NF")
    assert parse_strategy("hc") == Strategy("HC")
    assert parse_strategy("B-10") == Strategy("B", 10)
    assert parse_strategy(" b-5 ") == Strategy("B", 5)
    assert parse_strategy("Oracle") == Strategy("oracle")
    assert str(parse_strategy("b-3")) == "B-3"


def test_wpnp_names():
    assert parse_strategy("wpnp") == Strategy("wpnp", 10)
    assert parse_strategy("WPnP-5") == Strategy("wpnp", 5)
    assert str(parse_strategy("wpnp")) == "wpnp" and str(parse_strategy("wpnp-3")) == "wpnp-3"
    assert parse_strategy("WPnP-Oracle") == Strategy("wpnp-oracle", 10)
    assert str(parse_strategy("wpnp-oracle-5")) == "wpnp-oracle-5"
    oracle, weighted = parse_strategy("wpnp-oracle").spec, parse_strategy("wpnp").spec
    assert oracle.needs_ground_truth and oracle.selection == "confident" and oracle.refined
    assert not weighted.needs_ground_truth


@pytest.mark.parametrize("name", ["B-0", "B10", "best", "B-x", "", "NF-2"])
def test_unknown_strategy_is_a_value_error_listing_the_valid_forms(name):
    with pytest.raises(ValueError, match="valid forms.*NF.*HC.*B-<n>.*oracle"):
        parse_strategy(name)


def test_settings_are_checked_and_name_what_detection_reads():
    with pytest.raises(ValueError, match="min_correspondences"):
        FusionConfig(min_correspondences=3)
    with pytest.raises(ValueError, match="radius"):
        FusionConfig(radius=0.0)
    for name in ("class_threshold", "conf_threshold", "min_cell_prob"):
        for bad in (7.0, -0.1, float("nan")):
            with pytest.raises(ValueError, match=name):
                FusionConfig(**{name: bad})
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="wpnp_max_iters"):
            FusionConfig(wpnp_max_iters=bad)
    # the keypoint-confidence threshold and the RANSAC settings do not change the instances
    assert FusionConfig(conf_threshold=0.0, ransac_iterations=5).detection == FusionConfig().detection
    assert FusionConfig(class_threshold=0.1).detection != FusionConfig().detection


def test_the_settings_table_of_the_fusion_doc_gives_every_field_with_its_default():
    doc = (Path(__file__).resolve().parents[2] / "docs" / "fusion.md").read_text()
    table = doc.split("## Settings (`FusionConfig`)", 1)[1].split("\n## ", 1)[0]
    documented = {}
    for line in table.splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        names = re.findall(r"`(\w+)`", cells[0])
        if names and len(cells) >= 2:
            values = [value.strip().strip('"') for value in cells[1].split(",")]
            assert len(values) == len(names), line
            documented.update(zip(names, values))
    defaults = {field.name: str(field.default) for field in dataclasses.fields(FusionConfig)}
    assert documented == defaults

"""Threshold suggestion from the data."""

from __future__ import annotations

import numpy as np
import pytest

from processing.errors import InvalidCloudError, InvalidParameterError
from processing.synthetic import building_geometry, generate_building
from processing.thresholds import ThresholdSuggestion, suggest_thresholds


@pytest.mark.parametrize("noise", [0.002, 0.005, 0.01])
def test_noise_level_is_measured(noise):
    cloud = generate_building(60_000, kind="hall", noise=noise, rng=2)
    suggestion = suggest_thresholds(cloud, rng=0)
    assert isinstance(suggestion, ThresholdSuggestion)
    assert suggestion.noise_level == pytest.approx(noise, rel=0.25)
    assert suggestion.distance_threshold == pytest.approx(3.5 * suggestion.noise_level, rel=1e-6)


@pytest.mark.parametrize("kind", ["temple", "hall"])
def test_height_thresholds_sit_just_below_the_levels(kind):
    cloud = generate_building(80_000, kind=kind, rng=3)
    suggestion = suggest_thresholds(cloud, rng=0)
    geometry = building_geometry(kind)
    expected = (
        [geometry.platform_top, geometry.roof_underside]
        if kind == "temple"
        else [geometry.roof_underside]
    )
    assert len(suggestion.height_thresholds) == len(expected)
    for threshold, level in zip(suggestion.height_thresholds, expected, strict=True):
        assert level - 0.1 < threshold < level
    assert suggestion.levels[0] == pytest.approx(0.0, abs=0.02)


def test_reproducible_with_seed():
    cloud = generate_building(40_000, kind="temple", rng=3)
    assert suggest_thresholds(cloud, rng=5) == suggest_thresholds(cloud, rng=5)


def test_subsamples_large_clouds():
    cloud = generate_building(120_000, kind="hall", rng=3)
    small = suggest_thresholds(cloud, rng=0, sample=10_000)
    assert small.height_thresholds[0] == pytest.approx(4.97, abs=0.05)


def test_bad_input():
    with pytest.raises(InvalidCloudError):
        suggest_thresholds(np.zeros((10, 3)))
    with pytest.raises(InvalidCloudError):
        suggest_thresholds(np.full((100, 3), np.nan))
    with pytest.raises(InvalidParameterError):
        suggest_thresholds(np.random.default_rng(0).random((100, 3)), sample=10)

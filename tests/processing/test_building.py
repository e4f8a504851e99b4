"""Building segmentation: planes + height bands -> structural classes (PAPERS.md §1)."""

from __future__ import annotations

import numpy as np
import pytest

from processing.building import BuildingParams, BuildingSegmentation, segment_building
from processing.classes import BuildingClass
from processing.errors import InvalidCloudError, InvalidParameterError, OperationCancelled
from processing.metrics import compare_labels
from processing.ransac import PlaneParams
from processing.synthetic import TRUTH, building_geometry, generate_building
from processing.thresholds import suggest_thresholds

N_POINTS = 150_000


@pytest.fixture(scope="module", params=["temple", "hall"])
def building(request):
    return generate_building(
        N_POINTS, kind=request.param, noise=0.005, outlier_fraction=0.01, rng=11
    )


def _known_params(kind: str) -> BuildingParams:
    return BuildingParams(
        planes=PlaneParams(distance_threshold=0.02),
        height_thresholds=building_geometry(kind).height_thresholds(),
    )


def _kind(cloud) -> str:
    return cloud.name.split()[0]


def test_known_thresholds_label_99_percent_correctly(building):
    seg = segment_building(building, _known_params(_kind(building)), rng=0)
    result = compare_labels(seg.labels, building.fields[TRUTH])
    assert result.overall_accuracy >= 0.99, result.confusion
    # Every structural class is found well, not only the big ones.
    for code in set(result.classes) - {BuildingClass.NOISE}:
        assert result.quality[code] > 0.9, (BuildingClass(code).name, result.quality[code])


def test_suggested_thresholds_label_99_percent_correctly(building):
    suggestion = suggest_thresholds(building, rng=0)
    params = BuildingParams(
        planes=PlaneParams(distance_threshold=suggestion.distance_threshold),
        height_thresholds=suggestion.height_thresholds,
    )
    seg = segment_building(building, params, rng=0)
    assert compare_labels(seg.labels, building.fields[TRUTH]).overall_accuracy >= 0.99


def test_outliers_are_rejected(building):
    seg = segment_building(building, _known_params(_kind(building)), rng=0)
    truth = building.fields[TRUTH]
    outliers = truth == BuildingClass.NOISE
    assert (seg.labels[outliers] == BuildingClass.NOISE).mean() > 0.85
    # ... and few surface points are thrown away as noise.
    assert (seg.labels[~outliers] == BuildingClass.NOISE).mean() < 0.003


def test_result_fields(building):
    seg = segment_building(building, _known_params(_kind(building)), rng=0)
    n = len(building)
    assert isinstance(seg, BuildingSegmentation)
    assert seg.labels.shape == (n,) and seg.labels.dtype == np.int32
    assert seg.band.shape == (n,) and seg.band.dtype == np.int8
    assert seg.height.shape == (n,)
    assert seg.ground is not None and seg.ground.normal[2] > 0.99
    # The ground is the z = 0 apron: heights are z.
    on_surface = building.fields[TRUTH] != BuildingClass.NOISE
    np.testing.assert_allclose(seg.height[on_surface], building.points[on_surface, 2], atol=0.02)
    counts = seg.counts()
    assert sum(counts.values()) == n
    assert set(counts) == set(seg.class_names)
    assert seg.class_names[BuildingClass.WALL] == "Wall"
    assert len(seg.plane_kind) == seg.planes.n_planes
    bands = len(_known_params(_kind(building)).height_thresholds) + 1
    assert set(np.unique(seg.band)) <= set(range(bands))


def test_same_seed_same_labels():
    cloud = generate_building(30_000, kind="temple", rng=4)
    params = _known_params("temple")
    first = segment_building(cloud, params, rng=8)
    second = segment_building(cloud, params, rng=8)
    np.testing.assert_array_equal(first.labels, second.labels)


def test_without_thresholds_only_planes_and_noise_are_labelled():
    cloud = generate_building(30_000, kind="hall", rng=4)
    seg = segment_building(
        cloud, BuildingParams(planes=PlaneParams(distance_threshold=0.02)), rng=0
    )
    assert (seg.band == 0).all()
    labels = set(np.unique(seg.labels).tolist())
    assert BuildingClass.COLUMN not in labels and BuildingClass.BASE not in labels
    assert {BuildingClass.FLOOR, BuildingClass.WALL, BuildingClass.UNASSIGNED} <= labels
    columns = cloud.fields[TRUTH] == BuildingClass.COLUMN
    assert (seg.labels[columns] == BuildingClass.UNASSIGNED).mean() > 0.9


def test_cancel_raises():
    cloud = generate_building(20_000, kind="hall", rng=1)
    calls = []

    def cancel() -> bool:
        calls.append(1)
        return len(calls) > 3

    with pytest.raises(OperationCancelled):
        segment_building(cloud, _known_params("hall"), rng=0, cancel=cancel)


def test_progress_reaches_one():
    cloud = generate_building(20_000, kind="hall", rng=1)
    seen = []
    segment_building(cloud, _known_params("hall"), rng=0, progress=lambda f, m: seen.append(f))
    assert seen[-1] == 1.0 and seen == sorted(seen)


@pytest.mark.parametrize(
    "points",
    [np.zeros((0, 3)), np.ones((5, 4)), np.array([[0, 0, 0], [1, 0, np.nan], [0, 1, 0.0]])],
    ids=["empty", "wrong shape", "nan"],
)
def test_bad_points_raise_our_error(points):
    with pytest.raises(InvalidCloudError):
        segment_building(points)


@pytest.mark.parametrize(
    "changes",
    [
        {"height_thresholds": (0.0, 5.0)},
        {"height_thresholds": (-1.0,)},
        {"height_thresholds": (2.0, 2.0)},
        {"height_thresholds": (float("nan"),)},
        {"height_thresholds": ("high",)},
        {"horizontal_tolerance": 0.0},
        {"vertical_tolerance": 60.0},
        {"min_plane_width": -0.1},
        {"noise_neighbours": 1},
        {"noise_factor": 0.5},
        {"ground_min_fraction": 0.0},
        {"planes": "fast"},
    ],
)
def test_invalid_params_raise(changes):
    with pytest.raises(InvalidParameterError):
        BuildingParams(**changes)


def test_thresholds_are_stored_sorted():
    assert BuildingParams(height_thresholds=(6.0, 0.5)).height_thresholds == (0.5, 6.0)

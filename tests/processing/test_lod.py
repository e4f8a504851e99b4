"""Level of detail: budgets, coarse-to-fine nesting, full reach, culling, speed."""

from __future__ import annotations

import time

import numpy as np
import pytest

from processing.errors import InvalidCloudError, InvalidParameterError, OperationCancelled
from processing.lod import LodCamera, LodParams, build_lod


def walls(n: int, seed: int = 0) -> np.ndarray:
    """Four walls and a floor of a 60 x 40 x 12 m hall, densest near one corner (like a scan)."""
    rng = np.random.default_rng(seed)
    side = rng.integers(0, 5, n)
    u, v = rng.random(n) ** 2, rng.random(n)  # squared: density falls off along u
    points = np.empty((n, 3))
    points[:, 0] = np.select([side == 0, side == 1], [0.0, 60.0], u * 60.0)
    points[:, 1] = np.select([side == 2, side == 3], [0.0, 40.0], v * 40.0)
    points[:, 2] = np.where(side == 4, 0.0, rng.random(n) * 12.0)
    walls_xy = side < 2
    points[walls_xy, 1] = u[walls_xy] * 40.0
    return points + rng.normal(0.0, 0.01, (n, 3))


@pytest.fixture(scope="module")
def hall():
    points = walls(400_000)
    return points, build_lod(points, LodParams(chunk_bits=3), rng=1)


def test_every_budget_is_respected_and_the_finest_level_reaches_every_point(hall):
    points, lod = hall
    for budget in (0, 1, 500, 20_000, 123_457, 399_999):
        assert len(lod.select(budget)) <= budget
    everything = lod.select(len(points)).indices()
    assert len(everything) == len(points)
    np.testing.assert_array_equal(np.sort(everything), np.arange(len(points)))
    # A selection's coordinates are the input's, in float32.
    selection = lod.select(5_000)
    np.testing.assert_allclose(selection.points(), points[selection.indices()], atol=1e-4)


def test_levels_are_nested_so_a_larger_budget_keeps_the_coarse_points(hall):
    _, lod = hall
    counts = lod.level_counts()
    assert np.all(np.diff(counts) >= 0) and counts[-1] == len(lod)
    # Level L holds one point per voxel of chunk/2**L: about 4x the level before on surfaces.
    assert counts[4] > 3 * counts[3]
    previous = None
    for level in range(2, lod.n_levels):
        chosen = set(lod.select(int(counts[level])).indices().tolist())
        assert len(chosen) <= counts[level]
        if previous is not None:
            # Everything a smaller budget drew is still drawn: coarse levels come first.
            assert previous <= chosen
        previous = chosen


def test_a_coarse_selection_is_spatially_even_not_just_the_dense_corner(hall):
    points, lod = hall
    chosen = points[lod.select(20_000).indices()]
    # The input is 4x denser at x < 15 m than at x > 45 m on the floor; the voxel levels
    # flatten that out (one point per voxel).
    floor = chosen[np.abs(chosen[:, 2]) < 0.05]
    near = np.count_nonzero(floor[:, 0] < 15.0)
    far = np.count_nonzero(floor[:, 0] > 45.0)
    floor_in = points[np.abs(points[:, 2]) < 0.05]
    ratio_in = np.count_nonzero(floor_in[:, 0] < 15.0) / np.count_nonzero(floor_in[:, 0] > 45.0)
    assert ratio_in > 3.0
    assert near / far < 1.5


def test_the_camera_culls_what_is_behind_it_and_refines_what_is_near(hall):
    points, lod = hall
    # Standing at x=5 looking along +x with a 60 degree frustum: x < 5 is behind.
    position = np.array([5.0, 20.0, 6.0])
    planes = np.array(
        [
            [np.sin(np.pi / 3), np.cos(np.pi / 3), 0.0, 0.0],
            [np.sin(np.pi / 3), -np.cos(np.pi / 3), 0.0, 0.0],
            [np.sin(np.pi / 3), 0.0, np.cos(np.pi / 3), 0.0],
            [np.sin(np.pi / 3), 0.0, -np.cos(np.pi / 3), 0.0],
        ]
    )
    planes[:, 3] = -(planes[:, :3] @ position)
    camera = LodCamera(position, planes, pixel_angle=2 * np.tan(np.pi / 6) / 600)
    selection = lod.select(30_000, camera)
    chosen = points[selection.indices()]
    assert 0 < len(chosen) <= 30_000
    # Chunks wholly behind the camera give nothing (chunk boxes are 7.5 m: allow one).
    assert np.count_nonzero(chosen[:, 0] < position[0] - lod.chunk_size) == 0
    near = np.count_nonzero(chosen[:, 0] < 25.0) / max(np.count_nonzero(points[:, 0] < 25.0), 1)
    far = np.count_nonzero(chosen[:, 0] > 45.0) / max(np.count_nonzero(points[:, 0] > 45.0), 1)
    assert near > far


def test_bad_input_and_cancel_are_our_errors():
    with pytest.raises(InvalidCloudError, match="needs"):
        build_lod(np.zeros((0, 3)))
    with pytest.raises(InvalidCloudError, match="finite"):
        build_lod(np.array([[0.0, 0.0, np.nan], [1.0, 1.0, 1.0]]))
    with pytest.raises(InvalidParameterError):
        LodParams(chunk_bits=9)
    with pytest.raises(OperationCancelled):
        build_lod(walls(10_000), cancel=lambda: True)
    lod = build_lod(walls(1_000))
    with pytest.raises(InvalidParameterError):
        lod.select(-1)


def test_five_million_points_build_fast():
    points = walls(5_000_000, seed=2)
    started = time.perf_counter()
    lod = build_lod(points, rng=0)
    seconds = time.perf_counter() - started
    selection = lod.select(2_000_000)
    assert len(selection) <= 2_000_000 and len(selection) > 1_000_000
    # About 2 s here on one core; generous for a loaded CI machine.
    assert seconds < 15.0, f"building the LOD of 5M points took {seconds:.1f} s"

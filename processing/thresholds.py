"""Suggested thresholds for plane and building segmentation, from the data.

PAPERS.md §1 admits that no fixed threshold suits every dataset and names
adaptive thresholds as future work; BuildScan suggests them:

* noise level: on a sample, the local plane residual of each point (square
  root of the smallest eigenvalue of its k-nearest-neighbour covariance,
  corrected for the k - 3 degrees of freedom of the fit), median over the
  sample (edges, curved surfaces and outliers are a minority, which the median
  ignores);
* distance threshold: 3.5 x the noise level (3.5 sigma keeps all but 0.05 % of
  a plane's points), clamped to [0.1 %, 5 %] of the cloud's bounding-box
  diagonal;
* height thresholds: the ground is found as in
  :func:`~processing.building.segment_building` (RANSAC on the sample);
  points whose local normal is near vertical (horizontal surfaces) give a
  histogram of heights above it, whose peaks are the building's levels
  (ground, steps, floor, ceilings, roof). The largest gap between consecutive
  levels is the storey of walls and columns: a threshold goes just below the
  level above the gap (the underside of the roof), and, when there are raised
  levels below the gap, just below the highest of them (the top of the
  platform, so the floor on it is above the threshold). "Just below" is 1.5
  distance thresholds (at least 0.2 % of the gap): the level's own points,
  within a threshold of it, stay above.

Examples
--------
>>> from processing.synthetic import generate_building
>>> s = suggest_thresholds(generate_building(30_000, kind="hall", rng=0), rng=0)
>>> len(s.height_thresholds)
1
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from processing.building import BuildingParams, _plane_kinds, find_ground
from processing.cloud import PointCloud
from processing.errors import InvalidCloudError, InvalidParameterError
from processing.progress import RandomLike, make_rng
from processing.ransac import PlaneParams, _check_points, segment_planes

#: Neighbours of the local plane fit.
_K = 12
#: Points whose local fit is evaluated.
_QUERIES = 4000
#: Histogram bins with at least this share of the horizontal-surface points are levels.
_LEVEL_SHARE = 0.02


@dataclass(frozen=True)
class ThresholdSuggestion:
    """Suggested parameters.

    Attributes
    ----------
    distance_threshold
        RANSAC inlier distance, scene units.
    height_thresholds
        Heights above the ground (ascending), for BuildingParams.
    noise_level
        Estimated standard deviation of the points about their surfaces.
    levels
        Heights of the horizontal levels found (ground first).
    """

    distance_threshold: float
    height_thresholds: tuple[float, ...]
    noise_level: float
    levels: tuple[float, ...] = ()


def _local_fits(sample: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per query: residual sigma of the k-NN plane fit and its unit normal."""
    from scipy.spatial import cKDTree

    k = min(_K, len(sample))
    _, index = cKDTree(sample).query(queries, k=k)
    neighbours = sample[index]
    centred = neighbours - neighbours.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred) / k
    values, vectors = np.linalg.eigh(cov)
    sigma = np.sqrt(np.maximum(values[:, 0], 0.0) * k / max(k - 3, 1))
    return sigma, vectors[:, :, 0]


def _levels(heights: np.ndarray, bin_width: float) -> list[float]:
    """Peak heights of the histogram of horizontal-surface heights."""
    if not len(heights):
        return []
    low, high = float(heights.min()), float(heights.max())
    bins = max(1, int(math.ceil((high - low) / bin_width)))
    counts, edges = np.histogram(heights, bins=bins, range=(low, low + bins * bin_width))
    strong = counts >= max(3, _LEVEL_SHARE * len(heights))
    levels = []
    i = 0
    while i < bins:
        if not strong[i]:
            i += 1
            continue
        j = i
        while j + 1 < bins and strong[j + 1]:
            j += 1
        inside = (heights >= edges[i]) & (heights < edges[j + 1])
        levels.append(float(np.median(heights[inside])))
        i = j + 1
    return levels


def suggest_thresholds(
    points: PointCloud | np.ndarray, *, rng: RandomLike = None, sample: int = 50_000
) -> ThresholdSuggestion:
    """Suggest the distance threshold and the height thresholds for a building scan.

    Parameters
    ----------
    points
        A :class:`PointCloud` or (N, 3) local coordinates (z up), N >= 50.
    rng
        Seed or Generator for the sampling and the RANSAC ground search.
    sample
        Points used (>= 1000); larger clouds are randomly subsampled.

    Returns
    -------
    ThresholdSuggestion
        The method is in the module docstring.

    Raises
    ------
    InvalidCloudError
        Too few points, NaN coordinates or a flat/degenerate cloud.
    """
    if isinstance(sample, bool) or not isinstance(sample, int | np.integer) or sample < 1000:
        raise InvalidParameterError(f"Sample size must be an integer >= 1000, got {sample!r}.")
    xyz = _check_points(points, "Threshold suggestion")
    if len(xyz) < 50:
        raise InvalidCloudError(f"Threshold suggestion needs at least 50 points, got {len(xyz)}.")
    generator = make_rng(rng)
    pts = xyz if len(xyz) <= sample else xyz[generator.choice(len(xyz), sample, replace=False)]
    # Neighbourhoods are taken in the full-density cloud (up to 4x the sample) so that
    # the local fit spans little curvature.
    dense_size = min(len(xyz), 4 * sample)
    dense = (
        xyz
        if dense_size == len(xyz)
        else xyz[generator.choice(len(xyz), dense_size, replace=False)]
    )
    queries = pts[generator.choice(len(pts), min(_QUERIES, len(pts)), replace=False)]
    sigma, normals = _local_fits(dense, queries)
    noise = float(np.median(sigma))
    diagonal = float(np.linalg.norm(xyz.max(axis=0) - xyz.min(axis=0)))
    if diagonal <= 0:
        raise InvalidCloudError("Threshold suggestion: all points coincide.")
    distance = float(np.clip(3.5 * noise, 1e-4 * diagonal, 5e-2 * diagonal))

    # Heights above the ground plane found as segment_building finds it.
    seg = segment_planes(
        pts,
        PlaneParams(
            distance_threshold=distance, max_planes=8, min_inliers=max(50, len(pts) // 200)
        ),
        rng=generator,
    )
    kinds = _plane_kinds(seg.planes, BuildingParams())
    ground_index = find_ground(seg.planes, kinds, pts)
    if ground_index is not None:
        ground = seg.planes[ground_index]
        height = queries @ ground.normal + ground.offset
        up = ground.normal
    else:
        height = queries[:, 2] - float(np.percentile(pts[:, 2], 0.5))
        up = np.array([0.0, 0.0, 1.0])
    horizontal = np.abs(normals @ up) >= math.cos(math.radians(10.0))
    surface = horizontal & (sigma <= 3.0 * max(noise, 1e-12))
    bin_width = max(2.0 * distance, 0.005 * diagonal)
    levels = _levels(height[surface], bin_width)
    levels = [lv for lv in levels if lv > -bin_width] or [0.0]
    thresholds: list[float] = []
    if len(levels) >= 2:
        gaps = np.diff(levels)
        g = int(np.argmax(gaps))
        margin = max(1.5 * distance, 0.002 * float(gaps[g]))
        if g >= 1 and levels[g] - margin > 0:
            thresholds.append(levels[g] - margin)
        thresholds.append(levels[g + 1] - margin)
    thresholds = [t for t in thresholds if t > 0]
    return ThresholdSuggestion(
        distance_threshold=distance,
        height_thresholds=tuple(thresholds),
        noise_level=noise,
        levels=tuple(levels),
    )

"""The "traditional" facade classifier of PAPERS.md §5: colour plus distance to the facade plane.

The paper's baseline (OA 0.563, mIoU 0.425 against PointNet++'s 0.718 /
0.594) needs no trained model, which is why BuildScan offers it when a layer
has no mullion/glass/aluminium labels:

1. Mullions stand proud of the glass: a point more than ``proud_threshold``
   from the glass level (the most common distance to the facade plane) is a
   mullion.
2. The remaining points are panels, split by colour: glass is dark and blue
   (tinted, reflecting sky), aluminium bright and neutral. The score
   ``brightness - blueness`` is split in two by 2-means; when the two
   centres are close (one material only) a fixed split is used instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from processing.cloud import RGB, PointCloud, validate_points
from processing.errors import InvalidCloudError, InvalidParameterError
from processing.facade_classes import ALUMINIUM, GLASS, MULLION, UNASSIGNED
from processing.progress import CancelFlag, ProgressCallback, RandomLike, make_rng, report

#: Colour score (0-255 scale) between dark blue glass and bright neutral aluminium,
#: used when the panels hold one material only (BuildScan's choice).
_FIXED_SPLIT = 120.0
#: 2-means centres closer than this (score units) mean "one material".
_MIN_SEPARATION = 40.0
_HISTOGRAM_BIN = 0.01


@dataclass(frozen=True)
class TraditionalParams:
    """Parameters of the colour + plane-distance classifier.

    Parameters
    ----------
    proud_threshold
        Distance in front of (or behind) the glass level beyond which a point is a mullion,
        metres (> 0). Default 0.05: half the 0.1 m that mullions typically stand proud
        (the issue's facade; PAPERS.md §5 gives no number).
    colour_split
        Fixed brightness-minus-blueness score separating glass (below) from aluminium, or
        None (default) to find it by 2-means on the panel points.
    """

    proud_threshold: float = 0.05
    colour_split: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.proud_threshold) and self.proud_threshold > 0):
            raise InvalidParameterError(
                f"Proud threshold must be a positive distance, got {self.proud_threshold}."
            )
        if self.colour_split is not None and not (0.0 <= self.colour_split <= 255.0):
            raise InvalidParameterError(
                f"Colour split must lie in 0..255, got {self.colour_split}."
            )


def glass_level(depth: np.ndarray) -> float:
    """The most common distance to the plane (1 cm bins, smoothed): the glass surface."""
    if not len(depth):
        return 0.0
    low, high = np.percentile(depth, [1, 99])
    bins = max(3, int(math.ceil((high - low) / _HISTOGRAM_BIN)))
    counts, edges = np.histogram(depth, bins=bins, range=(low, high + 1e-9))
    smooth = np.convolve(counts, np.ones(3) / 3.0, mode="same")
    peak = int(np.argmax(smooth))
    return float((edges[peak] + edges[peak + 1]) / 2.0)


def colour_score(rgb: np.ndarray) -> np.ndarray:
    """Brightness minus blueness: low for tinted glass, high for aluminium (0-255 scale)."""
    rgb = np.asarray(rgb, dtype=np.float64)
    if rgb.size and rgb.max() <= 1.0:
        rgb = rgb * 255.0
    brightness = rgb.mean(axis=1)
    blueness = rgb[:, 2] - rgb[:, 0]
    return brightness - blueness


def _two_means(score: np.ndarray, rng: np.random.Generator) -> float:
    """The split point between two 1-D clusters, or the fixed split for one material."""
    sample = score if len(score) <= 50_000 else score[rng.integers(0, len(score), 50_000)]
    low, high = np.percentile(sample, [10, 90])
    for _ in range(30):
        split = (low + high) / 2.0
        below, above = sample[sample <= split], sample[sample > split]
        if not len(below) or not len(above):
            return _FIXED_SPLIT
        new_low, new_high = below.mean(), above.mean()
        if abs(new_low - low) < 1e-3 and abs(new_high - high) < 1e-3:
            break
        low, high = new_low, new_high
    if high - low < _MIN_SEPARATION:
        return _FIXED_SPLIT
    return float((low + high) / 2.0)


def classify_by_colour_and_depth(
    rgb: np.ndarray,
    depth: np.ndarray,
    params: TraditionalParams = TraditionalParams(),  # noqa: B008 - frozen, so sharing is safe
    *,
    rng: RandomLike = 0,
) -> np.ndarray:
    """Mullion / glass / aluminium codes of one facade's points.

    Parameters
    ----------
    rgb
        (N, 3) colours, 0-255 (or 0-1 floats).
    depth
        (N,) signed distances to the facade plane, metres (any reference: the
        glass level is found from them).
    params
        :class:`TraditionalParams`.

    Returns
    -------
    np.ndarray
        (N,) int16 codes of :mod:`processing.facade_classes`.

    Examples
    --------
    >>> rgb = np.array([[40, 60, 90], [180, 180, 182], [70, 72, 80]] * 10)
    >>> depth = np.array([0.0, 0.0, 0.1] * 10)
    >>> classify_by_colour_and_depth(rgb, depth)[:3].tolist()
    [71, 72, 70]
    """
    depth = np.asarray(depth, dtype=np.float64)
    labels = np.full(len(depth), GLASS, dtype=np.int16)
    if not len(depth):
        return labels
    level = glass_level(depth)
    proud = np.abs(depth - level) > params.proud_threshold
    labels[proud] = MULLION
    panel = ~proud
    score = colour_score(np.asarray(rgb)[panel])
    split = params.colour_split
    if split is None:
        split = _two_means(score, make_rng(rng)) if len(score) else _FIXED_SPLIT
    labels[np.flatnonzero(panel)[score > split]] = ALUMINIUM
    return labels


def classify_facade_points(
    cloud: PointCloud,
    params: TraditionalParams = TraditionalParams(),  # noqa: B008 - frozen, so sharing is safe
    *,
    facade_params=None,
    rng: RandomLike = 0,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
) -> np.ndarray:
    """Classify a facade layer into mullion, glass and aluminium without a trained model.

    Finds the vertical facade planes (as :func:`processing.curtainwall.extract_curtain_wall`
    does, with ``facade_params``, a :class:`~processing.curtainwall.CurtainWallParams`) and
    classifies each facade's points by colour and distance to its plane.

    Returns
    -------
    np.ndarray
        (N,) int16 codes; points on no facade get ``UNASSIGNED`` (1).

    Raises
    ------
    InvalidCloudError
        The layer has no colours, too few points, or no vertical facade.
    """
    from processing.curtainwall import CurtainWallParams
    from processing.curtainwall.frame import find_facade_planes, locate_facades

    validate_points(cloud, "Facade classification", minimum=3)
    if RGB not in cloud.fields:
        raise InvalidCloudError(
            f"The traditional facade classifier needs colours; layer '{cloud.name}' has no "
            "'rgb' field."
        )
    wall = facade_params or CurtainWallParams()
    generator = make_rng(rng)
    planes, surfaces = find_facade_planes(
        cloud.points,
        threshold=wall.plane_threshold,
        max_facades=wall.max_facades,
        min_share=wall.min_facade_share,
        max_tilt_degrees=wall.max_tilt_degrees,
        rng=generator,
        cancel=cancel,
    )
    report(progress, 0.5, f"{len(planes)} facade planes")
    planes, owner, depth = locate_facades(
        cloud.points,
        planes,
        proud=None,
        depth=wall.facade_depth,
        surfaces=surfaces,
        surface_band=wall.plane_threshold / 2.0,
    )
    labels = np.full(len(cloud), UNASSIGNED, dtype=np.int16)
    rgb = cloud.fields[RGB]
    for index in range(len(planes)):
        members = np.flatnonzero(owner == index)
        labels[members] = classify_by_colour_and_depth(
            rgb[members], depth[members], params, rng=generator
        )
    report(progress, 1.0, "Facade points classified")
    return labels

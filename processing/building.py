"""Building segmentation: RANSAC planes plus height bands (PAPERS.md §1).

The paper segments an ancient building by RANSAC planes and splits it by
height thresholds above the ground into structural elements (platform, columns
and walls, roof). It gives no rule for combining the two; BuildScan uses this
one (z is up):

1. Planes: :func:`~processing.ransac.segment_planes` with the sliver guard on
   (``min_plane_width``, default 0.5 m): a RANSAC plane tangent to a row of
   cylindrical columns catches a narrow strip of each, and would otherwise turn
   columns into "walls"; strips narrower than the guard go back to the pool.
2. Plane orientation: *horizontal* when the normal is within
   ``horizontal_tolerance`` degrees of vertical, *vertical* when the plane is
   within ``vertical_tolerance`` degrees of vertical, else *inclined*.
3. Ground: among horizontal planes holding at least ``ground_min_fraction`` of
   the points of the largest horizontal plane, the lowest one. Height is the
   signed distance above it (without a ground plane: z above the 0.5th
   percentile of z).
4. Bands: ``band = number of thresholds <= height``. With two or more
   thresholds band 0 is the base (platform), the last band the roof, those
   between the walls/columns storey; with one threshold there is no base band.
5. Labels, per plane (a plane is one structural element; deciding per point
   would split a platform riser that straddles a threshold):

   * ground plane -> FLOOR;
   * horizontal plane, by the band of its mean height: top band -> ROOF, base
     band -> BASE, else FLOOR (an upper floor, the floor on the platform);
   * vertical plane, by the band holding most of its inliers: base band ->
     BASE, top band -> ROOF (eaves fascia, gables, parapets), else WALL;
   * inclined plane -> ROOF (BASE when most of it lies in the base band: a ramp
     or the nosings of a flight of steps).
6. Points on no plane: isolated ones are NOISE (statistical outlier rule of
   PAPERS.md §1, made robust: the mean distance to the ``noise_neighbours``
   nearest non-planar points is above ``noise_factor`` times the typical
   value, which is the smaller of the median over those points and the value
   expected on a surface with the planes' point spacing). The others go by
   their own band: base -> BASE, storey -> COLUMN, top -> ROOF; with no
   thresholds they stay UNASSIGNED.

Examples
--------
>>> from processing.synthetic import generate_building, building_geometry
>>> cloud = generate_building(20_000, kind="hall", rng=0)
>>> params = BuildingParams(
...     planes=PlaneParams(distance_threshold=0.02),
...     height_thresholds=building_geometry("hall").height_thresholds(),
... )
>>> seg = segment_building(cloud, params, rng=0)
>>> seg.labels.shape
(20000,)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from processing.classes import BUILDING_CLASS_NAMES, BuildingClass
from processing.cloud import PointCloud
from processing.errors import InvalidParameterError
from processing.progress import (
    CancelFlag,
    ProgressCallback,
    RandomLike,
    check_cancel,
    make_rng,
    report,
    sub_progress,
)
from processing.ransac import Plane, PlaneParams, PlaneSegmentation, _check_points, segment_planes

#: Mean distance to the j-th of k nearest neighbours on a surface of unit spacing,
#: averaged over j = 1..k: sqrt(j / pi) for a uniform 2-D density.
_SURFACE_KNN = {k: float(np.mean(np.sqrt(np.arange(1, k + 1) / np.pi))) for k in range(1, 65)}


@dataclass(frozen=True)
class BuildingParams:
    """Parameters of :func:`segment_building`.

    Parameters
    ----------
    planes
        RANSAC parameters (PAPERS.md §1 defaults).
    height_thresholds
        Heights above the ground plane (scene units, > 0) that split the
        building into bands, e.g. ``(0.5, 6.0)``: base / walls+columns / roof.
        Given in any order, stored sorted; no duplicates. Default none.
    horizontal_tolerance
        Degrees a horizontal plane's normal may deviate from vertical, in
        (0, 45). Default 10 (BuildScan's choice; pitched roofs are steeper).
    vertical_tolerance
        Degrees a vertical plane may deviate from vertical, in (0, 45). Default 10.
    min_plane_width
        Sliver guard of the plane search (scene units, >= 0; the larger of this
        and ``planes.min_width`` is used). Default 0.5 m: wider than the strip
        a tangent plane cuts from a 0.5 m column at a 2 cm threshold (0.28 m).
    noise_neighbours
        k of the isolated-point test, in [2, 64]. Default 4 (BuildScan's choice: enough
        to tell a surface from a lone point, and the k-NN query is the costliest step
        of the live preview).
    noise_factor
        A non-planar point is noise when its mean k-NN distance exceeds this
        multiple of the typical one (> 1). Default 3.
    ground_min_fraction
        Share of the largest horizontal plane's points a plane needs to be the
        ground, in (0, 1]. Default 0.3.
    """

    planes: PlaneParams = field(default_factory=PlaneParams)
    height_thresholds: tuple[float, ...] = ()
    horizontal_tolerance: float = 10.0
    vertical_tolerance: float = 10.0
    min_plane_width: float = 0.5
    noise_neighbours: int = 4
    noise_factor: float = 3.0
    ground_min_fraction: float = 0.3

    def __post_init__(self) -> None:
        if not isinstance(self.planes, PlaneParams):
            raise InvalidParameterError("Building parameters need PlaneParams for the planes.")
        try:
            values = tuple(float(t) for t in self.height_thresholds)
        except (TypeError, ValueError) as error:
            raise InvalidParameterError(
                f"Height thresholds must be numbers, got {self.height_thresholds!r}."
            ) from error
        if any(not math.isfinite(t) or t <= 0 for t in values):
            raise InvalidParameterError(
                f"Height thresholds must be positive heights above the ground, got {values}."
            )
        values = tuple(sorted(values))
        if any(b - a <= 0 for a, b in zip(values, values[1:], strict=False)):
            raise InvalidParameterError(f"Height thresholds must differ, got {values}.")
        object.__setattr__(self, "height_thresholds", values)
        for name in ("horizontal_tolerance", "vertical_tolerance"):
            value = getattr(self, name)
            if not (0.0 < value < 45.0):
                raise InvalidParameterError(
                    f"{name.replace('_', ' ').capitalize()} must lie in (0, 45) degrees, got {value}."
                )
        if not (math.isfinite(self.min_plane_width) and self.min_plane_width >= 0):
            raise InvalidParameterError(
                f"Minimum plane width must be zero or positive, got {self.min_plane_width}."
            )
        k = self.noise_neighbours
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 2 <= k <= 64:
            raise InvalidParameterError(
                f"Noise neighbours must be an integer in [2, 64], got {k!r}."
            )
        if not (math.isfinite(self.noise_factor) and self.noise_factor > 1.0):
            raise InvalidParameterError(f"Noise factor must be above 1, got {self.noise_factor}.")
        if not (0.0 < self.ground_min_fraction <= 1.0):
            raise InvalidParameterError(
                f"Ground minimum fraction must lie in (0, 1], got {self.ground_min_fraction}."
            )


@dataclass(frozen=True, eq=False)
class BuildingSegmentation:
    """Per-point structural classes and what they were derived from.

    Attributes
    ----------
    labels
        (N,) int32 :class:`~processing.classes.BuildingClass` codes.
    class_names
        Code -> readable name.
    planes
        The plane segmentation used.
    ground
        The ground plane (normal up), or None when no horizontal plane was found.
    height
        (N,) float64 height above the ground plane.
    band
        (N,) int8 height band (0 = below the first threshold).
    plane_kind
        Per plane: "horizontal", "vertical" or "inclined".
    """

    labels: np.ndarray = field(repr=False)
    class_names: dict[int, str]
    planes: PlaneSegmentation
    ground: Plane | None
    height: np.ndarray = field(repr=False)
    band: np.ndarray = field(repr=False)
    plane_kind: tuple[str, ...] = ()

    def counts(self) -> dict[int, int]:
        """Points per class code, for every code in ``class_names``."""
        codes, numbers = np.unique(self.labels, return_counts=True)
        found = dict(zip(codes.tolist(), numbers.tolist(), strict=True))
        return {code: int(found.get(code, 0)) for code in self.class_names}


def _plane_kinds(planes: tuple[Plane, ...], params: BuildingParams) -> tuple[str, ...]:
    kinds = []
    for plane in planes:
        tilt = plane.tilt_degrees()
        if tilt <= params.horizontal_tolerance:
            kinds.append("horizontal")
        elif tilt >= 90.0 - params.vertical_tolerance:
            kinds.append("vertical")
        else:
            kinds.append("inclined")
    return tuple(kinds)


def find_ground(
    planes: tuple[Plane, ...], kinds: tuple[str, ...], points: np.ndarray, min_fraction: float = 0.3
) -> int | None:
    """Index of the ground plane: the lowest of the large horizontal planes."""
    horizontal = [i for i, kind in enumerate(kinds) if kind == "horizontal"]
    if not horizontal:
        return None
    largest = max(planes[i].inlier_count for i in horizontal)
    large = [i for i in horizontal if planes[i].inlier_count >= min_fraction * largest]
    centre = points.mean(axis=0)

    def level(i: int) -> float:
        # Height of the plane under the cloud's centre (normal points up).
        n, d = planes[i].normal, planes[i].offset
        return -(d + n[0] * centre[0] + n[1] * centre[1]) / n[2]

    return min(large, key=level)


def _noise_mask(
    points: np.ndarray, spacing: float, params: BuildingParams, cancel: CancelFlag | None
) -> np.ndarray:
    """Isolated points among ``points`` (mean k-NN distance far above the typical one)."""
    from scipy.spatial import cKDTree

    k = params.noise_neighbours
    if len(points) <= k:
        return np.zeros(len(points), dtype=bool)
    check_cancel(cancel)
    tree = cKDTree(points, leafsize=32, balanced_tree=False)
    # Threads cost more than they save below ~10^5 points (and the GUI shares the cores).
    distances, _ = tree.query(points, k=k + 1, workers=-1 if len(points) > 100_000 else 1)
    mean = distances[:, 1:].mean(axis=1)
    typical = float(np.median(mean))
    if math.isfinite(spacing) and spacing > 0:
        typical = min(typical, _SURFACE_KNN[k] * spacing)
    return mean > params.noise_factor * typical


def segment_building(
    points: PointCloud | np.ndarray,
    params: BuildingParams = BuildingParams(),  # noqa: B008 - frozen, so sharing is safe
    *,
    rng: RandomLike = None,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
) -> BuildingSegmentation:
    """Label a building scan: floor, base, walls, columns, roof, noise.

    Parameters
    ----------
    points
        A :class:`PointCloud` or (N, 3) local coordinates (z up), N >= 3.
    params
        :class:`BuildingParams`; the classification rule is in the module docstring.
    rng
        Seed or Generator; the same seed gives identical labels.
    progress
        Called with (fraction, message).
    cancel
        Polled between RANSAC batches and steps.

    Returns
    -------
    BuildingSegmentation

    Raises
    ------
    InvalidCloudError
        Fewer than 3 points, NaN coordinates or a wrong shape.
    OperationCancelled
        ``cancel()`` became true.
    """
    xyz = _check_points(points, "Building segmentation")
    generator = make_rng(rng)
    plane_params = params.planes
    width = max(plane_params.min_width, params.min_plane_width)
    if width != plane_params.min_width:
        plane_params = replace(plane_params, min_width=width)
    seg = segment_planes(
        xyz, plane_params, rng=generator, progress=sub_progress(progress, 0.0, 0.85), cancel=cancel
    )
    check_cancel(cancel)
    planes = seg.planes
    kinds = _plane_kinds(planes, params)
    ground_index = find_ground(planes, kinds, xyz, params.ground_min_fraction)
    ground = planes[ground_index] if ground_index is not None else None
    if ground is not None:
        height = xyz @ ground.normal + ground.offset
    else:
        height = xyz[:, 2] - float(np.percentile(xyz[:, 2], 0.5))
    thresholds = np.asarray(params.height_thresholds, dtype=np.float64)
    band = np.searchsorted(thresholds, height, side="right").astype(np.int8)
    n_bands = len(thresholds) + 1
    top = n_bands - 1 if n_bands >= 2 else -1
    base = 0 if n_bands >= 3 else -1

    plane_id = seg.plane_id
    on_plane = plane_id >= 0
    plane_class = np.full(len(planes), BuildingClass.UNASSIGNED, dtype=np.int32)
    if planes:
        ids = plane_id[on_plane]
        mean_height = np.bincount(ids, weights=height[on_plane], minlength=len(planes))
        mean_height /= np.maximum(np.bincount(ids, minlength=len(planes)), 1)
        band_votes = np.bincount(
            ids * n_bands + band[on_plane], minlength=len(planes) * n_bands
        ).reshape(len(planes), n_bands)
        for i, kind in enumerate(kinds):
            if i == ground_index:
                code = BuildingClass.FLOOR
            elif kind == "horizontal":
                b = int(np.searchsorted(thresholds, mean_height[i], side="right"))
                code = (
                    BuildingClass.ROOF
                    if b == top
                    else BuildingClass.BASE
                    if b == base
                    else BuildingClass.FLOOR
                )
            elif kind == "vertical":
                b = int(np.argmax(band_votes[i]))
                code = (
                    BuildingClass.BASE
                    if b == base
                    else BuildingClass.ROOF
                    if b == top
                    else BuildingClass.WALL
                )
            else:
                # Inclined: a roof pitch, unless it lies in the base (a ramp, a flight of steps).
                b = int(np.argmax(band_votes[i]))
                code = BuildingClass.BASE if b == base else BuildingClass.ROOF
            plane_class[i] = code
    labels = np.full(len(xyz), BuildingClass.UNASSIGNED, dtype=np.int32)
    labels[on_plane] = plane_class[plane_id[on_plane]]

    report(progress, 0.9, "Finding isolated points")
    rest = np.flatnonzero(~on_plane)
    spacings = [p.spacing for p in planes if math.isfinite(p.spacing)]
    weights = [p.inlier_count for p in planes if math.isfinite(p.spacing)]
    spacing = float(np.average(spacings, weights=weights)) if spacings else float("nan")
    noise = _noise_mask(xyz[rest], spacing, params, cancel)
    if n_bands >= 2:
        by_band = np.full(n_bands, BuildingClass.COLUMN, dtype=np.int32)
        by_band[top] = BuildingClass.ROOF
        if base >= 0:
            by_band[base] = BuildingClass.BASE
        labels[rest] = by_band[band[rest]]
    labels[rest[noise]] = BuildingClass.NOISE
    report(progress, 1.0, "Building segmented")
    for array in (labels, height, band):
        array.flags.writeable = False
    return BuildingSegmentation(
        labels=labels,
        class_names={int(k): v for k, v in BUILDING_CLASS_NAMES.items()},
        planes=seg,
        ground=ground,
        height=height,
        band=band,
        plane_kind=kinds,
    )

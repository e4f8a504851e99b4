"""One entry point for every registration method: :func:`register`.

Registration finds the rigid 4x4 transform ``T`` that maps the *source* cloud
onto the *target* cloud (``target ≈ T · source``). Every method takes the same
:class:`RegistrationParams` and returns the same :class:`RegistrationResult`,
so the GUI, the CLI and the benchmark can swap methods freely.

The one size a user sets is ``scale``: the voxel edge the clouds are
downsampled to (scene units). Every other size follows from it (see
:meth:`RegistrationParams.derived_sizes`); when it is ``None`` it is suggested
from the data by :func:`suggest_scale`.

Coordinates: with :class:`~processing.cloud.PointCloud` inputs the transform is
expressed in *global* coordinates (``points + shift``); with plain arrays the
arrays' own frame. Internally every method runs in a frame centred on the
target, so large survey coordinates cost no precision and the rotation
linearisations stay well conditioned.

Examples
--------
>>> import numpy as np
>>> from processing.registration import register, transform_from_euler
>>> rng = np.random.default_rng(0)
>>> target = rng.uniform(0, 10, (3000, 3)) * [1, 1, 0.1]
>>> truth = transform_from_euler(0, 0, 5, (0.3, 0, 0))
>>> source = (target - truth[:3, 3]) @ truth[:3, :3]
>>> result = register(source, target, "icp")
>>> bool(np.allclose(result.transform, truth, atol=0.05))
True
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from processing.cloud import NORMALS, PointCloud
from processing.errors import BuildScanError, InvalidCloudError, InvalidParameterError
from processing.progress import (
    CancelFlag,
    ProgressCallback,
    RandomLike,
    check_cancel,
    make_rng,
    report,
    sub_progress,
)

METHODS: tuple[str, ...] = (
    "auto",
    "icp",
    "icp-plane",
    "gicp",
    "ndt",
    "ransac",
    "fgr",
    "filterreg",
    "two-stage",
)
#: Methods that search the whole pose space (they need no initial guess).
GLOBAL_METHODS: tuple[str, ...] = ("auto", "ransac", "fgr", "two-stage")
FILTERREG_VARIANTS: tuple[str, ...] = ("point-to-plane", "point-to-point")
FINE_METHODS: tuple[str, ...] = ("gicp", "ndt")

#: Fewest points a cloud must keep after downsampling for any method to run.
MIN_POINTS = 10
#: Source points evaluated for each history entry of NDT and FilterReg.
HISTORY_SAMPLE = 4000
#: Below this many coarse target points the global methods use the scale as voxel.
MIN_COARSE_POINTS = 2000


class RegistrationFailed(BuildScanError):
    """Registration found no usable transform (too little overlap, no features)."""


# --------------------------------------------------------------------------------------
# parameters and result
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RegistrationParams:
    """Parameters shared by every registration method.

    Parameters
    ----------
    scale
        Voxel edge the clouds are downsampled to, scene units, > 0. ``None``:
        :func:`suggest_scale` (about 1/100 of the target's bounding-box
        diagonal). Every other size derives from it (``derived_sizes``):
        fine normal radius 2·scale; global methods work on a coarse voxel of
        2·scale with normal radius 2· and matching distance 1.5· the coarse
        voxel and FPFH radius 10·scale (= 5·coarse voxel: the proportions of
        Open3D's global registration tutorial). A sparse cloud whose coarse
        target would keep fewer than 2000 points (keypoints, UAV) uses the
        scale itself as the coarse voxel, which keeps enough features to
        match (measured on the PCL office keypoints: 6 of 6 seeds against 0
        to 3 of 6).
    max_iterations
        Iteration cap of the local methods (ICP, GICP, NDT, FilterReg), all
        stages together, >= 1. ``None``: the method's default, 300 for
        point-to-point ICP and point-to-point FilterReg (they converge slowly
        along sliding directions) and 60 for the others.
    max_correspondence
        Largest source-target distance counted as a correspondence (final
        stage of the local methods, and the fitness / RMSE threshold), scene
        units. ``None``: 2·scale.
    initial_correspondence
        Correspondence distance the local methods start from, shrinking
        geometrically to ``max_correspondence`` over their stages, so they
        converge from offsets of a few metres. ``None``: 6·scale (BuildScan's
        choice: covers a 10° / 2 m offset of a 30 m building at the default
        scale; larger starts let point-to-point ICP slide into wrong overlaps).
        FilterReg starts its σ at half this distance, and at 10·scale when
        it is ``None`` (its soft weights tolerate the wider start).
    tolerance
        Relative change of RMSE and fitness (and transform change in scale
        units) below which a local method has converged, > 0. Default 1e-5.
    ransac_iterations, ransac_confidence
        Open3D RANSAC trial cap and confidence (defaults 100 000 and 0.999,
        Open3D's tutorial values).
    ndt_resolutions
        NDT cell edges, coarse to fine, scene units. ``None``: (16, 8, 4, 2)·scale
        (PAPERS.md §1 asks for coarse-to-fine cells; the sizes are BuildScan's).
    ndt_outlier_ratio
        Share of outliers in Magnusson's Gaussian approximation of the NDT
        score, in (0, 1). Default 0.55 (Magnusson 2009, also PCL's default).
    filterreg_variant
        ``"point-to-plane"`` (default) or ``"point-to-point"`` (Gao & Tedrake 2019).
    filterreg_outlier_weight
        Weight w of the uniform outlier component in the FilterReg E-step,
        in [0, 1). Default 0.1.
    fine_method
        Fine stage of ``"auto"``: ``"gicp"`` (default, small_gicp) or ``"ndt"``.
    downsample
        Downsample the clouds to ``scale`` before the local methods (default
        True); False runs them on every point.
    refine_global
        ``"ransac"`` and ``"fgr"`` end with a short point-to-plane ICP polish
        on the scale-voxel clouds (default True): their own answer is only as
        precise as the coarse voxel. False returns the raw global estimate.
    """

    scale: float | None = None
    max_iterations: int | None = None
    max_correspondence: float | None = None
    initial_correspondence: float | None = None
    tolerance: float = 1e-5
    ransac_iterations: int = 100_000
    ransac_confidence: float = 0.999
    ndt_resolutions: tuple[float, ...] | None = None
    ndt_outlier_ratio: float = 0.55
    filterreg_variant: str = "point-to-plane"
    filterreg_outlier_weight: float = 0.1
    fine_method: str = "gicp"
    downsample: bool = True
    refine_global: bool = True

    def __post_init__(self) -> None:
        def positive(name: str, value: float | None) -> None:
            if value is not None and not (
                isinstance(value, int | float) and math.isfinite(value) and value > 0
            ):
                raise InvalidParameterError(
                    f"Registration {name} must be a positive number, got {value!r}."
                )

        positive("scale", self.scale)
        positive("maximum correspondence distance", self.max_correspondence)
        positive("initial correspondence distance", self.initial_correspondence)
        positive("tolerance", self.tolerance)
        for name, value in (
            ("maximum iterations", self.max_iterations),
            ("RANSAC iterations", self.ransac_iterations),
        ):
            if name == "maximum iterations" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise InvalidParameterError(
                    f"Registration {name} must be an integer >= 1, got {value!r}."
                )
        if not 0.0 < self.ransac_confidence < 1.0:
            raise InvalidParameterError(
                f"RANSAC confidence must lie strictly between 0 and 1, got {self.ransac_confidence}."
            )
        if self.ndt_resolutions is not None:
            resolutions = tuple(float(r) for r in self.ndt_resolutions)
            if not resolutions or not all(math.isfinite(r) and r > 0 for r in resolutions):
                raise InvalidParameterError(
                    f"NDT resolutions must be positive cell sizes, got {self.ndt_resolutions!r}."
                )
            object.__setattr__(self, "ndt_resolutions", resolutions)
        if not 0.0 < self.ndt_outlier_ratio < 1.0:
            raise InvalidParameterError(
                f"NDT outlier ratio must lie strictly between 0 and 1, got {self.ndt_outlier_ratio}."
            )
        if self.filterreg_variant not in FILTERREG_VARIANTS:
            raise InvalidParameterError(
                f"FilterReg variant must be one of {FILTERREG_VARIANTS}, "
                f"got {self.filterreg_variant!r}."
            )
        if not 0.0 <= self.filterreg_outlier_weight < 1.0:
            raise InvalidParameterError(
                f"FilterReg outlier weight must lie in [0, 1), got {self.filterreg_outlier_weight}."
            )
        if self.fine_method not in FINE_METHODS:
            raise InvalidParameterError(
                f"Fine method of 'auto' must be one of {FINE_METHODS}, got {self.fine_method!r}."
            )

    def iterations_for(self, method: str) -> int:
        """The iteration cap of a local method (``max_iterations`` or its default)."""
        if self.max_iterations is not None:
            return int(self.max_iterations)
        point_to_point = method == "icp" or (
            method == "filterreg" and self.filterreg_variant == "point-to-point"
        )
        return 300 if point_to_point else 60

    def derived_sizes(self, scale: float | None = None) -> dict[str, float]:
        """Every size the methods use, from ``scale`` (or this object's scale)."""
        s = self.scale if scale is None else scale
        if s is None:
            raise InvalidParameterError("No scale given: pass one or use suggest_scale().")
        max_corr = self.max_correspondence or 2.0 * s
        return {
            "voxel": s,
            "normal_radius": 2.0 * s,
            "coarse_voxel": 2.0 * s,
            "fpfh_radius": 10.0 * s,
            "coarse_normal_radius": 2.0 * 2.0 * s,
            "global_distance": 1.5 * 2.0 * s,
            "max_correspondence": max_corr,
            "initial_correspondence": max(self.initial_correspondence or 6.0 * s, max_corr),
        }


@dataclass(frozen=True)
class RegistrationResult:
    """What a registration found.

    Attributes
    ----------
    transform
        (4, 4) float64 rigid transform mapping the source onto the target.
    fitness
        Share of the (downsampled) source points with a target point within
        the correspondence threshold after alignment, in [0, 1].
    inlier_rmse
        RMSE of those correspondences' distances, scene units (NaN when none).
    correspondences
        Number of those correspondences.
    iterations
        Iterations run (all stages together).
    converged
        True when the method stopped on its convergence test, not its cap.
    seconds
        Wall-clock time of :func:`register`, including downsampling.
    method
        The method name (one of :data:`METHODS`).
    history
        One dict per iteration with at least ``iteration``, ``stage``,
        ``rmse`` and ``fitness`` (the method's own per-iteration measures), for
        convergence plots.
    scale
        The scale used (given or suggested).
    """

    transform: np.ndarray
    fitness: float
    inlier_rmse: float
    correspondences: int
    iterations: int
    converged: bool
    seconds: float
    method: str
    history: tuple[dict[str, Any], ...] = ()
    scale: float = float("nan")

    def __post_init__(self) -> None:
        transform = np.array(self.transform, dtype=np.float64).reshape(4, 4)
        transform.setflags(write=False)
        object.__setattr__(self, "transform", transform)
        object.__setattr__(self, "history", tuple(dict(h) for h in self.history))

    @property
    def rmse(self) -> float:
        return self.inlier_rmse

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (``transform`` as a nested list)."""
        return {
            "transform": self.transform.tolist(),
            "fitness": float(self.fitness),
            "rmse": None if not math.isfinite(self.inlier_rmse) else float(self.inlier_rmse),
            "correspondences": int(self.correspondences),
            "iterations": int(self.iterations),
            "converged": bool(self.converged),
            "seconds": float(self.seconds),
            "method": self.method,
            "scale": float(self.scale),
        }


# --------------------------------------------------------------------------------------
# small transform helpers
# --------------------------------------------------------------------------------------
def transform_from_euler(
    rx_deg: float, ry_deg: float, rz_deg: float, translation=(0.0, 0.0, 0.0)
) -> np.ndarray:
    """4x4 transform ``R = Rz · Ry · Rx`` (degrees) then ``translation``.

    This is the order of PAPERS.md §4's scenario table (tilts about X and Y,
    rotation about Z, then the Z shift).
    """
    ax, ay, az = np.radians([rx_deg, ry_deg, rz_deg])
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rot_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    transform = np.eye(4)
    transform[:3, :3] = rot_z @ rot_y @ rot_x
    transform[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return transform


def transform_points(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """(N, 3) points mapped by a 4x4 transform."""
    transform = np.asarray(transform, dtype=np.float64)
    return points @ transform[:3, :3].T + transform[:3, 3]


def _translation(offset: np.ndarray) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, 3] = offset
    return matrix


def check_transform(transform, what: str = "Transform") -> np.ndarray:
    """A (4, 4) finite rigid transform as float64, or InvalidParameterError."""
    try:
        matrix = np.array(transform, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"{what} must be a 4x4 matrix of numbers.") from None
    if matrix.shape != (4, 4):
        raise InvalidParameterError(f"{what} must be a 4x4 matrix, got shape {matrix.shape}.")
    if not np.isfinite(matrix).all():
        raise InvalidParameterError(f"{what} has NaN or infinite entries.")
    rotation = matrix[:3, :3]
    if (
        not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-3)
        or np.linalg.det(rotation) < 0
        or not np.allclose(matrix[3], [0, 0, 0, 1], atol=1e-6)
    ):
        raise InvalidParameterError(
            f"{what} is not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)."
        )
    return matrix


def read_transform(path: str | Path) -> np.ndarray:
    """A 4x4 transform from a text file (4 rows of 4 numbers; '#' comments allowed)."""
    from processing.atomic import register_input
    from processing.errors import ScanReadError

    target = Path(path)
    register_input(target)  # e.g. --matrix must not replace the --init file
    try:
        matrix = np.loadtxt(target, comments="#", dtype=np.float64, ndmin=2)
    except OSError as error:
        raise ScanReadError(target, error.strerror or str(error)) from None
    except ValueError:
        raise ScanReadError(target, "it does not hold a 4x4 matrix of numbers.") from None
    if matrix.shape != (4, 4):
        raise ScanReadError(target, f"expected a 4x4 matrix, found shape {matrix.shape}.")
    try:
        return check_transform(matrix, f"The matrix in {target}")
    except InvalidParameterError as error:
        raise ScanReadError(target, str(error)) from None


def write_transform(path: str | Path, transform: np.ndarray) -> Path:
    """Write a 4x4 transform as text, atomically; returns the path."""
    from processing.atomic import atomic_output

    target = Path(path)
    matrix = check_transform(transform)
    with atomic_output(target) as tmp:
        np.savetxt(tmp, matrix, fmt="%.12g")
    return target


def apply_transform(data: PointCloud | np.ndarray, transform: np.ndarray):
    """The cloud (or points) moved by a 4x4 transform given in global coordinates.

    A PointCloud keeps its shift, fields and name; its ``normals`` field, if
    any, is rotated too. This is what the GUI's Accept does to the source.
    """
    matrix = check_transform(transform)
    if not isinstance(data, PointCloud):
        return transform_points(np.asarray(data, dtype=np.float64), matrix)
    # Global -> local in the cloud's own shift: R (p + s) + t - s.
    local = transform_points(data.points + data.shift, matrix) - data.shift
    fields = dict(data.fields)
    if NORMALS in fields and np.asarray(fields[NORMALS]).shape[1:] == (3,):
        normals = np.asarray(fields[NORMALS], dtype=np.float64) @ matrix[:3, :3].T
        fields[NORMALS] = normals.astype(np.asarray(data.fields[NORMALS]).dtype)
    return data.replace(points=local, fields=fields)


# --------------------------------------------------------------------------------------
# scale, downsampling and evaluation
# --------------------------------------------------------------------------------------
def _finite_points(
    data: PointCloud | np.ndarray, role: str, minimum: int = MIN_POINTS
) -> tuple[np.ndarray, np.ndarray, str]:
    """(local points, shift, name) of an input, validated."""
    if isinstance(data, PointCloud):
        points, shift, name = np.asarray(data.points), np.asarray(data.shift), data.name or role
    else:
        try:
            points = np.asarray(data, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidCloudError(
                f"The {role} must be a point cloud or an (N, 3) array."
            ) from None
        shift, name = np.zeros(3), role
        if points.ndim != 2 or points.shape[1] != 3:
            raise InvalidCloudError(
                f"The {role} points must be an (N, 3) array, got shape {points.shape}."
            )
    if len(points) < minimum:
        raise InvalidCloudError(
            f"Registration needs at least {minimum} points; the {role} '{name}' has {len(points)}."
        )
    if not np.isfinite(points).all():
        raise InvalidCloudError(
            f"Registration: the {role} '{name}' has NaN or infinite coordinates."
        )
    return points, shift, name


def suggest_scale(
    source: PointCloud | np.ndarray, target: PointCloud | np.ndarray | None = None
) -> float:
    """A sensible ``scale`` (voxel edge) for registering ``source`` onto ``target``.

    About 1/100 of the target's bounding-box diagonal (so the coarse cloud of
    ``"auto"`` keeps a few thousand points on a building), but at least 1.5×
    the median point spacing of a sample, so sparse clouds (keypoints, UAV)
    are not "downsampled" below their own resolution. Rounded to two
    significant digits.
    """
    from scipy.spatial import cKDTree

    clouds = [source] if target is None else [target, source]
    diagonal, spacing = 0.0, 0.0
    for index, data in enumerate(clouds):
        points, _, _ = _finite_points(data, "source" if target is None or index else "target")
        if index == 0:
            # The target's diagonal only: the source may be rotated (its box grows).
            diagonal = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
        sample = points[:: max(1, len(points) // 20_000)]
        distances, _ = cKDTree(sample).query(sample[:: max(1, len(sample) // 2000)], k=2)
        # The sample keeps 1/stride of the points: spacing shrinks like sqrt on surfaces.
        stride = max(1, len(points) // 20_000)
        spacing = max(spacing, float(np.median(distances[:, 1])) / math.sqrt(stride))
    if diagonal <= 0:
        raise InvalidCloudError("Registration: the clouds have no extent (all points coincide).")
    value = max(diagonal / 100.0, 1.5 * spacing)
    digits = -int(math.floor(math.log10(value))) + 1
    return float(round(value, digits))


def _voxel_down(points: np.ndarray, voxel: float) -> np.ndarray:
    import open3d as o3d

    # Open3D indexes voxels with 32-bit integers per axis and fails on a finer grid.
    extent = points.max(axis=0) - points.min(axis=0) if len(points) else np.zeros(3)
    cells = extent / voxel
    if not np.all(cells < 2**31 - 1):
        raise InvalidParameterError(
            f"The registration scale is too small for clouds {float(np.max(extent)):g} across: "
            f"its {voxel:g} voxel grid would have {float(np.max(cells)):.3g} cells along one "
            f"axis (at most {2**31 - 2:,}); choose a larger scale."
        )
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(cloud.voxel_down_sample(voxel).points)


def _normals(points: np.ndarray, radius: float) -> np.ndarray:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    return np.asarray(cloud.normals)


class Clouds:
    """The two clouds in the common (target-centred) frame, with cached derivatives.

    Methods ask for downsampled versions, normals and kd-trees by voxel size;
    each is computed once, so ``"auto"`` and the evaluation share them.
    """

    def __init__(
        self, source: np.ndarray, target: np.ndarray, params: RegistrationParams, scale: float
    ):
        self.source_points = source
        self.target_points = target
        self.params = params
        self.scale = scale
        self.sizes = params.derived_sizes(scale)
        self._cache: dict[tuple, Any] = {}
        # The finest grids first, in a fixed order, so every method derives the
        # same coarser grids from them (see points()).
        self.points("target", scale / 2.0, check=False)
        self.points("source", scale / 2.0, check=False)
        if len(self.points("target", self.sizes["coarse_voxel"], check=False)) < MIN_COARSE_POINTS:
            coarse = scale
            self.sizes.update(
                coarse_voxel=coarse,
                coarse_normal_radius=2.0 * coarse,
                global_distance=1.5 * coarse,
            )

    def _cached(self, key: tuple, make: Callable[[], Any]) -> Any:
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def points(self, role: str, voxel: float | None, check: bool = True) -> np.ndarray:
        """``role`` ("source"/"target") downsampled at ``voxel`` (None: all points)."""
        raw = self.source_points if role == "source" else self.target_points
        if voxel is None:
            return raw
        # Coarser grids come from the finest cached one at most half their size:
        # one pass over a million raw points instead of one per grid.
        finer = [
            key[2]
            for key in self._cache
            if key[:2] == ("points", role) and key[2] is not None and key[2] <= voxel / 2.0
        ]
        base = self._cache[("points", role, max(finer))] if finer else raw
        down = self._cached(("points", role, voxel), lambda: _voxel_down(base, voxel))
        if check and len(down) < MIN_POINTS:
            raise RegistrationFailed(
                f"The {role} keeps only {len(down)} points at a {voxel:g} voxel: "
                "choose a smaller scale."
            )
        return down

    def fine_voxel(self) -> float | None:
        return self.scale if self.params.downsample else None

    def normals(self, role: str, voxel: float | None, radius: float) -> np.ndarray:
        return self._cached(
            ("normals", role, voxel, radius), lambda: _normals(self.points(role, voxel), radius)
        )

    def tree(self, role: str, voxel: float | None):
        from scipy.spatial import cKDTree

        return self._cached(("tree", role, voxel), lambda: cKDTree(self.points(role, voxel)))


@dataclass(frozen=True)
class Outcome:
    """What a method module returns to :func:`register` (frame: common, centred)."""

    transform: np.ndarray
    iterations: int
    converged: bool
    history: tuple[dict[str, Any], ...] = field(default_factory=tuple)


def evaluate(
    clouds: Clouds, transform: np.ndarray, sample: int | None = None
) -> tuple[float, float, int]:
    """(fitness, inlier RMSE, correspondences) of ``transform`` on the scale-voxel clouds.

    The source is the scale-voxel cloud, the target the half-scale-voxel
    cloud (so a perfectly aligned point lies close to a target point), and
    the threshold is ``max_correspondence``: one yardstick for all methods.
    ``sample`` evaluates about that many evenly spaced source points only
    (per-iteration history).
    """
    source = clouds.points("source", clouds.scale)
    if sample is not None and len(source) > sample:
        source = source[:: len(source) // sample]
    target_voxel = clouds.scale / 2.0
    tree = clouds.tree("target", target_voxel)
    threshold = clouds.sizes["max_correspondence"]
    distances, _ = tree.query(transform_points(source, transform), distance_upper_bound=threshold)
    inliers = np.isfinite(distances)
    count = int(inliers.sum())
    rmse = float(np.sqrt(np.mean(distances[inliers] ** 2))) if count else float("nan")
    return count / len(source), rmse, count


def evaluate_registration(
    source: PointCloud | np.ndarray,
    target: PointCloud | np.ndarray,
    transform: np.ndarray,
    max_distance: float,
) -> tuple[float, float, int]:
    """(fitness, inlier RMSE, correspondences) of ``transform`` on the full clouds.

    Fitness is the share of source points (moved by ``transform``, global
    coordinates for PointClouds) with a target point within ``max_distance``;
    the RMSE is over those distances (NaN when there are none). The same
    definitions as Open3D's ``evaluate_registration``.
    """
    from scipy.spatial import cKDTree

    if not (math.isfinite(max_distance) and max_distance > 0):
        raise InvalidParameterError(f"Maximum distance must be positive, got {max_distance}.")
    src_points, src_shift, _ = _finite_points(source, "source", 1)
    tgt_points, tgt_shift, _ = _finite_points(target, "target", 1)
    matrix = check_transform(transform)
    # In the target's local frame: global source -> global target -> minus target shift.
    moved = transform_points(src_points + src_shift, matrix) - tgt_shift
    distances, _ = cKDTree(tgt_points).query(moved, distance_upper_bound=max_distance)
    inliers = np.isfinite(distances)
    count = int(inliers.sum())
    rmse = float(np.sqrt(np.mean(distances[inliers] ** 2))) if count else float("nan")
    return count / len(moved), rmse, count


def kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted least-squares rigid transform mapping ``source`` onto ``target`` (Kabsch/Umeyama)."""
    w = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=np.float64)
    total = w.sum()
    if total <= 0:
        raise RegistrationFailed("No correspondences carry weight: the clouds do not overlap.")
    mu_s = (w[:, None] * source).sum(axis=0) / total
    mu_t = (w[:, None] * target).sum(axis=0) / total
    cross = ((source - mu_s) * w[:, None]).T @ (target - mu_t)
    u, _, vt = np.linalg.svd(cross)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = mu_t - rotation @ mu_s
    return matrix


def twist_to_transform(delta: np.ndarray) -> np.ndarray:
    """4x4 transform of a small motion ``(tx, ty, tz, wx, wy, wz)`` (rotation vector w)."""
    from scipy.spatial.transform import Rotation

    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_rotvec(delta[3:]).as_matrix()
    matrix[:3, 3] = delta[:3]
    return matrix


def correspondence_schedule(sizes: dict[str, float], stages: int = 3) -> list[float]:
    """Correspondence distances of the local methods' stages, large to small."""
    start, stop = sizes["initial_correspondence"], sizes["max_correspondence"]
    if start <= stop * 1.01:
        return [stop]
    return list(np.geomspace(start, stop, stages))


def converged_step(step: np.ndarray, scale: float, tolerance: float) -> bool:
    """True when a transform increment is negligible (translation and rotation)."""
    rotation_change = np.linalg.norm(step[:3, :3] - np.eye(3))
    translation_change = np.linalg.norm(step[:3, 3]) / scale
    return rotation_change < tolerance * 10 and translation_change < tolerance * 100


# --------------------------------------------------------------------------------------
# the entry point
# --------------------------------------------------------------------------------------
def _method_function(method: str):
    if method in ("icp", "icp-plane"):
        from processing.registration.icp import run_icp

        return lambda *a, **k: run_icp(*a, point_to_plane=method == "icp-plane", **k)
    if method == "gicp":
        from processing.registration.icp import run_gicp

        return run_gicp
    if method == "ndt":
        from processing.registration.ndt import run_ndt

        return run_ndt
    if method == "filterreg":
        from processing.registration.filterreg import run_filterreg

        return run_filterreg
    if method == "ransac":
        from processing.registration.global_ import run_ransac

        return run_ransac
    if method == "fgr":
        from processing.registration.global_ import run_fgr

        return run_fgr
    if method == "two-stage":
        from processing.registration.auto import run_two_stage

        return run_two_stage
    from processing.registration.auto import run_auto

    return run_auto


def register(
    source: PointCloud | np.ndarray,
    target: PointCloud | np.ndarray,
    method: str = "auto",
    params: RegistrationParams | None = None,
    *,
    init: np.ndarray | None = None,
    rng: RandomLike = None,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
) -> RegistrationResult:
    """Find the rigid transform mapping ``source`` onto ``target``.

    Parameters
    ----------
    source, target
        :class:`~processing.cloud.PointCloud` (global coordinates are used)
        or (N, 3) arrays, each with at least 10 finite points.
    method
        One of :data:`METHODS`: ``"icp"`` / ``"icp-plane"`` (Open3D),
        ``"gicp"`` (small_gicp), ``"ndt"`` (ours, PAPERS.md §1),
        ``"filterreg"`` (ours, Gao & Tedrake 2019), ``"ransac"`` (Open3D,
        FPFH), ``"fgr"`` (Open3D Fast Global Registration), ``"two-stage"``
        (RANSAC then point-to-plane ICP) and ``"auto"`` (BuildScan's default:
        coarse global, fine GICP or NDT, final refinement).
    params
        :class:`RegistrationParams`; None: defaults with a suggested scale.
    init
        Initial 4x4 guess (source -> target, same coordinates as the result).
        Local methods start from it (identity when None); global methods
        search around nothing, but the source is pre-moved by it.
    rng
        Seed or Generator (RANSAC sampling); the same seed gives the same result.
    progress, cancel
        Progress callback ``(fraction, message)`` and cancel flag, checked
        between iterations (raises :class:`~processing.errors.OperationCancelled`).

    Returns
    -------
    RegistrationResult

    Raises
    ------
    InvalidParameterError
        Unknown method, bad parameters or a non-rigid ``init``.
    InvalidCloudError
        Fewer than 10 points, or non-finite coordinates.
    RegistrationFailed
        The method found no transform (e.g. no overlap, too coarse a scale).
    """
    start = time.perf_counter()
    if method not in METHODS:
        raise InvalidParameterError(
            f"Unknown registration method {method!r}; choose one of {', '.join(METHODS)}."
        )
    params = RegistrationParams() if params is None else params
    if not isinstance(params, RegistrationParams):
        raise InvalidParameterError("params must be a RegistrationParams.")
    src_points, src_shift, _ = _finite_points(source, "source")
    tgt_points, tgt_shift, _ = _finite_points(target, "target")
    initial = np.eye(4) if init is None else check_transform(init, "The initial transform")
    generator = make_rng(rng)
    check_cancel(cancel)
    report(progress, 0.0, "preparing clouds")

    # Common frame: global coordinates minus the target's centre.
    centre_local = (tgt_points.min(axis=0) + tgt_points.max(axis=0)) / 2.0
    centre = tgt_shift + centre_local
    target_c = tgt_points - centre_local
    source_c = src_points + (src_shift - centre)
    to_common, from_common = _translation(-centre), _translation(centre)
    init_c = to_common @ initial @ from_common

    scale = params.scale if params.scale is not None else suggest_scale(source_c, target_c)
    clouds = Clouds(source_c, target_c, params, scale)
    run = _method_function(method)
    outcome: Outcome = run(
        clouds,
        init_c,
        rng=generator,
        progress=sub_progress(progress, 0.02, 0.97),
        cancel=cancel,
    )
    check_cancel(cancel)
    transform_c = np.asarray(outcome.transform, dtype=np.float64)
    if not np.isfinite(transform_c).all():
        raise RegistrationFailed(f"Registration method '{method}' diverged (non-finite transform).")
    fitness, rmse, count = evaluate(clouds, transform_c)
    report(progress, 1.0, "done")
    return RegistrationResult(
        transform=from_common @ transform_c @ to_common,
        fitness=fitness,
        inlier_rmse=rmse,
        correspondences=count,
        iterations=outcome.iterations,
        converged=outcome.converged,
        seconds=time.perf_counter() - start,
        method=method,
        history=tuple(
            {**entry, "iteration": index + 1} for index, entry in enumerate(outcome.history)
        ),
        scale=scale,
    )

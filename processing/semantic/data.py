"""Labelled training samples: labels from files or layers, per-point features, index mapping.

Labels come from wherever a user has them: the ``classification`` field of a
LAS/LAZ file (ASPRS codes, with the names BuildScan stores next to them), an
integer label field of a PLY or PCD file (``label``, ``class``, ...), a layer's
class field edited in the app, or the :data:`~processing.semantic.scenes.SEMANTIC_TRUTH`
field of a generated scene. :func:`prepare_labelled` turns a cloud into a
:class:`LabelledCloud`: coordinates, the features the cloud has (colour,
intensity, height above ground), and labels remapped to the contiguous
indices 0..K-1 a network trains on, with the :class:`ClassTable` that maps
them back to codes and names.

Features, in this order when present (PAPERS.md §3 feeds RandLA-Net xyz plus
colour; the issue adds intensity and height above ground):

``rgb``        3 columns, colour / 255
``intensity``  1 column, the cloud's intensity scaled by its own 1st..99th
               percentiles onto 0..1 (LAS stores 16-bit values, scenes 0..1:
               the same scan gives the same feature either way)
``height``     1 column, metres above the ground surface (:func:`height_above_ground`)

Examples
--------
>>> from processing.semantic.scenes import generate_scene
>>> sample = prepare_labelled(generate_scene("facade", 5_000, rng=0))
>>> sample.feature_columns, sample.table.codes
(('red', 'green', 'blue', 'intensity', 'height'), (2, 70, 71, 72))
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from processing.classes import ASPRS_CLASS_NAMES
from processing.cloud import CLASSIFICATION, INTENSITY, RGB, PointCloud
from processing.errors import InvalidCloudError, InvalidParameterError
from processing.semantic.classes import FACADE_CLASSES, SITE_CLASSES, ClassTable
from processing.semantic.scenes import SEMANTIC_TRUTH

__all__ = [
    "DEFAULT_IGNORE",
    "FEATURES",
    "LABEL_FIELD_CANDIDATES",
    "LabelledCloud",
    "compute_features",
    "feature_columns",
    "height_above_ground",
    "load_labelled",
    "prepare_labelled",
    "read_labels",
]

FEATURES = ("rgb", "intensity", "height")
_COLUMNS = {"rgb": ("red", "green", "blue"), "intensity": ("intensity",), "height": ("height",)}
#: Codes left out of training by default: none (pass e.g. (0, 1, 7) for ASPRS never
#: classified / unassigned / noise).
DEFAULT_IGNORE: tuple[int, ...] = ()
#: Label fields looked for, in order, when none is named. PLY and PCD files name their
#: labels in many ways; these are the common ones (CloudCompare, Semantic3D, S3DIS tools).
LABEL_FIELD_CANDIDATES = (
    CLASSIFICATION,
    SEMANTIC_TRUTH,
    "label",
    "labels",
    "class",
    "semantic",
    "category",
    "scalar_label",
    "scalar_classification",
    "truth",
)


@dataclass(frozen=True, eq=False)
class LabelledCloud:
    """One labelled training sample.

    Attributes
    ----------
    points
        (N, 3) float64 local coordinates.
    features
        (N, F) float32 features, columns named by ``feature_columns``.
    feature_names
        The features present, a subset of :data:`FEATURES` in its order.
    feature_columns
        Name of each column of ``features`` (``red``, ``green``, ``blue``, ``intensity``,
        ``height``).
    labels
        (N,) int64 training indices 0..K-1 into ``table``; -1 for ignored or unknown codes.
    table
        The class table: index -> code, name, colour.
    label_field
        The field the labels were read from.
    name
        Layer or file name.
    """

    points: np.ndarray
    features: np.ndarray
    feature_names: tuple[str, ...]
    feature_columns: tuple[str, ...]
    labels: np.ndarray
    table: ClassTable
    label_field: str
    name: str = ""

    def __len__(self) -> int:
        return len(self.points)

    @property
    def n_classes(self) -> int:
        return self.table.n_classes

    def class_counts(self) -> dict[int, int]:
        """Points per class code (ignored points left out)."""
        counts = np.bincount(self.labels[self.labels >= 0], minlength=self.table.n_classes)
        return {code: int(n) for code, n in zip(self.table.codes, counts, strict=True)}

    def select(self, index: np.ndarray) -> LabelledCloud:
        """The sample restricted to ``index`` (mask or indices), same table and features."""
        return LabelledCloud(
            points=self.points[index],
            features=self.features[index],
            feature_names=self.feature_names,
            feature_columns=self.feature_columns,
            labels=self.labels[index],
            table=self.table,
            label_field=self.label_field,
            name=self.name,
        )


def _where(cloud: PointCloud, where: str) -> str:
    if where:
        return where
    if cloud.source is not None:
        return str(cloud.source)
    return f"layer '{cloud.name}'" if cloud.name else "the layer"


def read_labels(
    cloud: PointCloud, field: str | None = None, *, where: str = ""
) -> tuple[np.ndarray, dict[int, str], str]:
    """The class codes of every point, their names and the field they came from.

    Parameters
    ----------
    cloud
        The labelled cloud.
    field
        Label field; ``None`` takes the first of :data:`LABEL_FIELD_CANDIDATES` the cloud has
        (``classification`` first), then any field the cloud declares as a label field.
    where
        File or layer named in error messages (default: the cloud's source or name).

    Returns
    -------
    (codes, names, field)
        (N,) int64 codes; {code: name} for the codes present (the cloud's class names,
        our site / facade and ASPRS names for unnamed codes of ``classification``,
        "Class c" otherwise); the field used.

    Raises
    ------
    InvalidParameterError
        No such field, no label field at all, or a field that does not hold whole numbers.
    """
    place = _where(cloud, where)
    if field is None:
        lowered = {name.lower(): name for name in cloud.fields}
        for candidate in LABEL_FIELD_CANDIDATES:
            if candidate in lowered and cloud.fields[lowered[candidate]].ndim == 1:
                field = lowered[candidate]
                break
        else:
            declared = cloud.label_field_names()
            if not declared:
                available = ", ".join(sorted(cloud.fields)) or "none"
                raise InvalidParameterError(
                    f"{place} has no label field (looked for {', '.join(LABEL_FIELD_CANDIDATES)}; "
                    f"its fields: {available})."
                )
            field = declared[0]
    if field not in cloud.fields:
        available = ", ".join(sorted(cloud.fields)) or "none"
        raise InvalidParameterError(f"{place} has no field '{field}' (its fields: {available}).")
    values = np.asarray(cloud.fields[field])
    if values.ndim != 1:
        raise InvalidParameterError(f"Field '{field}' of {place} is not one value per point.")
    if values.dtype.kind == "f":
        if not np.all(np.isfinite(values)) or np.any(values != np.rint(values)):
            raise InvalidParameterError(
                f"Field '{field}' of {place} does not hold whole-number class codes."
            )
    elif values.dtype.kind not in "biu":
        raise InvalidParameterError(f"Field '{field}' of {place} does not hold class codes.")
    codes = values.astype(np.int64)
    known = cloud.class_names.get(field, {})
    names = {int(c): known.get(int(c)) or _default_name(int(c), field) for c in np.unique(codes)}
    return codes, names, field


def _default_name(code: int, field: str) -> str:
    """A name for a code the cloud does not name: our tables' and ASPRS names for the fields
    that hold those codes, else "Class c" (a PLY's label 2 need not be ground)."""
    if field in (CLASSIFICATION, SEMANTIC_TRUTH):
        known = {**FACADE_CLASSES.names, **SITE_CLASSES.names}
        if code in known:
            return known[code]
        if field == CLASSIFICATION and code in ASPRS_CLASS_NAMES:
            return ASPRS_CLASS_NAMES[code]
    return f"Class {code}"


def height_above_ground(
    points: np.ndarray,
    *,
    cell: float = 2.0,
    window: int = 7,
    ground_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Height (m) of every point above an estimated ground surface.

    The ground of each ``cell`` x ``cell`` column is its lowest point; columns
    whose lowest point stands more than 0.5 m (plus 10 % of the distance across
    the window) above the lowest of the ``window`` x ``window`` columns around
    them saw only raised things (under a bridge deck, a roof) and, like empty
    columns, take the nearest ground column's height; a 3 x 3 mean smooths the
    steps. With ``ground_mask``
    (e.g. classification == 2) only those points make the ground and the
    minimum filter is skipped.

    Parameters
    ----------
    points
        (N, 3) coordinates (metres, z up).
    cell
        Column size (m, > 0). Default 2 m; doubled until the grid has at most 4096 cells a side.
    window
        Minimum-filter size in cells (odd, >= 1). Default 7 (12 m across at 2 m cells: wider
        than half a bridge deck).
    ground_mask
        Optional (N,) boolean mask of known ground points.

    Returns
    -------
    np.ndarray
        (N,) float32 heights; 0 everywhere for a cloud without points on the ground mask.
    """
    from scipy import ndimage

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InvalidCloudError(f"Points must be an (N, 3) array, got shape {points.shape}.")
    if not (np.isfinite(cell) and cell > 0):
        raise InvalidParameterError(f"The ground cell must be positive, got {cell}.")
    if window < 1 or window % 2 == 0:
        raise InvalidParameterError(f"The ground window must be odd and >= 1, got {window}.")
    if not len(points):
        return np.zeros(0, dtype=np.float32)
    lo = points[:, :2].min(axis=0)
    span = points[:, :2].max(axis=0) - lo
    while np.any(span / cell >= 4096):
        cell *= 2.0
    index = np.floor((points[:, :2] - lo) / cell).astype(np.int64)
    shape = tuple(int(v) for v in index.max(axis=0) + 1)
    source = np.ones(len(points), dtype=bool) if ground_mask is None else np.asarray(ground_mask)
    if source.shape != (len(points),) or source.dtype != bool:
        raise InvalidParameterError(
            f"The ground mask must be {len(points)} booleans, got {source.shape} {source.dtype}."
        )
    if not source.any():
        return np.zeros(len(points), dtype=np.float32)
    grid = np.full(shape, np.inf)
    np.minimum.at(grid, (index[source, 0], index[source, 1]), points[source, 2])
    if ground_mask is None and window > 1:
        # A column is ground when its lowest point is near the lowest of its neighbourhood;
        # the tolerance allows slopes up to 10 % across the window, so only the columns
        # that saw nothing but raised things (a deck, a roof) are dropped and refilled.
        lowest = ndimage.minimum_filter(grid, size=window, mode="nearest")
        tolerance = 0.5 + 0.1 * (window // 2) * cell
        with np.errstate(invalid="ignore"):
            raised = grid - lowest > tolerance
        grid[raised] = np.inf
    empty = ~np.isfinite(grid)
    if empty.any():
        nearest = ndimage.distance_transform_edt(empty, return_distances=False, return_indices=True)
        grid = grid[tuple(nearest)]
    grid = ndimage.uniform_filter(grid, size=3, mode="nearest")
    ground = grid[index[:, 0], index[:, 1]]
    return (points[:, 2] - ground).astype(np.float32)


def feature_columns(names: Iterable[str]) -> tuple[str, ...]:
    """Column names of the features ``names`` (in :data:`FEATURES` order)."""
    return tuple(column for name in FEATURES if name in set(names) for column in _COLUMNS[name])


def _scaled_intensity(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    finite = values[np.isfinite(values)]
    if not finite.size:
        return np.zeros(len(values), dtype=np.float32)
    lo, hi = np.percentile(finite, [1.0, 99.0])
    if hi <= lo:
        return np.zeros(len(values), dtype=np.float32)
    scaled = (np.nan_to_num(values, nan=lo) - lo) / (hi - lo)
    return np.clip(scaled, 0.0, 1.0).astype(np.float32)


def compute_features(
    cloud: PointCloud,
    names: Sequence[str] = FEATURES,
    *,
    strict: bool = False,
    ground_mask: np.ndarray | None = None,
    where: str = "",
) -> tuple[np.ndarray, tuple[str, ...], tuple[str, ...]]:
    """Per-point features of ``cloud`` (see the module docstring for their scaling).

    Parameters
    ----------
    cloud
        The cloud.
    names
        Features wanted, from :data:`FEATURES`; ``height`` is always available, ``rgb`` and
        ``intensity`` only when the cloud has those fields.
    strict
        Raise when a wanted feature is missing (inference: a model's inputs must all be there);
        otherwise leave it out.
    ground_mask
        Known ground points for the height (see :func:`height_above_ground`).
    where
        File or layer named in error messages.

    Returns
    -------
    (features, names, columns)
        (N, F) float32 array, the feature names used (in :data:`FEATURES` order), the column
        names.
    """
    unknown = [name for name in names if name not in FEATURES]
    if unknown:
        raise InvalidParameterError(
            f"Unknown feature(s) {', '.join(unknown)}; choose from {', '.join(FEATURES)}."
        )
    wanted = [name for name in FEATURES if name in set(names)]
    has_rgb = (
        RGB in cloud.fields and cloud.fields[RGB].ndim == 2 and cloud.fields[RGB].shape[1] == 3
    )
    has_intensity = INTENSITY in cloud.fields and cloud.fields[INTENSITY].ndim == 1
    available = {"rgb": has_rgb, "intensity": has_intensity, "height": True}
    missing = [name for name in wanted if not available[name]]
    if missing and strict:
        raise InvalidParameterError(
            f"{_where(cloud, where)} lacks feature(s) {', '.join(missing)} that the model needs "
            f"(its fields: {', '.join(sorted(cloud.fields)) or 'none'})."
        )
    used = tuple(name for name in wanted if available[name])
    columns: list[np.ndarray] = []
    for name in used:
        if name == "rgb":
            rgb = np.asarray(cloud.fields[RGB], dtype=np.float32)
            # 16-bit colours (some PLY/PCD writers) are brought onto 0..255 first.
            if rgb.size and float(rgb.max()) > 255.0:
                rgb = rgb / 257.0
            columns.append(np.clip(rgb / 255.0, 0.0, 1.0))
        elif name == "intensity":
            columns.append(_scaled_intensity(cloud.fields[INTENSITY])[:, None])
        else:
            columns.append(height_above_ground(cloud.points, ground_mask=ground_mask)[:, None])
    if columns:
        features = np.concatenate(columns, axis=1).astype(np.float32)
    else:
        features = np.zeros((len(cloud), 0), dtype=np.float32)
    return features, used, feature_columns(used)


def prepare_labelled(
    cloud: PointCloud,
    *,
    label_field: str | None = None,
    features: Sequence[str] = FEATURES,
    table: ClassTable | None = None,
    ignore_codes: Iterable[int] = DEFAULT_IGNORE,
    strict_features: bool = False,
    where: str = "",
) -> LabelledCloud:
    """A training sample from a labelled cloud.

    Parameters
    ----------
    cloud
        Cloud with a label field.
    label_field
        Field holding the class codes (see :func:`read_labels` for the default).
    features
        Features wanted (:data:`FEATURES`); missing ones are left out unless
        ``strict_features``.
    table
        Fixed class table (e.g. :data:`~processing.semantic.classes.SITE_CLASSES` or a model
        card's): codes outside it get label -1. ``None``: a table of the codes present (minus
        ``ignore_codes``), sorted, named from the cloud's class names.
    ignore_codes
        Codes whose points get label -1 (left out of the loss and the metrics).
    strict_features
        Raise instead of leaving out a missing feature.
    where
        File or layer named in error messages.

    Returns
    -------
    LabelledCloud
    """
    place = _where(cloud, where)
    if len(cloud) == 0:
        raise InvalidCloudError(f"{place} has no points to train on.")
    if not np.isfinite(cloud.points).all():
        raise InvalidCloudError(f"{place} has NaN or infinite coordinates.")
    codes, names, field = read_labels(cloud, label_field, where=place)
    ignore = {int(c) for c in ignore_codes}
    if table is None:
        present = sorted(set(names) - ignore)
        if not present:
            raise InvalidParameterError(
                f"{place}: every point of field '{field}' has an ignored code {sorted(ignore)}."
            )
        table = ClassTable.from_codes(
            present, {c: names[c] for c in present}, name="custom", field_name=field
        )
    labels = table.to_index(codes)
    if ignore:
        labels[np.isin(codes, sorted(ignore))] = -1
    # The height comes from the geometry alone, never from the labels: at inference there
    # are none, and the network must see the same feature it was trained on.
    values, used, columns = compute_features(cloud, features, strict=strict_features, where=place)
    return LabelledCloud(
        points=np.asarray(cloud.points, dtype=np.float64),
        features=values,
        feature_names=used,
        feature_columns=columns,
        labels=labels,
        table=table,
        label_field=field,
        name=cloud.name,
    )


def load_labelled(
    path: str | Path,
    *,
    label_field: str | None = None,
    features: Sequence[str] = FEATURES,
    table: ClassTable | None = None,
    ignore_codes: Iterable[int] = DEFAULT_IGNORE,
    strict_features: bool = False,
) -> LabelledCloud:
    """Read a labelled scan file (LAS/LAZ, PLY, PCD, E57, text, npz) as a training sample.

    See :func:`prepare_labelled` for the parameters; errors name the file.
    """
    from processing.io import read_scan

    path = Path(path)
    cloud = read_scan(path)
    return prepare_labelled(
        cloud,
        label_field=label_field,
        features=features,
        table=table,
        ignore_codes=ignore_codes,
        strict_features=strict_features,
        where=str(path),
    )

"""The one point-cloud type that flows through BuildScan.

Coordinates are float64 and stored *relative to a global shift*: survey
coordinates (UTM, state planes in US feet) are millions of units from the
origin, where float32 rendering and even some float64 arithmetic lose
millimetres. Like CloudCompare's "global shift", the shift is chosen on load,
shown to the user and added back on export; unlike CloudCompare it is chosen
automatically and reused for every layer that fits it, so layers stay
consistent with each other.

Per-point data lives in named fields. Conventional names:

``rgb``            (N, 3) uint8 colour
``intensity``      (N,) float32 return intensity
``classification`` (N,) integer class codes (ASPRS for LAS files)
``normals``        (N, 3) float64 unit normals
any other name     (N,) or (N, k) numeric array

A :class:`PointCloud` is immutable: its arrays are read-only views, and every
operation returns a new cloud (or a new field), which is what makes undo cheap
and safe.

Examples
--------
>>> import numpy as np
>>> cloud = PointCloud.from_global(np.array([[500000.0, 4100000.0, 10.0]]))
>>> cloud.shift.tolist(), cloud.points.tolist()
([500000.0, 4100000.0, 0.0], [[0.0, 0.0, 10.0]])
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from processing.errors import InvalidCloudError

RGB = "rgb"
INTENSITY = "intensity"
CLASSIFICATION = "classification"
NORMALS = "normals"

#: Above this absolute coordinate (scene units) an axis gets a global shift:
#: float32 (which VTK renders with) has ~1 mm resolution up to about 1e4.
SHIFT_LIMIT = 1.0e4
#: Shifts are rounded to this many units so users can read and retype them.
SHIFT_ROUNDING = 100.0


def _readonly(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.flags.writeable = False
    return view


def choose_shift(
    global_min: np.ndarray,
    global_max: np.ndarray,
    current: np.ndarray | None = None,
    limit: float = SHIFT_LIMIT,
) -> np.ndarray:
    """Pick the global shift for data spanning ``global_min..global_max``.

    Reuses ``current`` (the shift of the layers already loaded) when the new
    data fits it, so layers share one local frame; otherwise shifts each axis
    whose coordinates exceed ``limit`` by its rounded centre.
    """
    lo = np.asarray(global_min, dtype=np.float64)
    hi = np.asarray(global_max, dtype=np.float64)
    if current is not None:
        current = np.asarray(current, dtype=np.float64)
        if np.all(np.maximum(np.abs(lo - current), np.abs(hi - current)) <= limit):
            return current.copy()
    centre = (lo + hi) / 2.0
    needs = np.maximum(np.abs(lo), np.abs(hi)) > limit
    return np.where(needs, np.round(centre / SHIFT_ROUNDING) * SHIFT_ROUNDING, 0.0)


@dataclass(frozen=True, eq=False)
class PointCloud:
    """Points in a local frame plus their global shift and named per-point fields.

    Parameters
    ----------
    points
        (N, 3) float64 local coordinates; global = ``points + shift``.
    shift
        (3,) float64 global shift, added back on export.
    fields
        Name to (N,) or (N, k) array.
    class_names
        For label fields: field name to {code: readable name}.
    name
        Layer name shown to the user.
    source
        File the cloud was read from, if any.
    notes
        Plain sentences about how the cloud was read that the user should see
        (for example points skipped for NaN coordinates).
    """

    points: np.ndarray
    shift: np.ndarray = field(default_factory=lambda: np.zeros(3))
    fields: Mapping[str, np.ndarray] = field(default_factory=dict)
    class_names: Mapping[str, Mapping[int, str]] = field(default_factory=dict)
    name: str = ""
    source: Path | None = None
    notes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        points = np.asarray(self.points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise InvalidCloudError(f"Points must be an (N, 3) array, got shape {points.shape}.")
        shift = np.asarray(self.shift, dtype=np.float64).reshape(3)
        fields: dict[str, np.ndarray] = {}
        for key, values in self.fields.items():
            values = np.asarray(values)
            if values.shape[:1] != (len(points),):
                raise InvalidCloudError(
                    f"Field '{key}' has {values.shape[:1]} values for {len(points)} points."
                )
            fields[key] = _readonly(values)
        names = {k: {int(c): str(n) for c, n in v.items()} for k, v in self.class_names.items()}
        object.__setattr__(self, "points", _readonly(points))
        object.__setattr__(self, "shift", _readonly(shift.copy()))
        object.__setattr__(self, "fields", fields)
        object.__setattr__(self, "class_names", names)
        if self.source is not None:
            object.__setattr__(self, "source", Path(self.source))
        object.__setattr__(self, "notes", tuple(str(note) for note in self.notes))

    # construction -----------------------------------------------------------------
    @classmethod
    def from_global(
        cls,
        global_points: np.ndarray,
        fields: Mapping[str, np.ndarray] | None = None,
        *,
        shift: np.ndarray | None = None,
        current_shift: np.ndarray | None = None,
        class_names: Mapping[str, Mapping[int, str]] | None = None,
        name: str = "",
        source: Path | str | None = None,
    ) -> PointCloud:
        """Build a cloud from global coordinates, choosing the shift if not given.

        ``current_shift`` is the shift already in use in the session; it is
        reused when the new points fit it (see :func:`choose_shift`).
        """
        xyz = np.asarray(global_points, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise InvalidCloudError(f"Points must be an (N, 3) array, got shape {xyz.shape}.")
        if shift is None:
            if len(xyz):
                shift = choose_shift(xyz.min(axis=0), xyz.max(axis=0), current_shift)
            else:
                shift = np.zeros(3)
        shift = np.asarray(shift, dtype=np.float64)
        return cls(
            points=xyz - shift,
            shift=shift,
            fields=dict(fields or {}),
            class_names=dict(class_names or {}),
            name=name,
            source=Path(source) if source is not None else None,
        )

    # queries ------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.points)

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def global_points(self) -> np.ndarray:
        """(N, 3) float64 global coordinates (a new array)."""
        return self.points + self.shift

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Local (min, max) corners; raises on an empty cloud."""
        if not len(self):
            raise InvalidCloudError(f"Layer '{self.name}' has no points.")
        return self.points.min(axis=0), self.points.max(axis=0)

    def global_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.bounds()
        return lo + self.shift, hi + self.shift

    def has(self, field_name: str) -> bool:
        return field_name in self.fields

    def scalar_field_names(self) -> list[str]:
        """Names of the 1-D numeric fields (what can be colour-mapped)."""
        return [k for k, v in self.fields.items() if v.ndim == 1 and v.dtype.kind in "biuf"]

    def label_field_names(self) -> list[str]:
        """Integer fields that hold class codes (classification and our labels)."""
        return [
            k
            for k, v in self.fields.items()
            if v.ndim == 1
            and v.dtype.kind in "iu"
            and (k in self.class_names or k == CLASSIFICATION)
        ]

    # derivation (always a new cloud) -------------------------------------------------
    def replace(self, **changes) -> PointCloud:
        values = {
            "points": self.points,
            "shift": self.shift,
            "fields": self.fields,
            "class_names": self.class_names,
            "name": self.name,
            "source": self.source,
            "notes": self.notes,
        }
        values.update(changes)
        return PointCloud(**values)

    def select(self, index: np.ndarray, name: str | None = None) -> PointCloud:
        """The points at ``index`` (a boolean mask or integer indices), with their fields."""
        index = np.asarray(index)
        if index.dtype == bool and index.shape != (len(self),):
            raise InvalidCloudError(f"Mask has {index.shape} entries for {len(self)} points.")
        return self.replace(
            points=self.points[index],
            fields={k: v[index] for k, v in self.fields.items()},
            name=self.name if name is None else name,
        )

    def with_points(self, points: np.ndarray, name: str | None = None) -> PointCloud:
        """Same fields, new local coordinates in the same shift (e.g. after smoothing)."""
        return self.replace(points=points, name=self.name if name is None else name)

    def with_field(
        self, field_name: str, values: np.ndarray, class_names: Mapping[int, str] | None = None
    ) -> PointCloud:
        """A cloud with ``field_name`` added or replaced (and its class names, if a label)."""
        fields = dict(self.fields)
        fields[field_name] = np.asarray(values)
        names = dict(self.class_names)
        if class_names is not None:
            names[field_name] = dict(class_names)
        return self.replace(fields=fields, class_names=names)

    def without_field(self, field_name: str) -> PointCloud:
        fields = {k: v for k, v in self.fields.items() if k != field_name}
        names = {k: v for k, v in self.class_names.items() if k != field_name}
        return self.replace(fields=fields, class_names=names)

    def with_shift(self, shift: np.ndarray) -> PointCloud:
        """The same global points expressed relative to another shift."""
        shift = np.asarray(shift, dtype=np.float64)
        return self.replace(points=self.points + (self.shift - shift), shift=shift)


def as_points(data: PointCloud | np.ndarray) -> np.ndarray:
    """The (N, 3) float64 local coordinates of a cloud, or an array checked to be (N, 3)."""
    points = data.points if isinstance(data, PointCloud) else np.asarray(data, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InvalidCloudError(f"Points must be an (N, 3) array, got shape {points.shape}.")
    return points


def validate_points(cloud: PointCloud, operation: str, minimum: int = 1) -> None:
    """Raise :class:`InvalidCloudError` unless ``cloud`` has ``minimum`` finite points."""
    if len(cloud) < minimum:
        raise InvalidCloudError(
            f"{operation} needs at least {minimum} points; layer '{cloud.name}' has {len(cloud)}."
        )
    if not np.isfinite(cloud.points).all():
        raise InvalidCloudError(
            f"{operation}: layer '{cloud.name}' has NaN or infinite coordinates."
        )

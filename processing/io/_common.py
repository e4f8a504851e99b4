"""Helpers shared by the format readers and writers.

Readers return a :class:`RawScan` (global coordinates plus fields); the
dispatch in :mod:`processing.io` turns it into a :class:`PointCloud`, dropping
non-finite points and choosing the global shift in one place, so every format
behaves the same.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from processing.cloud import INTENSITY, NORMALS, RGB, PointCloud
from processing.errors import ScanReadError


@dataclass
class RawScan:
    """What a format reader found: coordinates, fields and class names.

    Either ``global_points`` (absolute coordinates) or ``local_points`` plus
    ``shift`` is set; the LAS reader fills the latter directly so survey
    coordinates never pass through a float64 array of millions.
    """

    global_points: np.ndarray | None = None
    local_points: np.ndarray | None = None
    shift: np.ndarray | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    class_names: dict[str, dict[int, str]] = field(default_factory=dict)
    name: str | None = None


def read_head(path: Path, size: int = 64) -> bytes:
    with open(path, "rb") as handle:
        return handle.read(size)


def load_numbers(text: str, **options) -> np.ndarray:
    """``np.loadtxt`` as a 2-D float64 table; text without numbers is a table of 0 rows.

    numpy warns about an empty input, which would reach the user's stderr as a
    second line; the readers report an empty table themselves.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "loadtxt: input contained no data", UserWarning)
        return np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2, **options)


def parsed_as(path: Path, name: str, values: np.ndarray, dtype, kind: str) -> np.ndarray:
    """Numbers parsed from text as the type the header declares for them.

    Floats may overflow to infinity (a coordinate that does; the point is then
    dropped as non-finite). An integer property must hold whole numbers in its
    type's range: numpy would silently wrap 300 into a uchar or turn NaN into
    an arbitrary integer, so such a value is refused, naming the property.
    """
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        with np.errstate(over="ignore", invalid="ignore"):
            return values.astype(dtype)
    info = np.iinfo(dtype)
    # 2**bits (or 2**(bits-1)) is exact as a float where info.max of a 64-bit type is not.
    above = 2.0 ** (info.bits - (1 if dtype.kind == "i" else 0))
    bad = ~np.isfinite(values) | (values < info.min) | (values >= above)
    if bad.any():
        position = tuple(np.argwhere(bad)[0])
        raise ScanReadError(
            path,
            f"{kind} '{name}' is declared as {dtype} ({info.min}..{info.max}) but point "
            f"{position[0] + 1:,} holds {float(values[position]):g}.",
        )
    return values.astype(dtype)


def colours_to_uint8(values: np.ndarray) -> np.ndarray:
    """(N, 3) colours of any numeric type to uint8.

    16-bit colours (max above 255) are divided by 257 so 65535 maps to 255;
    floats in [0, 1] are taken as fractions.
    """
    values = np.asarray(values)
    if values.dtype == np.uint8:
        return values
    if values.size == 0:
        return values.astype(np.uint8)
    if values.dtype.kind == "f":
        finite = values[np.isfinite(values)]
        top = float(finite.max()) if finite.size else 0.0
        if top <= 1.0:
            values = np.nan_to_num(values) * 255.0
        elif top > 255.0:
            values = np.nan_to_num(values) / 257.0
        return np.clip(np.rint(values), 0, 255).astype(np.uint8)
    if int(values.max()) > 255:
        # Integer division by 257 maps 0..65535 exactly onto 0..255.
        if values.dtype == np.uint16:
            return (values // np.uint16(257)).astype(np.uint8)
        return (values.astype(np.int64) // 257).clip(0, 255).astype(np.uint8)
    return np.clip(values, 0, 255).astype(np.uint8)


def is_integral(values: np.ndarray) -> bool:
    """True when every finite value of a float array is a whole number."""
    values = np.asarray(values)
    if values.dtype.kind in "biu":
        return True
    finite = values[np.isfinite(values)]
    return bool(finite.size) and bool(np.all(finite == np.round(finite)))


def narrow_integral(values: np.ndarray) -> np.ndarray:
    """Whole-number float columns (from text files) as int32 when they fit."""
    if (
        values.dtype.kind == "f"
        and np.isfinite(values).all()
        and is_integral(values)
        and values.size
        and np.abs(values).max() < 2**31
    ):
        return values.astype(np.int32)
    return values


def finalize(
    raw: RawScan,
    path: Path,
    current_shift: np.ndarray | None,
    name: str,
) -> PointCloud:
    """Drop non-finite points, choose the shift and build the cloud."""
    if raw.local_points is not None:
        points = raw.local_points
        shift = np.zeros(3) if raw.shift is None else np.asarray(raw.shift, dtype=np.float64)
    else:
        points = np.asarray(raw.global_points, dtype=np.float64)
        shift = None
    if points.ndim != 2 or points.shape[1] != 3:
        raise ScanReadError(path, f"the coordinates have shape {points.shape}, expected (N, 3).")
    if len(points) == 0:
        raise ScanReadError(path, "the file contains no points.")
    finite = np.isfinite(points).all(axis=1)
    fields = raw.fields
    notes: list[str] = []
    if not finite.all():
        if not finite.any():
            raise ScanReadError(path, "no point has finite coordinates (all are NaN or infinite).")
        skipped = int(len(points) - finite.sum())
        # Organised scans (PCD, E57 grids) mark missing returns this way; the rest is usable.
        notes.append(
            f"{skipped:,} of {len(points):,} points in {path.name} had NaN or infinite "
            "coordinates and were skipped."
        )
        points = points[finite]
        fields = {k: v[finite] for k, v in fields.items()}
    for key, values in fields.items():
        if len(values) != len(points):
            raise ScanReadError(
                path, f"field '{key}' has {len(values)} values for {len(points)} points."
            )
    if shift is None:
        return PointCloud.from_global(
            points,
            fields,
            current_shift=current_shift,
            class_names=raw.class_names,
            name=raw.name or name,
            source=path,
        ).replace(notes=tuple(notes))
    return PointCloud(
        points=points,
        shift=shift,
        fields=fields,
        class_names=raw.class_names,
        name=raw.name or name,
        source=path,
        notes=tuple(notes),
    )


def columns_for_export(cloud: PointCloud) -> list[tuple[str, np.ndarray]]:
    """The cloud's fields as named 1-D columns, in a stable order.

    ``rgb`` becomes red/green/blue, ``normals`` nx/ny/nz, any other (N, k)
    field ``name_0 .. name_{k-1}``.
    """
    columns: list[tuple[str, np.ndarray]] = []
    for key, values in cloud.fields.items():
        values = np.asarray(values)
        if values.dtype == bool:
            values = values.astype(np.uint8)
        if key == RGB and values.ndim == 2 and values.shape[1] == 3:
            rgb = colours_to_uint8(values)
            columns += [("red", rgb[:, 0]), ("green", rgb[:, 1]), ("blue", rgb[:, 2])]
        elif key == NORMALS and values.ndim == 2 and values.shape[1] == 3:
            columns += [("nx", values[:, 0]), ("ny", values[:, 1]), ("nz", values[:, 2])]
        elif values.ndim == 1:
            columns.append((key, values))
        else:
            flat = values.reshape(len(values), -1)
            columns += [(f"{key}_{i}", flat[:, i]) for i in range(flat.shape[1])]
    return columns


#: Column names (lower case) that mean colour channels, per channel.
_COLOUR_NAMES = (
    ("red", "green", "blue"),
    ("r", "g", "b"),
    ("diffuse_red", "diffuse_green", "diffuse_blue"),
    ("colorred", "colorgreen", "colorblue"),
)
_NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))
_INTENSITY_NAMES = ("intensity", "scalar_intensity")


def group_columns(columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Named 1-D columns (besides x, y, z) to BuildScan fields.

    Colour triples become ``rgb`` (uint8), normal triples ``normals``, alpha
    is dropped, and every other column stays a field under its own name.
    """
    lower = {name.lower(): name for name in columns}
    fields: dict[str, np.ndarray] = {}
    used: set[str] = set()
    for triple in _COLOUR_NAMES:
        if all(t in lower for t in triple) and RGB not in fields:
            names = [lower[t] for t in triple]
            fields[RGB] = colours_to_uint8(np.column_stack([columns[n] for n in names]))
            used.update(names)
    for alpha in ("alpha", "a", "diffuse_alpha"):
        if alpha in lower and RGB in fields:
            used.add(lower[alpha])
    for triple in _NORMAL_NAMES:
        if all(t in lower for t in triple) and NORMALS not in fields:
            names = [lower[t] for t in triple]
            fields[NORMALS] = np.column_stack([columns[n] for n in names]).astype(np.float64)
            used.update(names)
    for name, values in columns.items():
        if name in used:
            continue
        if name.lower() in _INTENSITY_NAMES and INTENSITY not in fields:
            fields[INTENSITY] = np.asarray(values, dtype=np.float32)
        else:
            fields[name] = values
    return fields

"""NumPy files: ``.npy`` arrays and BuildScan's own lossless ``.npz`` layout.

NPZ layout (written by :func:`write_npz`, read back exactly):

``points``       (N, 3) float64, local coordinates
``shift``        (3,) float64 global shift (absent: ``points`` are global)
``name``         0-d unicode string, the layer name
``class_names``  0-d unicode string, JSON ``{field: {code: name}}``
any other key    one field (a field whose name collides with the keys above
                 is stored as ``field:<name>``)

Arrays are loaded with ``allow_pickle=False``: a scan file never runs code.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from processing.cloud import RGB, PointCloud
from processing.errors import ScanReadError
from processing.io._common import RawScan, colours_to_uint8, is_integral

_RESERVED = ("points", "shift", "name", "class_names")
_PREFIX = "field:"


def read_npy(path: Path) -> RawScan:
    """An (N, 3+) array: x, y, z, then rgb (6 colour-like columns) or ``field_3`` ..."""
    array = np.load(path, allow_pickle=False)
    if array.dtype.names:
        names = [n for n in array.dtype.names]
        if not all(a in names for a in "xyz"):
            raise ScanReadError(path, f"the structured array has no x, y, z fields ({names}).")
        xyz = np.column_stack([array[a].astype(np.float64) for a in "xyz"])
        fields = {n: np.asarray(array[n]) for n in names if n not in "xyz"}
        return RawScan(global_points=xyz, fields=fields)
    if array.ndim != 2 or array.shape[1] < 3 or array.dtype.kind not in "iuf":
        raise ScanReadError(
            path, f"expected an (N, 3+) numeric array, found shape {array.shape} of {array.dtype}."
        )
    xyz = array[:, :3].astype(np.float64)
    extra = array[:, 3:]
    if extra.shape[1] == 3 and is_integral(extra) and extra.min() >= 0 and extra.max() <= 255:
        return RawScan(global_points=xyz, fields={RGB: colours_to_uint8(extra)})
    fields = {f"field_{i + 3}": extra[:, i].copy() for i in range(extra.shape[1])}
    return RawScan(global_points=xyz, fields=fields)


def _string(value: np.ndarray) -> str:
    return str(value.item() if isinstance(value, np.ndarray) else value)


def read_npz(path: Path) -> RawScan:
    """BuildScan's NPZ layout (see the module docstring); ``xyz`` is accepted for points."""
    with np.load(path, allow_pickle=False) as archive:
        keys = list(archive.keys())
        point_key = "points" if "points" in keys else "xyz" if "xyz" in keys else None
        if point_key is None:
            raise ScanReadError(path, f"the archive has no 'points' array (keys: {keys}).")
        points = np.asarray(archive[point_key], dtype=np.float64)
        shift = np.asarray(archive["shift"], dtype=np.float64) if "shift" in keys else None
        name = _string(archive["name"]) if "name" in keys else None
        class_names: dict[str, dict[int, str]] = {}
        if "class_names" in keys:
            try:
                decoded = json.loads(_string(archive["class_names"]))
                class_names = {
                    f: {int(c): str(n) for c, n in m.items()} for f, m in decoded.items()
                }
            except (ValueError, AttributeError, TypeError) as exc:
                raise ScanReadError(path, f"'class_names' is not valid JSON ({exc}).") from None
        fields = {}
        for key in keys:
            if key in _RESERVED or key == point_key:
                continue
            field_name = key[len(_PREFIX) :] if key.startswith(_PREFIX) else key
            fields[field_name] = np.asarray(archive[key])
    if points.ndim != 2 or points.shape[1] != 3:
        raise ScanReadError(path, f"'points' has shape {points.shape}, expected (N, 3).")
    if shift is not None:
        if shift.shape != (3,):
            raise ScanReadError(path, f"'shift' has shape {shift.shape}, expected (3,).")
        return RawScan(
            local_points=points, shift=shift, fields=fields, class_names=class_names, name=name
        )
    return RawScan(global_points=points, fields=fields, class_names=class_names, name=name)


def write_npz(cloud: PointCloud, path: Path) -> None:
    """Lossless NPZ: local points, shift, every field, class names and layer name."""
    arrays: dict[str, np.ndarray] = {
        "points": np.asarray(cloud.points),
        "shift": np.asarray(cloud.shift),
        "name": np.array(cloud.name),
        "class_names": np.array(
            json.dumps({f: {str(c): n for c, n in m.items()} for f, m in cloud.class_names.items()})
        ),
    }
    for key, values in cloud.fields.items():
        values = np.asarray(values)
        if values.dtype.kind not in "biuf":
            raise TypeError(f"field '{key}' of type {values.dtype} cannot be stored without pickle")
        arrays[_PREFIX + key if key in _RESERVED or key.startswith(_PREFIX) else key] = values
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)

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
import math
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np

from processing.cloud import RGB, PointCloud
from processing.errors import ScanReadError
from processing.io._common import RawScan, colours_to_uint8, is_integral

_RESERVED = ("points", "shift", "name", "class_names")
_PREFIX = "field:"
#: An archive may expand beyond both limits only when its data really is that large:
#: real scans deflate about 1.1-3 fold, a "zip bomb" of repeated points a thousandfold.
_MAX_UNPACKED_BYTES = 256 * 2**20
_MAX_EXPANSION = 100


#: numpy refuses headers above 10,000 characters by default, but only after reading them.
_MAX_NPY_HEADER = 65_536


def _read_npy_header(handle, available: int) -> tuple[tuple[int, ...], np.dtype, int]:
    """Shape, dtype and data size an ``.npy`` stream of ``available`` bytes declares.

    The header length is checked before numpy reads the header: numpy reads
    whatever length the file declares (up to 4 GB) in one call.
    """
    version = np.lib.format.read_magic(handle)
    if version not in ((1, 0), (2, 0), (3, 0)):
        raise ValueError(f"unknown format version {version}")
    start = handle.tell()
    width = 2 if version == (1, 0) else 4
    raw = handle.read(width)
    if len(raw) < width:
        raise ValueError("the header length is cut off")
    (length,) = struct.unpack("<H" if width == 2 else "<I", raw)
    if length > min(_MAX_NPY_HEADER, available - start - width):
        raise ValueError(f"the header declares {length:,} bytes")
    handle.seek(start)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(handle)
    else:
        shape, _, dtype = np.lib.format.read_array_header_2_0(handle)
    if dtype.hasobject:
        raise ValueError(f"the array holds Python objects ({dtype}), which need pickle")
    return shape, dtype, math.prod(shape) * dtype.itemsize


def _describe(shape, dtype: np.dtype) -> str:
    return f"shape {tuple(shape)} of {dtype}"


def check_npy_size(path: Path) -> None:
    """The array an ``.npy`` file declares must be exactly the bytes it holds."""
    with open(path, "rb") as handle:
        try:
            shape, dtype, data_bytes = _read_npy_header(handle, path.stat().st_size)
        except ValueError as exc:
            raise ScanReadError(path, f"the NPY header is damaged ({exc}).") from None
        start = handle.tell()
        found = handle.seek(0, 2) - start
    if data_bytes != found:
        state = "truncated" if found < data_bytes else "longer than its header says"
        raise ScanReadError(
            path,
            f"the file is {state}: its header declares {_describe(shape, dtype)} "
            f"({data_bytes:,} bytes), the file holds {found:,}.",
        )


def check_npz_sizes(path: Path) -> None:
    """Check every member's declared array against the archive before anything is unpacked.

    Each ``.npy`` member's header must match the size the zip directory gives
    it, and the archive must not unpack to more than both
    :data:`_MAX_UNPACKED_BYTES` and :data:`_MAX_EXPANSION` times its
    compressed size.
    """
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ScanReadError(path, f"the file is not a valid NPZ (zip) archive ({exc}).") from None
    with archive:
        unpacked = packed = 0
        for info in archive.infolist():
            unpacked += info.file_size
            packed += info.compress_size
            if not info.filename.endswith(".npy"):
                continue
            member = info.filename[: -len(".npy")]
            try:
                with archive.open(info) as handle:
                    shape, dtype, data_bytes = _read_npy_header(handle, info.file_size)
                    header_bytes = handle.tell()
            except (ValueError, EOFError, OSError, RuntimeError, NotImplementedError,
                    zipfile.BadZipFile, zlib.error) as exc:  # fmt: skip
                raise ScanReadError(
                    path, f"the header of array '{member}' is damaged ({exc})."
                ) from None
            if header_bytes + data_bytes != info.file_size:
                raise ScanReadError(
                    path,
                    f"array '{member}' declares {_describe(shape, dtype)} "
                    f"({data_bytes:,} bytes) but the archive holds "
                    f"{info.file_size - header_bytes:,} bytes of it.",
                )
    if unpacked > _MAX_UNPACKED_BYTES and unpacked > _MAX_EXPANSION * max(packed, 1):
        raise ScanReadError(
            path,
            f"the archive declares {unpacked:,} bytes of arrays packed into {packed:,} "
            f"({unpacked / max(packed, 1):,.0f}-fold compression); a real scan does not "
            f"compress more than {_MAX_EXPANSION}-fold, so it is refused rather than "
            "unpacked into memory.",
        )


def read_npy(path: Path) -> RawScan:
    """An (N, 3+) array: x, y, z, then rgb (6 colour-like columns) or ``field_3`` ..."""
    check_npy_size(path)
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
    check_npz_sizes(path)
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
        if not np.isfinite(shift).all():
            raise ScanReadError(path, f"'shift' is not finite ({shift.tolist()}).")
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

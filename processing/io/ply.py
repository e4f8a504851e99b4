"""PLY (Stanford polygon format) reading and writing, vectorised with numpy.

Open3D's reader drops every vertex property it does not know (confidence,
labels, scalar fields), so BuildScan parses PLY itself: binary bodies are
viewed with one structured dtype (``np.frombuffer``), ASCII bodies go through
``np.loadtxt``. Elements other than ``vertex`` are skipped (a mesh loads as its
vertices); an element with list properties can only be skipped when it comes
after the vertices, which is where every writer puts faces.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from processing.cloud import PointCloud
from processing.errors import ScanReadError
from processing.io._common import (
    RawScan,
    columns_for_export,
    group_columns,
    load_numbers,
    parsed_as,
)

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_NUMPY_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int",
                 "u4": "uint", "f4": "float", "f8": "double"}  # fmt: skip


@dataclass
class _Element:
    name: str
    count: int
    properties: list[tuple[str, str]]  # (name, numpy type code); list props: type "list"


def _parse_header(path: Path, data: bytes) -> tuple[str, list[_Element], int]:
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ScanReadError(path, "not a PLY file (no 'ply' magic or no 'end_header').")
    body_start = data.find(b"\n", end)
    body_start = len(data) if body_start < 0 else body_start + 1
    fmt = ""
    elements: list[_Element] = []
    for raw_line in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        words = raw_line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            try:
                count = int(words[2])
            except ValueError:
                raise ScanReadError(path, f"bad PLY element line '{raw_line}'.") from None
            if count < 0:
                raise ScanReadError(
                    path, f"the PLY element '{words[1]}' has a negative count ({count})."
                )
            elements.append(_Element(words[1], count, []))
        elif words[0] == "property" and elements:
            if len(words) == 5 and words[1] == "list":
                elements[-1].properties.append((words[4], "list"))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1].properties.append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise ScanReadError(path, f"unsupported PLY property line '{raw_line}'.")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ScanReadError(path, f"unknown PLY format '{fmt}'.")
    return fmt, elements, body_start


def _vertex_columns(path: Path, fmt: str, elements: list[_Element], body: memoryview):
    """The vertex element as a dict of 1-D columns."""
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise ScanReadError(path, "the PLY file has no 'vertex' element.")
    index = names.index("vertex")
    vertex = elements[index]
    if any(kind == "list" for _, kind in vertex.properties):
        raise ScanReadError(path, "PLY vertex elements with list properties are not supported.")
    if fmt == "ascii":
        return _ascii_vertices(path, elements[:index], vertex, body)
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = 0
    for before in elements[:index]:
        if any(kind == "list" for _, kind in before.properties):
            raise ScanReadError(
                path, f"cannot skip the PLY element '{before.name}' (list) before the vertices."
            )
        offset += before.count * np.dtype([(n, order + k) for n, k in before.properties]).itemsize
    dtype = np.dtype([(n, order + k) for n, k in vertex.properties])
    needed = offset + vertex.count * dtype.itemsize
    if len(body) < needed:
        raise ScanReadError(
            path,
            f"the file is truncated: {vertex.count} vertices need {needed} bytes of data, "
            f"found {len(body)}.",
        )
    table = np.frombuffer(body, dtype=dtype, count=vertex.count, offset=offset)
    # Native byte order and contiguous columns, so later maths is fast.
    return {n: table[n].astype(np.dtype(k), copy=True) for n, k in vertex.properties}


def _ascii_vertices(path: Path, before: list[_Element], vertex: _Element, body: memoryview):
    if vertex.count == 0:
        return {name: np.empty(0, dtype=kind) for name, kind in vertex.properties}
    text = bytes(body)
    newlines = np.flatnonzero(np.frombuffer(text, dtype=np.uint8) == 10)
    skip = sum(e.count for e in before)
    start = (
        0 if skip == 0 else (int(newlines[skip - 1]) + 1 if len(newlines) >= skip else len(text))
    )
    last = skip + vertex.count - 1
    stop = int(newlines[last]) if len(newlines) > last else len(text)
    width = len(vertex.properties)
    # Count the vertex lines first: a file cut mid-line would otherwise surface as
    # numpy's "number of columns changed" message.
    tail = text[int(newlines[-1]) + 1 :].strip() if len(newlines) else text.strip()
    lines = len(newlines) - skip + (1 if tail else 0)
    if lines < vertex.count:
        raise ScanReadError(
            path,
            f"the file is truncated: {vertex.count:,} vertices declared, "
            f"{max(lines, 0):,} lines found.",
        )
    try:
        values = load_numbers(text[start:stop].decode("ascii"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ScanReadError(path, f"the ASCII vertex data is not numeric ({exc}).") from None
    if values.size == 0:
        values = values.reshape(0, width)
    if values.shape[0] < vertex.count:
        raise ScanReadError(
            path, f"the file is truncated: {vertex.count} vertices declared, {len(values)} found."
        )
    if values.shape[1] != width:
        raise ScanReadError(
            path, f"vertex lines have {values.shape[1]} values, the header declares {width}."
        )
    return {
        name: parsed_as(path, name, values[:, i], kind, "vertex property")
        for i, (name, kind) in enumerate(vertex.properties)
    }


def read_ply(path: Path) -> RawScan:
    """Read the vertices of an ASCII or binary PLY file with all their properties."""
    data = path.read_bytes()
    fmt, elements, body_start = _parse_header(path, data)
    columns = _vertex_columns(path, fmt, elements, memoryview(data)[body_start:])
    missing = [axis for axis in "xyz" if axis not in columns]
    if missing:
        raise ScanReadError(path, f"the PLY vertices have no {', '.join(missing)} property.")
    xyz = np.column_stack([columns.pop(a).astype(np.float64) for a in "xyz"])
    return RawScan(global_points=xyz, fields=group_columns(columns))


def _ply_column(values: np.ndarray) -> np.ndarray:
    """A column as a type PLY can hold (it has no 64-bit integers or bools)."""
    if values.dtype == bool:
        return values.astype(np.uint8)
    if values.dtype.kind in "iu" and values.dtype.itemsize == 8:
        lo, hi = (int(values.min()), int(values.max())) if values.size else (0, 0)
        if lo >= -(2**31) and hi < 2**31:
            return values.astype(np.int32)
        return values.astype(np.float64)
    if values.dtype.kind not in "iuf":
        raise TypeError(f"field of type {values.dtype} cannot be written to PLY")
    if values.dtype.kind == "f" and values.dtype.itemsize not in (4, 8):
        return values.astype(np.float32)
    return values


def write_ply(cloud: PointCloud, path: Path) -> None:
    """Binary little-endian PLY: double x, y, z, uchar colours, every field."""
    columns = [("x", None), ("y", None), ("z", None)]
    # PLY names are single words; a field named "x" would shadow the coordinate.
    extra = [
        ("_".join(n.split()) or "field", _ply_column(v))
        for n, v in columns_for_export(cloud)
        if n not in ("x", "y", "z")
    ]
    dtype = np.dtype(
        [(n, "<f8") for n, _ in columns] + [(n, v.dtype.newbyteorder("<")) for n, v in extra]
    )
    table = np.empty(len(cloud), dtype=dtype)
    global_points = cloud.global_points
    for i, axis in enumerate("xyz"):
        table[axis] = global_points[:, i]
    del global_points
    for name, values in extra:
        table[name] = values
    lines = ["ply", "format binary_little_endian 1.0", "comment written by BuildScan"]
    lines.append(f"element vertex {len(cloud)}")
    for name in dtype.names:
        code = dtype[name].str[1:]
        lines.append(f"property {_NUMPY_TO_PLY[code]} {name}")
    lines.append("end_header")
    with open(path, "wb") as handle:
        handle.write(("\n".join(lines) + "\n").encode("ascii"))
        table.tofile(handle)

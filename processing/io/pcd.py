"""PCD (Point Cloud Library) reading: ascii, binary and binary_compressed.

Follows the PCD v0.7 specification (pointclouds.org, "The PCD file format"):
a text header (FIELDS, SIZE, TYPE, COUNT, WIDTH, HEIGHT, POINTS, DATA), then
the points. ``binary`` stores points one after another (array of structures);
``binary_compressed`` stores two little-endian uint32 (compressed size,
decompressed size) and an LZF stream of the fields one after another
(structure of arrays). Packed ``rgb``/``rgba`` floats hold 0x00RRGGBB.
Organised clouds (HEIGHT > 1) mark missing pixels with NaN coordinates; those
points are dropped by the dispatcher.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from processing.cloud import INTENSITY, RGB
from processing.errors import ScanReadError
from processing.io._common import RawScan, group_columns, load_numbers, parsed_as
from processing.io.lzf import LzfError, lzf_decompress

_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
          ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}  # fmt: skip


#: The most an LZF stream can expand: a 3-byte back-reference yields at most 264 bytes.
_LZF_MAX_EXPANSION = 88


def _parse_header(path: Path, data: bytes) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    pos = 0
    while pos < len(data):
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        words = line.split()
        header[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            return header, pos
        if len(header) > 20:
            break
    raise ScanReadError(path, "not a PCD file (no DATA line in the header).")


def _header_int(path: Path, key: str, value: str) -> int:
    try:
        number = int(value)
    except ValueError:
        raise ScanReadError(
            path, f"the PCD header's {key} '{value}' is not a whole number."
        ) from None
    if number < 0:
        raise ScanReadError(path, f"the PCD header's {key} is negative ({number}).")
    return number


def _layout(path: Path, header: dict[str, list[str]]) -> tuple[list[tuple[str, str, int]], int]:
    names = header.get("FIELDS")
    if not names:
        raise ScanReadError(path, "the PCD header has no FIELDS line.")
    sizes = header.get("SIZE", [])
    types = header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * len(names))
    if not (len(sizes) == len(types) == len(counts) == len(names)):
        raise ScanReadError(path, "the PCD header's FIELDS, SIZE, TYPE and COUNT disagree.")
    layout = []
    for name, size, kind, count in zip(names, sizes, types, counts, strict=True):
        code = _TYPES.get((kind.upper(), _header_int(path, "SIZE", size)))
        if code is None:
            raise ScanReadError(path, f"unsupported PCD field type {kind}{size} for '{name}'.")
        repeats = _header_int(path, "COUNT", count)
        if repeats == 0:
            raise ScanReadError(path, f"the PCD header's COUNT of '{name}' is 0.")
        layout.append((name, code, repeats))
    width = _header_int(path, "WIDTH", (header.get("WIDTH") or ["0"])[0])
    height = _header_int(path, "HEIGHT", (header.get("HEIGHT") or ["1"])[0])
    if not header.get("POINTS"):
        return layout, width * height
    n_points = _header_int(path, "POINTS", header["POINTS"][0])
    if "WIDTH" in header and n_points != width * height:
        # PCL refuses these too: which of the two counts is right cannot be known.
        raise ScanReadError(
            path,
            f"the PCD header declares POINTS {n_points:,} but WIDTH x HEIGHT is "
            f"{width:,} x {height:,} = {width * height:,}.",
        )
    return layout, n_points


def _struct_dtype(layout: list[tuple[str, str, int]]) -> np.dtype:
    parts = []
    for i, (name, code, count) in enumerate(layout):
        # "_" marks padding; several may occur, so give each a unique name.
        key = f"_pad{i}" if name == "_" else name
        parts.append((key, "<" + code, (count,)) if count > 1 else (key, "<" + code))
    return np.dtype(parts)


def _read_body(path: Path, data: memoryview, kind: str, layout, n_points: int) -> np.ndarray:
    dtype = _struct_dtype(layout)
    if kind == "ascii":
        width = sum(count for _, _, count in layout)
        try:
            values = load_numbers(bytes(data).decode("ascii"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise ScanReadError(path, f"the ASCII point data is not numeric ({exc}).") from None
        if values.size == 0:
            values = values.reshape(0, width)
        if values.shape[1] != width:
            raise ScanReadError(
                path, f"point lines have {values.shape[1]} values, the header declares {width}."
            )
        if len(values) < n_points:
            raise ScanReadError(
                path, f"the file is truncated: {n_points} points declared, {len(values)} found."
            )
        table = np.zeros(len(values), dtype=dtype)
        column = 0
        for (name, code, count), key in zip(layout, dtype.names, strict=True):
            block = values[:, column : column + count]
            # ASCII rgb is the packed value, written as a float or an integer.
            block = parsed_as(path, name, block, code, "field")
            table[key] = block[:, 0] if count == 1 else block
            column += count
        return table[:n_points]
    if kind == "binary":
        needed = n_points * dtype.itemsize
        if len(data) < needed:
            raise ScanReadError(
                path,
                f"the file is truncated: {n_points} points need {needed} bytes, found {len(data)}.",
            )
        return np.frombuffer(data, dtype=dtype, count=n_points)
    if kind == "binary_compressed":
        if len(data) < 8:
            raise ScanReadError(path, "the file is truncated: no compressed-size header.")
        compressed, raw_size = struct.unpack("<II", data[:8])
        if len(data) - 8 < compressed:
            raise ScanReadError(
                path,
                f"the file is truncated: {compressed} compressed bytes declared, "
                f"{len(data) - 8} found.",
            )
        if raw_size > _LZF_MAX_EXPANSION * compressed:
            # Checked before the output buffer is allocated: a damaged size cannot cost gigabytes.
            raise ScanReadError(
                path,
                f"the header of the compressed data is damaged: {compressed:,} compressed bytes "
                f"cannot expand to the declared {raw_size:,} (LZF expands at most "
                f"{_LZF_MAX_EXPANSION}-fold).",
            )
        if raw_size != n_points * dtype.itemsize:
            raise ScanReadError(
                path,
                f"the compressed data expands to {raw_size} bytes, "
                f"{n_points} points need {n_points * dtype.itemsize}.",
            )
        try:
            raw = lzf_decompress(data[8 : 8 + compressed], raw_size)
        except LzfError as exc:
            raise ScanReadError(path, f"the compressed point data is corrupt ({exc}).") from None
        table = np.empty(n_points, dtype=dtype)
        offset = 0
        for key in dtype.names:
            field_dtype = dtype[key]
            column = np.frombuffer(raw, dtype=field_dtype.base, offset=offset,
                                   count=n_points * max(1, int(np.prod(field_dtype.shape))))  # fmt: skip
            table[key] = column.reshape((n_points, *field_dtype.shape))
            offset += n_points * field_dtype.itemsize
        return table
    raise ScanReadError(path, f"unknown PCD DATA type '{kind}'.")


def _unpack_rgb(values: np.ndarray) -> np.ndarray:
    packed = np.ascontiguousarray(values).view(np.uint32)
    return np.column_stack([(packed >> 16) & 0xFF, (packed >> 8) & 0xFF, packed & 0xFF]).astype(
        np.uint8
    )


def read_pcd(path: Path) -> RawScan:
    """Read a PCD file with every field (rgb unpacked, padding dropped)."""
    data = path.read_bytes()
    header, body_start = _parse_header(path, data)
    layout, n_points = _layout(path, header)
    kind = header["DATA"][0].lower() if header["DATA"] else ""
    table = _read_body(path, memoryview(data)[body_start:], kind, layout, n_points)
    names = [name for name, _, _ in layout]
    missing = [axis for axis in "xyz" if axis not in names]
    if missing:
        raise ScanReadError(path, f"the PCD fields have no {', '.join(missing)}.")
    xyz = np.column_stack([table[a].astype(np.float64) for a in "xyz"])
    columns: dict[str, np.ndarray] = {}
    fields: dict[str, np.ndarray] = {}
    for name, code, count in layout:
        if name in ("x", "y", "z", "_") or name.startswith("_"):
            continue
        values = np.array(table[name])
        if name in ("rgb", "rgba") and code in ("f4", "u4", "i4") and count == 1:
            fields[RGB] = _unpack_rgb(values)
        elif count == 1:
            columns[name] = values
        else:
            fields[name] = values
    fields.update(group_columns(columns))
    if INTENSITY in fields:
        fields[INTENSITY] = np.asarray(fields[INTENSITY], dtype=np.float32)
    return RawScan(global_points=xyz, fields=fields)

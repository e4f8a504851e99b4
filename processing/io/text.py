"""Delimited text point clouds: XYZ, TXT, CSV, ASC, PTS.

The delimiter (comma, semicolon, tab or spaces) is detected from the first
data line; an optional header line names the columns (``x,y,z``, ``//X Y Z``
as CloudCompare writes it, ``r g b``, ``red green blue``, ``intensity`` ...).
Leica PTS files start with a point count, which is skipped. Without a header
the columns are read by count, the conventions of common scanners' exports:

== ============================================================
3  x y z
4  x y z intensity
6  x y z r g b
7  x y z intensity r g b (PTS) or x y z r g b intensity, from the value ranges
== ============================================================
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from processing.cloud import INTENSITY, RGB, PointCloud
from processing.errors import ScanReadError
from processing.io._common import (
    RawScan,
    colours_to_uint8,
    columns_for_export,
    group_columns,
    is_integral,
    load_numbers,
    narrow_integral,
)

_COMMENTS = ("#", "//", "%")
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eEdD][+-]?\d+)?$|^[+-]?(nan|inf)$", re.I)
#: Header names that mean the coordinates.
_AXES = {"x": 0, "y": 1, "z": 2, "easting": 0, "northing": 1, "elevation": 2, "height": 2}
_RENAMES = {"i": INTENSITY, "class": "classification", "classification": "classification"}


def _split(line: str, delimiter: str | None) -> list[str]:
    parts = line.split(delimiter) if delimiter else line.split()
    return [p.strip().strip('"').strip("'") for p in parts]


def _detect_delimiter(line: str) -> str | None:
    # Semicolon first: with it, a comma is the decimal separator (European exports).
    for candidate in (";", "\t", ","):
        if candidate in line:
            return candidate
    return None


def _is_number(token: str) -> bool:
    return bool(_NUMBER.match(token))


def _colour_like(values: np.ndarray) -> bool:
    """Whole numbers in 0..255, or fractions in 0..1: plausible colour channels."""
    if not values.size or not np.isfinite(values).all() or values.min() < 0:
        return False
    return bool((is_integral(values) and values.max() <= 255) or values.max() <= 1.0)


def _headerless_fields(values: np.ndarray) -> dict[str, np.ndarray]:
    width = values.shape[1]
    if width == 4:
        return {INTENSITY: values[:, 3].astype(np.float32)}
    if width == 6 and _colour_like(values[:, 3:6]):
        return {RGB: colours_to_uint8(values[:, 3:6])}
    if width == 7:
        colour_last = _colour_like(values[:, 4:7])
        colour_first = _colour_like(values[:, 3:6])
        if colour_first and not colour_last:
            return {
                RGB: colours_to_uint8(values[:, 3:6]),
                INTENSITY: values[:, 6].astype(np.float32),
            }
        if colour_last:  # also when both fit: PTS order, intensity first
            return {
                INTENSITY: values[:, 3].astype(np.float32),
                RGB: colours_to_uint8(values[:, 4:7]),
            }
    return {f"field_{i}": narrow_integral(values[:, i]) for i in range(3, width)}


#: Lines before the last one whose layout tells whether the last one is complete.
_LAYOUT_SAMPLE = 50


def _fraction_length(token: str) -> int | None:
    """Characters after the decimal separator ("12.340" -> 3, "1.5e+02" -> 5), None without one."""
    match = re.match(r"^[+-]?\d*[.,](.*)$", token)
    return None if match is None else len(match.group(1))


def _check_last_line(
    path: Path, text: str, lines: list[str], first_data: int, delimiter: str | None
) -> None:
    """Refuse a file cut off in its last line.

    A last line without a newline is complete when it has as many values as
    the lines before it and, where those lines print the last column with a
    fixed number of decimals (as every exporter does), as many decimals too.
    """
    if text.endswith(("\n", "\r")):
        return
    data = [
        number
        for number in range(len(lines) - 1, first_data - 1, -1)
        if lines[number].strip() and not lines[number].strip().startswith(_COMMENTS)
    ][: _LAYOUT_SAMPLE + 1]
    if len(data) < 2:
        return
    last, before = data[0], data[1:]
    last_tokens = _split(lines[last].strip(), delimiter)
    previous = [_split(lines[number].strip(), delimiter) for number in before]
    width = len(previous[0])
    if len(last_tokens) < width:
        raise ScanReadError(
            path,
            f"the file ends in the middle of line {last + 1}: it has {len(last_tokens)} "
            f"values, the lines before it have {width}; the file looks cut off.",
        )
    if len(last_tokens) != width or any(len(tokens) != width for tokens in previous):
        return
    lengths = {_fraction_length(tokens[-1]) for tokens in previous}
    if len(lengths) != 1 or None in lengths:
        return  # no fixed number of decimals to compare with
    (expected,) = lengths
    found = _fraction_length(last_tokens[-1])
    if found is None or found < expected:
        raise ScanReadError(
            path,
            f"the file ends in the middle of line {last + 1}: its last value "
            f"'{last_tokens[-1]}' is shorter than that column's values on the lines before "
            f"(such as '{previous[0][-1]}'); the file looks cut off.",
        )


def read_text(path: Path) -> RawScan:
    """Read a delimited text point cloud (see the module docstring for the layouts)."""
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        try:
            text = raw.decode("latin-1")
        except UnicodeDecodeError:
            raise ScanReadError(path, "the file is not text.") from None
    if "\x00" in text[:4096]:
        raise ScanReadError(path, "the file is binary, not a text point cloud.")
    lines = text.splitlines()
    names: list[str] | None = None
    first_data = None
    delimiter = None
    for number, line in enumerate(lines):
        stripped = line.strip()
        if not stripped:
            continue
        is_comment = stripped.startswith(_COMMENTS)
        body = stripped.lstrip("#/% ").strip() if is_comment else stripped
        tokens = _split(body, _detect_delimiter(body))
        if first_data is None and names is None and tokens and not all(map(_is_number, tokens)):
            lowered = [t.lower() for t in tokens]
            if {"x", "y", "z"} <= set(lowered) or {"easting", "northing"} <= set(lowered):
                names = tokens
                continue
        if is_comment:
            continue
        if len(tokens) == 1 and _is_number(tokens[0]) and first_data is None:
            continue  # the point count at the top of a PTS file
        first_data = number
        delimiter = _detect_delimiter(stripped)
        break
    if first_data is None:
        raise ScanReadError(path, "the file contains no points.")
    _check_last_line(path, text, lines, first_data, delimiter)
    body_text = "\n".join(lines[first_data:])
    decimal_comma = delimiter == ";" and "," in lines[first_data]
    if decimal_comma:
        body_text = body_text.replace(",", ".")
    try:
        values = load_numbers(body_text, delimiter=delimiter, comments=_COMMENTS)
    except ValueError as exc:
        raise ScanReadError(path, f"the text is not a table of numbers ({exc}).") from None
    if values.size == 0:
        raise ScanReadError(path, "the file contains no points.")
    width = values.shape[1]
    if width < 3:
        raise ScanReadError(path, f"each line needs at least x, y and z; found {width} values.")
    if names is None:
        return RawScan(global_points=values[:, :3].copy(), fields=_headerless_fields(values))
    if len(names) != width:
        raise ScanReadError(
            path, f"the header names {len(names)} columns but the lines have {width} values."
        )
    lowered = [n.lower() for n in names]
    axes = [None, None, None]
    for column, name in enumerate(lowered):
        axis = _AXES.get(name)
        if axis is not None and axes[axis] is None:
            axes[axis] = column
    if any(a is None for a in axes):
        raise ScanReadError(path, f"the header {names} does not name x, y and z columns.")
    columns: dict[str, np.ndarray] = {}
    for column, name in enumerate(names):
        if column in axes:
            continue
        key = _RENAMES.get(name.lower(), name)
        columns[key] = narrow_integral(values[:, column])
    fields = group_columns(columns)
    return RawScan(global_points=values[:, axes].copy(), fields=fields)


def write_text(cloud: PointCloud, path: Path, target: Path) -> None:
    """Write a header line and one line per point; comma-separated for .csv.

    Coordinates are global with 4 decimals (0.1 mm, exact enough at 1e7),
    floats with 7 significant digits (float32) or 10 (float64), integers as
    integers.
    """
    delimiter = "," if target.suffix.lower() == ".csv" else " "
    columns = columns_for_export(cloud)
    names = ["x", "y", "z"] + [name.replace(delimiter, "_") for name, _ in columns]
    formats = ["%.4f"] * 3
    arrays = [cloud.global_points]
    for _, values in columns:
        if values.dtype.kind in "biu":
            formats.append("%d")
        elif values.dtype.itemsize <= 4:
            formats.append("%.7g")
        else:
            formats.append("%.10g")
        arrays.append(values.reshape(-1, 1))
    header = delimiter.join(names)
    if delimiter == " ":
        header = "//" + header  # CloudCompare's convention for a header in .txt/.xyz
    table = np.hstack([a.astype(np.float64) for a in arrays])
    with open(path, "w", encoding="utf-8", newline="\n") as handle:
        handle.write(header + "\n")
        np.savetxt(handle, table, fmt=formats, delimiter=delimiter)

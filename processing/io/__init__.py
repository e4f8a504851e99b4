"""Reading and writing point-cloud files: one entry point each, format by extension.

:func:`read_scan` returns one :class:`~processing.cloud.PointCloud` layer named
after the file, in a local frame whose global shift is reused from the session
when the file fits it. :func:`write_scan` restores global coordinates and
writes atomically, never over the file a layer came from nor over any other
file read so far (see :mod:`processing.atomic`).

Supported formats (readers in the sibling modules):

========================  =====  =====  =====================================
format                    read   write  notes
========================  =====  =====  =====================================
PLY                       yes    yes    ascii / binary; all vertex properties
PCD                       yes    no     ascii / binary / binary_compressed
LAS / LAZ 1.0-1.4         yes    yes    laspy + lazrs; extra bytes kept
E57                       yes    no     every scan, poses applied
XYZ TXT CSV ASC PTS       yes    yes    delimiter and header detected
NPY / NPZ                 yes    NPZ    NPZ is BuildScan's lossless layout
========================  =====  =====  =====================================

Examples
--------
>>> from processing.io import read_scan, write_scan          # doctest: +SKIP
>>> cloud = read_scan("facade.laz")                           # doctest: +SKIP
>>> write_scan(cloud, "facade.ply")                           # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from processing.atomic import atomic_output, register_input
from processing.cloud import PointCloud
from processing.errors import OperationCancelled, ScanReadError, ScanWriteError

# The format modules are used through their module (``las.read_las``), so a test
# can replace one reader or writer on its module.
from processing.io import e57, las, numpy_io, pcd, ply, text
from processing.io._common import RawScan, finalize, read_head
from processing.progress import CancelFlag, ProgressCallback, check_cancel, report

__all__ = [
    "READ_EXTENSIONS",
    "WRITE_EXTENSIONS",
    "open_dialog_filter",
    "read_e57_scans",
    "read_scan",
    "save_dialog_filter",
    "write_scan",
]

_TEXT = (".xyz", ".txt", ".csv", ".asc", ".pts")
_READ_FORMATS = {
    ".ply": "ply",
    ".pcd": "pcd",
    ".las": "las",
    ".laz": "las",
    ".e57": "e57",
    ".npy": "npy",
    ".npz": "npz",
    **{ext: "text" for ext in _TEXT},
}
_WRITE_FORMATS = {
    ".ply": "ply",
    ".las": "las",
    ".laz": "las",
    ".csv": "text",
    ".txt": "text",
    ".xyz": "text",
    ".npz": "npz",
}
READ_EXTENSIONS: tuple[str, ...] = tuple(_READ_FORMATS)
WRITE_EXTENSIONS: tuple[str, ...] = tuple(_WRITE_FORMATS)

_FILTER_GROUPS = (
    ("LAS/LAZ", (".las", ".laz")),
    ("PLY", (".ply",)),
    ("PCD", (".pcd",)),
    ("E57", (".e57",)),
    ("Text", _TEXT),
    ("NumPy", (".npy", ".npz")),
)
_FORMAT_NAMES = {"ply": "PLY", "pcd": "PCD", "las": "LAS/LAZ", "e57": "E57",
                 "npy": "NPY", "npz": "NPZ", "text": "text"}  # fmt: skip


def _dialog_filter(extensions: tuple[str, ...], everything: str) -> str:
    def patterns(exts) -> str:
        return " ".join(f"*{e}" for e in exts)

    parts = [f"{everything} ({patterns(extensions)})"]
    for label, group in _FILTER_GROUPS:
        kept = tuple(e for e in group if e in extensions)
        if kept:
            parts.append(f"{label} ({patterns(kept)})")
    parts.append("All files (*)")
    return ";;".join(parts)


def open_dialog_filter() -> str:
    """Qt file-dialog filter for opening scans, e.g. ``"Point clouds (*.ply ...);;..."``."""
    return _dialog_filter(READ_EXTENSIONS, "Point clouds")


def save_dialog_filter() -> str:
    """Qt file-dialog filter for the formats :func:`write_scan` can write."""
    return _dialog_filter(WRITE_EXTENSIONS, "Point clouds")


def _sniff(head: bytes) -> str | None:
    """The format a file's first bytes announce, or None (text or unknown)."""
    if head.startswith(b"ply") and head[3:4] in (b"\n", b"\r"):
        return "ply"
    if head.startswith(b"LASF"):
        return "las"
    if head.startswith(b"ASTM-E57"):
        return "e57"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith(b"PK\x03\x04"):
        return "npz"
    # PCD headers may open with any number of comment lines before VERSION/FIELDS.
    if head.lstrip().startswith(b"# .PCD") or re.search(rb"^(VERSION|FIELDS) ", head, re.M):
        return "pcd"
    return None


#: Mesh and BIM files a user may pick as a scan by mistake (processing.models reads them).
_DESIGN_MODEL_EXTENSIONS = (".obj", ".stl", ".off", ".gltf", ".glb", ".ifc")


def _choose_format(path: Path) -> str:
    head = read_head(path, 1024)
    sniffed = _sniff(head)
    by_extension = _READ_FORMATS.get(path.suffix.lower())
    if sniffed is not None:
        # The content wins when the extension lies (a .txt that is really a PLY).
        return sniffed
    if by_extension is None:
        if path.suffix.lower() in _DESIGN_MODEL_EXTENSIONS:
            raise ScanReadError(
                path,
                "this is a design model, not a scan; load it with 'Load model…' in the Risk map "
                "panel (or as MODEL of the 'distance' command).",
            )
        raise ScanReadError(
            path,
            f"unknown point-cloud format '{path.suffix or '(no extension)'}'; "
            f"supported: {', '.join(READ_EXTENSIONS)}.",
        )
    if by_extension != "text":
        raise ScanReadError(
            path, f"the content is not a {_FORMAT_NAMES[by_extension]} file (wrong header)."
        )
    return "text"


def _read_raw(fmt: str, path: Path, current_shift, progress, cancel) -> RawScan:
    if fmt == "las":
        return las.read_las(path, current_shift, progress, cancel)
    if fmt == "e57":
        return e57.merge_scans(e57.read_e57_raw(path, progress, cancel))

    readers: dict[str, Callable[[Path], RawScan]] = {
        "ply": ply.read_ply,
        "pcd": pcd.read_pcd,
        "npy": numpy_io.read_npy,
        "npz": numpy_io.read_npz,
        "text": text.read_text,
    }
    return readers[fmt](path)


def _check_readable(path: Path) -> None:
    if not path.exists():
        raise ScanReadError(path, "the file does not exist.")
    if not path.is_file():
        raise ScanReadError(path, "this is not a file.")
    if path.stat().st_size == 0:
        raise ScanReadError(path, "the file is empty (0 bytes).")


def read_scan(
    path: str | Path,
    *,
    current_shift: np.ndarray | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
) -> PointCloud:
    """Read a point-cloud file as one layer.

    Parameters
    ----------
    path
        The file; its format comes from the extension, or from its first bytes
        when they contradict the extension.
    current_shift
        (3,) global shift already used by the session's layers; reused when the
        file fits within :data:`processing.cloud.SHIFT_LIMIT` of it.
    progress, cancel
        Optional progress callback (fraction, message) and cancel flag.

    Returns
    -------
    PointCloud
        Named after the file stem, ``source`` set to ``path``. Points with NaN
        or infinite coordinates are dropped. An E57 file with several scans
        gives all of them merged, poses applied, with a ``scan_index`` field.

    Raises
    ------
    ScanReadError
        Missing, empty, truncated, malformed or unsupported file, or no finite
        point in it; the message names the file and the problem.
    OperationCancelled
        When ``cancel`` returned true.
    """
    path = Path(path)
    _check_readable(path)
    # Whatever reads a scan must not write over it (see processing.atomic).
    register_input(path)
    check_cancel(cancel)
    report(progress, 0.0, f"Reading {path.name}")
    try:
        fmt = _choose_format(path)
        # NaN and overflowing values are expected in damaged files; they are dropped or
        # refused with a message, never reported as numpy warnings on stderr.
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            raw = _read_raw(fmt, path, current_shift, progress, cancel)
            cloud = finalize(raw, path, current_shift, path.stem)
        claimed = _READ_FORMATS.get(path.suffix.lower())
        if claimed != fmt:
            # Read by content; the user should still learn the name is wrong before sharing it.
            name = _FORMAT_NAMES[fmt]
            cloud = cloud.replace(
                notes=(
                    *cloud.notes,
                    f"{path.name} is a {name} file despite its "
                    f"'{path.suffix or '(no extension)'}' extension; it was read as {name}.",
                )
            )
    except (ScanReadError, OperationCancelled):
        raise
    except MemoryError:
        raise ScanReadError(path, "not enough memory to load this file.") from None
    except Exception as exc:  # noqa: BLE001 - library errors (laspy, pye57) become ours
        raise ScanReadError(path, f"{type(exc).__name__}: {exc}") from exc
    report(progress, 1.0, f"Read {len(cloud):,} points from {path.name}")
    return cloud


def read_e57_scans(
    path: str | Path, *, current_shift: np.ndarray | None = None
) -> list[PointCloud]:
    """Every scan of an E57 file as its own layer (pose applied), all in one shift.

    Layers are named ``<stem>/<scan name>`` (or ``<stem>_<index>``).
    """
    path = Path(path)
    _check_readable(path)
    register_input(path)
    try:
        if _sniff(read_head(path)) != "e57":
            raise ScanReadError(path, "the content is not an E57 file (wrong header).")
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            scans = e57.read_e57_raw(path)
        # One shift for all scans so they stay registered to each other.
        shift = finalize(e57.merge_scans(scans), path, current_shift, path.stem).shift
        clouds = []
        for index, scan in enumerate(scans):
            if not len(scan.global_points):
                continue  # a scan whose points are all invalid gives no layer
            label = f"{path.stem}/{scan.name}" if scan.name else f"{path.stem}_{index}"
            clouds.append(finalize(dataclasses.replace(scan, name=label), path, shift, label))
    except (ScanReadError, OperationCancelled):
        raise
    except Exception as exc:  # noqa: BLE001 - library errors become ours
        raise ScanReadError(path, f"{type(exc).__name__}: {exc}") from exc
    return clouds


def write_scan(
    cloud: PointCloud,
    path: str | Path,
    *,
    label_field: str | None = None,
    progress: ProgressCallback | None = None,
) -> Path:
    """Write a layer in global coordinates, format from the extension, atomically.

    Parameters
    ----------
    cloud
        The layer; ``points + shift`` are written.
    path
        Target file; one of :data:`WRITE_EXTENSIONS`. It must not be the file
        the layer was read from.
    label_field
        Integer field holding class codes. LAS/LAZ store it as
        ``classification`` (LAS 1.4 point format 6, or 7 with colour, when a
        code exceeds 31); the other formats write it as a field.
    progress
        Optional progress callback.

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    ScanWriteError
        Unsupported extension, empty layer, missing label field, target is the
        source, or the write failed; an existing file at ``path`` is untouched.
    """
    target = Path(path)
    fmt = _WRITE_FORMATS.get(target.suffix.lower())
    if fmt is None:
        raise ScanWriteError(
            target,
            f"cannot write '{target.suffix or '(no extension)'}' files; "
            f"choose one of {', '.join(WRITE_EXTENSIONS)}.",
        )
    if len(cloud) == 0:
        raise ScanWriteError(target, f"layer '{cloud.name}' has no points.")
    if not np.isfinite(cloud.points).all():
        raise ScanWriteError(target, f"layer '{cloud.name}' has NaN or infinite coordinates.")
    if label_field is not None:
        if label_field not in cloud.fields:
            raise ScanWriteError(target, f"layer '{cloud.name}' has no field '{label_field}'.")
        if np.asarray(cloud.fields[label_field]).dtype.kind not in "biu":
            raise ScanWriteError(target, f"field '{label_field}' does not hold integer classes.")
    report(progress, 0.0, f"Writing {target.name}")
    if target.name.lower().endswith(".copc.laz"):  # the octree layout, not plain LAZ
        from processing.io.copc_write import write_copc

        return write_copc(cloud, target, label_field=label_field, progress=progress)
    with atomic_output(target, protect=(cloud.source,)) as tmp:
        try:
            _write(fmt, cloud, tmp, target, label_field, progress)
        except ScanWriteError:
            raise
        except Exception as exc:  # noqa: BLE001 - disk full, library errors: ours
            raise ScanWriteError(target, f"{type(exc).__name__}: {exc}") from exc
    report(progress, 1.0, f"Wrote {len(cloud):,} points to {target.name}")
    return target


def _write(fmt, cloud, tmp: Path, target: Path, label_field, progress) -> None:
    if fmt == "las":
        las.write_las(cloud, tmp, target, label_field, progress)
    elif fmt == "ply":
        ply.write_ply(cloud, tmp)
    elif fmt == "text":
        text.write_text(cloud, tmp, target)
    else:
        numpy_io.write_npz(cloud, tmp)

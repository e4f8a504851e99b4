"""COPC files (cloud-optimised LAZ) as a streamed node source.

A COPC file (Hobu's COPC specification 1.0, 2021) is a LAZ 1.4 file whose
points are stored as an octree: every node is one independently compressed
LAZ chunk, and a hierarchy of pages (linked from the ``copc`` info record, the
file's first VLR) gives each node's voxel key, byte range and point count. A
node's points are a coarser sample of its region, its children refine it, and
nothing is duplicated, which is exactly a :class:`~processing.lodstream.nodes.NodeSource`.

:class:`CopcSource` parses the hierarchy once (checked against the file, so a
damaged file is refused with one sentence before any decoder trusts it) and
decompresses a node's chunk only when it is read. The file stays valid LAZ, so
a COPC that cannot be streamed can still be read whole as plain LAZ:
:func:`copc_problem` says why streaming is refused.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from processing.atomic import register_input
from processing.classes import ASPRS_CLASS_NAMES
from processing.cloud import CLASSIFICATION, INTENSITY, RGB, choose_shift
from processing.errors import InvalidParameterError, ScanReadError
from processing.io.las import _stored_class_names, check_las_header
from processing.lodstream.nodes import LodNodes, NodeData, NodeRequest
from processing.progress import CancelFlag, ProgressCallback

__all__ = ["CopcSource", "copc_problem", "is_copc", "write_copc"]

COPC_USER_ID = b"copc"
INFO_RECORD_ID = 1
#: Fields a COPC source gives, with the LAS dimension each comes from.
RETURN_NUMBER = "return_number"
NUMBER_OF_RETURNS = "number_of_returns"
#: One hierarchy entry: voxel key (level, x, y, z), offset, byte size, point count.
_ENTRY = np.dtype(
    [
        ("level", "<i4"),
        ("x", "<i4"),
        ("y", "<i4"),
        ("z", "<i4"),
        ("offset", "<u8"),
        ("byte_size", "<i4"),
        ("point_count", "<i4"),
    ]
)
#: Deeper than any real octree (2**30 cells a side), shallow enough for exact arithmetic.
_MAX_LEVEL = 30
#: A compressed node may expand at most this much (real LAZ compresses 5-20 fold);
#: a larger declared count is a damaged entry that would make the decoder allocate it.
_MAX_EXPANSION = 1000
_MIN_EXPANSION_LIMIT = 64 * 2**20
#: Cells a side of a node's sampling grid when the info record gives no spacing
#: (the resolution Entwine and PDAL write by default).
_DEFAULT_CELLS = 128


def is_copc(path: str | Path) -> bool:
    """Whether ``path`` looks like a COPC file: LAS 1.4 whose first VLR is COPC info.

    Reads only the header and the first VLR's header; never raises (an
    unreadable file is simply not COPC).
    """
    try:
        with open(path, "rb") as handle:
            head = handle.read(375)
            if len(head) < 375 or not head.startswith(b"LASF") or head[24:26] != b"\x01\x04":
                return False
            header_size, _point_offset, n_vlrs = struct.unpack_from("<HII", head, 94)
            if n_vlrs < 1:
                return False
            handle.seek(header_size)
            vlr = handle.read(54)
    except (OSError, ValueError):
        return False
    if len(vlr) < 54:
        return False
    user_id = vlr[2:18].rstrip(b"\0")
    (record_id,) = struct.unpack_from("<H", vlr, 18)
    return user_id == COPC_USER_ID and record_id == INFO_RECORD_ID


def copc_problem(path: str | Path) -> str | None:
    """None when ``path`` streams as COPC; else one sentence why not.

    A file that is not COPC, or whose hierarchy is damaged, may still be a
    valid LAZ file: the caller can read it whole instead (``read_scan``).
    """
    if not is_copc(path):
        return "it is not a COPC file (no COPC info record first in a LAS 1.4 header)."
    try:
        CopcSource(path).close()
    except ScanReadError as exc:
        return exc.problem
    return None


def write_copc(
    source,
    path: str | Path,
    *,
    label_field: str | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
) -> Path:
    """Write a tile store or a point cloud as COPC (:mod:`processing.io.copc_write`)."""
    from processing.io.copc_write import write_copc as write

    return write(source, path, label_field=label_field, progress=progress, cancel=cancel)


class CopcSource:
    """A :class:`~processing.lodstream.nodes.NodeSource` over a COPC file.

    Nodes are the octree's (empty ones included, so every node's parent is
    its voxel's parent), sorted by level so parents come first. Boxes are
    the voxels clipped to the header's bounds, in the local frame
    (``global = local + shift``); ``spacing`` halves per level from the info
    record's root spacing. Nodes are read whole (``prefix_ok`` False).

    Fields: ``classification``, ``intensity`` (float32, as the LAS reader
    gives it), ``rgb`` ((m, 3) uint8; 16-bit colours divided by 257),
    ``return_number`` and ``number_of_returns``, where the point format has
    them. Whether colours are 16-bit and whether the classification says
    anything (all zero means never classified, and is left out as the LAS
    reader does) is decided once from the first node with points, the root,
    a uniform sample of the whole file.

    Parameters
    ----------
    path
        The ``.copc.laz`` file.

    Raises
    ------
    ScanReadError
        The file is not COPC, or its header or hierarchy contradicts the file
        (offsets past the end, counts that do not add up, a page that cannot
        be parsed, a root node that does not decompress).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.name = self.path.name.removesuffix(".laz").removesuffix(".copc")
        if not self.path.is_file():
            raise ScanReadError(self.path, "the file does not exist.")
        if not is_copc(self.path):
            raise ScanReadError(
                self.path,
                "it is not a COPC file (no COPC info record first in a LAS 1.4 header).",
            )
        check_las_header(self.path)
        register_input(self.path)
        with open(self.path, "rb") as handle:
            size = handle.seek(0, 2)
            handle.seek(0)
            self._read_header(handle)
            entries = self._read_hierarchy(handle, size)
        self._build_nodes(entries)
        self._choose_fields()

    # --- opening ---------------------------------------------------------------------
    def _refuse(self, problem: str) -> ScanReadError:
        return ScanReadError(self.path, problem)

    def _read_header(self, handle) -> None:
        import laspy
        from laspy.copc import CopcInfoVlr

        try:
            header = laspy.LasHeader.read_from(handle)
        except Exception as exc:  # noqa: BLE001 - laspy's errors for a bad header
            raise self._refuse(f"the LAS header cannot be parsed ({exc}).") from None
        info = header.vlrs[0] if len(header.vlrs) else None
        if not isinstance(info, CopcInfoVlr):
            raise self._refuse("the COPC info record cannot be parsed.")
        laszip = header.vlrs.get("LasZipVlr")
        if not laszip:
            raise self._refuse("the points are not compressed (no LASzip record): not COPC.")
        self._header = header
        self._info = info
        self._laszip = bytes(laszip[0].record_data)
        self._format = header.point_format
        self._record_size = int(header.point_format.size)
        self._scales = np.asarray(header.scales, dtype=np.float64)
        self._offsets = np.asarray(header.offsets, dtype=np.float64)
        centre = np.asarray(info.center, dtype=np.float64)
        half = float(info.halfsize)
        if not (np.all(np.isfinite(centre)) and np.isfinite(half) and half > 0):
            raise self._refuse(
                f"the COPC info record's octree cube (centre {centre.tolist()}, half size "
                f"{half}) is not a finite cube."
            )
        self._cube = (centre - half, 2.0 * half)
        mins = np.asarray(header.mins, dtype=np.float64)
        maxs = np.asarray(header.maxs, dtype=np.float64)
        usable = np.all(np.isfinite(mins)) and np.all(np.isfinite(maxs)) and np.all(mins <= maxs)
        if not usable:  # a stale or damaged header: the octree cube bounds the points too
            mins, maxs = centre - half, centre + half
        self._header_bounds = (mins, maxs)
        self.shift = choose_shift(mins, maxs, None)
        self.bounds = (mins - self.shift, maxs - self.shift)

    def _read_hierarchy(self, handle, size: int) -> np.ndarray:
        """Every node entry of every page, pages followed from the root page."""
        info = self._info
        first_evlr = int(self._header.start_of_first_evlr or 0)
        data_start = int(self._header.offset_to_point_data) + 8  # after the chunk-table offset
        data_end = first_evlr if data_start < first_evlr <= size else size
        pages = [(int(info.hierarchy_root_offset), int(info.hierarchy_root_size), "root")]
        seen: set[int] = set()
        total = 0
        nodes = []
        while pages:
            offset, length, key = pages.pop()
            where = f"the hierarchy page of node {key}"
            if offset in seen:
                raise self._refuse(f"{where} is linked twice (a loop in the hierarchy).")
            seen.add(offset)
            total += length
            if total > size:  # pages of a sound hierarchy never overlap
                raise self._refuse("the hierarchy's pages overlap (more page bytes than file).")
            if length <= 0 or length % _ENTRY.itemsize:
                raise self._refuse(
                    f"{where} is {length} bytes long, not a whole number of "
                    f"{_ENTRY.itemsize}-byte entries."
                )
            if offset + length > size:
                raise self._refuse(
                    f"{where} ({length:,} bytes at {offset:,}) runs past the end of the file "
                    f"({size:,} bytes)."
                )
            handle.seek(offset)
            raw = handle.read(length)
            if len(raw) != length:
                raise self._refuse(f"{where} cannot be read (the file is cut short).")
            entries = np.frombuffer(raw, dtype=_ENTRY)
            self._check_entries(entries, where, (data_start, data_end, size))
            for entry in entries[entries["point_count"] == -1]:
                child = _key_text(entry)
                pages.append((int(entry["offset"]), int(entry["byte_size"]), child))
            nodes.append(entries[entries["point_count"] >= 0])
        entries = np.concatenate(nodes)
        keys = entries[["level", "x", "y", "z"]]
        if len(np.unique(keys)) != len(keys):
            raise self._refuse("the hierarchy lists the same node twice.")
        total = int(entries["point_count"].astype(np.int64).sum())
        declared = int(self._header.point_count)
        if total != declared:
            raise self._refuse(
                f"the hierarchy's nodes hold {total:,} points, the header declares {declared:,}."
            )
        if declared == 0:
            raise self._refuse("the file contains no points.")
        return entries

    def _check_entries(self, entries: np.ndarray, where: str, layout) -> None:
        data_start, data_end, size = layout
        level = entries["level"]
        bad = (level < 0) | (level > _MAX_LEVEL)
        for axis in "xyz":
            cells = np.left_shift(np.int64(1), np.clip(level, 0, _MAX_LEVEL).astype(np.int64))
            bad |= (entries[axis] < 0) | (entries[axis] >= cells)
        if np.any(bad):
            entry = entries[np.argmax(bad)]
            raise self._refuse(f"{where} holds an impossible voxel key {_key_text(entry)}.")
        count = entries["point_count"].astype(np.int64)
        if np.any(count < -1):
            entry = entries[np.argmax(count < -1)]
            raise self._refuse(
                f"{where} gives node {_key_text(entry)} a point count of {entry['point_count']}."
            )
        start = entries["offset"].astype(np.uint64)
        length = entries["byte_size"].astype(np.int64)
        has_points = count > 0
        chunk_end = start + np.maximum(length, 0).astype(np.uint64)
        outside = has_points & (
            (length <= 0) | (start < np.uint64(data_start)) | (chunk_end > np.uint64(data_end))
        )
        if np.any(outside):
            entry = entries[np.argmax(outside)]
            raise self._refuse(
                f"{where} puts node {_key_text(entry)}'s {entry['byte_size']:,} bytes at "
                f"{entry['offset']:,}, outside the point data ({data_start:,}..{data_end:,})."
            )
        limit = np.maximum(_MIN_EXPANSION_LIMIT, _MAX_EXPANSION * np.maximum(length, 0))
        bloated = has_points & (count * self._record_size > limit)
        if np.any(bloated):
            entry = entries[np.argmax(bloated)]
            raise self._refuse(
                f"{where} declares {entry['point_count']:,} points for node "
                f"{_key_text(entry)} in {entry['byte_size']:,} compressed bytes, beyond the "
                f"{_MAX_EXPANSION}-fold compression LAZ achieves."
            )
        pages = count == -1
        page_end = start + np.maximum(length, 0).astype(np.uint64)
        broken = pages & ((length <= 0) | (page_end > np.uint64(size)))
        if np.any(broken):
            entry = entries[np.argmax(broken)]
            raise self._refuse(
                f"{where} links a page for node {_key_text(entry)} ({entry['byte_size']:,} "
                f"bytes at {entry['offset']:,}) outside the file ({size:,} bytes)."
            )

    def _build_nodes(self, entries: np.ndarray) -> None:
        order = np.lexsort((entries["z"], entries["y"], entries["x"], entries["level"]))
        entries = entries[order]
        level = entries["level"].astype(np.int64)
        cells = np.column_stack([entries[a].astype(np.int64) for a in "xyz"])
        index = {
            (int(d), *map(int, c)): i for i, (d, c) in enumerate(zip(level, cells, strict=True))
        }
        parent = np.full(len(entries), -1, dtype=np.int64)
        for i, (d, c) in enumerate(zip(level, cells, strict=True)):
            x, y, z = (int(v) for v in c)
            for up in range(1, int(d) + 1):
                # A missing entry is skipped: the nearest listed ancestor is the parent.
                found = index.get((int(d) - up, x >> up, y >> up, z >> up))
                if found is not None:
                    parent[i] = found
                    break
        origin, side = self._cube
        size = side / np.power(2.0, level)
        lo = origin + cells * size[:, None]
        hi = lo + size[:, None]
        mins, maxs = self._header_bounds
        lo, hi = np.maximum(lo, mins), np.minimum(hi, maxs)
        # A voxel outside the header's bounds (a stale header) keeps its own box.
        empty = np.any(lo > hi, axis=1)
        lo[empty] = (origin + cells * size[:, None])[empty]
        hi[empty] = lo[empty] + size[empty, None]
        spacing = float(self._info.spacing)
        if not (np.isfinite(spacing) and spacing > 0):
            spacing = side / _DEFAULT_CELLS
        self._entries = entries
        self.nodes = LodNodes(
            lo=lo - self.shift,
            hi=hi - self.shift,
            count=entries["point_count"].astype(np.int64),
            spacing=spacing / np.power(2.0, level),
            parent=parent,
            prefix_ok=False,
        )

    def _choose_fields(self) -> None:
        import laspy

        names = set(self._format.dimension_names)
        first = int(np.argmax(self.nodes.count > 0))
        with open(self.path, "rb") as handle:
            probe = self._decode(handle, first, laspy.DecompressionSelection.all())
        fields: dict[str, tuple[np.dtype, tuple[int, ...]]] = {}
        if CLASSIFICATION in names and np.any(probe[CLASSIFICATION]):
            fields[CLASSIFICATION] = (np.dtype(np.uint8), ())
        if INTENSITY in names:
            fields[INTENSITY] = (np.dtype(np.float32), ())
        self._rgb16 = False
        if "red" in names:
            fields[RGB] = (np.dtype(np.uint8), (3,))
            top = max(int(np.max(probe[c], initial=0)) for c in ("red", "green", "blue"))
            self._rgb16 = top > 255
        for name in (RETURN_NUMBER, NUMBER_OF_RETURNS):
            if name in names:
                fields[name] = (np.dtype(np.uint8), ())
        self.fields = fields
        self.class_names: dict[str, dict[int, str]] = {}
        if CLASSIFICATION in fields:
            self.class_names[CLASSIFICATION] = dict(ASPRS_CLASS_NAMES)
        for name, names_of in _stored_class_names(self._header).items():
            if name in fields:
                self.class_names[name] = {**self.class_names.get(name, {}), **names_of}

    # --- reading ---------------------------------------------------------------------
    @property
    def n_points(self) -> int:
        return self.nodes.n_points

    def voxel_key(self, node: int) -> tuple[int, int, int, int]:
        """The COPC voxel key (level, x, y, z) of node ``node``."""
        entry = self._entries[node]
        return int(entry["level"]), int(entry["x"]), int(entry["y"]), int(entry["z"])

    def read(self, requests: Sequence[NodeRequest], fields: Sequence[str] = ()) -> list[NodeData]:
        """Rows ``start:stop`` of each requested node (the node is decompressed whole).

        Thread-safe: every call reads through its own file handle.

        Raises
        ------
        ScanReadError
            A node whose chunk is cut short or does not decompress (named by
            its voxel key).
        InvalidParameterError
            A field this source does not have.
        """
        unknown = [name for name in fields if name not in self.fields]
        if unknown:
            raise InvalidParameterError(
                f"{self.path.name} has no field {unknown[0]!r}; it has {sorted(self.fields)}."
            )
        selection = self._selection(fields)
        out = []
        with open(self.path, "rb") as handle:
            for node, start, stop in requests:
                node = int(node)
                if not 0 <= node < len(self.nodes):
                    raise InvalidParameterError(
                        f"{self.path.name} has {len(self.nodes)} nodes; node {node} asked."
                    )
                count = int(self.nodes.count[node])
                start, stop = max(0, int(start)), min(int(stop), count)
                if start >= stop:
                    out.append(self._empty(fields))
                    continue
                record = self._decode(handle, node, selection)[start:stop]
                out.append(self._node_data(record, fields))
        return out

    def close(self) -> None:
        return None  # no handle is held between reads

    def _selection(self, fields: Sequence[str]):
        import laspy

        flags = laspy.DecompressionSelection
        selection = flags.XY_RETURNS_CHANNEL | flags.Z
        if CLASSIFICATION in fields:
            selection |= flags.CLASSIFICATION
        if INTENSITY in fields:
            selection |= flags.INTENSITY
        if RGB in fields:
            selection |= flags.RGB
        return selection

    def _decode(self, handle, node: int, selection) -> np.ndarray:
        """The node's point records (a laspy ``PackedPointRecord``)."""
        import lazrs
        from laspy import PackedPointRecord

        entry = self._entries[node]
        count, length = int(entry["point_count"]), int(entry["byte_size"])
        where = f"node {_key_text(entry)} of the COPC hierarchy"
        if count == 0:
            return PackedPointRecord.zeros(0, self._format)
        handle.seek(int(entry["offset"]))
        compressed = handle.read(length)
        if len(compressed) != length:
            raise self._refuse(f"{where} is cut short ({len(compressed):,} of {length:,} bytes).")
        raw = np.zeros(count * self._record_size, dtype=np.uint8)
        try:
            lazrs.decompress_points_with_chunk_table(
                compressed, self._laszip, raw, [(count, length)], selection.to_lazrs()
            )
        except BaseException as exc:
            # lazrs reports a Rust panic as pyo3's PanicException, a BaseException.
            if not isinstance(exc, Exception) and type(exc).__name__ != "PanicException":
                raise
            raise self._refuse(f"{where} does not decompress ({exc}).") from None
        return PackedPointRecord.from_buffer(raw, self._format)

    def _node_data(self, record, fields: Sequence[str]) -> NodeData:
        base = self._offsets - self.shift
        points = np.empty((len(record), 3), dtype=np.float32)
        for axis, raw in enumerate(("X", "Y", "Z")):
            points[:, axis] = record[raw] * self._scales[axis] + base[axis]
        values = {}
        for name in fields:
            if name == RGB:
                rgb = np.column_stack([record[c] for c in ("red", "green", "blue")])
                values[name] = (
                    (rgb // 257).astype(np.uint8)
                    if self._rgb16
                    else np.minimum(rgb, 255).astype(np.uint8)
                )
            elif name == INTENSITY:
                values[name] = record["intensity"].astype(np.float32)
            elif name == CLASSIFICATION:
                values[name] = np.asarray(record["classification"], dtype=np.uint8)
            else:
                values[name] = np.asarray(record[name], dtype=np.uint8)
        return NodeData(points, values)

    def _empty(self, fields: Sequence[str]) -> NodeData:
        values = {
            name: np.zeros((0, *self.fields[name][1]), dtype=self.fields[name][0])
            for name in fields
        }
        return NodeData(np.zeros((0, 3), dtype=np.float32), values)


def _key_text(entry) -> str:
    return f"{entry['level']}-{entry['x']}-{entry['y']}-{entry['z']}"

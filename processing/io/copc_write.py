"""Writing COPC files (cloud-optimised LAZ) from a tile store or a point cloud.

The octree is built tile by tile; copclib (Rock Robotic's COPC library)
compresses each node and writes the hierarchy. Which node a point goes to:

* Every point gets a random priority from a hash of its point id (the same
  points always give the same file) and a *random level*: with ``R`` points
  aimed at the root, levels ``0..L`` together hold about ``R * 4**L`` points,
  so a surface (terrain, facades seen from above) is sampled evenly and the
  spacing halves per level.
* A reader walks the hierarchy from the root, so a node whose voxel holds no
  point of its own level but has children would hide them. Level by level, a
  voxel with remaining points and none of its level takes its remaining
  point of lowest priority (a greedy top-down pass; nothing is duplicated).

Memory stays at one tile: the octree cube is aligned with the store's tile
grid (its side is the tile size times a power of two), so every voxel at the
depth ``D`` of one tile and below lies in exactly one tile and its nodes are
complete once that tile is done. Only the coarse levels above ``D`` span
tiles; their points (the random ones plus ``D`` reserve points of every
tile-sized voxel, which guarantee the greedy pass a point wherever a finer
node exists) are kept until the end, about ``R / 3`` points per tile.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np

from processing.atomic import atomic_output, check_output_path
from processing.cloud import CLASSIFICATION, INTENSITY, RGB, PointCloud
from processing.errors import ScanWriteError
from processing.io._common import colours_to_uint8, is_integral
from processing.progress import CancelFlag, ProgressCallback, check_cancel, report

#: Points aimed at the root node; each level below holds about four times more,
#: so nodes hold ~25 000 points (Potree and PDAL use nodes of 10^4-10^5 points).
ROOT_POINTS = 32_768
#: Millimetre coordinates, as the LAS writer uses (docs/file-formats.md).
DEFAULT_SCALE = 0.001
#: Voxel keys are packed 21 bits an axis into one int64.
_MAX_LEVEL = 21
#: LAS standard dimensions written when the source has them (others are left out).
_STANDARD = {
    "return_number": np.uint8,
    "number_of_returns": np.uint8,
    "gps_time": np.float64,
    "point_source_id": np.uint16,
    "user_data": np.uint8,
}


def write_copc(
    source,
    path: str | Path,
    *,
    label_field: str | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
) -> Path:
    """Write a tile store or a point cloud as a COPC file (LAS 1.4, point format 6 or 7).

    Parameters
    ----------
    source
        A :class:`processing.tiled.store.TileStore` (read tile by tile) or a
        :class:`processing.cloud.PointCloud`.
    path
        The output, ``NAME.copc.laz`` by convention; written atomically.
    label_field
        The field written as ``classification`` (default: ``classification``
        when present). Codes must be 0-255.
    progress, cancel
        Progress over the tiles; cancel between tiles (nothing is written).

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    ScanWriteError
        A path that is not ``.laz``, an empty source, class codes beyond
        0-255, or a failure of the COPC library.
    """
    import copclib

    target = Path(path)
    if target.suffix.lower() != ".laz":
        raise ScanWriteError(target, "a COPC file is LAZ: name it NAME.copc.laz.")
    protect = (source.source,) if isinstance(source, PointCloud) else ()
    check_output_path(target, protect)
    layout = _Layout.of(source, target)
    label = label_field or (CLASSIFICATION if CLASSIFICATION in layout.fields else None)
    if label is not None and label not in layout.fields:
        raise ScanWriteError(target, f"the source has no field '{label}'.")
    encoder = _Encoder(layout, label, target)
    with atomic_output(target, protect) as tmp:
        config = copclib.CopcConfigWriter(
            encoder.point_format,
            copclib.Vector3(*[layout.scale] * 3),
            copclib.Vector3(*layout.offsets),
        )
        info = config.copc_info
        centre = layout.cube_origin + layout.shift + layout.cube_side / 2.0
        info.center_x, info.center_y, info.center_z = (float(v) for v in centre)
        info.halfsize = layout.cube_side / 2.0
        info.spacing = layout.root_spacing
        writer = copclib.FileWriter(str(tmp), config)
        try:
            _write_nodes(writer, layout, encoder, target.parent, progress, cancel)
            header = writer.copc_config.las_header
            header.min = copclib.Vector3(*encoder.lo)
            header.max = copclib.Vector3(*encoder.hi)
        except RuntimeError as exc:  # copclib's C++ errors
            raise ScanWriteError(target, f"the COPC library failed ({exc}).") from None
        finally:
            writer.Close()
    report(progress, 1.0, f"Wrote {layout.n_points:,} points to {target.name}")
    return target


class _Layout:
    """Where the octree lies and how the source is read in parts (tiles)."""

    def __init__(self, target, *, parts, n_parts, n_points, shift, lo, hi, tile, columns, fields):
        self.parts, self.n_parts, self.n_points = parts, n_parts, n_points
        self.shift = np.asarray(shift, dtype=np.float64)
        self.fields = fields
        extent = float(np.max(hi - lo))
        # The cube starts at the tile grid's origin so that tile-sized voxels are tiles.
        origin = np.array([columns[0], columns[1], lo[2]], dtype=np.float64)
        reach = float(np.max(hi - origin))
        depth = 0
        while tile * 2**depth <= reach and depth < _MAX_LEVEL:
            depth += 1
        if tile < math.inf and tile * 2**depth <= reach:
            raise ScanWriteError(
                target,
                f"the data spans {reach:g} units, more than 2**{_MAX_LEVEL} tiles of {tile:g}: "
                "too deep an octree.",
            )
        self.tile_depth = depth if tile < math.inf else 0
        self.cube_side = tile * 2**depth if tile < math.inf else max(reach, extent) * 1.000001
        self.cube_side = max(self.cube_side, 1e-3)
        self.cube_origin = origin
        # Levels 0..L hold ROOT_POINTS * 4**L points per cube face area (see
        # _random_levels), so the spacing at level L is side / (2**L * sqrt(ROOT_POINTS)).
        self.root_spacing = self.cube_side / math.sqrt(ROOT_POINTS)
        self.min_area = 1e-4 * (tile if tile < math.inf else self.cube_side) ** 2
        global_lo, global_hi = lo + self.shift, hi + self.shift
        self.offsets = np.floor(global_lo)
        scale = DEFAULT_SCALE
        while np.any((global_hi - self.offsets) / scale >= 2**31 - 1):
            scale *= 10.0  # huge extents: coarser than 1 mm rather than overflow int32
        self.scale = scale

    @classmethod
    def of(cls, source, target: Path) -> _Layout:
        if isinstance(source, PointCloud):
            if len(source) == 0:
                raise ScanWriteError(target, "the point cloud has no points.")
            lo, hi = source.points.min(axis=0), source.points.max(axis=0)
            ids = np.arange(len(source), dtype=np.uint64)
            area = float(np.prod(hi[:2] - lo[:2]))
            return cls(
                target,
                parts=lambda: iter([(None, source.points, ids, source.fields, area)]),
                n_parts=1,
                n_points=len(source),
                shift=source.shift,
                lo=lo,
                hi=hi,
                tile=math.inf,
                columns=(lo[0], lo[1]),
                fields=dict(source.fields),
            )
        store = source
        if store.n_points == 0:
            raise ScanWriteError(target, f"the store {store.path} has no points.")
        tiles = [tid for tid in store.tile_ids if store.tiles[tid].count]

        def parts():
            for tid in tiles:
                cloud = store.read_tile(tid)
                info = store.tiles[tid]
                area = float(np.prod(info.hi[:2] - info.lo[:2]))
                yield store.grid.parse(tid), cloud.points, store.point_ids(tid), cloud.fields, area

        lo, hi = np.asarray(store.bounds[0], float), np.asarray(store.bounds[1], float)
        return cls(
            target,
            parts=parts,
            n_parts=len(tiles),
            n_points=store.n_points,
            shift=store.shift,
            lo=lo,
            hi=hi,
            tile=store.grid.tile_size,
            columns=store.grid.origin,
            fields=dict(store.fields),
        )


class _Encoder:
    """Packs points into LAS 1.4 records (format 6, 7 with colour) in the file's frame."""

    def __init__(self, layout: _Layout, label: str | None, target: Path) -> None:
        import laspy

        self.layout, self.label, self.target = layout, label, target
        self.has_rgb = RGB in layout.fields
        self.point_format = 7 if self.has_rgb else 6
        header = laspy.LasHeader(point_format=self.point_format, version="1.4")
        header.scales = np.full(3, layout.scale)
        header.offsets = layout.offsets
        self.header = header
        self.record_dtype = header.point_format.dtype()
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)
        self.intensity_range = None

    def encode(self, points: np.ndarray, fields: dict) -> tuple[np.ndarray, np.ndarray]:
        """(packed records, quantised local coordinates) of one part."""
        import laspy

        layout = self.layout
        record = laspy.ScaleAwarePointRecord.zeros(len(points), header=self.header)
        base = layout.offsets - layout.shift
        raw = np.rint((points - base) / layout.scale).astype(np.int64)
        for axis, name in enumerate(("X", "Y", "Z")):
            record[name] = raw[:, axis].astype(np.int32)
        quantised = raw * layout.scale + base
        if len(points):
            self.lo = np.minimum(self.lo, quantised.min(axis=0) + layout.shift)
            self.hi = np.maximum(self.hi, quantised.max(axis=0) + layout.shift)
        if self.label is not None:
            labels = np.asarray(fields[self.label])
            if labels.size and (not is_integral(labels) or labels.min() < 0 or labels.max() > 255):
                raise ScanWriteError(self.target, "class codes must be whole numbers 0-255.")
            record["classification"] = labels.astype(np.uint8)
        if self.has_rgb:
            rgb = colours_to_uint8(fields[RGB]).astype(np.uint16) * 257
            record["red"], record["green"], record["blue"] = rgb.T
        if INTENSITY in fields:
            record["intensity"] = _intensity(np.asarray(fields[INTENSITY], dtype=np.float64))
        for name, dtype in _STANDARD.items():
            values = fields.get(name)
            if values is None or np.asarray(values).ndim != 1:
                continue
            values = np.nan_to_num(np.asarray(values, dtype=np.float64))
            if np.dtype(dtype).kind != "f":
                info = np.iinfo(dtype)
                values = np.clip(np.rint(values), info.min, info.max)
            if name in ("return_number", "number_of_returns"):
                values = np.clip(values, 0, 15)
            record[name] = values.astype(dtype)
        if "return_number" not in fields:  # LAS 1.4 has no return 0: a single return each
            record["return_number"] = np.ones(len(points), dtype=np.uint8)
            record["number_of_returns"] = np.ones(len(points), dtype=np.uint8)
        return record.array, quantised


def _intensity(values: np.ndarray) -> np.ndarray:
    values = np.nan_to_num(values)
    if values.size == 0 or (is_integral(values) and values.min() >= 0 and values.max() <= 65535):
        return values.astype(np.uint16)
    return np.clip(np.rint(values), 0, 65535).astype(np.uint16)


def _hash_priority(ids: np.ndarray) -> np.ndarray:
    """A uniform [0, 1) priority per point id (splitmix64): the same ids, the same file."""
    with np.errstate(over="ignore"):
        z = np.asarray(ids, dtype=np.uint64) + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(2**53)


def _random_levels(priority: np.ndarray, layout: _Layout, area: float) -> np.ndarray:
    """Random levels adapted to the part's density (points per unit of xy ``area``).

    Levels 0..L take ``ROOT_POINTS * 4**L`` points per cube face of the part's
    density, so a node holds about ``ROOT_POINTS`` points at any level and the
    octree is deeper where the scan is denser.
    """
    density = len(priority) / max(area, layout.min_area)
    per_face = density * layout.cube_side**2
    ratio = np.maximum(priority * per_face / ROOT_POINTS, 1.0)
    levels = np.ceil(np.log(ratio) / np.log(4.0) - 1e-12)
    # The deepest level would often be a thin remainder of small nodes: it is merged
    # into the level above unless it holds at least half of a full level.
    deepest = math.floor(math.log(max(per_face / ROOT_POINTS, 1.0), 4) + 0.5)
    return np.clip(levels, 0, min(deepest, _MAX_LEVEL)).astype(np.int64)


def _cells(layout: _Layout, local: np.ndarray, level: int, column) -> np.ndarray:
    """(n, 3) voxel indices at ``level``; kept inside the part's tile column at depth >= D."""
    size = layout.cube_side / 2**level
    cells = np.floor((local - layout.cube_origin) / size).astype(np.int64)
    np.clip(cells, 0, 2**level - 1, out=cells)
    if column is not None and level >= layout.tile_depth:
        span = 2 ** (level - layout.tile_depth)
        for axis in (0, 1):
            first = int(column[axis]) * span
            np.clip(cells[:, axis], first, first + span - 1, out=cells[:, axis])
    return cells


def _code(cells: np.ndarray) -> np.ndarray:
    return (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]


def _assign(cells_at, priority, random_level, first: int, last: int) -> np.ndarray:
    """Final levels ``first..last`` by the greedy top-down pass (see the module docstring).

    ``cells_at(level, rows)`` gives the (n, 3) voxel indices of ``rows`` at ``level``.
    """
    level = np.full(len(priority), -1, dtype=np.int64)
    remaining = np.argsort(priority, kind="stable")
    for depth in range(first, last + 1):
        if not len(remaining):
            break
        if depth == last:
            level[remaining] = depth
            break
        codes = _code(cells_at(depth, remaining))
        own = random_level[remaining] <= depth
        _, first_of, inverse = np.unique(codes, return_index=True, return_inverse=True)
        has_own = np.zeros(len(first_of), dtype=bool)
        has_own[inverse[own]] = True
        take = own.copy()
        take[first_of[~has_own]] = True  # the voxel's lowest-priority remaining point
        level[remaining[take]] = depth
        remaining = remaining[~take]
    return level


def _add_nodes(writer, cells_at, records, level) -> None:
    """One copclib node per (level, voxel) of these records."""
    import copclib

    for depth in np.unique(level):
        rows = np.flatnonzero(level == depth)
        cells = cells_at(int(depth), rows)
        codes = _code(cells)
        order = np.argsort(codes, kind="stable")
        rows, codes, cells = rows[order], codes[order], cells[order]
        starts = np.flatnonzero(np.r_[True, codes[1:] != codes[:-1]])
        ends = np.r_[starts[1:], len(rows)]
        for start, end in zip(starts, ends, strict=True):
            x, y, z = (int(v) for v in cells[start])
            key = copclib.VoxelKey(int(depth), x, y, z)
            chunk = np.ascontiguousarray(records[rows[start:end]])
            writer.AddNode(key, copclib.VectorChar(chunk.view(np.int8)))


def _write_nodes(writer, layout: _Layout, encoder: _Encoder, scratch, progress, cancel) -> None:
    """Fine nodes tile by tile, then the coarse ones from the pool (spilled to ``scratch``)."""
    depth = layout.tile_depth
    # The pool's packed records wait in a scratch file (unlinked on close); only what the
    # greedy pass needs stays in memory: 21 bytes a point.
    pool = ([], [], [])  # anchor cells, priority, random level of the pool's points
    with tempfile.TemporaryFile(dir=scratch, prefix=".buildscan-copc-") as spill:
        _fine_nodes(writer, layout, encoder, spill, pool, progress, cancel)
        if not pool[0]:
            return
        check_cancel(cancel)
        anchor = np.concatenate(pool[0])
        priority = np.concatenate(pool[1])
        random_level = np.concatenate(pool[2]).astype(np.int64)

        def coarse_cells(level, rows):
            return (anchor[rows] >> (depth - level)).astype(np.int64)

        level = _assign(coarse_cells, priority, random_level, 0, depth - 1)
        spill.flush()
        records = np.memmap(spill, dtype=encoder.record_dtype, mode="r", shape=(len(level),))
        _add_nodes(writer, coarse_cells, records, level)
        del records  # the map closes before the file


def _fine_nodes(writer, layout, encoder, spill, pool, progress, cancel) -> None:
    depth = layout.tile_depth
    pool_anchor, pool_priority, pool_level = pool
    for done, (column, points, ids, fields, area) in enumerate(layout.parts(), start=1):
        check_cancel(cancel)
        records, local = encoder.encode(points, fields)
        priority = _hash_priority(ids)
        random_level = _random_levels(priority, layout, area)
        coarse = random_level < depth
        if depth > 0:
            # Coarse voxels are found from the tile-sized voxel (shifted right), so a
            # point's coarse voxel always contains its fine one.
            anchor = _cells(layout, local, depth, column)
            _reserve(anchor, priority, coarse, random_level, depth)
            spill.write(np.ascontiguousarray(records[coarse]).tobytes())
            pool_anchor.append(anchor[coarse].astype(np.int32))
            pool_priority.append(priority[coarse])
            pool_level.append(random_level[coarse].astype(np.int8))
        fine = np.flatnonzero(~coarse)
        if len(fine):
            fine_local = local[fine]

            def cells_at(level, rows, fine_local=fine_local, column=column):
                return _cells(layout, fine_local[rows], level, column)

            last = max(int(random_level[fine].max()), depth)
            level = _assign(cells_at, priority[fine], random_level[fine], depth, last)
            _add_nodes(writer, cells_at, records[fine], level)
        report(progress, 0.9 * done / max(layout.n_parts, 1), "Writing COPC nodes")


def _reserve(anchor, priority, coarse, random_level, depth: int) -> None:
    """Move the ``depth`` lowest-priority fine points of every tile-sized voxel to the
    coarse pool at level ``depth - 1`` (in place), so every coarse voxel above a fine
    node has a point left for the greedy pass."""
    fine = np.flatnonzero(~coarse)
    fine = fine[np.argsort(priority[fine], kind="stable")]
    codes = _code(anchor[fine])
    order = np.argsort(codes, kind="stable")
    codes = codes[order]
    starts = np.flatnonzero(np.r_[True, codes[1:] != codes[:-1]])
    sizes = np.diff(np.r_[starts, len(codes)])
    rank = np.arange(len(codes)) - np.repeat(starts, sizes)
    reserve = fine[order[rank < depth]]
    coarse[reserve] = True
    random_level[reserve] = depth - 1

"""The level-of-detail order of one tile's rows: nested voxel levels, random priority inside.

A tile store keeps every tile's arrays in this order, so that a viewer reads the
first rows of a tile for a coarse picture and more rows for more detail, with no
second copy of the data (docs/tiling.md, "The store's level of detail").

Level ``l`` keeps one point per occupied voxel of edge ``edge / 2**l``; the voxels
are aligned on a fixed origin (the store's local origin), so every level's voxels
nest in the coarser level's. Each voxel keeps its point of lowest *priority*, a
bijective hash of the point's ``point_id``; since the lowest priority of a voxel
is the lowest of its eight sub-voxels, a point of level ``l`` is also the
representative of its voxel at every finer level: the levels are nested, as in
:mod:`processing.lod` and Potree's random-priority octree. Levels are added while
the next would keep at most half of the tile's points; a last level holds the
rest. Rows are sorted by (level, priority): any prefix of a level is a uniform
random subsample of it.

Everything depends only on the coordinates and ids of the points, not on their
order: sorting the same points again gives the same order, and a store derived
from this one that keeps the points (a distance map's output) keeps the order
row for row.

Examples
--------
>>> import numpy as np
>>> points = np.random.default_rng(0).random((10_000, 3)) * 50.0
>>> lod = tile_lod_order(points, np.arange(10_000, dtype=np.uint64))
>>> int(lod.offsets[-1]), lod.edge
(10000, 64.0)
>>> again = tile_lod_order(points[lod.order], np.arange(10_000, dtype=np.uint64)[lod.order])
>>> bool(np.array_equal(again.order, np.arange(10_000)))
True
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from processing.errors import InvalidParameterError
from processing.lod import _representatives, _spread_bits

#: Format of the ``lod`` entry of a store's index (see :func:`lod_entry`).
LOD_VERSION = 1
#: Voxel levels at most: edge / 2**19 is 0.1 mm for a 64 m tile.
MAX_VOXEL_LEVELS = 20
#: A voxel level is kept while it holds at most this share of the tile's points;
#: a finer one would hardly thin the points, so they go to the last level.
KEEP_SHARE = 0.5


@dataclass(frozen=True, eq=False)
class TileLodOrder:
    """The LOD order of one tile.

    Attributes
    ----------
    order
        (n,) int32 (int64 past 2**31 rows) permutation: row ``i`` of the ordered tile
        is input row ``order[i]``.
    offsets
        (L + 2,) int64: level ``l`` is rows ``offsets[l]:offsets[l + 1]``; levels
        ``0 .. L - 1`` are voxel levels, level ``L`` holds the rest (it may be empty).
    edge
        Voxel edge of level 0 (scene units); level ``l`` has ``edge / 2**l``.
    """

    order: np.ndarray
    offsets: np.ndarray
    edge: float

    @property
    def n_levels(self) -> int:
        """Levels including the last one."""
        return len(self.offsets) - 1

    def spacings(self) -> np.ndarray:
        """(L + 1,) point spacing once a level and the coarser ones are drawn."""
        return level_spacings(self.offsets, self.edge)


def level_spacings(offsets: np.ndarray, edge: float) -> np.ndarray:
    """(L + 1,) point spacing of a tile's levels once each and the coarser ones are drawn.

    A voxel level's spacing is its voxel edge ``edge / 2**l`` (one point per
    occupied voxel). The last level's is estimated from the counts as for a
    surface: ``n`` points over the area that ``c`` points cover at spacing ``s``
    are ``s * sqrt(c / n)`` apart (half the last voxel edge where it is empty).
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    n_levels = len(offsets) - 1
    spacing = float(edge) / 2.0 ** np.arange(n_levels, dtype=np.float64)
    coarse, total = int(offsets[-2]), int(offsets[-1])
    if n_levels > 1 and total > coarse > 0:
        spacing[-1] = spacing[-2] * np.sqrt(coarse / total)
    return spacing


def point_priority(point_id: np.ndarray) -> np.ndarray:
    """A bijective 64-bit hash of point ids (splitmix64's finaliser): a random priority.

    Bijective, so distinct points never tie and the order never depends on the
    order the points arrived in. Computed in place on a copy, block by block.
    """
    h = np.asarray(point_id).astype(np.uint64, copy=True)
    for start in range(0, len(h), _BLOCK):
        block = h[start : start + _BLOCK]
        block ^= block >> np.uint64(30)
        block *= np.uint64(0xBF58476D1CE4E5B9)
        block ^= block >> np.uint64(27)
        block *= np.uint64(0x94D049BB133111EB)
        block ^= block >> np.uint64(31)
    return h


def cover_edge(lo: np.ndarray, hi: np.ndarray) -> float:
    """The smallest power of two (scene units) at least the largest extent ``hi - lo``.

    A power of two: every level's voxels are then aligned on the origin whatever
    the tile, and the value depends only on the points' bounds.
    """
    extent = np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)
    largest = float(np.max(extent)) if np.all(np.isfinite(extent)) else 0.0
    return float(2.0 ** np.ceil(np.log2(max(largest, 2.0**-20))))


#: Rows handled at a time by the block loops: cache-sized temporaries.
_BLOCK = 1 << 18
#: Morton spread of every 12-bit value (lod's bit interleave, as one table to gather from).
_SPREAD = _spread_bits(np.arange(1 << 12, dtype=np.uint64))


def _morton(cells: np.ndarray) -> np.ndarray:
    """Morton code of (n, 3) int64 cell coordinates of up to 21 bits each (x lowest)."""
    code = np.zeros(len(cells), dtype=np.uint64)
    part = np.empty(len(cells), dtype=np.uint64)
    for axis in range(3):
        column = cells[:, axis]
        # Two gathers from a 4096-entry table: the low 12 bits and the high 9.
        np.take(_SPREAD, column & 0xFFF, out=part)
        part <<= np.uint64(axis)
        code |= part
        np.take(_SPREAD, column >> 12, out=part)
        part <<= np.uint64(36 + axis)
        code |= part
    return code


def tile_lod_order(
    points: np.ndarray,
    point_id: np.ndarray,
    origin: np.ndarray | None = None,
    edge: float | None = None,
    *,
    max_levels: int = MAX_VOXEL_LEVELS,
) -> TileLodOrder:
    """The LOD order of one tile's rows (see the module docstring).

    Parameters
    ----------
    points
        (n, 3) coordinates (the store's local frame).
    point_id
        (n,) unique ids of the points (the priorities are a hash of them).
    origin
        (3,) origin the voxels are aligned on; default the local origin (0, 0, 0),
        the same for every tile and every store derived from it.
    edge
        Level-0 voxel edge; default :func:`cover_edge` of the points. Points
        beyond two level-0 voxels of the tile's lowest corner share the
        outermost voxels.
    max_levels
        Most voxel levels (1 .. 20).

    Returns
    -------
    TileLodOrder
        The permutation, the level offsets and the level-0 edge.
    """
    points = np.asarray(points)
    point_id = np.asarray(point_id)
    n = len(points)
    if points.ndim != 2 or points.shape[1] != 3 or point_id.shape != (n,):
        raise InvalidParameterError(
            f"A tile's LOD order needs (n, 3) points and n ids, got {points.shape} "
            f"and {point_id.shape}."
        )
    shift = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
    if n == 0:
        return lod_order_of_blocks(None, None, 0, shift, shift, edge=edge, max_levels=max_levels)
    lo = np.array([points[:, k].min() for k in range(3)]) - shift
    hi = np.array([points[:, k].max() for k in range(3)]) - shift
    return lod_order_of_blocks(
        lambda start, stop: points[start:stop] - shift,
        lambda start, stop: point_id[start:stop],
        n,
        lo,
        hi,
        edge=edge,
        max_levels=max_levels,
    )


def lod_order_of_blocks(
    read_points: Callable[[int, int], np.ndarray] | None,
    read_ids: Callable[[int, int], np.ndarray] | None,
    n: int,
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    edge: float | None = None,
    max_levels: int = MAX_VOXEL_LEVELS,
) -> TileLodOrder:
    """:func:`tile_lod_order` of a tile read block by block, never held whole.

    ``read_points(start, stop)`` and ``read_ids(start, stop)`` give rows
    ``start:stop`` (origin already subtracted); ``lo``, ``hi`` are the points'
    exact bounds. Memory: about 28 bytes a point (Morton codes, priorities,
    rows, levels and the final sort's keys).
    """
    if not 1 <= int(max_levels) <= MAX_VOXEL_LEVELS:
        raise InvalidParameterError(
            f"A tile's LOD has 1 to {MAX_VOXEL_LEVELS} voxel levels, got {max_levels}."
        )
    if n == 0:
        return TileLodOrder(np.zeros(0, np.int32), np.zeros(2, np.int64), float(edge or 1.0))
    lo = np.where(np.isfinite(lo), lo, 0.0)
    edge = cover_edge(lo, hi) if edge is None else float(edge)
    if not (np.isfinite(edge) and edge > 0):
        raise InvalidParameterError(f"A tile's LOD voxel edge must be positive, got {edge}.")
    # 32 bits of the hash: half the memory; the rare ties are settled by all 64 below.
    priority = np.empty(n, dtype=np.uint32)
    for start in range(0, n, _BLOCK):
        stop = min(start + _BLOCK, n)
        priority[start:stop] = point_priority(read_ids(start, stop)) >> np.uint64(32)
    # Sort once by Morton code with the row packed in the low bits: one np.sort, no
    # argsort. The Morton bits left beside the row decide how fine the levels go.
    row_bits = max(int(n - 1).bit_length(), 1)
    levels = min(int(max_levels), (64 - row_bits) // 3)
    # A whole number of level-0 voxels below the tile: the partition stays aligned.
    base = np.floor(lo / edge) * edge
    fine = edge / 2.0 ** (levels - 1)
    top = (1 << levels) - 1
    codes = np.empty(n, dtype=np.uint64)
    step = _BLOCK // 4  # (rows, 3) float64 temporaries: 1.5 MB each
    for start in range(0, n, step):
        scaled = np.asarray(read_points(start, min(start + step, n)), dtype=np.float64) - base
        scaled /= fine
        np.nan_to_num(scaled, copy=False, nan=0.0, posinf=top, neginf=0.0)
        np.clip(np.floor(scaled, out=scaled), 0, top, out=scaled)
        part = codes[start : start + len(scaled)]
        part[:] = _morton(scaled.astype(np.int64))
        part <<= np.uint64(row_bits)
        part |= np.arange(start, start + len(scaled), dtype=np.uint64)
    del scaled, part
    codes.sort()
    rows = (codes & np.uint64((1 << row_bits) - 1)).astype(np.int32 if n < 2**31 else np.int64)
    codes >>= np.uint64(row_bits)
    priority = priority[rows]

    keep = _voxel_levels(codes, levels, KEEP_SHARE * n)
    level_of = np.full(n, keep, dtype=np.uint8)  # the last level: every other point
    positions = _lowest_per_voxel(codes, priority, 3 * (levels - keep))
    level_of[positions] = keep - 1
    # Each coarser level looks only at the representatives of the finer one.
    for level in range(keep - 2, -1, -1):
        shift = 3 * (levels - 1 - level)
        positions = positions[_lowest_per_voxel(codes[positions], priority[positions], shift)]
        level_of[positions] = level
    del codes, positions
    offsets = np.zeros(keep + 2, dtype=np.int64)
    offsets[1:] = np.cumsum(np.bincount(level_of, minlength=keep + 1))

    def full_priority(positions: np.ndarray) -> np.ndarray:
        wanted = rows[positions]
        if len(wanted) > 64:  # many ties (a big tile): one read of all ids beats row reads
            return point_priority(np.asarray(read_ids(0, n))[wanted])
        return point_priority(np.concatenate([read_ids(int(r), int(r) + 1) for r in wanted]))

    order = _by_level_and_priority(level_of, priority, full_priority)
    del level_of, priority
    return TileLodOrder(rows[order], offsets, edge)


def _run_starts(codes: np.ndarray, shift: int) -> np.ndarray:
    """(n,) bool: row ``i`` starts a new voxel of ``codes >> shift`` (codes sorted)."""
    starts = np.empty(len(codes), dtype=bool)
    starts[0] = True
    threshold = np.uint64(1) << np.uint64(shift)
    for start in range(0, len(codes) - 1, _BLOCK):
        stop = min(start + _BLOCK, len(codes) - 1)
        np.greater_equal(
            codes[start + 1 : stop + 1] ^ codes[start:stop],
            threshold,
            out=starts[start + 1 : stop + 1],
        )
    return starts


def _voxel_levels(codes: np.ndarray, levels: int, most: float) -> int:
    """Voxel levels to keep: level ``l`` is kept while its voxels number at most ``most``.

    Level ``l``'s voxel changes between two sorted rows where their codes differ
    above bit ``3 (levels - 1 - l)``; counted block by block.
    """
    voxels = np.ones(levels, dtype=np.int64)
    thresholds = [np.uint64(1) << np.uint64(3 * (levels - 1 - level)) for level in range(levels)]
    for start in range(0, len(codes) - 1, _BLOCK):
        stop = min(start + _BLOCK, len(codes) - 1)
        differ = codes[start + 1 : stop + 1] ^ codes[start:stop]
        for level in range(1, levels):
            voxels[level] += np.count_nonzero(differ >= thresholds[level])
    keep = 1
    while keep < levels and voxels[keep] <= most:
        keep += 1
    return keep


def _lowest_per_voxel(codes: np.ndarray, priority: np.ndarray, shift: int) -> np.ndarray:
    """Positions of the lowest-priority row of each voxel ``codes >> shift`` (codes sorted).

    As :func:`processing.lod._representatives`, with block-sized temporaries
    (this runs over a whole tile).
    """
    if len(codes) < _BLOCK:
        return _representatives(codes, priority, shift)
    starts = _run_starts(codes, shift)
    lowest = np.minimum.reduceat(priority, np.flatnonzero(starts))
    found = []
    runs_before = 0
    for start in range(0, len(codes), _BLOCK):
        flags = starts[start : start + _BLOCK]
        run = np.cumsum(flags, dtype=np.int64)
        run += runs_before - 1
        runs_before = int(run[-1]) + 1
        found.append(start + np.flatnonzero(priority[start : start + _BLOCK] == lowest[run]))
    return np.concatenate(found)


def _by_level_and_priority(
    level_of: np.ndarray,
    priority: np.ndarray,
    full_priority: Callable[[np.ndarray], np.ndarray],
) -> np.ndarray:
    """The permutation sorting rows by (level, priority), ties settled by the full hash.

    One np.sort of (level | priority | row) keys. Rows whose 32-bit priorities
    tie (about n**2 / 2**33 pairs; more where a huge tile truncates them) are
    then put in the order of ``full_priority(rows)``, their 64-bit hashes, so
    the result does not depend on the rows' input order.
    """
    n = len(level_of)
    row_bits = max(int(n - 1).bit_length(), 1)
    kept = min(32, 59 - row_bits)  # the level in the top 5 bits, the row in the low ones
    key = level_of.astype(np.uint64)
    key <<= np.uint64(59)
    for start in range(0, n, _BLOCK):
        part = key[start : start + _BLOCK]
        top = priority[start : start + _BLOCK].astype(np.uint64) >> np.uint64(32 - kept)
        part |= top << np.uint64(row_bits)
        part |= np.arange(start, start + len(part), dtype=np.uint64)
    key.sort()
    ties = np.flatnonzero(~_run_starts(key, row_bits)[1:])
    key &= np.uint64((1 << row_bits) - 1)
    order = key.view(np.int64)
    if len(ties):
        breaks = np.diff(ties) > 1
        starts = ties[np.concatenate(([True], breaks))]
        ends = ties[np.concatenate((breaks, [True]))] + 2
        tied = np.concatenate([order[a:b] for a, b in zip(starts, ends, strict=True)])
        exact = dict(zip(tied.tolist(), full_priority(tied).tolist(), strict=True))
        for a, b in zip(starts, ends, strict=True):
            run = order[a:b]
            order[a:b] = sorted(run.tolist(), key=exact.__getitem__)
    return order


def lod_entry(lod: TileLodOrder) -> dict:
    """The index entry of one tile's LOD: level-0 edge and level offsets (JSON-ready)."""
    return {"edge": float(lod.edge), "offsets": [int(v) for v in lod.offsets]}

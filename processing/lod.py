"""Level of detail for drawing clouds of 50M+ points: a nested voxel pyramid per chunk.

The cloud's bounding cube is cut into ``2**chunk_bits`` chunks per axis (the
culling unit). Inside a chunk, level ``L`` keeps one point per voxel of
``chunk size / 2**L``; the levels are *nested* (every point of level ``L`` is
also in level ``L + 1``) because each voxel keeps the point of lowest random
priority, and the lowest priority of a voxel is the lowest of its eight
sub-voxels. The last level holds every remaining point, so the finest level
reaches the whole cloud.

The point indices are stored sorted by chunk, then level, then Morton code, so
a chunk's first ``k`` levels are one contiguous slice of them, and a strided
slice of the next level spreads evenly over the chunk (Morton order is
spatially coherent). A selection is a list of slices; only its coordinates are
gathered (the structure holds no copy of the cloud: 4 bytes a point).

This is the scheme of Potree and of CloudCompare's octree LOD display (a
random-priority subsample per octree cell, refined by distance to the camera);
at most ~2M points are drawn per frame while the camera moves, so it stays fluid.

Examples
--------
>>> import numpy as np
>>> points = np.random.default_rng(0).random((100_000, 3)) * 10.0
>>> lod = build_lod(points, LodParams(chunk_bits=2), rng=0)
>>> selection = lod.select(5_000)
>>> len(selection) <= 5_000
True
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from processing.cloud import PointCloud
from processing.errors import InvalidCloudError, InvalidParameterError
from processing.progress import (
    CancelFlag,
    ProgressCallback,
    RandomLike,
    check_cancel,
    make_rng,
    report,
    sub_progress,
)

#: Bits per axis of the Morton code: 12 (4096 cells per axis). With the point's
#: position packed into the same uint64 (28 bits, up to 268M points) one fast
#: ``np.sort`` orders everything; an ``argsort`` of 50M keys is 5x slower here.
MORTON_BITS = 12
_INDEX_BITS = 28
_INDEX_MASK = np.uint64((1 << _INDEX_BITS) - 1)
#: Points drawn while the camera moves: at most ~2M keeps interaction fluid (docs/tiling.md).
MOVING_BUDGET = 2_000_000
#: Points drawn once it stops: what software OpenGL (Xvfb/llvmpipe) draws in about a second.
STILL_BUDGET = 6_000_000
#: The budgets above suit a GPU. Software OpenGL (Xvfb + llvmpipe on the 2-core test
#: machine, shared with other jobs) draws a frame of N points in 1600x1000 in about
#: 85 ms + 0.7 us x N: 25 ms of clearing and VTK's fixed work, 50-65 ms for Qt to
#: show the frame (the QOpenGLWidget's blit and window composition), then the points:
#: 0.1M 120-190 ms, 0.5M 250 ms, 1M 460 ms, 2M 1.2 s, 4M 2.3-3.1 s, 6M 2.7-4.6 s for
#: VTK's render alone (docs/level-of-detail.md). A view that must keep every frame
#: under these times sizes its budgets from frames it measures (:func:`frame_budget`)
#: instead of using the fixed ones. Both stay under the 100 ms a GUI thread may pause:
#: a drag renders frame after frame, and the first frame of a refined set also uploads
#: it (about 1.5x a steady frame), so software GL leaves no room for a bigger still set.
MOVING_FRAME_S = 0.07
STILL_FRAME_S = 0.06
#: Fewest points an adaptive budget draws (a picture, however slow the renderer).
MIN_FRAME_BUDGET = 50_000


def frame_budget(
    points_drawn: int,
    seconds: float,
    target_s: float,
    *,
    fixed_s: float = 0.0,
    previous: int | None = None,
    low: int = MIN_FRAME_BUDGET,
    high: int = STILL_BUDGET,
) -> int:
    """Points to draw so a frame takes about ``target_s``, from one measured frame.

    A frame of ``points_drawn`` points took ``seconds``, of which ``fixed_s`` (an empty
    frame's time) does not depend on the points; the rest is taken as proportional
    to them. The answer moves at most by a factor of 2 from ``previous`` (one slow
    frame, a busy machine, must not halve the picture at once), within ``low`` ..
    ``high``; without a usable measurement it is ``previous`` (else ``high``).
    """
    per_points = float(seconds) - float(fixed_s)
    if points_drawn <= 0 or not per_points > 0:
        return int(previous if previous is not None else high)
    budget = points_drawn * (float(target_s) - float(fixed_s)) / per_points
    if previous is not None:
        budget = min(max(budget, previous / 2.0), previous * 2.0)
    return int(min(max(budget, low), high))


@dataclass(frozen=True)
class LodParams:
    """Settings of :func:`build_lod`.

    Parameters
    ----------
    chunk_bits
        Chunks per axis of the bounding cube = ``2**chunk_bits`` (1..6). Default 4
        (16 per axis, 4096 in all): a 200 m site gets 12.5 m chunks, small
        enough to cull what is off screen, few enough that selection stays
        O(1 ms).
    """

    chunk_bits: int = 4

    def __post_init__(self) -> None:
        if int(self.chunk_bits) != self.chunk_bits or not 1 <= self.chunk_bits <= 6:
            raise InvalidParameterError(
                f"The LOD chunk bits must be an integer in 1..6, got {self.chunk_bits}."
            )

    @property
    def n_levels(self) -> int:
        """Voxel levels per chunk (0 .. MORTON_BITS - chunk_bits) plus the last, full level."""
        return MORTON_BITS - int(self.chunk_bits) + 2


@dataclass(frozen=True)
class LodCamera:
    """What the selection needs of a camera (local scene coordinates).

    Parameters
    ----------
    position
        (3,) camera position.
    planes
        (K, 4) frustum planes ``a, b, c, d`` with inward normals (``a x + b y +
        c z + d >= 0`` inside), as VTK's ``vtkCamera.GetFrustumPlanes`` gives them;
        None: nothing is culled.
    pixel_angle
        View angle of one screen pixel (radians, > 0): ``2 tan(fov / 2) / height``.
    """

    position: np.ndarray
    planes: np.ndarray | None = None
    pixel_angle: float = 1e-3

    def __post_init__(self) -> None:
        position = np.asarray(self.position, dtype=np.float64).reshape(3)
        object.__setattr__(self, "position", position)
        if self.planes is not None:
            object.__setattr__(
                self, "planes", np.asarray(self.planes, dtype=np.float64).reshape(-1, 4)
            )
        if not (np.isfinite(self.pixel_angle) and self.pixel_angle > 0):
            raise InvalidParameterError(
                f"The camera's pixel angle must be positive, got {self.pixel_angle}."
            )


@dataclass(frozen=True, eq=False)
class LodSelection:
    """The points of one LOD selection: ``(start, stop, step)`` slices of the sorted order."""

    lod: LevelOfDetail
    slices: tuple[tuple[int, int, int], ...]
    level: float  # the (fractional) level the budget allowed, for display

    def __len__(self) -> int:
        return sum(len(range(a, b, s)) for a, b, s in self.slices)

    @cached_property
    def _indices(self) -> np.ndarray:
        index = self.lod.index
        if not self.slices:
            return index[:0].copy()
        return np.concatenate([index[a:b:s] for a, b, s in self.slices])

    def indices(self) -> np.ndarray:
        """(M,) indices of the selected points in the original cloud (coarse levels first)."""
        return self._indices

    def take(self, values: np.ndarray) -> np.ndarray:
        """The selected rows of ``values`` (N, ...), given in the original cloud's order."""
        return np.asarray(values)[self._indices]

    def points(self) -> np.ndarray:
        """(M, 3) float32 local coordinates of the selected points."""
        return self.lod.source[self._indices].astype(np.float32, copy=False)


@dataclass(frozen=True, eq=False)
class LevelOfDetail:
    """A built level-of-detail structure; see the module docstring.

    Parameters
    ----------
    source
        (N, 3) local coordinates in the original order (the built-from array, not a copy).
    index
        (N,) indices into ``source``, sorted by chunk, level, Morton code.
    offsets
        (C, L + 1) int64 start of each level of each occupied chunk in the sorted
        order; ``offsets[c, L]`` is where chunk ``c``'s level ``L`` ends.
    chunk_lo, chunk_hi
        (C, 3) bounding boxes of the occupied chunks' cells.
    chunk_size
        Edge of a chunk (scene units).
    seconds
        Build time.
    """

    source: np.ndarray
    index: np.ndarray
    offsets: np.ndarray
    chunk_lo: np.ndarray
    chunk_hi: np.ndarray
    chunk_size: float
    seconds: float = 0.0
    tile_ids: tuple[str, ...] = ()
    tile_offsets: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.index)

    def store_field(self, store, name: str, *, cancel: CancelFlag | None = None) -> np.ndarray:
        """Field ``name`` of a tile store with this LOD's tiles, in the original (tile) order.

        ``store`` is the store the LOD was built from, or one derived from it tile
        by tile (same tiles, same points per tile: a distance map's output store).
        Tiles missing from ``store`` (they failed) get NaN (0 for integer fields).
        """
        if self.tile_offsets is None:
            raise InvalidParameterError("This level of detail was not built from a tile store.")
        values = None
        missing = []
        for i, tile_id in enumerate(self.tile_ids):
            check_cancel(cancel)
            info = store.tiles.get(tile_id)
            start, stop = int(self.tile_offsets[i]), int(self.tile_offsets[i + 1])
            if info is None:
                missing.append((start, stop))  # a failed tile of a derived store
                continue
            if info.count != stop - start:
                raise InvalidParameterError(
                    f"The store {store.path} does not have the tiles of the viewed project "
                    f"(tile {tile_id} has {info.count:,} points, the view {stop - start:,})."
                )
            _, fields, _ = store.read_arrays(tile_id, [name])
            part = fields[name]
            if values is None:
                dtype = np.float64 if part.dtype.kind == "f" else part.dtype
                values = np.empty((len(self),) + part.shape[1:], dtype=dtype)
            values[start:stop] = part
        if values is None:
            raise InvalidParameterError(f"The store {store.path} has no tile of this view.")
        for start, stop in missing:
            # NaN draws as "no value" grey: the tile's points are there, its values are not.
            values[start:stop] = np.nan if values.dtype.kind == "f" else 0
        return values

    @property
    def n_chunks(self) -> int:
        return len(self.offsets)

    @property
    def n_levels(self) -> int:
        return self.offsets.shape[1] - 1

    def level_counts(self) -> np.ndarray:
        """(L,) points in levels ``0..L`` of all chunks together (cumulative)."""
        return (self.offsets[:, 1:] - self.offsets[:, :1]).sum(axis=0)

    def _levels_wanted(self, camera: LodCamera | None, pixel_error: float) -> np.ndarray:
        top = float(self.n_levels - 1)
        if camera is None:
            return np.full(self.n_chunks, top)
        closest = np.clip(camera.position, self.chunk_lo, self.chunk_hi)
        distance = np.maximum(np.linalg.norm(closest - camera.position, axis=1), 1e-6)
        # A level-L voxel (chunk_size / 2**L) must project to at most pixel_error pixels.
        pixels = self.chunk_size / (distance * camera.pixel_angle * pixel_error)
        wanted = np.clip(np.log2(np.maximum(pixels, 1.0)), 0.0, top)
        if camera.planes is not None:
            wanted[~self._in_frustum(camera.planes)] = -1.0
        return wanted

    def _in_frustum(self, planes: np.ndarray) -> np.ndarray:
        normals, d = planes[:, :3], planes[:, 3]
        # The box corner farthest along each inward normal: outside if even it is behind.
        far = np.where(
            normals[None, :, :] >= 0, self.chunk_hi[:, None, :], self.chunk_lo[:, None, :]
        )
        return ((far * normals[None, :, :]).sum(axis=2) + d[None, :] >= 0).all(axis=1)

    def _counts(self, levels: np.ndarray) -> np.ndarray:
        """Points each chunk gives at fractional ``levels`` (< 0: none)."""
        whole = np.floor(levels).astype(np.int64)
        counts = np.zeros(self.n_chunks, dtype=np.float64)
        on = whole >= 0
        rows = np.flatnonzero(on)
        full = self.offsets[rows, whole[on] + 1] - self.offsets[rows, 0]
        nxt = np.minimum(whole[on] + 2, self.n_levels)
        extra = self.offsets[rows, nxt] - self.offsets[rows, whole[on] + 1]
        counts[rows] = full + np.floor((levels[on] - whole[on]) * extra)
        return counts

    def select(
        self,
        budget: int = MOVING_BUDGET,
        camera: LodCamera | None = None,
        *,
        pixel_error: float = 1.0,
    ) -> LodSelection:
        """At most ``budget`` points: coarse levels first, finer near the camera.

        Parameters
        ----------
        budget
            Most points returned (>= 0).
        camera
            Where the view is (None: the same level everywhere, the whole cloud
            considered visible). Chunks outside its frustum give no points;
            each visible chunk wants the level whose voxels project to
            ``pixel_error`` pixels.
        pixel_error
            Screen size (pixels, > 0) a voxel of the chosen level may have.

        Returns
        -------
        LodSelection
            Slices of the sorted order; ``points()``/``indices()`` gather them.
        """
        if int(budget) != budget or budget < 0:
            raise InvalidParameterError(f"The point budget must be >= 0, got {budget}.")
        if not pixel_error > 0:
            raise InvalidParameterError(f"The pixel error must be positive, got {pixel_error}.")
        wanted = self._levels_wanted(camera, pixel_error)
        visible = wanted >= 0

        def total(bias: float) -> float:
            levels = np.where(visible, np.maximum(wanted - bias, 0.0), -1.0)
            return float(self._counts(levels).sum())

        bias = 0.0
        if total(0.0) > budget:
            # Lower every chunk's level by the same amount until the budget holds
            # (the count only grows with the level, so bisection finds it).
            lo, hi = 0.0, float(self.n_levels)
            if total(hi) > budget:
                return LodSelection(self, (), -1.0)
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                if total(mid) > budget:
                    lo = mid
                else:
                    hi = mid
            bias = hi
        levels = np.where(visible, np.maximum(wanted - bias, 0.0), -1.0)
        slices = []
        for c in np.flatnonzero(visible):
            level = levels[c]
            whole = int(level)
            start = int(self.offsets[c, 0])
            stop = int(self.offsets[c, whole + 1])
            if stop > start:
                slices.append((start, stop, 1))
            if whole + 1 < self.n_levels:
                end = int(self.offsets[c, whole + 2])
                size = end - stop
                take = int(np.floor((level - whole) * size))
                if take > 0:
                    # A stride over Morton order spreads the partial level over the chunk.
                    step = -(-size // take)
                    slices.append((stop, end, step))
        mean_level = float(levels[visible].mean()) if visible.any() else -1.0
        return LodSelection(self, tuple(slices), mean_level)


def _spread_bits(values: np.ndarray) -> np.ndarray:
    """Insert two zero bits after each of the low 12 bits (Morton interleave of one axis)."""
    v = values.astype(np.uint64)
    v = (v | (v << np.uint64(16))) & np.uint64(0x0000_00FF_0000_FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x0000_F00F_00F0_0F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x0000_30C3_0C30_C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x0000_9249_2492_49)
    return v


def _compact_bits(code: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_spread_bits`."""
    v = code.astype(np.uint64) & np.uint64(0x0000_9249_2492_49)
    v = (v | (v >> np.uint64(2))) & np.uint64(0x0000_30C3_0C30_C3)
    v = (v | (v >> np.uint64(4))) & np.uint64(0x0000_F00F_00F0_0F)
    v = (v | (v >> np.uint64(8))) & np.uint64(0x0000_00FF_0000_FF)
    v = (v | (v >> np.uint64(16))) & np.uint64(0x0000_0000_000F_FF)
    return v


def _mixers(generator: np.random.Generator) -> tuple[int, int]:
    """Two random odd multipliers of the index hash (:func:`_mix`)."""
    a, b = (int(v) | 1 for v in generator.integers(1 << 20, 1 << _INDEX_BITS, size=2))
    return a, b


def _mix(values: np.ndarray, a: int, b: int) -> np.ndarray:
    """A bijection of [0, 2**28): multiply by an odd number, xor-shift, multiply again."""
    mask = _INDEX_MASK
    h = (values * np.uint64(a)) & mask
    h ^= h >> np.uint64(14)
    h *= np.uint64(b)
    h &= mask
    return h


def _unmix(values: np.ndarray, a: int, b: int) -> np.ndarray:
    """The inverse of :func:`_mix` (odd numbers are invertible modulo 2**28)."""
    mask = _INDEX_MASK
    modulus = 1 << _INDEX_BITS
    h = (values * np.uint64(pow(b, -1, modulus))) & mask
    h ^= h >> np.uint64(14)  # a 14-bit xor-shift of 28 bits is its own inverse
    h *= np.uint64(pow(a, -1, modulus))
    h &= mask
    return h


def _representatives(codes: np.ndarray, priority: np.ndarray, shift: int) -> np.ndarray:
    """Positions (into ``codes``) of the lowest-priority point of each voxel ``codes >> shift``.

    ``codes`` is sorted, so each voxel is one run.
    """
    keys = codes >> np.uint64(shift) if shift else codes
    starts = np.flatnonzero(np.concatenate(([True], keys[1:] != keys[:-1])))
    lowest = np.minimum.reduceat(priority, starts)
    lengths = np.diff(np.append(starts, len(keys)))
    # Priorities are random uint32: a tie inside one voxel (two representatives) is
    # rare and harmless (one voxel draws two points).
    return np.flatnonzero(priority == np.repeat(lowest, lengths))


def build_lod(
    data: PointCloud | np.ndarray,
    params: LodParams = LodParams(),
    *,
    rng: RandomLike = 0,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
) -> LevelOfDetail:
    """Build the voxel pyramid of a cloud (vectorised numpy; 50M points in ~5-10 s here).

    Parameters
    ----------
    data
        A :class:`PointCloud` or an (N, 3) array of local coordinates (1 <= N < 2**28).
    params
        Chunk resolution.
    rng
        Seed or Generator of the random priorities (which point stands for a voxel).
    progress, cancel
        Progress callback and cancel flag, handled between the steps.

    Returns
    -------
    LevelOfDetail

    Raises
    ------
    InvalidCloudError
        Empty, non-finite or too large (>= 2**28 points) input.
    OperationCancelled
        When ``cancel`` returned true.
    """
    started = time.perf_counter()
    name = data.name if isinstance(data, PointCloud) and data.name else "the cloud"
    points = data.points if isinstance(data, PointCloud) else np.asarray(data)
    if points.ndim != 2 or points.shape[1] != 3 or not len(points):
        raise InvalidCloudError(
            f"The level of detail of {name} needs (N, 3) points, got {points.shape}."
        )
    n = len(points)
    if n >= 1 << _INDEX_BITS:
        raise InvalidCloudError(
            f"The level of detail of {name} handles fewer than {1 << _INDEX_BITS:,} points; "
            f"it has {n:,}: build it per store tile group."
        )
    report(progress, 0.0, f"Level of detail: quantising {n:,} points")
    # Column by column: a (N, 3).min(axis=0) is 4x slower in numpy 2 here.
    lo = np.array([points[:, k].min() for k in range(3)], dtype=np.float64)
    hi = np.array([points[:, k].max() for k in range(3)], dtype=np.float64)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise InvalidCloudError(f"The level of detail of {name} needs finite coordinates.")
    size = max(float((hi - lo).max()), 1e-9) * (1.0 + 1e-9)
    cells = 1 << MORTON_BITS
    scale = cells / size
    multiplier, mixer = _mixers(make_rng(rng))
    code = np.empty(n, dtype=np.uint64)  # Morton code << 28 | hash of the index
    spread = _spread_bits(np.arange(cells, dtype=np.uint64))
    spread_y, spread_z = spread << np.uint64(1), spread << np.uint64(2)
    # Cache-sized blocks and preallocated buffers: 3-7x faster than whole-array
    # temporaries here. (p - lo) * scale lies in [0, cells) because ``size`` has a
    # margin over the extent, so no clipping is needed.
    step = 1 << 18
    scaled = np.empty((step, 3), dtype=np.float64)
    cell = np.empty((step, 3), dtype=np.int32)
    part = np.empty(step, dtype=np.uint64)
    for start in range(0, n, step):
        block = points[start : start + step]
        m = len(block)
        np.subtract(block, lo, out=scaled[:m])
        np.multiply(scaled[:m], scale, out=cell[:m], casting="unsafe")
        columns = cell[:m].T
        out = code[start : start + m]
        # A 4096-entry table interleaves the bits: one cached gather per axis.
        np.take(spread, columns[0], out=out)
        np.take(spread_y, columns[1], out=part[:m])
        out |= part[:m]
        np.take(spread_z, columns[2], out=part[:m])
        out |= part[:m]
        # The low bits carry a bijective hash of the point's index: after one sort, the
        # first point of every voxel run has the lowest hash, a pseudo-random priority,
        # with no separate priority array and no per-run minimum at the finest level.
        out <<= np.uint64(_INDEX_BITS)
        out |= _mix(np.arange(start, start + m, dtype=np.uint64), multiplier, mixer)
        if start % (1 << 22) == 0:
            check_cancel(cancel)
    report(progress, 0.2, "Level of detail: sorting by Morton code")
    key = code
    del code
    key.sort()
    check_cancel(cancel)
    codes = key >> np.uint64(_INDEX_BITS)
    key &= _INDEX_MASK  # now the priority (hash) of each sorted point
    priority = key

    chunk_bits = int(params.chunk_bits)
    voxel_levels = MORTON_BITS - chunk_bits + 1  # levels 0..voxel_levels-1 are voxel levels
    level = np.full(n, voxel_levels, dtype=np.uint8)  # the last level: every other point
    starts = np.flatnonzero(np.concatenate(([True], codes[1:] != codes[:-1])))
    positions = starts  # finest voxels: the first of each run has the lowest priority
    level[positions] = voxel_levels - 1
    report(progress, 0.45, f"Level of detail: finest level has {len(positions):,} points")
    # Each coarser level only looks at the representatives of the one below (the
    # lowest priority of a voxel is the lowest of its sub-voxels): a geometric series.
    for depth in range(voxel_levels - 2, -1, -1):
        check_cancel(cancel)
        shift = 3 * (MORTON_BITS - chunk_bits - depth)
        chosen = _representatives(codes[positions], priority[positions], shift)
        positions = positions[chosen]
        level[positions] = depth
    report(progress, 0.55, "Level of detail: grouping chunks and levels")
    check_cancel(cancel)

    chunk = codes >> np.uint64(3 * (MORTON_BITS - chunk_bits))
    del codes
    chunk_starts = np.flatnonzero(np.concatenate(([True], chunk[1:] != chunk[:-1])))
    chunk_ids = chunk[chunk_starts]
    del chunk
    n_chunks = len(chunk_ids)
    n_levels = params.n_levels
    lengths = np.diff(np.append(chunk_starts, n))
    group_dtype = np.uint16 if n_chunks * n_levels < 2**16 else np.uint32
    group = np.repeat(np.arange(n_chunks, dtype=group_dtype) * group_dtype(n_levels), lengths)
    group += level
    del level
    # Stable: inside a (chunk, level) group the points keep their Morton order, so a
    # strided slice of a group spreads over the chunk. 16-bit keys sort by radix.
    perm = np.argsort(group, kind="stable")
    sizes = np.bincount(group, minlength=n_chunks * n_levels).reshape(n_chunks, n_levels)
    del group
    check_cancel(cancel)
    offsets = np.zeros((n_chunks, n_levels + 1), dtype=np.int64)
    offsets[:, 1:] = np.cumsum(sizes, axis=1)
    offsets += np.concatenate(([0], np.cumsum(sizes.sum(axis=1))[:-1]))[:, None]
    report(progress, 0.75, "Level of detail: indexing the points")
    index = _unmix(priority[perm], multiplier, mixer)
    del priority, perm
    index = index.astype(np.int32 if n < 2**31 else np.int64)
    grid = np.stack(
        [_compact_bits(chunk_ids >> np.uint64(axis)) for axis in range(3)], axis=1
    ).astype(np.float64)
    chunk_size = size / (1 << chunk_bits)
    chunk_lo = lo + grid * chunk_size
    chunk_hi = chunk_lo + chunk_size
    index.flags.writeable = False
    report(progress, 1.0, f"Level of detail of {n:,} points: {n_chunks:,} chunks")
    return LevelOfDetail(
        source=points,
        index=index,
        offsets=offsets,
        chunk_lo=chunk_lo,
        chunk_hi=chunk_hi,
        chunk_size=float(chunk_size),
        seconds=time.perf_counter() - started,
    )


def preview_points(points: np.ndarray, budget: int = MOVING_BUDGET) -> np.ndarray:
    """At most ``budget`` points, a stride through ``points`` (a copy, float32).

    Instant, unlike the pyramid: the first picture while :func:`build_lod` runs.
    """
    step = max(-(-len(points) // max(int(budget), 1)), 1)
    return np.ascontiguousarray(points[::step], dtype=np.float32)


def read_store_points(
    store,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
) -> tuple[np.ndarray, tuple[str, ...], np.ndarray]:
    """Every point of a tile store as float32 (local frame), tile after tile.

    Returns ``(points, tile_ids, offsets)``: tile ``tile_ids[i]`` is
    ``points[offsets[i]:offsets[i + 1]]``. Memory: 12 bytes a point (600 MB for 50M).
    """
    tile_ids = tuple(store.tile_ids)
    counts = np.array([store.tiles[t].count for t in tile_ids], dtype=np.int64)
    offsets = np.concatenate(([0], np.cumsum(counts)))
    points = np.empty((int(offsets[-1]), 3), dtype=np.float32)
    for i, tile_id in enumerate(tile_ids):
        check_cancel(cancel)
        report(progress, i / max(len(tile_ids), 1), f"Reading tile {tile_id} for the view")
        tile_points, _, _ = store.read_arrays(tile_id, [])
        points[offsets[i] : offsets[i + 1]] = tile_points
    return points, tile_ids, offsets


def build_store_lod(
    store,
    params: LodParams = LodParams(),
    *,
    rng: RandomLike = 0,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
    preview: Callable[[np.ndarray], None] | None = None,
) -> LevelOfDetail:
    """:func:`build_lod` of a :class:`processing.tiled.store.TileStore`, read tile by tile.

    The result's ``index`` counts points in the store's tile order
    (``tile_ids``/``tile_offsets``), so :meth:`LevelOfDetail.store_field` can
    colour the view by a field of the store or of a store derived from it.
    ``preview`` is called once the points are read, with a strided subset of at
    most :data:`MOVING_BUDGET` of them (a first picture while the pyramid builds).
    """
    if store.n_points < 1:
        raise InvalidCloudError(f"The tile store {store.path} has no points to view.")
    points, tile_ids, offsets = read_store_points(
        store, progress=sub_progress(progress, 0.0, 0.4), cancel=cancel
    )
    if preview is not None:
        preview(preview_points(points))
    lod = build_lod(
        points, params, rng=rng, progress=sub_progress(progress, 0.4, 1.0), cancel=cancel
    )
    return replace(lod, tile_ids=tile_ids, tile_offsets=offsets)

"""The tile store's own level of detail: nodes (tile, level) read straight from the store.

Every tile of a store is written in LOD order (:mod:`processing.tiled.lod_order`):
its voxel levels one after the other, coarse first, random priority inside a
level. The root index's ``lod`` attribute records, per tile, the level-0 voxel
edge and the rows where each level starts. :class:`StoreLodSource` turns that
into a :class:`~processing.lodstream.nodes.NodeSource`: node ``(tile, level)``
is a contiguous row range of the tile's arrays, its parent the tile's previous
level, so a viewer reads only the rows the screen needs, a few Zarr chunks per
tile, and never holds the project (docs/tiling.md, "The store's level of
detail").

A store written before the LOD existed, or whose ``lod`` entry is damaged, still
opens and works for everything else; :func:`lod_problem` says in one sentence
what is wrong and :func:`rebuild_lod` rewrites its tiles in LOD order.

Examples
--------
>>> import numpy as np, tempfile
>>> from processing.cloud import PointCloud
>>> from processing.tiled.store import store_from_cloud
>>> cloud = PointCloud(np.random.default_rng(0).random((5000, 3)) * 100)
>>> store = store_from_cloud(cloud, tempfile.mkdtemp() + "/s", tile_size=50.0)
>>> lod_problem(store) is None
True
>>> source = StoreLodSource(store)
>>> first = source.read([(0, 0, 10)])[0]
>>> first.points.dtype, len(first) <= 10
(dtype('float32'), True)
"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from processing.atomic import atomic_output
from processing.cloud import RGB
from processing.errors import InvalidParameterError, ProjectError, ScanReadError
from processing.lodstream.nodes import LodNodes, NodeData, NodeRequest
from processing.progress import CancelFlag, ProgressCallback, check_cancel, report
from processing.tiled.lod_order import (
    LOD_VERSION,
    MAX_VOXEL_LEVELS,
    TileLodOrder,
    level_spacings,
    lod_entry,
    tile_lod_order,
)
from processing.tiled.store import (
    _RGB16,
    LOD_KEY,
    TileStore,
    _zarr,
    lod_index,
    reorder_tile,
)
from processing.tiled.tiles import TileId

__all__ = [
    "StoreLodSource",
    "TileLodOrder",
    "lod_problem",
    "rebuild_lod",
    "tile_lod_order",
]


class _LodProblem(Exception):
    """What is wrong with a store's ``lod`` attribute (the end of one sentence)."""


def _tile_levels(entry, tile_id: TileId, count: int) -> tuple[np.ndarray, float]:
    """The (offsets, edge) of one tile's LOD entry, every value checked."""
    key = f"'lod.tiles.{tile_id}'"
    if not isinstance(entry, dict):
        raise _LodProblem(f"{key} is not an object with edge and offsets")
    edge, offsets = entry.get("edge"), entry.get("offsets")
    if (
        not isinstance(edge, int | float)
        or isinstance(edge, bool)
        or not np.isfinite(edge)
        or not 0 < edge < 1e12
    ):
        raise _LodProblem(f"{key} has no positive voxel edge")
    if (
        not isinstance(offsets, list)
        or not 2 <= len(offsets) <= MAX_VOXEL_LEVELS + 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in offsets)
    ):
        raise _LodProblem(
            f"{key} offsets are not a list of 2 to {MAX_VOXEL_LEVELS + 2} whole numbers"
        )
    if offsets[0] != 0 or any(b < a for a, b in zip(offsets, offsets[1:], strict=False)):
        raise _LodProblem(f"{key} offsets do not ascend from 0")
    if offsets[-1] != count:
        raise _LodProblem(f"{key} offsets end at {offsets[-1]:,}, the tile has {count:,} points")
    return np.asarray(offsets, dtype=np.int64), float(edge)


def _levels(store: TileStore) -> dict[TileId, tuple[np.ndarray, float]]:
    """Every tile's checked (offsets, edge); raises :class:`_LodProblem`."""
    lod = store.meta.get(LOD_KEY)
    if lod is None:
        raise _LodProblem("has no level-of-detail index (it was written before stores kept one)")
    if not isinstance(lod, dict):
        raise _LodProblem("has a damaged level-of-detail index ('lod' is not an object)")
    version = lod.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise _LodProblem(f"has a damaged level-of-detail index ('lod.version' is {version!r})")
    if version > LOD_VERSION:
        raise _LodProblem(f"has a level-of-detail index of a newer BuildScan (version {version})")
    origin = lod.get("origin")
    if origin != [0.0, 0.0, 0.0] and origin != [0, 0, 0]:
        raise _LodProblem("has a damaged level-of-detail index ('lod.origin' is not 0, 0, 0)")
    tiles = lod.get("tiles")
    if not isinstance(tiles, dict):
        raise _LodProblem("has a damaged level-of-detail index ('lod.tiles' is not an object)")
    missing = [t for t in store.tiles if t not in tiles]
    if missing:
        raise _LodProblem(
            f"has no level-of-detail entry for {len(missing):,} of its {len(store.tiles):,} "
            f"tiles (first {missing[0]})"
        )
    levels = {}
    for tile_id, info in store.tiles.items():
        try:
            levels[tile_id] = _tile_levels(tiles[tile_id], tile_id, info.count)
        except _LodProblem as problem:
            raise _LodProblem(f"has a damaged level-of-detail index: {problem}") from None
    return levels


def _sentence(store: TileStore, problem: _LodProblem) -> str:
    return (
        f"The tile store {store.path} {problem}; rebuild it with "
        f"'buildscan tiles lod {store.path}' to stream it."
    )


def lod_problem(store: TileStore) -> str | None:
    """None when the store's level of detail is usable, else one sentence saying why not.

    Checks the ``lod`` attribute of the index only (version, an entry per tile,
    offsets ascending from 0 to the tile's count); the store itself opens and
    works either way.
    """
    try:
        _levels(store)
    except _LodProblem as problem:
        return _sentence(store, problem)
    return None


class StoreLodSource:
    """A :class:`~processing.lodstream.nodes.NodeSource` over a tile store's own LOD.

    Nodes are ``(tile, level)`` in the store's tile order, levels coarse to
    fine; a node's parent is the same tile's previous level (level 0 is a
    root), its box the tile's bounding box, its spacing the level's voxel edge
    (the last level's estimated from the counts, see
    :func:`~processing.tiled.lod_order.level_spacings`). Rows inside a level are
    in random-priority order, so any prefix is a uniform sample (``prefix_ok``).

    Parameters
    ----------
    store
        The tile store; its LOD must be usable (:func:`lod_problem`).
    fields_from
        A store derived from ``store`` tile by tile that kept its points (a
        distance map's output): its fields are read in place of the store's
        (the store's other fields stay available). It must have the same tiles,
        counts and level offsets.

    Raises
    ------
    ProjectError
        A missing or damaged LOD (the sentence of :func:`lod_problem`), or a
        ``fields_from`` store that does not match.

    Notes
    -----
    :meth:`read` may be called from several threads at once: each thread opens
    its own Zarr arrays.
    """

    def __init__(self, store: TileStore, fields_from: TileStore | None = None) -> None:
        try:
            levels = _levels(store)
        except _LodProblem as problem:
            raise ProjectError(_sentence(store, problem)) from None
        self.store = store
        self.fields_from = fields_from
        if fields_from is not None:
            self._check_derived(fields_from, levels)
        self.name = store.name
        self.path = store.path
        self.shift = np.asarray(store.shift, dtype=np.float64)
        self.bounds = (np.asarray(store.bounds[0]), np.asarray(store.bounds[1]))
        self.tile_ids: tuple[TileId, ...] = tuple(store.tile_ids)
        lo, hi, count, spacing, parent, tile_of, start_of = [], [], [], [], [], [], []
        for t, tile_id in enumerate(self.tile_ids):
            offsets, edge = levels[tile_id]
            info = store.tiles[tile_id]
            first = len(count)
            for level, gap in enumerate(level_spacings(offsets, edge)):
                lo.append(info.lo)
                hi.append(info.hi)
                count.append(offsets[level + 1] - offsets[level])
                spacing.append(gap)
                parent.append(-1 if level == 0 else first + level - 1)
                tile_of.append(t)
                start_of.append(offsets[level])
        self.nodes = LodNodes(
            lo=np.reshape(lo, (-1, 3)),
            hi=np.reshape(hi, (-1, 3)),
            count=np.asarray(count, dtype=np.int64),
            spacing=np.asarray(spacing, dtype=np.float64),
            parent=np.asarray(parent, dtype=np.int64),
            prefix_ok=True,
        )
        self._tile_of = np.asarray(tile_of, dtype=np.int64)
        self._start_of = np.asarray(start_of, dtype=np.int64)
        # Field name -> the store its values come from.
        self._field_store: dict[str, TileStore] = dict.fromkeys(store.fields, store)
        if fields_from is not None:
            self._field_store.update(dict.fromkeys(fields_from.fields, fields_from))
        self.fields = {
            name: self._field_type(name, owner) for name, owner in self._field_store.items()
        }
        self.class_names = {
            **store.class_names,
            **(fields_from.class_names if fields_from is not None else {}),
        }
        self._local = threading.local()

    def _check_derived(self, derived: TileStore, levels: dict) -> None:
        base = self.store
        if set(derived.tiles) != set(base.tiles):
            odd = sorted(set(derived.tiles) ^ set(base.tiles))[0]
            raise ProjectError(
                f"The store {derived.path} does not have the tiles of {base.path} "
                f"(tile {odd} is in only one of them)."
            )
        for tile_id, info in base.tiles.items():
            if derived.tiles[tile_id].count != info.count:
                raise ProjectError(
                    f"The store {derived.path} does not have the points of {base.path} "
                    f"(tile {tile_id} has {derived.tiles[tile_id].count:,} points, "
                    f"{info.count:,} in the viewed store)."
                )
        try:
            derived_levels = _levels(derived)
        except _LodProblem as problem:
            raise ProjectError(_sentence(derived, problem)) from None
        for tile_id, (offsets, _) in levels.items():
            if not np.array_equal(derived_levels[tile_id][0], offsets):
                raise ProjectError(
                    f"The store {derived.path} does not keep the level-of-detail order of "
                    f"{base.path} (tile {tile_id}'s levels differ); rebuild the LOD of both."
                )

    @staticmethod
    def _field_type(name: str, owner: TileStore) -> tuple[np.dtype, tuple[int, ...]]:
        spec = owner.fields[name]
        dtype = np.dtype(spec["dtype"])
        if name == RGB and dtype == np.uint16:
            dtype = np.dtype(np.uint8)  # raw LAS colours are read as 8-bit, as read_arrays does
        return dtype, tuple(spec["shape"])

    @property
    def n_points(self) -> int:
        return int(self.nodes.count.sum())

    # --- reading -----------------------------------------------------------------------
    def _array(self, owner: TileStore, tile_id: TileId, name: str, tail: tuple[int, ...]):
        """The Zarr array ``name`` of a tile, opened once per thread and checked."""
        handles = getattr(self._local, "handles", None)
        if handles is None:
            handles = self._local.handles = {}
        key = (str(owner.path), tile_id, name)
        array = handles.get(key)
        if array is None:
            count = owner.tiles[tile_id].count
            try:
                # The array opened by its own path: opening the tile's group first reads
                # one more metadata file, which doubled the first picture's reads.
                array = _zarr().open_array(owner.path / "tiles" / tile_id / name, mode="r")
                shape = tuple(array.shape)
            except Exception as exc:  # noqa: BLE001 - zarr's errors for damaged metadata
                raise ScanReadError(
                    owner.path,
                    f"tile '{tile_id}' is damaged: its array '{name}' cannot be opened ({exc}).",
                ) from exc
            if shape != (count, *tail):
                raise ScanReadError(
                    owner.path,
                    f"tile '{tile_id}' is damaged: its array '{name}' has shape {shape}, "
                    f"the index says {(count, *tail)}.",
                )
            handles[key] = array
        return array

    def _rows(self, owner: TileStore, tile_id: TileId, name: str, tail, start: int, stop: int):
        array = self._array(owner, tile_id, name, tail)
        try:
            return np.asarray(array[start:stop])
        except Exception as exc:  # noqa: BLE001 - codec errors of a damaged chunk
            raise ScanReadError(
                owner.path,
                f"tile '{tile_id}' is damaged: rows {start:,}-{stop:,} of its array '{name}' "
                f"cannot be decoded ({type(exc).__name__}: {exc}).",
            ) from exc

    def read(self, requests: Sequence[NodeRequest], fields: Sequence[str] = ()) -> list[NodeData]:
        """The rows asked for, one :class:`NodeData` per request, in request order.

        Requests are grouped by tile; each array's rows covering a tile's
        requests are read once (a Zarr slice, only the chunks it meets).
        """
        fields = list(fields)
        unknown = [f for f in fields if f not in self.fields]
        if unknown:
            raise InvalidParameterError(
                f"The store {self.path} has no field {', '.join(map(repr, unknown))} "
                f"(its fields: {', '.join(self.fields) or 'none'})."
            )
        by_tile: dict[int, list[tuple[int, int, int]]] = {}
        n_nodes = len(self.nodes)
        for index, (node, start, stop) in enumerate(requests):
            node, start, stop = int(node), int(start), int(stop)
            if not 0 <= node < n_nodes or start < 0 or stop < start:
                raise InvalidParameterError(
                    f"No rows {start}:{stop} of node {node} in {self.path} ({n_nodes} nodes)."
                )
            stop = min(stop, int(self.nodes.count[node]))
            start = min(start, stop)
            base = int(self._start_of[node])
            by_tile.setdefault(int(self._tile_of[node]), []).append(
                (index, base + start, base + stop)
            )
        out: list[NodeData | None] = [None] * len(requests)
        for t, wanted in by_tile.items():
            tile_id = self.tile_ids[t]
            first = min(a for _, a, _ in wanted)
            last = max(b for _, _, b in wanted)
            points = self._rows(self.store, tile_id, "points", (3,), first, last)
            points = points.astype(np.float32)
            columns = {}
            for name in fields:
                owner = self._field_store[name]
                values = self._rows(
                    owner, tile_id, name, tuple(owner.fields[name]["shape"]), first, last
                )
                if name == RGB and values.dtype == np.uint16:
                    values = values // np.uint16(257) if owner.meta.get(_RGB16) else values
                    values = values.astype(np.uint8)
                columns[name] = values
            single = len(wanted) == 1
            for index, a, b in wanted:
                rows = slice(a - first, b - first)
                # Several requests of one tile get copies, so a cached node does not
                # keep the whole covering range alive.
                out[index] = NodeData(
                    points[rows] if single else points[rows].copy(),
                    {k: v[rows] if single else v[rows].copy() for k, v in columns.items()},
                )
        return out  # type: ignore[return-value]

    def close(self) -> None:
        """Forget the open arrays (every thread opens them again when it next reads)."""
        self._local = threading.local()


# --- rebuilding -------------------------------------------------------------------------
def _write_lod_index(store: TileStore, entries: dict[TileId, dict]) -> None:
    """Replace the ``lod`` attribute of the store's root index, atomically."""
    meta_path = store.path / "zarr.json"
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ProjectError(
            f"The index of the tile store {store.path} cannot be read: {exc}"
        ) from exc
    attributes = meta.setdefault("attributes", {})
    attributes[LOD_KEY] = lod_index({t: entries[t] for t in store.tiles if t in entries})
    with atomic_output(meta_path) as tmp:
        Path(tmp).write_text(json.dumps(meta, indent=2), encoding="utf-8")


def rebuild_lod(
    store: TileStore,
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
) -> TileStore:
    """Rewrite the store's tiles in LOD order and record their levels in its index.

    Each tile is sorted in memory (about 60 bytes a point) and, unless it was
    already in order, rewritten beside itself and swapped in, so a tile is
    always whole. The index is updated at the end, also when cancelled or when
    a tile cannot be read: the tiles done by then keep their entries and a
    second run only sorts again (rows already in order are not rewritten).

    Parameters
    ----------
    store
        The tile store (opened; its LOD may be missing or damaged).
    progress, cancel
        Progress over the tiles; cancel between tiles.

    Returns
    -------
    TileStore
        The store reopened, with a usable LOD.

    Raises
    ------
    OperationCancelled
        When ``cancel`` returned true (the tiles done keep their LOD).
    ScanReadError
        A tile that cannot be read.
    """
    entries: dict[TileId, dict] = {}
    tile_ids = store.tile_ids
    try:
        for done, tile_id in enumerate(tile_ids):
            check_cancel(cancel)
            report(progress, done / max(len(tile_ids), 1), f"Ordering tile {tile_id}")
            found: list[TileLodOrder] = []

            def arrange(points: np.ndarray, ids: np.ndarray, found=found) -> np.ndarray:
                found.append(tile_lod_order(points, ids))
                return found[0].order

            reorder_tile(store, tile_id, arrange)
            entries[tile_id] = lod_entry(found[0])
    finally:
        _write_lod_index(store, entries)
    report(progress, 1.0, f"Level of detail of {len(tile_ids):,} tiles written")
    return TileStore(store.path)

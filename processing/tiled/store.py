"""Chunked storage of big clouds in Zarr: one group per XY tile, with a spatial index.

A campaign of hundreds of millions of points does not fit one process, so it
lives on disk as a *tile store* (docs/tiling.md; as in the ancient-buildings paper, tasks go to
the nodes holding the data; here every worker reads only its tiles). Layout
of a store directory (Zarr format 3)::

    DIR/zarr.json                 root group; attributes hold the metadata below
    DIR/tiles/<id>/points         (n, 3) float64, local frame (add ``shift``)
    DIR/tiles/<id>/point_id       (n,) uint64, order of the point in the input files
    DIR/tiles/<id>/<field>        (n, ...) one array per per-point field

Every tile's rows are stored in level-of-detail order (:mod:`processing.tiled.lod_order`):
coarse voxel levels first, random priority inside a level, so the first rows of
a tile are a uniform coarse sample of it. The root attribute ``lod`` holds each
tile's level offsets (:mod:`processing.tiled.store_lod` reads and checks them).

The root attributes (``format`` "buildscan-tiles") hold the shift, the local
bounds, the tile grid, the fields with their dtypes, class names, the source
files and the *spatial index*: every non-empty tile with its point count and
bounding box, so a reader finds the tiles of a region without opening them.

Import streams LAS/LAZ through laspy's chunk iterator and E57 through libE57
buffers of ``chunk_points`` points, so a file is never held whole; export to
LAS/LAZ writes tile by tile. ``point_id`` lets tiled results be compared with,
or put back in, the order of the untiled run.

Examples
--------
>>> import numpy as np, tempfile
>>> from processing.cloud import PointCloud
>>> cloud = PointCloud(np.random.default_rng(0).random((1000, 3)) * 100)
>>> store = store_from_cloud(cloud, tempfile.mkdtemp() + "/s", tile_size=50.0)
>>> store.n_points, len(store.tile_ids)
(1000, 4)
"""

from __future__ import annotations

import functools
import json
import re
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from processing.atomic import atomic_output, check_output_path, register_input
from processing.classes import ASPRS_CLASS_NAMES
from processing.cloud import CLASSIFICATION, INTENSITY, NORMALS, RGB, PointCloud, choose_shift
from processing.errors import (
    InvalidParameterError,
    OperationCancelled,
    ProjectError,
    ScanReadError,
    ScanWriteError,
)
from processing.io._common import colours_to_uint8, columns_for_export, is_integral
from processing.io.e57 import _FIELD_NAMES, _FIELD_TYPES, quaternion_matrix, spherical_to_cartesian
from processing.io.las import _STANDARD_TYPES, DEFAULT_SCALE, _stored_class_names, check_las_header
from processing.io.las import _laz_backend as backend
from processing.progress import (
    CancelFlag,
    ProgressCallback,
    check_cancel,
    make_rng,
    report,
    sub_progress,
)
from processing.tiled.lod_order import (
    LOD_VERSION,
    lod_entry,
    lod_order_of_blocks,
    tile_lod_order,
)
from processing.tiled.tiles import _MAX_TILES_PER_AXIS, MAX_TILE_SIZE, TileGrid, TileId, box_mask

STORE_FORMAT = "buildscan-tiles"
STORE_VERSION = 1
POINT_ID = "point_id"
#: Rows per Zarr chunk inside a tile: 1.5 MB of coordinates. Small enough that reading
#: a tile's first LOD levels decodes little, and that a chunk written in LOD order
#: (gathered from the whole tile) adds little memory.
_ROWS_PER_CHUNK = 65_536
#: Arrays of a tile written with every chunk (coordinates, point ids): none may be missing.
_NEVER_FILL = ("points", POINT_ID)
#: A store attribute: ``rgb`` holds raw 16-bit LAS colours, divided by 257 on read.
_RGB16 = "rgb_16bit"
#: The store attribute holding the tiles' level-of-detail offsets.
LOD_KEY = "lod"


@dataclass(frozen=True)
class ImportParams:
    """Parameters of :func:`import_scans`.

    Parameters
    ----------
    tile_size
        XY tile edge in scene units, > 0. Default 50 (m): a dense TLS tile then
        holds a few million points, small enough for one worker, large enough
        that halos (a few cm to a metre) are a small overhead.
    chunk_points
        Points decoded at a time, >= 1000. Default 1,000,000: about 60 MB of
        decoded arrays, which bounds the importer's memory whatever the file size.
    """

    tile_size: float = 50.0
    chunk_points: int = 1_000_000

    def __post_init__(self) -> None:
        size = float(self.tile_size)
        if not np.isfinite(size) or size <= 0:
            raise InvalidParameterError(f"The tile size must be positive, got {self.tile_size}.")

        if size > MAX_TILE_SIZE:
            raise InvalidParameterError(
                f"The tile size must be at most {MAX_TILE_SIZE:g} scene units, got {self.tile_size}."
            )
        if isinstance(self.chunk_points, bool) or int(self.chunk_points) < 1000:
            raise InvalidParameterError(
                f"Import chunks need at least 1000 points, got {self.chunk_points}."
            )
        object.__setattr__(self, "tile_size", size)
        object.__setattr__(self, "chunk_points", int(self.chunk_points))


@dataclass(frozen=True)
class TileInfo:
    """One entry of the spatial index: a tile's point count and local bounding box."""

    tile_id: TileId
    count: int
    lo: np.ndarray
    hi: np.ndarray

    def to_dict(self) -> dict:
        return {
            "count": self.count,
            "lo": list(map(float, self.lo)),
            "hi": list(map(float, self.hi)),
        }

    @classmethod
    def from_dict(cls, tile_id: TileId, data: dict) -> TileInfo:
        return cls(tile_id, int(data["count"]), np.asarray(data["lo"]), np.asarray(data["hi"]))


@dataclass(frozen=True)
class ImportResult:
    """Result of :func:`import_scans`."""

    store: TileStore
    n_points: int
    n_tiles: int
    seconds: float
    sources: list[str] = field(default_factory=list)


def _zarr():
    import zarr

    return zarr


def _compressors():
    from zarr.codecs import BloscCodec, Crc32cCodec

    # lz4 + byte shuffle: several hundred MB/s, so storage never limits a worker. Blosc
    # has no checksum of its own: a flipped bit would decode to other coordinates without
    # a word, so every chunk carries a CRC-32C that reading verifies.
    return (BloscCodec(cname="lz4", clevel=3, shuffle="shuffle"), Crc32cCodec())


#: Largest root index read (bytes): a few hundred bytes per tile, so millions of tiles.
_MAX_INDEX_BYTES = 256 * 2**20
#: Coordinates beyond this (scene units) are a damaged index, not a survey.
_MAX_COORDINATE = 1e12
#: Most points one tile of the index may declare.
_MAX_TILE_POINTS = 2**40
_TILE_ID = re.compile(r"^(0|[1-9][0-9]{0,8})_(0|[1-9][0-9]{0,8})$")
#: Arrays of a tile that are not per-point fields.
_RESERVED = ("points", POINT_ID)


def _unique_keys(pairs: list[tuple[str, object]]) -> dict:
    """``json`` object hook: a key given twice (a tile listed twice) is an error."""
    result: dict = {}
    for key, value in pairs:
        if key in result:
            raise _IndexProblem(key, "is given twice")
        result[key] = value
    return result


class _IndexProblem(Exception):
    """One key of a store index and what is wrong with it (turned into a ProjectError)."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(key, problem)
        self.key = key
        self.problem = problem


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _vector(value, key: str, length: int) -> np.ndarray:
    if not isinstance(value, list) or len(value) != length or not all(map(_is_number, value)):
        raise _IndexProblem(key, f"must be a list of {length} numbers")
    try:
        array = np.asarray(value, dtype=np.float64)
    except OverflowError:
        raise _IndexProblem(key, "holds a number too large") from None
    if not np.all(np.isfinite(array)) or np.any(np.abs(array) > _MAX_COORDINATE):
        raise _IndexProblem(key, f"must hold finite numbers within ±{_MAX_COORDINATE:g}")
    return array


def _bounds(data: dict, key: str) -> tuple[np.ndarray, np.ndarray]:
    lo = _vector(data.get("lo"), f"{key}lo", 3)
    hi = _vector(data.get("hi"), f"{key}hi", 3)
    if np.any(lo > hi):
        raise _IndexProblem(f"{key}lo", "is above 'hi'")
    return lo, hi


def _grid(value) -> TileGrid:
    if not isinstance(value, dict):
        raise _IndexProblem("grid", "must be an object with origin, tile_size and shape")
    origin = _vector(value.get("origin"), "grid.origin", 2)
    size = value.get("tile_size")
    if not _is_number(size) or not np.isfinite(size) or not 0 < size <= _MAX_COORDINATE:
        raise _IndexProblem("grid.tile_size", "must be a positive number")
    shape = value.get("shape")
    if (
        not isinstance(shape, list)
        or len(shape) != 2
        or not all(_is_count(v) and 1 <= v <= _MAX_TILES_PER_AXIS for v in shape)
    ):
        raise _IndexProblem(
            "grid.shape", f"must be two whole numbers of tiles, 1 to {_MAX_TILES_PER_AXIS:,}"
        )
    try:
        return TileGrid(origin=(origin[0], origin[1]), tile_size=float(size), shape=tuple(shape))
    except InvalidParameterError as exc:
        raise _IndexProblem("grid", f"is not a tile grid ({exc})") from None


def _field_name_problem(name) -> str | None:
    if not isinstance(name, str) or not name or len(name) > 255:
        return "is not a field name"
    if name in _RESERVED or name.startswith(".") or any(c in name for c in "/\\\0"):
        return "is not a usable field name"
    return None


def _fields(value) -> dict[str, dict]:
    if not isinstance(value, dict):
        raise _IndexProblem("fields", "must be an object of field name -> dtype and shape")
    fields = {}
    for name, spec in value.items():
        key = f"fields.{name}"
        problem = _field_name_problem(name)
        if problem:
            raise _IndexProblem(key, problem)
        if not isinstance(spec, dict):
            raise _IndexProblem(key, "must be an object with dtype and shape")
        dtype_text = spec.get("dtype")
        try:
            if not isinstance(dtype_text, str) or len(dtype_text) > 16:
                raise TypeError
            dtype = np.dtype(dtype_text)
        except (TypeError, ValueError, SyntaxError):
            raise _IndexProblem(f"{key}.dtype", f"is {dtype_text!r}, not a data type") from None
        if dtype.kind not in "biuf" or dtype.itemsize > 8:
            raise _IndexProblem(f"{key}.dtype", f"is {dtype_text!r}, not a numeric data type")
        shape = spec.get("shape")
        if (
            not isinstance(shape, list)
            or len(shape) > 2
            or not all(_is_count(v) and 1 <= v <= 4096 for v in shape)
        ):
            raise _IndexProblem(f"{key}.shape", "must be a list of at most 2 sizes of 1-4096")
        fields[name] = {"dtype": dtype.str, "shape": list(shape)}
    return fields


def _class_names(value) -> dict[str, dict[int, str]]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _IndexProblem("class_names", "must be an object of field -> code -> name")
    names: dict[str, dict[int, str]] = {}
    for field_name, table in value.items():
        key = f"class_names.{field_name}"
        if not isinstance(table, dict):
            raise _IndexProblem(key, "must be an object of code -> name")
        codes = {}
        for code, label in table.items():
            try:
                number = int(code)
            except ValueError:
                raise _IndexProblem(f"{key}.{code}", "is not a class code") from None
            if abs(number) > 2**63 or not isinstance(label, str):
                raise _IndexProblem(f"{key}.{code}", "must map a class code to a name")
            codes[number] = label
        names[str(field_name)] = codes
    return names


def _tile_index(value, grid: TileGrid) -> dict[TileId, TileInfo]:
    if not isinstance(value, dict):
        raise _IndexProblem("tiles", "must be an object of tile id -> count and bounds")
    tiles = {}
    for tile_id, info in value.items():
        key = f"tiles.{tile_id}"
        match = _TILE_ID.match(tile_id)
        if match is None:
            raise _IndexProblem(key, "is not a tile id (COLUMN_ROW)")
        column, row = int(match.group(1)), int(match.group(2))
        if column >= grid.shape[0] or row >= grid.shape[1]:
            raise _IndexProblem(key, f"is outside the {grid.shape[0]} x {grid.shape[1]} grid")
        if not isinstance(info, dict):
            raise _IndexProblem(key, "must be an object with count, lo and hi")
        count = info.get("count")
        if not _is_count(count) or not 1 <= count <= _MAX_TILE_POINTS:
            raise _IndexProblem(f"{key}.count", "must be a whole number of points >= 1")
        lo, hi = _bounds(info, f"{key}.")
        tiles[tile_id] = TileInfo(tile_id, count, lo, hi)
    return tiles


def _read_index(path: Path) -> dict:
    """The root attributes of the store at ``path``, every key checked."""
    meta_path = path / "zarr.json"
    try:
        if meta_path.stat().st_size > _MAX_INDEX_BYTES:
            raise ProjectError(
                f"{path} is not a BuildScan tile store: its zarr.json is larger than "
                f"{_MAX_INDEX_BYTES // 2**20} MB."
            )
        meta = json.loads(meta_path.read_text(encoding="utf-8"), object_pairs_hook=_unique_keys)
    except _IndexProblem as problem:
        raise ProjectError(
            f"The tile store {path} has a damaged index: '{problem.key}' {problem.problem}."
        ) from None
    except RecursionError:
        raise ProjectError(
            f"{path} is not a BuildScan tile store: its zarr.json is nested too deeply."
        ) from None
    except (OSError, ValueError) as exc:
        raise ProjectError(f"{path} is not a BuildScan tile store: {exc}") from exc
    attrs = meta.get("attributes") if isinstance(meta, dict) else None
    if not isinstance(attrs, dict) or attrs.get("format") != STORE_FORMAT:
        raise ProjectError(f"{path} is not a BuildScan tile store (no '{STORE_FORMAT}').")
    version = attrs.get("version", 0)
    if not _is_count(version) or version < 0:
        raise ProjectError(f"The tile store {path} has a damaged index: 'version' is {version!r}.")
    if version > STORE_VERSION:
        raise ProjectError(f"{path} was written by a newer BuildScan (store version {version}).")
    return attrs


class TileStore:
    """A tile store on disk (read side). Cheap to open; pickles as its path.

    Attributes
    ----------
    path
        The store directory.
    shift
        (3,) float64: global = local + shift.
    bounds
        (lo, hi) local bounds of all points.
    grid
        The :class:`~processing.tiled.tiles.TileGrid`.
    tiles
        The spatial index: tile id -> :class:`TileInfo` (non-empty tiles only).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        attrs = _read_index(self.path)
        try:
            self._load_index(attrs)
        except _IndexProblem as problem:
            raise ProjectError(
                f"The tile store {self.path} has a damaged index: '{problem.key}' "
                f"{problem.problem}."
            ) from None

    def _load_index(self, attrs: dict) -> None:
        """Every key of the index checked; raises :class:`_IndexProblem` for the first wrong one."""
        for key in ("shift", "lo", "hi", "grid", "fields", "tiles"):
            if key not in attrs:
                raise _IndexProblem(key, "is missing")
        self.meta = attrs
        self.shift = _vector(attrs["shift"], "shift", 3)
        self.bounds = _bounds(attrs, "")
        self.grid = _grid(attrs["grid"])
        self.fields: dict[str, dict] = _fields(attrs["fields"])
        self.class_names = _class_names(attrs.get("class_names"))
        sources = attrs.get("sources", [])
        if not isinstance(sources, list) or not all(isinstance(p, str) for p in sources):
            raise _IndexProblem("sources", "must be a list of file names")
        self.sources: list[str] = list(sources)
        name = attrs.get("name", self.path.stem)
        if not isinstance(name, str):
            raise _IndexProblem("name", "must be a text")
        self.name: str = name
        if not isinstance(attrs.get(_RGB16, False), bool):
            raise _IndexProblem(_RGB16, "must be true or false")
        self.tiles = _tile_index(attrs["tiles"], self.grid)
        declared = attrs.get("n_points")
        if declared is not None and declared != sum(t.count for t in self.tiles.values()):
            raise _IndexProblem("n_points", "differs from the points of its tiles")

    def __reduce__(self):
        return (TileStore, (str(self.path),))

    @classmethod
    def open(cls, path: str | Path) -> TileStore:
        return cls(path)

    @property
    def n_points(self) -> int:
        return sum(info.count for info in self.tiles.values())

    @property
    def tile_ids(self) -> list[TileId]:
        return list(self.tiles)

    @property
    def field_names(self) -> list[str]:
        return list(self.fields)

    def global_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.bounds[0] + self.shift, self.bounds[1] + self.shift

    # --- reading ---------------------------------------------------------------------
    def _tile_group(self, tile_id: TileId):
        if tile_id not in self.tiles:
            raise InvalidParameterError(f"Tile '{tile_id}' is not in the store {self.path}.")
        try:
            return _zarr().open_group(self.path / "tiles" / tile_id, mode="r")
        except Exception as exc:  # noqa: BLE001 - zarr's errors for a damaged store
            raise ScanReadError(self.path, f"tile '{tile_id}' cannot be read ({exc}).") from exc

    def read_arrays(
        self, tile_id: TileId, fields: Sequence[str] | None = None, with_ids: bool = False
    ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray | None]:
        """(points, fields, point_id or None) of one tile, as stored."""
        group = self._tile_group(tile_id)
        names = self.field_names if fields is None else list(fields)
        unknown = [n for n in names if n not in self.fields]
        if unknown:
            raise InvalidParameterError(
                f"The store {self.path} has no field {', '.join(map(repr, unknown))} "
                f"(its fields: {', '.join(self.fields) or 'none'})."
            )
        points = self._column(group, tile_id, "points", (3,), "f").astype(np.float64, copy=False)
        values = {}
        for name in names:
            tail = tuple(self.fields[name]["shape"])
            array = self._column(group, tile_id, name, tail, "biuf")
            if name == RGB and array.dtype == np.uint16:
                # Raw LAS colours: the 8/16-bit decision was made over the whole import.
                array = array // np.uint16(257) if self.meta.get(_RGB16) else array
                array = array.astype(np.uint8)
            values[name] = array
        ids = self._column(group, tile_id, POINT_ID, (), "iu") if with_ids else None
        return points, values, ids

    def _column(self, group, tile_id: TileId, name: str, tail: tuple, kinds: str) -> np.ndarray:
        """One array of a tile, checked against the index before and after it is decoded.

        The shape and chunks are checked first, so a damaged array header cannot
        make the read allocate more than the index says the tile holds.
        """
        count = self.tiles[tile_id].count

        def damaged(problem: str) -> ScanReadError:
            return ScanReadError(self.path, f"tile '{tile_id}' is damaged: {problem}.")

        try:
            array = group[name]
        except KeyError:
            raise damaged(f"its array '{name}' is missing") from None
        except Exception as exc:  # noqa: BLE001 - zarr's errors for damaged metadata
            raise damaged(f"its array '{name}' cannot be opened ({exc})") from exc
        try:
            shape, chunks, dtype = tuple(array.shape), tuple(array.chunks), np.dtype(array.dtype)
        except Exception as exc:  # noqa: BLE001 - a group in its place, an odd chunk grid
            raise damaged(f"'{name}' is not an array ({exc})") from exc
        if shape != (count, *tail):
            raise damaged(f"its array '{name}' has shape {shape}, the index says {(count, *tail)}")
        if (
            len(chunks) != len(shape)
            or not 1 <= chunks[0] <= max(count, _ROWS_PER_CHUNK)
            or tuple(chunks[1:]) != tail
        ):
            raise damaged(f"its array '{name}' has chunks {chunks}")
        if dtype.kind not in kinds:
            raise damaged(f"its array '{name}' holds {dtype}")
        if name in _NEVER_FILL and count:
            # Zarr reads a missing chunk as the fill value. These arrays are written with
            # every chunk, so a missing chunk of theirs is a lost file, not zeros.
            try:
                complete = array.nchunks_initialized == array.nchunks
            except Exception as exc:  # noqa: BLE001 - the store's listing failed
                raise damaged(f"the chunks of its array '{name}' cannot be listed ({exc})") from exc
            if not complete:
                raise damaged(
                    f"its array '{name}' has {array.nchunks - array.nchunks_initialized} of "
                    f"{array.nchunks} chunks missing"
                )
        try:
            return np.asarray(array[:])
        except Exception as exc:  # noqa: BLE001 - codec errors of a damaged chunk
            raise damaged(
                f"its array '{name}' cannot be decoded ({type(exc).__name__}: {exc})"
            ) from exc

    def _cloud(self, points, values, name) -> PointCloud:
        class_names = {k: v for k, v in self.class_names.items() if k in values}
        return PointCloud(
            points, shift=self.shift, fields=values, class_names=class_names, name=name
        )

    def read_tile(self, tile_id: TileId, fields: Sequence[str] | None = None) -> PointCloud:
        """The points of one tile as a layer (local frame, the store's shift)."""
        points, values, _ = self.read_arrays(tile_id, fields)
        return self._cloud(points, values, f"{self.name} tile {tile_id}")

    def point_ids(self, tile_id: TileId) -> np.ndarray:
        return self._column(self._tile_group(tile_id), tile_id, POINT_ID, (), "iu")

    def tiles_in(self, box: tuple[float, float, float, float], grow: float = 0.0) -> list[TileId]:
        """Tiles whose bounding box (spatial index) meets ``box`` grown by ``grow``."""
        x0, y0, x1, y1 = box
        return [
            tid
            for tid, info in self.tiles.items()
            if info.hi[0] >= x0 - grow
            and info.lo[0] < x1 + grow
            and info.hi[1] >= y0 - grow
            and info.lo[1] < y1 + grow
        ]

    def read_with_halo(
        self, tile_id: TileId, halo: float, fields: Sequence[str] | None = None
    ) -> tuple[PointCloud, np.ndarray, np.ndarray]:
        """A tile plus the points of its neighbours within ``halo`` of its core box.

        Returns ``(cloud, core, point_id)``: the cloud is sorted by ``point_id``
        (the untiled order), ``core`` marks the tile's own points.
        """
        box = self.grid.tile_box(tile_id)
        parts_points, parts_fields, parts_ids, parts_core = [], [], [], []
        others = self.tiles_in(box, halo)
        if tile_id not in others:
            # Its index box says it lies elsewhere (a damaged index): its own points still count.
            others.insert(0, tile_id)
        for other in others:
            points, values, ids = self.read_arrays(other, fields, with_ids=True)
            if other == tile_id:
                keep = np.ones(len(points), dtype=bool)
            else:
                keep = box_mask(points, box, halo)
                points, ids = points[keep], ids[keep]
                values = {k: v[keep] for k, v in values.items()}
            parts_points.append(points)
            parts_fields.append(values)
            parts_ids.append(ids)
            parts_core.append(np.full(len(points), other == tile_id))
        ids = np.concatenate(parts_ids)
        order = np.argsort(ids, kind="stable")
        names = list(parts_fields[0])
        points = np.concatenate(parts_points)[order]
        values = {n: np.concatenate([p[n] for p in parts_fields])[order] for n in names}
        core = np.concatenate(parts_core)[order]
        cloud = self._cloud(points, values, f"{self.name} tile {tile_id} + halo")
        return cloud, core, ids[order]

    def read_region(
        self, box: tuple[float, float, float, float], fields: Sequence[str] | None = None
    ) -> PointCloud:
        """Points with local x, y inside ``box`` = (xmin, ymin, xmax, ymax), half-open."""
        parts = []
        for tid in self.tiles_in(box):
            points, values, _ = self.read_arrays(tid, fields)
            keep = box_mask(points, box)
            parts.append((points[keep], {k: v[keep] for k, v in values.items()}))
        return self._concat(parts, f"{self.name} region", fields)

    def _concat(self, parts, name, fields) -> PointCloud:
        names = self.field_names if fields is None else list(fields)
        if not parts:
            return self._cloud(
                np.empty((0, 3)), {n: np.empty((0,), self.fields[n]["dtype"]) for n in names}, name
            )
        points = np.concatenate([p for p, _ in parts])
        values = {n: np.concatenate([v[n] for _, v in parts]) for n in names}
        return self._cloud(points, values, name)

    def iter_tiles(
        self, fields: Sequence[str] | None = None
    ) -> Iterator[tuple[TileId, PointCloud]]:
        for tid in self.tile_ids:
            yield tid, self.read_tile(tid, fields)

    def read_all(self, fields: Sequence[str] | None = None, original_order: bool = True):
        """The whole store as one layer (small stores, tests); in input order by default."""
        parts, ids = [], []
        for tid in self.tile_ids:
            points, values, tile_ids = self.read_arrays(tid, fields, with_ids=True)
            parts.append((points, values))
            ids.append(tile_ids)
        cloud = self._concat(parts, self.name, fields)
        if original_order and ids:
            cloud = cloud.select(np.argsort(np.concatenate(ids), kind="stable"))
        return cloud.replace(name=self.name)

    def sample(
        self, max_points: int, *, rng=None, fields: Sequence[str] | None = None
    ) -> PointCloud:
        """A representative random sample for global work (RANSAC planes, registration).

        Each tile contributes in proportion to its points (a uniform sample of
        the whole store); memory is one tile plus the sample. The draw goes over
        each tile's points in input order (``point_id``), so the sample does not
        depend on how the rows are stored.
        """
        if int(max_points) < 1:
            raise InvalidParameterError(f"A sample needs at least 1 point, got {max_points}.")
        generator = make_rng(rng)
        total = self.n_points
        fraction = min(1.0, int(max_points) / max(total, 1))
        parts = []
        for tid in self.tile_ids:
            points, values, ids = self.read_arrays(tid, fields, with_ids=True)
            by_id = np.argsort(ids, kind="stable")
            keep = by_id[generator.random(len(points)) < fraction]
            parts.append((points[keep], {k: v[keep] for k, v in values.items()}))
        return self._concat(parts, f"{self.name} sample", fields)


# --------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------
def _write_tile_arrays(
    root: Path,
    tile_id: TileId,
    columns: dict[str, np.ndarray | Callable[[], np.ndarray]],
    count: int,
    *,
    order: np.ndarray | None = None,
    folder: str | None = None,
) -> None:
    """Create the Zarr group of one tile and fill its arrays.

    ``columns`` maps array name to its data, or to a function returning it, so
    that only one array of a large tile is in memory at a time. ``order``: the
    rows to write, in this order (gathered one chunk at a time, so no reordered
    copy is made). ``folder``: the group's directory under ``tiles`` (default
    the tile id).
    """
    zarr = _zarr()
    group = zarr.open_group(root / "tiles" / (folder or tile_id), mode="w", zarr_format=3)
    compressors = _compressors()
    for name, data in columns.items():
        values = data() if callable(data) else data
        tail = tuple(values.shape[1:])
        # Every chunk of the arrays that are never all fill is written, even one that is:
        # a missing chunk of theirs then always means a lost file (see _column).
        config = {"write_empty_chunks": True} if name in _NEVER_FILL else None
        array = group.create_array(
            name, shape=(count, *tail), chunks=(min(_ROWS_PER_CHUNK, max(count, 1)), *tail),
            dtype=values.dtype, compressors=compressors, config=config,
        )  # fmt: skip
        if name not in _NEVER_FILL and not values.any():
            pass  # all fill (zeros): zarr would skip every chunk, one call at a time
        elif order is None:
            if count:
                array[:] = values
        else:
            # np.take into one reused buffer: 3-4x faster than fancy indexing of 2-D rows.
            # One chunk a call: several at once let zarr hold their encodings together.
            step = _ROWS_PER_CHUNK
            rows = np.empty((min(step, count), *tail), dtype=values.dtype)
            for start in range(0, count, step):
                chunk = order[start : start + step]
                np.take(values, chunk, axis=0, out=rows[: len(chunk)])
                array[start : start + len(chunk)] = rows[: len(chunk)]
        del values


def _staged_reader(path: Path, dtype: np.dtype, tail: tuple[int, ...]) -> Callable:
    """Rows ``start:stop`` of a raw staging file, read (not memory-mapped: mapped pages
    would stay resident and count against the importer's memory)."""
    width = int(np.prod(tail)) if tail else 1
    itemsize = np.dtype(dtype).itemsize

    def rows(start: int, stop: int) -> np.ndarray:
        count = (stop - start) * width
        values = np.fromfile(path, dtype=dtype, count=count, offset=start * width * itemsize)
        return values.reshape((stop - start, *tail))

    return rows


class _TileAppender:
    """Collects chunks of points per tile and writes each tile's Zarr arrays once at the end.

    Appending to Zarr arrays piece by piece costs a metadata rewrite and a
    partial-chunk rewrite per call (seconds per million points with many
    tiles); instead the pieces go to one raw staging file per tile and array
    (plain buffered appends), and :meth:`close` writes each tile into Zarr in
    its level-of-detail order. Memory: one tile's coordinates, ids and one
    field at a time (about 60 bytes a point); disk holds the data twice until
    then.
    """

    def __init__(self, root: Path, fields: dict[str, tuple[np.dtype, tuple[int, ...]]]):
        self.root = root
        self.fields = fields
        self.staging = root / "_staging"
        self.staging.mkdir(exist_ok=True)
        self.counts: dict[TileId, int] = {}
        self.lo: dict[TileId, np.ndarray] = {}
        self.hi: dict[TileId, np.ndarray] = {}
        self.lod: dict[TileId, dict] = {}
        self._scratch = np.empty(0, dtype=np.uint8)
        self.closed = False

    def _specs(self) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
        return {"points": (np.dtype("f8"), (3,)), POINT_ID: (np.dtype("u8"), ()), **self.fields}

    def append(self, tile_id: TileId, points, ids, values: dict[str, np.ndarray]) -> None:
        if not len(points):
            return
        columns = {"points": points, POINT_ID: ids, **values}
        for name, (dtype, _) in self._specs().items():
            with open(self.staging / f"{tile_id}.{name}", "ab") as handle:
                np.ascontiguousarray(columns[name], dtype=dtype).tofile(handle)
        if tile_id not in self.counts:
            self.counts[tile_id] = 0
            self.lo[tile_id] = np.full(3, np.inf)
            self.hi[tile_id] = np.full(3, -np.inf)
        self.counts[tile_id] += len(points)
        self.lo[tile_id] = np.minimum(self.lo[tile_id], points.min(axis=0))
        self.hi[tile_id] = np.maximum(self.hi[tile_id], points.max(axis=0))

    def close(self, progress: ProgressCallback | None = None) -> None:
        if self.closed:
            return
        self.closed = True
        specs = self._specs()
        for done, (tile_id, count) in enumerate(self.counts.items(), start=1):
            staged = {name: self.staging / f"{tile_id}.{name}" for name in specs}
            lod = lod_order_of_blocks(
                _staged_reader(staged["points"], np.dtype("f8"), (3,)),
                _staged_reader(staged[POINT_ID], np.dtype("u8"), ()),
                count,
                self.lo[tile_id],
                self.hi[tile_id],
            )
            self.lod[tile_id] = lod_entry(lod)
            # Each array read whole only while it is written (one at a time).
            columns = {
                name: functools.partial(self._read_whole, path, *specs[name], count)
                for name, path in staged.items()
            }
            _write_tile_arrays(self.root, tile_id, columns, count, order=lod.order)
            del columns, lod
            for name in specs:
                (self.staging / f"{tile_id}.{name}").unlink()
            report(progress, done / max(len(self.counts), 1), f"Writing tile {tile_id}")
        self._scratch = np.empty(0, dtype=np.uint8)
        shutil.rmtree(self.staging, ignore_errors=True)

    def _read_whole(self, path: Path, dtype: np.dtype, tail: tuple, count: int) -> np.ndarray:
        """A staged array read into the appender's one scratch buffer.

        One buffer for every array of every tile (the next read overwrites it):
        a fresh tile-sized allocation per array would fragment the heap, and the
        resident memory would creep up tile after tile.
        """
        shape = (count, *tail)
        nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
        if self._scratch.nbytes < nbytes:
            self._scratch = np.empty(nbytes, dtype=np.uint8)
        values = self._scratch[:nbytes].view(dtype).reshape(shape)
        with open(path, "rb") as handle:
            if handle.readinto(memoryview(self._scratch[:nbytes])) != nbytes:
                raise ScanWriteError(path, "the staged data of a tile is shorter than counted.")
        return values

    def infos(self) -> dict[TileId, TileInfo]:
        self.close()
        return {
            tid: TileInfo(tid, self.counts[tid], self.lo[tid], self.hi[tid])
            for tid in sorted(self.counts, key=lambda t: tuple(int(v) for v in t.split("_"))[::-1])
            if self.counts[tid]
        }

    def lod_index(self) -> dict:
        """The ``lod`` attribute of the store (every tile written in LOD order)."""
        self.close()
        return lod_index(self.lod)


def lod_index(entries: dict[TileId, dict]) -> dict:
    """The store's ``lod`` attribute: format version, voxel origin and the tiles' entries.

    The voxels are aligned on the local origin, the same for every tile and for
    every store derived from this one (see :mod:`processing.tiled.lod_order`).
    """
    return {"version": LOD_VERSION, "origin": [0.0, 0.0, 0.0], "tiles": dict(entries)}


def _write_root(
    root: Path,
    *,
    shift,
    grid: TileGrid,
    fields: dict[str, tuple[np.dtype, tuple[int, ...]]],
    tiles: dict[TileId, TileInfo],
    class_names: dict,
    sources: list[str],
    name: str,
    extra: dict | None = None,
    lod: dict | None = None,
) -> TileStore:
    """Write the root group with the metadata and spatial index; the store is then readable.

    ``lod``: the ``lod`` attribute (:func:`lod_index`); None for a store whose
    tiles are not in LOD order.
    """
    zarr = _zarr()
    lo = np.min([t.lo for t in tiles.values()], axis=0) if tiles else np.zeros(3)
    hi = np.max([t.hi for t in tiles.values()], axis=0) if tiles else np.zeros(3)
    attrs = {
        "format": STORE_FORMAT,
        "version": STORE_VERSION,
        "name": name,
        "shift": [float(v) for v in shift],
        "lo": [float(v) for v in lo],
        "hi": [float(v) for v in hi],
        "grid": grid.to_dict(),
        "n_points": int(sum(t.count for t in tiles.values())),
        "fields": {n: {"dtype": np.dtype(d).str, "shape": list(t)} for n, (d, t) in fields.items()},
        "class_names": {
            f: {str(c): label for c, label in names.items()} for f, names in class_names.items()
        },
        "sources": sources,
        "tiles": {tid: info.to_dict() for tid, info in tiles.items()},
        **(extra or {}),
    }
    if lod is not None:
        attrs[LOD_KEY] = {**lod, "tiles": {t: e for t, e in lod["tiles"].items() if t in tiles}}
    group = zarr.open_group(root, mode="a", zarr_format=3)
    group.attrs.update(attrs)
    return TileStore(root)


def _prepare_dir(store_dir: Path) -> None:
    """An empty directory for a new store; refuses to overwrite anything but a store."""
    if store_dir.exists() and any(store_dir.iterdir()):
        try:
            TileStore(store_dir)
        except ProjectError:
            raise ScanWriteError(
                store_dir, "the folder exists and is not a tile store; choose another."
            ) from None
        shutil.rmtree(store_dir)
    if not store_dir.parent.is_dir():
        raise ScanWriteError(store_dir, f"the folder {store_dir.parent} does not exist.")
    store_dir.mkdir(exist_ok=True)
    _zarr().open_group(store_dir, mode="w", zarr_format=3)
    (store_dir / "tiles").mkdir()


def _field_spec(fields: dict[str, np.ndarray]) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
    return {n: (np.asarray(v).dtype, tuple(np.asarray(v).shape[1:])) for n, v in fields.items()}


def _bin_and_append(appender, grid, points, ids, values) -> None:
    flat = grid.flat_index(points)
    order = np.argsort(flat, kind="stable")
    sorted_flat = flat[order]
    starts = np.flatnonzero(np.r_[True, sorted_flat[1:] != sorted_flat[:-1]])
    stops = np.r_[starts[1:], len(order)]
    for a, b in zip(starts, stops, strict=True):
        index = order[a:b]
        appender.append(
            grid.tile_id_of_flat(int(sorted_flat[a])),
            points[index],
            ids[index],
            {k: v[index] for k, v in values.items()},
        )


def store_from_cloud(
    cloud: PointCloud,
    store_dir: str | Path,
    tile_size: float = 50.0,
    *,
    grid: TileGrid | None = None,
    progress: ProgressCallback | None = None,
) -> TileStore:
    """Write an in-memory layer as a tile store (a loaded layer made a tiled project).

    ``point_id`` is the point's index in ``cloud``; ``grid`` defaults to
    ``tile_size`` tiles over the cloud's bounds.
    """
    store_dir = Path(store_dir)
    if len(cloud) == 0:
        raise ScanWriteError(store_dir, f"layer '{cloud.name}' has no points.")
    lo, hi = cloud.bounds()
    grid = grid or TileGrid.for_bounds(lo, hi, tile_size)
    _prepare_dir(store_dir)
    fields = dict(cloud.fields)
    appender = _TileAppender(store_dir, _field_spec(fields))
    step = 2_000_000
    for start in range(0, len(cloud), step):
        stop = min(start + step, len(cloud))
        _bin_and_append(
            appender,
            grid,
            cloud.points[start:stop],
            np.arange(start, stop, dtype=np.uint64),
            {k: np.asarray(v)[start:stop] for k, v in fields.items()},
        )
        report(progress, stop / len(cloud), "Writing tiles")
    return _write_root(
        store_dir,
        shift=cloud.shift,
        grid=grid,
        fields=_field_spec(fields),
        tiles=appender.infos(),
        class_names=cloud.class_names,
        sources=[str(cloud.source)] if cloud.source else [],
        name=cloud.name or store_dir.stem,
        lod=appender.lod_index(),
    )


class StoreWriter:
    """Writes the tiles of a derived store (an operation's output) from Dask workers.

    The client creates it (:meth:`create`), each task writes its own tile
    (:meth:`write_tile`, independent directories, no locking needed) and the
    client then writes the index (:meth:`finish`). Assumes a file system
    shared by client and workers (true for a LocalCluster; on a real cluster
    use a shared mount).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @classmethod
    def create(cls, path: str | Path) -> StoreWriter:
        _prepare_dir(Path(path))
        return cls(path)

    def write_tile(self, tile_id: TileId, cloud: PointCloud, point_id: np.ndarray) -> dict:
        """Write one tile in LOD order; returns what :meth:`finish` needs (count, bounds,
        field specs, LOD entry).

        The order depends only on the points and their ids, so a tile that keeps
        its source tile's points keeps its source's row order.
        """
        count = len(cloud)
        ids = np.asarray(point_id, dtype=np.uint64)
        lod = tile_lod_order(cloud.points, ids)
        columns = {"points": cloud.points, POINT_ID: ids}
        columns.update({k: np.asarray(v) for k, v in cloud.fields.items()})
        _write_tile_arrays(self.path, tile_id, columns, count, order=lod.order)
        info = None
        if count:
            lo, hi = cloud.bounds()
            info = TileInfo(tile_id, count, lo, hi)
        return {
            "info": info,
            "fields": _field_spec(cloud.fields),
            "class_names": cloud.class_names,
            "lod": lod_entry(lod),
        }

    def finish(self, written: dict[TileId, dict], like: TileStore, name: str) -> TileStore:
        """Write the index of the derived store (``like``: the store it was derived from).

        Tiles of ``like`` stored before LOD order existed (no ``lod`` entry) are
        in point-id order; their derived tiles are rewritten in that order (a
        second write of those tiles) and get no LOD entry, so that the two stores
        stay aligned row for row. Rebuilding the LOD of both aligns them again.
        """
        tiles = {tid: w["info"] for tid, w in written.items() if w["info"] is not None}
        fields: dict = {}
        class_names: dict = dict(like.class_names)
        for w in written.values():
            fields.update(w["fields"])
            class_names.update(w["class_names"])
        if not fields:
            fields = {n: (np.dtype(s["dtype"]), tuple(s["shape"])) for n, s in like.fields.items()}
        order = sorted(tiles, key=lambda t: tuple(int(v) for v in t.split("_"))[::-1])
        # A source tile stored before LOD order existed is in point-id order; its
        # derived tile is put in the same order, so the two stay aligned row for row.
        legacy = [t for t in order if t in like.tiles and t not in _lod_tiles(like)]
        entries = {t: w["lod"] for t, w in written.items() if "lod" in w and t not in legacy}
        store = _write_root(
            self.path,
            shift=like.shift,
            grid=like.grid,
            fields=fields,
            tiles={tid: tiles[tid] for tid in order},
            class_names=class_names,
            sources=like.sources,
            name=name,
            lod=lod_index(entries) if entries or not legacy else None,
        )
        for tile_id in legacy:
            reorder_tile(store, tile_id, lambda _points, ids: np.argsort(ids, kind="stable"))
        return store


def _lod_tiles(store: TileStore) -> dict:
    """The tiles of ``store`` whose rows are in LOD order, by its index (any entry counts)."""
    lod = store.meta.get(LOD_KEY)
    if not isinstance(lod, dict):
        return {} if lod is None else dict.fromkeys(store.tiles, None)
    tiles = lod.get("tiles")
    return tiles if isinstance(tiles, dict) else dict.fromkeys(store.tiles, None)


def reorder_tile(
    store: TileStore,
    tile_id: TileId,
    arrange: Callable[[np.ndarray, np.ndarray], np.ndarray],
) -> bool:
    """Rewrite one tile's arrays in a new row order, atomically for the tile.

    ``arrange(points, point_id)`` gives the permutation (raw stored arrays). The
    new group is written beside the tile and swapped in by two renames; a swap
    interrupted between them is completed by the next call for that tile.
    Returns False (nothing written) when the permutation is the identity.
    Memory: one tile.
    """
    tiles = store.path / "tiles"
    current, fresh, old = tiles / tile_id, tiles / f"{tile_id}.new", tiles / f"{tile_id}.old"
    if old.exists():
        if current.exists():
            shutil.rmtree(old)
        else:
            old.rename(current)  # the previous swap stopped half-way: the old tile is whole
    if fresh.exists():
        shutil.rmtree(fresh)
    group = store._tile_group(tile_id)
    points = store._column(group, tile_id, "points", (3,), "f")
    ids = store._column(group, tile_id, POINT_ID, (), "iu")
    order = np.asarray(arrange(points, ids), dtype=np.int64)
    if np.array_equal(order, np.arange(len(order))):
        return False
    columns: dict = {"points": points, POINT_ID: ids}
    del points, ids
    for name, spec in store.fields.items():
        if name in group:
            tail = tuple(spec["shape"])
            columns[name] = lambda name=name, tail=tail: store._column(
                group, tile_id, name, tail, "biuf"
            )
    _write_tile_arrays(store.path, tile_id, columns, len(order), order=order, folder=fresh.name)
    current.rename(old)
    fresh.rename(current)
    shutil.rmtree(old, ignore_errors=True)
    return True


# --------------------------------------------------------------------------------------
# import
# --------------------------------------------------------------------------------------
def _laz_backend():
    return backend()


def _open_las(path: Path):
    import laspy

    # The checks read_scan makes (counts against the file size, finite non-zero
    # scales and offsets) before laspy trusts the header.
    try:
        check_las_header(path)
    except ScanReadError as exc:
        raise ScanReadError(path, f"the file is truncated or corrupt: {exc.problem}") from None
    try:
        return laspy.open(path, laz_backend=_laz_backend())
    except Exception as exc:  # noqa: BLE001 - laspy's errors for a bad header
        raise ScanReadError(path, f"not a readable LAS/LAZ file ({exc}).") from exc


def _las_fields(point_format) -> tuple[list[str], bool]:
    """Dimension names imported (as read_las does) and whether colour is present."""
    skip = {"X", "Y", "Z", "red", "green", "blue"}
    names = [d for d in point_format.dimension_names if d not in skip]
    return names, "red" in point_format.dimension_names


def _las_chunk_fields(chunk, names, has_rgb, count) -> dict[str, np.ndarray]:
    values: dict[str, np.ndarray] = {}
    if has_rgb:
        values[RGB] = np.column_stack(
            [np.asarray(chunk[c][:count], dtype=np.uint16) for c in ("red", "green", "blue")]
        )
    for name in names:
        array = np.asarray(chunk[name])[:count]
        values[name] = array.astype(np.float32) if name == INTENSITY else array.copy()
    for group in (("nx", "ny", "nz"), ("normals_0", "normals_1", "normals_2")):
        if all(n in values for n in group) and NORMALS not in values:
            values[NORMALS] = np.column_stack([values.pop(n) for n in group]).astype(np.float64)
    return values


def _e57_scan_chunks(path: Path, chunk_points: int, cancel):
    """Yield (global xyz, fields) chunks of every scan of an E57 file, pose applied."""
    import pye57
    from pye57 import libe57

    e57 = pye57.E57(str(path))
    try:
        for index in range(e57.scan_count):
            header = e57.get_header(index)
            count = int(header.point_count)
            present = [f for f in header.point_fields if f in _FIELD_TYPES]
            size = max(1, min(chunk_points, count))
            data = {n: np.empty(size, dtype=_FIELD_TYPES[n]) for n in present}
            buffers = libe57.VectorSourceDestBuffer()
            for name, array in data.items():
                buffers.append(
                    libe57.SourceDestBuffer(e57.image_file, name, array, size, True, True)
                )
            rotation = translation = None
            if header.has_pose():
                rotation = quaternion_matrix(*np.asarray(header.rotation, dtype=np.float64))
                translation = np.asarray(header.translation, dtype=np.float64)
            colour_top = 255.0
            if header.node.isDefined("colorLimits"):
                try:
                    colour_top = float(header.node["colorLimits"]["colorRedMaximum"].value())
                except Exception:  # noqa: BLE001 - optional metadata
                    colour_top = 255.0
            if not count:
                continue
            reader = header.points.reader(buffers)
            try:
                while True:
                    check_cancel(cancel)
                    n = reader.read()
                    if n <= 0:
                        break
                    chunk = {k: v[:n].copy() for k, v in data.items()}
                    yield _e57_chunk(chunk, rotation, translation, colour_top, _FIELD_NAMES, index)
            finally:
                reader.close()
    finally:
        e57.close()


def _e57_chunk(data, rotation, translation, colour_top, field_names, scan_index):
    if all(f"cartesian{a}" in data for a in "XYZ"):
        xyz = np.column_stack([data[f"cartesian{a}"] for a in "XYZ"])
        state = data.get("cartesianInvalidState")
    else:
        xyz = spherical_to_cartesian(
            *(data[f"spherical{a}"] for a in ("Range", "Azimuth", "Elevation"))
        )
        state = data.get("sphericalInvalidState")
    fields: dict[str, np.ndarray] = {}
    if "intensity" in data:
        fields[INTENSITY] = data["intensity"].astype(np.float32)
    if all(c in data for c in ("colorRed", "colorGreen", "colorBlue")):
        colours = np.column_stack([data[c] for c in ("colorRed", "colorGreen", "colorBlue")])
        if colour_top > 255:
            colours = np.rint(colours.astype(np.float64) * (255.0 / colour_top))
        fields[RGB] = np.clip(colours, 0, 255).astype(np.uint8)
    for name, field_name in field_names.items():
        if name in data:
            values = data[name]
            fields[field_name] = values.astype(np.int32) if values.dtype.kind == "i" else values
    fields["scan_index"] = np.full(len(xyz), scan_index, dtype=np.int32)
    if state is not None:
        keep = state == 0
        xyz = xyz[keep]
        fields = {k: v[keep] for k, v in fields.items()}
    if rotation is not None:
        xyz = xyz @ rotation.T + translation
    return xyz, fields


def _e57_bounds(path: Path, chunk_points: int, cancel) -> tuple[np.ndarray, np.ndarray, int, dict]:
    """Bounds, point count and field spec of an E57 file by one streaming pass."""
    lo, hi, count, spec = np.full(3, np.inf), np.full(3, -np.inf), 0, None
    for xyz, fields in _e57_scan_chunks(path, chunk_points, cancel):
        if len(xyz):
            lo = np.minimum(lo, xyz.min(axis=0))
            hi = np.maximum(hi, xyz.max(axis=0))
        count += len(xyz)
        if spec is None:
            spec = _field_spec(fields)
    return lo, hi, count, spec or {}


def import_scans(
    paths: Sequence[str | Path],
    store_dir: str | Path,
    params: ImportParams = ImportParams(),
    *,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
) -> ImportResult:
    """Import LAS/LAZ/E57 files into a tile store, streaming chunk by chunk.

    The files become one campaign in a common local frame (the shift is
    chosen from all the headers, as :func:`~processing.io.read_scan` does for
    one file), so a single LAS/LAZ file imports to exactly the coordinates
    ``read_scan`` gives. Fields are those of the first file; a later file
    lacking one gets zeros (and the import result lists it in no error: a
    campaign's files normally share a point format). Memory: about
    ``chunk_points`` decoded points, whatever the file sizes.

    Parameters
    ----------
    paths
        One or more ``.las``, ``.laz`` or ``.e57`` files.
    store_dir
        The new store's directory (must not exist, be empty, or be a store:
        an existing store is replaced).
    params
        Tile size and chunk size.
    progress, cancel
        Progress (over all points) and cancel (between chunks). A cancelled
        import removes the partial store.

    Returns
    -------
    ImportResult
        The opened store and counts.

    Raises
    ------
    ScanReadError
        Unreadable, empty or unsupported files.
    """
    start_time = time.perf_counter()
    files = [Path(p) for p in paths]
    if not files:
        raise InvalidParameterError("Import needs at least one file.")
    store_dir = Path(store_dir)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    total = 0
    field_spec: dict | None = None
    las_names: list[str] = []
    has_rgb = False
    class_names: dict = {}

    for path in files:
        if not path.is_file():
            raise ScanReadError(path, "the file does not exist.")
        register_input(path)  # no output of this command or session may replace it
        suffix = path.suffix.lower()
        if suffix in (".las", ".laz"):
            with _open_las(path) as reader:
                header = reader.header
                count = int(header.point_count)
                if count == 0:
                    raise ScanReadError(path, "the file contains no points.")
                mins = np.asarray(header.mins, dtype=np.float64)
                maxs = np.asarray(header.maxs, dtype=np.float64)
                if not (np.all(np.isfinite(mins)) and np.all(np.isfinite(maxs))):
                    # The tile grid is laid out from these before any point is read.
                    raise ScanReadError(
                        path, "the header's bounds are not finite numbers (damaged header)."
                    )
                if field_spec is None:
                    las_names, has_rgb = _las_fields(header.point_format)
                    probe = _next_chunk(reader.chunk_iterator(1), path)
                    if probe is None:
                        raise ScanReadError(path, "the file contains no points.")
                    field_spec = _field_spec(_las_chunk_fields(probe, las_names, has_rgb, 1))
                    if CLASSIFICATION in field_spec:
                        class_names[CLASSIFICATION] = dict(ASPRS_CLASS_NAMES)
                    for name, names in _stored_class_names(header).items():
                        class_names[name] = {**class_names.get(name, {}), **names}
            lo, hi, total = np.minimum(lo, mins), np.maximum(hi, maxs), total + count
        elif suffix == ".e57":
            try:
                e_lo, e_hi, count, spec = _e57_bounds(path, params.chunk_points, cancel)
            except (OperationCancelled, ScanReadError):
                raise
            except Exception as exc:  # noqa: BLE001 - libE57 errors
                raise ScanReadError(path, f"not a readable E57 file ({exc}).") from exc
            if count == 0:
                raise ScanReadError(path, "the E57 file contains no points.")
            field_spec = field_spec if field_spec is not None else spec
            lo, hi, total = np.minimum(lo, e_lo), np.maximum(hi, e_hi), total + count
        else:
            raise ScanReadError(
                path, f"cannot import '{path.suffix}' files as tiles; use LAS, LAZ or E57."
            )
    shift = choose_shift(lo, hi, None)
    grid = TileGrid.for_bounds(lo - shift, hi - shift, params.tile_size)
    _prepare_dir(store_dir)
    appender = _TileAppender(store_dir, field_spec or {})
    nonzero = dict.fromkeys(field_spec or {}, False)
    rgb_max = 0
    done = 0
    try:
        for path in files:
            if path.suffix.lower() in (".las", ".laz"):
                chunks = _las_chunks(path, shift, las_names, has_rgb, params.chunk_points)
            else:
                chunks = (
                    (xyz - shift, fields)
                    for xyz, fields in _e57_scan_chunks(path, params.chunk_points, cancel)
                )
            for points, values in chunks:
                check_cancel(cancel)
                values = _conform(values, field_spec or {}, len(points))
                for name, array in values.items():
                    if not nonzero[name] and array.any():
                        nonzero[name] = True
                if RGB in values and values[RGB].dtype == np.uint16 and len(points):
                    rgb_max = max(rgb_max, int(values[RGB].max()))
                ids = np.arange(done, done + len(points), dtype=np.uint64)
                _bin_and_append(appender, grid, points, ids, values)
                done += len(points)
                report(progress, 0.8 * done / max(total, 1), f"Importing {path.name}")
    except OperationCancelled:
        shutil.rmtree(store_dir, ignore_errors=True)
        raise
    except ScanReadError:
        shutil.rmtree(store_dir, ignore_errors=True)
        raise
    except Exception as exc:  # noqa: BLE001 - decoding errors of laspy / lazrs
        shutil.rmtree(store_dir, ignore_errors=True)
        raise ScanReadError(path, f"the point data is truncated or corrupt ({exc}).") from exc
    try:
        appender.close(sub_progress(progress, 0.8, 1.0))
    except BaseException:
        shutil.rmtree(store_dir, ignore_errors=True)
        raise
    # As read_las: an all-zero standard dimension says nothing and is dropped;
    # intensity and extra dimensions are kept.
    kept = {
        name: spec
        for name, spec in (field_spec or {}).items()
        if nonzero[name] or name in (INTENSITY, RGB, NORMALS) or name not in _LAS_STANDARD
    }
    store = _write_root(
        store_dir,
        shift=shift,
        grid=grid,
        fields=kept,
        tiles=appender.infos(),
        class_names={k: v for k, v in class_names.items() if k in kept},
        sources=[str(p) for p in files],
        name=files[0].stem if len(files) == 1 else f"{files[0].stem} (+{len(files) - 1})",
        extra={_RGB16: bool(rgb_max > 255)},
        lod=appender.lod_index(),
    )
    report(progress, 1.0, f"Imported {done:,} points into {len(store.tiles)} tiles")
    return ImportResult(
        store=store,
        n_points=done,
        n_tiles=len(store.tiles),
        seconds=time.perf_counter() - start_time,
        sources=[str(p) for p in files],
    )


#: LAS standard dimensions (dropped when all zero, as read_las does).
_LAS_STANDARD = {
    "intensity", "return_number", "number_of_returns", "scan_direction_flag",
    "edge_of_flight_line", "classification", "synthetic", "key_point", "withheld",
    "overlap", "scanner_channel", "user_data", "scan_angle_rank", "scan_angle",
    "point_source_id", "gps_time", "nir", "classification_flags",
}  # fmt: skip


def _conform(values: dict, spec: dict, n: int) -> dict[str, np.ndarray]:
    """The chunk's fields as the store's: missing ones zero-filled, extra ones dropped."""
    out = {}
    for name, (dtype, tail) in spec.items():
        array = values.get(name)
        if array is None or array.shape[1:] != tail:
            out[name] = np.zeros((n, *tail), dtype=dtype)
        else:
            out[name] = array.astype(dtype, copy=False)
    return out


def _next_chunk(chunks, path: Path):
    """The next chunk of a LAS/LAZ chunk iterator, None at the end; decoding errors named."""
    try:
        return next(chunks, None)
    except Exception as exc:  # noqa: BLE001 - lazrs / laspy decoding errors
        raise ScanReadError(
            path, f"the point data is truncated or corrupt ({type(exc).__name__}: {exc})."
        ) from None


def _las_chunks(path: Path, shift, names, has_rgb, chunk_points):
    """(local points, fields) per chunk, coordinates as read_las computes them."""
    with _open_las(path) as reader:
        header = reader.header
        scales = np.asarray(header.scales, dtype=np.float64)
        base = np.asarray(header.offsets, dtype=np.float64) - shift
        n_points = int(header.point_count)
        done = 0
        chunks = reader.chunk_iterator(chunk_points)
        while (chunk := _next_chunk(chunks, path)) is not None:
            count = min(len(chunk), n_points - done)
            if count <= 0:
                break
            points = np.empty((count, 3), dtype=np.float64)
            for axis, raw in enumerate(("X", "Y", "Z")):
                np.multiply(chunk[raw][:count], scales[axis], out=points[:, axis])
                points[:, axis] += base[axis]
            yield points, _las_chunk_fields(chunk, names, has_rgb, count)
            done += count
        if done < n_points:
            raise ScanReadError(
                path, f"the file is truncated: the header declares {n_points} points, {done} read."
            )


# --------------------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------------------
def export_las(
    store: TileStore,
    path: str | Path,
    *,
    label_field: str | None = None,
    transform: np.ndarray | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelFlag | None = None,
) -> Path:
    """Write a store to one LAS/LAZ file (by suffix), tile by tile.

    Same encoding as :func:`~processing.io.write_scan` for LAS: 1 mm scales,
    whole-unit offsets below the minimum, ``classification`` from
    ``label_field`` (or the ``classification`` field), colour in 16 bits,
    other numeric fields as extra bytes. Memory: one tile. The file is
    written atomically. ``transform`` (4 x 4, global coordinates, e.g. a
    registration's) moves every point on the way out; the store is unchanged.
    """
    import laspy

    target = Path(path)
    if target.suffix.lower() not in (".las", ".laz"):
        raise ScanWriteError(target, "a tile store exports to .las or .laz.")
    # Refused before any tile is read; atomic_output checks again when it opens the file.
    check_output_path(target)
    if store.n_points == 0:
        raise ScanWriteError(target, f"the store {store.path} has no points.")
    label = label_field or (CLASSIFICATION if CLASSIFICATION in store.fields else None)
    if label is not None and label not in store.fields:
        raise ScanWriteError(target, f"the store has no field '{label}'.")
    has_rgb = RGB in store.fields
    first = store.read_tile(store.tile_ids[0])
    sample = first.select(np.arange(1))
    rest = {k: v for k, v in sample.fields.items() if k not in (label, RGB)}
    columns = columns_for_export(sample.replace(fields=rest))
    label_max = 0
    if label is not None:
        for tid in store.tile_ids:
            values = store.read_arrays(tid, [label])[1][label]
            if values.size:
                label_max = max(label_max, int(values.max()))
                if values.min() < 0 or label_max > 255:
                    raise ScanWriteError(target, "class codes must be 0-255 for LAS.")
    intensity_stretch = _intensity_stretch(store) if INTENSITY in store.fields else None
    wide = label_max > 31
    point_format, version = (
        ((7 if has_rgb else 6), "1.4") if wide else ((3 if has_rgb else 1), "1.2")
    )
    header = laspy.LasHeader(point_format=point_format, version=version)
    lo, hi = store.global_bounds()
    # In the store's local frame (same shift): local' = R local + (R shift + t - shift).
    local_move = None
    if transform is not None:
        matrix = np.asarray(transform, dtype=np.float64)
        if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
            raise ScanWriteError(
                target, f"the transform must be a finite 4 x 4 matrix, got {matrix.shape}."
            )
        rotation, translation = matrix[:3, :3], matrix[:3, 3]
        local_move = (rotation, rotation @ store.shift + translation - store.shift)
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        moved = corners @ rotation.T + translation
        lo, hi = moved.min(axis=0), moved.max(axis=0)
    offsets = np.floor(lo)
    scale = DEFAULT_SCALE
    while np.any((hi - offsets) / scale >= 2**31 - 1):
        scale *= 10.0
    header.scales = np.full(3, scale)
    header.offsets = offsets
    standard = set(header.point_format.dimension_names)
    extra = []
    column_names = {}
    for name, values in columns:
        if (
            name in standard
            and name in _STANDARD_TYPES
            and values.dtype.kind in "iub"
            or name in standard
            and name == INTENSITY
        ):
            column_names[name] = name
        elif values.dtype.kind in "iuf":
            target_name = (f"{name}_value" if name in standard else name)[:32]
            extra.append(laspy.ExtraBytesParams(name=target_name, type=values.dtype))
            column_names[name] = target_name
    if extra:
        header.add_extra_dims(extra)
    local_offset = offsets - store.shift
    compress = target.suffix.lower() == ".laz"
    with atomic_output(target) as tmp, laspy.open(
        tmp, mode="w", header=header, do_compress=compress,
        laz_backend=_laz_backend() if compress else None,
    ) as writer:  # fmt: skip
        for done, tid in enumerate(store.tile_ids, start=1):
            check_cancel(cancel)
            cloud = store.read_tile(tid)
            if local_move is not None:
                cloud = cloud.with_points(cloud.points @ local_move[0].T + local_move[1])
            record = laspy.ScaleAwarePointRecord.zeros(len(cloud), header=header)
            for axis, raw in enumerate(("X", "Y", "Z")):
                record[raw] = np.rint((cloud.points[:, axis] - local_offset[axis]) / scale).astype(
                    np.int32
                )
            if label is not None:
                record["classification"] = cloud.fields[label].astype(np.uint8)
            if has_rgb:
                rgb = colours_to_uint8(cloud.fields[RGB]).astype(np.uint16) * 257
                record["red"], record["green"], record["blue"] = rgb.T
            rest = {k: v for k, v in cloud.fields.items() if k not in (label, RGB)}
            for name, values in columns_for_export(cloud.replace(fields=rest)):
                if name not in column_names:
                    continue
                out = column_names[name]
                if out == INTENSITY:
                    record[out] = _intensity_values(values, intensity_stretch)
                elif out in _STANDARD_TYPES and out in standard:
                    record[out] = values.astype(_STANDARD_TYPES[out])
                else:
                    record[out] = values
            writer.write_points(record)
            report(progress, done / len(store.tile_ids), f"Writing {target.name}")
    return target


def _intensity_stretch(store: TileStore) -> tuple[float, float] | None:
    """None when every intensity is a whole 0..65535 number, else the store's (lo, hi).

    write_las stretches fractional or out-of-range intensities over the full
    16-bit range using the whole cloud's extremes; a tiled export must decide
    once for the whole store, not per tile, to write the same file.
    """
    lo, hi, plain = np.inf, -np.inf, True
    for tid in store.tile_ids:
        values = np.nan_to_num(store.read_arrays(tid, [INTENSITY])[1][INTENSITY].astype(np.float64))
        if not values.size:
            continue
        lo, hi = min(lo, float(values.min())), max(hi, float(values.max()))
        plain = plain and bool(is_integral(values))
    if plain and lo >= 0 and hi <= 65535:
        return None
    return lo, hi


def _intensity_values(values: np.ndarray, stretch: tuple[float, float] | None) -> np.ndarray:
    values = np.nan_to_num(np.asarray(values, dtype=np.float64))
    if stretch is None:
        return values.astype(np.uint16)
    lo, hi = stretch
    scale = 65535.0 / (hi - lo) if hi > lo else 0.0
    return np.rint((values - lo) * scale).astype(np.uint16)

"""The nodes read so far, kept under a memory budget, least recently used out first.

A view asks for a :class:`~processing.lodstream.select.NodeSelection` every time
the camera moves; most of its nodes were read a moment ago. :class:`NodeCache`
keeps each node's first rows (points and the fields asked for), reads only what
is missing — the rows beyond a cached prefix, a field asked for the first time —
in one grouped call to the source, and then drops the least recently used nodes
outside the selection until its bytes fit the budget. The nodes of the
selection just fetched are never dropped, so a budget smaller than one
selection is exceeded rather than thrashing.

Methods may be called from any thread: a lock guards the table, and fetches run
one at a time, so the GUI thread's :meth:`NodeCache.cached` never waits for
I/O, only for a table update.

Examples
--------
>>> import numpy as np
>>> from processing.lodstream.nodes import LodNodes, MemorySource
>>> nodes = LodNodes(lo=np.zeros((1, 3)), hi=np.ones((1, 3)), count=[4], spacing=[1.0],
...                  parent=[-1])
>>> source = MemorySource(nodes, np.random.default_rng(0).random((4, 3)), np.arange(4),
...                       np.array([0, 4]))
>>> cache = NodeCache(source)
>>> from processing.lodstream.select import NodeSelection
>>> [len(part) for part in cache.fetch(NodeSelection(((0, 3),), 3, 0.0))]
[3]
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from processing.errors import InvalidParameterError, ScanReadError
from processing.lodstream.nodes import NodeData, NodeRequest, NodeSource
from processing.lodstream.select import NodeSelection
from processing.progress import CancelFlag, check_cancel

#: Default memory budget of the cache: 1 GiB (~50M points with one scalar field).
DEFAULT_CACHE_BYTES = 1 << 30
#: Most rows asked of the source in one call: cancellation is checked between
#: calls, so a fetch of a still-camera budget stops within about one such read.
READ_ROWS = 1 << 21


@dataclass(frozen=True, eq=False)
class _Entry:
    """A node's cached first ``rows`` rows; every field covers all of them. Immutable:
    a fetch in progress keeps reading the entry it planned against."""

    points: np.ndarray
    fields: dict[str, np.ndarray]

    @property
    def rows(self) -> int:
        return len(self.points)

    @property
    def nbytes(self) -> int:
        return int(self.points.nbytes + sum(v.nbytes for v in self.fields.values()))

    def data(self, count: int, fields: Sequence[str]) -> NodeData:
        return NodeData(self.points[:count], {name: self.fields[name][:count] for name in fields})


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.asarray(array)
    if array.base is not None:
        # A view (a source slicing one read per tile) would keep its whole buffer
        # alive, unaccounted by the budget: own the rows instead.
        array = array.copy()
    array.flags.writeable = False  # parts handed out are views of the cache
    return array


class NodeCache:
    """Nodes of one source read so far, least recently used out first (thread-safe).

    Parameters
    ----------
    source
        The source read from.
    budget_bytes
        Memory the cached points and fields may take (bytes, >= 0); settable.
    read_rows
        Most rows per call to ``source.read`` (cancellation is checked between calls).
    """

    def __init__(
        self,
        source: NodeSource,
        budget_bytes: int = DEFAULT_CACHE_BYTES,
        *,
        read_rows: int = READ_ROWS,
    ) -> None:
        if int(read_rows) != read_rows or read_rows < 1:
            raise InvalidParameterError(f"The cache's read size must be >= 1 row, got {read_rows}.")
        self.source = source
        self._budget = self._checked_budget(budget_bytes)
        self._read_rows = int(read_rows)
        self._entries: OrderedDict[int, _Entry] = OrderedDict()
        self._nbytes = 0
        self._keep: frozenset[int] = frozenset()
        # Edits a fetch in flight must respect when it commits what it read.
        self._edits = 0
        self._cleared_at = 0
        self._forgotten: dict[str, int] = {}
        self._lock = threading.Lock()  # the table
        self._fetching = threading.Lock()  # one fetch at a time: no node read twice

    @staticmethod
    def _checked_budget(value: int) -> int:
        if int(value) != value or value < 0:
            raise InvalidParameterError(f"The cache budget must be >= 0 bytes, got {value}.")
        return int(value)

    @property
    def budget_bytes(self) -> int:
        """Memory budget in bytes; lowering it evicts at once (the last selection stays)."""
        return self._budget

    @budget_bytes.setter
    def budget_bytes(self, value: int) -> None:
        budget = self._checked_budget(value)
        with self._lock:
            self._budget = budget
            self._evict()

    @property
    def nbytes(self) -> int:
        """Bytes of the cached points and fields."""
        return self._nbytes

    @property
    def n_nodes(self) -> int:
        """Nodes with rows in the cache."""
        return len(self._entries)

    def clear(self) -> None:
        """Forget every node."""
        with self._lock:
            self._entries.clear()
            self._nbytes = 0
            self._edits += 1
            self._cleared_at = self._edits

    def forget_field(self, name: str) -> None:
        """Drop field ``name`` from every node (e.g. a recomputed distance map)."""
        with self._lock:
            self._edits += 1
            self._forgotten[name] = self._edits
            for node, entry in list(self._entries.items()):
                if name in entry.fields:
                    kept = {k: v for k, v in entry.fields.items() if k != name}
                    self._put(node, _Entry(entry.points, kept))

    def cached(self, selection: NodeSelection, fields: Sequence[str] = ()) -> list[NodeData] | None:
        """The selection's rows if all are cached (no I/O), else None."""
        fields = tuple(fields)
        with self._lock:
            parts = []
            for node, count in selection.requests:
                entry = self._entries.get(node)
                if (
                    entry is None
                    or entry.rows < count
                    or not all(f in entry.fields for f in fields)
                ):
                    return None
                parts.append(entry.data(count, fields))
            for node, _ in selection.requests:
                self._entries.move_to_end(node)
            return parts

    def fetch(
        self,
        selection: NodeSelection,
        fields: Sequence[str] = (),
        *,
        cancel: CancelFlag | None = None,
    ) -> list[NodeData]:
        """The selection's rows, one :class:`NodeData` per request, exactly ``count`` rows.

        Reads only what is missing, then evicts least-recently-used nodes outside
        ``selection`` until the cache fits its budget.

        Raises
        ------
        OperationCancelled
            ``cancel`` returned true between two reads (what was read stays cached).
        ScanReadError
            The source could not read a node, or gave a wrong number of rows.
        """
        fields = tuple(dict.fromkeys(fields))
        unknown = [f for f in fields if f not in self.source.fields]
        if unknown:
            raise InvalidParameterError(
                f"{self.source.name} has no field {unknown[0]!r} "
                f"(it has: {', '.join(self.source.fields) or 'none'})."
            )
        with self._fetching:
            check_cancel(cancel)
            with self._lock:
                planned = {node: self._entries.get(node) for node, _ in selection.requests}
                planned_at = self._edits
                self._keep = frozenset(planned)
            reads: list[NodeRequest] = []
            for node, count in selection.requests:
                entry = planned[node]
                if entry is None:
                    reads.append((node, 0, count))
                elif not all(f in entry.fields for f in fields):
                    # Points come with every read anyway: re-read the node whole.
                    reads.append((node, 0, max(count, entry.rows)))
                elif entry.rows < count:
                    reads.append((node, entry.rows, count))
            done: dict[int, _Entry] = {}
            try:
                for batch in self._batches(reads):
                    check_cancel(cancel)
                    parts = self.source.read(batch, fields)
                    built = {}
                    for request, part in zip(batch, parts, strict=True):
                        built[request[0]] = self._extended(
                            planned[request[0]], request, part, fields
                        )
                    with self._lock:
                        self._commit(built, planned_at)
                    done.update(built)
            finally:
                with self._lock:
                    self._evict()
            result = []
            for node, count in selection.requests:
                entry = done[node] if node in done else planned[node]
                result.append(entry.data(count, fields))
            with self._lock:
                for node, _ in selection.requests:
                    if node in self._entries:
                        self._entries.move_to_end(node)
            return result

    def _batches(self, reads: list[NodeRequest]) -> list[list[NodeRequest]]:
        batches: list[list[NodeRequest]] = []
        rows = self._read_rows
        for request in reads:
            size = request[2] - request[1]
            if not batches or rows + size > self._read_rows:
                batches.append([])
                rows = 0
            batches[-1].append(request)
            rows += size
        return batches

    def _extended(
        self, entry: _Entry | None, request: NodeRequest, part: NodeData, fields: tuple[str, ...]
    ) -> _Entry:
        """The entry after ``part`` (rows ``start:stop`` of the node) was read."""
        node, start, stop = request
        if len(part) != stop - start:
            raise ScanReadError(
                self.source.path,
                f"node {node} gave {len(part):,} rows where {stop - start:,} were asked "
                f"(rows {start:,}:{stop:,}).",
            )
        missing = [f for f in fields if f not in part.fields]
        if missing:
            raise ScanReadError(self.source.path, f"node {node} was read without {missing[0]!r}.")
        new_fields = {f: _frozen(part.fields[f]) for f in fields}
        if entry is None or start == 0:
            points = _frozen(np.asarray(part.points, dtype=np.float32))
            if entry is not None and stop == entry.rows:
                # Same rows: keep the fields this read did not ask for.
                new_fields = {**entry.fields, **new_fields}
            return _Entry(points, new_fields)
        # A prefix extension: fields not asked now would not cover the new rows.
        points = np.concatenate([entry.points, np.asarray(part.points, dtype=np.float32)])
        extended = {f: np.concatenate([entry.fields[f], new_fields[f]]) for f in fields}
        return _Entry(_frozen(points), {f: _frozen(v) for f, v in extended.items()})

    def _commit(self, built: dict[int, _Entry], planned_at: int) -> None:
        """Install what a fetch read, unless the cache was cleared since it planned;
        fields forgotten since then are left out (they may be stale). The lock is held."""
        if self._cleared_at > planned_at:
            return
        stale = {name for name, at in self._forgotten.items() if at > planned_at}
        for node, entry in built.items():
            if stale & entry.fields.keys():
                entry = _Entry(
                    entry.points, {k: v for k, v in entry.fields.items() if k not in stale}
                )
            self._put(node, entry)
        self._evict()

    def _put(self, node: int, entry: _Entry) -> None:
        """Install ``entry`` (most recently used); the lock is held."""
        old = self._entries.pop(node, None)
        if old is not None:
            self._nbytes -= old.nbytes
        self._entries[node] = entry
        self._nbytes += entry.nbytes

    def _evict(self) -> None:
        """Drop least-recently-used nodes outside the last selection; the lock is held."""
        if self._nbytes <= self._budget:
            return
        for node in list(self._entries):
            if self._nbytes <= self._budget:
                break
            if node not in self._keep:
                self._nbytes -= self._entries.pop(node).nbytes


def merge(parts: Sequence[NodeData], fields: Sequence[str] = ()) -> NodeData:
    """One :class:`NodeData` of all ``parts`` in order (points and the named fields).

    With no parts, the points are (0, 3) float32 and each field an empty float32 array.
    """
    if not parts:
        return NodeData(
            np.empty((0, 3), dtype=np.float32), {f: np.empty(0, np.float32) for f in fields}
        )
    points = np.concatenate([np.asarray(p.points, dtype=np.float32) for p in parts])
    return NodeData(points, {f: np.concatenate([p.fields[f] for p in parts]) for f in fields})

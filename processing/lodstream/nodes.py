"""The node hierarchy every streamed source describes, and the protocol of a source.

CONTRACT FILE (shared by several modules): the names and signatures below are fixed;
implementations elsewhere code against them.

A source's points are partitioned into *nodes*: each point belongs to exactly one
node (nothing is duplicated). A node has a parent (-1 for roots) whose points are a
coarser sample of the same region; a node's children refine it. Nodes are listed in
topological order (a parent before its children), so one pass over the arrays
visits coarse before fine.

``spacing`` is the typical distance between neighbouring points once a node *and
all its ancestors* are drawn; it is what the selection compares with the size of a
screen pixel.

``prefix_ok`` says whether the first ``n`` rows of a node are a uniform subsample of
the whole node (tile-store nodes are stored in random-priority order, so a budget
may take part of a node); when False (COPC) a node is read whole or not at all.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from processing.errors import InvalidParameterError


@dataclass(frozen=True, eq=False)
class LodNodes:
    """The node table of a source (K nodes).

    Parameters
    ----------
    lo, hi
        (K, 3) float64 bounding boxes of the nodes, local frame of the source.
    count
        (K,) int64 points of each node (>= 0).
    spacing
        (K,) float64 point spacing once the node and its ancestors are drawn (> 0).
    parent
        (K,) int64 index of the parent node, -1 for a root; ``parent[i] < i``.
    prefix_ok
        A node's first rows are a uniform subsample of it (see the module docstring).
    """

    lo: np.ndarray
    hi: np.ndarray
    count: np.ndarray
    spacing: np.ndarray
    parent: np.ndarray
    prefix_ok: bool = True

    def __post_init__(self) -> None:
        k = len(self.count)
        for name in ("lo", "hi"):
            value = np.asarray(getattr(self, name), dtype=np.float64).reshape(k, 3)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "count", np.asarray(self.count, dtype=np.int64).reshape(k))
        object.__setattr__(self, "spacing", np.asarray(self.spacing, dtype=np.float64).reshape(k))
        parent = np.asarray(self.parent, dtype=np.int64).reshape(k)
        object.__setattr__(self, "parent", parent)
        if k and (np.any(parent >= np.arange(k)) or np.any(parent < -1)):
            raise InvalidParameterError("A LOD node's parent must come before it (or be -1).")
        if np.any(self.count < 0) or np.any(~(self.spacing > 0)):
            raise InvalidParameterError("LOD nodes need counts >= 0 and positive spacings.")

    def __len__(self) -> int:
        return len(self.count)

    @property
    def n_points(self) -> int:
        return int(self.count.sum())


@dataclass(frozen=True, eq=False)
class NodeData:
    """Rows of one node as read: float32 local coordinates and the asked fields."""

    points: np.ndarray  # (m, 3) float32, local frame of the source
    fields: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (m, ...)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def nbytes(self) -> int:
        return int(self.points.nbytes + sum(v.nbytes for v in self.fields.values()))


#: A request for rows ``start:stop`` of node ``node``.
NodeRequest = tuple[int, int, int]


@runtime_checkable
class NodeSource(Protocol):
    """What the streamed view and the cache need of a source. Reads may come from
    any thread (implementations open their own handles per thread or lock)."""

    name: str
    path: Path
    shift: np.ndarray  # (3,) float64: global = local + shift
    bounds: tuple[np.ndarray, np.ndarray]  # local (lo, hi) of all points
    nodes: LodNodes
    #: per-point fields :meth:`read` can give: name -> (numpy dtype, trailing shape)
    fields: dict[str, tuple[np.dtype, tuple[int, ...]]]
    class_names: dict[str, dict[int, str]]  # field -> code -> name (may be empty)

    @property
    def n_points(self) -> int: ...

    def read(self, requests: Sequence[NodeRequest], fields: Sequence[str] = ()) -> list[NodeData]:
        """The rows asked for, one :class:`NodeData` per request, in request order.

        Raises :class:`processing.errors.ScanReadError` naming the file and the node
        when the data cannot be read (a damaged chunk, a broken hierarchy entry).
        """
        ...

    def close(self) -> None: ...


@dataclass(frozen=True, eq=False)
class MemorySource:
    """A :class:`NodeSource` over arrays in memory (tests and small layers).

    ``order`` lists the points node after node: node ``i`` is
    ``points[order[offsets[i]:offsets[i + 1]]]``.
    """

    nodes: LodNodes
    points: np.ndarray  # (N, 3) local
    order: np.ndarray  # (N,) int64
    offsets: np.ndarray  # (K + 1,) int64
    values: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (N, ...)
    name: str = "memory"
    path: Path = Path("memory")
    shift: np.ndarray = field(default_factory=lambda: np.zeros(3))
    class_names: dict = field(default_factory=dict)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.points.min(axis=0), self.points.max(axis=0)

    @property
    def fields(self) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
        return {
            k: (np.asarray(v).dtype, tuple(np.asarray(v).shape[1:])) for k, v in self.values.items()
        }

    @property
    def n_points(self) -> int:
        return len(self.points)

    def read(self, requests: Sequence[NodeRequest], fields: Sequence[str] = ()) -> list[NodeData]:
        out = []
        for node, start, stop in requests:
            base = int(self.offsets[node])
            stop = min(int(stop), int(self.offsets[node + 1]) - base)
            rows = self.order[base + int(start) : base + stop]
            out.append(
                NodeData(
                    np.asarray(self.points[rows], dtype=np.float32),
                    {name: np.asarray(self.values[name])[rows] for name in fields},
                )
            )
        return out

    def close(self) -> None:
        return None

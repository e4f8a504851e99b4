"""Which nodes a camera needs, within a point budget (the Potree traversal, vectorised).

Potree (Schütz, "Potree: Rendering Large Point Clouds in Web Browsers", 2016)
walks its octree from the root with a priority queue: a node becomes a
candidate once its parent is drawn, candidates are taken in order of screen
importance, nodes outside the view frustum or whose detail would be finer than
a pixel are skipped, and the walk stops when the next node does not fit the
point budget.

Here a node is *wanted* while its parent's spacing, projected at the node's
nearest point, still exceeds ``pixel_error`` pixels (the node fills gaps that a
user could see), and its *importance* is that projected spacing at the node's
typical distance (its box centre). Walking a priority queue one Python step per
node costs ~1 µs a node, too slow for 100k nodes per frame, so the walk is done
with numpy: importance is made monotone down the tree (a child is never more
important than its parent, which is what the queue enforces anyway: it cannot
take a child before its parent), and then the queue's pop order is simply the
order of decreasing importance among the nodes whose ancestors are all visible
and wanted. A cumulative sum of their counts finds where the budget ends.
Where prefixes of a node are uniform samples (``LodNodes.prefix_ok``), the node
that does not fit gives part of its rows, shared with the nodes exactly as
important as it (a whole level when there is no camera), so no seam appears.

Examples
--------
>>> import numpy as np
>>> from processing.lodstream.nodes import LodNodes
>>> nodes = LodNodes(lo=np.zeros((3, 3)), hi=np.ones((3, 3)), count=[10, 40, 40],
...                  spacing=[1.0, 0.5, 0.5], parent=[-1, 0, 0])
>>> select_nodes(nodes, None, 60).requests  # the two children share what is left
((0, 10), (1, 25), (2, 25))
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass

import numpy as np

from processing.errors import InvalidParameterError
from processing.lod import LodCamera
from processing.lodstream.nodes import LodNodes


@dataclass(frozen=True)
class NodeSelection:
    """The nodes to draw, coarse first.

    Parameters
    ----------
    requests
        ``(node, count)`` pairs: the first ``count`` rows of ``node``
        (``count <= nodes.count[node]``, below it only for ``prefix_ok`` sources).
        A node's parent always comes before it.
    n_points
        Sum of the counts.
    depth
        Mean tree depth of the drawn points (roots are 0; -1 when nothing is drawn),
        for display.
    """

    requests: tuple[tuple[int, int], ...]
    n_points: int
    depth: float

    def __len__(self) -> int:
        return len(self.requests)


@dataclass(frozen=True, eq=False)
class _Tree:
    """What the selection derives once per node table (cached per :class:`LodNodes`)."""

    depth: np.ndarray  # (K,) int64: 0 for roots
    by_depth: tuple[np.ndarray, ...]  # node indices of depth 0, 1, ...
    lo: np.ndarray  # (3, K): one contiguous row per axis, for fast per-axis arithmetic
    hi: np.ndarray  # (3, K)
    centre: np.ndarray  # (3, K)
    radius: np.ndarray  # (K,) half the box diagonal
    parent_spacing: np.ndarray  # (K,) the spacing a node refines (roots: twice their own)
    tiny: float  # a distance below any meaningful one (the camera is inside the box)


_FLOAT32_MAX = float(np.finfo(np.float32).max)
_trees: weakref.WeakKeyDictionary[LodNodes, _Tree] = weakref.WeakKeyDictionary()
_trees_lock = threading.Lock()


def _tree(nodes: LodNodes) -> _Tree:
    with _trees_lock:
        tree = _trees.get(nodes)
    if tree is not None:
        return tree
    parent = nodes.parent
    k = len(nodes)
    depth = np.zeros(k, dtype=np.int64)
    child = np.flatnonzero(parent >= 0)
    # Depth by repeated relaxation: as many passes as the tree is deep (~10-20),
    # each a vectorised gather, instead of one Python step per node.
    for _ in range(k):
        new = depth[parent[child]] + 1
        if np.array_equal(new, depth[child]):
            break
        depth[child] = new
    order = np.argsort(depth, kind="stable")
    bounds = np.searchsorted(depth[order], np.arange(int(depth.max(initial=0)) + 2))
    by_depth = tuple(order[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True))
    parent_spacing = 2.0 * nodes.spacing
    parent_spacing[child] = nodes.spacing[parent[child]]
    extent = float(np.max(nodes.hi - nodes.lo, initial=0.0)) if k else 0.0
    span = float(np.max(np.abs(nodes.hi), initial=1.0)) if k else 1.0
    tree = _Tree(
        depth=depth,
        by_depth=by_depth,
        lo=np.ascontiguousarray(nodes.lo.T),
        hi=np.ascontiguousarray(nodes.hi.T),
        centre=np.ascontiguousarray(0.5 * (nodes.lo + nodes.hi).T),
        radius=0.5 * np.linalg.norm(nodes.hi - nodes.lo, axis=1),
        parent_spacing=parent_spacing,
        tiny=max(extent, span, 1e-300) * 1e-9,
    )
    with _trees_lock:
        _trees[nodes] = tree
    return tree


def boxes_in_frustum(lo: np.ndarray, hi: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """(K,) bool: the boxes ``lo..hi`` not wholly behind any of the inward ``planes``.

    A box is outside when even its corner farthest along a plane's inward normal
    is behind that plane (conservative: a box near a frustum edge may be kept).
    """
    return _in_frustum(np.ascontiguousarray(lo.T), np.ascontiguousarray(hi.T), planes)


def _in_frustum(lo: np.ndarray, hi: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """:func:`boxes_in_frustum` of (3, K) corner rows."""
    inside = np.ones(lo.shape[1], dtype=bool)
    for plane in np.asarray(planes, dtype=np.float64).reshape(-1, 4):
        far = np.full(lo.shape[1], plane[3])
        for axis in range(3):
            normal = plane[axis]
            if normal:
                far += (hi[axis] if normal > 0 else lo[axis]) * normal
        inside &= far >= 0
    return inside


def screen_priority(
    nodes: LodNodes, camera: LodCamera | None, *, pixel_error: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Each node's own eligibility and importance, before the tree is considered.

    Parameters
    ----------
    nodes
        The node table.
    camera
        The view (None: every node wanted, importance = the spacing it refines,
        so refinement goes level by level).
    pixel_error
        Screen gap (pixels, > 0) below which finer detail is not wanted.

    Returns
    -------
    wanted
        (K,) bool: inside the frustum, and a root or refining a spacing that
        projects to more than ``pixel_error`` pixels at the node's nearest point.
    importance
        (K,) float64: the refined spacing in pixels at the node's centre (with
        a camera) or in scene units (without), larger first.
    """
    tree = _tree(nodes)
    if camera is None:
        return np.ones(len(nodes), dtype=bool), tree.parent_spacing.copy()
    x, y, z = camera.position
    nearest = np.sqrt(_box_gap(tree, 0, x) + _box_gap(tree, 1, y) + _box_gap(tree, 2, z))
    pixels_near = tree.parent_spacing / (np.maximum(nearest, tree.tiny) * camera.pixel_angle)
    wanted = (pixels_near > pixel_error) | (nodes.parent < 0)
    if camera.planes is not None and len(camera.planes):
        wanted &= _in_frustum(tree.lo, tree.hi, camera.planes)
    # The centre distance ranks a node by where most of its points are; the floor
    # (half its radius) keeps the node holding the camera from outranking all others
    # by orders of magnitude, which would spend the budget on its leaves first.
    dx, dy, dz = tree.centre[0] - x, tree.centre[1] - y, tree.centre[2] - z
    typical = np.maximum(np.sqrt(dx * dx + dy * dy + dz * dz), 0.5 * tree.radius)
    importance = tree.parent_spacing / (np.maximum(typical, tree.tiny) * camera.pixel_angle)
    return wanted, importance


def _box_gap(tree: _Tree, axis: int, value: float) -> np.ndarray:
    """Squared distance along ``axis`` from ``value`` to each box (0 inside)."""
    gap = np.maximum(tree.lo[axis] - value, 0.0)
    gap += np.maximum(value - tree.hi[axis], 0.0)
    return gap * gap


def select_nodes(
    nodes: LodNodes,
    camera: LodCamera | None,
    budget: int,
    *,
    pixel_error: float = 1.0,
) -> NodeSelection:
    """The nodes to draw for ``camera``: at most ``budget`` points, coarse and near first.

    Parameters
    ----------
    nodes
        The source's node table.
    camera
        Where the view is (local frame of the source). None: everything visible,
        the same refinement everywhere (level by level).
    budget
        Most points drawn (>= 0).
    pixel_error
        Screen size (pixels, > 0) of the finest gap worth filling.

    Returns
    -------
    NodeSelection
        The requests in the order a priority-queue walk from the roots would take
        them. The walk stops at the first node that does not fit the budget;
        when ``nodes.prefix_ok`` that node (and nodes of exactly equal importance,
        so a uniform refinement stays uniform) give part of their rows to fill it.

    Raises
    ------
    InvalidParameterError
        A negative or fractional budget, or a pixel error that is not positive.
    """
    if int(budget) != budget or budget < 0:
        raise InvalidParameterError(f"The point budget must be a whole number >= 0, got {budget}.")
    if not (np.isfinite(pixel_error) and pixel_error > 0):
        raise InvalidParameterError(f"The pixel error must be positive, got {pixel_error}.")
    budget = int(budget)
    if not len(nodes) or budget == 0:
        return NodeSelection((), 0, -1.0)
    tree = _tree(nodes)
    wanted, importance = screen_priority(nodes, camera, pixel_error=pixel_error)
    parent = nodes.parent
    # Down the tree, depth by depth: a node is a candidate only if its parent is,
    # and it is never more important than its parent (the queue takes parents first).
    for level in tree.by_depth[1:]:
        up = parent[level]
        wanted[level] &= wanted[up]
        importance[level] = np.minimum(importance[level], importance[up])
    candidates = np.flatnonzero(wanted)
    # One sort of packed keys: importance (float32 bits, positive so their order is the
    # value's) descending above the node index ascending, so ties keep the table's
    # topological order (parents first). 5x faster than a stable argsort of floats.
    value = np.minimum(importance[candidates], _FLOAT32_MAX).astype(np.float32)
    rank_key = (~value.view(np.uint32)).astype(np.uint64) << np.uint64(32)
    packed = np.sort(rank_key | candidates.astype(np.uint64))
    ranked = (packed & np.uint64(0xFFFF_FFFF)).astype(np.int64)
    key = packed >> np.uint64(32)
    counts = nodes.count[ranked]
    total = np.cumsum(counts)
    n_whole = int(np.searchsorted(total, budget, side="right"))
    used = int(total[n_whole - 1]) if n_whole else 0
    index, rows = ranked[:n_whole], counts[:n_whole]
    if nodes.prefix_ok and n_whole < len(ranked) and used < budget:
        # Nodes exactly as important as the first that did not fit (one level without a
        # camera) share what is left, in proportion, so no seam runs between them.
        first = int(np.searchsorted(key, key[n_whole], side="left"))
        last = int(np.searchsorted(key, key[n_whole], side="right"))
        left = budget - (int(total[first - 1]) if first else 0)
        shared, share = _shared(nodes, ranked, first, last, left)
        index = np.concatenate([ranked[:first], shared])
        rows = np.concatenate([counts[:first], share])
    drawn = rows > 0
    index, rows = index[drawn], rows[drawn]
    if not len(index):
        return NodeSelection((), 0, -1.0)
    n_points = int(rows.sum())
    depth = float((tree.depth[index] * rows).sum() / n_points)
    requests = tuple(zip(index.tolist(), rows.tolist(), strict=True))
    return NodeSelection(requests, n_points, depth)


def _shared(
    nodes: LodNodes, ranked: np.ndarray, first: int, last: int, left: int
) -> tuple[np.ndarray, np.ndarray]:
    """Prefixes of ``ranked[first:last]`` (equally important) sharing ``left`` rows.

    Only nodes whose parent ranks before ``first`` (taken whole) qualify: a
    node may not be drawn while its parent is drawn in part. Returns the nodes
    and their row counts.
    """
    group = ranked[first:last]
    rank = np.full(len(nodes), len(ranked), dtype=np.int64)
    rank[ranked] = np.arange(len(ranked))
    up = nodes.parent[group]
    group = group[(up < 0) | (rank[np.maximum(up, 0)] < first)]
    counts = nodes.count[group]
    share = np.floor(counts * (left / max(int(counts.sum()), 1))).astype(np.int64)
    return group, np.minimum(share, counts)

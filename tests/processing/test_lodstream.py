"""Streamed level of detail: node selection, the node cache, in-memory LOD as nodes."""

from __future__ import annotations

import heapq
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from processing.errors import InvalidParameterError, OperationCancelled, ScanReadError
from processing.lod import LodCamera, LodParams, build_lod
from processing.lodstream.cache import NodeCache, merge
from processing.lodstream.memory import source_from_lod
from processing.lodstream.nodes import LodNodes, MemorySource, NodeData
from processing.lodstream.select import NodeSelection, screen_priority, select_nodes


def quadtree(roots: int = 2, levels: int = 5, *, seed: int = 0, prefix_ok: bool = True):
    """A survey-like tree: ``roots x roots`` 100 m squares (10 m high), each split in four
    per level; every node a random number of points, spacing halving per level."""
    rng = np.random.default_rng(seed)
    size = 100.0
    g = np.arange(roots, dtype=np.float64)
    x, y = np.meshgrid(g, g, indexing="ij")
    lo = np.stack([x.ravel() * size, y.ravel() * size, np.zeros(roots * roots)], axis=1)
    los, parents, depths = [lo], [np.full(len(lo), -1)], [np.zeros(len(lo), dtype=int)]
    first = 0
    for level in range(1, levels):
        half = size / 2**level
        previous = los[-1]
        parent = np.repeat(np.arange(len(previous)) + first, 4)
        offsets = np.array([[0, 0, 0], [half, 0, 0], [0, half, 0], [half, half, 0]])
        child = np.repeat(previous, 4, axis=0) + np.tile(offsets, (len(previous), 1))
        first += len(previous)
        los.append(child)
        parents.append(parent)
        depths.append(np.full(len(child), level))
    lo = np.concatenate(los)
    depth = np.concatenate(depths)
    edge = size / 2.0**depth
    hi = lo + np.stack([edge, edge, np.full(len(lo), 10.0)], axis=1)
    return LodNodes(
        lo=lo,
        hi=hi,
        count=rng.integers(50, 400, len(lo)),
        spacing=edge / 8.0,
        parent=np.concatenate(parents),
        prefix_ok=prefix_ok,
    )


def source_of(nodes: LodNodes, *, seed: int = 0) -> MemorySource:
    """A memory source with each node's points inside its box and a field ``z``."""
    rng = np.random.default_rng(seed)
    node = np.repeat(np.arange(len(nodes)), nodes.count)
    points = nodes.lo[node] + rng.random((len(node), 3)) * (nodes.hi - nodes.lo)[node]
    offsets = np.concatenate(([0], np.cumsum(nodes.count)))
    return MemorySource(
        nodes, points, np.arange(len(points)), offsets, values={"z": points[:, 2].copy()}
    )


class CountingSource:
    """Wraps a source, recording every read call (its requests and fields)."""

    def __init__(self, source):
        self.source = source
        self.calls: list[tuple[list, tuple]] = []
        self.lock = threading.Lock()

    def __getattr__(self, name):
        return getattr(self.source, name)

    def read(self, requests, fields=()):
        with self.lock:
            self.calls.append((list(requests), tuple(fields)))
        return self.source.read(requests, fields)

    @property
    def rows_read(self) -> int:
        return sum(stop - start for requests, _ in self.calls for _, start, stop in requests)


def looking_along_x(position, *, pixel_angle=1e-3) -> LodCamera:
    """A camera at ``position`` whose only plane culls everything behind it (x < position)."""
    x = float(position[0])
    return LodCamera(position=position, planes=[[1.0, 0.0, 0.0, -x]], pixel_angle=pixel_angle)


def check_tree_order(nodes: LodNodes, selection: NodeSelection) -> None:
    """Every request's parent came earlier, taken whole; counts within the node's."""
    taken = {}
    for node, count in selection.requests:
        assert 0 < count <= nodes.count[node]
        up = int(nodes.parent[node])
        while up >= 0 and nodes.count[up] == 0:  # empty nodes are not requested
            up = int(nodes.parent[up])
        if up >= 0:
            assert taken.get(up) == nodes.count[up], f"node {node} before its parent {up}"
        taken[node] = count
    assert len(taken) == len(selection.requests)
    assert selection.n_points == sum(c for _, c in selection.requests)


def reference_walk(nodes, camera, budget, pixel_error=1.0):
    """Potree's walk with a heap, one node at a time (whole nodes; stops at the first misfit)."""
    wanted, importance = screen_priority(nodes, camera, pixel_error=pixel_error)
    importance = importance.astype(np.float32)  # the selection ranks float32 keys
    children = [[] for _ in range(len(nodes))]
    for i, p in enumerate(nodes.parent):
        if p >= 0:
            children[p].append(i)
    heap = [(-importance[i], i) for i in np.flatnonzero(nodes.parent < 0) if wanted[i]]
    heapq.heapify(heap)
    taken, left = [], budget
    while heap:
        key, node = heapq.heappop(heap)
        if nodes.count[node] > left:
            break
        left -= nodes.count[node]
        taken.append(node)
        for child in children[node]:
            if wanted[child]:
                # A child is never taken before its parent: no more important than it.
                heapq.heappush(heap, (max(key, -importance[child]), child))
    return [n for n in taken if nodes.count[n] > 0]


# ---------------------------------------------------------------- selection


def test_every_budget_is_respected_with_parents_before_children():
    nodes = quadtree(3, 6)
    camera = looking_along_x([120.0, 150.0, 30.0])
    for budget in (0, 1, 399, 5_000, 100_000, nodes.n_points, 10 * nodes.n_points):
        for cam in (None, camera):
            selection = select_nodes(nodes, cam, budget)
            assert selection.n_points <= budget
            check_tree_order(nodes, selection)
    assert select_nodes(nodes, None, nodes.n_points).n_points == nodes.n_points
    assert select_nodes(nodes, None, 0) == NodeSelection((), 0, -1.0)


def test_a_larger_budget_keeps_everything_a_smaller_one_drew():
    # The view fetches a moving and a still selection of one camera: nested, so the
    # cache serves the first from the second's nodes.
    nodes = quadtree(3, 6, seed=4)
    for camera in (None, looking_along_x([120.0, 150.0, 30.0])):
        previous: dict[int, int] = {}
        for budget in (2_000, 30_000, 31_000, 200_000, 10**7):
            drawn = dict(select_nodes(nodes, camera, budget).requests)
            assert all(drawn.get(node, 0) >= count for node, count in previous.items())
            previous = drawn


def test_the_vectorised_walk_takes_what_a_priority_queue_walk_takes():
    nodes = replace(quadtree(3, 6, seed=3), prefix_ok=False)
    for position in ([120.0, 150.0, 30.0], [-50.0, 20.0, 5.0], [300.0, 300.0, 400.0]):
        camera = looking_along_x(position, pixel_angle=2e-3)
        for budget in (700, 20_000, 150_000, 10**7):
            selection = select_nodes(nodes, camera, budget)
            assert [n for n, _ in selection.requests] == reference_walk(nodes, camera, budget)


def test_nodes_behind_the_camera_are_culled():
    nodes = quadtree(3, 6)
    camera = looking_along_x([150.0, 150.0, 20.0])
    selection = select_nodes(nodes, camera, nodes.n_points)
    chosen = np.array([n for n, _ in selection.requests])
    assert len(chosen)
    assert np.all(nodes.hi[chosen, 0] >= 150.0)
    behind = np.flatnonzero(nodes.hi[:, 0] < 150.0)
    assert len(behind) and not set(behind) & set(chosen.tolist())


def test_detail_is_finer_near_the_camera_than_far_from_it():
    nodes = quadtree(3, 7)
    camera = LodCamera(position=[5.0, 5.0, 15.0], pixel_angle=2e-3)
    level = np.log2(100.0 / (nodes.hi[:, 0] - nodes.lo[:, 0]))

    def finest_at(selection, x, y):
        chosen = np.array([n for n, _ in selection.requests])
        inside = np.all((nodes.lo[chosen, :2] <= [x, y]) & (nodes.hi[chosen, :2] > [x, y]), axis=1)
        return level[chosen[inside]].max()

    for budget in (50_000, 400_000, nodes.n_points):
        selection = select_nodes(nodes, camera, budget)
        near, far = finest_at(selection, 12.0, 9.0), finest_at(selection, 280.0, 270.0)
        assert near > far, budget
    # With the whole budget, pixel_error alone stops refinement: far away, a
    # node's detail would be finer than a pixel, so fewer points are drawn.
    everything = select_nodes(nodes, camera, nodes.n_points)
    assert everything.n_points < nodes.n_points
    assert select_nodes(nodes, camera, nodes.n_points, pixel_error=8.0).n_points < (
        everything.n_points
    )


def test_without_a_camera_refinement_is_uniform_level_by_level():
    nodes = quadtree(2, 6)
    level_of = np.concatenate([np.full(4 * 4**k, k) for k in range(6)])
    whole = np.cumsum(np.bincount(level_of, weights=nodes.count))
    # A budget of exactly levels 0..2 takes exactly those nodes.
    selection = select_nodes(nodes, None, int(whole[2]))
    assert sorted(n for n, _ in selection.requests) == list(np.flatnonzero(level_of <= 2))
    # Between two levels every node of the next one gets the same share of its rows.
    budget = int(whole[2] + 0.5 * (whole[3] - whole[2]))
    selection = select_nodes(nodes, None, budget)
    check_tree_order(nodes, selection)
    part = {n: c / nodes.count[n] for n, c in selection.requests if level_of[n] == 3}
    assert len(part) == np.sum(level_of == 3)
    assert 0.45 < min(part.values()) <= max(part.values()) < 0.55
    assert budget - 4**4 <= selection.n_points <= budget
    assert 2.0 < selection.depth < 3.0


def test_a_node_is_taken_in_part_only_where_prefixes_are_uniform():
    prefix = quadtree(2, 5, prefix_ok=True)
    whole = replace(prefix, prefix_ok=False)
    camera = LodCamera(position=[20.0, 30.0, 50.0])
    for budget in (1_000, 12_345, 77_777):
        exact = select_nodes(prefix, camera, budget)
        assert exact.n_points == budget  # fills the budget with a prefix of the next node
        assert any(c < prefix.count[n] for n, c in exact.requests)
        rounded = select_nodes(whole, camera, budget)
        assert all(c == whole.count[n] for n, c in rounded.requests)
        assert rounded.n_points <= budget
        check_tree_order(whole, rounded)


def test_bad_budgets_and_pixel_errors_are_refused():
    nodes = quadtree(1, 2)
    with pytest.raises(InvalidParameterError, match="budget"):
        select_nodes(nodes, None, -1)
    with pytest.raises(InvalidParameterError, match="budget"):
        select_nodes(nodes, None, 2.5)
    with pytest.raises(InvalidParameterError, match="pixel error"):
        select_nodes(nodes, None, 10, pixel_error=0.0)


def test_selection_of_50k_nodes_is_fast():
    nodes = quadtree(3, 7)  # 9 x 5461 = 49,149 nodes
    camera = LodCamera(
        position=[150.0, -40.0, 60.0],
        planes=[[0.0, 1.0, 0.0, 40.0], [0.3, 1.0, 0.0, 0.0], [-0.3, 1.0, 0.0, 90.0]],
    )
    select_nodes(nodes, camera, 2_000_000)  # the per-table derivation, once
    started = time.perf_counter()
    for _ in range(10):
        selection = select_nodes(nodes, camera, 2_000_000)
    seconds = (time.perf_counter() - started) / 10
    print(f"\nselect_nodes: {len(nodes):,} nodes -> {len(selection):,} in {seconds * 1e3:.1f} ms")
    assert selection.n_points > 0


# ---------------------------------------------------------------- cache


def selection_of(*requests) -> NodeSelection:
    return NodeSelection(tuple(requests), sum(c for _, c in requests), 0.0)


def truth(source, node, count, field="z"):
    base = int(source.offsets[node])
    rows = source.order[base : base + count]
    return source.points[rows].astype(np.float32), source.values[field][rows]


@pytest.fixture
def counted():
    return CountingSource(source_of(quadtree(2, 3), seed=1))


def test_fetch_returns_exact_rows_in_one_read_and_a_hit_reads_nothing(counted):
    cache = NodeCache(counted)
    selection = selection_of((0, 30), (4, 45), (5, 50))
    parts = cache.fetch(selection, ["z"])
    assert len(counted.calls) == 1
    for part, (node, count) in zip(parts, selection.requests, strict=True):
        points, z = truth(counted.source, node, count)
        np.testing.assert_array_equal(part.points, points)
        np.testing.assert_array_equal(part.fields["z"], z)
    assert cache.fetch(selection, ["z"])[1].points.shape == (45, 3)
    assert len(counted.calls) == 1
    assert cache.cached(selection, ["z"]) is not None
    assert cache.cached(selection_of((1, 10)), ["z"]) is None
    merged = merge(parts, ["z"])
    assert len(merged) == 125 and merged.fields["z"].shape == (125,)
    assert merge([], ["z"]).points.shape == (0, 3)


def test_extending_a_cached_prefix_reads_only_the_missing_rows():
    source = CountingSource(source_of(replace(quadtree(1, 1), count=[3000]), seed=2))
    cache = NodeCache(source)
    cache.fetch(selection_of((0, 1000)), ["z"])
    (part,) = cache.fetch(selection_of((0, 3000)), ["z"])
    assert source.calls[-1] == ([(0, 1000, 3000)], ("z",))
    assert source.rows_read == 3000
    points, z = truth(source.source, 0, 3000)
    np.testing.assert_array_equal(part.points, points)
    np.testing.assert_array_equal(part.fields["z"], z)
    # A shorter request afterwards is a view of what is cached.
    (short,) = cache.fetch(selection_of((0, 10)), ["z"])
    assert len(source.calls) == 2 and len(short) == 10


def test_a_field_asked_later_is_read_for_the_cached_rows_only(counted):
    cache = NodeCache(counted)
    cache.fetch(selection_of((0, 40), (1, 40)))
    assert counted.calls[-1][1] == ()
    parts = cache.fetch(selection_of((0, 40), (1, 40)), ["z"])
    assert counted.calls[-1] == ([(0, 0, 40), (1, 0, 40)], ("z",))
    np.testing.assert_array_equal(parts[1].fields["z"], truth(counted.source, 1, 40)[1])
    cache.forget_field("z")
    assert cache.cached(selection_of((0, 40)), ["z"]) is None
    assert cache.cached(selection_of((0, 40))) is not None


def test_a_field_forgotten_while_a_fetch_reads_does_not_come_back_stale(counted):
    source = counted.source
    two = replace(source, values={"z": source.values["z"], "w": -source.values["z"]})
    cache = NodeCache(two)
    cache.fetch(selection_of((0, 40)), ["z"])

    class Forgetting(CountingSource):
        def read(self, requests, fields=()):
            cache.forget_field("z")  # as if the GUI thread recomputed it meanwhile
            return super().read(requests, fields)

    cache.source = Forgetting(two)
    (part,) = cache.fetch(selection_of((0, 40)), ["w"])
    np.testing.assert_array_equal(part.fields["w"], -truth(source, 0, 40)[1])
    assert cache.cached(selection_of((0, 40)), ["w"]) is not None
    assert cache.cached(selection_of((0, 40)), ["z"]) is None


def test_rows_a_source_gives_as_views_are_copied_so_the_budget_holds(counted):
    class Views(CountingSource):
        def read(self, requests, fields=()):
            parts = self.source.read(requests, fields)
            buffer = np.concatenate([p.points for p in parts] + [np.zeros((10_000, 3), np.float32)])
            starts = np.cumsum([0] + [len(p) for p in parts])
            return [
                NodeData(buffer[a:b], p.fields)
                for a, b, p in zip(starts[:-1], starts[1:], parts, strict=True)
            ]

    cache = NodeCache(Views(counted.source))
    (part,) = cache.fetch(selection_of((3, 20)))
    assert part.points.base is not None and part.points.base.base is None
    assert part.points.base.nbytes == cache.nbytes == 20 * 12
    assert not part.points.flags.writeable


def test_least_recently_used_nodes_go_first_and_the_selection_stays(counted):
    one = 40 * (12 + 8)  # 40 rows of float32 points and a float64 field
    cache = NodeCache(counted, budget_bytes=3 * one)
    for node in range(5):
        cache.fetch(selection_of((node, 40)), ["z"])
    assert cache.n_nodes == 3 and cache.nbytes <= cache.budget_bytes
    assert cache.cached(selection_of((0, 40)), ["z"]) is None
    assert cache.cached(selection_of((2, 40), (3, 40), (4, 40)), ["z"]) is not None
    # Touching node 2 makes node 3 the oldest: it is the one evicted next.
    cache.cached(selection_of((2, 40)), ["z"])
    cache.fetch(selection_of((5, 40)), ["z"])
    assert cache.cached(selection_of((3, 40)), ["z"]) is None
    assert cache.cached(selection_of((2, 40), (4, 40), (5, 40)), ["z"]) is not None
    # A selection larger than the budget is kept whole, the rest goes.
    big = selection_of(*[(n, 40) for n in range(6, 12)])
    cache.fetch(big, ["z"])
    assert cache.n_nodes == 6 and cache.nbytes == 6 * one > cache.budget_bytes
    assert cache.cached(big, ["z"]) is not None
    cache.budget_bytes = 0
    assert cache.n_nodes == 6  # still the last selection
    cache.fetch(selection_of((0, 10)))
    assert cache.n_nodes == 1
    cache.clear()
    assert cache.n_nodes == 0 and cache.nbytes == 0


def test_two_threads_fetching_at_once_get_the_right_rows(counted):
    cache = NodeCache(counted, budget_bytes=20_000)
    nodes = counted.nodes
    errors = []

    def work(seed):
        rng = np.random.default_rng(seed)
        try:
            for _ in range(60):
                chosen = rng.choice(len(nodes), 4, replace=False)
                selection = selection_of(
                    *[(int(n), int(rng.integers(1, nodes.count[n] + 1))) for n in chosen]
                )
                fields = ["z"] if rng.random() < 0.5 else []
                parts = cache.fetch(selection, fields)
                for part, (node, count) in zip(parts, selection.requests, strict=True):
                    points, z = truth(counted.source, node, count)
                    np.testing.assert_array_equal(part.points, points)
                    if fields:
                        np.testing.assert_array_equal(part.fields["z"], z)
        except Exception as error:  # reported below, on the test's thread
            errors.append(error)

    threads = [threading.Thread(target=work, args=(seed,)) for seed in (1, 2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors, errors
    assert cache.nbytes == sum(entry.nbytes for entry in cache._entries.values())


def test_cancel_stops_between_reads_and_keeps_what_was_read(counted):
    cache = NodeCache(counted, read_rows=50)
    selection = selection_of((0, 50), (1, 50), (2, 50))
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 2  # before the first read, before the second, then stop

    with pytest.raises(OperationCancelled):
        cache.fetch(selection, ["z"], cancel=cancel)
    assert len(counted.calls) == 1 and cache.n_nodes == 1
    with pytest.raises(OperationCancelled):
        cache.fetch(selection, cancel=lambda: True)
    assert len(counted.calls) == 1
    cache.fetch(selection, ["z"])
    assert [r for r, _ in counted.calls[1:]] == [[(1, 0, 50)], [(2, 0, 50)]]


def test_a_source_giving_the_wrong_rows_or_an_unknown_field_is_an_error(counted):
    class Short(CountingSource):
        def read(self, requests, fields=()):
            return [NodeData(p.points[:-1], p.fields) for p in self.source.read(requests, fields)]

    with pytest.raises(ScanReadError, match="node 0 gave 9 rows"):
        NodeCache(Short(counted.source)).fetch(selection_of((0, 10)))
    with pytest.raises(InvalidParameterError, match="no field 'rgb'"):
        NodeCache(counted).fetch(selection_of((0, 10)), ["rgb"])
    with pytest.raises(InvalidParameterError, match="budget"):
        NodeCache(counted, budget_bytes=-1)


# ---------------------------------------------------------------- memory source


@pytest.fixture(scope="module")
def built():
    rng = np.random.default_rng(5)
    points = rng.random((60_000, 3)) * [80.0, 50.0, 4.0]
    return points, build_lod(points, LodParams(chunk_bits=3), rng=2)


def test_a_built_lod_as_nodes_gives_every_point_exactly_once(built):
    points, lod = built
    value = np.arange(len(points), dtype=np.float64)
    source = source_from_lod(lod, {"index": value}, name="hall", shift=[1.0, 2.0, 3.0])
    nodes = source.nodes
    assert source.n_points == len(points) == nodes.n_points and not nodes.prefix_ok
    parts = source.read([(i, 0, int(c)) for i, c in enumerate(nodes.count)], ["index"])
    index = np.concatenate([p.fields["index"] for p in parts]).astype(np.int64)
    np.testing.assert_array_equal(np.sort(index), np.arange(len(points)))
    for i, part in enumerate(parts):
        np.testing.assert_allclose(part.points, points[part.fields["index"].astype(int)], atol=1e-4)
        assert np.all(part.points >= nodes.lo[i] - 1e-3) and np.all(
            part.points <= nodes.hi[i] + 1e-3
        )
    child = np.flatnonzero(nodes.parent >= 0)
    assert np.all(nodes.spacing[child] < nodes.spacing[nodes.parent[child]])
    np.testing.assert_array_equal(source.shift, [1.0, 2.0, 3.0])
    # Selection and cache over it: the whole budget draws the whole cloud once.
    selection = select_nodes(nodes, None, len(points))
    merged = merge(NodeCache(source).fetch(selection, ["index"]), ["index"])
    np.testing.assert_array_equal(np.sort(merged.fields["index"]), value)


def test_a_camera_over_a_built_lod_draws_more_near_it(built):
    _, lod = built
    source = source_from_lod(lod)
    nodes = source.nodes
    camera = LodCamera(position=[0.0, 0.0, 6.0], pixel_angle=2e-3)
    selection = select_nodes(nodes, camera, 20_000)
    assert 0 < selection.n_points <= 20_000
    # Points per chunk (every chunk is a 10 m cube): many more near the camera.
    root = np.arange(len(nodes))
    while np.any(nodes.parent[root] >= 0):
        root = np.where(nodes.parent[root] >= 0, nodes.parent[root], root)
    per_chunk = np.zeros(len(nodes))
    for node, count in selection.requests:
        per_chunk[root[node]] += count
    roots = np.flatnonzero(nodes.parent < 0)
    distance = np.linalg.norm(0.5 * (nodes.lo + nodes.hi)[roots, :2], axis=1)
    assert per_chunk[roots[distance < 20]].mean() > 3 * per_chunk[roots[distance > 50]].mean()


def test_a_field_of_the_wrong_length_is_refused(built):
    _, lod = built
    with pytest.raises(InvalidParameterError, match="'z' of hall has 3 values"):
        source_from_lod(lod, {"z": np.zeros(3)}, name="hall")

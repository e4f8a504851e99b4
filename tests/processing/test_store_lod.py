"""The tile store's own level of detail: tiles in LOD order, their levels in the index,
read node by node; missing or damaged entries named and rebuilt."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from processing.cloud import PointCloud
from processing.errors import InvalidParameterError, OperationCancelled, ProjectError
from processing.lodstream.nodes import NodeSource
from processing.tiled.lod_order import level_spacings, point_priority, tile_lod_order
from processing.tiled.store import StoreWriter, TileStore, reorder_tile, store_from_cloud
from processing.tiled.store_lod import StoreLodSource, lod_problem, rebuild_lod

REPO = Path(__file__).resolve().parents[2]


def _site(n: int = 40_000, seed: int = 0) -> PointCloud:
    """A ground plane, two walls and a roof over 60 x 40 m: surfaces, as scans are."""
    rng = np.random.default_rng(seed)
    parts = [
        rng.random((n // 2, 3)) * [60, 40, 0.02],
        rng.random((n // 6, 3)) * [60, 0.02, 8] + [0, 10, 0],
        rng.random((n // 6, 3)) * [0.02, 40, 8] + [30, 0, 0],
    ]
    parts.append(rng.random((n - sum(map(len, parts)), 3)) * [20, 20, 0.02] + [5, 12, 8])
    points = np.concatenate(parts) + [1000.0, 2000.0, 50.0]
    fields = {
        "intensity": rng.random(n).astype(np.float32),
        "classification": rng.integers(0, 7, n).astype(np.uint8),
        "rgb": rng.integers(0, 256, (n, 3)).astype(np.uint8),
    }
    return PointCloud(points, fields=fields, name="site")


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> TileStore:
    return store_from_cloud(_site(), tmp_path_factory.mktemp("lod") / "site.zarr", tile_size=25.0)


def _copy(store: TileStore, target: Path) -> TileStore:
    import shutil

    shutil.copytree(store.path, target)
    return TileStore(target)


def _edit_index(store: TileStore, change) -> TileStore:
    path = store.path / "zarr.json"
    meta = json.loads(path.read_text())
    change(meta["attributes"])
    path.write_text(json.dumps(meta))
    return TileStore(store.path)


# --- the order of one tile ---------------------------------------------------------------
def test_the_order_is_idempotent_and_independent_of_the_input_order():
    cloud = _site(30_000, seed=3)
    ids = np.arange(len(cloud), dtype=np.uint64) * 7 + 11
    lod = tile_lod_order(cloud.points, ids)
    again = tile_lod_order(cloud.points[lod.order], ids[lod.order])
    assert np.array_equal(again.order, np.arange(len(cloud)))
    assert np.array_equal(again.offsets, lod.offsets) and again.edge == lod.edge
    shuffle = np.random.default_rng(1).permutation(len(cloud))
    shuffled = tile_lod_order(cloud.points[shuffle], ids[shuffle])
    assert np.array_equal(ids[shuffle][shuffled.order], ids[lod.order])


def test_levels_are_nested_one_point_per_voxel_in_priority_order():
    cloud = _site(30_000, seed=4)
    ids = np.arange(len(cloud), dtype=np.uint64)
    lod = tile_lod_order(cloud.points, ids)
    points, priority = cloud.points[lod.order], point_priority(ids[lod.order])
    voxel_levels = lod.n_levels - 1
    assert voxel_levels >= 5 and lod.offsets[-1] == len(cloud)
    assert lod.edge == 64.0  # the smallest power of two over the 60 m extent
    for level in range(voxel_levels):
        edge = lod.edge / 2**level
        every = np.unique(np.floor(cloud.points / edge), axis=0)
        coarse = np.floor(points[: lod.offsets[level + 1]] / edge)
        # One point per occupied voxel, every occupied voxel: uniform, and nested
        # because levels 0..l are a prefix of the rows.
        assert len(np.unique(coarse, axis=0)) == len(coarse) == len(every)
        # Each voxel keeps its point of lowest priority.
        voxel = np.unique(np.floor(cloud.points / edge), axis=0, return_inverse=True)[1]
        lowest = np.full(len(every), np.iinfo(np.uint64).max, dtype=np.uint64)
        np.minimum.at(lowest, voxel.ravel(), point_priority(ids))
        kept = np.unique(np.floor(points[: lod.offsets[level + 1]] / edge), axis=0)
        assert len(kept) == len(every)
        assert set(priority[: lod.offsets[level + 1]]) >= set(lowest)
    # Inside each level the rows go by priority: any prefix is a random sample.
    for level in range(lod.n_levels):
        part = priority[lod.offsets[level] : lod.offsets[level + 1]] >> np.uint64(32)
        assert np.all(np.diff(part.astype(np.int64)) >= 0)
    # The last level keeps at least half the points: finer voxels would hardly thin them.
    assert lod.offsets[-1] - lod.offsets[-2] >= len(cloud) / 2


def test_spacing_is_the_voxel_edge_and_the_last_level_is_estimated_from_counts():
    spacing = level_spacings(np.array([0, 1, 4, 16, 64]), 8.0)
    assert len(spacing) == 4 and np.allclose(spacing[:3], [8, 4, 2])
    assert spacing[3] == pytest.approx(2.0 * np.sqrt(16 / 64))
    assert level_spacings(np.array([0, 1, 1]), 8.0)[-1] == 4.0  # an empty last level


def test_bad_input_to_the_order_is_refused():
    with pytest.raises(InvalidParameterError, match="needs \\(n, 3\\) points"):
        tile_lod_order(np.zeros((5, 2)), np.arange(5))
    with pytest.raises(InvalidParameterError, match="voxel levels"):
        tile_lod_order(np.zeros((5, 3)), np.arange(5), max_levels=0)
    empty = tile_lod_order(np.zeros((0, 3)), np.zeros(0, np.uint64))
    assert len(empty.order) == 0 and list(empty.offsets) == [0, 0]


# --- the store ----------------------------------------------------------------------------
def test_a_new_store_holds_every_tile_in_lod_order(store):
    assert lod_problem(store) is None
    entries = store.meta["lod"]["tiles"]
    assert set(entries) == set(store.tiles)
    for tile_id in store.tile_ids:
        points, _, ids = store.read_arrays(tile_id, [], with_ids=True)
        lod = tile_lod_order(points, ids)
        assert np.array_equal(lod.order, np.arange(len(ids)))  # already sorted
        assert entries[tile_id]["offsets"] == lod.offsets.tolist()
    # Everything else still reads the same points.
    assert len(store.read_all()) == 40_000
    assert np.array_equal(
        store.read_all().fields["classification"], _site().fields["classification"]
    )


def test_a_derived_store_that_keeps_the_points_keeps_the_order(store, tmp_path):
    writer = StoreWriter.create(tmp_path / "derived.zarr")
    written = {}
    for tile_id in store.tile_ids:
        cloud, core, ids = store.read_with_halo(tile_id, 1.0)  # sorted by point id
        tile = cloud.select(np.flatnonzero(core))
        tile = tile.with_field("distance", ids[core].astype(np.float64) * 0.5)
        written[tile_id] = writer.write_tile(tile_id, tile, ids[core])
    derived = writer.finish(written, store, "distances")
    assert lod_problem(derived) is None
    for tile_id in store.tile_ids:
        assert np.array_equal(derived.point_ids(tile_id), store.point_ids(tile_id))
    source = StoreLodSource(store, fields_from=derived)
    assert "distance" in source.fields and "intensity" in source.fields
    requests = [(node, 0, int(count)) for node, count in enumerate(source.nodes.count)]
    parts = source.read(requests, ["distance"])
    for (node, _, _), part in zip(requests, parts, strict=True):
        tile_id = source.tile_ids[source._tile_of[node]]
        start = int(source._start_of[node])
        ids = store.point_ids(tile_id)[start : start + len(part)]
        assert np.array_equal(part.fields["distance"], ids * 0.5)


def test_a_derived_store_of_a_store_without_lod_stays_aligned_with_it(store, tmp_path):
    old = _copy(store, tmp_path / "old.zarr")
    for tile_id in old.tile_ids:  # as stores were written before: rows by point id
        reorder_tile(old, tile_id, lambda _p, ids: np.argsort(ids, kind="stable"))
    old = _edit_index(old, lambda attrs: attrs.pop("lod"))
    writer = StoreWriter.create(tmp_path / "derived.zarr")
    written = {t: writer.write_tile(t, old.read_tile(t), old.point_ids(t)) for t in old.tile_ids}
    derived = writer.finish(written, old, "copy")
    for tile_id in old.tile_ids:
        assert np.array_equal(derived.point_ids(tile_id), old.point_ids(tile_id))
    assert "no level-of-detail index" in lod_problem(derived)


def test_the_source_describes_tiles_and_levels(store):
    source = StoreLodSource(store)
    assert isinstance(source, NodeSource)
    nodes = source.nodes
    assert nodes.prefix_ok and nodes.n_points == store.n_points == source.n_points
    roots = np.flatnonzero(nodes.parent == -1)
    assert len(roots) == len(store.tiles)
    for t, (first, tile_id) in enumerate(zip(roots, store.tile_ids, strict=True)):
        last = roots[t + 1] if t + 1 < len(roots) else len(nodes)
        offsets = store.meta["lod"]["tiles"][tile_id]["offsets"]
        assert last - first == len(offsets) - 1
        assert np.array_equal(nodes.count[first:last], np.diff(offsets))
        assert np.array_equal(nodes.parent[first + 1 : last], np.arange(first, last - 1))
        assert np.all(np.diff(nodes.spacing[first:last]) < 0)
        assert np.allclose(nodes.lo[first:last], store.tiles[tile_id].lo)
    assert source.fields["rgb"] == (np.dtype(np.uint8), (3,))
    assert source.class_names == store.class_names


def test_reads_give_the_rows_of_the_tile_in_request_order(store):
    source = StoreLodSource(store)
    nodes = source.nodes
    roots = np.flatnonzero(nodes.parent == -1)
    tile_id = store.tile_ids[1]
    points, fields, _ = store.read_arrays(tile_id, ["intensity", "rgb"])
    offsets = store.meta["lod"]["tiles"][tile_id]["offsets"]
    first = int(roots[1])
    # Two levels of one tile, a prefix of a third, a level of another tile, and a
    # request past the node's end (clipped to it).
    requests = [
        (first + 2, 0, 10**9),
        (int(roots[0]), 0, 3),
        (first + 4, 5, 25),
        (first, 0, 10**9),
    ]
    parts = source.read(requests, ["intensity", "rgb"])
    for (node, start, stop), part in zip(requests, parts, strict=True):
        level = node - first
        if node != int(roots[0]):
            a = offsets[level] + start
            b = min(offsets[level] + stop, offsets[level + 1])
            assert part.points.dtype == np.float32
            assert np.array_equal(part.points, points[a:b].astype(np.float32))
            assert np.array_equal(part.fields["intensity"], fields["intensity"][a:b])
            assert np.array_equal(part.fields["rgb"], fields["rgb"][a:b])
    assert len(parts[1]) == min(3, int(nodes.count[roots[0]]))
    with pytest.raises(InvalidParameterError, match="no field 'nope'"):
        source.read(requests, ["nope"])
    with pytest.raises(InvalidParameterError, match="node"):
        source.read([(len(nodes), 0, 1)])


def test_reads_from_two_threads_at_once_agree(store):
    source = StoreLodSource(store)
    requests = [(node, 0, int(c)) for node, c in enumerate(source.nodes.count)]
    expected = source.read(requests, ["classification"])
    results, errors = [], []

    def work():
        try:
            for _ in range(3):
                results.append(source.read(requests, ["classification"]))
        except Exception as exc:  # noqa: BLE001 - reported by the assertion below
            errors.append(exc)

    threads = [threading.Thread(target=work) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors and len(results) == 6
    for result in results:
        for got, want in zip(result, expected, strict=True):
            assert np.array_equal(got.points, want.points)
            assert np.array_equal(got.fields["classification"], want.fields["classification"])


# --- missing or damaged LOD -----------------------------------------------------------------
def test_a_store_without_lod_opens_names_the_problem_and_rebuild_fixes_it(store, tmp_path):
    old = _copy(store, tmp_path / "old.zarr")
    for tile_id in old.tile_ids:
        reorder_tile(old, tile_id, lambda _p, ids: np.argsort(ids, kind="stable"))
    old = _edit_index(old, lambda attrs: attrs.pop("lod"))
    problem = lod_problem(old)
    assert str(old.path) in problem and "no level-of-detail index" in problem
    assert problem.count(".") >= 1 and "\n" not in problem
    with pytest.raises(ProjectError, match="no level-of-detail index"):
        StoreLodSource(old)
    assert np.array_equal(old.read_all().points, store.read_all().points)  # still works
    reports = []
    rebuilt = rebuild_lod(old, progress=lambda f, m: reports.append(f))
    assert lod_problem(rebuilt) is None and reports[-1] == 1.0
    assert rebuilt.meta["lod"] == store.meta["lod"]
    for tile_id in store.tile_ids:
        assert np.array_equal(rebuilt.point_ids(tile_id), store.point_ids(tile_id))
        assert np.array_equal(rebuilt.read_tile(tile_id).points, store.read_tile(tile_id).points)
    assert not [p for p in (rebuilt.path / "tiles").iterdir() if "." in p.name]
    assert len(StoreLodSource(rebuilt).nodes) == len(StoreLodSource(store).nodes)


def _first(attrs) -> dict:
    return attrs["lod"]["tiles"][next(iter(attrs["tiles"]))]


@pytest.mark.parametrize(
    ("damage", "problem"),
    [
        (lambda a: a.__setitem__("lod", [1, 2]), "'lod' is not an object"),
        (lambda a: a["lod"].__setitem__("version", "1"), "'lod.version' is '1'"),
        (lambda a: a["lod"].__setitem__("version", 99), "newer BuildScan"),
        (lambda a: a["lod"].__setitem__("origin", [1, 0, 0]), "'lod.origin'"),
        (lambda a: a["lod"].__setitem__("tiles", []), "'lod.tiles' is not an object"),
        (lambda a: a["lod"]["tiles"].popitem(), "no level-of-detail entry for 1 of"),
        (lambda a: _first(a).__setitem__("offsets", [0, 5, 3, 9]), "do not ascend"),
        (lambda a: _first(a)["offsets"].__setitem__(-1, 10**6), "offsets end at 1,000,000"),
        (lambda a: _first(a)["offsets"].__setitem__(1, "2"), "whole numbers"),
        (lambda a: _first(a)["offsets"].__setitem__(1, True), "whole numbers"),
        (lambda a: _first(a).__setitem__("offsets", [0]), "whole numbers"),
        (lambda a: _first(a).__setitem__("edge", -1.0), "no positive voxel edge"),
        (lambda a: _first(a).__setitem__("edge", None), "no positive voxel edge"),
    ],
)
def test_a_damaged_lod_entry_is_named_in_one_sentence(store, tmp_path, damage, problem):
    damaged = _edit_index(_copy(store, tmp_path / "damaged.zarr"), damage)
    sentence = lod_problem(damaged)
    assert sentence is not None and problem in sentence and str(damaged.path) in sentence
    with pytest.raises(ProjectError) as error:
        StoreLodSource(damaged)
    assert str(error.value) == sentence
    assert damaged.n_points == store.n_points  # the store itself is fine
    assert lod_problem(rebuild_lod(damaged)) is None


def test_fields_from_a_store_with_other_tiles_or_counts_is_refused(store, tmp_path):
    other = store_from_cloud(_site(20_000, seed=5), tmp_path / "other.zarr", tile_size=25.0)
    with pytest.raises(ProjectError, match="does not have the (tiles|points) of"):
        StoreLodSource(store, fields_from=other)
    shuffled = _copy(store, tmp_path / "shuffled.zarr")
    tile_id = store.tile_ids[0]
    shuffled = _edit_index(
        shuffled,
        lambda a: a["lod"]["tiles"][tile_id].__setitem__(
            "offsets", [0, a["tiles"][tile_id]["count"]]
        ),
    )
    with pytest.raises(ProjectError, match="does not keep the level-of-detail order"):
        StoreLodSource(store, fields_from=shuffled)


def test_a_cancelled_rebuild_keeps_the_tiles_done_and_can_be_resumed(store, tmp_path):
    old = _copy(store, tmp_path / "old.zarr")
    for tile_id in old.tile_ids:
        reorder_tile(old, tile_id, lambda _p, ids: np.argsort(ids, kind="stable"))
    old = _edit_index(old, lambda attrs: attrs.pop("lod"))
    asked = []

    def cancel() -> bool:
        asked.append(1)
        return len(asked) > 2  # after two tiles

    with pytest.raises(OperationCancelled):
        rebuild_lod(old, cancel=cancel)
    partial = TileStore(old.path)
    assert f"for {len(store.tiles) - 2:,} of its {len(store.tiles):,} tiles" in lod_problem(partial)
    assert np.array_equal(
        np.sort(partial.read_all().points, axis=0), np.sort(store.read_all().points, axis=0)
    )
    done = rebuild_lod(partial)
    assert lod_problem(done) is None and done.meta["lod"] == store.meta["lod"]


def test_a_swap_stopped_between_its_renames_is_completed(store, tmp_path):
    copy = _copy(store, tmp_path / "copy.zarr")
    tile_id = copy.tile_ids[0]
    tiles = copy.path / "tiles"
    (tiles / tile_id).rename(tiles / f"{tile_id}.old")  # the old tile moved, the new not in
    rebuilt = rebuild_lod(copy)
    assert (tiles / tile_id).is_dir() and not (tiles / f"{tile_id}.old").exists()
    assert np.array_equal(rebuilt.point_ids(tile_id), store.point_ids(tile_id))


# --- the command line ---------------------------------------------------------------------
def test_the_command_checks_and_rebuilds_a_store(store, tmp_path):
    old = _copy(store, tmp_path / "old.zarr")
    old = _edit_index(old, lambda attrs: attrs.pop("lod"))

    def run(*args):
        return subprocess.run(
            [sys.executable, "main.py", "tiles", "lod", *args],
            capture_output=True, text=True, cwd=REPO, timeout=120,
        )  # fmt: skip

    checked = run(str(old.path), "--check")
    assert checked.returncode == 2 and "no level-of-detail index" in checked.stderr
    done = run(str(old.path), "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["rebuilt"] and result["tiles"] == len(store.tiles)
    assert result["points"] == store.n_points and result["levels"]["max"] >= 3
    assert lod_problem(TileStore(old.path)) is None
    missing = run(str(tmp_path / "nowhere"))
    assert missing.returncode == 2 and "not a tile store" in missing.stderr

"""COPC files: the node source over the hierarchy, damaged files, writing, importing."""

from __future__ import annotations

import shutil
import struct
from concurrent.futures import ThreadPoolExecutor

import laspy
import numpy as np
import pytest

from processing.classes import ASPRS_CLASS_NAMES
from processing.cloud import PointCloud
from processing.errors import ScanReadError, ScanWriteError
from processing.io import read_scan, write_scan
from processing.io.copc import CopcSource, copc_problem, is_copc, write_copc
from processing.lodstream.nodes import NodeSource
from processing.tiled.store import TileStore, import_scans, store_from_cloud

#: Bytes of a hierarchy entry: key (4 x int32), offset (uint64), byte size, point count.
ENTRY = np.dtype([("key", "<i4", 4), ("offset", "<u8"), ("byte_size", "<i4"), ("count", "<i4")])
N = 120_000


def _survey(n: int = N, seed: int = 3) -> PointCloud:
    """Undulating terrain with a wall, survey coordinates, classes, intensity and colour."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, 240.0, (n, 2))
    z = 3.0 * np.sin(xy[:, 0] / 25.0) + rng.normal(0.0, 0.05, n)
    wall = rng.random(n) < 0.1
    z[wall] = rng.uniform(0.0, 20.0, wall.sum())
    xy[wall, 0] = 120.0
    fields = {
        "classification": np.where(wall, 6, 2).astype(np.uint8),
        "intensity": rng.integers(0, 60_000, n).astype(np.float32),
        "rgb": rng.integers(0, 256, (n, 3)).astype(np.uint8),
        "return_number": np.ones(n, dtype=np.uint8),
        "number_of_returns": np.ones(n, dtype=np.uint8),
    }
    points = np.column_stack([xy, z])
    return PointCloud(points, shift=np.array([431_000.0, 5_410_000.0, 100.0]), fields=fields)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A survey cloud, its tile store and the COPC files written from each."""
    folder = tmp_path_factory.mktemp("copc")
    cloud = _survey()
    store = store_from_cloud(cloud, folder / "site.zarr", tile_size=40.0)
    from_store = write_copc(store, folder / "store.copc.laz")
    from_cloud = write_copc(cloud, folder / "cloud.copc.laz")
    return {"cloud": cloud, "store": store, "store_copc": from_store, "cloud_copc": from_cloud}


def _read_all(source: CopcSource, fields=()):
    requests = [(i, 0, int(c)) for i, c in enumerate(source.nodes.count)]
    return source.read(requests, fields)


def _sorted(points: np.ndarray, *columns):
    order = np.lexsort(points.T[::-1])
    return (points[order], *(c[order] for c in columns))


@pytest.mark.parametrize("which", ["store_copc", "cloud_copc"])
def test_node_counts_add_up_to_the_header_and_laspy_reads_the_same_points(files, which):
    path = files[which]
    source = CopcSource(path)
    assert isinstance(source, NodeSource)
    las = laspy.read(path)  # as plain LAZ: every point, no hierarchy
    assert source.nodes.n_points == source.n_points == len(las.points) == N
    data = _read_all(source)
    got = np.concatenate([d.points for d in data]).astype(np.float64) + source.shift
    truth = np.column_stack([las.x, las.y, las.z])
    assert np.abs(_sorted(got)[0] - _sorted(truth)[0]).max() < 2e-3  # float32 local frame
    # The ecosystem's reader walks the hierarchy from the root and finds every point.
    with laspy.CopcReader.open(path) as reader:
        queried = reader.query()
        assert len(queried) == N
        assert np.allclose(reader.header.mins, truth.min(axis=0), atol=1e-9)
        assert np.allclose(reader.header.maxs, truth.max(axis=0), atol=1e-9)
        assert reader.copc_info.spacing == pytest.approx(source.nodes.spacing[0])


@pytest.mark.parametrize("which", ["store_copc", "cloud_copc"])
def test_parents_come_first_and_boxes_hold_their_points(files, which):
    source = CopcSource(files[which])
    nodes = source.nodes
    assert len(nodes) >= 5 and not nodes.prefix_ok
    assert nodes.parent[0] == -1 and np.all(nodes.parent[1:] >= 0)  # one root, all linked
    for i in range(1, len(nodes)):
        level, x, y, z = source.voxel_key(i)
        assert source.voxel_key(nodes.parent[i]) == (level - 1, x >> 1, y >> 1, z >> 1)
        assert nodes.spacing[i] == pytest.approx(nodes.spacing[nodes.parent[i]] / 2)
    assert np.all(nodes.count > 0)  # the writer leaves no empty node
    for i, data in enumerate(_read_all(source)):
        assert len(data) == nodes.count[i]
        assert np.all(data.points >= nodes.lo[i] - 1e-3) and np.all(
            data.points <= nodes.hi[i] + 1e-3
        )
    lo, hi = source.bounds
    assert np.all(nodes.lo >= lo - 1e-9) and np.all(nodes.hi <= hi + 1e-9)


def test_fields_come_back_as_written(files):
    cloud, source = files["cloud"], CopcSource(files["cloud_copc"])
    assert set(source.fields) == {
        "classification", "intensity", "rgb", "return_number", "number_of_returns",
    }  # fmt: skip
    assert source.fields["rgb"] == (np.dtype(np.uint8), (3,))
    assert source.class_names["classification"] == ASPRS_CLASS_NAMES
    names = list(source.fields)
    data = _read_all(source, names)
    points = np.concatenate([d.points for d in data]).astype(np.float64) + source.shift
    values = {k: np.concatenate([d.fields[k] for d in data]) for k in names}
    assert values["intensity"].dtype == np.float32 and values["rgb"].dtype == np.uint8
    got = _sorted(points, *(values[k] for k in names))
    truth = _sorted(np.round(cloud.global_points, 3), *(np.asarray(cloud.fields[k]) for k in names))
    assert np.abs(got[0] - truth[0]).max() < 2e-3
    for k, a, b in zip(names, got[1:], truth[1:], strict=True):
        assert np.array_equal(a, b.astype(a.dtype)), k


def test_a_partial_request_and_threads_read_the_same_rows(files):
    source = CopcSource(files["store_copc"])
    requests = [(i, 0, int(c)) for i, c in enumerate(source.nodes.count)]
    serial = source.read(requests, ["classification"])
    with ThreadPoolExecutor(4) as pool:
        parallel = list(pool.map(lambda r: source.read([r], ["classification"])[0], requests))
    for a, b in zip(serial, parallel, strict=True):
        assert np.array_equal(a.points, b.points)
        assert np.array_equal(a.fields["classification"], b.fields["classification"])
    node = int(np.argmax(source.nodes.count))
    part = source.read([(node, 10, 25)], ["rgb"])[0]
    assert np.array_equal(part.points, serial[node].points[10:25]) and part.fields["rgb"].shape == (
        15,
        3,
    )


def test_writing_is_deterministic_and_the_store_and_cloud_files_hold_the_same_points(
    files, tmp_path
):
    again = write_copc(files["store"], tmp_path / "again.copc.laz")
    first, second = CopcSource(files["store_copc"]), CopcSource(again)
    assert np.array_equal(first.nodes.count, second.nodes.count)
    assert np.array_equal(first.nodes.lo, second.nodes.lo)
    cloud = CopcSource(files["cloud_copc"])
    a = np.concatenate([d.points for d in _read_all(first)]) + first.shift
    b = np.concatenate([d.points for d in _read_all(cloud)]) + cloud.shift
    assert np.abs(_sorted(a)[0] - _sorted(b)[0]).max() < 2e-3


def test_a_denser_cloud_gets_a_deeper_octree_with_bounded_nodes(tmp_path):
    cloud = _survey(400_000, seed=5)
    source = CopcSource(write_copc(cloud, tmp_path / "dense.copc.laz"))
    levels = [source.voxel_key(i)[0] for i in range(len(source.nodes))]
    assert max(levels) >= 2
    # Nodes near the target size, not one huge root (a reader draws node by node).
    assert source.nodes.count.max() < 120_000 and source.nodes.count[0] < 60_000


def test_is_copc_and_the_fallback_for_plain_laz(files, tmp_path):
    plain = write_scan(files["cloud"], tmp_path / "plain.laz")
    assert is_copc(files["cloud_copc"]) and not is_copc(plain)
    assert not is_copc(tmp_path / "missing.copc.laz")
    (tmp_path / "junk.copc.laz").write_bytes(b"LASF" + bytes(50))
    assert not is_copc(tmp_path / "junk.copc.laz")
    assert copc_problem(files["cloud_copc"]) is None
    assert "not a COPC file" in copc_problem(plain)
    with pytest.raises(ScanReadError, match="not a COPC file"):
        CopcSource(plain)


def test_cancel_leaves_no_file_and_progress_reaches_the_end(files, tmp_path):
    from processing.errors import OperationCancelled

    seen = []
    write_copc(files["store"], tmp_path / "a.copc.laz", progress=lambda f, m: seen.append(f))
    assert seen[-1] == 1.0 and seen == sorted(seen)
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 2

    with pytest.raises(OperationCancelled):
        write_copc(files["store"], tmp_path / "b.copc.laz", cancel=cancel)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.copc.laz"]


def test_write_scan_writes_copc_for_a_copc_name(files, tmp_path):
    target = write_scan(files["cloud"], tmp_path / "saved.copc.laz")
    assert is_copc(target) and CopcSource(target).n_points == N
    with pytest.raises(ScanWriteError, match="NAME.copc.laz"):
        write_copc(files["cloud"], tmp_path / "wrong.las")


# --- damaged files ---------------------------------------------------------------------
def _root_page(path):
    source = CopcSource(path)
    info = source._info
    return int(info.hierarchy_root_offset), int(info.hierarchy_root_size), source


def _damage(files, tmp_path, change) -> object:
    """A copy of the COPC file with ``change(handle, root_offset, root_size, entries)`` applied."""
    original = files["store_copc"]
    offset, size, _ = _root_page(original)
    target = tmp_path / "damaged.copc.laz"
    shutil.copy(original, target)
    entries = np.frombuffer(original.read_bytes()[offset : offset + size], dtype=ENTRY)
    with open(target, "r+b") as handle:
        change(handle, offset, size, entries)
    return target


def _info_field(handle, position: int, value: int) -> None:
    """Overwrite a uint64 of the COPC info record (after centre, half size, spacing)."""
    handle.seek(0)
    head = handle.read(375)
    header_size = struct.unpack_from("<H", head, 94)[0]
    handle.seek(header_size + 54 + position)
    handle.write(struct.pack("<Q", value))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda h, o, s, e: _info_field(h, 40, 10**12), "runs past the end of the file"),
        (lambda h, o, s, e: _info_field(h, 48, s - 5), "not a whole number"),
        (
            lambda h, o, s, e: (h.seek(o + 28), h.write(struct.pack("<i", int(e[0]["count"]) + 7))),
            "the header declares",
        ),
        (
            lambda h, o, s, e: (h.seek(o + 32 + 16), h.write(struct.pack("<Q", 10**11))),
            "outside the point data",
        ),
        (
            lambda h, o, s, e: (h.seek(o + 32 + 4), h.write(struct.pack("<i", 99))),
            "impossible voxel key",
        ),
        (
            lambda h, o, s, e: (h.seek(o + 28), h.write(struct.pack("<i", -7))),
            "point count of -7",
        ),
        (  # a page entry linking back to the root page: a loop
            lambda h, o, s, e: (h.seek(o + 16), h.write(struct.pack("<Qii", o, s, -1))),
            "linked twice",
        ),
        (
            lambda h, o, s, e: (h.seek(o + 32 + 28), h.write(struct.pack("<i", 2**30))),
            "compression LAZ achieves",
        ),
    ],
    ids=["root-past-end", "root-size", "counts", "chunk-offset", "key", "count", "loop", "bomb"],
)
def test_a_broken_hierarchy_is_refused_at_open_with_one_sentence(files, tmp_path, change, message):
    path = _damage(files, tmp_path, change)
    with pytest.raises(ScanReadError, match=message) as caught:
        CopcSource(path)
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)
    assert copc_problem(path) == caught.value.problem
    assert is_copc(path)  # still looks like COPC: the caller reads it as plain LAZ instead


def test_the_fallback_reads_a_copc_with_a_broken_hierarchy_as_plain_laz(files, tmp_path):
    path = _damage(files, tmp_path, lambda h, o, s, e: _info_field(h, 40, 10**12))
    assert copc_problem(path) is not None
    assert len(read_scan(path)) == N  # the LAZ chunk table is intact


def test_a_node_that_does_not_decompress_fails_at_read_naming_the_node(files, tmp_path):
    _, _, source = _root_page(files["store_copc"])
    node = len(source.nodes) - 1
    key = "-".join(str(v) for v in source.voxel_key(node))
    chunk = source._entries[node]

    def scramble(handle, *_):
        handle.seek(int(chunk["offset"]))
        handle.write(bytes(int(chunk["byte_size"])))

    path = _damage(files, tmp_path, scramble)
    damaged = CopcSource(path)  # the hierarchy itself is sound
    assert damaged.read([(0, 0, 5)])[0].points.shape == (5, 3)
    with pytest.raises(ScanReadError, match=f"node {key} .* does not decompress"):
        damaged.read([(node, 0, int(damaged.nodes.count[node]))])


def test_a_truncated_file_is_refused(files, tmp_path):
    path = tmp_path / "cut.copc.laz"
    data = files["store_copc"].read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ScanReadError):
        CopcSource(path)


# --- importing, the command line, real data ---------------------------------------------
def test_import_scans_reads_a_copc_file_as_laz(files, tmp_path):
    result = import_scans([files["cloud_copc"]], tmp_path / "imported.zarr")
    assert result.n_points == N
    store = TileStore.open(tmp_path / "imported.zarr")
    assert {"classification", "intensity", "rgb"} <= set(store.fields)
    cloud = store.read_all()
    truth = np.round(files["cloud"].global_points, 3)
    assert np.abs(_sorted(cloud.global_points)[0] - _sorted(truth)[0]).max() < 1e-6


def test_the_tiled_commands_write_copc_for_a_copc_name(files, tmp_path):
    from app.cli.tiles_command import write_store

    target = write_store(files["store"], str(tmp_path / "out.copc.laz"))
    assert is_copc(target) and CopcSource(target).n_points == N


def test_a_real_survey_round_trips_through_copc(shared_data, tmp_path):
    cloud = read_scan(shared_data / "pdal/autzen_trim.laz")
    path = write_copc(cloud, tmp_path / "autzen.copc.laz")
    with laspy.CopcReader.open(path) as reader:
        assert len(reader.query()) == len(cloud) == reader.header.point_count
    source = CopcSource(path)
    points = np.concatenate([d.points for d in _read_all(source)]) + source.shift
    assert np.abs(_sorted(points)[0] - _sorted(cloud.global_points)[0]).max() < 0.01
    assert set(source.class_names) == {"classification"}

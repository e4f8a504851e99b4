"""Round trips through every writable format keep coordinates, colours and labels."""

from __future__ import annotations

import hashlib

import laspy
import numpy as np
import pytest

from processing.classes import BUILDING_CLASS_NAMES
from processing.cloud import PointCloud
from processing.errors import ScanWriteError
from processing.io import (
    READ_EXTENSIONS,
    WRITE_EXTENSIONS,
    open_dialog_filter,
    read_scan,
    save_dialog_filter,
    write_scan,
)

UTM = np.array([500000.0, 5000000.0, 0.0])
US_FEET = np.array([6_000_000.0, 2_000_000.0, 0.0])
TEXT_AND_BINARY = (".ply", ".las", ".laz", ".csv", ".txt", ".xyz", ".npz")


def _building_cloud(shift: np.ndarray, n: int = 400, seed: int = 7) -> PointCloud:
    rng = np.random.default_rng(seed)
    # Coordinates on a 1 mm grid plus sub-mm noise: the writer must keep 1 mm.
    local = rng.uniform(0.0, 60.0, (n, 3)) + rng.uniform(-4e-4, 4e-4, (n, 3))
    return PointCloud(
        points=local,
        shift=shift,
        fields={
            "rgb": rng.integers(0, 256, (n, 3)).astype(np.uint8),
            "intensity": rng.integers(0, 60000, n).astype(np.float32),
            "building_class": rng.choice([1, 2, 7, 64, 65, 66, 67], n).astype(np.uint8),
            "confidence": rng.uniform(0, 1, n).astype(np.float32),
        },
        class_names={"building_class": BUILDING_CLASS_NAMES},
        name="facade",
    )


@pytest.mark.parametrize("shift", [UTM, US_FEET], ids=["utm", "us_feet"])
@pytest.mark.parametrize("ext", TEXT_AND_BINARY)
def test_round_trip_keeps_global_coordinates_to_a_millimetre(tmp_path, ext, shift):
    cloud = _building_cloud(shift)
    path = write_scan(cloud, tmp_path / f"out{ext}", label_field="building_class")
    back = read_scan(path)
    assert len(back) == len(cloud)
    assert np.abs(back.global_points - cloud.global_points).max() <= 0.0005 + 1e-9
    # The layer lands in a local frame again (float32-safe for rendering).
    assert np.abs(back.points).max() < 1e4
    assert np.array_equal(back.fields["rgb"], cloud.fields["rgb"])
    assert np.allclose(back.fields["intensity"], cloud.fields["intensity"])
    labels = back.fields["classification" if ext in (".las", ".laz") else "building_class"]
    assert np.array_equal(labels, cloud.fields["building_class"])
    assert back.name == ("facade" if ext == ".npz" else "out")


def test_npz_is_lossless(tmp_path):
    cloud = _building_cloud(UTM).with_field(
        "normals", np.random.default_rng(1).normal(size=(400, 3))
    )
    back = read_scan(write_scan(cloud, tmp_path / "layer.npz"))
    assert np.array_equal(back.points, cloud.points)
    assert np.array_equal(back.shift, cloud.shift)
    for key, values in cloud.fields.items():
        assert back.fields[key].dtype == values.dtype
        assert np.array_equal(back.fields[key], values)
    assert back.class_names == cloud.class_names


def test_second_file_reuses_the_session_shift(tmp_path):
    first = _building_cloud(UTM)
    nearby = PointCloud(points=first.points + 250.0, shift=UTM)
    path = write_scan(nearby, tmp_path / "nearby.las")
    session_shift = np.array([500100.0, 5000100.0, 0.0])
    back = read_scan(path, current_shift=session_shift)
    assert np.array_equal(back.shift, session_shift)
    assert np.abs(back.global_points - nearby.global_points).max() <= 0.0005 + 1e-9


def test_las_upgrades_to_point_format_7_for_codes_above_31(tmp_path):
    cloud = _building_cloud(UTM)
    path = write_scan(cloud, tmp_path / "classes.laz", label_field="building_class")
    with laspy.open(path) as reader:
        assert reader.header.point_format.id == 7
        assert str(reader.header.version) == "1.4"
    no_rgb = cloud.without_field("rgb")
    path = write_scan(no_rgb, tmp_path / "classes6.las", label_field="building_class")
    with laspy.open(path) as reader:
        assert reader.header.point_format.id == 6


def test_las_with_small_codes_stays_las_1_2_and_keeps_fields_as_extra_bytes(tmp_path):
    cloud = _building_cloud(UTM).with_field(
        "building_class", np.random.default_rng(3).choice([1, 2, 6], 400).astype(np.uint8)
    )
    path = write_scan(cloud, tmp_path / "small.las", label_field="building_class")
    las = laspy.read(path)
    assert las.header.point_format.id == 3
    assert "confidence" in las.point_format.extra_dimension_names
    assert np.allclose(las.header.scales, 0.001)
    back = read_scan(path)
    assert np.allclose(back.fields["confidence"], cloud.fields["confidence"])


def test_label_field_replaces_classification_but_keeps_the_original(tmp_path):
    rng = np.random.default_rng(5)
    cloud = _building_cloud(UTM).with_field(
        "classification", rng.choice([2, 6], 400).astype(np.uint8)
    )
    back = read_scan(write_scan(cloud, tmp_path / "l.las", label_field="building_class"))
    assert np.array_equal(back.fields["classification"], cloud.fields["building_class"])
    assert np.array_equal(back.fields["original_classification"], cloud.fields["classification"])


def test_sixteen_bit_colour_is_scaled_down(tmp_path):
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = [0.01] * 3
    las = laspy.LasData(header)
    las.x = np.array([1.0, 2.0, 3.0])
    las.y = np.array([1.0, 2.0, 3.0])
    las.z = np.array([1.0, 2.0, 3.0])
    las.red = np.array([0, 257 * 128, 65535], dtype=np.uint16)
    las.green = np.array([65535, 0, 257], dtype=np.uint16)
    las.blue = np.array([514, 514, 514], dtype=np.uint16)
    path = tmp_path / "colour16.las"
    las.write(path)
    rgb = read_scan(path).fields["rgb"]
    assert rgb.tolist() == [[0, 255, 2], [128, 0, 2], [255, 1, 2]]


def test_atomic_write_leaves_the_old_file_intact_on_failure(tmp_path):
    target = tmp_path / "keep.ply"
    target.write_bytes(b"old contents")
    bad = PointCloud(points=np.zeros((3, 3)), fields={"when": np.array(["a", "b", "c"])})
    with pytest.raises(ScanWriteError, match="keep.ply"):
        write_scan(bad, target)
    assert target.read_bytes() == b"old contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.ply"]


def test_writing_over_the_source_is_refused(tmp_path):
    path = write_scan(_building_cloud(UTM), tmp_path / "scan.laz")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    cloud = read_scan(path)
    with pytest.raises(ScanWriteError, match="read from"):
        write_scan(cloud, path)
    assert hashlib.sha256(path.read_bytes()).hexdigest() == digest


def test_write_errors_name_the_file(tmp_path):
    cloud = _building_cloud(UTM)
    with pytest.raises(ScanWriteError, match="out.pcd"):
        write_scan(cloud, tmp_path / "out.pcd")
    with pytest.raises(ScanWriteError, match="no points"):
        write_scan(cloud.select(np.zeros(len(cloud), bool)), tmp_path / "empty.ply")
    with pytest.raises(ScanWriteError, match="no field 'labels'"):
        write_scan(cloud, tmp_path / "x.las", label_field="labels")
    with pytest.raises(ScanWriteError, match="does not exist"):
        write_scan(cloud, tmp_path / "missing" / "x.ply")
    holes = cloud.with_points(np.where(np.arange(len(cloud))[:, None] == 3, np.nan, cloud.points))
    with pytest.raises(ScanWriteError, match=r"nan\.las.*NaN"):
        write_scan(holes, tmp_path / "nan.las")
    assert not (tmp_path / "nan.las").exists()


def test_ply_field_names_become_single_words(tmp_path):
    cloud = PointCloud(points=np.eye(3), fields={"sky view": np.array([0.5, 1.0, 2.0])})
    back = read_scan(write_scan(cloud, tmp_path / "names.ply"))
    assert back.fields["sky_view"].tolist() == [0.5, 1.0, 2.0]


def test_extension_lists_and_dialog_filters():
    assert {".ply", ".pcd", ".las", ".laz", ".e57", ".xyz", ".txt", ".csv", ".asc", ".pts",
            ".npy", ".npz"} <= set(READ_EXTENSIONS)  # fmt: skip
    assert set(WRITE_EXTENSIONS) == set(TEXT_AND_BINARY)
    opening = open_dialog_filter()
    assert opening.startswith("Point clouds (*.ply ")
    assert "LAS/LAZ (*.las *.laz)" in opening and opening.endswith(";;All files (*)")
    assert "*.e57" in opening and "*.e57" not in save_dialog_filter()
    assert all(f"*{e}" in save_dialog_filter() for e in WRITE_EXTENSIONS)


@pytest.mark.parametrize("ext", [".ply", ".las", ".csv", ".npz"])
def test_fields_of_every_numeric_type_survive(tmp_path, ext):
    rng = np.random.default_rng(2)
    n = 50
    fields = {
        "segment_id": rng.integers(-5, 100_000, n).astype(np.int64),
        "is_ground": rng.random(n) < 0.5,
        "ring": rng.integers(0, 65535, n).astype(np.uint16),
        "deviation": rng.normal(0, 0.01, n),
        "uv": rng.uniform(0, 1, (n, 2)).astype(np.float32),
    }
    cloud = PointCloud(points=rng.uniform(0, 10, (n, 3)), shift=UTM, fields=fields)
    back = read_scan(write_scan(cloud, tmp_path / f"types{ext}"))
    assert np.array_equal(back.fields["segment_id"], fields["segment_id"])
    assert np.array_equal(back.fields["is_ground"].astype(bool), fields["is_ground"])
    assert np.array_equal(back.fields["ring"], fields["ring"])
    assert np.allclose(back.fields["deviation"], fields["deviation"], rtol=1e-9, atol=0)
    uv = (
        back.fields["uv"]
        if ext == ".npz"
        else np.column_stack([back.fields["uv_0"], back.fields["uv_1"]])
    )
    assert np.allclose(uv, fields["uv"], rtol=1e-6, atol=0)

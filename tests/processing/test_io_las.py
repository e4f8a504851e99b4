"""LAS / LAZ reading: survey precision, fields, extra bytes, class names, progress."""

from __future__ import annotations

import laspy
import numpy as np
import pytest

from processing.classes import ASPRS_CLASS_NAMES
from processing.errors import OperationCancelled, ScanReadError
from processing.io import read_scan


def test_coordinates_match_laspy_to_the_last_bit_of_the_integer_grid(shared_data):
    path = shared_data / "pdal/autzen_trim.laz"
    cloud = read_scan(path)
    las = laspy.read(path)
    truth = np.column_stack([las.x, las.y, las.z])
    assert len(cloud) == 110_000
    assert np.abs(cloud.global_points - truth).max() < 1e-6
    assert np.abs(cloud.points[:, :2]).max() < 1e4  # shifted: US feet are in the millions


def test_colour_intensity_and_classes_of_sample_c(shared_data):
    cloud = read_scan(shared_data / "pdal/sample_c.las")
    assert len(cloud) == 14_408
    assert cloud.fields["rgb"].dtype == np.uint8 and cloud.fields["rgb"].shape == (14_408, 3)
    assert cloud.fields["rgb"].max() > 100  # 16-bit colour scaled, not clipped to zero
    assert cloud.fields["intensity"].dtype == np.float32
    classes, counts = np.unique(cloud.fields["classification"], return_counts=True)
    histogram = dict(zip(classes.tolist(), counts.tolist(), strict=True))
    assert histogram[6] == 12_525 and histogram[2] == 1_368 and histogram[3] == 93
    assert cloud.class_names["classification"] == ASPRS_CLASS_NAMES


def test_las_1_4_extra_bytes_become_fields(shared_data):
    path = shared_data / "pdal/las_with_several_extra_byte_bloc.laz"
    cloud = read_scan(path)
    las = laspy.read(path)
    extra = list(las.point_format.extra_dimension_names)
    assert extra
    for name in extra:
        assert np.array_equal(cloud.fields[name], np.asarray(las[name]))
    assert np.array_equal(cloud.fields["nir"], np.asarray(las.nir))
    assert 6 in set(np.unique(cloud.fields["classification"]).tolist())


def test_gps_time_of_the_terrestrial_scan(shared_data):
    cloud = read_scan(shared_data / "pdal/lone-star.laz")
    assert len(cloud) == 518_862
    assert "intensity" in cloud.fields
    extent = cloud.points.max(axis=0) - cloud.points.min(axis=0)
    assert extent.max() < 1000  # a TLS scene, not a continent


def test_progress_is_reported_and_cancel_stops(shared_data):
    path = shared_data / "pdal/autzen_trim.laz"
    seen = []
    read_scan(path, progress=lambda fraction, message: seen.append(fraction))
    assert seen[-1] == 1.0 and seen == sorted(seen)
    with pytest.raises(OperationCancelled):
        read_scan(path, cancel=lambda: True)


def test_truncated_las_is_an_error(tmp_path, shared_data):
    data = (shared_data / "pdal/sample_c.las").read_bytes()
    path = tmp_path / "cut.las"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ScanReadError, match=r"cut\.las"):
        read_scan(path)


def test_corrupt_laz_library_error_becomes_scan_read_error(tmp_path, shared_data):
    data = bytearray((shared_data / "pdal/autzen_trim.laz").read_bytes())
    data[-200_000:] = bytes(200_000)  # zero the tail of the compressed chunks
    path = tmp_path / "broken.laz"
    path.write_bytes(bytes(data))
    with pytest.raises(ScanReadError, match=r"broken\.laz"):
        read_scan(path)


def test_chunked_reading_joins_chunks_exactly(shared_data, monkeypatch):
    import processing.io.las as las_module

    path = shared_data / "pdal/autzen_trim.laz"
    whole = read_scan(path)
    monkeypatch.setattr(las_module, "CHUNK_POINTS", 30_001)  # 4 chunks, ragged last one
    chunked = read_scan(path)
    assert np.array_equal(chunked.points, whole.points)
    for key, values in whole.fields.items():
        assert np.array_equal(chunked.fields[key], values)
    las = laspy.read(path)
    assert np.array_equal(chunked.fields["gps_time"], np.asarray(las.gps_time))
    assert np.array_equal(chunked.fields["intensity"], np.asarray(las.intensity, np.float32))


def test_class_names_of_label_fields_survive_a_las_round_trip(tmp_path):
    import numpy as np

    from processing.cloud import PointCloud
    from processing.io import read_scan, write_scan

    points = np.random.default_rng(0).random((50, 3)) * 10 + [500_000, 4_000_000, 0]
    labels = np.repeat([65, 67], 25).astype(np.int32)
    truth = np.repeat([1, 2], 25).astype(np.int32)
    cloud = PointCloud.from_global(
        points,
        {"building_class": labels, "truth": truth},
        class_names={"building_class": {65: "Wall", 67: "Roof"}, "truth": {1: "a", 2: "b"}},
    )
    back = read_scan(write_scan(cloud, tmp_path / "named.laz", label_field="building_class"))
    # The label went into classification and keeps its names; the extra-bytes label too.
    assert back.class_names["classification"][65] == "Wall"
    assert back.class_names["classification"][2] == "Ground"  # ASPRS names still there
    assert back.class_names["truth"] == {1: "a", 2: "b"}
    np.testing.assert_array_equal(back.fields["classification"], labels)

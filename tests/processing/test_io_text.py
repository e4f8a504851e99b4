"""Text point clouds: delimiters, headers, headerless layouts, comments, NPY arrays."""

from __future__ import annotations

import numpy as np
import pytest

from processing.errors import ScanReadError
from processing.io import read_scan


def _write(tmp_path, name: str, text: str):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("comma.csv", "x,y,z,intensity\n1.5,2,3,10\n4,5,6.25,20\n"),
        ("semicolon.csv", "X;Y;Z;Intensity\n1.5;2;3;10\n4;5;6.25;20\n"),
        ("tab.txt", "X\tY\tZ\tintensity\n1.5\t2\t3\t10\n4\t5\t6.25\t20\n"),
        ("spaces.xyz", "//X Y Z intensity\n1.5   2 3 10\n  4 5 6.25    20\n"),
        ("decimal_comma.csv", "x;y;z;intensity\n1,5;2;3;10\n4;5;6,25;20\n"),
        ("headerless.asc", "# exported\n1.5 2 3 10\n// a comment\n4 5 6.25 20\n"),
    ],
)
def test_delimiters_headers_and_comments(tmp_path, name, text):
    cloud = read_scan(_write(tmp_path, name, text))
    assert cloud.global_points.tolist() == [[1.5, 2, 3], [4, 5, 6.25]]
    assert cloud.fields["intensity"].dtype == np.float32
    assert cloud.fields["intensity"].tolist() == [10, 20]


def test_header_names_colours_classes_and_other_fields(tmp_path):
    text = (
        "z,y,x,red,green,blue,classification,deviation\n3,2,1,255,0,7,6,0.125\n6,5,4,1,2,3,2,-0.5\n"
    )
    cloud = read_scan(_write(tmp_path, "named.csv", text))
    assert cloud.global_points.tolist() == [[1, 2, 3], [4, 5, 6]]  # columns found by name
    assert cloud.fields["rgb"].tolist() == [[255, 0, 7], [1, 2, 3]]
    assert cloud.fields["classification"].dtype.kind == "i"
    assert cloud.fields["classification"].tolist() == [6, 2]
    assert cloud.fields["deviation"].tolist() == [0.125, -0.5]


def test_headerless_six_columns_are_colours(tmp_path):
    cloud = read_scan(_write(tmp_path, "c.xyz", "1 2 3 255 128 0\n4 5 6 0 64 32\n"))
    assert cloud.fields["rgb"].tolist() == [[255, 128, 0], [0, 64, 32]]


def test_headerless_seven_columns_pts_with_count_line(tmp_path):
    text = "2\n1 2 3 -1200 255 128 0\n4 5 6 1800 0 64 32\n"
    cloud = read_scan(_write(tmp_path, "scan.pts", text))
    assert len(cloud) == 2
    assert cloud.fields["intensity"].tolist() == [-1200, 1800]
    assert cloud.fields["rgb"].tolist() == [[255, 128, 0], [0, 64, 32]]


def test_headerless_seven_columns_rgb_then_intensity(tmp_path):
    text = "1 2 3 255 128 0 0.75\n4 5 6 0 64 32 0.5\n"
    cloud = read_scan(_write(tmp_path, "rgbi.txt", text))
    assert cloud.fields["rgb"].tolist() == [[255, 128, 0], [0, 64, 32]]
    assert cloud.fields["intensity"].tolist() == [0.75, 0.5]


def test_other_headerless_columns_become_numbered_fields(tmp_path):
    cloud = read_scan(_write(tmp_path, "five.txt", "1 2 3 0.5 7\n4 5 6 0.25 8\n"))
    assert cloud.fields["field_3"].tolist() == [0.5, 0.25]
    assert cloud.fields["field_4"].tolist() == [7, 8]


def test_survey_coordinates_keep_millimetres(tmp_path):
    text = "500123.4567,5001234.5678,101.0005\n500124.0001,5001235.0002,102.0009\n"
    cloud = read_scan(_write(tmp_path, "utm.csv", text))
    assert np.allclose(
        cloud.global_points,
        [[500123.4567, 5001234.5678, 101.0005], [500124.0001, 5001235.0002, 102.0009]],
        atol=1e-6,
        rtol=0,
    )
    assert np.abs(cloud.points).max() < 1e4


@pytest.mark.parametrize(
    "text",
    [
        "hello world\nthis is not a cloud\n",
        "1 2 3\n4 five 6\n",
        "1 2\n3 4\n",
        "# only\n# comments\n",
    ],
)
def test_garbage_text_is_a_scan_read_error(tmp_path, text):
    path = _write(tmp_path, "junk.txt", text)
    with pytest.raises(ScanReadError, match=r"junk\.txt"):
        read_scan(path)


def test_npy_arrays(tmp_path):
    xyz_rgb = np.array([[1.0, 2, 3, 255, 0, 10], [4, 5, 6, 1, 2, 3]])
    np.save(tmp_path / "colour.npy", xyz_rgb)
    cloud = read_scan(tmp_path / "colour.npy")
    assert cloud.fields["rgb"].tolist() == [[255, 0, 10], [1, 2, 3]]
    np.save(tmp_path / "extra.npy", np.array([[1.0, 2, 3, 0.5], [4, 5, 6, 0.25]]))
    assert read_scan(tmp_path / "extra.npy").fields["field_3"].tolist() == [0.5, 0.25]
    np.save(tmp_path / "flat.npy", np.arange(10.0))
    with pytest.raises(ScanReadError, match=r"flat\.npy.*\(N, 3\+\)"):
        read_scan(tmp_path / "flat.npy")


def test_npy_with_objects_is_refused_without_unpickling(tmp_path):
    np.save(tmp_path / "objects.npy", np.array([[1, 2, 3], [4, "x", None]], dtype=object))
    with pytest.raises(ScanReadError, match=r"objects\.npy"):
        read_scan(tmp_path / "objects.npy")

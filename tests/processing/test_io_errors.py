"""Bad input gives ScanReadError naming the file; input files are never modified."""

from __future__ import annotations

import hashlib

import laspy
import numpy as np
import pytest

from processing.errors import ScanReadError, ScanWriteError
from processing.io import read_scan, write_scan

PLY_HEADER = "ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"


def test_missing_file(tmp_path):
    with pytest.raises(ScanReadError, match=r"absent\.las.*does not exist"):
        read_scan(tmp_path / "absent.las")


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".las", ".laz", ".e57", ".xyz", ".npz"])
def test_empty_file(tmp_path, ext):
    path = tmp_path / f"empty{ext}"
    path.touch()
    with pytest.raises(ScanReadError, match=r"empty\..*empty \(0 bytes\)"):
        read_scan(path)


def test_zero_points(tmp_path):
    path = tmp_path / "none.ply"
    path.write_text(PLY_HEADER.format(n=0))
    with pytest.raises(ScanReadError, match=r"none\.ply.*no points"):
        read_scan(path)
    pcd = tmp_path / "none.pcd"
    pcd.write_text("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                   "WIDTH 0\nHEIGHT 1\nPOINTS 0\nDATA binary\n")  # fmt: skip
    with pytest.raises(ScanReadError, match=r"none\.pcd.*no points"):
        read_scan(pcd)
    las = tmp_path / "none.las"
    laspy.LasData(laspy.LasHeader(point_format=3, version="1.2")).write(las)
    with pytest.raises(ScanReadError, match=r"none\.las.*no points"):
        read_scan(las)


def test_unknown_extension_and_unknown_content(tmp_path):
    path = tmp_path / "scan.dwg"
    path.write_bytes(b"\x01\x02 binary junk")
    with pytest.raises(ScanReadError, match=r"scan\.dwg.*unknown point-cloud format"):
        read_scan(path)


def test_binary_extension_with_text_content(tmp_path):
    path = tmp_path / "fake.las"
    path.write_text("1 2 3\n")
    with pytest.raises(ScanReadError, match=r"fake\.las.*not a LAS/LAZ file"):
        read_scan(path)


def read_scan_text(folder):
    path = folder / "small.xyz"
    path.write_text("1 2 3\n4 5 6\n7 8 10\n")
    return read_scan(path)


def test_content_wins_when_the_extension_lies(tmp_path):
    path = tmp_path / "really_a_ply.txt"
    path.write_text(PLY_HEADER.format(n=2) + "1 2 3\n4 5 6\n")
    assert read_scan(path).global_points.tolist() == [[1, 2, 3], [4, 5, 6]]
    cloud = read_scan(path)
    las_named_npz = write_scan(cloud.replace(source=None), tmp_path / "x.npz")
    renamed = las_named_npz.rename(tmp_path / "x.pcd")
    assert len(read_scan(renamed)) == 2
    # ...and the user is told the name is wrong.
    assert read_scan(path).notes == (
        "really_a_ply.txt is a PLY file despite its '.txt' extension; it was read as PLY.",
    )
    assert read_scan(renamed).notes[-1].startswith("x.pcd is a NPZ file")


def test_write_refused_by_the_file_system_is_our_error(tmp_path, monkeypatch):
    import tempfile

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    cloud = read_scan_text(tmp_path)
    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    with pytest.raises(ScanWriteError, match=r"out\.ply.*refused the write.*Permission denied"):
        write_scan(cloud, tmp_path / "out.ply")


def test_las_sniffed_under_another_extension(tmp_path, shared_data):
    path = tmp_path / "warsaw.ply"
    path.write_bytes((shared_data / "pdal/warsaw_small.las").read_bytes())
    assert len(read_scan(path)) == 3000


def test_nan_points_are_dropped_and_all_nan_is_an_error(tmp_path):
    some = tmp_path / "some_nan.xyz"
    some.write_text("1 2 3 5\nnan 2 3 6\n4 inf 6 7\n7 8 9 8\n")
    cloud = read_scan(some)
    assert cloud.global_points.tolist() == [[1, 2, 3], [7, 8, 9]]
    assert cloud.fields["intensity"].tolist() == [5, 8]
    # The user is told what was skipped, naming the file.
    assert cloud.notes == (
        "2 of 4 points in some_nan.xyz had NaN or infinite coordinates and were skipped.",
    )
    clean = tmp_path / "clean.xyz"
    clean.write_text("1 2 3\n4 5 6\n")
    assert read_scan(clean).notes == ()
    every = tmp_path / "all_nan.ply"
    every.write_text(PLY_HEADER.format(n=2) + "nan nan nan\ninf 1 2\n")
    with pytest.raises(ScanReadError, match=r"all_nan\.ply.*no point has finite"):
        read_scan(every)


def test_npz_without_points_and_with_bad_shapes(tmp_path):
    np.savez(tmp_path / "nopoints.npz", values=np.zeros(3))
    with pytest.raises(ScanReadError, match=r"nopoints\.npz.*no 'points'"):
        read_scan(tmp_path / "nopoints.npz")
    np.savez(tmp_path / "flat.npz", points=np.zeros(5))
    with pytest.raises(ScanReadError, match=r"flat\.npz"):
        read_scan(tmp_path / "flat.npz")
    np.savez(tmp_path / "mismatch.npz", points=np.zeros((4, 3)), rgb=np.zeros((3, 3), np.uint8))
    with pytest.raises(ScanReadError, match=r"mismatch\.npz.*'rgb'"):
        read_scan(tmp_path / "mismatch.npz")


def test_a_directory_is_not_a_scan(tmp_path):
    folder = tmp_path / "folder.las"
    folder.mkdir()
    with pytest.raises(ScanReadError, match="not a file"):
        read_scan(folder)


def test_reading_never_modifies_the_input(shared_data):
    names = ["pdal/autzen_trim.laz", "pcl/table_scene_mug_stereo_textured.pcd",
             "stanford-bunny/bun_zipper_res2.ply", "e57-pye57/pumpAVisualReferenceImage.e57"]  # fmt: skip
    for name in names:
        path = shared_data / name
        before = (hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns)
        read_scan(path)
        assert (hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns) == before


def test_ascii_ply_cut_mid_line_is_reported_as_truncated(tmp_path):
    rows = "".join(f"{i} {i + 1} {i + 2}\n" for i in range(50))
    whole = PLY_HEADER.format(n=50) + rows
    path = tmp_path / "cut.ply"
    path.write_text(whole[: len(whole) - 200])  # stops in the middle of a vertex line
    with pytest.raises(ScanReadError, match=r"cut\.ply.*truncated: 50 vertices declared"):
        read_scan(path)


@pytest.mark.parametrize("name", ["design.obj", "building.ifc", "part.stl"])
def test_a_design_model_opened_as_a_scan_says_where_it_belongs(tmp_path, name):
    path = tmp_path / name
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ScanReadError, match=rf"{name}.*design model, not a scan.*Load model"):
        read_scan(path)

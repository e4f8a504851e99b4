"""PCD reading (ascii, binary, binary_compressed) and the LZF decoder."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest

from processing.errors import ScanReadError
from processing.io import read_scan
from processing.io.lzf import LzfError, lzf_decompress

PCD_COUNTS = {
    "pcl/bun0.pcd": 397,
    "pcl/bun4.pcd": 361,
    "pcl/office1_keypoints.pcd": 1318,
    "pcl/office2_keypoints.pcd": 1123,
    "pcl/table_scene_mug_stereo_textured.pcd": 209_280,
    "pcl-data/samp11-utm.pcd": 38_010,
    "pcl-data/samp11-utm-ground.pcd": 21_786,
}


@pytest.mark.parametrize("name", sorted(PCD_COUNTS))
def test_pcl_files_have_their_documented_point_counts(shared_data, name):
    cloud = read_scan(shared_data / name)
    assert len(cloud) == PCD_COUNTS[name]
    assert np.isfinite(cloud.points).all()


def test_bunny_ascii_keeps_normals_and_curvature(shared_data):
    cloud = read_scan(shared_data / "pcl/bun0.pcd")
    assert cloud.fields["normals"].shape == (397, 3)
    assert np.allclose(np.linalg.norm(cloud.fields["normals"], axis=1), 1.0, atol=1e-3)
    assert cloud.fields["curvature"].shape == (397,)
    first = cloud.global_points[0]
    assert np.allclose(first, [0.0054215998, 0.11349, 0.040748999], atol=1e-7)


def test_binary_keypoints_have_intensity(shared_data):
    cloud = read_scan(shared_data / "pcl/office1_keypoints.pcd")
    assert cloud.fields["intensity"].dtype == np.float32
    extent = cloud.points.max(axis=0) - cloud.points.min(axis=0)
    assert 10 < extent[:2].max() < 30  # an office of about 21 x 15 m


def test_compressed_organised_table_scene_drops_nan_and_unpacks_rgb(shared_data):
    start = time.perf_counter()
    cloud = read_scan(shared_data / "pcl/table_scene_mug_stereo_textured.pcd")
    assert time.perf_counter() - start < 5.0
    rgb = cloud.fields["rgb"]
    assert rgb.shape == (209_280, 3) and rgb.dtype == np.uint8
    # Values checked against Open3D's reader of the same file (first finite pixels).
    assert rgb[:3].tolist() == [[67, 67, 62], [68, 68, 66], [68, 68, 66]]
    assert len(np.unique(rgb, axis=0)) > 200
    assert cloud.points[:, 2].min() > 0  # stereo depth in front of the camera


def test_samp11_is_in_utm_and_the_ground_is_a_subset(shared_data):
    full = read_scan(shared_data / "pcl-data/samp11-utm.pcd")
    ground = read_scan(shared_data / "pcl-data/samp11-utm-ground.pcd", current_shift=full.shift)
    assert np.array_equal(ground.shift, full.shift)
    assert 500_000 < full.shift[0] < 520_000 and full.shift[1] > 5_000_000
    present = {tuple(p) for p in np.round(full.points, 2)}
    assert all(tuple(p) in present for p in np.round(ground.points[:500], 2))


def _pcd_header(kind: str, fields="x y z rgb", size="4 4 4 4", type_="F F F F", count="1 1 1 1",
                width=2, height=1) -> bytes:  # fmt: skip
    return (
        f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\n"
        f"TYPE {type_}\nCOUNT {count}\nWIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {width * height}\nDATA {kind}\n"
    ).encode()


def _packed(r: int, g: int, b: int) -> float:
    return float(np.array([(r << 16) | (g << 8) | b], dtype=np.uint32).view(np.float32)[0])


def test_ascii_pcd_with_packed_rgb_and_nan(tmp_path):
    body = f"1 2 3 {_packed(10, 20, 30)!r}\nnan nan nan {_packed(1, 2, 3)!r}\n"
    path = tmp_path / "a.pcd"
    path.write_bytes(_pcd_header("ascii") + body.encode())
    cloud = read_scan(path)
    assert cloud.global_points.tolist() == [[1, 2, 3]]
    assert cloud.fields["rgb"].tolist() == [[10, 20, 30]]


def test_binary_compressed_pcd_written_by_hand(tmp_path):
    # Structure of arrays: all x, then all y, z, rgb; stored as one literal LZF run each.
    soa = np.concatenate(
        [
            np.array([1, 4], "<f4"),
            np.array([2, 5], "<f4"),
            np.array([3, 6], "<f4"),
            np.array([0x0A141E, 0xFF0000], "<u4").view("<f4"),
        ]  # fmt: skip
    ).tobytes()
    compressed = b""
    for start in range(0, len(soa), 32):
        run = soa[start : start + 32]
        compressed += bytes([len(run) - 1]) + run
    path = tmp_path / "c.pcd"
    path.write_bytes(
        _pcd_header("binary_compressed")
        + struct.pack("<II", len(compressed), len(soa))
        + compressed
    )
    cloud = read_scan(path)
    assert cloud.global_points.tolist() == [[1, 2, 3], [4, 5, 6]]
    assert cloud.fields["rgb"].tolist() == [[10, 20, 30], [255, 0, 0]]


def test_truncated_binary_pcd_is_an_error(tmp_path):
    path = tmp_path / "cut.pcd"
    points = np.arange(8, dtype="<f4").tobytes()
    path.write_bytes(_pcd_header("binary", fields="x y z", size="4 4 4", type_="F F F",
                                 count="1 1 1", width=4) + points)  # fmt: skip
    with pytest.raises(ScanReadError, match=r"cut\.pcd.*truncated"):
        read_scan(path)


def test_lzf_literals_and_back_references():
    assert lzf_decompress(bytes([2]) + b"abc" + bytes([0x20, 0x02]), 6) == b"abcabc"
    # Overlapping reference (distance 1, length 9): run-length expansion.
    assert lzf_decompress(bytes([0]) + b"z" + bytes([0xE0, 0x00, 0x00]), 10) == b"z" * 10
    with pytest.raises(LzfError):
        lzf_decompress(bytes([5]) + b"ab", 6)
    with pytest.raises(LzfError):
        lzf_decompress(bytes([0x20, 0x10]), 3)


def test_pcd_with_leading_comments_is_recognised_even_as_txt(tmp_path):
    text = "# made by a script\n# second comment\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n"
    text += "TYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n"
    for name in ("commented.pcd", "commented.txt"):
        path = tmp_path / name
        path.write_text(text)
        assert read_scan(path).global_points.tolist() == [[1, 2, 3]]

"""PLY reading: ascii, binary little and big endian, extra properties, faces skipped."""

from __future__ import annotations

import numpy as np
import pytest

from processing.errors import ScanReadError
from processing.io import read_scan

VERTICES = np.array(
    [[500000.125, 5000000.25, 12.5], [500001.5, 5000002.75, 13.0], [500003.0, 5000001.0, 14.25]]
)
COLOURS = np.array([[255, 0, 10], [0, 128, 255], [7, 8, 9]], dtype=np.uint8)
NORMALS = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
LABELS = np.array([2, 6, 65], dtype=np.int32)
CONFIDENCE = np.array([0.5, 0.25, 1.0], dtype=np.float32)

HEADER = """ply
format {fmt} 1.0
comment made by hand for a test
element vertex 3
property double x
property double y
property double z
property uchar red
property uchar green
property uchar blue
property uchar alpha
property float nx
property float ny
property float nz
property int label
property float confidence
element face 1
property list uchar int vertex_indices
end_header
"""


def _binary_body(order: str) -> bytes:
    dtype = np.dtype(
        [
            ("x", "f8"),
            ("y", "f8"),
            ("z", "f8"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
            ("alpha", "u1"),
            ("nx", "f4"),
            ("ny", "f4"),
            ("nz", "f4"),
            ("label", "i4"),
            ("confidence", "f4"),
        ]  # fmt: skip
    ).newbyteorder(order)
    table = np.zeros(3, dtype=dtype)
    for i, axis in enumerate("xyz"):
        table[axis] = VERTICES[:, i]
    for i, colour in enumerate(("red", "green", "blue")):
        table[colour] = COLOURS[:, i]
    table["alpha"] = 255
    for i, axis in enumerate(("nx", "ny", "nz")):
        table[axis] = NORMALS[:, i]
    table["label"] = LABELS
    table["confidence"] = CONFIDENCE
    face = np.array([3], dtype="u1").tobytes() + np.array([0, 1, 2], dtype=order + "i4").tobytes()
    return table.tobytes() + face


def _check(cloud) -> None:
    assert len(cloud) == 3
    assert np.allclose(cloud.global_points, VERTICES, atol=1e-9, rtol=0)
    assert np.array_equal(cloud.fields["rgb"], COLOURS)
    assert np.allclose(cloud.fields["normals"], NORMALS)
    assert cloud.fields["label"].tolist() == LABELS.tolist()
    assert np.allclose(cloud.fields["confidence"], CONFIDENCE)
    assert "alpha" not in cloud.fields
    assert sorted(cloud.fields) == ["confidence", "label", "normals", "rgb"]


@pytest.mark.parametrize(
    ("fmt", "order"), [("binary_little_endian", "<"), ("binary_big_endian", ">")]
)
def test_binary_ply_keeps_every_vertex_property(tmp_path, fmt, order):
    path = tmp_path / "scan.ply"
    path.write_bytes(HEADER.format(fmt=fmt).encode() + _binary_body(order))
    cloud = read_scan(path)
    _check(cloud)
    assert cloud.name == "scan" and cloud.source == path


def test_ascii_ply_with_faces_loads_its_vertices(tmp_path):
    lines = [
        " ".join(
            [
                *(f"{v:.6f}" for v in VERTICES[i]),
                *map(str, COLOURS[i]),
                "255",
                *(f"{v:g}" for v in NORMALS[i]),
                str(LABELS[i]),
                f"{CONFIDENCE[i]:g}",
            ]  # fmt: skip
        )
        for i in range(3)
    ]
    path = tmp_path / "mesh.ply"
    path.write_text(HEADER.format(fmt="ascii") + "\n".join(lines) + "\n3 0 1 2\n")
    _check(read_scan(path))


def test_ascii_ply_with_crlf_and_diffuse_colours(tmp_path):
    text = (
        "ply\r\nformat ascii 1.0\r\nelement vertex 2\r\nproperty float x\r\nproperty float y\r\n"
        "property float z\r\nproperty uchar diffuse_red\r\nproperty uchar diffuse_green\r\n"
        "property uchar diffuse_blue\r\nend_header\r\n1 2 3 10 20 30\r\n4 5 6 40 50 60\r\n"
    )
    path = tmp_path / "diffuse.ply"
    path.write_bytes(text.encode())
    cloud = read_scan(path)
    assert cloud.global_points.tolist() == [[1, 2, 3], [4, 5, 6]]
    assert cloud.fields["rgb"].tolist() == [[10, 20, 30], [40, 50, 60]]


def test_element_before_vertices_is_skipped_in_binary(tmp_path):
    header = (
        "ply\nformat binary_little_endian 1.0\nelement camera 1\nproperty float view_px\n"
        "element vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "property ushort intensity\nend_header\n"
    )
    vertices = np.array(
        [(1, 2, 3, 100), (4, 5, 6, 200)],
        dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<u2")],
    )
    path = tmp_path / "cam.ply"
    path.write_bytes(header.encode() + np.float32(9.5).tobytes() + vertices.tobytes())
    cloud = read_scan(path)
    assert cloud.global_points.tolist() == [[1, 2, 3], [4, 5, 6]]
    assert cloud.fields["intensity"].dtype == np.float32
    assert cloud.fields["intensity"].tolist() == [100, 200]


def test_truncated_binary_ply_is_an_error(tmp_path):
    path = tmp_path / "cut.ply"
    body = _binary_body("<")
    path.write_bytes(HEADER.format(fmt="binary_little_endian").encode() + body[:60])
    with pytest.raises(ScanReadError, match=r"cut\.ply.*truncated"):
        read_scan(path)


def test_ascii_ply_with_too_few_vertex_lines_is_truncated(tmp_path):
    path = tmp_path / "short.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n1 2 3\n4 5 6\n"
    )
    with pytest.raises(ScanReadError, match="truncated"):
        read_scan(path)


def test_ply_without_coordinates_is_an_error(tmp_path):
    path = tmp_path / "noxyz.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float u\nend_header\n1\n")
    with pytest.raises(ScanReadError, match="no x, y, z"):
        read_scan(path)

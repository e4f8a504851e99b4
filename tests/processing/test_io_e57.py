"""E57 reading: the pump scan, and a two-scan file with poses written by pye57."""

from __future__ import annotations

import numpy as np
import pye57
import pytest

from processing.errors import ScanReadError
from processing.io import read_e57_scans, read_scan
from processing.io.e57 import quaternion_matrix, spherical_to_cartesian


def test_pump_scan_has_colour_and_intensity(shared_data):
    cloud = read_scan(shared_data / "e57-pye57/pumpAVisualReferenceImage.e57")
    assert len(cloud) == 155_201
    assert cloud.fields["rgb"].shape == (155_201, 3) and cloud.fields["rgb"].dtype == np.uint8
    assert cloud.fields["rgb"].max() > 100
    assert cloud.fields["intensity"].dtype == np.float32
    assert np.ptp(cloud.fields["intensity"]) > 0
    ranges = np.linalg.norm(cloud.global_points, axis=1)
    assert 1.5 < np.median(ranges) < 6.0  # the documented 2-5.4 m range
    assert "scan_index" not in cloud.fields  # a single scan


def _scan(rng: np.random.Generator, n: int, invalid: int) -> dict[str, np.ndarray]:
    state = np.zeros(n, dtype=np.int8)
    state[:invalid] = 2
    return {
        "cartesianX": rng.uniform(-5, 5, n),
        "cartesianY": rng.uniform(-5, 5, n),
        "cartesianZ": rng.uniform(0, 3, n),
        "intensity": rng.uniform(0, 1, n),
        "colorRed": rng.integers(0, 256, n).astype(np.uint8),
        "colorGreen": rng.integers(0, 256, n).astype(np.uint8),
        "colorBlue": rng.integers(0, 256, n).astype(np.uint8),
        "cartesianInvalidState": state,
    }


@pytest.fixture()
def two_scans(tmp_path):
    rng = np.random.default_rng(11)
    first, second = _scan(rng, 120, invalid=20), _scan(rng, 80, invalid=5)
    path = tmp_path / "station.e57"
    half = np.sqrt(0.5)
    with pye57.E57(str(path), mode="w") as e57:
        e57.write_scan_raw(first, name="north", rotation=np.array([1.0, 0, 0, 0]),
                           translation=np.array([500000.0, 5000000.0, 10.0]))  # fmt: skip
        # 90 degrees about z: (x, y, z) -> (-y, x, z), then 30 m east.
        e57.write_scan_raw(second, name="south", rotation=np.array([half, 0, 0, half]),
                           translation=np.array([500030.0, 5000000.0, 10.0]))  # fmt: skip
    return path, first, second


def _expected(scan, rotate: bool, east: float) -> np.ndarray:
    valid = scan["cartesianInvalidState"] == 0
    # pye57 stores single-precision coordinates: compare with what it stored.
    x, y, z = (scan[f"cartesian{a}"][valid].astype(np.float32).astype(np.float64) for a in "XYZ")
    if rotate:
        x, y = -y, x
    return np.column_stack([x + 500000.0 + east, y + 5000000.0, z + 10.0])


def test_every_scan_is_merged_with_its_pose_and_invalid_points_dropped(two_scans):
    path, first, second = two_scans
    cloud = read_scan(path)
    assert len(cloud) == 100 + 75
    assert cloud.fields["scan_index"].tolist() == [0] * 100 + [1] * 75
    expected = np.vstack([_expected(first, False, 0.0), _expected(second, True, 30.0)])
    assert np.abs(cloud.global_points - expected).max() < 1e-3
    assert np.abs(cloud.points).max() < 1e4  # shifted to a local frame
    valid = first["cartesianInvalidState"] == 0
    assert cloud.fields["rgb"][:100, 0].tolist() == first["colorRed"][valid].tolist()
    assert np.allclose(cloud.fields["intensity"][:100], first["intensity"][valid], atol=1e-6)


def test_read_e57_scans_gives_one_layer_per_scan_in_one_frame(two_scans):
    path, first, second = two_scans
    north, south = read_e57_scans(path)
    assert (len(north), len(south)) == (100, 75)
    assert north.name == "station/north" and south.name == "station/south"
    assert np.array_equal(north.shift, south.shift)
    assert np.abs(south.global_points - _expected(second, True, 30.0)).max() < 1e-3


def test_quaternion_matrix_is_a_rotation():
    rotation = quaternion_matrix(0.9, 0.1, -0.3, 0.2)  # not unit: normalised first
    assert np.allclose(rotation @ rotation.T, np.eye(3))
    assert np.isclose(np.linalg.det(rotation), 1.0)
    assert np.allclose(quaternion_matrix(np.sqrt(0.5), 0, 0, np.sqrt(0.5)) @ [1, 0, 0], [0, 1, 0])


def test_spherical_coordinates_follow_the_e57_convention():
    xyz = spherical_to_cartesian(
        np.array([2.0, 3.0, 1.0]), np.array([0.0, np.pi / 2, 0.0]), np.array([0.0, 0.0, np.pi / 2])
    )
    assert np.allclose(xyz, [[2, 0, 0], [0, 3, 0], [0, 0, 1]])


def test_not_an_e57_file(tmp_path):
    path = tmp_path / "fake.e57"
    path.write_bytes(b"ASTM-E57" + bytes(2000))
    with pytest.raises(ScanReadError, match=r"fake\.e57"):
        read_scan(path)
    with pytest.raises(ScanReadError, match=r"fake\.e57"):
        read_e57_scans(path)

"""Real registration pairs from shared/data with their ground truth: "auto" needs no initial guess."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from processing.io import read_scan
from processing.registration import register, registration_accuracy, transform_points


def _bunny_pose(conf_path, name: str) -> np.ndarray:
    """The pose of one scan in bun.conf, applied as p_world = R(q)^T p + t (MANIFEST)."""
    for line in conf_path.read_text().splitlines():
        parts = line.split()
        if parts[:2] == ["bmesh", name]:
            tx, ty, tz, qx, qy, qz, qw = map(float, parts[2:9])
            pose = np.eye(4)
            pose[:3, :3] = Rotation.from_quat([qx, qy, qz, qw]).as_matrix().T
            pose[:3, 3] = [tx, ty, tz]
            return pose
    raise AssertionError(f"{name} not in {conf_path}")


@pytest.fixture(scope="module")
def bunny(shared_data):
    folder = shared_data / "stanford-bunny"
    source, target = read_scan(folder / "bun045.ply"), read_scan(folder / "bun000.ply")
    conf = folder / "bun.conf"
    # source -> world -> target frame.
    truth = np.linalg.inv(_bunny_pose(conf, "bun000.ply")) @ _bunny_pose(conf, "bun045.ply")
    return source, target, truth


def test_bunny_pose_convention_aligns_the_scans(bunny):
    source, target, truth = bunny
    distances, _ = cKDTree(target.global_points).query(
        transform_points(source.global_points, truth)
    )
    assert np.median(distances) < 0.001  # 0.33 mm measured; the other readings give > 25 mm


def test_auto_registers_the_bunny_without_initial_guess(bunny):
    source, target, truth = bunny
    result = register(source, target, "auto", rng=0)
    accuracy = registration_accuracy(source, result.transform, truth)
    assert accuracy.rotation_deg < 2.0, accuracy
    assert accuracy.translation < 0.005, accuracy  # 5 mm on a 0.2 m bunny
    assert result.fitness > 0.8


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_auto_registers_the_office_keypoints_without_initial_guess(shared_data, seed):
    folder = shared_data / "pcl"
    source = read_scan(folder / "office1_keypoints.pcd")
    target = read_scan(folder / "office2_keypoints.pcd")
    truth = np.loadtxt(folder / "office1_to_office2_groundtruth.txt", comments="#")
    result = register(source, target, "auto", rng=seed)
    accuracy = registration_accuracy(source, result.transform, truth)
    # PCL's own test accepts 0.1745 rad and 1 m; keypoints are not the same points.
    assert accuracy.rotation_deg < np.degrees(0.1745), accuracy
    assert accuracy.translation < 1.0, accuracy

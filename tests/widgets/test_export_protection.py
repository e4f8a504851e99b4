"""In the window, no export replaces a file the session has read; projects still save over
themselves."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from processing.cloud import PointCloud
from processing.io import write_scan
from tests.widgets.conftest import wait_idle


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _scan(path: Path, seed: int) -> Path:
    points = np.random.default_rng(seed).random((2_000, 3)) * 10.0
    return write_scan(PointCloud(points), path)


def _open(qtbot, window, path: Path, n_layers: int) -> None:
    window.open_files([path])
    qtbot.waitUntil(lambda: len(window.state.layers) == n_layers, timeout=30_000)
    wait_idle(qtbot, window)


def _expect_refused(qtbot, window, target: Path, source: Path) -> None:
    wait_idle(qtbot, window)
    qtbot.waitUntil(lambda: window.last_error is not None, timeout=5_000)
    _title, message = window.last_error
    assert f"Cannot write {target}" in message and str(source) in message
    assert "input file" in message and not message.startswith("Unexpected")


def test_exporting_a_layer_over_another_layers_file_is_refused(qtbot, window, tmp_path):
    tmp_path = tmp_path / "scans"  # the window's settings file lives in tmp_path itself
    tmp_path.mkdir()
    first, second = _scan(tmp_path / "first.laz", 1), _scan(tmp_path / "second.laz", 2)
    _open(qtbot, window, first, 1)
    _open(qtbot, window, second, 2)
    before = _digest(first)
    window.controller.export_layer(window.state.layers[-1].id, first)
    _expect_refused(qtbot, window, first, first)
    assert _digest(first) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["first.laz", "second.laz"]
    assert len(window.state.layers) == 2


def test_exporting_over_the_design_model_or_a_link_to_a_scan_is_refused(qtbot, window, tmp_path):
    scan = _scan(tmp_path / "scan.ply", 3)
    _open(qtbot, window, scan, 1)
    mesh = tmp_path / "design.ply"
    mesh.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\n"
        "property double z\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0\n10 0 0\n0 10 0\n3 0 1 2\n"
    )
    window.controller.load_design_model(mesh)
    qtbot.waitUntil(lambda: window.state.design_model is not None, timeout=30_000)
    wait_idle(qtbot, window)
    assert window.last_error is None
    before = _digest(mesh)
    window.controller.export_layer(window.state.current_id, mesh)
    _expect_refused(qtbot, window, mesh, mesh)
    assert _digest(mesh) == before

    window.last_error = None
    link = tmp_path / "link.ply"
    link.symlink_to(scan)
    before = _digest(scan)
    layer = window.state.current_layer
    moved = layer.cloud.with_points(layer.cloud.points + 1.0).replace(source=None)
    window.controller.add_cloud(moved, "Moved copy")
    window.controller.export_layer(window.state.current_id, link)
    _expect_refused(qtbot, window, link, scan)
    assert _digest(scan) == before and link.is_symlink()


def test_a_project_is_saved_again_over_itself(qtbot, window, tmp_path):
    scan = _scan(tmp_path / "scan.laz", 4)
    _open(qtbot, window, scan, 1)
    folder = tmp_path / "project"
    window.controller.save_project(folder)
    wait_idle(qtbot, window)
    window.controller.open_project(folder)
    qtbot.waitUntil(lambda: len(window.state.layers) == 1, timeout=30_000)
    wait_idle(qtbot, window)
    window.controller.save_project(folder)
    wait_idle(qtbot, window)
    assert window.last_error is None
    assert (folder / "layer_000.npz").is_file()
    # An export next to the project, and to a fresh name, still works.
    window.controller.export_layer(window.state.current_id, tmp_path / "copy.laz")
    wait_idle(qtbot, window)
    assert window.last_error is None and (tmp_path / "copy.laz").is_file()


def test_a_screenshot_through_a_link_to_a_loaded_scan_is_refused(qtbot, window, tmp_path):
    tmp_path = tmp_path / "scans"
    tmp_path.mkdir()
    scan = _scan(tmp_path / "scan.laz", 4)
    _open(qtbot, window, scan, 1)
    link = tmp_path / "view.png"
    link.symlink_to(scan)
    before = _digest(scan)
    window.export_screenshot(link)
    _expect_refused(qtbot, window, link, scan)
    assert _digest(scan) == before and link.is_symlink()
    # A plain screenshot is still written, whole, with no temporary file beside it.
    window.last_error = None
    window.export_screenshot(tmp_path / "plain.png")
    assert window.last_error is None
    assert (tmp_path / "plain.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.png", "scan.laz", "view.png"]

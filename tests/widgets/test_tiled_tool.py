"""Tiled projects in the real window: large-file offer, LOD view, tiled distance map on Dask."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QDialogButtonBox, QMessageBox

from tests.widgets.conftest import wait_idle

HALL_POINTS = 240_000
SHOTS = Path("/work/notes/shots")


def hall_cloud(n: int = HALL_POINTS):
    """A 60 x 40 x 10 m hall (four walls and a floor) with 1 cm noise."""
    from processing.cloud import PointCloud

    rng = np.random.default_rng(5)
    side = rng.integers(0, 5, n)
    u, v, w = rng.random(n), rng.random(n), rng.random(n) * 10.0
    points = np.column_stack([u * 60.0, v * 40.0, np.zeros(n)])
    points[side == 0, 0] = 0.0
    points[side == 1, 0] = 60.0
    points[side == 2, 1] = 0.0
    points[side == 3, 1] = 40.0
    points[side < 4, 2] = w[side < 4]
    points += rng.normal(0.0, 0.01, (n, 3))
    return PointCloud(points, name="hall")


def hall_model():
    """The hall's design: floor and four walls as triangles (no shift)."""
    from processing.models import DesignModel

    x, y, z = 60.0, 40.0, 10.0
    quads = [
        [(0, 0, 0), (x, 0, 0), (x, y, 0), (0, y, 0)],
        [(0, 0, 0), (0, y, 0), (0, y, z), (0, 0, z)],
        [(x, 0, 0), (x, y, 0), (x, y, z), (x, 0, z)],
        [(0, 0, 0), (x, 0, 0), (x, 0, z), (0, 0, z)],
        [(0, y, 0), (x, y, 0), (x, y, z), (0, y, z)],
    ]
    vertices = np.array([corner for quad in quads for corner in quad], dtype=np.float64)
    base = 4 * np.arange(len(quads))[:, None]
    triangles = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=1).reshape(-1, 3)
    return DesignModel(
        vertices=vertices,
        triangles=triangles.astype(np.int32),
        shift=np.zeros(3),
        triangle_element=np.full(len(triangles), -1, dtype=np.int32),
        name="hall design",
    )


@pytest.fixture(scope="module")
def hall_file(tmp_path_factory):
    from processing.io import write_scan

    path = tmp_path_factory.mktemp("large") / "hall.laz"
    write_scan(hall_cloud(), path)
    return path


@pytest.fixture
def tool(window, settings):
    from app.tools.tiled import TiledTool

    settings.set_large_file_points(100_000)
    settings.set_cluster({"mode": "local", "workers": 1, "tile_size": 25.0})
    tool = getattr(window, "tiled_tool", None) or TiledTool(window, tab_with=window.dock_ransac)
    return tool


def answer(monkeypatch, button) -> list:
    asked = []

    def question(*args, **kwargs):
        asked.append(args[2] if len(args) > 2 else "")
        return button

    monkeypatch.setattr(QMessageBox, "question", staticmethod(question))
    return asked


def test_a_large_file_imports_as_tiles_shows_a_budgeted_lod_and_gets_a_tiled_distance_map(
    qtbot, window, tool, hall_file, monkeypatch, tmp_path
):
    from app.tools.tiled import file_point_count

    assert file_point_count(hall_file) == HALL_POINTS
    asked = answer(monkeypatch, QMessageBox.StandardButton.Yes)
    tool.panel.set_budgets(moving=30_000, still=90_000)
    with qtbot.waitSignal(tool.view_ready, timeout=60_000):
        window.open_files([hall_file])
    wait_idle(qtbot, window)
    assert asked and f"{HALL_POINTS:,}" in asked[0]
    # Taken over by the tiled import: no layer holds the 240k points.
    assert window.state.layers == []
    assert tool.store.n_points == HALL_POINTS and len(tool.store.tile_ids) == 6
    # Streamed from the store's own LOD: only the nodes on screen are read.
    assert tool.view_mode == "stream" and tool.lod is None
    view = tool.view
    assert view.n_points == HALL_POINTS
    assert 0 < view.n_drawn() <= 90_000
    assert window.viewport.is_visible(view.fine_key)
    assert "points drawn" in tool.panel.label_drawn.text()

    # A drag shows the coarse set (within the moving budget) until the camera rests.
    target = window.viewport._interactor or window.viewport._image_view
    qtbot.mousePress(target, Qt.MouseButton.LeftButton)
    assert window.viewport.is_interacting
    assert window.viewport.is_visible(view.coarse_key)
    assert not window.viewport.is_visible(view.fine_key)
    assert 0 < view.n_drawn() <= 30_000
    window.viewport.orbit(40.0, 15.0)
    qtbot.mouseRelease(target, Qt.MouseButton.LeftButton)
    qtbot.waitUntil(lambda: window.viewport.is_visible(view.fine_key), timeout=5_000)
    settle(qtbot, view)
    assert view.n_drawn() <= 90_000
    image = window.viewport.screenshot()
    assert image.std() > 5  # the hall is drawn, not an empty background

    # The entry's checkbox hides and shows the view, like a layer's.
    tool.panel.set_view_checked(False)
    assert view.n_drawn() == 0
    tool.panel.set_view_checked(True)
    assert view.n_drawn() > 0

    window.state.set_design_model(hall_model())
    with qtbot.waitSignal(tool.distance_finished, timeout=120_000):
        tool.run_distance()
    wait_idle(qtbot, window)
    result = tool.distance_result
    assert result.failed == {}
    counts = tool.panel.grid.counts()
    assert counts["done"] == 6 and counts["failed"] == 0
    assert "6 done" in tool.panel.label_tiles.text()
    assert result.summary["median"] < 0.02  # 1 cm noise around the design surfaces
    # Risk objects are grouped over the whole project: the bare hall has none off the design.
    assert tool.risk_objects is not None and tool.risk_objects.summary["failed_tiles"] == {}
    assert sum(tool.risk_objects.bands.values()) == HALL_POINTS
    assert tool.panel.label_results.text().startswith("Risk objects: ")
    # The same view is coloured by distance, read from the distance map's store.
    assert view.colouring.title == "Distance (m)" and view.colouring.field == "distance"
    settle(qtbot, view)
    drawn = np.asarray(window.viewport._entries[view.fine_key]["mesh"].point_data["values"])
    assert len(drawn) == view.n_drawn() and np.nanmedian(drawn) < 0.02
    # The status bar names the cluster.
    assert tool.label_cluster.isVisible() and "1 worker" in tool.label_cluster.text()

    # Outlier removal tile by tile: the cleaned store becomes the viewed project.
    with qtbot.waitSignal(tool.outliers_finished, timeout=120_000):
        tool.run_outliers()
    wait_idle(qtbot, window)
    cleaned = tool.store
    assert cleaned.path.name == "hall_tiles_sor"
    assert 0.9 * HALL_POINTS < cleaned.n_points < HALL_POINTS
    assert tool.view.n_points == cleaned.n_points and tool.panel.grid.counts()["done"] == 6
    assert tool.view_mode == "stream"  # the cleaned store was written with its own LOD

    # The cleaned project exports to one LAZ, tile by tile.
    out = tmp_path / "hall_clean.laz"
    with qtbot.waitSignal(tool.exported, timeout=60_000):
        tool.export(out)
    wait_idle(qtbot, window)
    assert file_point_count(out) == cleaned.n_points

    # A tile that cannot be read fails (after Dask's retry) and is named; the others finish.
    shutil.rmtree(cleaned.path / "tiles" / "0_0" / "points")
    with qtbot.waitSignal(tool.distance_finished, timeout=120_000):
        tool.run_distance()
    wait_idle(qtbot, window)
    assert set(tool.distance_result.failed) == {"0_0"}
    counts = tool.panel.grid.counts()
    assert counts["failed"] == 1 and counts["done"] == 5
    assert tool.panel.grid.status("0_0") == "failed"
    assert tool.panel.list_failed.count() == 1
    assert tool.panel.list_failed.item(0).text().startswith("Tile 0_0:")

    SHOTS.mkdir(parents=True, exist_ok=True)
    tool.show_dock(tool.dock)
    qtbot.wait(200)
    window.viewport.render_now()
    window.grab().save(str(SHOTS / "tiled.png"))

    cluster = tool.cluster
    window.close()
    assert tool.cluster is None and cluster.client is None  # shut down with the window


def test_answering_no_opens_the_file_as_an_ordinary_layer(
    qtbot, window, tool, hall_file, monkeypatch
):
    asked = answer(monkeypatch, QMessageBox.StandardButton.No)
    with qtbot.waitSignal(window.controller.file_opened, timeout=60_000):
        window.open_files([hall_file])
    wait_idle(qtbot, window)
    assert asked and len(window.state.layers) == 1 and tool.store is None


def test_settings_page_saves_workers_or_a_scheduler_address(qtbot, window, tool, settings):
    dialog = tool.open_settings()
    page = dialog.page
    ok = dialog.buttons.button(QDialogButtonBox.StandardButton.Ok)
    page.radio_scheduler.setChecked(True)
    assert not ok.isEnabled() and "address" in page.label_problem.text()
    page.edit_scheduler.setText("tcp://scheduler:8786")
    assert ok.isEnabled()
    page.spin_limit.setValue(35.0)
    ok.click()
    saved = settings.cluster()
    assert saved["mode"] == "scheduler" and saved["scheduler"] == "tcp://scheduler:8786"
    assert settings.large_file_points() == 35_000_000
    assert tool.cluster_spec().scheduler == "tcp://scheduler:8786"
    dialog = tool.open_settings()
    dialog.page.radio_local.setChecked(True)
    dialog.page.spin_workers.setValue(3)
    dialog.buttons.button(QDialogButtonBox.StandardButton.Ok).click()
    assert tool.cluster_spec().workers == 3 and tool.cluster_spec().scheduler is None


@pytest.mark.parametrize("off_screen", [None, True], ids=["default", "offscreen"])
def test_a_wheel_zoom_is_one_interaction_that_ends_when_the_wheel_rests(qtbot, off_screen):
    from PySide6.QtCore import QPoint, QPointF
    from PySide6.QtGui import QWheelEvent
    from PySide6.QtWidgets import QApplication

    from widgets.viewport import Viewport

    viewport = Viewport(off_screen=off_screen)
    qtbot.addWidget(viewport)
    viewport.resize(320, 240)
    viewport.show()
    qtbot.waitExposed(viewport)
    started = []
    viewport.interaction_started.connect(lambda: started.append(1))
    target = viewport._interactor or viewport._image_view
    centre = QPointF(160, 120)
    with qtbot.waitSignal(viewport.interaction_ended, timeout=3_000):
        for _ in range(3):
            event = QWheelEvent(
                centre,
                target.mapToGlobal(centre),
                QPoint(0, 0),
                QPoint(0, 120),
                Qt.MouseButton.NoButton,
                Qt.KeyboardModifier.NoModifier,
                Qt.ScrollPhase.NoScrollPhase,
                False,
            )
            QApplication.sendEvent(target, event)
        assert viewport.is_interacting
    assert started == [1] and not viewport.is_interacting
    view = viewport.camera_view()
    assert view["planes"].shape == (4, 4) and view["pixel_angle"] > 0
    viewport.close()


def test_a_tiled_site_is_classified_in_class_colours_then_denoised(
    qtbot, window, tool, settings, monkeypatch, tmp_path
):
    pytest.importorskip("torch")
    from app.tools.tiled import class_rgb
    from processing.generators.scenes import generate_scene
    from processing.io import write_scan
    from processing.semantic.checkpoint import SHIPPED_WEIGHTS, load_checkpoint

    settings.set_large_file_points(30_000)
    settings.set_cluster({"mode": "local", "workers": 2, "tile_size": 30.0})
    path = write_scan(generate_scene("site", 60_000, rng=9000), tmp_path / "site.laz")
    answer(monkeypatch, QMessageBox.StandardButton.Yes)
    with qtbot.waitSignal(tool.view_ready, timeout=60_000):
        window.open_files([path])
    wait_idle(qtbot, window)
    source = tool.store
    assert source.n_points == 60_000 and len(source.tile_ids) >= 2

    with qtbot.waitSignal(tool.classified, timeout=180_000) as caught:
        tool.run_classify()
    wait_idle(qtbot, window)
    result = caught.args[0]
    assert result.ok and sum(result.counts.values()) == 60_000
    # The labelled store is the project now, under the same view, in class colours.
    assert tool.store.path.name == "site_tiles_classified"
    assert "classification" in tool.store.fields
    table = load_checkpoint(SHIPPED_WEIGHTS["site"]).table
    codes = np.concatenate(
        [
            tool.store.read_arrays(t, ["classification"])[1]["classification"]
            for t in tool.store.tile_ids
        ]
    )
    assert np.bincount(codes, minlength=256)[2] == result.counts[2] > 20_000  # ground
    view = tool.view
    assert view.colouring.kind == "classes" and view.colouring.field == "classification"
    settle(qtbot, view)
    mesh = window.viewport._entries[view.fine_key]["mesh"]
    drawn_rgb = {tuple(c) for c in np.asarray(mesh.point_data["rgb"])}
    ground = tuple(class_rgb(np.array([2]), table)[0])
    assert ground in drawn_rgb and drawn_rgb <= {tuple(c) for c in table.colours.values()}
    # The class legend: in the view's corner and in the panel, where a class hides.
    assert any(text.startswith("Ground") for text, _ in window.viewport.legend_entries)
    assert tool.panel.list_classes.count() == len(window.viewport.legend_entries)
    n_all = view.n_drawn()
    tool.set_class_visible(2, False)
    settle(qtbot, view)
    mesh = window.viewport._entries[view.fine_key]["mesh"]
    assert ground not in {tuple(c) for c in np.asarray(mesh.point_data["rgb"])}
    assert view.n_drawn() < n_all
    tool.set_class_visible(2, True)
    settle(qtbot, view)
    assert view.n_drawn() == n_all
    text = tool.panel.label_results.text()
    assert text.startswith("Classes: Ground") and tool.panel.label_results.isVisible()
    SHOTS.mkdir(parents=True, exist_ok=True)
    tool.show_dock(tool.dock)
    qtbot.wait(200)
    window.viewport.render_now()
    window.grab().save(str(SHOTS / "tiled_classified.png"))

    # The Denoise panel's method, clusters and epochs are used.
    window.state.set_parameters("denoise", epochs=5)
    with qtbot.waitSignal(tool.denoised, timeout=180_000) as caught:
        tool.run_denoise()
    wait_idle(qtbot, window)
    denoised = caught.args[0]
    assert denoised.ok and sum(denoised.counts.values()) == 60_000
    assert tool.store.path.name == "site_tiles_classified_denoised"
    assert tool.store.n_points == denoised.points_out < 60_000
    assert tool.view.n_points == denoised.points_out
    # The labels travel with the kept points.
    assert "classification" in tool.store.fields and "denoise_cluster" in tool.store.fields


# streamed views: COPC files, store folders, a store without its LOD ------------------
def settle(qtbot, view, timeout: int = 30_000) -> None:
    qtbot.waitUntil(lambda: not view.is_busy, timeout=timeout)


@pytest.fixture(scope="module")
def hall_copc(tmp_path_factory):
    from processing.io.copc import write_copc

    return write_copc(hall_cloud(), tmp_path_factory.mktemp("copc") / "hall.copc.laz")


def test_a_copc_file_streams_in_the_window_and_imports_into_a_store(
    qtbot, window, tool, hall_copc, monkeypatch, tmp_path
):
    asked = answer(monkeypatch, QMessageBox.StandardButton.Yes)
    tool.panel.set_budgets(moving=30_000, still=90_000)
    with qtbot.waitSignal(tool.view_ready, timeout=30_000):
        window.open_files([hall_copc])
    assert asked == []  # above the size limit, yet streamed: no import is offered
    assert window.state.layers == [] and tool.store is None and tool.view_mode == "copc"
    view = tool.view
    assert view.n_points == HALL_POINTS
    assert 0 < view.n_drawn() <= 90_000 < HALL_POINTS
    # The status bar counts the file's points and those drawn (not "No layers").
    qtbot.waitUntil(lambda: "COPC hall" in window.label_counts.text(), timeout=5_000)
    text = window.label_counts.text()
    assert f"{HALL_POINTS:,} pts" in text and f"{view.n_drawn():,} drawn" in text
    assert tool.panel.button_import_streamed.isVisibleTo(tool.panel)
    assert not tool.panel.button_distance.isEnabled()  # tiled operations need a store
    assert view.colouring.field is None  # no colours in the file: height
    combo = tool.panel.combo_colour
    combo.setCurrentIndex(combo.findData("intensity"))
    settle(qtbot, view)
    assert view.colouring.field == "intensity" and window.viewport.has_scalar_bar()

    with qtbot.waitSignal(tool.view_ready, timeout=60_000):
        tool.panel.button_import_streamed.click()
    wait_idle(qtbot, window)
    assert tool.store is not None and tool.store.n_points == HALL_POINTS
    assert tool.copc_path is None and not tool.panel.button_import_streamed.isVisibleTo(tool.panel)
    assert tool.panel.button_distance.isEnabled()


def test_a_copc_file_with_a_broken_hierarchy_is_read_as_plain_laz(
    qtbot, window, tool, hall_copc, monkeypatch, tmp_path
):
    from processing.io.copc import is_copc

    broken = tmp_path / "broken.copc.laz"
    data = bytearray(hall_copc.read_bytes())
    # The COPC info record (first VLR, after the 375-byte header and its 54-byte header):
    # root hierarchy offset and size point past the end of the file.
    start = 375 + 54 + 8 * 5
    data[start : start + 16] = (len(data) + 10).to_bytes(8, "little") + (64).to_bytes(8, "little")
    broken.write_bytes(bytes(data))
    assert is_copc(broken)
    answer(monkeypatch, QMessageBox.StandardButton.No)  # then no tiled import: one layer
    with qtbot.waitSignal(window.controller.file_opened, timeout=60_000):
        window.open_files([broken])
    wait_idle(qtbot, window)
    assert tool.view is None and len(window.state.layers) == 1
    assert window.state.layers[0].n_points == HALL_POINTS


MAIN_CHILD = """
import json, sys
sys.path.insert(0, {repo!r})
from PySide6.QtCore import QTimer
from PySide6.QtWidgets import QApplication
from app.main_window import MainWindow
import main
application = QApplication([])  # before the timer: run_gui reuses it
seen = {{}}
def check():
    windows = [w for w in QApplication.topLevelWidgets() if isinstance(w, MainWindow)]
    tool = windows[0].tiled_tool if windows else None
    view = tool.view if tool is not None else None
    if view is not None and not view.is_busy and view.n_drawn() and not tool.host.busy:
        seen.update(mode=tool.view_mode, drawn=view.n_drawn(), total=view.n_points,
                    layers=len(windows[0].state.layers),
                    counts=windows[0].label_counts.text())
        if {shot!r}:
            windows[0].viewport.render_now()
            windows[0].grab().save({shot!r})
        application.exit(3)
    else:
        QTimer.singleShot(50, check)
QTimer.singleShot(50, check)
sys.argv = ["main.py", {path!r}]
code = main.main()
print(json.dumps({{"code": code, **seen}}))
"""


def run_main_window(path, tmp_path, shot: str = "") -> dict:
    import json
    import os
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "config"), HOME=str(tmp_path))
    result = subprocess.run(
        [sys.executable, "-c", MAIN_CHILD.format(repo=str(repo), path=str(path), shot=shot)],
        capture_output=True,
        text=True,
        env=env,
        timeout=180,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_main_py_streams_a_copc_file_in_the_window(hall_copc, tmp_path):
    report = run_main_window(hall_copc, tmp_path)
    assert report["code"] == 3 and report["mode"] == "copc" and report["layers"] == 0
    assert report["total"] == HALL_POINTS and 0 < report["drawn"] <= HALL_POINTS
    assert f"COPC hall: {HALL_POINTS:,} pts · {report['drawn']:,} drawn" in report["counts"]


@pytest.fixture(scope="module")
def hall_store(tmp_path_factory, hall_file):
    from processing.tiled.store import ImportParams, import_scans

    folder = tmp_path_factory.mktemp("stores") / "hall_tiles"
    return import_scans([hall_file], folder, ImportParams(tile_size=25.0)).store


def test_a_store_folder_opens_streamed_with_its_counts_in_the_status_bar(
    qtbot, window, tool, settings, hall_store
):
    tool.panel.set_budgets(moving=30_000, still=90_000)
    with qtbot.waitSignal(tool.view_ready, timeout=30_000):
        window.open_files([hall_store.path])  # a folder: not "this is not a file"
    wait_idle(qtbot, window)
    assert window.state.layers == [] and tool.view_mode == "stream"
    assert tool.store.path == hall_store.path
    view = tool.view
    assert 0 < view.n_drawn() <= 90_000
    # Only the nodes drawn were read: the cache holds about the still budget, not the store.
    assert 0 < view.cache.nbytes < 0.6 * HALL_POINTS * 12
    qtbot.waitUntil(lambda: "Tiled hall" in window.label_counts.text(), timeout=5_000)
    text = window.label_counts.text()
    assert f"{HALL_POINTS:,} pts · {view.n_drawn():,} drawn" in text and "No layers" not in text
    # The cache budget is a setting, applied to the open view at once.
    tool.panel.spin_cache.setValue(256)
    assert settings.lod_cache_bytes() == 256 * 2**20 == view.cache.budget_bytes


def _without_lod(store, folder: Path) -> Path:
    """A copy of ``store`` whose index has no level-of-detail entry (an older store)."""
    import json

    copy = folder / f"{store.path.name}_old"
    shutil.copytree(store.path, copy)
    index = copy / "zarr.json"
    meta = json.loads(index.read_text())
    meta["attributes"].pop("lod")
    index.write_text(json.dumps(meta))
    return copy


def test_a_store_without_its_lod_is_rebuilt_or_viewed_without_it(
    qtbot, window, tool, hall_store, monkeypatch, tmp_path
):
    import app.tools.tiled as tiled
    from processing.tiled.store import TileStore
    from processing.tiled.store_lod import lod_problem

    old = _without_lod(hall_store, tmp_path)
    problem = lod_problem(TileStore.open(old))
    assert problem
    asked = []

    def choose(answer):
        def ask(parent, store, why):
            asked.append(why)
            return answer

        monkeypatch.setattr(tiled, "ask_lod_fallback", ask)

    choose(tiled.WITHOUT_LOD)
    with qtbot.waitSignal(tool.view_ready, timeout=60_000):
        window.open_files([old])
    wait_idle(qtbot, window)
    assert asked == [problem]
    assert tool.view_mode == "memory" and tool.view.n_points == HALL_POINTS
    assert tool.store.path == old

    choose(tiled.REBUILD)
    with qtbot.waitSignal(tool.view_ready, timeout=60_000):
        tool.open_store(old)
    wait_idle(qtbot, window)
    assert tool.view_mode == "stream" and lod_problem(TileStore.open(old)) is None
    assert tool.view.n_points == HALL_POINTS

    # Cancel: nothing opens, the message says why.
    choose(None)
    again = _without_lod(hall_store, tmp_path / "again")
    tool.open_store(again)
    wait_idle(qtbot, window)
    assert tool.store.path == old and "level of detail" in tool.panel.label_drawn.text()


def test_main_py_opens_a_store_folder_in_the_window(hall_store, tmp_path):
    report = run_main_window(hall_store.path, tmp_path)
    assert report["code"] == 3 and report["mode"] == "stream" and report["layers"] == 0
    assert report["total"] == HALL_POINTS and 0 < report["drawn"] <= HALL_POINTS
    assert f"Tiled hall: {HALL_POINTS:,} pts" in report["counts"]

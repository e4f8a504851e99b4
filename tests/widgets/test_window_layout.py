"""The window's docks fit their panels and the live preview reads like the full result."""

from __future__ import annotations

import pytest
from PySide6.QtCore import QPoint

from app.colouring import preview_point_size
from tests.widgets.conftest import wait_idle


def _open(qtbot, win, path) -> None:
    win.open_files([path])
    qtbot.waitUntil(lambda: len(win.state.layers) == 1, timeout=30_000)
    wait_idle(qtbot, win)


@pytest.mark.parametrize("size", [(1600, 1000), (1280, 800)])
def test_docks_show_their_panels_whole(qtbot, window, temple_file, size):
    _open(qtbot, window, temple_file)  # a survey shift makes the shift label long
    window.resize(*size)
    qtbot.wait(50)
    for dock in (window.dock_layers, window.dock_preprocess, window.dock_ransac):
        scroll = dock.widget()
        panel = scroll.widget()
        assert scroll.viewport().width() >= panel.minimumSizeHint().width(), dock.objectName()
        assert not scroll.verticalScrollBar().isVisible(), dock.objectName()
    panel = window.layers_panel
    visible_width = window.dock_layers.widget().viewport().width()
    for widget in (panel.combo_colour_by, panel.spin_point_size, panel.button_remove_layer):
        right = widget.mapTo(panel, QPoint(widget.width(), 0)).x()
        assert right <= visible_width, widget.objectName()
    button = panel.button_remove_layer
    assert button.width() >= button.sizeHint().width()  # its text is not cut ("Rem")
    assert panel.label_shift.text().startswith("Shift: +")
    run = window.ransac_panel.button_run_segmentation
    assert run.visibleRegion().boundingRect().width() == run.width()


def test_preview_points_grow_with_the_sample_sparsity():
    # 250k drawn points previewed with 50k: 5x sparser, so sqrt(5)x wider points.
    assert preview_point_size(2.0, 250_000, 50_000) == pytest.approx(2.0 * 5**0.5)
    assert preview_point_size(2.0, 50_000, 50_000) == 3.0  # always a pixel larger
    assert preview_point_size(2.0, 3_000_000, 50_000) == 6.0  # capped at 3x
    assert preview_point_size(5.0, 3_000_000, 50_000) == 10.0  # and at 10 px


def test_the_preview_is_drawn_with_the_grown_points(qtbot, window, temple_file):
    _open(qtbot, window, temple_file)
    window.state.set_parameters("ransac", height_thresholds=[0.85, 6.35], live_preview=True)
    qtbot.waitUntil(lambda: window.viewport.has_cloud("preview"), timeout=30_000)
    layer = window.state.current_layer
    actor = window.viewport._entries["preview"]["actor"]
    expected = preview_point_size(window.state.point_size, layer.n_displayed, 50_000)
    assert actor.GetProperty().GetPointSize() == pytest.approx(expected)
    assert not window.viewport.is_visible(layer.id)  # only the preview is drawn

"""run_gui: the application starts, opens the given files and returns the exit code."""

from __future__ import annotations

from PySide6.QtCore import QTimer
from PySide6.QtWidgets import QApplication

from app.gui import run_gui
from app.main_window import MainWindow


def test_run_gui_opens_the_given_file_and_exits_cleanly(qapp, temple_file, isolated_qsettings):
    seen = {}

    def check() -> None:
        windows = [w for w in QApplication.topLevelWidgets() if isinstance(w, MainWindow)]
        if windows and windows[0].state.layers and not windows[0].controller.busy:
            seen["layers"] = [layer.name for layer in windows[0].state.layers]
            seen["settings"] = windows[0].settings.file_name
            windows[0].close()
            qapp.exit(3)
        else:
            QTimer.singleShot(50, check)

    QTimer.singleShot(50, check)
    assert run_gui([str(temple_file)]) == 3
    assert seen["layers"] == ["temple"]
    assert seen["settings"].startswith(str(isolated_qsettings))  # never the user's own settings

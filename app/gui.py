"""Start the BuildScan desktop application."""

from __future__ import annotations

import logging
import signal
import sys
from pathlib import Path

from PySide6.QtCore import QCoreApplication, Qt, QTimer
from PySide6.QtGui import QIcon
from PySide6.QtWidgets import QApplication

from app.settings import APPLICATION, ORGANISATION

REPO = Path(__file__).resolve().parents[1]
SAMPLE_SCAN = REPO / "resources" / "sample" / "temple.laz"

LOG = logging.getLogger(__name__)
#: How often the event loop lets Python run a pending signal handler (ms).
SIGNAL_POLL_MS = 200


def _application() -> QApplication:
    app = QApplication.instance()
    if app is None:
        QCoreApplication.setOrganizationName(ORGANISATION)
        QCoreApplication.setApplicationName(APPLICATION)
        app = QApplication(sys.argv[:1])
        app.setStyle("Fusion")
    icon = REPO / "resources" / "icons" / "buildscan.svg"
    if icon.is_file():
        app.setWindowIcon(QIcon(str(icon)))
    return app


def open_sample(window) -> bool:
    """Open the bundled sample scan, or a synthetic temple when it is not installed."""
    if SAMPLE_SCAN.is_file():
        window.open_files([SAMPLE_SCAN])
        return True
    try:
        from processing.generators.building import generate_building
    except ImportError:
        return False
    cloud = generate_building(200_000, kind="temple", rng=0)
    cloud = cloud.replace(name="Sample temple (synthetic)")
    window.controller.add_cloud(cloud, "Open sample temple", operation="sample")
    return True


def close_on_termination(window, app: QApplication) -> QTimer:
    """SIGTERM (``make run`` stopped, a logout) and SIGINT (Ctrl+C) close the window as
    its close button does, so the settings are saved; the exit code is 128 + the signal.

    Python runs a signal handler only between bytecodes, never while Qt's event loop
    waits in C++: the returned timer lets the interpreter in a few times a second.
    """

    def on_signal(number, _frame) -> None:
        def close() -> None:
            window.close()
            app.exit(128 + int(number))

        QTimer.singleShot(0, close)

    for number in (signal.SIGTERM, signal.SIGINT):
        signal.signal(number, on_signal)
    timer = QTimer(window)
    timer.setInterval(SIGNAL_POLL_MS)
    timer.timeout.connect(lambda: None)
    timer.start()
    return timer


def run_gui(paths: list[str]) -> int:
    """Show the main window, open ``paths`` (or the sample scan) and run the event loop.

    A path may be a scan, a tile store folder or a COPC file: the window's opener
    routes the last two to the tiled view (streamed, nothing read whole).

    Returns the application's exit code.
    """
    from app.main_window import MainWindow

    app = _application()
    window = MainWindow()
    window.show()
    window.setAttribute(Qt.WidgetAttribute.WA_DeleteOnClose, False)
    close_on_termination(window, app)
    if paths:
        window.open_files(paths)
    else:
        open_sample(window)
    code = app.exec()
    window.close()
    return int(code)


if __name__ == "__main__":
    sys.exit(run_gui(sys.argv[1:]))

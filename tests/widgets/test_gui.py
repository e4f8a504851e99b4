"""run_gui: the application starts, opens the given files and returns the exit code.

It runs in a child process: ``QApplication.exec`` and ``exit`` would leave this
test process's application unusable for the tests after it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

CHILD = """
import json, sys
sys.path.insert(0, {repo!r})
from PySide6.QtCore import QTimer
from PySide6.QtWidgets import QApplication
from app.gui import run_gui
from app.main_window import MainWindow
application = QApplication([])  # before the timer: run_gui reuses it
seen = {{}}
def check():
    app = QApplication.instance()
    windows = [w for w in QApplication.topLevelWidgets() if isinstance(w, MainWindow)]
    if windows and windows[0].state.layers and not windows[0].controller.busy:
        seen["layers"] = [layer.name for layer in windows[0].state.layers]
        seen["settings"] = windows[0].settings.file_name
        seen["title"] = windows[0].windowTitle()
        app.exit(3)
    else:
        QTimer.singleShot(50, check)
QTimer.singleShot(50, check)
code = run_gui({paths!r})
print(json.dumps({{"code": code, **seen}}))
"""


def test_run_gui_opens_the_given_file_and_exits_cleanly(temple_file, tmp_path):
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "config"), HOME=str(tmp_path))
    result = subprocess.run(
        [sys.executable, "-c", CHILD.format(repo=str(REPO), paths=[str(temple_file)])],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["code"] == 3
    assert report["layers"] == ["temple"]
    assert report["settings"].startswith(str(tmp_path))  # never the user's own settings
    assert report["title"].startswith("BuildScan")

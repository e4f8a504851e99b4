"""What every feature tool shares: the window's state, controller, viewport and docks."""

from __future__ import annotations

from typing import TYPE_CHECKING

from PySide6.QtCore import QObject, Qt, QTimer
from PySide6.QtWidgets import QComboBox, QDockWidget, QWidget

from app.state import Layer

#: Characters a combo box in a tool panel keeps visible however narrow the dock.
COMBO_MIN_CHARACTERS = 12

if TYPE_CHECKING:
    from app.main_window import MainWindow
    from app.workers import Worker


class Tool(QObject):
    """Base of a feature's wiring. Subclasses build their panel and dock in ``__init__``.

    Methods run on the GUI thread; core work goes through :meth:`run`, which uses the
    controller's worker pool, so progress, Cancel and error messages behave as for
    every other job.
    """

    def __init__(self, window: MainWindow) -> None:
        super().__init__(window)
        self.window = window
        self.state = window.state
        self.controller = window.controller
        self.viewport = window.viewport
        self.docks: list[QDockWidget] = []
        self._open: dict[QDockWidget, bool] = {}

    def add_dock(
        self,
        title: str,
        name: str,
        panel: QWidget,
        *,
        tab_with: QDockWidget | None = None,
        area=Qt.DockWidgetArea.RightDockWidgetArea,
    ) -> QDockWidget:
        # Long choices ("Auto: coarse-to-fine (no initial guess)") must not set the column's
        # width: combo boxes shrink with the dock and show the whole text when opened.
        for combo in panel.findChildren(QComboBox):
            combo.setSizeAdjustPolicy(
                QComboBox.SizeAdjustPolicy.AdjustToMinimumContentsLengthWithIcon
            )
            combo.setMinimumContentsLength(COMBO_MIN_CHARACTERS)
        dock = self.window._dock(title, name, panel, area)
        if tab_with is not None:
            self.window.tabifyDockWidget(tab_with, dock)
        self.docks.append(dock)
        # isVisible() stays true for a tabified dock whose tab is not the open one;
        # visibilityChanged does follow the tabs, so it is what "open" means here.
        self._open[dock] = False
        dock.visibilityChanged.connect(lambda visible, d=dock: self._open.__setitem__(d, visible))
        # After the dock layout has settled, or the resize is undone by it.
        dock.visibilityChanged.connect(
            lambda visible, d=dock: (
                QTimer.singleShot(0, lambda: self.window.give_dock_room(d)) if visible else None
            )
        )
        return dock

    def is_open(self, dock: QDockWidget) -> bool:
        """True when the dock's panel is on screen (its tab is the open one)."""
        return self._open.get(dock, False) and dock.isVisible()

    def show_dock(self, dock: QDockWidget) -> None:
        dock.show()
        dock.raise_()
        QTimer.singleShot(0, lambda: self.window.give_dock_room(dock))

    def run(self, name: str, fn, *args, returned, context: str, **kwargs) -> Worker:
        return self.controller._run(name, fn, *args, returned=returned, context=context, **kwargs)

    def current_layer(self, what: str) -> Layer | None:
        """The current layer, or None after telling the user that ``what`` needs one."""
        layer = self.state.current_layer
        if layer is None:
            self.controller.status_message.emit(f"Open or select a scan layer to {what}.", 5000)
        return layer

    def busy(self) -> bool:
        """True (after saying so) when another job runs: one heavy job at a time."""
        if self.controller.busy:
            self.controller.status_message.emit(
                "Another job is running: wait for it or cancel it (Esc).", 5000
            )
            return True
        return False

    def push_layer(self, cloud, text: str, *, parent: Layer, operation: str, **kwargs) -> Layer:
        return self.controller._push_layer(
            cloud, text, parent=parent, operation=operation, **kwargs
        )

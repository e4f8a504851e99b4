"""BuildScan's main window: viewport, docks, menus, toolbar and status bar.

The window wires the panels to the session state and the controller, and
redraws the viewport from the state. Methods run on the GUI thread.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from PySide6.QtCore import QSize, Qt, QTimer, Signal
from PySide6.QtGui import QAction, QIcon, QKeySequence
from PySide6.QtWidgets import (
    QDockWidget,
    QFileDialog,
    QLabel,
    QMainWindow,
    QMessageBox,
    QProgressBar,
    QPushButton,
    QScrollArea,
    QTabWidget,
    QToolBar,
    QWidget,
)

from app.colouring import (
    HEIGHT_MODE,
    class_counts,
    preview_point_size,
    rgb_to_uint8,
    robust_range,
)
from app.controller import Controller, PreviewResult
from app.settings import AppSettings
from app.state import (
    BUILDING_CLASS_FIELD,
    DISTANCE_FIELD,
    DISTANCE_MODE,
    RISK_BANDS_MODE,
    SessionState,
)
from processing.atomic import atomic_output
from processing.cloud import INTENSITY, RGB
from processing.errors import ScanWriteError
from widgets.layers_panel import LayersPanel, format_shift
from widgets.legend_panel import LegendPanel
from widgets.preprocess_panel import PreprocessPanel
from widgets.ransac_panel import RansacPanel
from widgets.risk_panel import RiskPanel
from widgets.viewport import PREVIEW_KEY, Viewport

REPO = Path(__file__).resolve().parents[1]
ICON_PATH = REPO / "resources" / "icons" / "buildscan.svg"
PROJECT_FILTER = "BuildScan project folder"
DOCK_MIN_WIDTH = 280
#: Viewport key of the design model's mesh.
MODEL_KEY = "design_model"
#: Opacity of the design model: enough to see where it is, little enough to see the scan in it.
MODEL_OPACITY = 0.3
MODEL_FILTER = (
    "Design models (*.ifc *.obj *.stl *.ply *.gltf *.glb *.off);;IFC (*.ifc);;"
    "Meshes (*.obj *.stl *.ply *.gltf *.glb *.off);;All files (*)"
)


class MainWindow(QMainWindow):
    """The BuildScan window. ``last_error`` holds the last (title, message) shown to the user.

    ``preview_drawn`` fires with the latency (ms, slider move to image) each time a
    live preview is on screen. Methods run on the GUI thread.
    """

    preview_drawn = Signal(float)

    def __init__(
        self,
        settings: AppSettings | None = None,
        *,
        off_screen: bool | None = None,
        parent: QWidget | None = None,
    ) -> None:
        super().__init__(parent)
        self.setObjectName("main_window")
        self.setWindowTitle("BuildScan")
        if ICON_PATH.is_file():
            self.setWindowIcon(QIcon(str(ICON_PATH)))
        self.settings = settings or AppSettings()
        self.state = SessionState(self, remembered_colour=self.settings.class_colour)
        self.state.set_point_size(self.settings.point_size(2.0))
        self.state.load_parameters(self.settings.parameters())
        self.controller = Controller(self.state, self.settings, self)
        self.last_error: tuple[str, str] | None = None
        self.message_box: QMessageBox | None = None
        self._display_cache: dict[int, tuple[int, np.ndarray]] = {}
        self._closed = False

        self.viewport = Viewport(self, off_screen=off_screen)
        self.viewport.set_point_size(self.state.point_size)
        self.setCentralWidget(self.viewport)
        self.setAcceptDrops(True)

        self.layers_panel = LayersPanel(self.state)
        self.preprocess_panel = PreprocessPanel(self.state)
        self.ransac_panel = RansacPanel(self.state)
        self.legend_panel = LegendPanel(self.state, remember_colour=self.settings.set_class_colour)
        self.risk_panel = RiskPanel(self.state)
        self.highlighted_object: int | None = None
        self.dock_layers = self._dock(
            "Layers", "dock_layers", self.layers_panel, Qt.DockWidgetArea.LeftDockWidgetArea
        )
        self.dock_preprocess = self._dock(
            "Preprocess",
            "dock_preprocess",
            self.preprocess_panel,
            Qt.DockWidgetArea.LeftDockWidgetArea,
        )
        self.dock_ransac = self._dock(
            "Segment",
            "dock_ransac",
            self.ransac_panel,
            Qt.DockWidgetArea.RightDockWidgetArea,
        )
        self.dock_legend = self._dock(
            "Class legend", "dock_legend", self.legend_panel, Qt.DockWidgetArea.RightDockWidgetArea
        )
        self.dock_risk = self._dock(
            "Risk map", "dock_risk", self.risk_panel, Qt.DockWidgetArea.RightDockWidgetArea
        )
        # A tab beside the segmentation panel: both are the right column's main tool.
        self.tabifyDockWidget(self.dock_ransac, self.dock_risk)
        self.dock_ransac.raise_()
        self.dock_risk.visibilityChanged.connect(
            # After the dock layout has settled, or the resize is undone by it.
            lambda visible: QTimer.singleShot(0, self._give_risk_dock_room) if visible else None
        )
        self.resizeDocks(
            [self.dock_layers, self.dock_ransac], [300, 380], Qt.Orientation.Horizontal
        )
        self.resizeDocks(
            [self.dock_layers, self.dock_preprocess], [340, 470], Qt.Orientation.Vertical
        )
        self.resizeDocks([self.dock_ransac, self.dock_legend], [390, 420], Qt.Orientation.Vertical)
        self._build_tools()
        # Six tool tabs share the right column: vertical tabs keep every title readable.
        self.setTabPosition(Qt.DockWidgetArea.RightDockWidgetArea, QTabWidget.TabPosition.East)

        self._build_status_bar()
        self._build_actions()
        self._build_menus()
        self._build_toolbar()
        self._connect()
        self._restore_window()
        self._update_status()
        self._set_busy(False)

    # construction -----------------------------------------------------------------
    def _dock(self, title: str, name: str, widget: QWidget, area) -> QDockWidget:
        dock = QDockWidget(title, self)
        dock.setObjectName(name)
        scroll = QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setFrameShape(QScrollArea.Shape.NoFrame)
        scroll.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        scroll.setWidget(widget)
        dock.setWidget(scroll)
        # Never narrower than the panel's own minimum (plus a vertical scroll bar):
        # the horizontal bar is off, so a narrower dock would clip the panel's right edge.
        needed = widget.minimumSizeHint().width() + scroll.verticalScrollBar().sizeHint().width()
        dock.setMinimumWidth(max(DOCK_MIN_WIDTH, needed + 4))
        self.addDockWidget(area, dock)
        return dock

    def _build_tools(self) -> None:
        """The feature tools; their docks are tabs beside the segmentation panel."""
        from app.tools.curtainwall import CurtainWallTool
        from app.tools.denoise import DenoiseTool
        from app.tools.quality import QualityTool
        from app.tools.registration import RegistrationTool
        from app.tools.semantic import SemanticTool
        from app.tools.tiled import TiledTool

        # Created in tab order: classify, register, reconstruct.
        self.semantic_tool = SemanticTool(self, tab_with=self.dock_ransac)
        self.registration_tool = RegistrationTool(self, tab_with=self.dock_ransac)
        self.curtainwall_tool = CurtainWallTool(self, tab_with=self.dock_ransac)
        # Cleaning, assessing and big-data tools sit with Preprocess, in the left column.
        self.denoise_tool = DenoiseTool(self, tab_with=self.dock_preprocess)
        self.quality_tool = QualityTool(self, tab_with=self.dock_preprocess)
        self.tiled_tool = TiledTool(self, tab_with=self.dock_preprocess)
        self.tools = (
            self.semantic_tool,
            self.registration_tool,
            self.denoise_tool,
            self.quality_tool,
            self.curtainwall_tool,
            self.tiled_tool,
        )
        self.dock_ransac.raise_()
        self.dock_preprocess.raise_()

    def _build_status_bar(self) -> None:
        bar = self.statusBar()
        self.label_counts = QLabel("", objectName="label_counts")
        self.label_status_shift = QLabel("", objectName="label_status_shift")
        self.label_status_shift.setToolTip(self.layers_panel.label_shift.toolTip())
        self.progress_job = QProgressBar(objectName="progress_job")
        self.progress_job.setRange(0, 1000)
        self.progress_job.setMaximumWidth(220)
        self.progress_job.setTextVisible(True)
        self.button_cancel = QPushButton("Cancel", objectName="button_cancel")
        self.button_cancel.setToolTip("Stop the running job (Esc); nothing is added.")
        self.button_cancel.clicked.connect(self.controller.cancel_jobs)
        bar.addPermanentWidget(self.label_counts)
        bar.addPermanentWidget(self.label_status_shift)
        bar.addPermanentWidget(self.progress_job)
        bar.addPermanentWidget(self.button_cancel)

    def _action(
        self, text: str, name: str, slot, shortcut=None, tip: str = "", icon: str = ""
    ) -> QAction:
        action = QAction(text, self)
        action.setObjectName(name)
        if shortcut is not None:
            shortcuts = shortcut if isinstance(shortcut, list) else [shortcut]
            action.setShortcuts([QKeySequence(s) for s in shortcuts])
        if tip:
            action.setStatusTip(tip)
            action.setToolTip(tip)
        if icon:
            action.setIcon(self.style().standardIcon(getattr(self.style().StandardPixmap, icon)))
        action.triggered.connect(lambda _=False: slot())
        self.addAction(action)
        return action

    def _build_actions(self) -> None:
        a = self._action
        self.action_open = a(
            "&Open scan…",
            "action_open",
            self.open_dialog,
            QKeySequence.StandardKey.Open,
            "Open point-cloud files",
            "SP_DialogOpenButton",
        )
        self.action_open_project = a(
            "Open &project…",
            "action_open_project",
            self.open_project_dialog,
            "Ctrl+Shift+O",
            "Open a BuildScan project folder",
            "SP_DirOpenIcon",
        )
        self.action_save_project = a(
            "&Save project",
            "action_save_project",
            self.save_project,
            "Ctrl+S",
            "Save layers, parameters and colours to a project folder",
            "SP_DialogSaveButton",
        )
        self.action_save_project_as = a(
            "Save project &as…",
            "action_save_project_as",
            self.save_project_as_dialog,
            "Ctrl+Shift+S",
            "Save the project to a new folder",
        )
        self.action_export_layer = a(
            "&Export layer…",
            "action_export_layer",
            self.export_dialog,
            "Ctrl+E",
            "Write the current layer (with its classes) to a file",
            "SP_ArrowDown",
        )
        self.action_export_screenshot = a(
            "Export screens&hot…",
            "action_export_screenshot",
            self.screenshot_dialog,
            "Ctrl+Shift+P",
            "Save the 3-D view as PNG",
        )
        self.action_quit = a("&Quit", "action_quit", self.close, QKeySequence.StandardKey.Quit)
        self.action_undo = self.controller.undo_stack.createUndoAction(self, "&Undo")
        self.action_undo.setObjectName("action_undo")
        self.action_undo.setShortcuts([QKeySequence("Ctrl+Z")])
        self.action_undo.setIcon(
            self.style().standardIcon(self.style().StandardPixmap.SP_ArrowBack)
        )
        self.action_redo = self.controller.undo_stack.createRedoAction(self, "&Redo")
        self.action_redo.setObjectName("action_redo")
        self.action_redo.setShortcuts([QKeySequence("Ctrl+Shift+Z"), QKeySequence("Ctrl+Y")])
        self.action_redo.setIcon(
            self.style().standardIcon(self.style().StandardPixmap.SP_ArrowForward)
        )
        self.addAction(self.action_undo)
        self.addAction(self.action_redo)
        self.action_remove_layer = a(
            "Remove layer",
            "action_remove_layer",
            self._remove_current_layer,
            QKeySequence.StandardKey.Delete,
            "Remove the current layer (undoable)",
        )
        self.action_run_segmentation = a(
            "Run segmentation",
            "action_run_segmentation",
            self.controller.run_segmentation,
            "F5",
            "Segment the current layer into floor, walls, columns and roof",
            "SP_MediaPlay",
        )
        self.action_suggest = a(
            "Suggest thresholds",
            "action_suggest",
            self.controller.suggest_thresholds,
            None,
            "Estimate thresholds from the current layer",
        )
        self.action_cancel = a(
            "Cancel job",
            "action_cancel",
            self.controller.cancel_jobs,
            "Esc",
            "Stop the running job",
            "SP_BrowserStop",
        )
        self.action_reset_view = a(
            "&Reset view",
            "action_reset_view",
            self.viewport.reset_camera,
            "R",
            "Fit the view to the clouds",
            "SP_BrowserReload",
        )
        self.action_point_size_up = a(
            "Larger points",
            "action_point_size_up",
            lambda: self.state.set_point_size(self.state.point_size + 1),
            ["+", "="],
        )
        self.action_point_size_down = a(
            "Smaller points",
            "action_point_size_down",
            lambda: self.state.set_point_size(self.state.point_size - 1),
            ["-"],
        )
        self.action_registration_benchmark = a(
            "Registration &benchmark…",
            "action_registration_benchmark",
            lambda: self.registration_tool.open_benchmark(),
            None,
            "Compare the registration methods on stress scenarios (MCPEI, PAPERS.md §4)",
        )
        self.action_about = a("&About BuildScan", "action_about", self.show_about)
        self.action_shortcuts = a(
            "&Keyboard shortcuts", "action_shortcuts", self.show_shortcuts, "F1"
        )

    def _build_menus(self) -> None:
        menu = self.menuBar()
        file_menu = menu.addMenu("&File")
        file_menu.addAction(self.action_open)
        self.menu_recent = file_menu.addMenu("Open &recent")
        self.menu_recent.setObjectName("menu_recent")
        file_menu.addSeparator()
        file_menu.addAction(self.action_open_project)
        file_menu.addAction(self.action_save_project)
        file_menu.addAction(self.action_save_project_as)
        file_menu.addSeparator()
        file_menu.addAction(self.action_export_layer)
        file_menu.addAction(self.action_export_screenshot)
        file_menu.addSeparator()
        file_menu.addAction(self.action_quit)
        edit_menu = menu.addMenu("&Edit")
        edit_menu.addAction(self.action_undo)
        edit_menu.addAction(self.action_redo)
        edit_menu.addSeparator()
        edit_menu.addAction(self.action_remove_layer)
        edit_menu.addSeparator()
        edit_menu.addAction(self.action_suggest)
        edit_menu.addAction(self.action_run_segmentation)
        edit_menu.addAction(self.action_cancel)
        view_menu = menu.addMenu("&View")
        view_menu.addAction(self.action_reset_view)
        view_menu.addAction(self.action_point_size_up)
        view_menu.addAction(self.action_point_size_down)
        view_menu.addSeparator()
        for dock in (
            self.dock_layers,
            self.dock_preprocess,
            self.dock_ransac,
            self.dock_risk,
            *(dock for tool in self.tools for dock in tool.docks),
            self.dock_legend,
        ):
            view_menu.addAction(dock.toggleViewAction())
        tools_menu = menu.addMenu("&Tools")
        for tool in self.tools:
            for dock in tool.docks:
                action = tools_menu.addAction(dock.windowTitle())
                action.triggered.connect(lambda _=False, t=tool, d=dock: t.show_dock(d))
        tools_menu.addSeparator()
        tools_menu.addAction(self.action_registration_benchmark)
        help_menu = menu.addMenu("&Help")
        help_menu.addAction(self.action_shortcuts)
        help_menu.addAction(self.action_about)
        self._rebuild_recent_menu(self.settings.recent_files())

    def _build_toolbar(self) -> None:
        toolbar = QToolBar("Main", self)
        toolbar.setObjectName("toolbar_main")
        toolbar.setIconSize(QSize(20, 20))
        toolbar.setToolButtonStyle(Qt.ToolButtonStyle.ToolButtonTextBesideIcon)
        for action in (self.action_open, self.action_save_project, self.action_export_layer):
            toolbar.addAction(action)
        toolbar.addSeparator()
        toolbar.addAction(self.action_undo)
        toolbar.addAction(self.action_redo)
        toolbar.addSeparator()
        toolbar.addAction(self.action_run_segmentation)
        toolbar.addAction(self.action_reset_view)
        for action in (self.action_undo, self.action_redo):
            # Their text names the command ("Undo Segment 'temple'"): too long for a toolbar.
            toolbar.widgetForAction(action).setToolButtonStyle(
                Qt.ToolButtonStyle.ToolButtonIconOnly
            )
        self.addToolBar(Qt.ToolBarArea.TopToolBarArea, toolbar)
        self.toolbar = toolbar

    def _connect(self) -> None:
        s, c = self.state, self.controller
        s.layer_added.connect(self._on_layer_added)
        s.layer_removed.connect(self._on_layer_removed)
        s.layer_changed.connect(self._draw_layer)
        s.layer_visibility_changed.connect(self._on_layer_visibility_changed)
        s.colouring_changed.connect(self._draw_layer)
        s.current_layer_changed.connect(self._on_current_layer_changed)
        s.point_size_changed.connect(self._on_point_size_changed)
        s.class_colours_changed.connect(self._on_classes_changed)
        s.class_visibility_changed.connect(self._on_classes_changed)
        s.parameters_changed.connect(self._on_parameters_changed)
        c.error_raised.connect(self.show_error)
        c.status_message.connect(lambda text, ms: self.statusBar().showMessage(text, ms))
        c.job_started.connect(self._on_job_started)
        c.job_progress.connect(self._on_job_progress)
        c.workers.busy_changed.connect(self._set_busy)
        c.preview_ready.connect(self._on_preview_ready)
        c.preview_cleared.connect(self._on_preview_cleared)
        c.recent_files_changed.connect(self._rebuild_recent_menu)
        c.project_folder_changed.connect(self._on_project_folder_changed)
        # A reopened project replaces every layer at once: frame them all.
        c.project_opened.connect(lambda _folder: self.viewport.reset_camera())
        self.layers_panel.remove_requested.connect(c.remove_layer)
        self.preprocess_panel.run_requested.connect(c.run_preprocess)
        self.ransac_panel.suggest_requested.connect(c.suggest_thresholds)
        self.ransac_panel.run_requested.connect(c.run_segmentation)
        s.design_model_changed.connect(self._draw_design_model)
        s.risk_result_changed.connect(lambda: self.highlight_risk_object(None))
        c.risk_computed.connect(lambda _id: self.show_risk_panel())
        self.risk_panel.load_model_requested.connect(self.load_model_dialog)
        self.risk_panel.compute_requested.connect(c.compute_risk)
        self.risk_panel.object_activated.connect(self.fly_to_risk_object)
        self.risk_panel.export_csv_requested.connect(self.export_risk_csv_dialog)
        self.risk_panel.export_report_requested.connect(self.export_risk_report_dialog)
        c.undo_stack.cleanChanged.connect(lambda _clean: self._update_title())

    def _restore_window(self) -> None:
        geometry = self.settings.geometry()
        if geometry is not None:
            self.restoreGeometry(geometry)
        else:
            self.resize(1500, 920)
        window_state = self.settings.window_state()
        self._docks_fitted = window_state is not None and self.restoreState(window_state)

    def _fit_docks(self) -> None:
        """Split each dock column so its fixed-size panel shows whole (first show only).

        The Preprocess and RANSAC panels have a natural height; the Layers list and
        the legend table take what is left, so at 1280x800 nothing needs scrolling.
        """
        for top, fixed, fixed_first in (
            (self.dock_layers, self.dock_preprocess, False),
            (self.dock_ransac, self.dock_legend, True),
        ):
            if not (top.isVisible() and fixed.isVisible()):
                continue
            total = top.height() + fixed.height()
            dock = top if fixed_first else fixed
            other = fixed if fixed_first else top
            panel = dock.widget().widget()
            title = dock.height() - dock.widget().height()
            # Two lines of slack: the RANSAC panel's preview summary wraps onto two lines.
            need = panel.minimumSizeHint().height() + title + 2 * self.fontMetrics().lineSpacing()
            other_need = other.widget().widget().minimumSizeHint().height() + title
            if need + other_need > total:
                need = max(total * need // (need + other_need), title)
            self.resizeDocks([dock, other], [need, total - need], Qt.Orientation.Vertical)

    def showEvent(self, event) -> None:  # noqa: N802
        super().showEvent(event)
        if not self._docks_fitted:
            self._docks_fitted = True
            # Segmentation and Preprocess are their columns' first tools: their tabs open.
            self.dock_ransac.raise_()
            self.dock_preprocess.raise_()
            self._fit_docks()

    # drawing ----------------------------------------------------------------------
    def display_points(self, layer_id: int) -> np.ndarray:
        """The points of a layer that are drawn (a fixed subset of big layers)."""
        layer = self.state.layer(layer_id)
        cached = self._display_cache.get(layer_id)
        if cached is not None and cached[0] == id(layer.cloud.points):
            return cached[1]
        points = layer.cloud.points
        if layer.display_index is not None:
            points = np.ascontiguousarray(points[layer.display_index])
        self._display_cache[layer_id] = (id(layer.cloud.points), points)
        return points

    def _display_field(self, layer_id: int, name: str) -> np.ndarray:
        layer = self.state.layer(layer_id)
        values = layer.cloud.fields[name]
        return values if layer.display_index is None else values[layer.display_index]

    def _draw_layer(self, layer_id: int) -> None:
        if self._closed or not self.state.has_layer(layer_id):
            return
        layer = self.state.layer(layer_id)
        points = self.display_points(layer_id)
        visible = layer.visible and not self._previewing(layer_id)
        mode = layer.colour_by
        cloud = layer.cloud
        if mode in cloud.label_field_names():
            labels = np.asarray(self._display_field(layer_id, mode))
            codes = class_counts(labels) if len(labels) else {}
            colours = self.state.class_colours(mode, codes.keys())
            self.viewport.show_classes(
                layer_id,
                points,
                labels,
                colours,
                hidden=self.state.hidden_classes(mode),
                visible=visible,
            )
        elif mode == RISK_BANDS_MODE and DISTANCE_FIELD in cloud.fields:
            self.viewport.show_cloud(
                layer_id, points, rgb=self._risk_band_rgb(layer_id), visible=visible
            )
        elif mode == DISTANCE_MODE and DISTANCE_FIELD in cloud.fields:
            distance = np.asarray(self._display_field(layer_id, DISTANCE_FIELD), np.float64)
            signed = bool(np.nanmin(distance, initial=0.0) < 0.0)
            # inf (beyond a cloud reference's search radius) is drawn as "no value" grey.
            distance = np.where(np.isfinite(distance), distance, np.nan)
            _, danger = self.state.risk_thresholds()
            top = max(robust_range(np.abs(distance))[1], 1.5 * danger)
            self.viewport.show_cloud(
                layer_id,
                points,
                scalars=distance if signed else np.abs(distance),
                scalar_title="Signed dist. (m)" if signed else "Distance (m)",
                cmap=str(self.state.parameters("risk").get("cmap", "viridis")),
                clim=(-top, top) if signed else (0.0, top),
                visible=visible,
            )
        elif mode == RGB and RGB in cloud.fields:
            self.viewport.show_cloud(
                layer_id,
                points,
                rgb=rgb_to_uint8(self._display_field(layer_id, RGB)),
                visible=visible,
            )
        else:
            if mode == HEIGHT_MODE or mode not in cloud.fields:
                scalars, title = points[:, 2], "Height z (m)"
            else:
                scalars = np.asarray(self._display_field(layer_id, mode), dtype=np.float64)
                title = "Intensity" if mode == INTENSITY else mode
            cmap = "viridis" if mode == HEIGHT_MODE else "cividis"
            self.viewport.show_cloud(
                layer_id,
                points,
                scalars=scalars,
                scalar_title=title,
                cmap=cmap,
                clim=robust_range(scalars),
                visible=visible,
            )
        self._update_scalar_bar()
        self._update_status()

    def _risk_band_rgb(self, layer_id: int) -> np.ndarray:
        """Band colours of a risk layer's drawn points at the current thresholds (live)."""
        from processing.risk import BAND_COLOURS, RiskThresholds, classify_bands

        caution, danger = self.state.risk_thresholds()
        distance = self._display_field(layer_id, DISTANCE_FIELD)
        bands = classify_bands(distance, RiskThresholds(caution=caution, danger=danger))
        lut = np.array([BAND_COLOURS[code] for code in sorted(BAND_COLOURS)], dtype=np.uint8)
        return lut[np.asarray(bands, dtype=np.intp)]

    def _update_scalar_bar(self) -> None:
        current = self.state.current_id
        if self._previewing(current) or not self.viewport.has_cloud(current):
            self.viewport.set_scalar_bar(None)
        else:
            self.viewport.set_scalar_bar(current)

    def _previewing(self, layer_id: int) -> bool:
        preview = self.controller.preview
        return preview is not None and preview.layer_id == layer_id

    def _on_layer_added(self, layer_id: int) -> None:
        self._draw_layer(layer_id)
        layer = self.state.layer(layer_id)
        if layer.display_index is not None:
            self.statusBar().showMessage(
                f"{layer.name}: showing a random {layer.n_displayed:,} of {layer.n_points:,} points "
                "to keep the view fluid; every point is processed and exported.",
                10000,
            )
        if len(self.state.layers) == 1:
            if self.state.design_model is not None:
                self._draw_design_model()  # now in the first scan's frame
            self.viewport.reset_camera()

    def _on_layer_removed(self, layer_id: int) -> None:
        result = self.state.risk_result
        if result is not None and result.layer_id == layer_id:
            self.highlight_risk_object(None)
        self._display_cache.pop(layer_id, None)
        self.viewport.remove(layer_id)
        self._update_status()

    def _on_layer_visibility_changed(self, layer_id: int, visible: bool) -> None:
        self.viewport.set_visible(layer_id, visible and not self._previewing(layer_id))
        self._update_scalar_bar()
        self._update_status()

    def _on_current_layer_changed(self, _layer_id: int) -> None:
        self._update_scalar_bar()
        self._update_status()

    def _on_point_size_changed(self, size: float) -> None:
        self.viewport.set_point_size(size)
        self.settings.set_point_size(size)

    def _on_classes_changed(self, field_name: str) -> None:
        for layer in self.state.layers:
            if layer.colour_by == field_name:
                self._draw_layer(layer.id)
        if self.controller.preview is not None and field_name == BUILDING_CLASS_FIELD:
            self._draw_preview(self.controller.preview, emit=False)

    def _on_parameters_changed(self, section: str) -> None:
        self.settings.set_parameters(self.state.all_parameters())
        if section == "risk":
            # Thresholds recolour the bands live; the distances are not recomputed.
            for layer in self.state.layers:
                if layer.colour_by in (RISK_BANDS_MODE, DISTANCE_MODE):
                    self._draw_layer(layer.id)
            self.viewport.set_mesh_visible(MODEL_KEY, self._model_shown())

    # risk map ---------------------------------------------------------------------
    def _model_shown(self) -> bool:
        return bool(self.state.parameters("risk").get("show_model", True))

    def _draw_design_model(self) -> None:
        if self._closed:
            return
        model = self.state.design_model
        if model is None:
            self.viewport.remove(MODEL_KEY)
            return
        shift = self.state.shift
        if shift is not None and not np.allclose(model.shift, shift):
            model = model.with_shift(shift)
        self.viewport.show_mesh(
            MODEL_KEY,
            model.vertices,
            model.triangles,
            opacity=MODEL_OPACITY,
            visible=self._model_shown(),
        )
        if not self.state.layers:
            self.viewport.reset_camera()

    def _give_risk_dock_room(self) -> None:
        self.give_dock_room(self.dock_risk)

    def give_dock_room(self, dock: QDockWidget) -> None:
        """Let a tool panel (tables, plots, exports) show whole if it can.

        It shares its column with the legend (right) or the layer list (left); that dock
        keeps at least its own minimum, and the tool's dock never shrinks here.
        """
        if self._closed or not dock.isVisible() or dock.isFloating():
            return
        area = self.dockWidgetArea(dock)
        partner = next(
            (
                other
                for other in (self.dock_legend, self.dock_layers)
                if other.isVisible()
                and not other.isFloating()
                and self.dockWidgetArea(other) == area
                and other is not dock
            ),
            None,
        )
        if partner is None:
            return
        total = dock.height() + partner.height()
        title = dock.height() - dock.widget().height()
        # The tab bar under the tabified docks is part of neither dock's height.
        need = dock.widget().widget().sizeHint().height() + title
        need += 2 * self.fontMetrics().lineSpacing()
        partner_need = partner.widget().widget().minimumSizeHint().height() + title
        wanted = min(need, total - partner_need)
        if total > 0 and wanted > dock.height():
            order = [dock, partner]
            sizes = [wanted, total - wanted]
            self.resizeDocks(order, sizes, Qt.Orientation.Vertical)

    def show_risk_panel(self) -> None:
        self.dock_risk.show()
        self.dock_risk.raise_()
        QTimer.singleShot(0, self._give_risk_dock_room)

    def fly_to_risk_object(self, index: int) -> None:
        """Fly the camera to object ``index`` of the risk result and highlight its points."""
        result = self.state.risk_result
        if result is None or not self.state.has_layer(result.layer_id):
            return
        objects = result.analysis.objects
        if not 0 <= index < len(objects):
            return
        obj = objects[index]
        cloud = self.state.layer(result.layer_id).cloud
        centre = np.asarray(obj.centroid, dtype=np.float64) - cloud.shift
        radius = max(0.5 * float(np.linalg.norm(obj.extents)), 0.5)
        self.highlight_risk_object(index)
        self.viewport.fly_to(centre, radius)

    def highlight_risk_object(self, index: int | None) -> None:
        result = self.state.risk_result
        if (
            index is None
            or result is None
            or not self.state.has_layer(result.layer_id)
            or not 0 <= index < len(result.analysis.objects)
        ):
            self.highlighted_object = None
            self.viewport.highlight(None)
            return
        obj = result.analysis.objects[index]
        points = self.state.layer(result.layer_id).cloud.points[np.asarray(obj.indices)]
        self.highlighted_object = index
        self.viewport.highlight(points)

    def load_model_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(
            self, "Load design model", self.settings.last_folder(), MODEL_FILTER
        )
        if path:
            self.controller.load_design_model(path)

    def _risk_file_stem(self) -> str:
        result = self.state.risk_result
        if result is None or not self.state.has_layer(result.layer_id):
            return "risk"
        name = self.state.layer(result.layer_id).name
        return name.replace(" · ", "_").replace(" ", "_")

    def export_risk_csv_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(
            self,
            "Export risk objects",
            str(Path(self.settings.last_folder()) / f"{self._risk_file_stem()}_objects.csv"),
            "CSV (*.csv)",
        )
        if path:
            self.controller.export_risk_csv(path)

    def export_risk_report_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(
            self,
            "Export risk report",
            str(Path(self.settings.last_folder()) / f"{self._risk_file_stem()}_report.html"),
            "HTML report (*.html)",
        )
        if path:
            self.export_risk_report(path)

    def export_risk_report(self, path):
        """Write the HTML report with three views of the scene (iso, top, front)."""
        if self.state.risk_result is None:
            self.statusBar().showMessage("Compute a risk map first.", 4000)
            return None
        try:
            screenshots = self.viewport.view_screenshots(("iso", "top", "front"))
        except RuntimeError:
            screenshots = []
        return self.controller.export_risk_report(path, screenshots=screenshots)

    # preview ----------------------------------------------------------------------
    def _draw_preview(self, preview: PreviewResult, *, emit: bool = True) -> None:
        codes = class_counts(preview.labels)
        colours = self.state.class_colours(BUILDING_CLASS_FIELD, codes.keys())
        self.viewport.show_classes(
            PREVIEW_KEY,
            preview.points,
            preview.labels,
            colours,
            hidden=self.state.hidden_classes(BUILDING_CLASS_FIELD),
            point_size=self._preview_point_size(preview),
        )
        self.viewport.set_visible(preview.layer_id, False)
        self.viewport.set_scalar_bar(None)
        self.viewport.render_now()
        latency = 1000.0 * (time.perf_counter() - preview.requested_at)
        shares = ", ".join(
            f"{self.state.class_name(BUILDING_CLASS_FIELD, c)} {100.0 * n / max(len(preview.labels), 1):.0f}%"
            for c, n in sorted(codes.items(), key=lambda kv: -kv[1])[:4]
        )
        self.ransac_panel.set_preview_text(
            f"Preview of {len(preview.points):,} points: {preview.n_planes} planes — {shares}. "
            f"({preview.compute_ms:.0f} ms)"
        )
        self.legend_panel.show_preview({c: n for c, n in codes.items() if n}, len(preview.points))
        if emit:
            self.preview_drawn.emit(latency)

    def _preview_point_size(self, preview: PreviewResult) -> float:
        shown = (
            self.state.layer(preview.layer_id).n_displayed
            if self.state.has_layer(preview.layer_id)
            else len(preview.points)
        )
        return preview_point_size(self.state.point_size, shown, len(preview.points))

    def _on_preview_ready(self, preview: PreviewResult) -> None:
        if not self._closed:
            self._draw_preview(preview)

    def _on_preview_cleared(self) -> None:
        if self._closed:
            return
        self.viewport.remove(PREVIEW_KEY)
        for layer in self.state.layers:
            self.viewport.set_visible(layer.id, layer.visible)
        self._update_scalar_bar()
        self.ransac_panel.set_preview_text("")
        self.legend_panel.show_preview(None)

    # status -----------------------------------------------------------------------
    def _update_status(self) -> None:
        layers = self.state.layers
        layer = self.state.current_layer
        if layer is None:
            self.label_counts.setText("No layers")
        else:
            shown = sum(self.viewport.n_points_shown(lay.id) for lay in layers if lay.visible)
            self.label_counts.setText(
                f"{len(layers)} layer{'s' if len(layers) != 1 else ''} · {layer.name}: "
                f"{layer.n_points:,} pts · {shown:,} drawn"
            )
        self.label_status_shift.setText(format_shift(self.state.shift))

    def _update_title(self) -> None:
        if self._closed:
            return
        folder = self.controller.project_folder
        name = folder.name if folder is not None else "untitled"
        dirty = "" if self.controller.undo_stack.isClean() else " •"
        self.setWindowTitle(f"BuildScan — {name}{dirty}")

    def _on_project_folder_changed(self, _folder: str) -> None:
        self._update_title()

    def _on_job_started(self, name: str) -> None:
        # Busy (animated) until the job reports a real fraction: a reader that
        # reports only its start and end must not look frozen at 0%.
        self.progress_job.setRange(0, 0)
        self.progress_job.setValue(0)
        self.progress_job.setFormat(f"{name} %p%")
        self.statusBar().showMessage(f"{name}…")

    def _on_job_progress(self, fraction: float, message: str) -> None:
        if 0.0 < fraction < 1.0 and self.progress_job.maximum() == 0:
            self.progress_job.setRange(0, 1000)
        if self.progress_job.maximum() > 0:
            self.progress_job.setValue(int(round(fraction * 1000)))
        if message:
            self.statusBar().showMessage(message)

    def _set_busy(self, busy: bool) -> None:
        self.progress_job.setVisible(busy)
        self.button_cancel.setVisible(busy)
        self.button_cancel.setEnabled(busy)
        self.action_cancel.setEnabled(busy)
        self.action_run_segmentation.setEnabled(not busy)
        self.ransac_panel.set_busy(busy)
        self.preprocess_panel.set_busy(busy)
        self.risk_panel.set_busy(busy)
        if not busy:
            self.progress_job.setRange(0, 1000)
            self.progress_job.setValue(0)
            self._update_status()

    def show_error(self, title: str, message: str, details: str = "") -> None:
        """Show an error without blocking (``open()``), and keep it in ``last_error``."""
        self.last_error = (title, message)
        self.statusBar().showMessage(message, 10000)
        if self._closed:
            return
        box = QMessageBox(
            QMessageBox.Icon.Warning, title, message, QMessageBox.StandardButton.Ok, self
        )
        box.setObjectName("message_error")
        if details:
            box.setDetailedText(details)
        self.message_box = box
        box.open()

    # file actions -----------------------------------------------------------------
    def open_files(self, paths) -> None:
        self.controller.open_files([Path(p) for p in paths])

    def open_dialog(self) -> None:
        from processing.io import open_dialog_filter

        paths, _ = QFileDialog.getOpenFileNames(
            self, "Open point clouds", self.settings.last_folder(), open_dialog_filter()
        )
        if paths:
            self.open_files(paths)

    def _rebuild_recent_menu(self, files: list) -> None:
        self.menu_recent.clear()
        for path in files:
            action = self.menu_recent.addAction(Path(path).name)
            action.setToolTip(str(path))
            action.setStatusTip(str(path))
            action.triggered.connect(lambda _=False, p=path: self.open_files([p]))
        if files:
            self.menu_recent.addSeparator()
            clear = self.menu_recent.addAction("Clear list")
            clear.triggered.connect(self._clear_recent)
        self.menu_recent.setEnabled(bool(files))

    def _clear_recent(self) -> None:
        self.settings.clear_recent_files()
        self._rebuild_recent_menu([])

    def export_dialog(self) -> None:
        from processing.io import save_dialog_filter

        layer = self.state.current_layer
        if layer is None:
            self.statusBar().showMessage("No layer to export.", 4000)
            return
        suggested = str(
            Path(self.settings.last_folder())
            / f"{layer.name.replace(' · ', '_').replace(' ', '_')}.laz"
        )
        path, _ = QFileDialog.getSaveFileName(self, "Export layer", suggested, save_dialog_filter())
        if path:
            self.controller.export_layer(layer.id, path)

    def save_project(self) -> None:
        if self.controller.project_folder is None:
            self.save_project_as_dialog()
        else:
            self.controller.save_project(self.controller.project_folder)

    def save_project_as_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(
            self, "Save project to folder", self.settings.last_folder()
        )
        if folder:
            self.controller.save_project(folder)

    def open_project_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(
            self, "Open project folder", self.settings.last_folder()
        )
        if folder:
            self.controller.open_project(folder)

    def screenshot_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(
            self,
            "Export screenshot",
            str(Path(self.settings.last_folder()) / "buildscan.png"),
            "PNG image (*.png)",
        )
        if path:
            self.export_screenshot(path)

    def export_screenshot(self, path) -> Path:
        path = Path(path)
        if path.suffix.lower() != ".png":
            path = path.with_suffix(".png")
        try:
            image = self.viewport.screenshot_png()
            # Atomic like every output: never half a PNG, never over a file that was read.
            with atomic_output(path) as temporary:
                temporary.write_bytes(image)
        except ScanWriteError as error:
            self.show_error("BuildScan", str(error))
        else:
            self.statusBar().showMessage(f"Saved screenshot {path.name}.", 5000)
        return path

    def _remove_current_layer(self) -> None:
        if self.state.current_layer is not None:
            self.controller.remove_layer(self.state.current_id)

    def show_about(self) -> None:
        box = QMessageBox(
            QMessageBox.Icon.Information,
            "About BuildScan",
            "<b>BuildScan</b> — point-cloud workbench for buildings.<br>"
            "RANSAC planes and height bands split a scan into floor, walls, "
            "columns and roof.",
            QMessageBox.StandardButton.Ok,
            self,
        )
        self.message_box = box
        box.open()

    def show_shortcuts(self) -> None:
        rows = [
            ("Ctrl+O", "Open scan"),
            ("Ctrl+Shift+O", "Open project"),
            ("Ctrl+S", "Save project"),
            ("Ctrl+Shift+S", "Save project as"),
            ("Ctrl+E", "Export layer"),
            ("Ctrl+Z", "Undo"),
            ("Ctrl+Shift+Z / Ctrl+Y", "Redo"),
            ("F5", "Run segmentation"),
            ("Esc", "Cancel job"),
            ("R", "Reset view"),
            ("+ / −", "Point size"),
            ("Delete", "Remove layer"),
        ]
        text = "<table>" + "".join(
            f"<tr><td><b>{k}</b>&nbsp;&nbsp;</td><td>{v}</td></tr>" for k, v in rows
        )
        box = QMessageBox(
            QMessageBox.Icon.NoIcon,
            "Keyboard shortcuts",
            text + "</table>",
            QMessageBox.StandardButton.Ok,
            self,
        )
        self.message_box = box
        box.open()

    # drag and drop ----------------------------------------------------------------
    def dragEnterEvent(self, event) -> None:  # noqa: N802
        if event.mimeData().hasUrls() and any(u.isLocalFile() for u in event.mimeData().urls()):
            event.acceptProposedAction()
        else:
            event.ignore()

    def dragMoveEvent(self, event) -> None:  # noqa: N802
        self.dragEnterEvent(event)

    def dropEvent(self, event) -> None:  # noqa: N802
        paths = [Path(u.toLocalFile()) for u in event.mimeData().urls() if u.isLocalFile()]
        projects = [p for p in paths if p.is_dir()]
        files = [p for p in paths if not p.is_dir()]
        if files:
            self.open_files(files)
        for folder in projects[:1]:
            self.controller.open_project(folder)
        event.acceptProposedAction()

    # life cycle -------------------------------------------------------------------
    def closeEvent(self, event) -> None:  # noqa: N802
        if not self._closed:
            self._closed = True
            self.settings.set_window(self.saveGeometry(), self.saveState())
            self.settings.set_parameters(self.state.all_parameters())
            self.settings.sync()
            self.controller.shutdown()
            if self.message_box is not None:
                self.message_box.close()
            self.viewport.close()
        super().closeEvent(event)

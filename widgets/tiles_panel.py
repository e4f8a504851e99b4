"""Tiled-project panel: the level-of-detail view entry, per-tile progress, tiled operations.

The tile grid shows each XY tile of the store where it lies, coloured by the
state of the running operation (waiting, running, done, failed), so a failed
tile is seen and named at once.
"""

from __future__ import annotations

from PySide6.QtCore import QRectF, QSize, Qt, Signal
from PySide6.QtGui import QColor, QPainter, QPen
from PySide6.QtWidgets import (
    QComboBox,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QListWidget,
    QListWidgetItem,
    QPushButton,
    QSizePolicy,
    QSpinBox,
    QVBoxLayout,
    QWidget,
)

WAITING, RUNNING, DONE, FAILED = "waiting", "running", "done", "failed"
#: Okabe-Ito: grey waiting, blue running, bluish green done, vermillion failed.
STATUS_COLOURS = {
    WAITING: QColor(110, 115, 125),
    RUNNING: QColor(86, 180, 233),
    DONE: QColor(0, 158, 115),
    FAILED: QColor(213, 94, 0),
}
EMPTY_GRID_TEXT = (
    "No tiles yet. Import a scan as tiled, or open a tiled project, to see its tiles here."
)


class TileGridView(QWidget):
    """Draws the store's tiles at their grid positions in their status colours."""

    tile_clicked = Signal(str)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.setObjectName("tile_grid")
        self.setMinimumSize(160, 120)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Preferred)
        self._shape = (0, 0)
        self._positions: dict[str, tuple[int, int]] = {}
        self._status: dict[str, str] = {}

    def sizeHint(self) -> QSize:  # noqa: N802
        return QSize(240, 180)

    def set_tiles(self, shape: tuple[int, int], positions: dict[str, tuple[int, int]]) -> None:
        """``shape`` (columns, rows); ``positions`` tile id -> (ix, iy)."""
        self._shape = (max(int(shape[0]), 1), max(int(shape[1]), 1))
        self._positions = dict(positions)
        self._status = dict.fromkeys(self._positions, WAITING)
        self.update()

    def set_status(self, tile_id: str, status: str) -> None:
        if tile_id in self._status and status in STATUS_COLOURS:
            self._status[tile_id] = status
            self.update()

    def reset(self, status: str = WAITING) -> None:
        self._status = dict.fromkeys(self._positions, status)
        self.update()

    def status(self, tile_id: str) -> str | None:
        return self._status.get(tile_id)

    def counts(self) -> dict[str, int]:
        counts = dict.fromkeys(STATUS_COLOURS, 0)
        for status in self._status.values():
            counts[status] += 1
        return counts

    def has_grid(self) -> bool:
        return bool(self._positions) and min(self._shape) > 0

    def _cell(self) -> tuple[float, float, float] | None:
        """Cell size and grid origin in pixels; None when there is no grid to draw."""
        if not self.has_grid():
            return None
        columns, rows = self._shape
        size = min((self.width() - 4) / columns, (self.height() - 4) / rows)
        if size <= 0:
            return None
        x0 = (self.width() - size * columns) / 2
        y0 = (self.height() - size * rows) / 2
        return size, x0, y0

    def paintEvent(self, event) -> None:  # noqa: N802
        painter = QPainter(self)
        # An exception escaping with the painter still active crashes Qt on the next
        # paint or at exit, so the painter is ended whatever happens while drawing.
        try:
            self._paint(painter)
        finally:
            painter.end()

    def _paint(self, painter: QPainter) -> None:
        painter.setRenderHint(QPainter.RenderHint.Antialiasing, False)
        cell = self._cell()
        if cell is None:
            painter.setPen(self.palette().color(self.foregroundRole()))
            painter.drawText(
                QRectF(self.rect()).adjusted(8, 8, -8, -8),
                int(Qt.AlignmentFlag.AlignCenter | Qt.TextFlag.TextWordWrap),
                EMPTY_GRID_TEXT,
            )
            return
        size, x0, y0 = cell
        rows = self._shape[1]
        painter.setPen(QPen(QColor(30, 30, 30), 1))
        for tile_id, (ix, iy) in self._positions.items():
            # Row 0 is the southern edge: draw north up, as on a site plan.
            rect = QRectF(x0 + ix * size, y0 + (rows - 1 - iy) * size, size - 1, size - 1)
            painter.fillRect(rect, STATUS_COLOURS[self._status.get(tile_id, WAITING)])
            painter.drawRect(rect)

    def mousePressEvent(self, event) -> None:  # noqa: N802
        cell = self._cell()
        if cell is None:
            return
        size, x0, y0 = cell
        pos = event.position()
        ix = int((pos.x() - x0) // size)
        iy = self._shape[1] - 1 - int((pos.y() - y0) // size)
        for tile_id, where in self._positions.items():
            if where == (ix, iy):
                self.tile_clicked.emit(tile_id)
                return


class TilesPanel(QWidget):
    """The tiled project: its LOD view entry (checkbox = shown), budgets, tile progress, jobs.

    Methods run on the GUI thread.
    """

    import_requested = Signal()
    distance_requested = Signal()
    outliers_requested = Signal()
    classify_requested = Signal()
    denoise_requested = Signal()
    export_requested = Signal()
    cancel_requested = Signal()
    settings_requested = Signal()
    view_toggled = Signal(bool)
    budgets_changed = Signal(int, int)  # points while moving, points at rest
    open_requested = Signal()  # open a store folder
    import_streamed_requested = Signal()  # import the COPC file on screen into a store
    cache_changed = Signal(int)  # node cache budget, bytes
    class_toggled = Signal(int, bool)  # class code, shown
    colour_by_changed = Signal(str)  # a field of the view, "" for height

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.list_projects = QListWidget(objectName="list_tiled_projects")
        self.list_projects.setMaximumHeight(56)
        self.list_projects.itemChanged.connect(self._on_item_changed)
        self.label_project = QLabel("No tiled project. Open a large scan, or import one.")
        self.label_project.setObjectName("label_tiled_project")
        self.label_project.setWordWrap(True)
        self.label_drawn = QLabel("", objectName="label_lod_drawn")
        self.label_drawn.setWordWrap(True)
        self.spin_moving = QSpinBox(objectName="spin_lod_moving")
        self.spin_still = QSpinBox(objectName="spin_lod_still")
        for spin, tip in (
            (
                self.spin_moving,
                "Most points drawn while the camera moves (default ~2M); fewer when the "
                "renderer is slow, so every frame stays short.",
            ),
            (
                self.spin_still,
                "Most points drawn once the camera stops; fewer when the renderer is slow.",
            ),
        ):
            spin.setRange(10, 100_000)
            spin.setSingleStep(100)
            spin.setSuffix(" k points")
            spin.setToolTip(tip)
            spin.valueChanged.connect(self._on_budget_edited)
        self.spin_cache = QSpinBox(objectName="spin_lod_cache")
        self.spin_cache.setRange(64, 1_048_576)
        self.spin_cache.setSingleStep(256)
        self.spin_cache.setSuffix(" MB")
        self.spin_cache.setToolTip(
            "Memory the view keeps of the nodes it has read (default 1024 MB); the least "
            "recently used go first."
        )
        self.spin_cache.valueChanged.connect(lambda mb: self.cache_changed.emit(int(mb) * 2**20))
        self.combo_colour = QComboBox(objectName="combo_tiled_colour")
        self.combo_colour.setToolTip("Colour the view by height or by a field of its points.")
        self.combo_colour.currentIndexChanged.connect(self._on_colour_chosen)
        self.list_classes = QListWidget(objectName="list_tiled_classes")
        self.list_classes.setMaximumHeight(110)
        self.list_classes.setToolTip("Untick a class to hide its points in the view.")
        self.list_classes.setVisible(False)
        self.list_classes.itemChanged.connect(self._on_class_item_changed)

        self.button_import = QPushButton("Import…", objectName="button_tiled_import")
        self.button_import.setToolTip("Build a tiled store of a scan (streaming) and view it.")
        self.button_open = QPushButton("Open store…", objectName="button_tiled_open")
        self.button_open.setToolTip("View a tile store folder (streamed by level of detail).")
        self.button_open.clicked.connect(self.open_requested)
        self.button_import_streamed = QPushButton(
            "Import into a store", objectName="button_import_streamed"
        )
        self.button_import_streamed.setToolTip(
            "Import the COPC file on screen into a tile store, to process it tile by tile."
        )
        self.button_import_streamed.setVisible(False)
        self.button_import_streamed.clicked.connect(self.import_streamed_requested)
        self.button_distance = QPushButton(
            "Distance map (tiled)", objectName="button_tiled_distance"
        )
        self.button_distance.setToolTip(
            "Distances of every point to the design model, tile by tile on the Dask cluster."
        )
        self.button_outliers = QPushButton("Outliers (tiled)", objectName="button_tiled_outliers")
        self.button_outliers.setToolTip(
            "Statistical outlier removal (Preprocess panel's k and α) tile by tile on Dask; "
            "the cleaned store becomes the viewed project."
        )
        self.button_classify = QPushButton("Classify (tiled)", objectName="button_tiled_classify")
        self.button_classify.setToolTip(
            "Semantic classes with the Semantic panel's model, tile by tile on Dask (each "
            "tile with a halo of one inference crop); the labelled store becomes the project."
        )
        self.button_denoise = QPushButton("Denoise (tiled)", objectName="button_tiled_denoise")
        self.button_denoise.setToolTip(
            "VAE denoising: features tile by tile on Dask, the VAE and clustering fitted on "
            "a sample, every tile assigned and its noise clusters dropped; the cleaned store "
            "becomes the project."
        )
        self.label_results = QLabel("", objectName="label_tiled_results")
        self.label_results.setWordWrap(True)
        self.label_results.setVisible(False)
        self.button_export = QPushButton("Export LAZ…", objectName="button_tiled_export")
        self.button_export.setToolTip("Write the viewed tiled project to one LAS/LAZ file.")
        self.button_cancel = QPushButton("Cancel", objectName="button_tiled_cancel")
        self.button_settings = QPushButton("Cluster…", objectName="button_cluster_settings")
        self.button_settings.setToolTip("Local workers or a scheduler address; tile size.")
        self.button_import.clicked.connect(self.import_requested)
        self.button_distance.clicked.connect(self.distance_requested)
        self.button_outliers.clicked.connect(self.outliers_requested)
        self.button_classify.clicked.connect(self.classify_requested)
        self.button_denoise.clicked.connect(self.denoise_requested)
        self.button_export.clicked.connect(self.export_requested)
        self.button_cancel.clicked.connect(self.cancel_requested)
        self.button_settings.clicked.connect(self.settings_requested)

        self.grid = TileGridView()
        self.label_tiles = QLabel("", objectName="label_tile_counts")
        self.label_tiles.setWordWrap(True)
        self.list_failed = QListWidget(objectName="list_failed_tiles")
        self.list_failed.setMaximumHeight(70)
        self.list_failed.setVisible(False)
        self.label_cluster = QLabel("Cluster: not started", objectName="label_panel_cluster")
        self.label_cluster.setWordWrap(True)

        view_box = QGroupBox("Level-of-detail view")
        view_form = QFormLayout(view_box)
        view_form.addRow(self.list_projects)
        view_form.addRow(self.label_project)
        view_form.addRow("While moving", self.spin_moving)
        view_form.addRow("At rest", self.spin_still)
        view_form.addRow("Node cache", self.spin_cache)
        view_form.addRow("Colour by", self.combo_colour)
        view_form.addRow(self.label_drawn)
        view_form.addRow(self.button_import_streamed)
        view_form.addRow(self.list_classes)
        jobs_box = QGroupBox("Tiled operations")
        jobs = QVBoxLayout(jobs_box)
        row = QHBoxLayout()
        row.addWidget(self.button_import)
        row.addWidget(self.button_open)
        row.addWidget(self.button_settings)
        jobs.addLayout(row)
        row = QHBoxLayout()
        row.addWidget(self.button_distance)
        row.addWidget(self.button_outliers)
        jobs.addLayout(row)
        row = QHBoxLayout()
        row.addWidget(self.button_classify)
        row.addWidget(self.button_denoise)
        jobs.addLayout(row)
        row = QHBoxLayout()
        row.addWidget(self.button_export)
        row.addWidget(self.button_cancel)
        jobs.addLayout(row)
        jobs.addWidget(self.grid)
        jobs.addWidget(self.label_tiles)
        jobs.addWidget(self.list_failed)
        jobs.addWidget(self.label_cluster)
        jobs.addWidget(self.label_results)
        layout = QVBoxLayout(self)
        layout.addWidget(view_box)
        layout.addWidget(jobs_box)
        layout.addStretch(1)
        self._sync_from_state()

    def _sync_from_state(self) -> None:
        self.set_budgets(2_000_000, 6_000_000)
        self.set_project(None)
        self.set_running(False)

    # project entry ------------------------------------------------------------------
    def set_project(self, name: str | None, text: str = "", *, shown: bool = True) -> None:
        self.list_projects.blockSignals(True)
        self.list_projects.clear()
        if name is not None:
            item = QListWidgetItem(name)
            item.setFlags(item.flags() | Qt.ItemFlag.ItemIsUserCheckable)
            item.setCheckState(Qt.CheckState.Checked if shown else Qt.CheckState.Unchecked)
            item.setToolTip("Tick to show the level-of-detail view of the tiled project.")
            self.list_projects.addItem(item)
        self.list_projects.blockSignals(False)
        self.label_project.setText(
            text if name is not None else "No tiled project. Open a large scan, or import one."
        )
        self.button_distance.setEnabled(name is not None)
        self.button_outliers.setEnabled(name is not None)
        self.button_classify.setEnabled(name is not None)
        self.button_denoise.setEnabled(name is not None)
        self.button_export.setEnabled(name is not None)

    def is_view_checked(self) -> bool:
        item = self.list_projects.item(0)
        return item is not None and item.checkState() == Qt.CheckState.Checked

    def set_view_checked(self, checked: bool) -> None:
        item = self.list_projects.item(0)
        if item is not None:
            item.setCheckState(Qt.CheckState.Checked if checked else Qt.CheckState.Unchecked)

    def _on_item_changed(self, item: QListWidgetItem) -> None:
        self.view_toggled.emit(item.checkState() == Qt.CheckState.Checked)

    def set_drawn(self, text: str) -> None:
        self.label_drawn.setText(text)

    def set_budgets(self, moving: int, still: int) -> None:
        for spin, value in ((self.spin_moving, moving), (self.spin_still, still)):
            spin.blockSignals(True)
            spin.setValue(max(int(round(value / 1000)), spin.minimum()))
            spin.blockSignals(False)

    def budgets(self) -> tuple[int, int]:
        return 1000 * self.spin_moving.value(), 1000 * self.spin_still.value()

    def _on_budget_edited(self, _value: int) -> None:
        self.budgets_changed.emit(*self.budgets())

    def set_cache_bytes(self, n_bytes: int) -> None:
        self.spin_cache.blockSignals(True)
        self.spin_cache.setValue(max(int(n_bytes) // 2**20, self.spin_cache.minimum()))
        self.spin_cache.blockSignals(False)

    def set_colour_fields(self, names: list[str], current: str = "") -> None:
        """The fields the view can be coloured by (height first); ``current`` is chosen."""
        self.combo_colour.blockSignals(True)
        self.combo_colour.clear()
        self.combo_colour.addItem("Height z", "")
        for name in names:
            self.combo_colour.addItem(name, name)
        index = self.combo_colour.findData(current)
        self.combo_colour.setCurrentIndex(max(index, 0))
        self.combo_colour.blockSignals(False)

    def colour_field(self) -> str:
        return str(self.combo_colour.currentData() or "")

    def _on_colour_chosen(self, _index: int) -> None:
        self.colour_by_changed.emit(self.colour_field())

    def set_streamed_file(self, streamed: bool) -> None:
        """A file streamed without a store (COPC) is on screen: offer its import; the tiled
        operations need a store."""
        self.button_import_streamed.setVisible(streamed)
        if streamed:
            for button in self._store_buttons():
                button.setEnabled(False)

    def _store_buttons(self) -> list[QPushButton]:
        return [
            self.button_distance,
            self.button_outliers,
            self.button_classify,
            self.button_denoise,
            self.button_export,
        ]

    def set_classes(self, classes: list[tuple[int, str, tuple[int, int, int]]]) -> None:
        """The classes of the classified view, ticked (shown); empty hides the list."""
        self.list_classes.blockSignals(True)
        self.list_classes.clear()
        for code, name, rgb in classes:
            item = QListWidgetItem(name)
            item.setData(Qt.ItemDataRole.UserRole, int(code))
            item.setFlags(item.flags() | Qt.ItemFlag.ItemIsUserCheckable)
            item.setCheckState(Qt.CheckState.Checked)
            item.setForeground(QColor(*rgb))
            self.list_classes.addItem(item)
        self.list_classes.blockSignals(False)
        self.list_classes.setVisible(bool(classes))

    def _on_class_item_changed(self, item: QListWidgetItem) -> None:
        self.class_toggled.emit(
            int(item.data(Qt.ItemDataRole.UserRole)), item.checkState() == Qt.CheckState.Checked
        )

    # tiles ----------------------------------------------------------------------------
    def set_tiles(self, shape, positions: dict[str, tuple[int, int]]) -> None:
        self.grid.set_tiles(shape, positions)
        self.list_failed.clear()
        self.list_failed.setVisible(False)
        self._update_counts()

    def set_tile_status(self, tile_id: str, status: str, message: str = "") -> None:
        self.grid.set_status(tile_id, status)
        if status == FAILED:
            self.list_failed.addItem(f"Tile {tile_id}: {message}" if message else f"Tile {tile_id}")
            self.list_failed.setVisible(True)
        self._update_counts()

    def reset_tiles(self, status: str = WAITING) -> None:
        self.grid.reset(status)
        self.list_failed.clear()
        self.list_failed.setVisible(False)
        self._update_counts()

    def _update_counts(self) -> None:
        counts = self.grid.counts()
        total = sum(counts.values())
        self.label_tiles.setText(
            f"{counts[DONE]} done · {counts[RUNNING]} running · {counts[FAILED]} failed "
            f"of {total} tiles"
            if total
            else ""
        )

    def set_results_text(self, text: str) -> None:
        """Summary of the last tiled result: classes, or risk objects (empty: hidden)."""
        self.label_results.setText(text)
        self.label_results.setVisible(bool(text))

    def set_cluster_text(self, text: str) -> None:
        self.label_cluster.setText(text)

    def set_running(self, running: bool) -> None:
        self.button_cancel.setEnabled(running)
        self.button_import.setEnabled(not running)
        self.button_open.setEnabled(not running)
        has_project = (
            self.list_projects.count() > 0 and not self.button_import_streamed.isVisibleTo(self)
        )
        for button in self._store_buttons():
            button.setEnabled(not running and has_project)

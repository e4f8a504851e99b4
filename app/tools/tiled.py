"""Tiled projects (docs/tiling.md): import big scans as a tile store, view them by level of detail,
run operations tile by tile on Dask with a per-tile progress grid.

Opening a LAS/LAZ/E57 file above the size limit (AppSettings.large_file_points, 20M
points by default; the count comes from the header, nothing is loaded) asks whether
to import it as a tiled project. The store is built on a worker (streaming) with its
own level of detail, which :class:`widgets.stream_view.StreamView` streams: the nodes
the camera needs are read on a worker under a memory budget, at most the moving
budget (~2M points) is drawn while the camera moves, and the view refines when it
rests. A store folder (``python main.py STORE_DIR``) and a COPC file open the same
way. Tiled jobs start a Dask cluster (local workers, or the scheduler named in the
settings) on first use and keep it until the window closes; the status bar then
shows it.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from PySide6.QtCore import QCoreApplication, QEvent, QObject, QTimer, Signal
from PySide6.QtWidgets import QFileDialog, QLabel, QMessageBox

from app.tools.base import Tool
from app.tools.host import MODEL_PATH_KEY
from processing.classes import default_class_colour
from processing.errors import BuildScanError
from processing.fields import DISTANCE_FIELD
from processing.progress import report, sub_progress
from processing.tiled.events import PASS_STARTED, TILE_DONE, TileEvent
from widgets.cluster_settings import ClusterSettingsDialog
from widgets.stream_view import StreamView, class_lookup
from widgets.tiles_panel import DONE, FAILED, RUNNING, WAITING, TilesPanel

#: Files whose header gives the point count without reading the points.
COUNTED_SUFFIXES = (".las", ".laz", ".e57")
LOD_KEY = "tiled"
PREVIEW_KEY = "tiled/preview"
IMPORT_FILTER = "Large scans (*.las *.laz *.e57);;All files (*)"


def file_point_count(path) -> int | None:
    """Points in a LAS/LAZ/E57 file from its header (None: another format or unreadable)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in COUNTED_SUFFIXES or not path.is_file():
        return None
    try:
        if suffix in (".las", ".laz"):
            import laspy

            with laspy.open(str(path)) as reader:
                return int(reader.header.point_count)
        import pye57

        e57 = pye57.E57(str(path))
        try:
            return int(sum(e57.get_header(i).point_count for i in range(e57.scan_count)))
        finally:
            with contextlib.suppress(Exception):
                e57.close()
    except Exception:  # noqa: BLE001 - a damaged header: let the normal reader say why
        return None


def class_rgb(codes: np.ndarray, table) -> np.ndarray:
    """(N, 3) uint8 colours of class ``codes`` (grey for codes the table lacks)."""
    lookup = np.full((max(256, int(max(table.codes)) + 1), 3), 128, dtype=np.uint8)
    for code, colour in table.colours.items():
        lookup[int(code)] = colour
    return lookup[np.clip(np.asarray(codes, dtype=np.int64), 0, len(lookup) - 1)]


#: Stores up to this many points may be viewed without their own LOD by building one in
#: memory (12 bytes a point and a 4-byte index: ~0.8 GB at 50M); bigger ones get a sample.
IN_MEMORY_POINTS = 50_000_000
#: Points of the sample a store too big for memory is viewed by when it has no usable LOD.
SAMPLE_POINTS = 10_000_000
#: Points of the coarse sample that fixes a distance map's colour range.
COLOUR_SAMPLE = 200_000
#: :func:`ask_lod_fallback` answers.
REBUILD, WITHOUT_LOD = "rebuild", "without"


@dataclass(frozen=True, eq=False)
class StoreView:
    """What a view of a project draws: a node source, how it was made, and its in-memory LOD.

    ``mode``: ``"stream"`` (the store's own LOD), ``"memory"`` (a LOD built in memory:
    ``lod`` maps store fields to its points), ``"sample"`` (a LOD of a sample: no
    per-point colouring) or ``"copc"`` (a COPC file); ``note`` says why a store is not
    streamed from its own LOD.
    """

    source: object
    mode: str
    lod: object = None
    note: str = ""


def is_store_dir(path) -> bool:
    """Whether ``path`` is a tile store folder (a Zarr group with the store's index)."""
    path = Path(path)
    return path.is_dir() and (path / "zarr.json").is_file() and (path / "tiles").is_dir()


def _close_source(source) -> None:
    with contextlib.suppress(Exception):
        source.close()


def memory_view(store, *, progress=None, cancel=None, preview=None) -> StoreView:
    """A view of ``store`` without its own LOD (worker thread): a LOD built in memory of
    every point when it fits (:data:`IN_MEMORY_POINTS`), else of an even sample."""
    from processing.lod import build_lod, build_store_lod, preview_points
    from processing.lodstream.memory import source_from_lod

    if store.n_points <= IN_MEMORY_POINTS:
        lod = build_store_lod(store, progress=progress, cancel=cancel, preview=preview)
        source = source_from_lod(lod, name=store.name, shift=np.asarray(store.shift))
        return StoreView(source, "memory", lod)
    report(progress, 0.0, f"Reading a {SAMPLE_POINTS:,}-point sample of {store.name}")
    sample = store.sample(SAMPLE_POINTS, rng=0, fields=[])
    points = np.asarray(sample.points, dtype=np.float32)
    if preview is not None:
        preview(preview_points(points))
    lod = build_lod(points, rng=0, progress=sub_progress(progress, 0.6, 1.0), cancel=cancel)
    return StoreView(source_from_lod(lod, name=store.name, shift=np.asarray(store.shift)), "sample")


def viewable_store(store, *, progress=None, cancel=None, preview=None) -> StoreView:
    """The view of a store just written (worker thread): its own LOD, or one in memory."""
    from processing.tiled.store_lod import StoreLodSource, lod_problem

    problem = lod_problem(store)
    if problem is None:
        return StoreView(StoreLodSource(store), "stream")
    view = memory_view(store, progress=progress, cancel=cancel, preview=preview)
    return replace(view, note=problem)


def field_source(points_store, derived, view: StoreView, field_name: str):
    """A source with the view's nodes whose ``field_name`` comes from ``derived`` (a store
    with the same tiles and points, e.g. a distance map's output); None for a sample view.
    Runs on a worker thread."""
    if view.mode == "stream":
        from processing.tiled.store_lod import StoreLodSource

        return StoreLodSource(points_store, fields_from=derived)
    if view.mode == "memory":
        from processing.lodstream.memory import source_from_lod

        values = view.lod.store_field(derived, field_name)
        return source_from_lod(
            view.lod, {field_name: values}, name=derived.name, shift=np.asarray(derived.shift)
        )
    return None


def coarse_values(source, field_name: str, n: int = COLOUR_SAMPLE) -> np.ndarray:
    """``field_name`` of a coarse, uniform sample of ``source`` (about ``n`` points)."""
    from processing.lodstream.cache import merge
    from processing.lodstream.select import select_nodes

    selection = select_nodes(source.nodes, None, n)
    requests = [(node, 0, count) for node, count in selection.requests]
    return merge(source.read(requests, [field_name]), [field_name]).fields[field_name]


def ask_lod_fallback(parent, store, problem: str) -> str | None:
    """Ask what to do with a store whose LOD cannot be used: :data:`REBUILD`,
    :data:`WITHOUT_LOD` or None (cancel)."""
    big = store.n_points > IN_MEMORY_POINTS
    box = QMessageBox(parent)
    box.setIcon(QMessageBox.Icon.Warning)
    box.setWindowTitle("Tiled project without a usable level of detail")
    box.setText(f"The level of detail of {store.name} cannot be used: {problem}")
    box.setInformativeText(
        "Rebuild it (the tiles are rewritten in level-of-detail order, once; then the "
        "project streams), or view the project without it ("
        + (
            f"a {SAMPLE_POINTS:,}-point sample, as it has {store.n_points:,} points)."
            if big
            else f"all {store.n_points:,} points are read into memory)."
        )
    )
    rebuild = box.addButton("Rebuild the LOD", QMessageBox.ButtonRole.AcceptRole)
    without = box.addButton("View without it", QMessageBox.ButtonRole.ActionRole)
    box.addButton(QMessageBox.StandardButton.Cancel)
    box.setDefaultButton(rebuild)
    box.exec()
    clicked = box.clickedButton()
    return REBUILD if clicked is rebuild else WITHOUT_LOD if clicked is without else None


def store_dir_for(path: Path) -> Path:
    """A new folder beside ``path`` for its store: ``NAME_tiles`` (``_tiles2``... if taken)."""
    base = path.with_name(f"{path.stem}_tiles")
    candidate, i = base, 1
    while candidate.exists() and any(candidate.iterdir()):
        i += 1
        candidate = base.with_name(f"{base.name}{i}")
    return candidate


class TileEvents(QObject):
    """News from a tiled job's worker thread, delivered (queued) on the GUI thread.

    A job gets the ``emit`` of these signals, taken on the GUI thread before it starts;
    it touches nothing else of the tool.
    """

    tile_event = Signal(object)  # processing.tiled.events.TileEvent
    #: The tool's cluster changed: (TileCluster or None, its ClusterInfo or None).
    cluster_changed = Signal(object, object)
    preview_ready = Signal(object)  # (M, 3) float32: a first picture while the LOD builds


def ensure_cluster(current, spec, announce):
    """The cluster a tiled job runs on (a worker thread): ``current`` if it runs ``spec``.

    Otherwise ``current`` is closed and a new cluster started. ``announce(cluster, info)``
    hands each change to the GUI thread (``TileEvents.cluster_changed.emit``) as soon as it
    happens, so a cluster started by a job that then fails or is cancelled is still closed
    with the window.
    """
    from processing.tiled.parallel import TileCluster

    if current is not None and current.spec != spec:
        announce(None, None)
        current.close()
        current = None
    if current is None:
        current = TileCluster(spec)
        announce(current, None)
    announce(current, current.describe())
    return current


class TiledTool(Tool):
    """The tiled-project dock, its LOD view and its Dask jobs. Methods run on the GUI thread.

    A job's function runs on a worker thread and touches neither the tool nor Qt
    widgets: what it needs (stores, parameters, the cluster spec) is read before it
    starts, and its news (tile events, a started cluster, a preview) comes back
    through :class:`TileEvents`, its result through the worker's ``returned``.

    ``store`` is the open :class:`processing.tiled.store.TileStore` (or None: a COPC
    file, ``copc_path``, is on screen), ``source`` the node source the
    :class:`widgets.stream_view.StreamView` ``view`` draws, ``view_mode`` how it was
    made (see :class:`StoreView`; ``lod`` is the in-memory level of detail of a store
    viewed without its own) and ``cluster`` the running
    :class:`processing.tiled.parallel.TileCluster` (or None).
    """

    imported = Signal(str)  # store folder
    view_ready = Signal(int)  # points in the view
    distance_finished = Signal(object)  # processing.tiled.parallel.TiledDistance
    outliers_finished = Signal(object)  # processing.tiled.parallel.TiledOutput
    classified = Signal(object)  # processing.tiled.semantic.TiledClassification
    denoised = Signal(object)  # processing.tiled.denoise.TiledDenoise
    exported = Signal(str)  # file written
    cluster_started = Signal(str)  # status text

    def __init__(self, host, *, tab_with: str | None = None) -> None:
        super().__init__(host)
        self.panel = TilesPanel()
        self.dock = self.add_dock("Tiles", "dock_tiled", self.panel, tab_with=tab_with)
        self.store = None
        self.copc_path: Path | None = None
        self.source = None
        self.lod = None
        self.view_mode: str | None = None
        self.points_store = None  # the store whose LOD the view reads its points from
        self.class_field: str | None = None
        self.class_table = None
        self.hidden_classes: set[int] = set()
        #: How a computed field is coloured when chosen again (title, cmap, clim, absolute).
        self.field_styles: dict[str, dict] = {}
        self.view: StreamView | None = None
        self.store_view: StoreView | None = None
        self.cluster = None
        self.cluster_info = None
        self.distance_result = None
        self.risk_objects = None
        self._job = None
        self._shut_down = False
        self.events = TileEvents(self)
        self.events.tile_event.connect(self._on_tile_event)
        self.events.cluster_changed.connect(self._on_cluster_changed)
        self.events.preview_ready.connect(self._on_preview)
        self.label_cluster = QLabel("", objectName="label_status_cluster")
        self.label_cluster.setToolTip("The Dask cluster tiled jobs run on (Tiles ▸ Cluster…).")
        self.label_cluster.setVisible(False)
        host.add_status_widget(self.label_cluster)
        p = self.panel
        p.import_requested.connect(self.import_dialog)
        p.open_requested.connect(self.open_store_dialog)
        p.import_streamed_requested.connect(self.import_streamed_file)
        p.cache_changed.connect(self._on_cache_changed)
        p.class_toggled.connect(self.set_class_visible)
        p.colour_by_changed.connect(self.colour_by)
        p.set_cache_bytes(host.settings.lod_cache_bytes())
        p.distance_requested.connect(self.run_distance)
        p.outliers_requested.connect(self.run_outliers)
        p.classify_requested.connect(self.run_classify)
        p.denoise_requested.connect(self.run_denoise)
        p.export_requested.connect(self.export_dialog)
        p.cancel_requested.connect(self.cancel)
        p.settings_requested.connect(self.open_settings)
        p.view_toggled.connect(self._on_view_toggled)
        p.budgets_changed.connect(self._on_budgets_changed)
        # Opening a file asks here first: a store folder, a COPC file or a big scan
        # becomes a tiled view instead of a layer.
        host.intercept_large_files(self.take_over_open)
        host.closing.connect(self.shutdown)

    # opening ----------------------------------------------------------------------
    def take_over_open(self, path) -> bool:
        """The window's opener asks here first (File ▸ Open, the command line, a drop).

        A tile store folder opens as a tiled project, a COPC file streams directly,
        and a file above the size limit may be imported as tiles. Returns True when
        the path was taken over (the controller then does not read it as a layer).
        """
        path = Path(path)
        if path.is_dir() and is_store_dir(path):
            self.open_store(path)
            return True
        if path.is_file() and path.suffix.lower() == ".laz":
            from processing.io.copc import is_copc

            if is_copc(path):
                return self.open_copc(path)
        return self.offer_tiled_import(path)

    def offer_tiled_import(self, path) -> bool:
        """For a file above the size limit, ask to import it as a tiled project.

        Returns True when the tiled import took the file over (the controller then
        does not open it as a layer).
        """
        path = Path(path)
        limit = self.host.settings.large_file_points()
        count = file_point_count(path)
        if count is None or count <= limit:
            return False
        answer = QMessageBox.question(
            self.host.dialog_parent,
            "Large scan",
            f"{path.name} has {count:,} points, more than the {limit:,} that open as one "
            "layer comfortably.\n\nImport it as a tiled project? It is stored in tiles "
            f"beside the file ({store_dir_for(path).name}), shown by level of detail, and "
            "processed tile by tile on Dask. No opens it as a normal layer.",
            QMessageBox.StandardButton.Yes | QMessageBox.StandardButton.No,
            QMessageBox.StandardButton.Yes,
        )
        if answer != QMessageBox.StandardButton.Yes:
            return False
        self.import_files([path])
        return True

    def import_dialog(self) -> None:
        paths, _ = QFileDialog.getOpenFileNames(
            self.host.dialog_parent,
            "Import as tiled project",
            self.host.settings.last_folder(),
            IMPORT_FILTER,
        )
        if paths:
            self.import_files(paths)

    def open_store_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(
            self.host.dialog_parent, "Open tiled project", self.host.settings.last_folder()
        )
        if folder:
            self.open_store(folder)

    def import_files(self, paths, store_dir=None):
        """Import ``paths`` into a new store (default beside the first file), then view it.

        The import writes the store's own level of detail, so the view streams it;
        nothing but the nodes on screen is read.
        """
        from processing.tiled.store import ImportParams, import_scans

        if self.busy():
            return None
        paths = [Path(p) for p in paths]
        store_dir = Path(store_dir) if store_dir is not None else store_dir_for(paths[0])
        context = f"Importing {paths[0].name} as a tiled project"
        try:
            params = ImportParams(tile_size=float(self.host.settings.cluster()["tile_size"]))
        except BuildScanError as error:
            self.report_error(context, error)
            return None
        self.host.settings.set_last_folder(paths[0].parent)
        preview = self.events.preview_ready.emit

        def job(*, progress=None, cancel=None):
            imported = import_scans(
                paths, store_dir, params, progress=sub_progress(progress, 0.0, 0.8), cancel=cancel
            )
            view = viewable_store(
                imported.store,
                progress=sub_progress(progress, 0.8, 1.0),
                cancel=cancel,
                preview=preview,
            )
            return imported, view

        self._job = self.run(
            f"Importing {paths[0].name} (tiled)",
            job,
            returned=self._on_imported,
            context=context,
        )
        self._drop_preview_unless_shown(self._job)
        return self._job

    def open_store(self, store_dir):
        """View an existing store (built by the CLI's ``import`` or an earlier session).

        With its level of detail the store streams at once. Without one (a store
        written before stores had one) or with a damaged one, the user chooses:
        rebuild it (a job, tile by tile) or view without it (in memory when it fits,
        else a sample).
        """
        from processing.tiled.store import TileStore
        from processing.tiled.store_lod import StoreLodSource, lod_problem

        if self.busy():
            return None

        def job(*, progress=None, cancel=None):
            store = TileStore.open(store_dir)
            problem = lod_problem(store)
            if problem is not None:
                return store, None, problem
            return store, StoreView(StoreLodSource(store), "stream"), None

        self._job = self.run(
            f"Opening tiled project {Path(store_dir).name}",
            job,
            returned=lambda outcome: self._on_store_opened(*outcome),
            context=f"Opening the tiled project {store_dir}",
        )
        return self._job

    def _on_store_opened(self, store, view, problem) -> None:
        if self._shut_down:
            return
        if view is not None:
            self._show_store(store, view)
            self.host.settings.set_last_folder(store.path.parent)
            self.show_status(
                f"Opened {store.name}: {store.n_points:,} points, streamed from its level "
                "of detail.",
                6000,
            )
            return
        self.panel.set_drawn(f"The level of detail of {store.name} cannot be used: {problem}")
        # After the opening job has ended (its 'finished' follows this), so the choice
        # can start the next job.
        QTimer.singleShot(0, lambda: self._choose_lod_fallback(store, problem))

    def _choose_lod_fallback(self, store, problem: str) -> None:
        if self._shut_down:
            return
        choice = ask_lod_fallback(self.host.dialog_parent, store, problem)
        if choice == REBUILD:
            self.rebuild_lod(store)
        elif choice == WITHOUT_LOD:
            self.view_without_lod(store, problem)
        else:
            self.show_status(f"{store.name} not opened: its level of detail {problem}", 8000)

    def rebuild_lod(self, store):
        """Rewrite the store's tiles in level-of-detail order (a job), then view it."""
        from processing.tiled.store_lod import StoreLodSource, rebuild_lod

        if self.busy():
            return None

        def job(*, progress=None, cancel=None):
            rebuilt = rebuild_lod(store, progress=progress, cancel=cancel)
            return rebuilt, StoreView(StoreLodSource(rebuilt), "stream")

        self._job = self.run(
            f"Rebuilding the level of detail of {store.name}",
            job,
            returned=lambda outcome: self._show_store(*outcome),
            context=f"Rebuilding the level of detail of the tiled project {store.path}",
        )
        return self._job

    def view_without_lod(self, store, problem: str = ""):
        """View ``store`` without its own LOD: one built in memory, or a sample when too big."""
        if self.busy():
            return None
        preview = self.events.preview_ready.emit

        def job(*, progress=None, cancel=None):
            view = memory_view(store, progress=progress, cancel=cancel, preview=preview)
            return store, replace(view, note=problem)

        self._job = self.run(
            f"Viewing {store.name} without its level of detail",
            job,
            returned=lambda outcome: self._show_store(*outcome),
            context=f"Viewing the tiled project {store.path}",
        )
        self._drop_preview_unless_shown(self._job)
        return self._job

    def open_copc(self, path) -> bool:
        """Stream a COPC file directly (no import); True when it is on its way to the view.

        A COPC file whose hierarchy cannot be used is said so and left to the
        ordinary reader (False): it is still a valid LAZ file.
        """
        from processing.errors import ScanReadError
        from processing.io.copc import CopcSource

        path = Path(path)
        try:
            source = CopcSource(path)
        except ScanReadError as error:
            self.show_status(
                f"{path.name} cannot be streamed as COPC ({error.problem}) — "
                "reading it as an ordinary LAZ file instead.",
                10_000,
            )
            return False
        self.host.settings.set_last_folder(path.parent)
        self._show_store(None, StoreView(source, "copc"), copc=path)
        return True

    def _drop_preview_unless_shown(self, worker) -> None:
        # A cancelled or failed import leaves no half picture behind.
        for signal in (worker.signals.aborted, worker.signals.errored):
            signal.connect(lambda *_: self.viewport.remove(PREVIEW_KEY))

    def _on_preview(self, points) -> None:
        """A strided subset drawn at once, replaced by the view when it is built."""
        if self._shut_down or self.viewport.is_closed:
            return
        first = not self.state.layers and self.view is None
        self.viewport.show_cloud(
            PREVIEW_KEY,
            points,
            scalars=points[:, 2],
            scalar_title="Height z (m)",
            reset_camera=first,
        )

    def _on_imported(self, outcome) -> None:
        imported, view = outcome
        self.show_status(
            f"Imported {imported.n_points:,} points into {imported.n_tiles} tiles "
            f"({imported.seconds:.1f} s).",
            8000,
        )
        self._show_store(imported.store, view)
        self.imported.emit(str(imported.store.path))

    def _show_store(self, store, view: StoreView, *, copc: Path | None = None) -> None:
        """Draw ``view.source`` in a new :class:`StreamView` (replacing the last one)."""
        if self._shut_down:
            _close_source(view.source)
            return
        first_view = not self.state.layers and self.view is None
        self._close_view()
        self.viewport.remove(PREVIEW_KEY)
        source = view.source
        self.store, self.points_store, self.copc_path = store, store, copc
        self.store_view = view
        self.source, self.lod, self.view_mode = source, view.lod, view.mode
        self.distance_result = None
        self.class_field, self.class_table = None, None
        self.hidden_classes = set()
        self.field_styles = {}
        self.panel.set_classes([])
        session = self.state.shift
        offset = None if session is None else np.asarray(source.shift) - session
        moving, still = self.panel.budgets()
        self.view = StreamView(
            self.viewport,
            source,
            LOD_KEY,
            cache_bytes=self.host.settings.lod_cache_bytes(),
            moving_budget=moving,
            still_budget=still,
            offset=offset,
            adaptive=True,
            parent=self,
        )
        self.view.drawn.connect(self._on_drawn)
        self.view.failed.connect(self._on_view_failed)
        self.view.settled.connect(self._on_first_settled)
        self._announce_view(view, source)
        # True colour when the points have it (a coloured scan, a COPC): what a
        # surveyor expects first; height otherwise.
        first = "rgb" if "rgb" in source.fields else ""
        self.panel.set_colour_fields(list(source.fields), first)
        self.colour_by(first, redraw=False)
        self.view.show(reset_camera=first_view)
        self.show_dock(self.dock)

    def _announce_view(self, view: StoreView, source) -> None:
        store = self.store
        how = {
            "stream": "streamed from its level of detail",
            "memory": "level of detail built in memory (the store has none usable)",
            "sample": "a sample (the store has no usable level of detail: rebuild it)",
            "copc": "streamed from the COPC hierarchy",
        }[view.mode]
        if store is not None:
            text = (
                f"{store.n_points:,} points in {len(store.tile_ids)} tiles of "
                f"{store.grid.tile_size:g} m · {how} · {store.path}"
            )
            self.panel.set_tiles(
                store.grid.shape, {tid: store.grid.parse(tid) for tid in store.tile_ids}
            )
        else:
            text = f"{source.n_points:,} points · {how} · {source.path}"
            self.panel.set_tiles((1, 1), {})
        self.panel.set_project(source.name if store is None else store.name, text)
        self.panel.set_streamed_file(store is None)
        if view.note:
            self.show_status(f"{source.name}: no usable level of detail ({view.note}).", 10_000)

    def _on_first_settled(self) -> None:
        view = self.view
        if view is None:
            return
        with contextlib.suppress(RuntimeError, TypeError):
            view.settled.disconnect(self._on_first_settled)
        self.view_ready.emit(view.n_points)

    def _on_view_failed(self, message: str) -> None:
        self.panel.set_drawn(f"Some of the view could not be read: {message}")
        self.show_status(message, 10_000)

    def _on_drawn(self, drawn: int, total: int) -> None:
        view = self.view
        depth = ""
        if view is not None and view.fine is not None and view.fine.depth >= 0:
            depth = f" (depth ≈ {view.fine.depth:.1f})"
        limits = self.panel.budgets()
        adapted = ""
        if view is not None and (view.moving_budget, view.still_budget) != limits:
            # The renderer is slower than the limits allow: say what the frames hold.
            adapted = (
                f"; frames kept short: {view.moving_budget:,} moving, {view.still_budget:,} at rest"
            )
        self.panel.set_drawn(f"{drawn:,} of {total:,} points drawn{depth}{adapted}")
        self.host.show_scene_summary("tiled", self.scene_summary(drawn, total))

    def scene_summary(self, drawn: int, total: int) -> str:
        """The status readout of what is on screen: the project's points and those drawn."""
        if self.store is not None:
            return f"Tiled {self.store.name}: {total:,} pts · {drawn:,} drawn"
        name = self.source.name if self.source is not None else ""
        return f"COPC {name}: {total:,} pts · {drawn:,} drawn"

    def _close_view(self) -> None:
        if self.view is not None:
            self.view.close()  # closes its source on its worker
            self.view = None
            self.host.show_scene_summary("tiled", None)
            if self.class_field is not None:
                self.viewport.show_legend(None)

    def _on_view_toggled(self, shown: bool) -> None:
        if self.view is not None:
            self.view.set_visible(shown)

    def _on_budgets_changed(self, moving: int, still: int) -> None:
        if self.view is not None:
            self.view.set_budgets(moving, still)

    def _on_cache_changed(self, n_bytes: int) -> None:
        self.host.settings.set_lod_cache_bytes(n_bytes)
        if self.view is not None:
            self.view.set_cache_budget(n_bytes)

    def import_streamed_file(self):
        """Import the COPC file on screen into a store (to process it tile by tile)."""
        if self.copc_path is None:
            self.show_status("Open a COPC file first.", 4000)
            return None
        return self.import_files([self.copc_path])

    # cluster ----------------------------------------------------------------------
    def cluster_spec(self):
        from processing.tiled.parallel import ClusterSpec

        values = self.host.settings.cluster()
        if values["mode"] == "scheduler":
            return ClusterSpec(scheduler=values["scheduler"])
        return ClusterSpec(workers=int(values["workers"]))

    def _cluster_job(self):
        """What a tiled job needs of the cluster, read here on the GUI thread: the running
        cluster and a function ``start(spec)`` for the job's thread (see :func:`ensure_cluster`)."""
        current, announce = self.cluster, self.events.cluster_changed.emit

        def start(spec):
            return ensure_cluster(current, spec, announce)

        return start

    def _on_cluster_changed(self, cluster, info) -> None:
        self.cluster = cluster
        if cluster is None:
            self.cluster_info = None
            return
        if info is None:
            return
        self.cluster_info = info
        text = info.status_text()
        self.label_cluster.setText(text)
        self.label_cluster.setVisible(True)
        self.panel.set_cluster_text(text)
        self.cluster_started.emit(text)

    def open_settings(self) -> ClusterSettingsDialog:
        """The tiled-processing settings page; OK saves it (a new cluster spec applies next job)."""
        values = dict(self.host.settings.cluster())
        values["large_file_points"] = self.host.settings.large_file_points()
        dialog = ClusterSettingsDialog(values, self.host.dialog_parent)
        dialog.accepted.connect(lambda d=dialog: self.apply_settings(d.values()))
        self.settings_dialog = dialog
        dialog.open()
        return dialog

    def apply_settings(self, values: dict) -> None:
        settings = self.host.settings
        settings.set_cluster(values)
        if "large_file_points" in values:
            settings.set_large_file_points(int(values["large_file_points"]))
        self.show_status("Tiled-processing settings saved.", 4000)

    # tiled jobs -------------------------------------------------------------------
    def _on_tile_event(self, event: TileEvent) -> None:
        """A tiled job's :class:`TileEvent`, delivered here on the GUI thread: the grid's colours.

        A job's ``on_tile`` is ``self.events.tile_event.emit``, so it runs on the worker
        thread and only queues the event.
        """
        if event.state == PASS_STARTED:
            self.panel.reset_tiles(RUNNING)  # a new pass over every tile (SOR has two)
        elif event.state == TILE_DONE:
            self.panel.set_tile_status(str(event.tile), DONE, event.message)
        # A failed tile is marked from the result, which carries its error.

    def run_distance(self):
        """Distances of every point of the tiled project to the session's design model."""
        from processing.risk import ObjectParams
        from processing.tiled.parallel import distance_store
        from processing.tiled.risk import risk_objects_store

        if self.store is None:
            self.show_status("Import a tiled project first.", 4000)
            return None
        model = self.state.design_model
        if model is None:
            self.show_status("Load a design model first (Risk panel ▸ Load model…).", 5000)
            return None
        if self.busy():
            return None
        context = f"Computing the tiled distance map of '{self.store.name}'"
        try:
            risk = self.state.params("risk")
            params, thresholds = risk.distance_params(), risk.thresholds()
            spec = self.cluster_spec()
        except BuildScanError as error:
            self.report_error(context, error)
            return None
        store, points_store, view = self.store, self.points_store, self.store_view
        start_cluster, on_tile = self._cluster_job(), self.events.tile_event.emit
        out = store.path.with_name(f"{store.path.name}_distance")
        self.host.import_open3d_here()
        self.panel.reset_tiles(RUNNING)
        self.panel.set_running(True)

        def job(*, progress=None, cancel=None):
            report(progress, 0.0, "Starting the Dask cluster")
            cluster = start_cluster(spec)
            result = distance_store(
                cluster,
                store,
                model,
                params,
                out,
                progress=sub_progress(progress, 0.02, 0.9),
                on_tile=on_tile,
                cancel=cancel,
            )
            report(progress, 0.9, "Grouping the points off the design into objects")
            objects = risk_objects_store(
                cluster,
                result.store,
                thresholds,
                ObjectParams(min_distance=thresholds.caution),
                model=model,
                progress=sub_progress(progress, 0.9, 0.95),
                cancel=cancel,
            )
            report(progress, 0.95, "Colouring the view by distance")
            try:
                source = field_source(points_store, result.store, view, DISTANCE_FIELD)
                sample = None if source is None else coarse_values(source, DISTANCE_FIELD)
            except BuildScanError as error:  # e.g. a failed tile is missing from the output
                source, sample = None, str(error)
            return result, source, sample, objects

        return self._run_tiled(
            f"Tiled distance map of {store.name}",
            job,
            lambda outcome, s=store: self._on_distance(s, *outcome),
            context,
        )

    def _on_distance(self, store, result, source, sample, objects=None) -> None:
        if store is not self.store or self.view is None:
            if source is not None:
                _close_source(source)
            return
        self.distance_result = result
        self.risk_objects = objects
        if objects is not None:
            high = objects.summary.get("high_risk_objects", 0)
            top = ", ".join(
                f"#{o.id} {o.risk_level} {o.n_points:,} pts" for o in objects.objects[:3]
            )
            self.panel.set_results_text(
                f"Risk objects: {len(objects.objects)} off the design, {high} high risk"
                + (f" ({top})" if top else "")
            )
        for tile_id in store.tile_ids:
            if tile_id in result.failed:
                self.panel.set_tile_status(tile_id, FAILED, result.failed[tile_id])
            else:
                self.panel.set_tile_status(tile_id, DONE)
        summary = result.summary
        if source is not None:
            finite = np.abs(sample[np.isfinite(sample)])
            _, danger = self.state.risk_thresholds()
            top = max(float(np.percentile(finite, 99)) if len(finite) else 0.0, 1.5 * danger)
            signed = bool(result.signed)
            self.view.set_source(source)
            self.field_styles[DISTANCE_FIELD] = {
                "title": "Signed dist. (m)" if signed else "Distance (m)",
                "cmap": self.state.params("risk").cmap,
                "clim": (-top, top) if signed else (0.0, top),
                "absolute": not signed,
            }
            self.panel.set_colour_fields(list(source.fields), DISTANCE_FIELD)
            self.colour_by(DISTANCE_FIELD)
        elif sample is not None:
            self.panel.set_drawn(f"The view cannot show the distances: {sample}")
        else:
            self.panel.set_drawn(
                "The view is a sample of the project: rebuild its level of detail to see "
                "the distances in colour."
            )
        failed = f", {len(result.failed)} tile(s) failed" if result.failed else ""
        median = summary.get("median")
        self.show_status(
            f"Tiled distance map of {store.name}: median "
            + (f"{median:.3f}" if median is not None else "n/a")
            + f" ({result.seconds:.1f} s{failed}).",
            8000,
        )
        self.distance_finished.emit(result)

    def run_outliers(self):
        """Statistical outlier removal of the tiled project on Dask; the result is viewed.

        Uses the Preprocess panel's k and α; the cleaned store is written beside the
        project (``NAME_sor``) and becomes the viewed project.
        """
        from processing.tiled.parallel import preprocess_store

        if self.store is None:
            self.show_status("Import a tiled project first.", 4000)
            return None
        if self.busy():
            return None
        context = f"Removing the outliers of the tiled project '{self.store.name}'"
        try:
            params = self.state.params("preprocess").outlier_params()
            spec = self.cluster_spec()
        except BuildScanError as error:
            self.report_error(context, error)
            return None
        store = self.store
        out = store.path.with_name(f"{store.path.name}_sor")
        start_cluster, on_tile = self._cluster_job(), self.events.tile_event.emit
        self.panel.reset_tiles(RUNNING)
        self.panel.set_running(True)

        def job(*, progress=None, cancel=None):
            report(progress, 0.0, "Starting the Dask cluster")
            cluster = start_cluster(spec)
            result = preprocess_store(
                cluster,
                store,
                out,
                sor=params,
                progress=sub_progress(progress, 0.02, 0.8),
                on_tile=on_tile,
                cancel=cancel,
            )
            view = viewable_store(
                result.store, progress=sub_progress(progress, 0.8, 1.0), cancel=cancel
            )
            return result, view

        return self._run_tiled(
            f"Tiled outlier removal of {store.name}",
            job,
            lambda outcome, s=store: self._on_outliers(s, *outcome),
            context,
        )

    def run_classify(self):
        """Semantic classes of every point of the tiled project (Semantic panel's model).

        The labelled store (``NAME_classified``: the project's fields plus
        ``classification`` and ``semantic_confidence``) has the project's tiles
        point for point, so it becomes the project under the same view, which is
        coloured by the model's class colours; Export writes it with its labels.
        """
        from processing.semantic.checkpoint import load_checkpoint
        from processing.tiled.semantic import classify_store

        if self.store is None:
            self.show_status("Import a tiled project first.", 4000)
            return None
        if self.busy():
            return None
        context = f"Classifying the tiled project '{self.store.name}'"
        try:
            model = load_checkpoint(self._semantic_model_path())
            spec = self.cluster_spec()
        except BuildScanError as error:
            self.report_error(context, error)
            return None
        store, points_store, view = self.store, self.points_store, self.store_view
        out = store.path.with_name(f"{store.path.name}_classified")
        start_cluster, on_tile = self._cluster_job(), self.events.tile_event.emit
        self.panel.reset_tiles(RUNNING)
        self.panel.set_running(True)

        def job(*, progress=None, cancel=None):
            report(progress, 0.0, "Starting the Dask cluster")
            cluster = start_cluster(spec)
            result = classify_store(
                cluster,
                store,
                model,
                out,
                progress=sub_progress(progress, 0.02, 0.9),
                on_tile=on_tile,
                cancel=cancel,
            )
            report(progress, 0.92, "Colouring the view by class")
            try:
                return result, field_source(points_store, result.store, view, result.field)
            except BuildScanError as error:  # e.g. a failed tile is missing from the output
                return result, str(error)

        return self._run_tiled(
            f"Tiled classification of {store.name}",
            job,
            lambda outcome, s=store, t=model.table: self._on_classified(s, t, *outcome),
            context,
        )

    def _on_classified(self, source, table, result, classes) -> None:
        if isinstance(classes, str):
            self.panel.set_drawn(f"The view cannot show the classes: {classes}")
            classes = None
        if source is not self.store or self.view is None:
            if classes is not None:
                _close_source(classes)
            return
        self._mark_tiles(source, result.failed)
        self.store = result.store
        if classes is not None:
            self.view.set_source(classes)
            self.class_field, self.class_table = result.field, table
            self.hidden_classes = set()
            self.panel.set_colour_fields(list(classes.fields), result.field)
            self.view.set_class_colours(result.field, class_lookup(table.colours))
            self._show_class_legend(result)
        self.viewport.set_scalar_bar(None)
        self.panel.set_project(
            result.store.name,
            f"{result.store.n_points:,} points in {len(result.store.tile_ids)} tiles, "
            f"classes in '{result.field}' · {result.store.path}",
        )
        shown = [row for row in result.statistics if row["points"]]
        shown.sort(key=lambda row: -row["points"])
        self.panel.set_results_text(
            "Classes: " + ", ".join(f"{row['name']} {row['share']:.1%}" for row in shown)
        )
        failed = f", {len(result.failed)} tile(s) failed" if result.failed else ""
        self.show_status(
            f"Tiled classification of {source.name}: {sum(result.counts.values()):,} points "
            f"in {len(shown)} classes ({result.seconds:.1f} s{failed}).",
            8000,
        )
        self.classified.emit(result)

    def _show_class_legend(self, result) -> None:
        """The classes in the view's corner and in the panel (a tick shows a class)."""
        rows = [row for row in result.statistics if row["points"]]
        rows.sort(key=lambda row: -row["points"])
        self.viewport.show_legend(
            [(f"{row['name']} {row['share']:.0%}", tuple(row["colour"])) for row in rows]
        )
        self.panel.set_classes(
            [(int(row["code"]), str(row["name"]), tuple(row["colour"])) for row in rows]
        )

    def colour_by(self, name: str, *, redraw: bool = True) -> None:
        """Colour the view by field ``name`` ("" or None: height); a class field (one with
        class names, or the classification just computed) in class colours."""
        view = self.view
        if view is None:
            return
        name = name or None
        self.viewport.show_legend(None)
        self.panel.set_classes([])
        if name is None or name not in view.source.fields:
            view.set_field(None)
            view.set_scalar_bar(True)
            return
        names = view.source.class_names.get(name)
        if name == self.class_field or names is not None or name == "classification":
            colours = {c: default_class_colour(c, name) for c in range(256)}
            if name == self.class_field and self.class_table is not None:
                colours.update(self.class_table.colours)
                names = {int(c): self.class_table.names[c] for c in self.class_table.codes}
            if name != self.class_field:
                self.hidden_classes = set()
            self.class_field = name
            view.set_class_colours(name, class_lookup(colours), hidden=self.hidden_classes)
            view.set_scalar_bar(False)
            if names:
                entries = [(int(c), str(n), tuple(colours[int(c)])) for c, n in names.items()]
                entries = [e for e in entries if 0 <= e[0] < 256]
                self.panel.set_classes(entries)
            return
        view.set_field(name, **self.field_styles.get(name, {"title": name}))
        view.set_scalar_bar(name != "rgb")

    def set_class_visible(self, code: int, visible: bool) -> None:
        """Show or hide class ``code`` of the classified view (the points drawn change)."""
        if self.view is None or self.class_field is None:
            return
        if visible:
            self.hidden_classes.discard(int(code))
        else:
            self.hidden_classes.add(int(code))
        self.view.set_hidden_classes(self.hidden_classes)

    def _semantic_model_path(self) -> Path:
        """The weights chosen in the Semantic tool (the shipped site model until one is)."""
        from processing.semantic.checkpoint import shipped_weights

        return Path(self.host.shared(MODEL_PATH_KEY) or shipped_weights("site"))

    def _denoise_params(self):
        """The Denoise section's clustering and VAE settings; features come per tile."""
        from processing.denoise import DenoiseParams

        settings = self.state.params("denoise")
        # The threshold method needs the whole cloud's features: k-means stands in.
        method = "kmeans" if settings.method == "threshold" else settings.method
        return DenoiseParams(
            features=(),
            method=method,
            n_clusters=settings.n_clusters,
            vae=settings.vae_params(),
        )

    def run_denoise(self):
        """VAE denoising of the tiled project (Denoise panel's method, clusters, epochs).

        Features come tile by tile, the VAE and clustering from a sample, then
        every tile is assigned and its suggested noise clusters are dropped; the
        cleaned store (``NAME_denoised``) becomes the viewed project.
        """
        from processing.tiled.denoise import denoise_store

        if self.store is None:
            self.show_status("Import a tiled project first.", 4000)
            return None
        if self.busy():
            return None
        context = f"Denoising the tiled project '{self.store.name}'"
        try:
            params = self._denoise_params()
            seed = self.state.params("denoise").seed
            spec = self.cluster_spec()
        except BuildScanError as error:
            self.report_error(context, error)
            return None
        store = self.store
        out = store.path.with_name(f"{store.path.name}_denoised")
        start_cluster, on_tile = self._cluster_job(), self.events.tile_event.emit
        self.panel.reset_tiles(RUNNING)
        self.panel.set_running(True)

        def job(*, progress=None, cancel=None):
            report(progress, 0.0, "Starting the Dask cluster")
            cluster = start_cluster(spec)
            result = denoise_store(
                cluster,
                store,
                out,
                params,
                seed=seed,
                progress=sub_progress(progress, 0.02, 0.85),
                on_tile=on_tile,
                cancel=cancel,
            )
            view = viewable_store(
                result.store, progress=sub_progress(progress, 0.85, 1.0), cancel=cancel
            )
            return result, view

        return self._run_tiled(
            f"Tiled denoising of {store.name}",
            job,
            lambda outcome, s=store: self._on_denoised(s, *outcome),
            context,
        )

    def _on_denoised(self, source, result, view) -> None:
        if source is not self.store:
            _close_source(view.source)
            return
        self._show_store(result.store, view)
        self.panel.set_tiles(
            source.grid.shape, {tid: source.grid.parse(tid) for tid in source.tile_ids}
        )
        self._mark_tiles(source, result.failed)
        removed = result.points_in - result.points_out
        self.show_status(
            f"Tiled denoising: {removed:,} of {result.points_in:,} points in "
            f"{len(result.dropped)} noise cluster(s) removed ({result.seconds['total']:.1f} s"
            + (f", {len(result.failed)} tile(s) failed" if result.failed else "")
            + ").",
            8000,
        )
        self.denoised.emit(result)

    def _mark_tiles(self, source, failed: dict) -> None:
        for tile_id in source.tile_ids:
            if tile_id in failed:
                self.panel.set_tile_status(tile_id, FAILED, failed[tile_id])
            else:
                self.panel.set_tile_status(tile_id, DONE)

    def _run_tiled(self, name: str, job, returned, context: str):
        """Run a per-tile job; the tile grid stops 'running' when it ends, resets on Cancel."""
        worker = self.run(name, job, returned=returned, context=context)
        worker.signals.finished.connect(lambda: self.panel.set_running(False))
        worker.signals.aborted.connect(lambda: self.panel.reset_tiles(WAITING))
        self._job = worker
        return worker

    def _on_outliers(self, source, result, view) -> None:
        if source is not self.store:
            _close_source(view.source)
            return
        failed = dict(result.failed)
        self._show_store(result.store, view)
        # The source's grid: a failed tile is missing from the output, and must show.
        self.panel.set_tiles(
            source.grid.shape, {tid: source.grid.parse(tid) for tid in source.tile_ids}
        )
        for tile_id in source.tile_ids:
            if tile_id in failed:
                self.panel.set_tile_status(tile_id, FAILED, failed[tile_id])
            elif tile_id in self.store.tiles:
                self.panel.set_tile_status(tile_id, DONE)
        removed = result.points_in - result.points_out
        self.show_status(
            f"Tiled outlier removal: {removed:,} of {result.points_in:,} points removed "
            f"({result.seconds:.1f} s"
            + (f", {len(failed)} tile(s) failed" if failed else "")
            + ").",
            8000,
        )
        self.outliers_finished.emit(result)

    def export_dialog(self) -> None:
        if self.store is None:
            self.show_status("Import a tiled project first.", 4000)
            return
        start = Path(self.host.settings.last_folder()) / f"{self.store.path.name}.laz"
        path, _ = QFileDialog.getSaveFileName(
            self.host.dialog_parent, "Export tiled project", str(start), "LAZ (*.laz);;LAS (*.las)"
        )
        if path:
            self.export(path)

    def export(self, path):
        """Write the viewed tiled project to one LAS/LAZ file, tile by tile (a worker)."""
        from processing.tiled.store import export_las

        if self.store is None or self.busy():
            return None
        path = Path(path)
        self.host.settings.set_last_folder(path.parent)
        self._job = self.run(
            f"Exporting {path.name}",
            export_las,
            self.store,
            path,
            returned=lambda written: self._on_exported(written),
            context=f"Exporting the tiled project '{self.store.name}' to {path}",
        )
        return self._job

    def _on_exported(self, written) -> None:
        self.show_status(f"Exported {Path(written).name}.", 5000)
        self.exported.emit(str(written))

    def cancel(self) -> None:
        if self._job is not None and not self._job.is_done:
            self._job.cancel()
            self.show_status("Cancelling the tiled job…", 3000)

    # life cycle -------------------------------------------------------------------
    def shutdown(self) -> None:
        """Stop the jobs, then the cluster (window closing); safe to call twice."""
        if self._shut_down:
            return
        self._shut_down = True
        if self._job is not None and not self._job.is_done:
            self._job.cancel()
            self.host.wait_for_jobs(15_000)
            # A cluster the job started is announced by a queued signal: take it now.
            for receiver in (self, self.events):
                QCoreApplication.sendPostedEvents(receiver, QEvent.Type.MetaCall)
        if self.view is not None:
            self.view.close()
            self.view.wait(10.0)  # its source is closed on its worker, after any read
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()
            self.cluster = None

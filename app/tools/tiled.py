"""Tiled projects (issue 8): import big scans as a tile store, view them by level of detail,
run operations tile by tile on Dask with a per-tile progress grid.

Opening a LAS/LAZ/E57 file above the size limit (AppSettings.large_file_points, 20M
points by default; the count comes from the header, nothing is loaded) asks whether
to import it as a tiled project. The store is built on a worker (streaming), then a
level-of-detail structure of all its points; the view draws at most the moving
budget (~2M points) while the camera moves and refines when it rests. Tiled jobs
start a Dask cluster (local workers, or the scheduler named in the settings) on first
use and keep it until the window closes; the status bar then shows it.
"""

from __future__ import annotations

import contextlib
import re
from pathlib import Path

import numpy as np
from PySide6.QtCore import QEvent, QObject, Signal
from PySide6.QtWidgets import QFileDialog, QLabel, QMessageBox

from app.tools.base import Tool
from processing.errors import BuildScanError
from processing.progress import report, sub_progress
from widgets.cluster_settings import ClusterSettingsDialog
from widgets.lod_view import LodView
from widgets.tiles_panel import DONE, FAILED, RUNNING, WAITING, TilesPanel

#: Files whose header gives the point count without reading the points.
COUNTED_SUFFIXES = (".las", ".laz", ".e57")
LOD_KEY = "tiled"
PREVIEW_KEY = "tiled/preview"
#: ``map_tiles`` reports "tile ID done (i of n)" / "tile ID failed (i of n)".
TILE_MESSAGE = re.compile(r"\btile (\S+) (done|failed)\b")
#: ... and "N tiles submitted to W workers" when a pass starts (SOR has two).
PASS_MESSAGE = re.compile(r"\b\d+ tiles submitted\b")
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


def store_dir_for(path: Path) -> Path:
    """A new folder beside ``path`` for its store: ``NAME_tiles`` (``_tiles2``... if taken)."""
    base = path.with_name(f"{path.stem}_tiles")
    candidate, i = base, 1
    while candidate.exists() and any(candidate.iterdir()):
        i += 1
        candidate = base.with_name(f"{base.name}{i}")
    return candidate


class TileEvents(QObject):
    """Per-tile news from a worker thread, delivered (queued) on the GUI thread."""

    tile_changed = Signal(str, str, str)  # tile id, status, message
    cluster_described = Signal(str)
    preview_ready = Signal(object)  # (M, 3) float32: a first picture while the LOD builds


class TiledTool(Tool):
    """The tiled-project dock, its LOD view and its Dask jobs. Methods run on the GUI thread.

    ``store`` is the open :class:`processing.store.TileStore` (or None), ``lod`` its
    level of detail, ``view`` the :class:`widgets.lod_view.LodView` drawing it and
    ``cluster`` the running :class:`processing.parallel.TileCluster` (or None).
    """

    imported = Signal(str)  # store folder
    view_ready = Signal(int)  # points in the view
    distance_finished = Signal(object)  # processing.parallel.TiledDistance
    outliers_finished = Signal(object)  # processing.parallel.TiledOutput
    classified = Signal(object)  # processing.tiled_semantic.TiledClassification
    denoised = Signal(object)  # processing.tiled_denoise.TiledDenoise
    exported = Signal(str)  # file written
    cluster_started = Signal(str)  # status text

    def __init__(self, window, *, tab_with=None) -> None:
        super().__init__(window)
        self.panel = TilesPanel()
        self.dock = self.add_dock("Tiles", "dock_tiled", self.panel, tab_with=tab_with)
        self.store = None
        self.lod = None
        self.view: LodView | None = None
        self.cluster = None
        self.cluster_info = None
        self.distance_result = None
        self.risk_objects = None
        self._job = None
        self._shut_down = False
        self.events = TileEvents(self)
        self.events.tile_changed.connect(self._on_tile_changed)
        self.events.cluster_described.connect(self._on_cluster_described)
        self.events.preview_ready.connect(self._on_preview)
        self.label_cluster = QLabel("", objectName="label_status_cluster")
        self.label_cluster.setToolTip("The Dask cluster tiled jobs run on (Tiles ▸ Cluster…).")
        self.label_cluster.setVisible(False)
        window.statusBar().addPermanentWidget(self.label_cluster)
        p = self.panel
        p.import_requested.connect(self.import_dialog)
        p.distance_requested.connect(self.run_distance)
        p.outliers_requested.connect(self.run_outliers)
        p.classify_requested.connect(self.run_classify)
        p.denoise_requested.connect(self.run_denoise)
        p.export_requested.connect(self.export_dialog)
        p.cancel_requested.connect(self.cancel)
        p.settings_requested.connect(self.open_settings)
        p.view_toggled.connect(self._on_view_toggled)
        p.budgets_changed.connect(self._on_budgets_changed)
        # The controller asks before opening each file (issue 8 hook in Controller.open_files).
        self.controller.large_file_hook = self.offer_tiled_import
        window.installEventFilter(self)

    # opening ----------------------------------------------------------------------
    def offer_tiled_import(self, path) -> bool:
        """For a file above the size limit, ask to import it as a tiled project.

        Returns True when the tiled import took the file over (the controller then
        does not open it as a layer).
        """
        path = Path(path)
        limit = self.window.settings.large_file_points()
        count = file_point_count(path)
        if count is None or count <= limit:
            return False
        answer = QMessageBox.question(
            self.window,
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
            self.window,
            "Import as tiled project",
            self.window.settings.last_folder(),
            IMPORT_FILTER,
        )
        if paths:
            self.import_files(paths)

    def import_files(self, paths, store_dir=None):
        """Import ``paths`` into a new store (default beside the first file), then view it."""
        from processing.lod import build_store_lod
        from processing.store import ImportParams, import_scans

        if self.busy():
            return None
        paths = [Path(p) for p in paths]
        store_dir = Path(store_dir) if store_dir is not None else store_dir_for(paths[0])
        context = f"Importing {paths[0].name} as a tiled project"
        try:
            params = ImportParams(tile_size=float(self.window.settings.cluster()["tile_size"]))
        except BuildScanError as error:
            self.controller._report_error(context, error)
            return None
        self.window.settings.set_last_folder(paths[0].parent)

        def job(*, progress=None, cancel=None):
            imported = import_scans(
                paths, store_dir, params, progress=sub_progress(progress, 0.0, 0.7), cancel=cancel
            )
            lod = build_store_lod(
                imported.store,
                progress=sub_progress(progress, 0.7, 1.0),
                cancel=cancel,
                preview=self.events.preview_ready.emit,
            )
            return imported, lod

        self._job = self.run(
            f"Importing {paths[0].name} (tiled)",
            job,
            returned=self._on_imported,
            context=context,
        )
        self._drop_preview_unless_shown(self._job)
        return self._job

    def open_store(self, store_dir):
        """View an existing store (built by the CLI's ``import`` or an earlier session)."""
        from processing.lod import build_store_lod
        from processing.store import TileStore

        if self.busy():
            return None

        def job(*, progress=None, cancel=None):
            store = TileStore.open(store_dir)
            lod = build_store_lod(
                store, progress=progress, cancel=cancel, preview=self.events.preview_ready.emit
            )
            return store, lod

        self._job = self.run(
            f"Opening tiled project {Path(store_dir).name}",
            job,
            returned=lambda outcome: self._show_store(*outcome),
            context=f"Opening the tiled project {store_dir}",
        )
        self._drop_preview_unless_shown(self._job)
        return self._job

    def _drop_preview_unless_shown(self, worker) -> None:
        # A cancelled or failed import leaves no half picture behind.
        for signal in (worker.signals.aborted, worker.signals.errored):
            signal.connect(lambda *_: self.viewport.remove(PREVIEW_KEY))

    def _on_preview(self, points) -> None:
        """A strided subset drawn at once, replaced by the LOD view when it is built."""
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
        imported, lod = outcome
        self.controller.status_message.emit(
            f"Imported {imported.n_points:,} points into {imported.n_tiles} tiles "
            f"({imported.seconds:.1f} s).",
            8000,
        )
        self._show_store(imported.store, lod)
        self.imported.emit(str(imported.store.path))

    def _show_store(self, store, lod) -> None:
        if self._shut_down:
            return
        first_view = not self.state.layers and self.view is None
        if self.view is not None:
            self.view.close()
        self.viewport.remove(PREVIEW_KEY)
        self.store, self.lod = store, lod
        self.distance_result = None
        session = self.state.shift
        offset = None if session is None else np.asarray(store.shift) - session
        moving, still = self.panel.budgets()
        self.view = LodView(
            self.viewport,
            lod,
            LOD_KEY,
            moving_budget=moving,
            still_budget=still,
            offset=offset,
            parent=self,
        )
        self.view.drawn.connect(self._on_drawn)
        self.panel.set_project(
            store.name,
            f"{store.n_points:,} points in {len(store.tile_ids)} tiles of "
            f"{store.grid.tile_size:g} m · {store.path}",
        )
        self.panel.set_tiles(
            store.grid.shape, {tid: store.grid.parse(tid) for tid in store.tile_ids}
        )
        self.view.show(reset_camera=first_view)
        self.show_dock(self.dock)
        self.view_ready.emit(len(lod))

    def _on_drawn(self, drawn: int, total: int) -> None:
        level = ""
        if self.view is not None and self.view.fine is not None and self.view.fine.level >= 0:
            level = f" (level ≈ {self.view.fine.level:.1f} of {self.lod.n_levels - 1})"
        self.panel.set_drawn(f"{drawn:,} of {total:,} points drawn{level}")

    def _on_view_toggled(self, shown: bool) -> None:
        if self.view is not None:
            self.view.set_visible(shown)

    def _on_budgets_changed(self, moving: int, still: int) -> None:
        if self.view is not None:
            self.view.set_budgets(moving, still)

    # cluster ----------------------------------------------------------------------
    def cluster_spec(self):
        from processing.parallel import ClusterSpec

        values = self.window.settings.cluster()
        if values["mode"] == "scheduler":
            return ClusterSpec(scheduler=values["scheduler"])
        return ClusterSpec(workers=int(values["workers"]))

    def _ensure_cluster(self, spec):
        """The running cluster (started here, on a worker thread, the first time)."""
        from processing.parallel import TileCluster

        if self.cluster is not None and self.cluster.spec != spec:
            self.cluster.close()
            self.cluster = None
        if self.cluster is None:
            self.cluster = TileCluster(spec)
        info = self.cluster.describe()
        self.cluster_info = info
        self.events.cluster_described.emit(info.status_text())
        return self.cluster

    def _on_cluster_described(self, text: str) -> None:
        self.label_cluster.setText(text)
        self.label_cluster.setVisible(True)
        self.panel.set_cluster_text(text)
        self.cluster_started.emit(text)

    def open_settings(self) -> ClusterSettingsDialog:
        """The tiled-processing settings page; OK saves it (a new cluster spec applies next job)."""
        values = dict(self.window.settings.cluster())
        values["large_file_points"] = self.window.settings.large_file_points()
        dialog = ClusterSettingsDialog(values, self.window)
        dialog.accepted.connect(lambda d=dialog: self.apply_settings(d.values()))
        self.settings_dialog = dialog
        dialog.open()
        return dialog

    def apply_settings(self, values: dict) -> None:
        settings = self.window.settings
        settings.set_cluster(values)
        if "large_file_points" in values:
            settings.set_large_file_points(int(values["large_file_points"]))
        self.controller.status_message.emit("Tiled-processing settings saved.", 4000)

    # tiled jobs -------------------------------------------------------------------
    def _tile_progress(self, progress):
        """A progress callback that also turns "tile ID done/failed" into grid colours."""
        events = self.events

        def forward(fraction: float, message: str = "") -> None:
            match = TILE_MESSAGE.search(message or "")
            if PASS_MESSAGE.search(message or ""):
                events.tile_changed.emit("*", RUNNING, message)
            elif match:
                events.tile_changed.emit(
                    match.group(1), DONE if match.group(2) == "done" else FAILED, message
                )
            report(progress, fraction, message)

        return forward

    def _on_tile_changed(self, tile_id: str, status: str, message: str) -> None:
        if tile_id == "*":
            self.panel.reset_tiles(status)  # a new pass over every tile
            return
        if status == FAILED:
            # The message is "tile ID failed (i of n)"; the error itself comes with the result.
            return
        self.panel.set_tile_status(tile_id, status, message)

    def run_distance(self):
        """Distances of every point of the tiled project to the session's design model."""
        from processing.distance import DistanceParams
        from processing.parallel import distance_store
        from processing.risk import ObjectParams, RiskThresholds
        from processing.tiled_risk import risk_objects_store

        if self.store is None:
            self.controller.status_message.emit("Import a tiled project first.", 4000)
            return None
        model = self.state.design_model
        if model is None:
            self.controller.status_message.emit(
                "Load a design model first (Risk panel ▸ Load model…).", 5000
            )
            return None
        if self.busy():
            return None
        context = f"Computing the tiled distance map of '{self.store.name}'"
        try:
            params = DistanceParams(signed=bool(self.state.parameters("risk").get("signed", False)))
            spec = self.cluster_spec()
        except BuildScanError as error:
            self.controller._report_error(context, error)
            return None
        store, lod = self.store, self.lod
        out = store.path.with_name(f"{store.path.name}_distance")
        self.controller._import_open3d_here()
        self.panel.reset_tiles(RUNNING)
        self.panel.set_running(True)

        def job(*, progress=None, cancel=None):
            report(progress, 0.0, "Starting the Dask cluster")
            cluster = self._ensure_cluster(spec)
            result = distance_store(
                cluster,
                store,
                model,
                params,
                out,
                progress=self._tile_progress(sub_progress(progress, 0.02, 0.9)),
                cancel=cancel,
            )
            report(progress, 0.9, "Grouping the points off the design into objects")
            thresholds = RiskThresholds(*self.state.risk_thresholds())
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
            values = lod.store_field(result.store, "distance", cancel=cancel)
            return result, values, objects

        return self._run_tiled(
            f"Tiled distance map of {store.name}",
            job,
            lambda outcome, s=store: self._on_distance(s, *outcome),
            context,
        )

    def _on_distance(self, store, result, values, objects=None) -> None:
        if store is not self.store or self.view is None:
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
        finite = np.abs(values[np.isfinite(values)])
        _, danger = self.state.risk_thresholds()
        top = max(float(np.percentile(finite, 99)) if len(finite) else 0.0, 1.5 * danger)
        signed = bool(result.signed)
        self.view.set_values(
            values if signed else np.abs(values),
            title="Signed dist. (m)" if signed else "Distance (m)",
            cmap=str(self.state.parameters("risk").get("cmap", "viridis")),
            clim=(-top, top) if signed else (0.0, top),
        )
        self.viewport.set_scalar_bar(self.view.fine_key)
        failed = f", {len(result.failed)} tile(s) failed" if result.failed else ""
        median = summary.get("median")
        self.controller.status_message.emit(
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
        from processing.lod import build_store_lod
        from processing.parallel import preprocess_store
        from processing.preprocess import OutlierParams

        if self.store is None:
            self.controller.status_message.emit("Import a tiled project first.", 4000)
            return None
        if self.busy():
            return None
        context = f"Removing the outliers of the tiled project '{self.store.name}'"
        p = self.state.parameters("preprocess")
        try:
            params = OutlierParams(k=int(p["k"]), alpha=float(p["alpha"]))
            spec = self.cluster_spec()
        except BuildScanError as error:
            self.controller._report_error(context, error)
            return None
        store = self.store
        out = store.path.with_name(f"{store.path.name}_sor")
        self.panel.reset_tiles(RUNNING)
        self.panel.set_running(True)

        def job(*, progress=None, cancel=None):
            report(progress, 0.0, "Starting the Dask cluster")
            cluster = self._ensure_cluster(spec)
            result = preprocess_store(
                cluster,
                store,
                out,
                sor=params,
                progress=self._tile_progress(sub_progress(progress, 0.02, 0.8)),
                cancel=cancel,
            )
            lod = build_store_lod(
                result.store, progress=sub_progress(progress, 0.8, 1.0), cancel=cancel
            )
            return result, lod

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
        from processing.tiled_semantic import classify_store

        if self.store is None:
            self.controller.status_message.emit("Import a tiled project first.", 4000)
            return None
        if self.busy():
            return None
        context = f"Classifying the tiled project '{self.store.name}'"
        try:
            model = load_checkpoint(self.window.semantic_tool.model_path())
            spec = self.cluster_spec()
        except BuildScanError as error:
            self.controller._report_error(context, error)
            return None
        store, lod = self.store, self.lod
        out = store.path.with_name(f"{store.path.name}_classified")
        self.panel.reset_tiles(RUNNING)
        self.panel.set_running(True)

        def job(*, progress=None, cancel=None):
            report(progress, 0.0, "Starting the Dask cluster")
            cluster = self._ensure_cluster(spec)
            result = classify_store(
                cluster,
                store,
                model,
                out,
                progress=self._tile_progress(sub_progress(progress, 0.02, 0.9)),
                cancel=cancel,
            )
            report(progress, 0.92, "Colouring the view by class")
            codes = lod.store_field(result.store, result.field, cancel=cancel)
            return result, class_rgb(codes, model.table)

        return self._run_tiled(
            f"Tiled classification of {store.name}",
            job,
            lambda outcome, s=store: self._on_classified(s, *outcome),
            context,
        )

    def _on_classified(self, source, result, rgb) -> None:
        if source is not self.store or self.view is None:
            return
        self._mark_tiles(source, result.failed)
        self.store = result.store
        self.view.set_colours(rgb)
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
        self.controller.status_message.emit(
            f"Tiled classification of {source.name}: {sum(result.counts.values()):,} points "
            f"in {len(shown)} classes ({result.seconds:.1f} s{failed}).",
            8000,
        )
        self.classified.emit(result)

    def run_denoise(self):
        """VAE denoising of the tiled project (Denoise panel's method, clusters, epochs).

        Features come tile by tile, the VAE and clustering from a sample, then
        every tile is assigned and its suggested noise clusters are dropped; the
        cleaned store (``NAME_denoised``) becomes the viewed project.
        """
        from dataclasses import replace

        from processing.lod import build_store_lod
        from processing.tiled_denoise import denoise_store

        if self.store is None:
            self.controller.status_message.emit("Import a tiled project first.", 4000)
            return None
        if self.busy():
            return None
        context = f"Denoising the tiled project '{self.store.name}'"
        try:
            params = replace(self.window.denoise_tool.params(), features=())
            if params.method == "threshold":
                params = replace(params, method="kmeans")
            seed = int(self.state.parameters("denoise").get("seed", 0))
            spec = self.cluster_spec()
        except BuildScanError as error:
            self.controller._report_error(context, error)
            return None
        store = self.store
        out = store.path.with_name(f"{store.path.name}_denoised")
        self.panel.reset_tiles(RUNNING)
        self.panel.set_running(True)

        def job(*, progress=None, cancel=None):
            report(progress, 0.0, "Starting the Dask cluster")
            cluster = self._ensure_cluster(spec)
            result = denoise_store(
                cluster,
                store,
                out,
                params,
                seed=seed,
                progress=self._tile_progress(sub_progress(progress, 0.02, 0.85)),
                cancel=cancel,
            )
            lod = build_store_lod(
                result.store, progress=sub_progress(progress, 0.85, 1.0), cancel=cancel
            )
            return result, lod

        return self._run_tiled(
            f"Tiled denoising of {store.name}",
            job,
            lambda outcome, s=store: self._on_denoised(s, *outcome),
            context,
        )

    def _on_denoised(self, source, result, lod) -> None:
        if source is not self.store:
            return
        self._show_store(result.store, lod)
        self.panel.set_tiles(
            source.grid.shape, {tid: source.grid.parse(tid) for tid in source.tile_ids}
        )
        self._mark_tiles(source, result.failed)
        removed = result.points_in - result.points_out
        self.controller.status_message.emit(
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

    def _on_outliers(self, source, result, lod) -> None:
        if source is not self.store:
            return
        failed = dict(result.failed)
        self._show_store(result.store, lod)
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
        self.controller.status_message.emit(
            f"Tiled outlier removal: {removed:,} of {result.points_in:,} points removed "
            f"({result.seconds:.1f} s"
            + (f", {len(failed)} tile(s) failed" if failed else "")
            + ").",
            8000,
        )
        self.outliers_finished.emit(result)

    def export_dialog(self) -> None:
        if self.store is None:
            self.controller.status_message.emit("Import a tiled project first.", 4000)
            return
        start = Path(self.window.settings.last_folder()) / f"{self.store.path.name}.laz"
        path, _ = QFileDialog.getSaveFileName(
            self.window, "Export tiled project", str(start), "LAZ (*.laz);;LAS (*.las)"
        )
        if path:
            self.export(path)

    def export(self, path):
        """Write the viewed tiled project to one LAS/LAZ file, tile by tile (a worker)."""
        from processing.store import export_las

        if self.store is None or self.busy():
            return None
        path = Path(path)
        self.window.settings.set_last_folder(path.parent)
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
        self.controller.status_message.emit(f"Exported {Path(written).name}.", 5000)
        self.exported.emit(str(written))

    def cancel(self) -> None:
        if self._job is not None and not self._job.is_done:
            self._job.cancel()
            self.controller.status_message.emit("Cancelling the tiled job…", 3000)

    # life cycle -------------------------------------------------------------------
    def eventFilter(self, watched, event) -> bool:  # noqa: N802 - Qt override
        if watched is self.window and event.type() == QEvent.Type.Close:
            self.shutdown()
        return super().eventFilter(watched, event)

    def shutdown(self) -> None:
        """Stop the jobs, then the cluster (window closing); safe to call twice."""
        if self._shut_down:
            return
        self._shut_down = True
        if self._job is not None and not self._job.is_done:
            self._job.cancel()
            self.controller.workers.wait(15_000)
        if self.view is not None:
            self.view.close()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()
            self.cluster = None

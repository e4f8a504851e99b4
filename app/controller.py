"""The operations behind the menus and panels, run on workers and pushed on the undo stack.

The controller owns the session state, the undo stack and the worker pool.
It turns user requests (open, preprocess, segment, export, save) into worker
jobs over the core functions, and their results into undoable commands; it
never touches widgets. Methods run on the GUI thread.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PySide6.QtCore import QObject, QTimer, Signal
from PySide6.QtGui import QUndoStack

from app.commands import AddLayerCommand, RemoveLayerCommand
from app.settings import AppSettings
from app.state import (
    BUILDING_CLASS_FIELD,
    DISTANCE_FIELD,
    PLANE_ID_FIELD,
    RISK_BAND_FIELD,
    RISK_BANDS_MODE,
    Layer,
    RiskResult,
    SessionState,
)
from app.workers import Worker, WorkerPool
from processing.cloud import CLASSIFICATION, PointCloud
from processing.errors import BuildScanError
from processing.progress import sub_progress
from processing.units import UNITS_PER_METRE

#: Points the live preview segments (PAPERS.md §1 gives no number: small enough for ~100 ms).
PREVIEW_POINTS = 50_000
#: Slider moves closer together than this are coalesced into one preview.
PREVIEW_DEBOUNCE_MS = 60
#: Points the threshold suggestion looks at.
SUGGEST_POINTS = 200_000
#: Seed of every segmentation, so results (and the preview) can be reproduced.
SEGMENTATION_SEED = 0


@dataclass(frozen=True, eq=False)
class PreviewResult:
    """A segmentation of a layer's preview sample."""

    layer_id: int
    generation: int
    points: np.ndarray
    labels: np.ndarray
    n_planes: int
    compute_ms: float
    requested_at: float


def _sample_index(n_points: int, size: int, seed: int) -> np.ndarray | None:
    """A fixed random subset (sorted) of ``size`` points, or None when all fit."""
    if n_points <= size:
        return None
    return np.sort(np.random.default_rng(seed).choice(n_points, size=size, replace=False))


#: File endings opened as the design model of the risk map rather than as a scan layer.
DESIGN_MODEL_SUFFIXES = (".obj", ".stl", ".off", ".gltf", ".glb", ".ifc")


def load_checked_project(folder: Path, progress=None):
    """Read a project folder and check its state: (Project, SavedState), or ProjectError.

    Runs on a worker; nothing of the current session is touched until both have passed.
    """
    from app.state import check_project_state
    from processing.errors import ProjectError
    from processing.project import load_project

    try:
        project = load_project(folder, progress=progress)
        return project, check_project_state(project.state, project.layers, folder)
    except ProjectError as error:
        # Its message names the folder already: the error report need not add it again.
        error.path = Path(folder)
        raise


class Controller(QObject):
    """Runs BuildScan's operations for one window. Methods run on the GUI thread."""

    error_raised = Signal(str, str, str)  # title, message, details
    status_message = Signal(str, int)
    job_started = Signal(str)
    job_progress = Signal(float, str)
    preview_ready = Signal(object)
    preview_cleared = Signal()
    recent_files_changed = Signal(list)
    project_folder_changed = Signal(str)
    project_opened = Signal(str)  # folder; the session was replaced
    file_opened = Signal(int)  # layer id
    segmentation_finished = Signal(int)  # result layer id
    design_model_loaded = Signal()
    risk_computed = Signal(int)  # result layer id
    risk_exported = Signal(str)  # path written

    def __init__(
        self, state: SessionState, settings: AppSettings, parent: QObject | None = None
    ) -> None:
        super().__init__(parent)
        self.state = state
        self.settings = settings
        self.undo_stack = QUndoStack(self)
        self.workers = WorkerPool(self)
        self.project_folder: Path | None = None
        self.last_segmentation = None
        self.preview: PreviewResult | None = None
        self._preview_worker: Worker | None = None
        self._preview_generation = 0
        self._preview_requested_at = 0.0
        self._preview_started_at = 0.0
        self._preview_samples: dict[int, tuple[int, np.ndarray]] = {}
        self._preview_timer = QTimer(self)
        self._preview_timer.setSingleShot(True)
        self._preview_timer.setInterval(PREVIEW_DEBOUNCE_MS)
        self._preview_timer.timeout.connect(self._start_preview)
        self._shut_down = False
        self.large_file_hook = None  # issue 8: path -> True when a tiled import took it over
        # (cloud, model, signed, DistanceMap) of the last Compute: a Compute with new
        # thresholds on the same scan and model only regroups the objects.
        self._distance_cache: tuple | None = None
        state.parameters_changed.connect(self._on_parameters_changed)
        state.current_layer_changed.connect(lambda _id: self.clear_preview())
        state.layer_changed.connect(self._on_layer_changed)
        state.layer_removed.connect(self._on_layer_removed)

    # jobs -------------------------------------------------------------------------
    def _run(
        self,
        name: str,
        fn,
        *args,
        returned,
        context: str,
        track: bool = True,
        pass_progress: bool = True,
        pass_cancel: bool = True,
        quiet: bool = False,
        **kwargs,
    ) -> Worker:
        worker = Worker(
            fn, *args, name=name, pass_progress=pass_progress, pass_cancel=pass_cancel, **kwargs
        )
        worker.signals.returned.connect(returned)
        if quiet:
            # Background previews report problems in the status bar, not in a dialog per slider move.
            worker.signals.errored.connect(
                lambda error, c=context: self.status_message.emit(f"{c}: {error}", 6000)
            )
        else:
            worker.signals.errored.connect(lambda error, c=context: self._report_error(c, error))
        if track:
            worker.signals.started.connect(lambda n=name: self.job_started.emit(n))
            worker.signals.progress.connect(self.job_progress)
            worker.signals.aborted.connect(
                lambda n=name: self.status_message.emit(f"{n} cancelled.", 5000)
            )
        self.workers.start(worker, track=track)
        return worker

    def _report_error(self, context: str, error: BaseException) -> None:
        details = getattr(error, "__buildscan_details__", "")
        if isinstance(error, BuildScanError):
            message = str(error)
            path = getattr(error, "path", None)
            # "Cannot read /a/b.laz: ..." already says what was being done to which file.
            names_its_file = path is not None and str(path) in message
            if context and context not in message and not names_its_file:
                message = f"{context}: {message}"
            self.error_raised.emit("BuildScan", message, details)
        else:
            self.error_raised.emit(
                "BuildScan — unexpected error",
                f"Unexpected error while {context.lower() or 'working'}: {type(error).__name__}: {error}",
                details,
            )

    @property
    def busy(self) -> bool:
        return self.workers.busy

    def cancel_jobs(self) -> None:
        if self.workers.busy:
            self.workers.cancel_all(tracked_only=True)
            self.status_message.emit("Cancelling…", 3000)

    def shutdown(self) -> None:
        """Cancel every job and wait for the threads (window closing)."""
        if self._shut_down:
            return
        self._shut_down = True
        self._preview_timer.stop()
        self.workers.cancel_all()
        self.workers.wait(15_000)

    def _push_layer(
        self,
        cloud: PointCloud,
        text: str,
        *,
        parent: Layer | None = None,
        operation: str,
        hide_parent: bool = False,
        extra: dict | None = None,
        colour_by: str | None = None,
    ) -> Layer:
        layer = self.state.new_layer(
            cloud,
            parent_id=parent.id if parent is not None else None,
            operation=operation,
            extra=extra,
            colour_by=colour_by,
        )
        self.undo_stack.push(AddLayerCommand(self.state, layer, text, hide_parent=hide_parent))
        self.state.record(
            {
                "operation": operation,
                "layer": layer.name,
                "input": parent.name
                if parent is not None
                else (str(cloud.source) if cloud.source else None),
                "parameters": dict(extra or {}),
                "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
            }
        )
        return layer

    def remove_layer(self, layer_id: int) -> None:
        if self.state.has_layer(layer_id):
            self.undo_stack.push(RemoveLayerCommand(self.state, layer_id))

    # files ------------------------------------------------------------------------
    def open_files(self, paths) -> list[Worker]:
        from processing.io import read_scan

        workers = []
        for path in paths:
            path = Path(path)
            if not path.exists() and str(path.resolve()) in self.settings.recent_files():
                # A recent file that was moved or deleted: say so, and drop it from the menu.
                self.recent_files_changed.emit(self.settings.remove_recent_file(path))
                self.error_raised.emit(
                    "BuildScan",
                    f"Cannot open {path}: the file no longer exists (moved or deleted?). "
                    "It has been removed from File ▸ Open recent.",
                    "",
                )
                continue
            if path.suffix.lower() in DESIGN_MODEL_SUFFIXES:
                # Dropped or opened meshes and IFC files are design models, not scans (a PLY
                # stays a scan: it is the common scan format, and a mesh PLY loads its vertices).
                workers.append(self.load_design_model(path))
                continue
            if self.large_file_hook is not None and self.large_file_hook(path):
                continue  # issue 8: imported as a tiled project instead of a layer
            self.settings.set_last_folder(path.parent)
            workers.append(
                self._run(
                    f"Opening {path.name}",
                    read_scan,
                    path,
                    current_shift=self.state.shift,
                    returned=lambda cloud, p=path: self._on_file_read(p, cloud),
                    context=f"Opening {path}",
                )
            )
        return workers

    def _on_file_read(self, path: Path, cloud: PointCloud) -> None:
        if self.state.shift is not None and not np.allclose(cloud.shift, self.state.shift):
            # Layers share one local frame: re-express a far-away file in the session's shift.
            cloud = cloud.with_shift(self.state.shift)
        layer = self._push_layer(cloud, f"Open {path.name}", operation="open")
        self.recent_files_changed.emit(self.settings.add_recent_file(path))
        notes = " ".join(cloud.notes)
        self.status_message.emit(
            f"Opened {path.name}: {len(cloud):,} points. {notes}".strip(), 10000 if notes else 5000
        )
        self.file_opened.emit(layer.id)

    def add_cloud(
        self, cloud: PointCloud, text: str = "Add layer", operation: str = "open"
    ) -> Layer:
        """Add an in-memory cloud (sample scan, scripts) as an undoable layer."""
        return self._push_layer(cloud, text, operation=operation)

    def export_layer(self, layer_id: int, path) -> Worker:
        from processing.io import write_scan

        layer = self.state.layer(layer_id)
        path = Path(path)
        label = BUILDING_CLASS_FIELD if BUILDING_CLASS_FIELD in layer.cloud.fields else None
        self.settings.set_last_folder(path.parent)
        return self._run(
            f"Exporting {layer.name}",
            write_scan,
            layer.cloud,
            path,
            label_field=label,
            pass_cancel=False,
            returned=lambda written: self.status_message.emit(
                f"Exported {Path(written).name}.", 5000
            ),
            context=f"Exporting layer '{layer.name}' to {path}",
        )

    def save_project(self, folder) -> Worker:
        from processing.project import Project, save_project

        folder = Path(folder)
        project = Project(
            layers=tuple(layer.cloud for layer in self.state.layers),
            state=self.state.to_project_state(),
        )

        def saved(_result, f=folder) -> None:
            self.project_folder = f
            self.undo_stack.setClean()
            self.project_folder_changed.emit(str(f))
            self.status_message.emit(f"Saved project {f.name}.", 5000)

        return self._run(
            f"Saving project {folder.name}",
            save_project,
            folder,
            project,
            pass_cancel=False,
            returned=saved,
            context=f"Saving project {folder}",
        )

    def open_project(self, folder) -> Worker:
        folder = Path(folder)

        def loaded(result, f=folder) -> None:
            project, saved = result
            # Everything was checked on the worker: only now is the current session replaced.
            self.clear_preview()
            self.undo_stack.clear()
            self.state.restore_project(project.layers, saved, f)
            self.project_folder = f
            self.project_folder_changed.emit(str(f))
            self.project_opened.emit(str(f))
            self.status_message.emit(
                f"Opened project {f.name}: {len(project.layers)} layers.", 5000
            )

        return self._run(
            f"Opening project {folder.name}",
            load_checked_project,
            folder,
            pass_cancel=False,
            returned=loaded,
            context=f"Opening project {folder}",
        )

    # preprocessing ----------------------------------------------------------------
    def run_preprocess(self, operation: str) -> Worker | None:
        from processing import preprocess

        layer = self.state.current_layer
        if layer is None:
            return None
        p = self.state.parameters("preprocess")
        cloud = layer.cloud
        try:
            if operation == "voxel":
                params = preprocess.VoxelParams(voxel_size=float(p["voxel_size"]))
                fn, args, label = (
                    preprocess.voxel_downsample,
                    (cloud, params),
                    f"voxel {params.voxel_size:g} m",
                )
                extra = {"voxel_size": params.voxel_size}
            elif operation == "outliers":
                params = preprocess.OutlierParams(k=int(p["k"]), alpha=float(p["alpha"]))

                def fn(c, prm, *, progress=None, cancel=None):
                    return preprocess.remove_statistical_outliers(
                        c, prm, progress=progress, cancel=cancel
                    ).cloud

                args, label = (cloud, params), f"outliers k={params.k} α={params.alpha:g}"
                extra = {"k": params.k, "alpha": params.alpha}
            elif operation == "smoothing":
                params = preprocess.SmoothingParams(sigma=float(p["sigma"]))
                labels = cloud.fields.get(BUILDING_CLASS_FIELD)

                def fn(c, prm, *, progress=None, cancel=None, lab=labels):
                    return preprocess.smooth_gaussian(
                        c, prm, labels=lab, progress=progress, cancel=cancel
                    )

                args, label = (cloud, params), f"smoothed σ={params.sigma:g} m"
                extra = {"sigma": params.sigma}
            else:
                raise ValueError(f"Unknown preprocessing step {operation!r}.")
        except BuildScanError as error:
            self._report_error(f"Preprocessing layer '{layer.name}'", error)
            return None

        def done(result: PointCloud, parent=layer, text=label, op=operation, ex=extra) -> None:
            if not self.state.has_layer(parent.id):
                return
            result = result.replace(name=f"{parent.name} · {text}")
            self._push_layer(
                result,
                f"{op.capitalize()} '{parent.name}'",
                parent=parent,
                operation=op,
                hide_parent=True,
                extra=ex,
            )
            self.status_message.emit(f"{result.name}: {len(result):,} points.", 5000)

        return self._run(
            f"{operation.capitalize()} {layer.name}",
            fn,
            *args,
            returned=done,
            context=f"Preprocessing layer '{layer.name}'",
        )

    # segmentation -----------------------------------------------------------------
    def building_params(self, *, min_inliers: int | None = None):
        from processing.building import BuildingParams
        from processing.ransac import PlaneParams

        p = self.state.parameters("ransac")
        planes = PlaneParams(
            distance_threshold=float(p["distance_threshold"]),
            confidence=float(p["confidence"]),
            min_inliers=int(min_inliers if min_inliers is not None else p["min_inliers"]),
            max_planes=int(p["max_planes"]),
        )
        heights = tuple(sorted(float(h) for h in p.get("height_thresholds", [])))
        return BuildingParams(
            planes=planes,
            height_thresholds=heights,
            ground_model=str(p.get("ground_model", "plane")),
            # 0.5 m keeps columns from being cut into planar slivers (processing.building).
            min_plane_width=0.5 * self._units_per_metre(),
        )

    def _units_per_metre(self) -> float:
        return UNITS_PER_METRE.get(str(self.state.parameters("ransac").get("units", "m")), 1.0)

    def run_segmentation(self) -> Worker | None:
        from processing.building import segment_building

        layer = self.state.current_layer
        if layer is None:
            self.status_message.emit("Open a scan first.", 4000)
            return None
        try:
            params = self.building_params()
        except BuildScanError as error:
            self._report_error(f"Segmenting layer '{layer.name}'", error)
            return None
        self.clear_preview()
        parameters = self.state.parameters("ransac")
        parameters.pop("live_preview", None)

        def done(result, parent=layer, used=parameters) -> None:
            if not self.state.has_layer(parent.id):
                return
            self.last_segmentation = result
            cloud = parent.cloud.with_field(
                BUILDING_CLASS_FIELD,
                np.asarray(result.labels, dtype=np.int32),
                class_names=dict(result.class_names),
            ).with_field(PLANE_ID_FIELD, result.planes.plane_id)
            base = parent.name.split(" · segmented")[0]
            cloud = cloud.replace(name=f"{base} · segmented")
            new = self._push_layer(
                cloud,
                f"Segment '{parent.name}'",
                parent=parent,
                operation="segmentation",
                hide_parent=True,
                extra={**used, "seed": SEGMENTATION_SEED},
            )
            self.status_message.emit(
                f"Segmented {parent.name}: {result.planes.n_planes} planes, {len(cloud):,} points.",
                8000,
            )
            self.segmentation_finished.emit(new.id)

        return self._run(
            f"Segmenting {layer.name}",
            segment_building,
            layer.cloud.points,
            params,
            rng=SEGMENTATION_SEED,
            returned=done,
            context=f"Segmenting layer '{layer.name}'",
        )

    def suggest_thresholds(self) -> Worker | None:
        from processing.thresholds import suggest_thresholds

        layer = self.state.current_layer
        if layer is None:
            return None
        index = _sample_index(len(layer.cloud), SUGGEST_POINTS, layer.id)
        points = layer.cloud.points if index is None else layer.cloud.points[index]

        def done(suggestion) -> None:
            heights = [round(float(h), 3) for h in suggestion.height_thresholds]
            self.state.set_parameters(
                "ransac",
                distance_threshold=round(float(suggestion.distance_threshold), 4),
                height_thresholds=heights,
            )
            self.status_message.emit(
                f"Suggested distance {suggestion.distance_threshold:.3f} m "
                f"(noise {suggestion.noise_level:.4f} m), heights "
                + ", ".join(f"{h:.2f}" for h in heights),
                8000,
            )

        return self._run(
            "Suggesting thresholds",
            suggest_thresholds,
            points,
            rng=SEGMENTATION_SEED,
            units_per_metre=self._units_per_metre(),
            ground_model=str(self.state.parameters("ransac").get("ground_model", "plane")),
            pass_progress=False,
            pass_cancel=False,
            returned=done,
            context=f"Suggesting thresholds for layer '{layer.name}'",
        )

    # live preview -----------------------------------------------------------------
    def _on_parameters_changed(self, section: str) -> None:
        if section != "ransac" or self._shut_down:
            return
        if self.state.parameters("ransac").get("live_preview", True):
            self.request_preview()
        else:
            self.clear_preview()

    def _on_layer_changed(self, layer_id: int) -> None:
        self._preview_samples.pop(layer_id, None)
        if self.preview is not None and self.preview.layer_id == layer_id:
            self.clear_preview()

    def _on_layer_removed(self, layer_id: int) -> None:
        self._preview_samples.pop(layer_id, None)

    def request_preview(self) -> None:
        """Re-segment the preview sample soon (debounced); needs a current layer."""
        if self.state.current_layer is None or self._shut_down:
            return
        now = time.perf_counter()
        self._preview_requested_at = now
        idle = self._preview_worker is None or self._preview_worker.is_done
        if idle and now - self._preview_started_at > PREVIEW_DEBOUNCE_MS / 1000.0:
            # Leading edge: the first move of a drag previews at once; later
            # moves within the debounce interval are coalesced.
            self._preview_timer.start(0)
        else:
            self._preview_timer.start(PREVIEW_DEBOUNCE_MS)

    def preview_points(self, layer: Layer) -> np.ndarray:
        """The fixed random sample of ``layer`` the preview segments."""
        cached = self._preview_samples.get(layer.id)
        if cached is not None and cached[0] == id(layer.cloud.points):
            return cached[1]
        index = _sample_index(len(layer.cloud), PREVIEW_POINTS, layer.id)
        points = (
            layer.cloud.points if index is None else np.ascontiguousarray(layer.cloud.points[index])
        )
        self._preview_samples[layer.id] = (id(layer.cloud.points), points)
        return points

    def _start_preview(self) -> None:
        from processing.building import segment_building

        layer = self.state.current_layer
        if layer is None or not len(layer.cloud):
            return
        points = self.preview_points(layer)
        try:
            # Same minimum plane size as the full run: scaling it down with the
            # sample would only add slivers (and time) to the preview.
            params = self.building_params()
        except BuildScanError as error:
            self.status_message.emit(f"Preview: {error}", 4000)
            return
        if self._preview_worker is not None:
            self._preview_worker.cancel()
        self._preview_generation += 1
        generation = self._preview_generation
        requested = self._preview_requested_at
        started = time.perf_counter()
        self._preview_started_at = started

        def done(result, g=generation, lid=layer.id, pts=points, t0=started, tr=requested) -> None:
            if g != self._preview_generation or self.state.current_id != lid:
                return  # stale: a newer preview is on its way, or the layer changed
            self.preview = PreviewResult(
                layer_id=lid,
                generation=g,
                points=pts,
                labels=np.asarray(result.labels),
                n_planes=result.planes.n_planes,
                compute_ms=1000.0 * (time.perf_counter() - t0),
                requested_at=tr,
            )
            self.preview_ready.emit(self.preview)

        self._preview_worker = self._run(
            "Preview",
            segment_building,
            points,
            params,
            rng=SEGMENTATION_SEED,
            pass_progress=False,
            track=False,
            quiet=True,
            returned=done,
            context=f"Previewing the segmentation of '{layer.name}'",
        )

    def clear_preview(self) -> None:
        self._preview_timer.stop()
        self._preview_generation += 1
        if self._preview_worker is not None:
            self._preview_worker.cancel()
            self._preview_worker = None
        if self.preview is not None:
            self.preview = None
            self.preview_cleared.emit()

    # risk maps (issue 5) -----------------------------------------------------------
    @staticmethod
    def _import_open3d_here() -> None:
        """Import Open3D on the GUI thread before a worker uses it.

        Measured here (Open3D 0.20, PySide6 6.12): when Open3D is first imported on a
        pool thread while the GUI thread runs its event loop, a later
        ``RaycastingScene.add_triangles`` on a pool thread never returns. Importing it
        on the GUI thread first avoids the hang; it costs about a second, once.
        """
        import open3d  # noqa: F401

    def load_design_model(self, path) -> Worker:
        """Read a design model (mesh or IFC) on a worker into the session's local frame."""
        from processing.models import load_design_model

        path = Path(path)
        self.settings.set_last_folder(path.parent)
        self._import_open3d_here()

        def loaded(model, p=path) -> None:
            self.state.set_design_model(model)
            self.status_message.emit(
                f"Loaded design model {p.name}: {len(model.triangles):,} triangles"
                + (f", {len(model.elements):,} elements." if model.elements else "."),
                6000,
            )
            self.design_model_loaded.emit()

        return self._run(
            f"Loading model {path.name}",
            load_design_model,
            path,
            current_shift=self.state.shift,
            returned=loaded,
            context=f"Loading the design model {path}",
        )

    def compute_risk(self) -> Worker | None:
        """Distances of the current layer to the design model, then the risk objects.

        The result is a new layer (undoable) with the fields ``distance`` and
        ``risk_band``, and the session's :class:`RiskResult`.
        """
        from processing.distance import DistanceParams, compute_distance_map
        from processing.risk import (
            BAND_COLOURS,
            BAND_NAMES,
            ObjectParams,
            RiskThresholds,
            classify_bands,
            find_risk_objects,
        )

        layer = self.state.risk_source_layer()
        model = self.state.design_model
        if layer is None:
            self.status_message.emit("Open a scan first.", 4000)
            return None
        if model is None:
            self.status_message.emit("Load a design model first (Risk panel ▸ Load model…).", 5000)
            return None
        p = self.state.parameters("risk")
        try:
            thresholds = RiskThresholds(caution=float(p["caution"]), danger=float(p["danger"]))
            distance_params = DistanceParams(signed=bool(p.get("signed", False)))
            label_field = next(
                (
                    name
                    for name in (
                        BUILDING_CLASS_FIELD,
                        CLASSIFICATION,
                        *layer.cloud.label_field_names(),
                    )
                    if name in layer.cloud.label_field_names() and name != RISK_BAND_FIELD
                ),
                None,
            )
            object_params = ObjectParams(min_distance=thresholds.caution, label_field=label_field)
        except BuildScanError as error:
            self._report_error(f"Computing the risk map of '{layer.name}'", error)
            return None
        cloud = layer.cloud
        self._import_open3d_here()
        cache = self._distance_cache
        cached = (
            cache[3]
            if cache is not None
            and cache[0] is cloud
            and cache[1] is model
            and cache[2] == distance_params.signed
            else None
        )

        def job(*, progress=None, cancel=None):
            started = time.perf_counter()
            distance_map = cached
            if distance_map is None:
                distance_map = compute_distance_map(
                    cloud,
                    model,
                    distance_params,
                    progress=sub_progress(progress, 0.0, 0.8),
                    cancel=cancel,
                )
            analysis = find_risk_objects(
                cloud,
                distance_map,
                thresholds,
                object_params,
                model=model,
                progress=sub_progress(progress, 0.8 if cached is None else 0.0, 1.0),
                cancel=cancel,
            )
            bands = classify_bands(distance_map.distance, thresholds)
            return distance_map, analysis, bands, time.perf_counter() - started

        settings = {
            "caution": thresholds.caution,
            "danger": thresholds.danger,
            "signed": distance_params.signed,
            "model": model.name or (str(model.source) if model.source else ""),
        }

        def done(outcome, parent=layer, used=settings, m=model) -> None:
            distance_map, analysis, bands, seconds = outcome
            self._distance_cache = (parent.cloud, m, used["signed"], distance_map)
            if not self.state.has_layer(parent.id):
                return
            result_cloud = (
                parent.cloud.with_field(
                    DISTANCE_FIELD, np.asarray(distance_map.distance, dtype=np.float32)
                )
                .with_field(
                    RISK_BAND_FIELD,
                    np.asarray(bands, dtype=np.int8),
                    class_names={int(k): str(v) for k, v in BAND_NAMES.items()},
                )
                .replace(name=f"{parent.name} · risk")
            )
            for code, rgb in BAND_COLOURS.items():
                self.state.set_class_colour(RISK_BAND_FIELD, int(code), tuple(rgb))
            new = self._push_layer(
                result_cloud,
                f"Risk map of '{parent.name}'",
                parent=parent,
                operation="risk",
                hide_parent=True,
                extra=used,
                colour_by=RISK_BANDS_MODE,
            )
            self.state.set_risk_result(
                RiskResult(
                    layer_id=new.id,
                    source_layer_id=parent.id,
                    distance_map=distance_map,
                    analysis=analysis,
                    model_name=str(used["model"] or "the design model"),
                    seconds=float(seconds),
                )
            )
            summary = distance_map.summary()
            self.status_message.emit(
                f"Risk map of {parent.name}: median distance {summary['median']:.3f}, "
                f"{len(analysis.objects)} objects ({seconds:.1f} s).",
                8000,
            )
            self.risk_computed.emit(new.id)

        return self._run(
            f"Risk map of {layer.name}",
            job,
            returned=done,
            context=f"Computing the risk map of '{layer.name}'",
        )

    def export_risk_csv(self, path) -> Worker | None:
        """Write the object table of the session's risk result as CSV."""
        from processing.report import write_objects_csv

        result = self.state.risk_result
        if result is None:
            self.status_message.emit("Compute a risk map first.", 4000)
            return None
        path = Path(path)
        self.settings.set_last_folder(path.parent)
        return self._run(
            f"Exporting {path.name}",
            write_objects_csv,
            result.analysis,
            path,
            pass_progress=False,
            pass_cancel=False,
            returned=lambda written: self._on_risk_exported(written),
            context=f"Exporting the risk objects to {path}",
        )

    def export_risk_report(self, path, screenshots=()) -> Worker | None:
        """Write the HTML report of the session's risk result (``screenshots``: PNG bytes)."""
        from processing.report import write_html_report

        result = self.state.risk_result
        if result is None:
            self.status_message.emit("Compute a risk map first.", 4000)
            return None
        path = Path(path)
        self.settings.set_last_folder(path.parent)
        layer_name = (
            self.state.layer(result.layer_id).name
            if self.state.has_layer(result.layer_id)
            else "scan"
        )
        settings = {
            "scan": layer_name,
            "design model": result.model_name,
            "caution threshold (m)": result.analysis.thresholds.caution,
            "danger threshold (m)": result.analysis.thresholds.danger,
            "signed distances": bool(result.distance_map.signed),
        }
        return self._run(
            f"Exporting {path.name}",
            write_html_report,
            result.analysis,
            path,
            distance_map=result.distance_map,
            title=f"Risk map — {layer_name}",
            screenshots=tuple(screenshots),
            settings=settings,
            pass_progress=False,
            pass_cancel=False,
            returned=lambda written: self._on_risk_exported(written),
            context=f"Exporting the risk report to {path}",
        )

    def _on_risk_exported(self, written) -> None:
        self.status_message.emit(f"Exported {Path(written).name}.", 5000)
        self.risk_exported.emit(str(written))

"""A streamed level-of-detail view: a node source drawn coarse while moving, refined at rest.

The source (a tile store's LOD, a COPC file) is never held whole. On the GUI
thread only the *selection* is made (which nodes the camera needs within a point
budget: cheap, the node table is small); one worker thread reads the nodes
through a :class:`processing.lodstream.cache.NodeCache` (bounded memory, least
recently used out first), merges them, colours them and builds the VTK polydata.
The finished mesh comes back by a queued signal and the GUI thread only swaps it
in and renders, so a slow disk or a big refinement never stalls the window.

Like :class:`widgets.lod_view.LodView` there are two sets under two viewport
keys: the coarse one (moving budget) is shown from the moment a drag starts, the
fine one (still budget) once the camera has rested :data:`REFINE_DELAY_MS`.
Every request bumps a generation counter; results of an older generation are
dropped, so a refinement overtaken by a new camera move never reaches the screen.
"""

from __future__ import annotations

import contextlib
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_futures
from dataclasses import dataclass, field

import numpy as np
from PySide6.QtCore import QObject, Qt, QTimer, Signal

from processing.errors import BuildScanError, OperationCancelled
from processing.lod import MOVING_BUDGET, MOVING_FRAME_S, STILL_BUDGET, STILL_FRAME_S, LodCamera
from processing.lodstream.budget import RenderCost
from processing.lodstream.cache import DEFAULT_CACHE_BYTES, NodeCache, merge
from processing.lodstream.select import NodeSelection, select_nodes
from widgets.cloud_mesh import cloud_polydata
from widgets.lod_view import REFINE_DELAY_MS

#: Points of the coarse sample that fixes a colour range (1-99 %) for every selection.
CLIM_SAMPLE = 200_000
#: Points of the first picture: read and drawn in a fraction of a second whatever the
#: source, then replaced by the sets chosen for the camera.
FIRST_POINTS = 300_000
HEIGHT_TITLE = "Height z (m)"
#: Grey for a class code the lookup does not colour.
UNKNOWN_CLASS_GREY = 128


@dataclass(frozen=True, eq=False)
class Colouring:
    """How the points are coloured; ``version`` changes with every new colouring.

    ``kind`` is ``"height"`` (local z), ``"field"`` (scalars of ``field``, or its
    colours when it is an (m, 3) rgb field) or ``"classes"`` (``lookup[code]`` of the
    integer ``field``; codes in ``hidden`` are left out of the geometry).
    """

    version: int
    kind: str = "height"
    field: str | None = None
    title: str = HEIGHT_TITLE
    cmap: str = "viridis"
    clim: tuple[float, float] | None = None
    lookup: np.ndarray | None = None
    hidden: frozenset[int] = frozenset()
    absolute: bool = False  # colour by |value| (an unsigned distance map)

    @property
    def fields(self) -> tuple[str, ...]:
        return () if self.field is None else (self.field,)

    @property
    def geometry(self) -> tuple:
        """What of the colouring changes which points are drawn (hidden classes)."""
        if self.kind == "classes" and self.hidden:
            return (self.field, tuple(sorted(self.hidden)))
        return ()


@dataclass(frozen=True, eq=False)
class DrawnSet:
    """What one viewport key shows: the requests drawn and the colouring they have."""

    requests: tuple[tuple[int, int], ...] = ()
    colour_version: int = -1
    geometry: tuple = ()
    n_points: int = 0


@dataclass(frozen=True, eq=False)
class PlannedSet:
    """One set a job prepares: its key, the selection wanted and what the key shows now."""

    key: str
    selection: NodeSelection
    drawn: DrawnSet


@dataclass(eq=False)
class Prepared:
    """A worker's result for one key, handed to the GUI thread.

    ``mesh`` is a new polydata (geometry changed), or None with ``scalars``/``rgb`` to
    recolour the key in place; ``error`` carries a read error's message instead.
    """

    generation: int
    key: str = ""
    drawn: DrawnSet = field(default_factory=DrawnSet)
    mesh: object = None
    scalars: np.ndarray | None = None
    rgb: np.ndarray | None = None
    clim: tuple[float, float] | None = None
    error: str | None = None
    last: bool = False  # the job's final result


class _Relay(QObject):
    """Lives on the GUI thread; the worker emits on it, so slots run queued there."""

    ready = Signal(object)


def robust_clim(values: np.ndarray) -> tuple[float, float]:
    """1-99 % of the finite ``values`` (a coarse sample), never an empty range."""
    values = np.asarray(values, dtype=np.float64).ravel()
    values = values[np.isfinite(values)]
    if not len(values):
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(values, [1.0, 99.0]))
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


def rgb8(values: np.ndarray) -> np.ndarray:
    """(m, 3) colours as uint8 (16-bit LAS colours are scaled down)."""
    values = np.asarray(values)
    if values.dtype == np.uint8:
        return values
    if np.issubdtype(values.dtype, np.floating):
        top = float(np.nanmax(values)) if len(values) else 1.0
        scale = 255.0 if top <= 1.0 else (1.0 if top <= 255.0 else 255.0 / 65535.0)
        return np.clip(np.nan_to_num(values) * scale, 0, 255).astype(np.uint8)
    return (
        (values >> 8).astype(np.uint8) if values.max(initial=0) > 255 else values.astype(np.uint8)
    )


def class_lookup(colours: dict[int, tuple[int, int, int]]) -> np.ndarray:
    """(256, 3) uint8 lookup of class colours (grey for codes not listed)."""
    lookup = np.full((256, 3), UNKNOWN_CLASS_GREY, dtype=np.uint8)
    for code, rgb in colours.items():
        if 0 <= int(code) < 256:
            lookup[int(code)] = rgb
    return lookup


class StreamView(QObject):
    """Draws ``source`` under viewport keys ``"<key>/coarse"`` and ``"<key>/fine"``.

    ``offset`` moves the source's local frame into the viewport's (a different shift);
    ``drawn`` fires with (points drawn now, points in the source) after each change;
    ``failed`` with a message when the source cannot be read (the view keeps what it
    has). The view owns ``source`` and closes it in :meth:`close`. Methods run on the
    GUI thread; nothing the worker runs touches Qt widgets or the viewport.
    """

    drawn = Signal(int, int)
    failed = Signal(str)
    #: A job's results were all applied (tests and benchmarks wait on it).
    settled = Signal()

    def __init__(
        self,
        viewport,
        source,
        key: str = "stream",
        *,
        cache_bytes: int = DEFAULT_CACHE_BYTES,
        moving_budget: int = MOVING_BUDGET,
        still_budget: int = STILL_BUDGET,
        offset: np.ndarray | None = None,
        adaptive: bool = False,
        parent: QObject | None = None,
    ) -> None:
        super().__init__(parent)
        self.viewport = viewport
        self.source = source
        self.key = key
        self.coarse_key = f"{key}/coarse"
        self.fine_key = f"{key}/fine"
        self.moving_budget = int(moving_budget)
        self.still_budget = int(still_budget)
        # Adaptive: the budgets above are upper limits; the view draws what the renderer
        # shows in about MOVING_FRAME_S / STILL_FRAME_S, fitted from its own frames.
        self.adaptive = bool(adaptive)
        self._limits = (self.moving_budget, self.still_budget)
        self._cost = RenderCost()
        self._adapted = False
        self.visible = True
        self.offset = (
            None if offset is None or not np.any(offset) else np.asarray(offset, np.float32)
        )
        self.cache = NodeCache(source, int(cache_bytes))
        self.coarse: NodeSelection | None = None
        self.fine: NodeSelection | None = None
        self._colouring = Colouring(0)
        self._version = 0
        self._clims: dict[str | None, tuple[float, float]] = {}
        self._shown: dict[str, DrawnSet] = {}
        self._generation = 0
        self._cancel = threading.Event()
        self._busy = False
        self._reset_camera = False
        self._needs_refine = False
        self._scalar_bar = False
        self._closed = False
        self._relay = _Relay(self)
        self._relay.ready.connect(self._on_prepared, Qt.ConnectionType.QueuedConnection)
        self._executor = ThreadPoolExecutor(1, thread_name_prefix=f"stream-{key}")
        self._last: Future | None = None  # the worker's last task
        self._refine_timer = QTimer(self)
        self._refine_timer.setSingleShot(True)
        self._refine_timer.setInterval(REFINE_DELAY_MS)
        self._refine_timer.timeout.connect(self.refine)
        viewport.interaction_started.connect(self._on_interaction_started)
        viewport.interaction_ended.connect(self._on_interaction_ended)
        if self.adaptive:
            viewport.rendered.connect(self._on_rendered)

    # properties -----------------------------------------------------------------------
    @property
    def n_points(self) -> int:
        return int(self.source.nodes.n_points)

    @property
    def colouring(self) -> Colouring:
        return self._colouring

    @property
    def is_busy(self) -> bool:
        """A job is reading or building (its results are not all on screen yet)."""
        return self._busy

    @property
    def is_closed(self) -> bool:
        return self._closed

    def camera(self) -> LodCamera:
        """The viewport's camera in the source's own frame."""
        view = self.viewport.camera_view()
        position, planes = view["position"], view["planes"]
        if self.offset is not None:
            # Into the source's frame: the plane offsets move with the points.
            position = position - self.offset
            planes = planes.copy()
            planes[:, 3] += planes[:, :3] @ self.offset
        return LodCamera(position, planes, view["pixel_angle"])

    # showing --------------------------------------------------------------------------
    def show(self, *, reset_camera: bool = False) -> None:
        """First picture: a uniform coarse set of at most :data:`FIRST_POINTS` as soon as
        its nodes are read (framed if asked), then both sets chosen for the camera."""
        if self._closed:
            return
        self._refine_timer.stop()
        self._adapt_budgets()
        first = min(FIRST_POINTS, self.moving_budget)
        self.coarse = select_nodes(self.source.nodes, None, first)
        self._reset_camera = bool(reset_camera)
        self._needs_refine = True
        self._submit([PlannedSet(self.coarse_key, self.coarse, self._drawn(self.coarse_key))])

    def refine(self) -> None:
        """Choose both sets for the current camera; the worker reads and builds them."""
        if self._closed or self.viewport.is_closed:
            return
        self._refine_timer.stop()
        self._needs_refine = False
        self._adapt_budgets()
        camera = self.camera()
        nodes = self.source.nodes
        self.coarse = select_nodes(nodes, camera, self.moving_budget)
        self.fine = select_nodes(nodes, camera, self.still_budget)
        self._submit(
            [
                PlannedSet(self.coarse_key, self.coarse, self._drawn(self.coarse_key)),
                PlannedSet(self.fine_key, self.fine, self._drawn(self.fine_key)),
            ]
        )

    def _redraw(self) -> None:
        """The drawn sets again under the current colouring (no new selection)."""
        planned = [
            PlannedSet(key, selection, self._drawn(key))
            for key, selection in ((self.coarse_key, self.coarse), (self.fine_key, self.fine))
            if selection is not None
        ]
        if planned:
            self._submit(planned)

    def _drawn(self, key: str) -> DrawnSet:
        drawn = self._shown.get(key)
        if drawn is None or not self.viewport.has_cloud(key):
            return DrawnSet()
        return drawn

    # colouring ------------------------------------------------------------------------
    def set_field(
        self,
        name: str | None,
        *,
        title: str = "",
        cmap: str = "viridis",
        clim: tuple[float, float] | None = None,
        absolute: bool = False,
    ) -> None:
        """Colour by field ``name`` of the source (None: height z), by its magnitude when
        ``absolute``. An (m, 3) field is drawn as colours; a scalar field with ``clim``
        None gets 1-99 % of a coarse sample. The points on screen are recoloured in
        place when they stay the same."""
        if name is not None and name not in self.source.fields:
            raise ValueError(
                f"{self.source.name} has no field '{name}' "
                f"(it has: {', '.join(self.source.fields) or 'none'})."
            )
        self._version += 1
        if name is None:
            self._colouring = Colouring(self._version, clim=clim)
        else:
            self._colouring = Colouring(
                self._version, "field", name, title or name, cmap, clim=clim, absolute=absolute
            )
        self._redraw()

    def set_class_colours(
        self, field_name: str, rgb_lookup: np.ndarray, *, hidden=frozenset()
    ) -> None:
        """Colour by the class codes of ``field_name`` through ``rgb_lookup`` (256, 3) uint8;
        codes in ``hidden`` are left out (read and dropped on the worker)."""
        if field_name not in self.source.fields:
            raise ValueError(f"{self.source.name} has no class field '{field_name}'.")
        lookup = np.asarray(rgb_lookup, dtype=np.uint8)
        if lookup.ndim != 2 or lookup.shape[1] != 3 or len(lookup) < 256:
            raise ValueError(f"A class colour lookup is (256, 3) uint8, got {lookup.shape}.")
        self._version += 1
        self._colouring = Colouring(
            self._version,
            "classes",
            field_name,
            field_name,
            lookup=lookup.copy(),
            hidden=frozenset(int(c) for c in hidden),
        )
        self._redraw()

    def set_scalar_bar(self, shown: bool) -> None:
        """Keep the viewport's colour bar on the refined set while it is scalar-coloured."""
        self._scalar_bar = bool(shown)
        if self.viewport.has_cloud(self.fine_key):
            scalar = self._colouring.kind != "classes"
            self.viewport.set_scalar_bar(self.fine_key if shown and scalar else None)

    def set_hidden_classes(self, hidden) -> None:
        """Leave out the classes ``hidden`` of the class colouring (no-op otherwise)."""
        c = self._colouring
        if c.kind == "classes":
            self.set_class_colours(c.field, c.lookup, hidden=hidden)

    def set_source(self, source) -> None:
        """Read from ``source`` from now on: the same nodes (a derived store's fields over
        the same points). What is drawn stays; the next colouring reads the new fields."""
        if len(source.nodes) != len(self.source.nodes) or not np.array_equal(
            source.nodes.count, self.source.nodes.count
        ):
            raise ValueError(f"{source.name} does not have the nodes of {self.source.name}.")
        self._cancel_job()
        old, self.source = self.source, source
        self.cache = NodeCache(source, self.cache.budget_bytes)
        self._clims.clear()
        # The old source may be mid-read on the worker: close it there, after.
        self._last = self._executor.submit(_close_quietly, old)

    # worker ---------------------------------------------------------------------------
    def _cancel_job(self) -> None:
        self._generation += 1
        self._cancel.set()
        self._cancel = threading.Event()

    def _submit(self, planned: list[PlannedSet]) -> None:
        if self._closed:
            return
        self._cancel_job()
        colouring = self._colouring
        clim_selection = None
        needs_clim = colouring.kind != "classes" and colouring.clim is None
        if needs_clim and colouring.field not in self._clims:
            clim_selection = select_nodes(
                self.source.nodes, None, min(CLIM_SAMPLE, self.moving_budget)
            )
        job = _Job(
            generation=self._generation,
            cancel=self._cancel,
            planned=tuple(planned),
            colouring=colouring,
            clim=colouring.clim or self._clims.get(colouring.field),
            clim_selection=clim_selection,
            offset=self.offset,
            cache=self.cache,
            emit=self._relay.ready.emit,
        )
        self._busy = True
        self._last = self._executor.submit(_run_job, job)

    def _on_prepared(self, result: Prepared) -> None:
        if self._closed or self.viewport.is_closed or result.generation != self._generation:
            return
        if result.error is not None:
            self._busy = False
            self.failed.emit(result.error)
            self.settled.emit()
            return
        if result.key:
            self._apply(result)
        if result.last:
            self._busy = False
            if self._needs_refine:
                self._emit_drawn()
                self.refine()
                return
            self._show_fine_at_rest()
            self._emit_drawn()
            self.settled.emit()

    def _show_fine_at_rest(self) -> None:
        # A refinement that found the fine set already drawn sends nothing for it:
        # it is still hidden from the drag before, so show it now.
        viewport = self.viewport
        if self.visible and not viewport.is_interacting and viewport.has_cloud(self.fine_key):
            viewport.set_visible(self.fine_key, True)
            viewport.set_visible(self.coarse_key, False)

    def _apply(self, result: Prepared) -> None:
        colouring = self._colouring
        if result.clim is not None and colouring.kind != "classes" and colouring.clim is None:
            self._clims.setdefault(colouring.field, result.clim)
        clim = colouring.clim or self._clims.get(colouring.field)
        viewport = self.viewport
        key = result.key
        moving = viewport.is_interacting
        fine_shown = viewport.is_visible(self.fine_key)
        if key == self.coarse_key:
            # A new coarse set takes over the screen only when no refined set is shown.
            visible = self.visible and (moving or not fine_shown)
        else:
            visible = self.visible and not moving
        title = "" if colouring.kind == "classes" else colouring.title
        if result.mesh is not None:
            reset = self._reset_camera and key == self.coarse_key
            viewport.show_prepared(
                key,
                result.mesh,
                scalar_title=title,
                cmap=colouring.cmap,
                clim=clim,
                visible=visible,
                reset_camera=reset,
            )
            if reset:
                self._reset_camera = False
                viewport.render_now()  # the first picture, framed, at once
        elif result.scalars is not None or result.rgb is not None:
            viewport.set_scalars(
                key,
                scalars=result.scalars,
                rgb=result.rgb,
                cmap=colouring.cmap,
                clim=clim,
                title=title,
            )
        self._shown[key] = result.drawn
        if key == self.fine_key and self._scalar_bar:
            scalar = result.scalars is not None or (
                result.mesh is not None and "values" in result.mesh.point_data
            )
            viewport.set_scalar_bar(self.fine_key if scalar else None)
        if key == self.fine_key and visible:
            viewport.set_visible(self.fine_key, True)
            viewport.set_visible(self.coarse_key, False)
        viewport.request_render()

    # camera ---------------------------------------------------------------------------
    def _on_interaction_started(self) -> None:
        if self._closed or not self.visible:
            return
        self._refine_timer.stop()
        if self.viewport.has_cloud(self.coarse_key):
            self.viewport.set_visible(self.coarse_key, True)
            self.viewport.set_visible(self.fine_key, False)
            self._emit_drawn()

    def _on_interaction_ended(self) -> None:
        if not self._closed and self.visible:
            self._refine_timer.start()

    def set_visible(self, visible: bool) -> None:
        self.visible = bool(visible)
        moving = self.viewport.is_interacting
        fine = self.viewport.has_cloud(self.fine_key)
        self.viewport.set_visible(self.coarse_key, self.visible and (moving or not fine))
        self.viewport.set_visible(self.fine_key, self.visible and not moving)
        self._emit_drawn()

    def set_budgets(self, moving: int, still: int) -> None:
        """Points drawn while moving / at rest (upper limits when adaptive), then refine."""
        self._limits = (int(moving), int(still))
        self.moving_budget, self.still_budget = self._limits
        self._adapted = False
        self.refine()

    def _on_rendered(self) -> None:
        frame = getattr(self.viewport, "last_frame", None)
        if frame is not None and not self._closed:
            self._cost.observe(*frame)

    def _adapt_budgets(self) -> None:
        """Budgets for the renderer's measured speed (adaptive views only)."""
        if not self.adaptive or self._cost.model() is None:
            return
        moving_limit, still_limit = self._limits
        previous = (self.moving_budget, self.still_budget) if self._adapted else (None, None)
        moving = self._cost.budget(MOVING_FRAME_S, high=moving_limit, previous=previous[0])
        still = self._cost.budget(STILL_FRAME_S, high=still_limit, previous=previous[1])
        # The refined picture never has fewer points than the one shown while moving.
        self.moving_budget, self.still_budget = moving, min(max(still, moving), still_limit)
        self._adapted = True

    def set_cache_budget(self, n_bytes: int) -> None:
        """Memory the node cache may keep (bytes); evicts on the next read."""
        self.cache.budget_bytes = int(n_bytes)

    # reading back ---------------------------------------------------------------------
    def n_drawn(self) -> int:
        """Points of the set on screen now (0 when hidden)."""
        return sum(
            self.viewport.n_points_shown(key)
            for key in (self.coarse_key, self.fine_key)
            if self.viewport.is_visible(key)
        )

    def _emit_drawn(self) -> None:
        self.drawn.emit(self.n_drawn(), self.n_points)

    def close(self) -> None:
        """Take both sets out of the view, drop any running read; safe to call twice.

        The worker's current read ends at its next cancel check; the source is closed
        on the worker after it, and its result is never applied.
        """
        if self._closed:
            return
        self._closed = True
        self._refine_timer.stop()
        self._cancel_job()
        connected = [
            (self.viewport.interaction_started, self._on_interaction_started),
            (self.viewport.interaction_ended, self._on_interaction_ended),
        ]
        if self.adaptive:
            connected.append((self.viewport.rendered, self._on_rendered))
        for signal, slot in connected:
            with contextlib.suppress(RuntimeError, TypeError):
                signal.disconnect(slot)
        with contextlib.suppress(RuntimeError):
            self._last = self._executor.submit(_close_quietly, self.source)
        self._executor.shutdown(wait=False, cancel_futures=False)
        if not self.viewport.is_closed:
            self.viewport.remove(self.coarse_key)
            self.viewport.remove(self.fine_key)

    def wait(self, seconds: float = 30.0) -> bool:
        """Block until the worker's last task ended (shutdown, tests); True when it did.

        The worker's results still arrive by queued signals: this only waits for I/O.
        """
        if self._last is None:
            return True
        done, _ = wait_futures([self._last], timeout=seconds)
        return bool(done)


# ------------------------------------------------------------------------------------
# the worker side: plain functions over snapshots, no Qt object but the relay's emit
# ------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Job:
    generation: int
    cancel: threading.Event
    planned: tuple[PlannedSet, ...]
    colouring: Colouring
    clim: tuple[float, float] | None
    clim_selection: NodeSelection | None
    offset: np.ndarray | None
    cache: NodeCache
    emit: object


def _close_quietly(source) -> None:
    with contextlib.suppress(Exception):
        source.close()


def _run_job(job: _Job) -> None:
    def emit(result: Prepared) -> None:
        if job.cancel.is_set():
            return
        with contextlib.suppress(RuntimeError):  # the view's relay was deleted
            job.emit(result)

    try:
        clim = job.clim
        if job.clim_selection is not None:
            clim = _sample_clim(job)
        for plan in job.planned:
            if job.cancel.is_set():
                return
            result = _prepare(job, plan, clim)
            if result is not None:
                emit(result)
        emit(Prepared(job.generation, last=True))
    except OperationCancelled:
        return
    except BuildScanError as error:
        emit(Prepared(job.generation, error=str(error), last=True))
    except Exception as error:  # noqa: BLE001 - a worker must report, never die silently
        emit(
            Prepared(
                job.generation,
                error=f"The view could not draw {job.cache.source.name}: "
                f"{type(error).__name__}: {error}",
                last=True,
            )
        )


def _sample_clim(job: _Job) -> tuple[float, float]:
    colouring = job.colouring
    parts = job.cache.fetch(job.clim_selection, colouring.fields, cancel=job.cancel.is_set)
    data = merge(parts, colouring.fields)
    if colouring.field is None:
        return robust_clim(data.points[:, 2])
    values = data.fields[colouring.field]
    values = values if values.ndim == 1 else values[:, 0]
    return robust_clim(np.abs(values) if colouring.absolute else values)


def _prepare(job: _Job, plan: PlannedSet, clim) -> Prepared | None:
    colouring, drawn = job.colouring, plan.drawn
    requests = tuple(plan.selection.requests)
    same_points = drawn.requests == requests and drawn.geometry == colouring.geometry
    if same_points and drawn.colour_version == colouring.version:
        return None
    parts = job.cache.fetch(plan.selection, colouring.fields, cancel=job.cancel.is_set)
    data = merge(parts, colouring.fields)
    points, values = data.points, data.fields.get(colouring.field)
    if colouring.kind == "classes" and colouring.hidden:
        keep = ~np.isin(values, np.fromiter(colouring.hidden, dtype=np.int64))
        points, values = points[keep], values[keep]
    scalars, rgb = _colours(colouring, points, values)
    new = DrawnSet(requests, colouring.version, colouring.geometry, len(points))
    if same_points:
        return Prepared(job.generation, plan.key, new, scalars=scalars, rgb=rgb, clim=clim)
    if job.offset is not None:
        points = points + job.offset
    mesh = cloud_polydata(points, rgb=rgb, scalars=scalars)
    return Prepared(job.generation, plan.key, new, mesh=mesh, clim=clim)


def _colours(colouring: Colouring, points: np.ndarray, values) -> tuple:
    """(scalars, rgb) of the points under ``colouring``; one of them is None."""
    if colouring.kind == "classes":
        codes = np.clip(np.asarray(values, dtype=np.int64), 0, len(colouring.lookup) - 1)
        return None, colouring.lookup[codes]
    if colouring.kind == "field":
        values = np.asarray(values)
        if values.ndim == 2 and values.shape[1] == 3:
            return None, rgb8(values)
        scalars = np.asarray(values, dtype=np.float32).reshape(len(points))
        return (np.abs(scalars) if colouring.absolute else scalars), None
    return np.ascontiguousarray(points[:, 2], dtype=np.float32), None

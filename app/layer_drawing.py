"""How each layer is drawn: one mapping from a layer's colouring to the viewport's call.

:class:`LayerDrawing` redraws a layer when the session says it changed, keeps the
drawn subset of big layers, and hides a layer while a tool draws over it (the live
preview, the registration overlay). Methods run on the GUI thread.

A layer of millions of points must not freeze the window while it is drawn: its
mesh (the drawn subset gathered, class colours looked up, the VTK arrays and vertex
cells made) is built on a worker and only handed to the viewport on the GUI thread
(:meth:`widgets.viewport.Viewport.show_prepared`). A new colouring of the same
points (colour by a field, new class colours, moved risk thresholds) swaps the
colour array of the mesh already drawn (:meth:`~widgets.viewport.Viewport.set_scalars`):
nothing is rebuilt.
"""

from __future__ import annotations

import itertools
import logging

import numpy as np
from PySide6.QtCore import QObject, Signal

from app.state import DISTANCE_FIELD, Layer, SessionState
from app.workers import Worker, WorkerPool
from processing.cloud import INTENSITY, RGB
from processing.fields import CHANGE_FIELD
from widgets.cloud_mesh import cloud_polydata
from widgets.colouring import (
    CHANGE_MODE,
    CHANGE_SIGNIFICANT_MODE,
    DISTANCE_MODE,
    HEIGHT_MODE,
    RISK_BANDS_MODE,
    change_scalars,
    class_counts,
    class_rgb,
    rgb_to_uint8,
    robust_range,
    visible_class_mask,
)
from widgets.viewport import Viewport

LOG = logging.getLogger(__name__)

#: Layers drawing at least this many points get their mesh built on a worker. Below,
#: building it here costs under ~40 ms and the layer is on screen in the same turn.
PREPARE_ON_WORKER_POINTS = 1_000_000


def risk_band_rgb(distance: np.ndarray, caution: float, danger: float) -> np.ndarray:
    """Band colours of ``distance`` at the given thresholds (recomputed live as they move)."""
    from processing.risk import BAND_COLOURS, RiskThresholds, classify_bands

    bands = classify_bands(distance, RiskThresholds(caution=caution, danger=danger))
    lut = np.array([BAND_COLOURS[code] for code in sorted(BAND_COLOURS)], dtype=np.uint8)
    return lut[np.asarray(bands, dtype=np.intp)]


def sampled_range(values: np.ndarray) -> tuple[float, float]:
    """:func:`robust_range` of a strided sample of ``values`` (at most ~200k of them).

    The same figures as the whole array gives, without scanning millions of values
    on the GUI thread.
    """
    step = max(len(values) // 200_000, 1)
    return robust_range(np.asarray(values)[::step])


def prepare_colours(visual: dict, *, progress=None, cancel=None) -> dict:
    """:meth:`widgets.viewport.Viewport.set_scalars` arguments of a colouring (any thread).

    ``visual``: :meth:`LayerDrawing._visual`'s colouring of a layer's drawn subset;
    class labels are looked up (hidden classes left out, as the mesh leaves them out).
    """
    if "labels" in visual:
        labels = np.asarray(visual["labels"])
        mask = visible_class_mask(labels, visual["hidden"])
        return {"rgb": class_rgb(labels if mask is None else labels[mask], visual["colours"])}
    if "rgb" in visual:
        return {"rgb": np.ascontiguousarray(visual["rgb"], dtype=np.uint8)}
    return {
        "scalars": np.ascontiguousarray(visual["scalars"], dtype=np.float32),
        "cmap": visual.get("cmap"),
        "clim": visual.get("clim"),
        "title": visual.get("scalar_title", ""),
    }


def prepare_layer_mesh(
    points: np.ndarray,
    index: np.ndarray | None,
    visual: dict,
    *,
    progress=None,
    cancel=None,
):
    """The drawn subset of a layer and its mesh, built off the GUI thread.

    ``points``: the layer's (N, 3) points; ``index``: its drawn subset (None: all);
    ``visual``: :meth:`LayerDrawing._visual`'s colouring of that subset. Returns
    ``(drawn points, mesh)`` where hidden classes are left out of the mesh only.
    """
    drawn = points if index is None else np.ascontiguousarray(points[index])
    kept = drawn
    if "labels" in visual:
        labels = np.asarray(visual["labels"])
        mask = visible_class_mask(labels, visual["hidden"])
        if mask is not None:
            kept, labels = drawn[mask], labels[mask]
        return drawn, cloud_polydata(kept, rgb=class_rgb(labels, visual["colours"]))
    return drawn, cloud_polydata(kept, rgb=visual.get("rgb"), scalars=visual.get("scalars"))


def _same(drawn: tuple | None, wanted: tuple) -> bool:
    """Whether two geometries (:meth:`LayerDrawing._geometry_of`) are the same."""
    return (
        drawn is not None
        and drawn[0] is wanted[0]
        and drawn[1] is wanted[1]
        and drawn[2] == wanted[2]
    )


class LayerDrawing(QObject):
    """Draws the session's layers in the viewport. ``drawn`` fires after any redraw."""

    drawn = Signal()

    def __init__(self, state: SessionState, viewport: Viewport, parent: QObject | None = None):
        super().__init__(parent)
        self.state = state
        self.viewport = viewport
        self.closed = False
        self._display_cache: dict[int, tuple[int, np.ndarray]] = {}
        self._covered: dict[str, int] = {}
        # What each drawn mesh was built from (points, subset, hidden classes): while it
        # stays the same, a new colouring only swaps the mesh's colour array.
        self._geometry: dict[int, tuple] = {}
        # Meshes being built on a worker: layer id -> (job number, geometry); a newer
        # draw of the same geometry only marks the layer to be recoloured on arrival.
        self._pending: dict[int, tuple[int, tuple]] = {}
        self._recolour_on_arrival: set[int] = set()
        self._recolouring: dict[int, int] = {}  # layer id -> job number of its newest colours
        self._jobs = itertools.count(1)
        self._workers = WorkerPool(self)
        # The change layers are redrawn when this changes, not on every monitoring edit.
        self._colour_limit = state.params("monitoring").colour_limit
        state.layer_added.connect(self.draw)
        state.layer_removed.connect(self._on_layer_removed)
        state.layer_changed.connect(self.draw)
        state.colouring_changed.connect(self.draw)
        state.layer_visibility_changed.connect(self._on_visibility_changed)
        state.current_layer_changed.connect(lambda _id: self._after_change())
        state.class_colours_changed.connect(self._on_classes_changed)
        state.class_visibility_changed.connect(self._on_classes_changed)
        state.parameters_changed.connect(self._on_parameters_changed)

    # what is drawn --------------------------------------------------------------------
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

    def display_field(self, layer_id: int, name: str) -> np.ndarray:
        layer = self.state.layer(layer_id)
        values = layer.cloud.fields[name]
        return values if layer.display_index is None else values[layer.display_index]

    def is_covered(self, layer_id: int) -> bool:
        return layer_id in self._covered.values()

    def cover(self, owner: str, layer_id: int | None) -> None:
        """``owner`` draws over ``layer_id`` (None: over nothing any more)."""
        if layer_id is None:
            self._covered.pop(owner, None)
        else:
            self._covered[owner] = layer_id
        for layer in self.state.layers:
            self.viewport.set_visible(layer.id, layer.visible and not self.is_covered(layer.id))
        self.update_scalar_bar()

    # drawing --------------------------------------------------------------------------
    def draw(self, layer_id: int) -> None:
        if self.closed or not self.state.has_layer(layer_id):
            return
        layer = self.state.layer(layer_id)
        visible = layer.visible and not self.is_covered(layer_id)
        visual = self._visual(layer)
        geometry = self._geometry_of(layer, visual)
        pending = self._pending.get(layer_id)
        if pending is not None and _same(pending[1], geometry):
            self._recolour_on_arrival.add(layer_id)
            return
        if _same(self._geometry.get(layer_id), geometry) and self.viewport.has_cloud(layer_id):
            self._pending.pop(layer_id, None)
            self.viewport.set_visible(layer_id, visible)
            if layer.n_displayed >= PREPARE_ON_WORKER_POINTS:
                self._recolour_on_worker(layer, visual, geometry)
                return
            self._recolouring.pop(layer_id, None)
            self.viewport.set_scalars(layer_id, **prepare_colours(visual))
        elif layer.n_displayed >= PREPARE_ON_WORKER_POINTS:
            self._prepare(layer, visual, geometry)
            return
        else:
            self._pending.pop(layer_id, None)
            self._recolouring.pop(layer_id, None)
            points = self.display_points(layer_id)
            if "labels" in visual:
                self.viewport.show_classes(layer_id, points, visible=visible, **visual)
            else:
                self.viewport.show_cloud(layer_id, points, visible=visible, **visual)
            self._geometry[layer_id] = geometry
        self.update_scalar_bar()
        self.drawn.emit()

    def is_pending(self, layer_id: int) -> bool:
        """Whether the mesh of ``layer_id`` is still being built on a worker."""
        return layer_id in self._pending

    def _geometry_of(self, layer: Layer, visual: dict) -> tuple:
        """What the mesh is made of: the points and subset arrays (held, compared by
        identity, so a freed array's id cannot be mistaken for them) and hidden classes."""
        hidden = frozenset(visual.get("hidden", ())) if "labels" in visual else frozenset()
        return (layer.cloud.points, layer.display_index, hidden)

    def _recolour_on_worker(self, layer: Layer, visual: dict, geometry: tuple) -> None:
        """New colours for the mesh already drawn, looked up on a worker, swapped in here."""
        job = next(self._jobs)
        self._recolouring[layer.id] = job
        worker = Worker(
            prepare_colours, visual, name=f"Colouring {layer.name}", pass_progress=False
        )
        worker.signals.returned.connect(
            lambda colours, lid=layer.id, j=job, g=geometry: self._on_recoloured(lid, j, g, colours)
        )
        self._workers.start(worker, track=False)

    def _on_recoloured(self, layer_id: int, job: int, geometry: tuple, colours: dict) -> None:
        if self.closed or self._recolouring.get(layer_id) != job:
            return  # a newer colouring is on its way, or the layer went
        del self._recolouring[layer_id]
        if not _same(self._geometry.get(layer_id), geometry) or not self.viewport.has_cloud(
            layer_id
        ):
            return  # the mesh was replaced meanwhile; its own draw coloured it
        self.viewport.set_scalars(layer_id, **colours)
        self.update_scalar_bar()
        self.drawn.emit()

    def _prepare(self, layer: Layer, visual: dict, geometry: tuple) -> None:
        """Build the layer's mesh on a worker; show it when it is done (if still wanted)."""
        job = next(self._jobs)
        self._pending[layer.id] = (job, geometry)
        self._recolour_on_arrival.discard(layer.id)
        self._recolouring.pop(layer.id, None)
        worker = Worker(
            prepare_layer_mesh,
            layer.cloud.points,
            layer.display_index,
            visual,
            name=f"Drawing {layer.name}",
            pass_progress=False,
        )
        worker.signals.returned.connect(
            lambda result, lid=layer.id, j=job, v=visual: self._on_prepared(lid, j, v, result)
        )
        worker.signals.errored.connect(lambda _error, lid=layer.id, j=job: self._on_failed(lid, j))
        self._workers.start(worker, track=False)

    def _on_prepared(self, layer_id: int, job: int, visual: dict, result) -> None:
        pending = self._pending.get(layer_id)
        if self.closed or pending is None or pending[0] != job:
            return  # superseded, removed or closed meanwhile
        del self._pending[layer_id]
        if not self.state.has_layer(layer_id) or self.viewport.is_closed:
            return
        layer = self.state.layer(layer_id)
        drawn, mesh = result
        self._display_cache[layer_id] = (id(layer.cloud.points), drawn)
        extra = {k: visual[k] for k in ("scalar_title", "cmap", "clim") if k in visual}
        self.viewport.show_prepared(
            layer_id,
            mesh,
            visible=layer.visible and not self.is_covered(layer_id),
            reset_camera=None,
            **extra,
        )
        self._geometry[layer_id] = pending[1]
        if layer_id in self._recolour_on_arrival:
            self._recolour_on_arrival.discard(layer_id)
            self.draw(layer_id)
            return
        self.update_scalar_bar()
        self.drawn.emit()

    def _on_failed(self, layer_id: int, job: int) -> None:
        pending = self._pending.get(layer_id)
        if pending is not None and pending[0] == job:
            # Out of memory on the worker, most likely: the layer stays undrawn (logged).
            LOG.error("Drawing layer %s failed", layer_id)
            del self._pending[layer_id]
            self._geometry.pop(layer_id, None)
            self.viewport.remove(layer_id)
            self.drawn.emit()

    def close(self) -> None:
        """Stop drawing: meshes still being built are dropped when they arrive."""
        self.closed = True
        self._pending.clear()
        self._workers.cancel_all()

    def _visual(self, layer: Layer) -> dict:
        """The viewport's ``show_classes`` (with labels) or ``show_cloud`` arguments."""
        mode, cloud, lid = layer.colour_by, layer.cloud, layer.id
        if mode in cloud.label_field_names():
            labels = np.asarray(self.display_field(lid, mode))
            codes = class_counts(labels) if len(labels) else {}
            colours = self.state.class_colours(mode, codes.keys())
            return {"labels": labels, "colours": colours, "hidden": self.state.hidden_classes(mode)}
        if mode == RISK_BANDS_MODE and DISTANCE_FIELD in cloud.fields:
            caution, danger = self.state.risk_thresholds()
            distance = self.display_field(lid, DISTANCE_FIELD)
            return {"rgb": risk_band_rgb(distance, caution, danger)}
        if mode == DISTANCE_MODE and DISTANCE_FIELD in cloud.fields:
            distance = np.asarray(self.display_field(lid, DISTANCE_FIELD), np.float64)
            signed = bool(np.nanmin(distance, initial=0.0) < 0.0)
            # inf (beyond a cloud reference's search radius) is drawn as "no value" grey.
            distance = np.where(np.isfinite(distance), distance, np.nan)
            _, danger = self.state.risk_thresholds()
            top = max(robust_range(np.abs(distance))[1], 1.5 * danger)
            return {
                "scalars": distance if signed else np.abs(distance),
                "scalar_title": "Signed dist. (m)" if signed else "Distance (m)",
                "cmap": str(self.state.parameters("risk").get("cmap", "viridis")),
                "clim": (-top, top) if signed else (0.0, top),
            }
        if mode in (CHANGE_MODE, CHANGE_SIGNIFICANT_MODE) and CHANGE_FIELD in cloud.fields:
            limit = self.state.params("monitoring").colour_limit
            significant_only = mode == CHANGE_SIGNIFICANT_MODE
            return change_scalars(cloud, layer.display_index, significant_only, limit)
        if mode == RGB and RGB in cloud.fields:
            return {"rgb": rgb_to_uint8(self.display_field(lid, RGB))}
        if mode == HEIGHT_MODE or mode not in cloud.fields:
            # One column of the drawn subset: the whole subset is gathered on the worker.
            heights = cloud.points[:, 2]
            scalars = heights if layer.display_index is None else heights[layer.display_index]
            title = "Height z (m)"
        else:
            scalars = np.asarray(self.display_field(lid, mode))
            if scalars.dtype.kind not in "fiu":
                scalars = scalars.astype(np.float64)
            title = "Intensity" if mode == INTENSITY else mode
        return {
            "scalars": scalars,
            "scalar_title": title,
            "cmap": "viridis" if mode == HEIGHT_MODE else "cividis",
            "clim": sampled_range(scalars),
        }

    def update_scalar_bar(self) -> None:
        current = self.state.current_id
        if self.is_covered(current) or not self.viewport.has_cloud(current):
            self.viewport.set_scalar_bar(None)
        else:
            self.viewport.set_scalar_bar(current)

    # state changes --------------------------------------------------------------------
    def _after_change(self) -> None:
        if not self.closed:
            self.update_scalar_bar()
            self.drawn.emit()

    def _on_layer_removed(self, layer_id: int) -> None:
        self._display_cache.pop(layer_id, None)
        self._geometry.pop(layer_id, None)
        self._pending.pop(layer_id, None)
        self._recolouring.pop(layer_id, None)
        self._covered = {k: v for k, v in self._covered.items() if v != layer_id}
        self.viewport.remove(layer_id)
        self._after_change()

    def _on_visibility_changed(self, layer_id: int, visible: bool) -> None:
        self.viewport.set_visible(layer_id, visible and not self.is_covered(layer_id))
        self._after_change()

    def _on_classes_changed(self, field_name: str) -> None:
        for layer in self.state.layers:
            if layer.colour_by == field_name:
                self.draw(layer.id)

    def _on_parameters_changed(self, section: str) -> None:
        if section == "risk":
            # Thresholds recolour the bands live; the distances are not recomputed.
            for layer in self.state.layers:
                if layer.colour_by in (RISK_BANDS_MODE, DISTANCE_MODE):
                    self.draw(layer.id)
        limit = self.state.params("monitoring").colour_limit
        if section == "monitoring" and limit != self._colour_limit:
            # The colour limit (or auto) rescales the change map and its colour bar.
            self._colour_limit = limit
            for layer in self.state.layers:
                if layer.colour_by in (CHANGE_MODE, CHANGE_SIGNIFICANT_MODE):
                    self.draw(layer.id)

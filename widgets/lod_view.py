"""A level-of-detail view of a huge cloud in the viewport: coarse while moving, refined at rest.

Two point sets of one :class:`processing.lod.LevelOfDetail` are kept as two
viewport clouds: the coarse one (at most the moving budget, ~2M points) is
shown from the moment a drag or wheel zoom starts, so every interactive frame
draws at most that many points; when the camera rests, both sets are chosen
again for the new view (finer near the camera, nothing outside the frustum)
and the refined one is shown. Swapping is a visibility toggle, so it costs no
upload at the start of a drag.
"""

from __future__ import annotations

import contextlib

import numpy as np
from PySide6.QtCore import QObject, QTimer, Signal

from processing.lod import MOVING_BUDGET, STILL_BUDGET, LevelOfDetail, LodCamera, LodSelection

#: Wait this long after the camera rests before refining (ms): a quick second drag
#: then starts from the coarse set without paying for a refinement in between.
REFINE_DELAY_MS = 150


class LodView(QObject):
    """Draws ``lod`` under viewport keys ``"<key>/coarse"`` and ``"<key>/fine"``.

    ``values`` (N,) in the original point order colour the points (default: height z);
    ``offset`` moves the LOD's local frame into the viewport's (a different shift);
    ``drawn`` fires with (points drawn now, points in the cloud) after each change.
    Methods run on the GUI thread.
    """

    drawn = Signal(int, int)

    def __init__(
        self,
        viewport,
        lod: LevelOfDetail,
        key: str = "lod",
        *,
        moving_budget: int = MOVING_BUDGET,
        still_budget: int = STILL_BUDGET,
        offset: np.ndarray | None = None,
        parent: QObject | None = None,
    ) -> None:
        super().__init__(parent)
        self.viewport = viewport
        self.lod = lod
        self.key = key
        self.coarse_key = f"{key}/coarse"
        self.fine_key = f"{key}/fine"
        self.moving_budget = int(moving_budget)
        self.still_budget = int(still_budget)
        self.visible = True
        # Added to the LOD's coordinates when the session's frame has another shift.
        self.offset = (
            None if offset is None or not np.any(offset) else np.asarray(offset, np.float32)
        )
        self.coarse: LodSelection | None = None
        self.fine: LodSelection | None = None
        self._values: np.ndarray = lod.source[:, 2]
        self._rgb: np.ndarray | None = None
        self._title = "Height z (m)"
        self._cmap = "viridis"
        self._clim = self._robust_clim(self._values)
        self._closed = False
        self._refine_timer = QTimer(self)
        self._refine_timer.setSingleShot(True)
        self._refine_timer.setInterval(REFINE_DELAY_MS)
        self._refine_timer.timeout.connect(self.refine)
        viewport.interaction_started.connect(self._on_interaction_started)
        viewport.interaction_ended.connect(self._on_interaction_ended)

    # colouring ------------------------------------------------------------------------
    def _robust_clim(self, values: np.ndarray) -> tuple[float, float]:
        # The coarse levels are a fair spatial sample: 1-99 % of them fixes one colour
        # range for every selection, so refining never shifts the colours.
        sample = self.lod.select(min(200_000, len(self.lod))).take(values)
        sample = sample[np.isfinite(sample)]
        if not len(sample):
            return 0.0, 1.0
        lo, hi = (float(v) for v in np.percentile(sample, [1.0, 99.0]))
        return (lo, hi) if hi > lo else (lo, lo + 1.0)

    def set_values(
        self,
        values: np.ndarray | None,
        *,
        title: str = "",
        cmap: str = "viridis",
        clim: tuple[float, float] | None = None,
    ) -> None:
        """Colour by ``values`` (original point order; None: height) and redraw."""
        if values is None:
            values, title = self.lod.source[:, 2], "Height z (m)"
        values = np.asarray(values)
        if len(values) != len(self.lod):
            raise ValueError(
                f"The view's colours need {len(self.lod):,} values, got {len(values):,}."
            )
        self._values = values
        self._rgb = None
        self._title = title
        self._cmap = cmap
        self._clim = clim if clim is not None else self._robust_clim(values)
        self._draw(self.coarse_key, self.coarse, visible=False)
        self._draw(self.fine_key, self.fine, visible=self.visible)
        self._emit_drawn()

    def set_colours(self, rgb: np.ndarray) -> None:
        """Colour by (N, 3) uint8 ``rgb`` in the original point order (class colours) and redraw."""
        rgb = np.asarray(rgb, dtype=np.uint8)
        if rgb.shape != (len(self.lod), 3):
            raise ValueError(f"The view's colours need ({len(self.lod):,}, 3), got {rgb.shape}.")
        self._rgb = rgb
        self._draw(self.coarse_key, self.coarse, visible=False)
        self._draw(self.fine_key, self.fine, visible=self.visible)
        self._emit_drawn()

    # drawing --------------------------------------------------------------------------
    def camera(self) -> LodCamera:
        view = self.viewport.camera_view()
        position, planes = view["position"], view["planes"]
        if self.offset is not None:
            # Into the LOD's own frame: the plane offsets move with the points.
            position = position - self.offset
            planes = planes.copy()
            planes[:, 3] += planes[:, :3] @ self.offset
        return LodCamera(position, planes, view["pixel_angle"])

    def show(self, *, reset_camera: bool = False) -> None:
        """First picture: a uniform coarse set (framed if asked), then the refined view."""
        self.coarse = self.lod.select(self.moving_budget)
        self._draw(self.coarse_key, self.coarse, visible=self.visible)
        if reset_camera:
            self.viewport.reset_camera(render=False)
        self.viewport.render_now()
        self._emit_drawn()
        self.refine()

    def refine(self) -> None:
        """Choose both sets for the current camera; show the refined one."""
        if self._closed or self.viewport.is_closed:
            return
        self._refine_timer.stop()
        camera = self.camera()
        self.coarse = self.lod.select(self.moving_budget, camera)
        fine = self.lod.select(self.still_budget, camera)
        self.fine = fine
        # The coarse set is drawn (hidden) now, so a drag can start with a visibility toggle.
        self._draw(self.coarse_key, self.coarse, visible=False)
        self._draw(self.fine_key, fine, visible=self.visible)
        self.viewport.request_render()
        self._emit_drawn()

    def _draw(self, key: str, selection: LodSelection | None, *, visible: bool) -> None:
        if selection is None or self.viewport.is_closed:
            return
        points = selection.points()
        if self.offset is not None:
            points += self.offset
        if self._rgb is not None:
            self.viewport.show_cloud(
                key, points, rgb=selection.take(self._rgb), visible=visible, reset_camera=False
            )
            return
        self.viewport.show_cloud(
            key,
            points,
            scalars=selection.take(self._values),
            scalar_title=self._title,
            cmap=self._cmap,
            clim=self._clim,
            visible=visible,
            reset_camera=False,
        )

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
        self.viewport.set_visible(self.coarse_key, self.visible and moving)
        self.viewport.set_visible(self.fine_key, self.visible and not moving)
        self._emit_drawn()

    def set_budgets(self, moving: int, still: int) -> None:
        self.moving_budget, self.still_budget = int(moving), int(still)
        self.refine()

    # reading back ---------------------------------------------------------------------
    def n_drawn(self) -> int:
        """Points of the set on screen now (0 when hidden)."""
        return sum(
            self.viewport.n_points_shown(key)
            for key in (self.coarse_key, self.fine_key)
            if self.viewport.is_visible(key)
        )

    def _emit_drawn(self) -> None:
        self.drawn.emit(self.n_drawn(), len(self.lod))

    def close(self) -> None:
        """Take both sets out of the view; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._refine_timer.stop()
        for signal, slot in (
            (self.viewport.interaction_started, self._on_interaction_started),
            (self.viewport.interaction_ended, self._on_interaction_ended),
        ):
            with contextlib.suppress(RuntimeError, TypeError):
                signal.disconnect(slot)
        if not self.viewport.is_closed:
            self.viewport.remove(self.coarse_key)
            self.viewport.remove(self.fine_key)

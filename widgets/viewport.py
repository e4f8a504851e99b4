"""The 3-D view: the only code in BuildScan that talks to pyvista.

On a real display the view is a pyvistaqt ``QtInteractor``. Where no OpenGL
window can be made current (the ``offscreen``/``minimal`` Qt platforms, or an
interactor that fails to start) it falls back to an off-screen
``pyvista.Plotter`` rendered to an image in a ``QLabel``, with mouse orbit and
zoom; the public API is the same either way.
"""

from __future__ import annotations

import contextlib
import logging
import time
from pathlib import Path

import numpy as np
from PySide6.QtCore import QPoint, QSize, Qt, QTimer, Signal
from PySide6.QtGui import QGuiApplication, QImage, QPixmap
from PySide6.QtWidgets import QLabel, QSizePolicy, QVBoxLayout, QWidget

from widgets.area_selection import AreaSelector, points_in_screen_rect
from widgets.cloud_mesh import RGB_ARRAY, VALUES_ARRAY, cloud_polydata, colour_mode
from widgets.colouring import class_rgb, visible_class_mask

LOG = logging.getLogger(__name__)

OFFSCREEN_PLATFORMS = {"offscreen", "minimal"}
BACKGROUND_BOTTOM = "#1f2329"
BACKGROUND_TOP = "#4a5260"
PREVIEW_KEY = "preview"
#: Colour of clouds drawn without colours (RGB 0..1) and of points without a value.
PLAIN_COLOUR = (0xD9 / 255.0, 0xD9 / 255.0, 0xD9 / 255.0)
NAN_COLOUR = "#808080"
#: Key of the point subset drawn on top of everything by :meth:`Viewport.highlight`.
HIGHLIGHT_KEY = "highlight"
HIGHLIGHT_COLOUR = (255, 40, 220)
#: Camera flights are this long and this smooth (a quarter second reads as a move, not a jump).
#: Smallest point (pixels) drawn while eye-dome lighting is on.
EYE_DOME_MIN_POINT_SIZE = 4.0
FLY_DURATION_MS = 250
FLY_STEPS = 10
#: Named views of :meth:`Viewport.view_screenshots` (direction from the target to the camera, up).
VIEW_DIRECTIONS = {
    "iso": ((1.0, -1.0, 0.8), (0.0, 0.0, 1.0)),
    "top": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
    "front": ((0.0, -1.0, 0.25), (0.0, 0.0, 1.0)),
    "side": ((1.0, 0.0, 0.25), (0.0, 0.0, 1.0)),
}
#: MSAA samples per pixel (0: off). Measured under Xvfb/llvmpipe at 1600x1000: a
#: frame of 50k points 63 -> 21 ms, of 1M points 580 -> 280 ms.
MULTI_SAMPLES = 0
#: A zoom by the mouse wheel counts as one interaction until the wheel rests this long (ms).
WHEEL_REST_MS = 250


def _matrix(vtk_matrix) -> np.ndarray:
    """A vtkMatrix4x4 as a (4, 4) numpy array."""
    return np.array([[vtk_matrix.GetElement(i, j) for j in range(4)] for i in range(4)])


def _value_range(values: np.ndarray) -> tuple[float, float]:
    """The finite range of ``values`` as a colour map's limits (0..1 when there is none)."""
    values = np.asarray(values)
    mask = np.isfinite(values)
    finite = values if mask.all() else values[mask]
    if not len(finite):
        return 0.0, 1.0
    lo, hi = float(finite.min()), float(finite.max())
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


def _render_window(plotter):
    window = getattr(plotter, "render_window", None)
    return window if window is not None else getattr(plotter, "ren_win", None)


class _ImageView(QLabel):
    """Shows off-screen renders and turns mouse drags into camera moves."""

    def __init__(self, viewport: Viewport) -> None:
        super().__init__(viewport)
        self._viewport = viewport
        self._last: QPoint | None = None
        self.setAlignment(Qt.AlignmentFlag.AlignCenter)
        self.setMinimumSize(64, 64)
        self.setSizePolicy(QSizePolicy.Policy.Ignored, QSizePolicy.Policy.Ignored)
        self.setStyleSheet(f"background: {BACKGROUND_BOTTOM};")

    def mousePressEvent(self, event) -> None:  # noqa: N802 - Qt override
        if self._viewport._area.press(event):
            return
        self._last = event.position().toPoint()
        self._viewport.begin_interaction()

    def mouseReleaseEvent(self, event) -> None:  # noqa: N802
        if self._viewport._area.release(event):
            return
        self._last = None
        self._viewport.end_interaction()

    def mouseMoveEvent(self, event) -> None:  # noqa: N802
        if self._viewport._area.move(event) or self._last is None:
            return
        pos = event.position().toPoint()
        dx, dy = pos.x() - self._last.x(), pos.y() - self._last.y()
        self._last = pos
        if event.buttons() & Qt.MouseButton.LeftButton:
            self._viewport.orbit(-0.4 * dx, 0.4 * dy)
        elif event.buttons() & (Qt.MouseButton.RightButton | Qt.MouseButton.MiddleButton):
            self._viewport.pan(dx, dy)

    def wheelEvent(self, event) -> None:  # noqa: N802
        steps = event.angleDelta().y() / 120.0
        self._viewport.wheel_interaction()
        self._viewport.zoom(1.15**steps)

    def resizeEvent(self, event) -> None:  # noqa: N802
        super().resizeEvent(event)
        self._viewport.request_render()


class Viewport(QWidget):
    """Point clouds keyed by layer id (or ``"preview"``), class colours, a colour bar.

    Methods run on the GUI thread. ``rendered`` fires after each completed render.
    """

    rendered = Signal()
    #: The user started / stopped moving the camera (mouse drag or wheel; both backends).
    #: A level-of-detail view swaps to its coarse point set in between (docs/tiling.md).
    interaction_started = Signal()
    interaction_ended = Signal()
    #: A rectangle drawn after :meth:`begin_area_selection`: (x0, y0, x1, y1) in
    #: device-independent pixels of the view, x0 < x1 and y0 < y1 (y down).
    area_selected = Signal(object)
    #: The area selection ended without a rectangle (Escape, a click, or cancelled).
    area_selection_cancelled = Signal()

    def __init__(self, parent: QWidget | None = None, *, off_screen: bool | None = None) -> None:
        super().__init__(parent)
        self.setObjectName("viewport")
        self._closed = False
        self.last_frame: tuple[int, float] | None = None  # (points, seconds) of the last render
        self._entries: dict[object, dict] = {}
        self._meshes: dict[object, dict] = {}
        self._overlay = None  # the renderer of on-top overlays, made when first needed
        self._fly_steps: list[tuple[np.ndarray, np.ndarray]] = []
        self._point_size = 2.0
        self._bar_key: object | None = None
        self._eye_dome = False
        self._legend: list[tuple[str, tuple[int, int, int]]] = []
        self._has_shown = False
        self._image_view: _ImageView | None = None
        self._interactor = None
        self._area = AreaSelector(self)
        self._area.selected.connect(self.area_selected)
        self._area.cancelled.connect(self.area_selection_cancelled)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        platform = QGuiApplication.platformName()
        if off_screen is None:
            off_screen = platform in OFFSCREEN_PLATFORMS
        self.plotter = None
        if not off_screen:
            try:
                from pyvistaqt import QtInteractor

                # No multisampling: software GL (Xvfb, VMs, remote desktops) spends
                # most of a frame resolving 4x MSAA, and single points gain little from it.
                interactor = QtInteractor(self, auto_update=False, multi_samples=MULTI_SAMPLES)
                # pyvistaqt's own drop handler would add dropped files as meshes:
                # drops must reach the main window's opener instead.
                interactor.setAcceptDrops(False)
                layout.addWidget(interactor)
                self._interactor = interactor
                self.plotter = interactor
                self.backend = "interactor"
            except Exception:  # noqa: BLE001 - any failure means: render off screen
                LOG.exception("QtInteractor failed; rendering off screen instead")
                self._interactor = None
                self.plotter = None
        if self.plotter is None:
            import pyvista

            # pyvista.Plotter already renders without multisampling.
            self.plotter = pyvista.Plotter(off_screen=True, window_size=(800, 600))
            self._image_view = _ImageView(self)
            layout.addWidget(self._image_view)
            self.backend = "offscreen"
        self._render_timer = QTimer(self)
        self._render_timer.setSingleShot(True)
        self._render_timer.setInterval(0)
        self._render_timer.timeout.connect(self.render_now)
        self._fly_timer = QTimer(self)
        self._fly_timer.setInterval(max(FLY_DURATION_MS // FLY_STEPS, 1))
        self._fly_timer.timeout.connect(self._fly_step)
        self._interacting = False
        # Wheel steps have no release: the interaction ends when the wheel rests this long.
        self._wheel_timer = QTimer(self)
        self._wheel_timer.setSingleShot(True)
        self._wheel_timer.setInterval(WHEEL_REST_MS)
        self._wheel_timer.timeout.connect(self.end_interaction)
        if self._interactor is not None:
            self._interactor.installEventFilter(self)
        self._style_scene()

    def _style_scene(self) -> None:
        plotter = self.plotter
        plotter.set_background(BACKGROUND_BOTTOM, top=BACKGROUND_TOP)
        with contextlib.suppress(Exception):
            plotter.add_axes(color="white", line_width=2, labels_off=False)

    def sizeHint(self) -> QSize:  # noqa: N802
        return QSize(900, 700)

    # state ------------------------------------------------------------------------
    @property
    def is_closed(self) -> bool:
        return self._closed

    def keys(self) -> list:
        return list(self._entries)

    def has_cloud(self, key) -> bool:
        return key in self._entries

    def n_points_shown(self, key) -> int:
        entry = self._entries.get(key)
        return 0 if entry is None else entry["n_points"]

    def is_visible(self, key) -> bool:
        entry = self._entries.get(key)
        return bool(entry and entry["visible"])

    # clouds -----------------------------------------------------------------------
    def show_cloud(
        self,
        key,
        points: np.ndarray,
        *,
        rgb: np.ndarray | None = None,
        scalars: np.ndarray | None = None,
        scalar_title: str = "",
        cmap: str = "viridis",
        clim: tuple[float, float] | None = None,
        visible: bool = True,
        point_size: float | None = None,
        reset_camera: bool | None = None,
    ) -> None:
        """Show (or replace) cloud ``key`` coloured by ``rgb`` (N, 3 uint8) or ``scalars`` (N,).

        With neither, points are drawn in light grey. ``reset_camera`` defaults to
        true for the first cloud ever shown. The mesh is built here, on the GUI
        thread; for millions of points build it on a worker with
        :func:`widgets.cloud_mesh.cloud_polydata` and call :meth:`show_prepared`.
        """
        if self._closed:
            return
        points = np.asarray(points)
        entry = self._entries.get(key)
        mode = "rgb" if rgb is not None else ("scalars" if scalars is not None else "plain")
        # Same points, same kind of colouring: update the colour array in place
        # (the live preview does this on every slider move).
        if (
            entry is not None
            and entry["points_ref"] is points
            and entry["mode"] == mode == "rgb"
            and entry["n_points"] == len(points)
        ):
            self.set_scalars(key, rgb=rgb)
            self.set_visible(key, visible)
            return
        mesh = cloud_polydata(points, rgb=rgb, scalars=scalars)
        self.show_prepared(
            key,
            mesh,
            scalar_title=scalar_title,
            cmap=cmap,
            clim=clim,
            visible=visible,
            reset_camera=reset_camera,
            point_size=point_size,
        )
        self._entries[key]["points_ref"] = points

    def show_prepared(
        self,
        key,
        mesh,
        *,
        scalar_title: str = "",
        cmap: str = "viridis",
        clim: tuple[float, float] | None = None,
        visible: bool = True,
        reset_camera: bool | None = False,
        point_size: float | None = None,
    ) -> None:
        """Show (or replace) cloud ``key`` from a mesh built by :func:`cloud_polydata`.

        The mesh's point array ``"rgb"`` (drawn as is) or ``"values"`` (through
        ``cmap`` over ``clim``, default the values' range) decides the colouring;
        with neither the points are light grey. Only an actor is made here: no
        array is copied or scanned (but for a missing ``clim``), so a mesh built on
        a worker costs the GUI thread a few milliseconds whatever its size; VTK
        uploads it to the GPU in the next render. ``reset_camera`` None: frame the
        view if this is the first cloud ever shown (as :meth:`show_cloud` does).
        """
        if self._closed:
            return
        if reset_camera is None:
            reset_camera = not self._has_shown and mesh.n_points > 0
        if key in self._entries:
            self._remove_actor(key)
        mode = colour_mode(mesh)
        actor = self._cloud_actor(mesh, point_size or self._drawn_point_size())
        self._entries[key] = {
            "actor": actor,
            "mesh": mesh,
            "mode": "plain",
            "lut": None,
            "clim": None,
            "points_ref": None,
            "n_points": int(mesh.n_points),
            "visible": bool(visible),
            "title": scalar_title,
            "fixed_size": point_size is not None,
        }
        self._colour_actor(key, mode, cmap=cmap, clim=clim)
        actor.SetVisibility(bool(visible))
        self.plotter.add_actor(actor, reset_camera=False, pickable=False, render=False)
        if self._bar_key == key:
            self.set_scalar_bar(key)
        if reset_camera:
            self._has_shown = True
            self.reset_camera(render=False)
        self.request_render()

    def set_scalars(
        self,
        key,
        *,
        scalars: np.ndarray | None = None,
        rgb: np.ndarray | None = None,
        cmap: str | None = None,
        clim: tuple[float, float] | None = None,
        title: str | None = None,
    ) -> None:
        """Recolour cloud ``key`` in place: no new mesh, no new actor, no geometry rebuilt.

        ``rgb`` ((N, 3) uint8) or ``scalars`` ((N,)) replace the colour array of the
        drawn points (N: :meth:`n_points_shown`); ``cmap``, ``clim`` and ``title``
        change the colour map, its range and the colour bar's title of a scalar
        colouring (``clim`` None with new ``scalars``: their range). Nothing happens
        for an unknown key.
        """
        entry = self._entries.get(key)
        if self._closed or entry is None:
            return
        mesh, n = entry["mesh"], entry["n_points"]
        mode = entry["mode"]
        if n == 0:
            rgb = scalars = None  # an empty cloud keeps no colour arrays
        if rgb is not None:
            colours = np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1, 3)
            if len(colours) != n:
                raise ValueError(f"Cloud {key!r} has {n:,} points, got {len(colours):,} colours.")
            mesh.point_data[RGB_ARRAY] = colours
            if VALUES_ARRAY in mesh.point_data:
                mesh.point_data.remove(VALUES_ARRAY)
            mode = "rgb"
        elif scalars is not None:
            values = np.ascontiguousarray(scalars, dtype=np.float32).reshape(-1)
            if len(values) != n:
                raise ValueError(f"Cloud {key!r} has {n:,} points, got {len(values):,} values.")
            mesh.point_data[VALUES_ARRAY] = values
            if RGB_ARRAY in mesh.point_data:
                mesh.point_data.remove(RGB_ARRAY)
            mode = "scalars"
            if clim is None:
                clim = _value_range(values)
        if title is not None:
            entry["title"] = title
        self._colour_actor(key, mode, cmap=cmap, clim=clim)
        mesh.Modified()
        if self._bar_key == key:
            self.set_scalar_bar(key)
        self.request_render()

    def _cloud_actor(self, mesh, point_size: float):
        """A pyvista actor drawing ``mesh`` as flat, unlit points (no array is touched)."""
        import pyvista

        mapper = pyvista.DataSetMapper()
        # VTK's own setter: pyvista's ``dataset`` property would scan the active
        # scalars for a default range (80 ms for 10M colours).
        mapper.SetInputData(mesh)
        mapper.SetScalarModeToUsePointFieldData()
        mapper.SetInterpolateScalarsBeforeMapping(True)
        actor = pyvista.Actor(mapper=mapper)
        prop = actor.GetProperty()
        prop.SetRepresentationToPoints()
        prop.SetPointSize(float(point_size))
        prop.SetRenderPointsAsSpheres(False)
        prop.SetLighting(False)
        actor.SetPickable(False)
        return actor

    def _colour_actor(self, key, mode: str, *, cmap: str | None, clim) -> None:
        """Point the actor of ``key`` at its colour array (``mode``), with its colour map."""
        import pyvista

        entry = self._entries[key]
        mapper = entry["actor"].mapper
        entry["mode"] = mode
        if mode == "rgb":
            mapper.SelectColorArray(RGB_ARRAY)
            mapper.SetColorModeToDirectScalars()
            mapper.ScalarVisibilityOn()
        elif mode == "scalars":
            lut = entry["lut"]
            if lut is None or (cmap is not None and cmap != entry["cmap"]):
                lut = pyvista.LookupTable(cmap=cmap or "viridis")
                lut.nan_color = NAN_COLOUR
                entry["lut"], entry["cmap"] = lut, cmap or "viridis"
                mapper.SetLookupTable(lut)
            if clim is None:
                clim = entry["clim"] or _value_range(entry["mesh"].point_data[VALUES_ARRAY])
            lo, hi = (float(v) for v in clim)
            entry["clim"] = (lo, hi)
            lut.SetTableRange(lo, hi)
            mapper.SetScalarRange(lo, hi)
            mapper.SetUseLookupTableScalarRange(False)
            mapper.SelectColorArray(VALUES_ARRAY)
            mapper.SetColorModeToMapScalars()
            mapper.ScalarVisibilityOn()
        else:
            mapper.ScalarVisibilityOff()
            entry["actor"].GetProperty().SetColor(*PLAIN_COLOUR)

    def show_classes(
        self,
        key,
        points: np.ndarray,
        labels: np.ndarray,
        colours: dict[int, tuple[int, int, int]],
        *,
        hidden: set[int] | frozenset[int] = frozenset(),
        **kwargs,
    ) -> None:
        """Show cloud ``key`` coloured by class ``labels``, leaving out the ``hidden`` classes."""
        labels = np.asarray(labels)
        mask = visible_class_mask(labels, hidden)
        if mask is not None:
            points, labels = points[mask], labels[mask]
        self.show_cloud(key, points, rgb=class_rgb(labels, colours), **kwargs)

    def remove(self, key) -> None:
        """Take cloud or mesh ``key`` out of the view (nothing happens for an unknown key)."""
        if key in self._entries:
            self._remove_actor(key)
            self.request_render()
        if key in self._meshes:
            entry = self._meshes.pop(key)
            with contextlib.suppress(Exception):
                if entry.get("on_top"):
                    self._top_renderer().RemoveActor(entry["actor"])
                else:
                    self.plotter.remove_actor(entry["actor"], render=False)
            self.request_render()

    def _remove_actor(self, key) -> None:
        entry = self._entries.pop(key)
        if self._bar_key == key:
            self._clear_scalar_bars()
        with contextlib.suppress(Exception):
            self.plotter.remove_actor(entry["actor"], render=False)

    def clear(self) -> None:
        for key in list(self._entries):
            self._remove_actor(key)
        self._bar_key = None
        self.request_render()

    def set_visible(self, key, visible: bool) -> None:
        entry = self._entries.get(key)
        if entry is None or entry["visible"] == bool(visible):
            return
        entry["visible"] = bool(visible)
        entry["actor"].SetVisibility(bool(visible))
        if self._bar_key == key:
            self.set_scalar_bar(key if visible else None)
            self._bar_key = key
        self.request_render()

    def set_point_size(self, size: float) -> None:
        self._point_size = float(size)
        self._apply_point_sizes()

    def _drawn_point_size(self) -> float:
        # Eye-dome lighting darkens every pixel whose neighbours are background: points
        # of 1-3 px are all edge and turn black; from 4 px their inside is shaded.
        if self._eye_dome:
            return max(self._point_size, EYE_DOME_MIN_POINT_SIZE)
        return self._point_size

    def _apply_point_sizes(self) -> None:
        for entry in self._entries.values():
            if not entry["fixed_size"]:
                entry["actor"].GetProperty().SetPointSize(self._drawn_point_size())
        self.request_render()

    @property
    def point_size(self) -> float:
        return self._point_size

    # colour bar -------------------------------------------------------------------
    def _clear_scalar_bars(self) -> None:
        for title in list(getattr(self.plotter, "scalar_bars", {}).keys()):
            with contextlib.suppress(Exception):
                self.plotter.remove_scalar_bar(title, render=False)

    def set_scalar_bar(self, key, title: str | None = None) -> None:
        """Show the colour bar of cloud ``key`` (scalar colouring only); None hides it."""
        if self._closed:
            return
        self._clear_scalar_bars()
        self._bar_key = key
        entry = self._entries.get(key) if key is not None else None
        if entry is None or entry["mode"] != "scalars" or not entry["visible"]:
            self.request_render()
            return
        if title is not None:
            entry["title"] = title
        self.plotter.add_scalar_bar(
            # The trailing newline keeps VTK's title clear of the top label.
            title=(entry["title"] or " ") + "\n",
            mapper=entry["actor"].mapper,
            vertical=True,
            position_x=0.88,
            position_y=0.15,
            width=0.06,
            height=0.6,
            title_font_size=16,
            label_font_size=14,
            n_labels=6,
            color="white",
            # A dark shadow keeps the white labels readable over a white slab or sky.
            shadow=True,
            fmt="%.2f",
            render=False,
        )
        self.request_render()

    def has_scalar_bar(self) -> bool:
        return bool(getattr(self.plotter, "scalar_bars", {}))

    # shading and legend -------------------------------------------------------------
    def set_eye_dome_lighting(self, on: bool) -> None:
        """Eye-dome lighting (Boucheny, "Visualisation scientifique de grands volumes
        de données", 2009): shades each point by its depth against its neighbours, so
        flat-coloured clouds keep their shape. It applies to the whole scene, and draws
        points at least :data:`EYE_DOME_MIN_POINT_SIZE` pixels wide."""
        if self._closed or bool(on) == self._eye_dome:
            return
        with contextlib.suppress(Exception):
            if on:
                self.plotter.renderer.enable_eye_dome_lighting()
            else:
                self.plotter.renderer.disable_eye_dome_lighting()
            self._eye_dome = bool(on)
        self._apply_point_sizes()

    @property
    def eye_dome_lighting(self) -> bool:
        return self._eye_dome

    def show_legend(self, entries: list[tuple[str, tuple[int, int, int]]] | None) -> None:
        """A legend box of (text, colour) rows in the view's corner; None or [] removes it."""
        if self._closed:
            return
        with contextlib.suppress(Exception):
            self.plotter.remove_legend(render=False)
        self._legend = list(entries or [])
        if self._legend:
            labels = [[text, tuple(c / 255.0 for c in rgb)] for text, rgb in self._legend]
            self.plotter.add_legend(
                labels=labels,
                bcolor=(0.1, 0.1, 0.12),
                border=False,
                size=(0.22, 0.04 + 0.035 * len(labels)),
                loc="upper left",
                face="rectangle",
                background_opacity=0.75,
            )
        self.request_render()

    @property
    def legend_entries(self) -> list[tuple[str, tuple[int, int, int]]]:
        return list(self._legend)

    # camera -----------------------------------------------------------------------
    def reset_camera(self, *, render: bool = True) -> None:
        if self._closed:
            return
        # Plotter.reset_camera renders whatever its argument says (pyvista 0.49); a
        # software-rendered frame of 3M points costs seconds, so go to the renderer.
        renderer = self.plotter.renderer
        renderer.view_isometric(render=False)
        renderer.reset_camera(render=False)
        with contextlib.suppress(Exception):
            renderer.camera.is_set = True
        self._camera().Zoom(1.15)
        if render:
            self.request_render()

    def _camera(self):
        # Plotter.camera renders on first access (pyvista 0.49): use the renderer's.
        return self.plotter.renderer.camera

    def orbit(self, azimuth: float, elevation: float) -> None:
        if self._closed:
            return
        camera = self._camera()
        camera.Azimuth(azimuth)
        camera.Elevation(elevation)
        camera.OrthogonalizeViewUp()
        self.plotter.reset_camera_clipping_range()
        self.request_render()

    def pan(self, dx: float, dy: float) -> None:
        if self._closed:
            return
        camera = self._camera()
        focal = np.array(camera.GetFocalPoint())
        position = np.array(camera.GetPosition())
        distance = np.linalg.norm(position - focal)
        height = max(self.height(), 1)
        scale = 2.0 * distance * np.tan(np.radians(camera.GetViewAngle() / 2.0)) / height
        up = np.array(camera.GetViewUp())
        forward = (focal - position) / max(distance, 1e-12)
        right = np.cross(forward, up)
        shift = (-dx * right + dy * up) * scale
        camera.SetFocalPoint(*(focal + shift))
        camera.SetPosition(*(position + shift))
        self.request_render()

    def zoom(self, factor: float) -> None:
        if self._closed:
            return
        self._camera().Zoom(float(factor))
        self.request_render()

    def camera_focal_point(self) -> np.ndarray:
        """Where the camera looks, in the scene's local coordinates; a flight's end once it lands."""
        if self._fly_steps:
            return self._fly_steps[-1][0].copy()
        return np.array(self._camera().GetFocalPoint(), dtype=np.float64)

    def camera_distance(self) -> float:
        if self._fly_steps:
            focal, position = self._fly_steps[-1]
            return float(np.linalg.norm(position - focal))
        return float(self._camera().GetDistance())

    def fly_to(self, centre, radius: float, *, duration_ms: int | None = None) -> None:
        """Move the camera to look at ``centre`` so a sphere of ``radius`` fills the view.

        The view direction is kept; the move is animated over ``duration_ms``
        (:data:`FLY_DURATION_MS`; 0 jumps).
        """
        if self._closed:
            return
        centre = np.asarray(centre, dtype=np.float64).reshape(3)
        radius = float(radius) if np.isfinite(radius) and radius > 0 else 1.0
        camera = self._camera()
        focal = np.array(camera.GetFocalPoint(), dtype=np.float64)
        position = np.array(camera.GetPosition(), dtype=np.float64)
        direction = position - focal
        length = float(np.linalg.norm(direction))
        direction = direction / length if length > 1e-12 else np.array([1.0, -1.0, 0.8]) / 1.6
        half_angle = np.radians(max(camera.GetViewAngle(), 1.0) / 2.0)
        # Distance at which the sphere just fits the view angle, with a margin.
        distance = 1.6 * radius / np.sin(half_angle)
        target_position = centre + direction * distance
        duration = FLY_DURATION_MS if duration_ms is None else int(duration_ms)
        self._fly_timer.stop()
        if duration <= 0:
            self._fly_steps = [(centre, target_position)]
            self._fly_step()
            return
        steps = []
        for i in range(1, FLY_STEPS + 1):
            t = i / FLY_STEPS
            t = t * t * (3.0 - 2.0 * t)  # smoothstep: ease in and out
            steps.append(
                (focal + (centre - focal) * t, position + (target_position - position) * t)
            )
        self._fly_steps = steps
        self._fly_timer.setInterval(max(duration // FLY_STEPS, 1))
        self._fly_timer.start()

    def _fly_step(self) -> None:
        if self._closed or not self._fly_steps:
            self._fly_timer.stop()
            return
        focal, position = self._fly_steps.pop(0)
        camera = self._camera()
        camera.SetFocalPoint(*focal)
        camera.SetPosition(*position)
        camera.OrthogonalizeViewUp()
        self.plotter.renderer.reset_camera_clipping_range()
        if not self._fly_steps:
            self._fly_timer.stop()
        self.request_render()

    def is_flying(self) -> bool:
        return bool(self._fly_steps)

    # design models and highlights -------------------------------------------------
    def show_mesh(
        self,
        key,
        vertices: np.ndarray,
        triangles: np.ndarray,
        *,
        opacity: float = 0.35,
        colour: str | tuple[int, int, int] = "#b8c4d6",
        face_rgb: np.ndarray | None = None,
        visible: bool = True,
        on_top: bool = False,
    ) -> None:
        """Show (or replace) triangle mesh ``key`` (local coordinates), translucent by default.

        ``face_rgb`` ((T, 3) uint8) colours each triangle (panels by material) instead of ``colour``;
        ``on_top`` draws the mesh over the clouds (see :meth:`_top_renderer`).
        """
        if self._closed:
            return
        import pyvista

        vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        faces = np.hstack([np.full((len(triangles), 1), 3, dtype=np.int64), triangles]).ravel()
        self.remove(key)
        mesh = pyvista.PolyData(vertices, faces)
        if isinstance(colour, tuple):
            colour = "#{:02x}{:02x}{:02x}".format(*colour)
        colouring: dict = {"color": colour}
        if face_rgb is not None:
            mesh.cell_data["rgb"] = np.ascontiguousarray(face_rgb, dtype=np.uint8).reshape(-1, 3)
            colouring = {"scalars": "rgb", "rgb": True, "show_scalar_bar": False}
        actor = self.plotter.add_mesh(
            mesh,
            **colouring,
            opacity=float(min(max(opacity, 0.0), 1.0)),
            show_edges=False,
            lighting=True,
            smooth_shading=False,
            reset_camera=False,
            pickable=False,
            render=False,
        )
        actor.SetVisibility(bool(visible))
        if on_top:
            self._move_on_top(actor)
        self._meshes[key] = {
            "actor": actor,
            "n_triangles": len(triangles),
            "visible": bool(visible),
            "opacity": float(opacity),
            "on_top": bool(on_top),
        }
        self.request_render()

    def _top_renderer(self):
        """A renderer layered over the scene, sharing its camera: what it draws is never hidden.

        Fitted lines and panels lie in the scanned surface itself, so a dense cloud would
        bury them; drawn in a layer of their own (the depth buffer is cleared between
        layers) they stay visible, as overlays do in CloudCompare.
        """
        if self._overlay is None:
            import vtk

            window = _render_window(self.plotter)
            top = vtk.vtkRenderer()
            top.SetLayer(1)
            top.InteractiveOff()
            top.SetActiveCamera(self.plotter.renderer.GetActiveCamera())
            window.SetNumberOfLayers(max(window.GetNumberOfLayers(), 2))
            window.AddRenderer(top)
            self._overlay = top
        camera = self.plotter.renderer.GetActiveCamera()
        if self._overlay.GetActiveCamera() is not camera:
            self._overlay.SetActiveCamera(camera)
        return self._overlay

    def _move_on_top(self, actor) -> None:
        self.plotter.renderer.RemoveActor(actor)
        self._top_renderer().AddActor(actor)

    def show_lines(
        self,
        key,
        segments: np.ndarray,
        *,
        rgb: np.ndarray | tuple[int, int, int] = (255, 255, 255),
        width: float = 3.0,
        visible: bool = True,
        on_top: bool = True,
    ) -> None:
        """Show (or replace) line segments ``key``: ``segments`` is (M, 2, 3) local coordinates.

        ``rgb`` is one colour or one (M, 3) uint8 colour per segment. Lines are drawn
        without lighting so they read the same from every side (fitted mullions, axes),
        and by default over the clouds (``on_top``).
        """
        if self._closed:
            return
        import pyvista

        segments = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 3)
        self.remove(key)
        if not len(segments):
            return
        vertices = np.ascontiguousarray(segments.reshape(-1, 3), dtype=np.float32)
        pairs = np.arange(len(vertices), dtype=np.int64).reshape(-1, 2)
        cells = np.hstack([np.full((len(pairs), 1), 2, dtype=np.int64), pairs]).ravel()
        mesh = pyvista.PolyData(vertices, lines=cells)
        colours = np.asarray(rgb, dtype=np.uint8)
        if colours.ndim == 1:
            colours = np.tile(colours, (len(segments), 1))
        mesh.cell_data["rgb"] = np.ascontiguousarray(colours[: len(segments)])
        actor = self.plotter.add_mesh(
            mesh,
            scalars="rgb",
            rgb=True,
            line_width=float(width),
            lighting=False,
            show_scalar_bar=False,
            reset_camera=False,
            pickable=False,
            render=False,
        )
        actor.SetVisibility(bool(visible))
        if on_top:
            self._move_on_top(actor)
        self._meshes[key] = {
            "actor": actor,
            "n_triangles": 0,
            "n_segments": len(segments),
            "visible": bool(visible),
            "opacity": 1.0,
            "on_top": bool(on_top),
        }
        self.request_render()

    def n_segments(self, key) -> int:
        """How many line segments ``key`` shows (0 when it is not shown)."""
        entry = self._meshes.get(key)
        return 0 if entry is None else int(entry.get("n_segments", 0))

    def has_mesh(self, key) -> bool:
        return key in self._meshes

    def mesh_visible(self, key) -> bool:
        entry = self._meshes.get(key)
        return bool(entry and entry["visible"])

    def mesh_opacity(self, key) -> float | None:
        entry = self._meshes.get(key)
        return None if entry is None else entry["opacity"]

    def set_mesh_visible(self, key, visible: bool) -> None:
        entry = self._meshes.get(key)
        if entry is None or entry["visible"] == bool(visible):
            return
        entry["visible"] = bool(visible)
        entry["actor"].SetVisibility(bool(visible))
        self.request_render()

    def highlight(self, points: np.ndarray | None, *, point_size: float | None = None) -> None:
        """Draw ``points`` (a subset of a cloud) on top in a signal colour; None clears it."""
        if points is None or not len(points):
            self.remove(HIGHLIGHT_KEY)
            return
        points = np.asarray(points, dtype=np.float64)
        rgb = np.tile(np.array(HIGHLIGHT_COLOUR, dtype=np.uint8), (len(points), 1))
        self.show_cloud(
            HIGHLIGHT_KEY,
            points,
            rgb=rgb,
            point_size=point_size or max(self._point_size + 3.0, 5.0),
            reset_camera=False,
        )

    def highlighted_count(self) -> int:
        return self.n_points_shown(HIGHLIGHT_KEY)

    # interaction (level of detail, docs/tiling.md) ------------------------------------
    def eventFilter(self, watched, event) -> bool:  # noqa: N802 - Qt override
        """Mouse presses, releases and wheel steps on the QtInteractor mark interactions."""
        from PySide6.QtCore import QEvent

        if watched is self._interactor and not self._closed:
            kind = event.type()
            # While an area is dragged, VTK must not see the mouse (it would orbit).
            if kind == QEvent.Type.MouseButtonPress and self._area.press(event):
                return True
            if kind == QEvent.Type.MouseMove and self._area.move(event):
                return True
            if kind == QEvent.Type.MouseButtonRelease and self._area.release(event):
                return True
            if kind == QEvent.Type.MouseButtonPress:
                self.begin_interaction()
            elif kind == QEvent.Type.MouseButtonRelease:
                self.end_interaction()
            elif kind == QEvent.Type.Wheel:
                self.wheel_interaction()
        return super().eventFilter(watched, event)

    @property
    def is_interacting(self) -> bool:
        return self._interacting

    def begin_interaction(self) -> None:
        """The camera starts to move: ``interaction_started`` (once per interaction)."""
        if self._closed or self._interacting:
            return
        self._interacting = True
        self.interaction_started.emit()

    def end_interaction(self) -> None:
        """The camera came to rest: ``interaction_ended``."""
        self._wheel_timer.stop()
        if self._closed or not self._interacting:
            return
        self._interacting = False
        self.interaction_ended.emit()

    def wheel_interaction(self) -> None:
        """A wheel step: an interaction that ends when the wheel rests (:data:`WHEEL_REST_MS`)."""
        self.begin_interaction()
        self._wheel_timer.start()

    # area selection ---------------------------------------------------------------
    def begin_area_selection(self) -> None:
        """The next left-button drag draws a rectangle instead of orbiting (one shot).

        On release ``area_selected`` fires with the rectangle (see the signal); Escape, or a
        drag under :data:`widgets.area_selection.MIN_DRAG_PX` either way, fires
        ``area_selection_cancelled``. Right and middle drags and the wheel still move the camera.
        """
        if self._closed:
            return
        if self._image_view is not None:
            self._area.begin(self._image_view)
        else:
            self._area.begin(self._interactor, top_level_band=True)

    def cancel_area_selection(self) -> None:
        """End the area selection, if one is waiting: ``area_selection_cancelled``."""
        self._area.cancel()

    def is_selecting_area(self) -> bool:
        return self._area.active

    def points_in_area(self, points: np.ndarray, area) -> np.ndarray:
        """Which ``points`` (N, 3 local coordinates) the current camera shows inside ``area``.

        ``area`` is (x0, y0, x1, y1) as ``area_selected`` gives it; the result is an (N,)
        bool mask. Points behind the camera are outside; hidden ones (behind other
        points) are not told apart.
        """
        left, top, width, height, aspect = self._image_geometry()
        camera = self._camera()
        composite = camera.GetCompositeProjectionTransformMatrix(aspect, -1.0, 1.0)
        view = camera.GetViewTransformMatrix()
        return points_in_screen_rect(
            np.asarray(points),
            _matrix(composite),
            _matrix(view),
            (left, top, width, height),
            area,
        )

    def _image_geometry(self) -> tuple[float, float, float, float, float]:
        """Where the rendered image lies in the view (left, top, width, height: device-
        independent pixels) and its aspect ratio, as the next render will draw it."""
        if self._image_view is not None:
            view = self._image_view
            ratio = view.devicePixelRatioF()
            pixels = self._offscreen_pixels()
            width, height = pixels[0] / ratio, pixels[1] / ratio
            # The label centres its pixmap, which is never smaller than 64 device pixels.
            left = (view.width() - width) / 2.0
            top = (view.height() - height) / 2.0
            return left, top, width, height, pixels[0] / pixels[1]
        widget = self._interactor if self._interactor is not None else self
        width, height = max(widget.width(), 1), max(widget.height(), 1)
        pixels = self.render_size()
        return 0.0, 0.0, float(width), float(height), pixels[0] / pixels[1]

    def _offscreen_pixels(self) -> tuple[int, int]:
        """Size (device pixels) of the off-screen render of the image view."""
        view = self._image_view
        size = view.size()
        ratio = view.devicePixelRatioF()
        return max(int(size.width() * ratio), 64), max(int(size.height() * ratio), 64)

    def render_size(self) -> tuple[int, int]:
        """Width and height (pixels) of the rendered image."""
        size = tuple(int(v) for v in _render_window(self.plotter).GetSize())
        if self._image_view is not None or min(size) < 2:
            view = self._image_view if self._image_view is not None else self
            ratio = view.devicePixelRatioF()
            size = (int(view.width() * ratio), int(view.height() * ratio))
        return max(size[0], 1), max(size[1], 1)

    def camera_view(self) -> dict:
        """The camera as a level-of-detail selection needs it (local coordinates).

        ``position`` (3,), ``planes`` (4, 4) side planes of the view frustum with
        inward normals (near and far are left out: VTK fits them to what is drawn,
        which would cull what is not drawn yet), ``pixel_angle`` (radians per pixel).
        """
        camera = self._camera()
        width, height = self.render_size()
        planes = [0.0] * 24
        camera.GetFrustumPlanes(width / height, planes)
        angle = np.radians(max(camera.GetViewAngle(), 1e-3))
        return {
            "position": np.array(camera.GetPosition(), dtype=np.float64),
            "planes": np.asarray(planes, dtype=np.float64).reshape(6, 4)[:4].copy(),
            "pixel_angle": float(2.0 * np.tan(angle / 2.0) / height),
        }

    # rendering --------------------------------------------------------------------
    def request_render(self) -> None:
        """Render soon (coalesced): many changes in one event-loop turn render once."""
        if not self._closed:
            self._render_timer.start()

    def render_now(self) -> None:
        """Render synchronously; no-op after :meth:`close`.

        :attr:`last_frame` then holds ``(points drawn, seconds)`` of this render, what a
        level-of-detail view sizes its budgets from (processing/lodstream/budget.py).
        """
        if self._closed:
            return
        self._render_timer.stop()
        started = time.perf_counter()
        if self._image_view is not None:
            self._render_offscreen()
        else:
            window = _render_window(self.plotter)
            if window is None or not self._interactor.isVisible():
                self.rendered.emit()
                return
            window.Render()
        drawn = sum(e["n_points"] for e in self._entries.values() if e["visible"])
        self.last_frame = (int(drawn), time.perf_counter() - started)
        self.rendered.emit()

    def _render_offscreen(self) -> None:
        ratio = self._image_view.devicePixelRatioF()
        width, height = self._offscreen_pixels()
        if tuple(self.plotter.window_size) != (width, height):
            self.plotter.window_size = (width, height)
        # pyvista's screenshot returns the last frame once one exists: draw the current state first.
        window = _render_window(self.plotter)
        if window is not None and not getattr(self.plotter, "_first_time", False):
            window.Render()
        image = self.plotter.screenshot(return_img=True)
        self._show_image(image, ratio)

    def _show_image(self, image: np.ndarray, ratio: float) -> None:
        image = np.ascontiguousarray(image[:, :, :3], dtype=np.uint8)
        height, width = image.shape[:2]
        qimage = QImage(image.data, width, height, 3 * width, QImage.Format.Format_RGB888).copy()
        pixmap = QPixmap.fromImage(qimage)
        pixmap.setDevicePixelRatio(ratio)
        self._image_view.setPixmap(pixmap)

    def screenshot(self, path: str | Path | None = None) -> np.ndarray:
        """Render now and return the image as (H, W, 3) uint8; also saved as PNG at ``path``."""
        if self._closed:
            raise RuntimeError("The viewport is closed.")
        self._render_timer.stop()
        if self._image_view is not None:
            self._render_offscreen()
        else:
            # pyvista's screenshot reuses the last frame of a QtInteractor: draw the current state.
            window = _render_window(self.plotter)
            if window is not None:
                window.Render()
        image = np.asarray(self.plotter.screenshot(return_img=True))[:, :, :3].copy()
        if path is not None:
            height, width = image.shape[:2]
            qimage = QImage(image.data, width, height, 3 * width, QImage.Format.Format_RGB888)
            if not qimage.save(str(path), "PNG"):
                raise OSError(f"Cannot write the screenshot {path}.")
        self.rendered.emit()
        return image

    def screenshot_png(self) -> bytes:
        """The current view as PNG bytes."""
        from PySide6.QtCore import QBuffer, QByteArray, QIODevice

        image = self.screenshot()
        height, width = image.shape[:2]
        qimage = QImage(image.data, width, height, 3 * width, QImage.Format.Format_RGB888)
        data = QByteArray()
        buffer = QBuffer(data)
        buffer.open(QIODevice.OpenModeFlag.WriteOnly)
        qimage.save(buffer, "PNG")
        buffer.close()
        return bytes(data.data())

    def view_screenshots(self, views=("iso", "top", "front")) -> list[bytes]:
        """PNG bytes of the scene seen from each named view (:data:`VIEW_DIRECTIONS`).

        The camera is put back where it was afterwards.
        """
        if self._closed:
            raise RuntimeError("The viewport is closed.")
        self._fly_timer.stop()
        self._fly_steps = []
        camera = self._camera()
        saved = (camera.GetPosition(), camera.GetFocalPoint(), camera.GetViewUp())
        renderer = self.plotter.renderer
        images = []
        try:
            for view in views:
                direction, up = VIEW_DIRECTIONS[view]
                renderer.reset_camera(render=False)
                focal = np.array(camera.GetFocalPoint())
                distance = camera.GetDistance()
                unit = np.asarray(direction, dtype=np.float64)
                unit = unit / np.linalg.norm(unit)
                camera.SetPosition(*(focal + unit * distance))
                camera.SetViewUp(*up)
                # No extra zoom (unlike reset_camera): a report's view shows the whole scene.
                renderer.reset_camera(render=False)
                images.append(self.screenshot_png())
        finally:
            camera.SetPosition(*saved[0])
            camera.SetFocalPoint(*saved[1])
            camera.SetViewUp(*saved[2])
            renderer.reset_camera_clipping_range()
            self.request_render()
        return images

    # life cycle -------------------------------------------------------------------
    def close(self) -> bool:  # type: ignore[override]
        """Release the plotter and its GL resources; safe to call twice."""
        if self._closed:
            return True
        self._area.cancel()
        self._closed = True
        self._render_timer.stop()
        self._fly_timer.stop()
        self._wheel_timer.stop()
        self._fly_steps = []
        self._entries.clear()
        self._meshes.clear()
        with contextlib.suppress(Exception):
            self.plotter.close()
        if self._interactor is not None:
            with contextlib.suppress(Exception):
                self._interactor.setParent(None)
                self._interactor.deleteLater()
        self._interactor = None
        return super().close()

    def closeEvent(self, event) -> None:  # noqa: N802
        self.close()
        super().closeEvent(event)

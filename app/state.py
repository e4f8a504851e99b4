"""The session model: layers, colouring, class colours, parameters and history.

One :class:`SessionState` per window. Widgets edit it through its methods and
redraw when its signals fire; nothing else holds session data. Methods run on
the GUI thread.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from PySide6.QtCore import QObject, Signal

from app.colouring import HEIGHT_MODE
from processing.classes import default_class_colour, default_class_name
from processing.cloud import CLASSIFICATION, INTENSITY, RGB, PointCloud

#: Most points drawn per layer; larger layers show a fixed random subset so a
#: 10M-point scan stays fluid (the data itself is never reduced).
MAX_DISPLAY_POINTS = 3_000_000

#: The label field the building segmentation writes.
BUILDING_CLASS_FIELD = "building_class"
PLANE_ID_FIELD = "plane_id"

#: Fields the risk map writes on its result layer (issue 5): distance to the design model
#: (scene units) and the safety band (0 safe, 1 caution, 2 danger) at Compute's thresholds.
DISTANCE_FIELD = "distance"
RISK_BAND_FIELD = "risk_band"
#: Display modes of a risk layer that are not plain fields: safety bands recomputed from the
#: distance at the current thresholds (live as the sliders move), and the continuous distance.
RISK_BANDS_MODE = "@risk_bands"
DISTANCE_MODE = "@distance"

#: Defaults of the editable parameters; RANSAC values follow PAPERS.md section 1.
DEFAULT_PARAMETERS: dict[str, dict] = {
    "ransac": {
        "distance_threshold": 0.1,
        "height_thresholds": [0.6, 4.0],
        "min_inliers": 50,
        "max_planes": 30,
        "confidence": 0.95,
        "ground_model": "plane",
        "units": "m",
        "live_preview": True,
    },
    "preprocess": {"voxel_size": 0.05, "k": 20, "alpha": 2.0, "sigma": 0.05},
    # 0.1 m caution, 0.5 m danger: the example thresholds of issue 5 (processing.risk defaults).
    "risk": {
        "caution": 0.1,
        "danger": 0.5,
        "signed": False,
        "show_model": True,
        "cmap": "viridis",
    },
    # PAPERS.md §5: 0.2 m line threshold, 500 inliers, 100 iterations, merge within 0.2.
    "curtainwall": {
        "labels": "",  # "" = the traditional colour + plane-distance classifier
        "line_threshold": 0.2,
        "min_inliers": 500,
        "iterations": 100,
        "merge_tolerance": 0.2,
        "show_lines": True,
        "show_panels": True,
    },
    # PAPERS.md §2: latent 2, batch 256, 10 clusters.
    "denoise": {
        "method": "kmeans",
        "n_clusters": 10,
        "epochs": 20,
        "seed": 0,
    },
    # The registration panel's method and parameters (widgets.registration_panel.DEFAULTS).
    "registration": {"method": "auto", "params": {}},
}

Rgb = tuple[int, int, int]


@dataclass(eq=False)
class Layer:
    """One cloud in the session, with how it is shown."""

    id: int
    cloud: PointCloud
    visible: bool = True
    colour_by: str = HEIGHT_MODE
    display_index: np.ndarray | None = None
    parent_id: int | None = None
    operation: str = "open"
    extra: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.cloud.name or f"Layer {self.id}"

    @property
    def n_points(self) -> int:
        return len(self.cloud)

    @property
    def n_displayed(self) -> int:
        return self.n_points if self.display_index is None else len(self.display_index)

    def is_label_field(self, name: str) -> bool:
        return name in self.cloud.label_field_names()


@dataclass(frozen=True, eq=False)
class RiskResult:
    """A computed risk map: the layer it was written to, the distance map and the objects."""

    layer_id: int
    source_layer_id: int
    distance_map: object  # processing.distance.DistanceMap
    analysis: object  # processing.risk.RiskAnalysis
    model_name: str
    seconds: float = 0.0


def default_colouring(cloud: PointCloud) -> str:
    """What a new layer is coloured by: risk bands, its classes, then its colour, then height."""
    if DISTANCE_FIELD in cloud.scalar_field_names():
        return RISK_BANDS_MODE
    if BUILDING_CLASS_FIELD in cloud.fields:
        return BUILDING_CLASS_FIELD
    if RGB in cloud.fields:
        return RGB
    if CLASSIFICATION in cloud.fields:
        return CLASSIFICATION
    return HEIGHT_MODE


def colouring_choices(cloud: PointCloud) -> list[tuple[str, str]]:
    """(mode, label) pairs a layer can be coloured by."""
    choices: list[tuple[str, str]] = []
    if DISTANCE_FIELD in cloud.scalar_field_names():
        choices.append((RISK_BANDS_MODE, "Risk bands (thresholds)"))
        choices.append((DISTANCE_MODE, "Distance to model"))
    if RGB in cloud.fields and cloud.fields[RGB].ndim == 2:
        choices.append((RGB, "RGB colour"))
    choices.append((HEIGHT_MODE, "Height (z)"))
    if INTENSITY in cloud.fields:
        choices.append((INTENSITY, "Intensity"))
    labels = cloud.label_field_names()
    for name in labels:
        choices.append((name, f"Class: {name}"))
    for name in cloud.scalar_field_names():
        if name not in labels and name != INTENSITY:
            choices.append((name, f"Field: {name}"))
    return choices


def choose_display_index(
    n_points: int, seed: int, limit: int = MAX_DISPLAY_POINTS
) -> np.ndarray | None:
    """Sorted random subset of ``limit`` indices (None when every point fits)."""
    if n_points <= limit:
        return None
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_points, size=limit, replace=False))


class SessionState(QObject):
    """Layers, current layer, colouring, class colours/visibility, parameters, history.

    Methods run on the GUI thread.
    """

    layer_added = Signal(int)
    layer_removed = Signal(int)
    layer_changed = Signal(int)
    layer_visibility_changed = Signal(int, bool)
    current_layer_changed = Signal(int)
    colouring_changed = Signal(int)
    point_size_changed = Signal(float)
    class_colours_changed = Signal(str)
    class_visibility_changed = Signal(str)
    parameters_changed = Signal(str)
    history_changed = Signal()
    design_model_changed = Signal()
    risk_result_changed = Signal()

    def __init__(
        self,
        parent: QObject | None = None,
        *,
        remembered_colour: Callable[[str], Rgb | None] | None = None,
        max_display_points: int = MAX_DISPLAY_POINTS,
    ) -> None:
        super().__init__(parent)
        self._layers: list[Layer] = []
        self._next_id = 1
        self._current = -1
        self._point_size = 2.0
        self._class_colours: dict[str, dict[int, Rgb]] = {}
        self._hidden: dict[str, set[int]] = {}
        self._parameters = copy.deepcopy(DEFAULT_PARAMETERS)
        self._history: list[dict] = []
        self._remembered_colour = remembered_colour
        self.max_display_points = max_display_points
        self._design_model = None
        self._risk_result: RiskResult | None = None

    # layers ---------------------------------------------------------------------------
    @property
    def layers(self) -> list[Layer]:
        return list(self._layers)

    def layer(self, layer_id: int) -> Layer:
        for layer in self._layers:
            if layer.id == layer_id:
                return layer
        raise KeyError(layer_id)

    def has_layer(self, layer_id: int) -> bool:
        return any(layer.id == layer_id for layer in self._layers)

    def position(self, layer_id: int) -> int:
        return [layer.id for layer in self._layers].index(layer_id)

    def new_layer(
        self,
        cloud: PointCloud,
        *,
        parent_id: int | None = None,
        colour_by: str | None = None,
        operation: str = "open",
        extra: dict | None = None,
    ) -> Layer:
        """A layer object for ``cloud`` (not yet in the session: see :meth:`insert_layer`)."""
        layer_id = self._next_id
        self._next_id += 1
        index = None
        if parent_id is not None and self.has_layer(parent_id):
            parent = self.layer(parent_id)
            # A result on the same points shows the same subset as its parent.
            if parent.n_points == len(cloud):
                index = parent.display_index
            else:
                index = choose_display_index(len(cloud), layer_id, self.max_display_points)
        else:
            index = choose_display_index(len(cloud), layer_id, self.max_display_points)
        return Layer(
            id=layer_id,
            cloud=cloud,
            colour_by=colour_by or default_colouring(cloud),
            display_index=index,
            parent_id=parent_id,
            operation=operation,
            extra=dict(extra or {}),
        )

    def insert_layer(
        self, layer: Layer, position: int | None = None, *, make_current: bool = True
    ) -> None:
        if self.has_layer(layer.id):
            return
        if position is None or position > len(self._layers):
            position = len(self._layers)
        self._layers.insert(position, layer)
        self._next_id = max(self._next_id, layer.id + 1)
        self.layer_added.emit(layer.id)
        if make_current or self._current < 0:
            self.set_current(layer.id)

    def add_cloud(self, cloud: PointCloud, **kwargs) -> Layer:
        layer = self.new_layer(cloud, **kwargs)
        self.insert_layer(layer)
        return layer

    def remove_layer(self, layer_id: int) -> tuple[Layer, int]:
        """Remove a layer; returns it and its position so it can be put back (undo)."""
        position = self.position(layer_id)
        layer = self._layers.pop(position)
        self.layer_removed.emit(layer_id)
        if self._current == layer_id:
            remaining = self._layers
            new = remaining[min(position, len(remaining) - 1)].id if remaining else -1
            self._current = -2  # force the signal
            self.set_current(new)
        return layer, position

    def clear(self) -> None:
        for layer in list(self._layers):
            self.remove_layer(layer.id)
        self.set_risk_result(None)
        self._history.clear()
        self.history_changed.emit()

    def replace_cloud(self, layer_id: int, cloud: PointCloud) -> PointCloud:
        """Swap a layer's cloud for a new version; returns the old one (undo)."""
        layer = self.layer(layer_id)
        old = layer.cloud
        layer.cloud = cloud
        if layer.colour_by not in {mode for mode, _ in colouring_choices(cloud)}:
            layer.colour_by = default_colouring(cloud)
        self.layer_changed.emit(layer_id)
        return old

    def set_visible(self, layer_id: int, visible: bool) -> None:
        layer = self.layer(layer_id)
        if layer.visible != bool(visible):
            layer.visible = bool(visible)
            self.layer_visibility_changed.emit(layer_id, layer.visible)

    @property
    def current_id(self) -> int:
        return self._current

    @property
    def current_layer(self) -> Layer | None:
        return self.layer(self._current) if self.has_layer(self._current) else None

    def set_current(self, layer_id: int) -> None:
        if layer_id != -1 and not self.has_layer(layer_id):
            layer_id = -1
        if layer_id != self._current:
            self._current = layer_id
            self.current_layer_changed.emit(layer_id)

    @property
    def shift(self) -> np.ndarray | None:
        """The session's global shift (that of the first layer), None when empty."""
        return self._layers[0].cloud.shift.copy() if self._layers else None

    # colouring ------------------------------------------------------------------------
    def set_colour_by(self, layer_id: int, mode: str) -> None:
        layer = self.layer(layer_id)
        if layer.colour_by != mode:
            layer.colour_by = mode
            self.colouring_changed.emit(layer_id)

    @property
    def point_size(self) -> float:
        return self._point_size

    def set_point_size(self, size: float) -> None:
        size = float(min(max(size, 1.0), 20.0))
        if size != self._point_size:
            self._point_size = size
            self.point_size_changed.emit(size)

    def class_name(self, field_name: str, code: int, layer: Layer | None = None) -> str:
        layers = [layer] if layer is not None else self._layers
        for candidate in layers:
            names = candidate.cloud.class_names.get(field_name)
            if names and int(code) in names:
                return names[int(code)]
        return default_class_name(int(code), field_name)

    def class_colour(self, field_name: str, code: int) -> Rgb:
        colours = self._class_colours.setdefault(field_name, {})
        code = int(code)
        if code not in colours:
            remembered = None
            if self._remembered_colour is not None:
                remembered = self._remembered_colour(self.class_name(field_name, code))
            colours[code] = remembered or default_class_colour(code, field_name)
        return colours[code]

    def class_colours(self, field_name: str, codes) -> dict[int, Rgb]:
        return {int(c): self.class_colour(field_name, int(c)) for c in codes}

    def set_class_colour(self, field_name: str, code: int, rgb: Rgb) -> None:
        rgb = tuple(int(c) for c in rgb)
        if self.class_colour(field_name, code) != rgb:
            self._class_colours[field_name][int(code)] = rgb
            self.class_colours_changed.emit(field_name)

    def suggest_class_colours(self, field_name: str, colours: dict[int, Rgb]) -> None:
        """Colours a result brings (a model's class table) for classes not coloured yet.

        A colour the user chose before, for a class of the same name, still wins.
        """
        known = self._class_colours.setdefault(field_name, {})
        changed = False
        for code, rgb in colours.items():
            code = int(code)
            if code in known:
                continue
            remembered = None
            if self._remembered_colour is not None:
                remembered = self._remembered_colour(self.class_name(field_name, code))
            known[code] = remembered or tuple(int(c) for c in rgb)
            changed = True
        if changed:
            self.class_colours_changed.emit(field_name)

    def hidden_classes(self, field_name: str) -> frozenset[int]:
        return frozenset(self._hidden.get(field_name, set()))

    def set_class_visible(self, field_name: str, code: int, visible: bool) -> None:
        hidden = self._hidden.setdefault(field_name, set())
        before = set(hidden)
        if visible:
            hidden.discard(int(code))
        else:
            hidden.add(int(code))
        if hidden != before:
            self.class_visibility_changed.emit(field_name)

    # risk map (issue 5) ----------------------------------------------------------------
    @property
    def design_model(self):
        """The loaded design model (processing.models.DesignModel) or None."""
        return self._design_model

    def set_design_model(self, model) -> None:
        if model is not self._design_model:
            self._design_model = model
            self.design_model_changed.emit()

    @property
    def risk_result(self) -> RiskResult | None:
        """The last risk map, or None; it is shown only while its layer is in the session."""
        return self._risk_result

    def set_risk_result(self, result: RiskResult | None) -> None:
        if result is not self._risk_result:
            self._risk_result = result
            self.risk_result_changed.emit()

    def risk_source_layer(self) -> Layer | None:
        """The scan a risk map measures: the current layer, or the one a risk layer came from."""
        layer = self.current_layer
        if (
            layer is not None
            and layer.operation == "risk"
            and layer.parent_id is not None
            and self.has_layer(layer.parent_id)
        ):
            return self.layer(layer.parent_id)
        return layer

    def risk_thresholds(self) -> tuple[float, float]:
        """(caution, danger) of the risk section, in scene units."""
        p = self._parameters.get("risk", {})
        return float(p.get("caution", 0.1)), float(p.get("danger", 0.5))

    # parameters -----------------------------------------------------------------------
    def parameters(self, section: str) -> dict:
        return copy.deepcopy(self._parameters.get(section, {}))

    def set_parameters(self, section: str, **values) -> None:
        current = self._parameters.setdefault(section, {})
        changed = {k: v for k, v in values.items() if current.get(k) != v}
        if changed:
            current.update(copy.deepcopy(changed))
            self.parameters_changed.emit(section)

    def all_parameters(self) -> dict:
        return copy.deepcopy(self._parameters)

    def load_parameters(self, parameters: dict) -> None:
        for section, values in parameters.items():
            if isinstance(values, dict) and section in self._parameters:
                known = {k: v for k, v in values.items() if k in DEFAULT_PARAMETERS[section]}
                self.set_parameters(section, **known)

    # history --------------------------------------------------------------------------
    @property
    def history(self) -> list[dict]:
        return copy.deepcopy(self._history)

    def record(self, entry: dict) -> None:
        self._history.append(copy.deepcopy(entry))
        self.history_changed.emit()

    # projects -------------------------------------------------------------------------
    def to_project_state(self) -> dict:
        """The JSON-able part of a project (the clouds are saved beside it)."""
        return {
            "version": 1,
            "layers": [
                {
                    "name": layer.name,
                    "visible": layer.visible,
                    "colour_by": layer.colour_by,
                    "operation": layer.operation,
                    "parent": self.position(layer.parent_id)
                    if layer.parent_id is not None and self.has_layer(layer.parent_id)
                    else None,
                }
                for layer in self._layers
            ],
            "current": self.position(self._current) if self.has_layer(self._current) else None,
            "point_size": self._point_size,
            "parameters": self.all_parameters(),
            "class_colours": {
                f: {str(c): "#{:02x}{:02x}{:02x}".format(*rgb) for c, rgb in codes.items()}
                for f, codes in self._class_colours.items()
            },
            "hidden_classes": {f: sorted(codes) for f, codes in self._hidden.items() if codes},
            "history": self.history,
        }

    def restore_project(
        self, clouds: tuple[PointCloud, ...] | list[PointCloud], state: dict
    ) -> None:
        """Replace the session with a saved project's clouds and state."""
        self.clear()
        self._class_colours.clear()
        self._hidden.clear()
        colours = state.get("class_colours", {}) or {}
        for field_name, codes in colours.items():
            for code, text in codes.items():
                text = str(text).lstrip("#")
                if len(text) == 6:
                    rgb = (int(text[0:2], 16), int(text[2:4], 16), int(text[4:6], 16))
                    self._class_colours.setdefault(field_name, {})[int(code)] = rgb
        for field_name, codes in (state.get("hidden_classes", {}) or {}).items():
            self._hidden[field_name] = {int(c) for c in codes}
        self.load_parameters(state.get("parameters", {}) or {})
        if "point_size" in state:
            self.set_point_size(float(state["point_size"]))
        entries = state.get("layers", []) or []
        ids: list[int] = []
        for i, cloud in enumerate(clouds):
            info = entries[i] if i < len(entries) and isinstance(entries[i], dict) else {}
            parent = info.get("parent")
            parent_id = ids[parent] if isinstance(parent, int) and 0 <= parent < len(ids) else None
            colour_by = info.get("colour_by")
            if colour_by not in {mode for mode, _ in colouring_choices(cloud)}:
                colour_by = None
            layer = self.new_layer(
                cloud,
                parent_id=parent_id,
                colour_by=colour_by,
                operation=str(info.get("operation", "open")),
            )
            layer.visible = bool(info.get("visible", True))
            self.insert_layer(layer, make_current=False)
            ids.append(layer.id)
        current = state.get("current")
        if isinstance(current, int) and 0 <= current < len(ids):
            self.set_current(ids[current])
        self._history = list(state.get("history", []) or [])
        self.history_changed.emit()
        for field_name in set(self._class_colours) | set(self._hidden):
            self.class_colours_changed.emit(field_name)
            self.class_visibility_changed.emit(field_name)

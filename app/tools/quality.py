"""Quality tool: plane fit figures per plane and the per-point density field (PAPERS.md §5)."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Signal

from app.commands import ReplaceCloudCommand
from app.state import PLANE_ID_FIELD
from app.tools.base import Tool
from processing.errors import BuildScanError
from widgets.quality_panel import QualityPanel

#: The per-point field the assessment writes: neighbours within the density radius.
DENSITY_FIELD = "density"


class QualityTool(Tool):
    """The quality dock. ``assessment`` is the last one, of layer ``layer_id``."""

    assessed = Signal(int)

    def __init__(self, window, *, tab_with=None) -> None:
        super().__init__(window)
        self.panel = QualityPanel(self.state)
        self.dock = self.add_dock("Quality", "dock_quality", self.panel, tab_with=tab_with)
        self.assessment = None
        self.layer_id: int | None = None
        self.panel.run_requested.connect(self.assess)
        self.controller.workers.busy_changed.connect(self.panel.set_busy)

    def assess(self, radius: float = 0.15, per_plane: bool = True):
        from processing.quality import QualityParams, assess_quality

        layer = self.current_layer("assess its quality")
        if layer is None or self.busy():
            return None
        context = f"Assessing the quality of layer '{layer.name}'"
        try:
            params = QualityParams(density_radius=float(radius))
        except BuildScanError as error:
            self.controller._report_error(context, error)
            return None
        plane_field = PLANE_ID_FIELD if per_plane and PLANE_ID_FIELD in layer.cloud.fields else None
        return self.run(
            f"Assessing {layer.name}",
            assess_quality,
            layer.cloud,
            params,
            plane_field=plane_field,
            rng=0,
            returned=lambda result, lid=layer.id, cloud=layer.cloud: self._on_assessed(
                lid, cloud, result
            ),
            context=context,
        )

    def _on_assessed(self, layer_id: int, cloud, assessment) -> None:
        if not self.state.has_layer(layer_id):
            return
        self.assessment, self.layer_id = assessment, layer_id
        layer = self.state.layer(layer_id)
        if layer.cloud is cloud:
            # The density becomes a field, coloured at once: where is the scan thin?
            dense = cloud.with_field(DENSITY_FIELD, np.asarray(assessment.density, np.int32))
            self.controller.undo_stack.push(
                ReplaceCloudCommand(self.state, layer_id, dense, f"Density of '{layer.name}'")
            )
            self.state.set_colour_by(layer_id, DENSITY_FIELD)
        planes = assessment.planes
        worst = max(planes, key=lambda p: p.rmse) if planes else None
        summary = (
            f"{len(planes)} plane(s); worst RMSE {worst.rmse * 1000:.1f} mm (plane {worst.plane_id}), "
            f"median density {float(np.median(assessment.density)):.0f} neighbours "
            f"within {assessment.radius:g} m."
            if worst is not None
            else "No plane could be assessed."
        )
        self.panel.set_assessment(assessment, summary)
        self.show_dock(self.dock)
        self.assessed.emit(layer_id)

"""Undoable edits of the session (QUndoCommand).

Every operation adds a layer or a field; undo takes the layer out (or puts the
previous cloud back) but keeps the object, so redo restores it without
recomputing and nothing is ever lost.
"""

from __future__ import annotations

from PySide6.QtGui import QUndoCommand

from app.state import Layer, SessionState
from processing.cloud import PointCloud


class AddLayerCommand(QUndoCommand):
    """Add a result layer, optionally hiding the layer it came from."""

    def __init__(
        self,
        state: SessionState,
        layer: Layer,
        text: str,
        *,
        hide_parent: bool = False,
    ) -> None:
        super().__init__(text)
        self.state = state
        self.layer = layer
        self.hide_parent = hide_parent
        self._parent_was_visible: bool | None = None
        self._previous_current = -1
        self._position: int | None = None

    def redo(self) -> None:
        self._previous_current = self.state.current_id
        parent = self.layer.parent_id
        if self.hide_parent and parent is not None and self.state.has_layer(parent):
            self._parent_was_visible = self.state.layer(parent).visible
            self.state.set_visible(parent, False)
        self.state.insert_layer(self.layer, self._position)

    def undo(self) -> None:
        if self.state.has_layer(self.layer.id):
            _, self._position = self.state.remove_layer(self.layer.id)
        parent = self.layer.parent_id
        if (
            self._parent_was_visible is not None
            and parent is not None
            and self.state.has_layer(parent)
        ):
            self.state.set_visible(parent, self._parent_was_visible)
        if self.state.has_layer(self._previous_current):
            self.state.set_current(self._previous_current)


class RemoveLayerCommand(QUndoCommand):
    """Remove a layer from the session (undo puts the same layer back where it was)."""

    def __init__(self, state: SessionState, layer_id: int) -> None:
        self.state = state
        self.layer = state.layer(layer_id)
        super().__init__(f"Remove layer '{self.layer.name}'")
        self._position = state.position(layer_id)

    def redo(self) -> None:
        if self.state.has_layer(self.layer.id):
            _, self._position = self.state.remove_layer(self.layer.id)

    def undo(self) -> None:
        self.state.insert_layer(self.layer, self._position)


class ReplaceCloudCommand(QUndoCommand):
    """Give a layer a new version of its cloud (e.g. with a new field)."""

    def __init__(self, state: SessionState, layer_id: int, cloud: PointCloud, text: str) -> None:
        super().__init__(text)
        self.state = state
        self.layer_id = layer_id
        self.new_cloud = cloud
        self.old_cloud = state.layer(layer_id).cloud

    def redo(self) -> None:
        self.state.replace_cloud(self.layer_id, self.new_cloud)

    def undo(self) -> None:
        self.state.replace_cloud(self.layer_id, self.old_cloud)

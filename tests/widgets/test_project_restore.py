"""Opening a damaged project never costs the open work: the whole project is checked first.

A bad value anywhere in a saved state (class colours, hidden classes, point size, layer
entries, parameters) or a bad layer file is refused with a ProjectError naming the folder
and the key, shown as a dialog, and the session (layers, undo stack, colours, history)
stays exactly as it was.
"""

from __future__ import annotations

import copy
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.state import BUILDING_CLASS_FIELD, SavedState, SessionState, check_project_state
from processing.cloud import PointCloud
from processing.errors import ProjectError
from processing.io import write_scan
from processing.project import PROJECT_FILE, Project, save_project
from tests.widgets.conftest import wait_idle


def _cloud(n: int, name: str, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    labels = rng.choice([64, 65], n).astype(np.int32)
    return PointCloud(
        rng.random((n, 3)) * 5,
        fields={BUILDING_CLASS_FIELD: labels},
        class_names={BUILDING_CLASS_FIELD: {64: "Base", 65: "Wall"}},
        name=name,
    )


def _saved_state() -> tuple[tuple[PointCloud, ...], dict]:
    state = SessionState()
    a = state.add_cloud(_cloud(120, "a", 1))
    b = state.add_cloud(_cloud(80, "b", 2), parent_id=a.id, operation="voxel")
    state.set_visible(a.id, False)
    state.set_class_colour(BUILDING_CLASS_FIELD, 65, (10, 20, 30))
    state.set_class_visible(BUILDING_CLASS_FIELD, 64, False)
    state.set_parameters("ransac", distance_threshold=0.03, height_thresholds=[0.5, 2.5, 4.0])
    state.set_point_size(5)
    state.record({"operation": "voxel", "layer": "b"})
    return (a.cloud, b.cloud), json.loads(json.dumps(state.to_project_state()))


def _session_snapshot(state: SessionState) -> tuple:
    return (
        [(layer.id, layer.cloud, layer.visible, layer.colour_by) for layer in state.layers],
        state.current_id,
        state.point_size,
        state.class_colours(BUILDING_CLASS_FIELD, [64, 65]),
        state.hidden_classes(BUILDING_CLASS_FIELD),
        state.all_parameters(),
        state.history,
    )


BAD_STATES = [
    ("point_size", "big", "'point_size'"),
    ("point_size", math.nan, "'point_size'"),
    ("point_size", -3, "'point_size'"),
    ("point_size", 1e300, "'point_size'"),
    ("point_size", True, "'point_size'"),
    ("class_colours", [1, 2, 3], "'class_colours'"),
    ("class_colours", {BUILDING_CLASS_FIELD: {"65": "#12345"}}, "'class_colours'"),
    ("class_colours", {BUILDING_CLASS_FIELD: {"65": [300, 0, 0]}}, "'class_colours'"),
    ("class_colours", {BUILDING_CLASS_FIELD: {"wall": "#102030"}}, "'class_colours'"),
    ("class_colours", {BUILDING_CLASS_FIELD: {"1" * 40: "#102030"}}, "'class_colours'"),
    ("class_colours", {BUILDING_CLASS_FIELD: "#102030"}, "'class_colours'"),
    ("hidden_classes", {BUILDING_CLASS_FIELD: ["64"]}, "'hidden_classes'"),
    ("hidden_classes", {BUILDING_CLASS_FIELD: 64}, "'hidden_classes'"),
    ("hidden_classes", {BUILDING_CLASS_FIELD: [1.5]}, "'hidden_classes'"),
    ("hidden_classes", {BUILDING_CLASS_FIELD: list(range(200_000))}, "'hidden_classes'"),
    ("hidden_classes", {BUILDING_CLASS_FIELD: [2**70]}, "'hidden_classes'"),
    ("hidden_classes", "all", "'hidden_classes'"),
    ("layers", [{}], "'layers' has 1 entries"),
    ("layers", "both", "'layers'"),
    ("current", 7, "'current'"),
    ("current", "b", "'current'"),
    ("history", {"a": 1}, "'history'"),
    ("history", [1, 2], "'history'"),
    ("parameters", [], "'parameters'"),
    ("parameters", {"ransac": {"min_inliers": "many"}}, "ransac.min_inliers"),
    ("parameters", {"ransac": {"min_inliers": 10**12}}, "ransac.min_inliers"),
    ("parameters", {"ransac": {"distance_threshold": math.inf}}, "ransac.distance_threshold"),
    ("parameters", {"ransac": {"height_thresholds": [0.5, "x"]}}, "ransac.height_thresholds"),
    ("parameters", {"ransac": {"live_preview": "yes"}}, "ransac.live_preview"),
    ("parameters", {"ransac": {"units": "furlong"}}, "ransac.units"),
    ("parameters", {"risk": []}, "section 'risk'"),
    ("version", 2, "version 2"),
]


def test_a_bad_state_value_is_refused_and_the_session_is_untouched(qtbot):
    state = SessionState()
    state.add_cloud(_cloud(30, "open work"))
    state.set_point_size(3)
    state.set_class_colour(BUILDING_CLASS_FIELD, 65, (1, 2, 3))
    state.record({"operation": "open"})
    before = _session_snapshot(state)
    # One session for every case (not one test each): the GUI fixtures cost more than a check.
    for key, value, message in BAD_STATES:
        clouds, saved = _saved_state()
        saved[key] = value
        with pytest.raises(ProjectError, match=f"Cannot open project /p/survey: .*{message}"):
            state.restore_project(clouds, saved, Path("/p/survey"))
        assert _session_snapshot(state) == before, (key, value)


BAD_LAYER_ENTRIES = [
    ({"visible": "no"}, "visible"),
    ({"colour_by": 3}, "colour_by"),
    ({"operation": ["x"]}, "operation"),
    ({"parent": 1}, "names itself"),
    ({"parent": 5}, "parent"),
    ({"parent": -1}, "parent"),
    ({"parent": True}, "parent"),
    ({"name": 5}, "name"),
]


def test_bad_layer_entries_are_refused(qtbot):
    for entry, message in BAD_LAYER_ENTRIES:
        clouds, saved = _saved_state()
        saved["layers"][1].update(entry)
        with pytest.raises(ProjectError, match=f"'layers' entry 1 .*{message}"):
            check_project_state(saved, clouds)


def test_a_good_state_restores_and_unknown_keys_are_ignored(qtbot):
    clouds, saved = _saved_state()
    saved["written_by"] = "BuildScan 9"
    saved["parameters"]["future_tool"] = {"x": 1}
    saved["parameters"]["ransac"]["future_key"] = "y"
    state = SessionState()
    state.restore_project(clouds, saved)
    assert [layer.name for layer in state.layers] == ["a", "b"]
    assert [layer.visible for layer in state.layers] == [False, True]
    assert state.layers[1].parent_id == state.layers[0].id
    assert state.point_size == 5
    assert state.class_colour(BUILDING_CLASS_FIELD, 65) == (10, 20, 30)
    assert state.hidden_classes(BUILDING_CLASS_FIELD) == {64}
    assert state.parameters("ransac")["height_thresholds"] == [0.5, 2.5, 4.0]
    assert "future_key" not in state.parameters("ransac")
    assert state.history == [{"operation": "voxel", "layer": "b"}]


def test_a_parent_saved_after_its_child_is_linked(qtbot):
    clouds, saved = _saved_state()
    saved["layers"][0]["parent"] = 1
    saved["layers"][1]["parent"] = None
    state = SessionState()
    state.restore_project(clouds, saved)
    assert state.layers[0].parent_id == state.layers[1].id


# --- the campaign: random edits of a saved state ------------------------------------------------
_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.sampled_from(["#102030", "102030", "#zzzzzz", "@height", "65", "-1", "", "m"]),
)
_values = st.recursive(
    _scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=5), inner, max_size=4)
    ),
    max_leaves=10,
)


def _mutate(data, state: dict) -> dict:
    parent, key, node = None, None, state
    while isinstance(node, dict | list) and node and data.draw(st.booleans()):
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        key = data.draw(st.sampled_from(keys))
        parent, node = node, node[key]
    if parent is None:
        return state
    operation = data.draw(st.sampled_from(["delete", "replace", "wrap", "huge", "add"]))
    if operation == "delete":
        del parent[key]
    elif operation == "replace":
        parent[key] = data.draw(_values)
    elif operation == "wrap":
        parent[key] = [node] if data.draw(st.booleans()) else {"x": node}
    elif operation == "huge":
        parent[key] = data.draw(st.sampled_from([10**30, 1e308, -1e308, math.nan, "x" * 20_000]))
    elif isinstance(parent, dict):
        parent[data.draw(st.text(max_size=5))] = data.draw(_values)
    else:
        parent.append(data.draw(_values))
    return state


@settings(
    derandomize=True,
    deadline=None,
    max_examples=200,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_random_edits_of_a_saved_state_restore_or_raise_a_project_error(qtbot, data):
    clouds, saved = _saved_state()
    for _ in range(data.draw(st.integers(1, 4))):
        saved = _mutate(data, saved)
    original = copy.deepcopy(saved)
    try:
        checked = check_project_state(saved, clouds, Path("/p/survey"))
    except ProjectError as error:
        assert str(error).startswith("Cannot open project /p/survey: ")
        return
    assert isinstance(checked, SavedState)
    assert json.dumps(saved) == json.dumps(original)  # the check never edits its input
    state = SessionState()
    state.restore_project(clouds, checked)
    assert len(state.layers) == len(clouds)
    assert 1 <= state.point_size <= 20


# --- the window -------------------------------------------------------------------------------
def _damage_state(key, value):
    def damage(folder: Path) -> None:
        document = json.loads((folder / PROJECT_FILE).read_text())
        document["state"][key] = value
        (folder / PROJECT_FILE).write_text(json.dumps(document))

    return damage


def _link_layer_outside(folder: Path) -> None:
    outside = folder.parent / "outside.npz"
    shutil.copy(folder / "layer_000.npz", outside)
    (folder / "layer_000.npz").unlink()
    (folder / "layer_000.npz").symlink_to(outside)


def _nest_deeply(folder: Path) -> None:
    text = (folder / PROJECT_FILE).read_text()
    deep = "[" * 100_000 + "]" * 100_000
    (folder / PROJECT_FILE).write_text(text.replace('"history": [', f'"history": [{deep}, ', 1))


def _swap_layers(folder: Path) -> None:
    (folder / "layer_000.npz").rename(folder / "swap.tmp")
    (folder / "layer_001.npz").rename(folder / "layer_000.npz")
    (folder / "swap.tmp").rename(folder / "layer_001.npz")


WINDOW_DAMAGE = [
    ("point_size", _damage_state("point_size", "big")),
    ("class_colours", _damage_state("class_colours", {BUILDING_CLASS_FIELD: {"65": 7}})),
    ("hidden_classes", _damage_state("hidden_classes", {BUILDING_CLASS_FIELD: ["x"]})),
    ("outside the project folder", _link_layer_outside),
    ("nests too deeply", _nest_deeply),
    ("layer_000.npz is inconsistent", _swap_layers),
]


def test_opening_damaged_projects_shows_a_dialog_and_keeps_the_open_work(qtbot, window, tmp_path):
    scan = tmp_path / "work.ply"
    write_scan(_cloud(500, "work", 3), scan)
    window.open_files([scan])
    qtbot.waitUntil(lambda: len(window.state.layers) == 1, timeout=30_000)
    wait_idle(qtbot, window)
    window.state.set_point_size(6)
    window.state.set_class_colour(BUILDING_CLASS_FIELD, 65, (1, 2, 3))
    stack = window.controller.undo_stack
    undo_before = (stack.count(), stack.index(), [stack.text(i) for i in range(stack.count())])
    assert undo_before[0] >= 1  # the open is on the undo stack
    session_before = _session_snapshot(window.state)

    clouds, saved = _saved_state()
    for index, (message, damage) in enumerate(WINDOW_DAMAGE):
        folder = tmp_path / f"damaged_{index}" / "survey"
        folder.parent.mkdir()
        save_project(folder, Project(layers=clouds, state=saved))
        damage(folder)
        window.last_error = None
        window.controller.open_project(folder)
        qtbot.waitUntil(lambda: window.last_error is not None, timeout=30_000)
        wait_idle(qtbot, window)
        title, text = window.last_error
        assert title == "BuildScan", text  # an expected failure, not an "unexpected error"
        assert str(folder) in text and message in text
        assert text.startswith(("Cannot open project", "Layer file")), text  # said once
        assert window.message_box is not None and window.message_box.isVisible()
        assert window.message_box.text() == text
        window.message_box.close()
        assert _session_snapshot(window.state) == session_before
        assert (stack.count(), stack.index(), [stack.text(i) for i in range(stack.count())]) == (
            undo_before
        )
        assert window.controller.project_folder is None
    # The open layer is still drawn and the undo stack still works on it.
    assert window.viewport.has_cloud(window.state.layers[0].id)
    stack.undo()
    assert window.state.layers == []

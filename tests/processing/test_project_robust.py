"""Damaged, hostile and inconsistent project folders: refused with a ProjectError, never more.

Opening a project reads a JSON document and NumPy archives that anyone may have edited,
truncated or planted. Whatever is in the folder, ``load_project`` either returns a usable
project or raises :class:`ProjectError` naming the folder or file; it never reads files
outside the folder, runs pickled code or allocates what a small file merely declares.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import processing.project as project_module
from processing.cloud import PointCloud
from processing.errors import ProjectError
from processing.project import PROJECT_FILE, Project, load_project, save_project


def _layer(n: int, name: str, seed: int) -> PointCloud:
    rng = np.random.default_rng(seed)
    return PointCloud.from_global(
        rng.random((n, 3)) * 10 + [512_000.0, 5_432_000.0, 80.0],
        fields={
            "intensity": rng.random(n).astype(np.float32),
            "building_class": rng.choice([1, 2, 65], n).astype(np.int16),
        },
        class_names={"building_class": {1: "Unassigned", 65: "Wall"}},
        name=name,
        source=f"/scans/{name}.laz",
    )


STATE = {
    "version": 1,
    "layers": [
        {"name": "a", "visible": True, "colour_by": "building_class", "operation": "open"},
        {"name": "b", "visible": False, "colour_by": "@height", "operation": "voxel", "parent": 0},
    ],
    "current": 1,
    "point_size": 3.0,
    "parameters": {"ransac": {"distance_threshold": 0.05, "height_thresholds": [0.5, 3.2]}},
    "class_colours": {"building_class": {"65": "#0072b2"}},
    "hidden_classes": {"building_class": [1]},
    "history": [{"operation": "open", "layer": "a"}],
}


def _save(folder: Path) -> Path:
    layers = (_layer(40, "a", 1), _layer(25, "b", 2))
    return save_project(folder, Project(layers=layers, state=STATE))


@pytest.fixture
def saved(tmp_path) -> Path:
    return _save(tmp_path / "survey")


def _document(folder: Path) -> dict:
    return json.loads((folder / PROJECT_FILE).read_text())


def _write_document(folder: Path, document) -> None:
    (folder / PROJECT_FILE).write_text(json.dumps(document))


# --- files outside the folder ------------------------------------------------------------------
def test_a_layer_file_symlinked_out_of_the_folder_is_refused(saved, tmp_path):
    elsewhere = tmp_path / "elsewhere.npz"
    shutil.copy(saved / "layer_000.npz", elsewhere)
    (saved / "layer_000.npz").unlink()
    (saved / "layer_000.npz").symlink_to(elsewhere)
    with pytest.raises(ProjectError, match="layer_000.npz leads to .*outside the project folder"):
        load_project(saved)


def test_a_symlinked_project_json_out_of_the_folder_is_refused(saved, tmp_path):
    elsewhere = tmp_path / "elsewhere.json"
    shutil.copy(saved / PROJECT_FILE, elsewhere)
    (saved / PROJECT_FILE).unlink()
    (saved / PROJECT_FILE).symlink_to(elsewhere)
    with pytest.raises(ProjectError, match="outside the project folder"):
        load_project(saved)


def test_links_inside_the_folder_and_a_linked_folder_still_open(saved, tmp_path):
    # A link that stays inside the project is harmless, as is opening through a linked folder.
    os.rename(saved / "layer_001.npz", saved / "kept.npz")
    (saved / "layer_001.npz").symlink_to("kept.npz")
    (tmp_path / "link").symlink_to(saved)
    project = load_project(tmp_path / "link")
    assert [len(layer) for layer in project.layers] == [40, 25]


def test_a_layer_that_is_a_folder_or_a_pipe_is_refused(saved):
    (saved / "layer_000.npz").unlink()
    (saved / "layer_000.npz").mkdir()
    with pytest.raises(ProjectError, match="layer_000.npz is not a regular file"):
        load_project(saved)
    (saved / "layer_000.npz").rmdir()
    os.mkfifo(saved / "layer_000.npz")
    # Reading a pipe would block forever: it must be refused without opening it.
    with pytest.raises(ProjectError, match="layer_000.npz is not a regular file"):
        load_project(saved)


@pytest.mark.parametrize(
    "name", ["../x.npz", "/etc/passwd", "sub/layer.npz", "..\\x.npz", "a\x00.npz", "..", "."]
)
def test_layer_names_with_paths_are_refused(saved, name):
    document = _document(saved)
    document["layers"][0]["file"] = name
    _write_document(saved, document)
    with pytest.raises(ProjectError, match="points outside it"):
        load_project(saved)


# --- project.json that is not a project state --------------------------------------------------
def test_deeply_nested_json_is_refused_as_damaged(saved):
    text = (saved / PROJECT_FILE).read_text()
    deep = "[" * 200_000 + "]" * 200_000
    (saved / PROJECT_FILE).write_text(text.replace('"history": [', f'"history": [{deep}, ', 1))
    with pytest.raises(ProjectError, match="nests too deeply"):
        load_project(saved)


def test_moderately_nested_json_is_refused_before_anything_recurses_over_it(saved):
    document = _document(saved)
    document["state"]["history"] = [{"deep": json.loads("[" * 500 + "]" * 500)}]
    _write_document(saved, document)
    with pytest.raises(ProjectError, match="nests more than 64 levels"):
        load_project(saved)


def test_an_oversized_project_json_is_refused_without_parsing_it(saved, monkeypatch):
    monkeypatch.setattr(project_module, "MAX_PROJECT_JSON_BYTES", 4096)
    document = _document(saved)
    document["state"]["history"] = [{"note": "x" * 5000}]
    _write_document(saved, document)
    with pytest.raises(ProjectError, match="project.json is larger than"):
        load_project(saved)


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_are_not_json(saved, literal):
    text = (saved / PROJECT_FILE).read_text()
    (saved / PROJECT_FILE).write_text(text.replace('"point_size": 3.0', f'"point_size": {literal}'))
    with pytest.raises(ProjectError, match="not valid JSON"):
        load_project(saved)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.update(version=True), "version True"),
        (lambda d: d.update(version=1.0), "version 1.0"),
        (lambda d: d.pop("layers"), "'layers'.*malformed"),
        (lambda d: d.update(state=[1, 2]), "'state'.*malformed"),
        (lambda d: d["layers"][0].update(points=-5), "'points' of layer entry 0"),
        (lambda d: d["layers"][0].update(points=True), "'points' of layer entry 0"),
        (lambda d: d["layers"][0].update(name=7), "'name' of layer entry 0"),
        (lambda d: d["layers"][0].update(fields="rgb"), "'fields' of layer entry 0"),
        (lambda d: d["layers"][0].update(source=["x"]), "'source' of layer entry 0"),
        (lambda d: d["layers"][1].update(file="layer_000.npz"), "listed twice"),
        (lambda d: d["layers"][0].update(points=41), "holds 40 points where project.json"),
        (lambda d: d["layers"][0].update(fields=["rgb"]), "holds the fields"),
    ],
)
def test_wrong_types_and_inconsistent_entries_are_refused(saved, change, message):
    document = _document(saved)
    change(document)
    _write_document(saved, document)
    with pytest.raises(ProjectError, match=message):
        load_project(saved)


def test_unknown_keys_are_ignored(saved):
    document = _document(saved)
    document["written_by"] = "BuildScan 9"
    document["layers"][0]["checksum"] = "abc"
    _write_document(saved, document)
    assert [len(layer) for layer in load_project(saved).layers] == [40, 25]


# --- layer archives ----------------------------------------------------------------------------
def test_swapped_layer_files_are_refused(saved):
    os.rename(saved / "layer_000.npz", saved / "tmp.npz")
    os.rename(saved / "layer_001.npz", saved / "layer_000.npz")
    os.rename(saved / "tmp.npz", saved / "layer_001.npz")
    with pytest.raises(ProjectError, match="layer_000.npz is inconsistent"):
        load_project(saved)


def _npz_bytes(arrays: dict) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _declare_shape(data: bytes, member: str, old: str, new: str) -> bytes:
    """The archive with ``member``'s header saying ``new`` where it said ``old`` (same length)."""
    source = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as target:
        for info in source.infolist():
            payload = source.read(info)
            if info.filename == member:
                payload = payload.replace(old.encode(), new.encode().ljust(len(old)), 1)
            target.writestr(info.filename, payload)
    return out.getvalue()


def test_a_layer_declaring_a_huge_array_is_refused_before_allocating(saved):
    small = _npz_bytes({"points": np.zeros((40, 3)), "shift": np.zeros(3)})
    bomb = _declare_shape(small, "points.npy", "(40, 3)", "(4000000000, 3)")
    (saved / "layer_000.npz").write_bytes(bomb)
    with pytest.raises(ProjectError, match="layer_000.npz is corrupt.*declares 96000000000 bytes"):
        load_project(saved)


def test_a_compressed_layer_that_unpacks_far_beyond_its_size_is_refused(saved, monkeypatch):
    monkeypatch.setattr(project_module, "LAYER_UNPACKED_FLOOR", 1024)
    np.savez_compressed(
        saved / "layer_000.npz",
        points=np.zeros((100_000, 3)),
        shift=np.zeros(3),
    )
    with pytest.raises(ProjectError, match="layer_000.npz is damaged: it declares 2400"):
        load_project(saved)


class _Payload:
    """Pickles to a call that leaves a marker file: proof that code ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_pickled_payload_in_a_layer_never_runs(saved, tmp_path):
    marker = tmp_path / "ran"
    payload = np.empty(40, dtype=object)
    payload[:] = [_Payload(marker)] * 40
    np.savez(
        saved / "layer_000.npz",
        points=np.zeros((40, 3)),
        shift=np.zeros(3),
        intensity=payload,
        building_class=np.zeros(40, np.int16),
    )
    with pytest.raises(ProjectError, match="pickled Python objects"):
        load_project(saved)
    assert not marker.exists()


@pytest.mark.parametrize(
    ("arrays", "message"),
    [
        ({"points": np.full((40, 3), np.nan), "shift": np.zeros(3)}, "NaN or infinite"),
        ({"points": np.zeros((40, 3)), "shift": np.array([np.inf, 0, 0])}, "not finite"),
        ({"points": np.zeros((40, 2)), "shift": np.zeros(3)}, "expected \\(N, 3\\)"),
        ({"points": np.array(["1"] * 120).reshape(40, 3), "shift": np.zeros(3)}, "'points' is"),
        ({"points": np.zeros((40, 3)), "shift": np.zeros(2)}, "'shift' is"),
        ({"points": np.zeros((40, 3)), "shift": np.zeros(3), "name": np.zeros(2)}, "'name'"),
        ({"points": np.zeros((40, 3)), "shift": np.zeros(3), "f": np.array(["a"] * 40)}, "field"),
        (
            {
                "points": np.zeros((40, 3)),
                "shift": np.zeros(3),
                "class_names": np.array("[" * 100_000 + "]" * 100_000),
            },
            "layer_000.npz is damaged",
        ),
    ],
)
def test_layer_archives_with_bad_arrays_are_refused(saved, arrays, message):
    document = _document(saved)
    document["layers"][0].pop("fields")
    _write_document(saved, document)
    np.savez(saved / "layer_000.npz", **arrays)
    with pytest.raises(ProjectError, match=message):
        load_project(saved)


# --- the campaign: random damage gives a project or a ProjectError -----------------------------
@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return _save(tmp_path_factory.mktemp("pristine") / "survey")


def _check_outcome(folder: Path) -> None:
    try:
        project = load_project(folder)
    except ProjectError as error:
        assert str(error).startswith(("Cannot open project", "Layer file")), str(error)
        assert str(folder) in str(error)
        return
    assert isinstance(project.state, dict)
    for layer in project.layers:
        assert isinstance(layer, PointCloud)
        assert np.isfinite(layer.points).all() and np.isfinite(layer.shift).all()


def _copy(pristine: Path) -> Path:
    folder = Path(tempfile.mkdtemp(prefix="project-fuzz-")) / "survey"
    shutil.copytree(pristine, folder)
    return folder


_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(["layer_000.npz", "layer_001.npz", "../layer_000.npz", "", "#zzzzzz"]),
)
_values = st.recursive(
    _scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)


DEEP = "<deeply nested>"


def _mutate_json(data, document):
    """One random edit somewhere in the document: delete, replace, nest or blow up a value."""
    parent, key = None, None
    node = document
    while isinstance(node, dict | list) and node and data.draw(st.booleans()):
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        key = data.draw(st.sampled_from(keys))
        parent, node = node, node[key]
    operation = data.draw(st.sampled_from(["delete", "replace", "nest", "huge", "add"]))
    if parent is None:
        return (data.draw(_values) if operation == "replace" else document), None
    if operation == "delete":
        del parent[key]
    elif operation == "replace":
        parent[key] = data.draw(_values)
    elif operation == "nest":
        depth = data.draw(st.sampled_from([2, 70, 3000]))
        # Written as text: json.dumps itself cannot encode thousands of levels.
        parent[key] = DEEP
        return document, "[" * depth + json.dumps(node, allow_nan=True) + "]" * depth
    elif operation == "huge":
        parent[key] = data.draw(
            st.sampled_from([10**400, 1e308, -1e308, math.nan, [0] * 200_000, "x" * 100_000])
        )
    elif isinstance(parent, dict):
        parent[data.draw(st.text(max_size=6))] = data.draw(_values)
    else:
        parent.append(data.draw(_values))
    return document, None


@settings(
    derandomize=True,
    deadline=None,
    max_examples=100,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_random_edits_of_project_json_give_a_project_or_a_project_error(pristine, data):
    folder = _copy(pristine)
    try:
        document = _document(folder)
        nested = []
        for _ in range(data.draw(st.integers(1, 3))):
            document, deep = _mutate_json(data, document)
            nested.append(deep)
        text = json.dumps(document, allow_nan=True)
        for deep in filter(None, nested):
            text = text.replace(json.dumps(DEEP), deep, 1)
        if data.draw(st.booleans()):
            cut = data.draw(st.integers(0, len(text)))
            text = text[:cut] + data.draw(st.text(max_size=3)) + text[cut + 1 :]
        (folder / PROJECT_FILE).write_text(text)
        _check_outcome(folder)
    finally:
        shutil.rmtree(folder.parent, ignore_errors=True)


@settings(
    derandomize=True,
    deadline=None,
    max_examples=100,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_random_damage_to_layer_files_gives_a_project_or_a_project_error(pristine, data):
    folder = _copy(pristine)
    must_refuse = False
    try:
        for _ in range(data.draw(st.integers(1, 2))):
            layer = folder / data.draw(st.sampled_from(["layer_000.npz", "layer_001.npz"]))
            damage = data.draw(st.sampled_from(["truncate", "flip", "swap", "link", "delete"]))
            if layer.is_symlink() or not layer.is_file():
                continue  # already replaced by a link (perhaps to /dev/zero) or deleted
            content = bytearray(layer.read_bytes())
            if damage == "truncate":
                layer.write_bytes(content[: data.draw(st.integers(0, len(content)))])
            elif damage == "flip":
                for _ in range(data.draw(st.integers(1, 8)) if content else 0):
                    position = data.draw(st.integers(0, len(content) - 1))
                    content[position] ^= 1 << data.draw(st.integers(0, 7))
                layer.write_bytes(bytes(content))
            elif damage == "swap":
                other = folder / (
                    "layer_001.npz" if layer.name == "layer_000.npz" else "layer_000.npz"
                )
                if other.exists():
                    os.rename(layer, folder / "swap.tmp")
                    os.rename(other, layer)
                    os.rename(folder / "swap.tmp", other)
            elif damage == "link":
                layer.unlink()
                target = data.draw(
                    st.sampled_from(["/dev/zero", "../..", "layer_001.npz", "outside"])
                )
                if target == "outside":
                    # A real layer, but outside the folder: it must never be read.
                    target = str(pristine / layer.name)
                    must_refuse = True
                layer.symlink_to(target)
            else:
                layer.unlink()
        if must_refuse:
            with pytest.raises(ProjectError):
                load_project(folder)
        else:
            _check_outcome(folder)
    finally:
        shutil.rmtree(folder.parent, ignore_errors=True)


# --- a save killed half-way ------------------------------------------------------------------
_KILL_BETWEEN_RENAMES = """
import os, signal, sys
import processing.project as project
from tests.processing.test_project_robust import _layer, STATE

real_rename = os.rename
renames = []

def rename_then_die(source, target):
    real_rename(source, target)
    renames.append(target)
    if len(renames) == int(sys.argv[2]):
        os.kill(os.getpid(), signal.SIGKILL)  # a power cut, here

project.os.rename = rename_then_die
project.save_project(sys.argv[1], project.Project(layers=(_layer(30, "new", 5),), state=STATE))
"""


@pytest.mark.parametrize("renames_before_the_kill", [1, 2])
def test_a_save_killed_between_its_renames_loses_neither_project_nor_notes(
    saved, renames_before_the_kill
):
    import subprocess
    import sys

    (saved / "notes.txt").write_text("site visit 3")
    root = Path(__file__).resolve().parents[2]
    process = subprocess.run(
        [sys.executable, "-c", _KILL_BETWEEN_RENAMES, str(saved), str(renames_before_the_kill)],
        cwd=root, capture_output=True, timeout=120,
    )  # fmt: skip
    assert process.returncode == -9, process.stderr
    # Killed after the first rename the project exists only under a hidden side name;
    # after the second the new project is in place and the notes are still aside.
    assert saved.exists() == (renames_before_the_kill == 2)
    project = load_project(saved)
    names = [layer.name for layer in project.layers]
    assert names == (["a", "b"] if renames_before_the_kill == 1 else ["new"])
    assert (saved / "notes.txt").read_text() == "site visit 3"
    assert sorted(p.name for p in saved.parent.iterdir()) == ["survey"]  # nothing left aside

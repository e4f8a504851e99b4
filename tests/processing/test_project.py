"""Project folders: lossless round trip, atomic replacement, clear errors on damage."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import processing.project as project_module
from processing.cloud import PointCloud
from processing.errors import ProjectError
from processing.io import read_scan
from processing.project import PROJECT_FILE, Project, load_project, save_project


def _survey_layer(seed: int, name: str) -> PointCloud:
    rng = np.random.default_rng(seed)
    n = 500
    global_points = rng.random((n, 3)) * 30 + [512_345.678, 5_432_109.876, 87.5]
    return PointCloud.from_global(
        global_points,
        fields={
            "rgb": rng.integers(0, 256, (n, 3)).astype(np.uint8),
            "intensity": rng.random(n).astype(np.float32),
            "classification": rng.integers(0, 7, n).astype(np.uint8),
            "building_class": rng.choice([1, 2, 65], n).astype(np.int16),
            "normals": rng.normal(size=(n, 3)),
            "keep": rng.random(n) < 0.5,
        },
        class_names={"building_class": {1: "Unassigned", 2: "Floor / ground", 65: "Wall"}},
        name=name,
        source=f"/scans/{name}.laz",
    )


STATE = {
    "layers": [
        {"visible": True, "colouring": "rgb", "point_size": 2.0},
        {"visible": False, "colouring": "field:building_class", "point_size": 4},
    ],
    "parameters": {"ransac": {"distance_threshold": 0.05, "heights": [0.5, 3.2]}},
    "class_colours": {"building_class": {"65": [0, 114, 178]}},
    "history": ["read a.laz", "voxel 0.01", "planes"],
}


def _assert_same_cloud(loaded: PointCloud, original: PointCloud) -> None:
    assert loaded.name == original.name
    assert loaded.source == original.source
    np.testing.assert_array_equal(loaded.shift, original.shift)
    np.testing.assert_array_equal(loaded.points, original.points)
    np.testing.assert_array_equal(loaded.global_points, original.global_points)
    assert list(loaded.fields) == list(original.fields)
    for key, values in original.fields.items():
        assert loaded.fields[key].dtype == values.dtype
        np.testing.assert_array_equal(loaded.fields[key], values)
    assert loaded.class_names == original.class_names


def test_round_trip_keeps_layers_in_order_with_shift_fields_class_names_and_state(tmp_path):
    layers = (_survey_layer(1, "north"), _survey_layer(2, "south"), PointCloud(np.zeros((0, 3))))
    seen: list[float] = []
    folder = save_project(
        tmp_path / "survey",
        Project(layers=layers, state=STATE),
        progress=lambda f, m: seen.append(f),
    )
    assert folder == (tmp_path / "survey").absolute()
    assert seen[-1] == 1.0

    loaded = load_project(tmp_path / "survey")
    assert loaded.state == STATE
    assert len(loaded.layers) == 3
    for got, want in zip(loaded.layers, layers, strict=True):
        _assert_same_cloud(got, want)
    assert loaded.layers[0].shift.tolist() != [0.0, 0.0, 0.0]
    document = json.loads((folder / PROJECT_FILE).read_text())
    assert document["version"] == 1
    assert [layer["name"] for layer in document["layers"]] == ["north", "south", ""]
    # Only the project files and no leftovers of the atomic swap.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["survey"]


def test_layer_archives_need_no_pickle_and_open_as_npz_scans(tmp_path):
    layer = _survey_layer(3, "a")
    folder = save_project(tmp_path / "p", Project(layers=(layer,)))
    with np.load(folder / "layer_000.npz", allow_pickle=False) as archive:
        assert {"points", "shift", "class_names", "name", "rgb"} <= set(archive.files)
        assert archive["points"].dtype == np.float64
        assert json.loads(str(archive["class_names"]))["building_class"]["65"] == "Wall"
    scan = read_scan(folder / "layer_000.npz")
    np.testing.assert_array_equal(scan.global_points, layer.global_points)
    np.testing.assert_array_equal(scan.fields["building_class"], layer.fields["building_class"])


def test_saving_again_replaces_the_project_and_keeps_the_users_files(tmp_path):
    folder = tmp_path / "p"
    save_project(folder, Project(layers=(_survey_layer(1, "a"), _survey_layer(2, "b"))))
    (folder / "notes.txt").write_text("site visit 3 May")
    save_project(folder, Project(layers=(_survey_layer(4, "c"),), state={"v": 2}))

    loaded = load_project(folder)
    assert [layer.name for layer in loaded.layers] == ["c"]
    assert loaded.state == {"v": 2}
    assert not (folder / "layer_001.npz").exists()
    assert (folder / "notes.txt").read_text() == "site visit 3 May"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p"]


def test_a_failed_save_leaves_the_previous_project_intact(tmp_path, monkeypatch):
    folder = tmp_path / "p"
    original = _survey_layer(1, "original")
    save_project(folder, Project(layers=(original,), state={"v": 1}))

    real_write = project_module._write_layer
    calls = {"n": 0}

    def failing_write(cloud, path):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(28, "No space left on device")
        real_write(cloud, path)

    monkeypatch.setattr(project_module, "_write_layer", failing_write)
    with pytest.raises(ProjectError, match="No space left"):
        save_project(folder, Project(layers=(_survey_layer(2, "x"), _survey_layer(3, "y"))))

    loaded = load_project(folder)
    assert loaded.state == {"v": 1}
    _assert_same_cloud(loaded.layers[0], original)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p"]


def test_a_failed_swap_restores_the_previous_project(tmp_path, monkeypatch):
    folder = tmp_path / "p"
    save_project(folder, Project(layers=(_survey_layer(1, "original"),), state={"v": 1}))
    real_rename = project_module.os.rename

    def rename(src, dst):
        if ".saving-" in str(src):
            raise OSError(13, "Permission denied")
        real_rename(src, dst)

    monkeypatch.setattr(project_module.os, "rename", rename)
    with pytest.raises(ProjectError, match="Permission denied"):
        save_project(folder, Project(layers=(_survey_layer(2, "new"),), state={"v": 2}))
    monkeypatch.undo()
    assert load_project(folder).state == {"v": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p"]


def test_save_refuses_unsafe_targets_and_bad_state(tmp_path):
    foreign = tmp_path / "documents"
    foreign.mkdir()
    (foreign / "thesis.docx").write_text("precious")
    with pytest.raises(ProjectError, match="not a BuildScan project"):
        save_project(foreign, Project())
    assert (foreign / "thesis.docx").read_text() == "precious"
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    with pytest.raises(ProjectError, match="is a file"):
        save_project(a_file, Project())
    with pytest.raises(ProjectError, match="does not exist"):
        save_project(tmp_path / "missing" / "p", Project())
    with pytest.raises(ProjectError, match="not JSON"):
        save_project(tmp_path / "p", Project(state={"array": np.zeros(2)}))
    assert not (tmp_path / "p").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    save_project(empty, Project(state={"ok": True}))
    assert load_project(empty).state == {"ok": True}


def _saved(tmp_path: Path) -> Path:
    return save_project(tmp_path / "p", Project(layers=(_survey_layer(1, "a"),), state={"v": 1}))


def test_missing_folder_or_json_gives_a_clear_error(tmp_path):
    with pytest.raises(ProjectError, match="does not exist"):
        load_project(tmp_path / "nowhere")
    (tmp_path / "bare").mkdir()
    with pytest.raises(ProjectError, match="has no project.json"):
        load_project(tmp_path / "bare")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{ not json", "not valid JSON"),
        ('{"format": "something-else", "version": 1}', "not a BuildScan project"),
        ('{"format": "buildscan-project", "version": 99, "layers": []}', "version 99"),
        ('{"format": "buildscan-project", "version": 1, "layers": {}}', "malformed"),
        (
            '{"format": "buildscan-project", "version": 1, "layers": [{"file": "../x.npz"}]}',
            "outside",
        ),
    ],
)
def test_corrupt_project_json_gives_a_clear_error(tmp_path, content, message):
    folder = _saved(tmp_path)
    (folder / PROJECT_FILE).write_text(content)
    with pytest.raises(ProjectError, match=message):
        load_project(folder)


def test_missing_or_corrupt_layer_file_gives_a_clear_error(tmp_path):
    folder = _saved(tmp_path)
    layer = folder / "layer_000.npz"
    good = layer.read_bytes()
    layer.write_bytes(good[: len(good) // 2])
    with pytest.raises(ProjectError, match="layer_000.npz is corrupt"):
        load_project(folder)
    layer.write_bytes(b"")
    with pytest.raises(ProjectError, match="layer_000.npz"):
        load_project(folder)
    layer.unlink()
    with pytest.raises(ProjectError, match="layer_000.npz is missing"):
        load_project(folder)


def test_layer_archive_with_pickled_or_inconsistent_data_is_rejected(tmp_path):
    folder = _saved(tmp_path)
    layer = folder / "layer_000.npz"
    np.savez(
        layer, points=np.zeros((3, 3)), shift=np.zeros(3), **{"field:x": np.array([{}, {}, {}])}
    )
    with pytest.raises(ProjectError, match="layer_000.npz"):
        load_project(folder)
    np.savez(layer, points=np.zeros((3, 3)), **{"field:x": np.zeros(3)})
    with pytest.raises(ProjectError, match="no global shift"):
        load_project(folder)
    np.savez(layer, points=np.zeros((3, 3)), shift=np.zeros(3), **{"field:x": np.zeros(2)})
    with pytest.raises(ProjectError, match="inconsistent"):
        load_project(folder)
    np.savez(layer, shift=np.zeros(3))
    with pytest.raises(ProjectError, match="no 'points'"):
        load_project(folder)


def test_a_layer_that_cannot_be_stored_without_pickle_is_refused_and_nothing_changes(tmp_path):
    folder = _saved(tmp_path)
    odd = PointCloud(np.zeros((2, 3)), fields={"note": np.array(["a", "b"])}, name="odd")
    with pytest.raises(ProjectError, match="odd"):
        save_project(folder, Project(layers=(odd,)))
    assert load_project(folder).state == {"v": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p"]

"""`buildscan train` and `buildscan classify`: ASPRS LAS in, same codes out, JSON, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from app import cli  # noqa: E402
from app.cli.constants import COMMANDS  # noqa: E402
from processing.cloud import CLASSIFICATION, RGB, PointCloud  # noqa: E402
from processing.io import read_scan, write_scan  # noqa: E402
from processing.semantic.checkpoint import load_checkpoint  # noqa: E402
from tests.app.cli_helpers import run

GROUND, BUILDING = 2, 6  # ASPRS codes


def airborne_tile(seed: int) -> PointCloud:
    """An ASPRS-classified tile: ground and a flat-roofed building 6 m up, at UTM coordinates."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(0, 40, (1500, 2)), rng.normal(0, 0.03, 1500)]
    roof = np.c_[rng.uniform(12, 24, (500, 2)), 6 + rng.normal(0, 0.03, 500)]
    points = np.r_[ground, roof] + [500_000.0, 4_100_000.0, 20.0]
    labels = np.r_[np.full(1500, GROUND), np.full(500, BUILDING)].astype(np.uint8)
    rgb = np.r_[np.tile([110, 120, 70], (1500, 1)), np.tile([180, 80, 70], (500, 1))]
    return PointCloud.from_global(
        points, fields={CLASSIFICATION: labels, RGB: rgb.astype(np.uint8)}, name=f"tile{seed}"
    )


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    folder = tmp_path_factory.mktemp("semantic")
    tiles = [write_scan(airborne_tile(s), folder / f"tile{s}.las", label_field=CLASSIFICATION)
             for s in (0, 1)]  # fmt: skip
    weights = folder / "asprs.pt"
    code = cli.main(
        [
            "train", *map(str, tiles), "--model", "randlanet", "--epochs", "12", "--batch", "1",
            "--crop", "1024", "--crops-per-epoch", "2", "--voxel", "0.5", "--lr", "0.003",
            "--validation", "0", "--threads", "1", "--out", str(weights), "--json",
        ]
    )  # fmt: skip
    return {"folder": folder, "tiles": tiles, "weights": weights, "code": code}


def test_commands_are_registered():
    assert "classify" in COMMANDS and "train" in COMMANDS


def test_train_on_asprs_las_writes_a_checkpoint_with_its_card(trained, capsys):
    assert trained["code"] == 0
    model = load_checkpoint(trained["weights"])
    assert model.card.table.codes == (GROUND, BUILDING)
    assert model.card.table.names[BUILDING] == "Building"
    assert model.card.training["command"].startswith("python main.py train")
    assert model.card.training["labels_field"] == CLASSIFICATION
    assert len(model.card.training["history"]) == 12


def test_classify_with_the_trained_weights_predicts_the_same_codes(trained, capsys, tmp_path):
    scan = write_scan(airborne_tile(7), tmp_path / "new.las", label_field=CLASSIFICATION)
    out = tmp_path / "labelled.laz"
    code, stdout, err = run(
        capsys, "classify", scan, "--weights", trained["weights"], "--out", out, "--json"
    )
    assert code == 0, err
    result = json.loads(stdout)
    counts = {entry["code"]: entry["points"] for entry in result["classes"]}
    assert set(counts) == {GROUND, BUILDING} and sum(counts.values()) == result["points"] == 2000
    assert result["seconds"] > 0 and result["architecture"] == "randlanet"
    labelled = read_scan(out)
    predicted = np.asarray(labelled.fields[CLASSIFICATION])
    truth = np.asarray(read_scan(scan).fields[CLASSIFICATION])
    assert {
        int(c): int(n) for c, n in zip(*np.unique(predicted, return_counts=True), strict=True)
    } == {c: n for c, n in counts.items() if n}
    assert np.mean(predicted == truth) > 0.95
    np.testing.assert_allclose(labelled.global_points, read_scan(scan).global_points, atol=1e-3)


def test_classify_summary_and_errors_are_one_line(trained, capsys, tmp_path):
    code, stdout, err = run(
        capsys, "classify", trained["tiles"][0], "--weights", trained["weights"]
    )
    assert code == 0, err
    assert "points classified by randlanet" in stdout and "Building" in stdout
    code, _out, err = run(
        capsys, "classify", trained["tiles"][0], "--weights", trained["weights"], "--model",
        "pointnet2",
    )  # fmt: skip
    assert code == 2 and "holds a randlanet model" in err and len(err.strip().splitlines()) == 1
    code, _out, err = run(capsys, "classify", trained["tiles"][0], "--weights", tmp_path / "no.pt")
    assert code == 2 and "no such checkpoint" in err
    code, _out, err = run(capsys, "classify", trained["tiles"][0], "--model", "pointnet2")
    assert code == 2 and "--weights" in err
    code, _out, err = run(
        capsys, "train", trained["tiles"][0], "--labels", "truth", "--out", tmp_path / "w.pt"
    )
    assert code == 2 and "no label field 'truth'" in err
    code, _out, err = run(capsys, "train", trained["tiles"][0], "--out", tmp_path / "w.txt")
    assert code == 2 and ".pt" in err


def test_train_finds_a_ply_label_field_by_itself(tmp_path, capsys):

    rng = np.random.default_rng(4)
    floor = np.c_[rng.uniform(0, 20, (3_000, 2)), rng.normal(0, 0.01, 3_000)]
    wall = np.c_[rng.uniform(0, 20, 1_500), np.full(1_500, 10.0), rng.uniform(0, 6, 1_500)]
    labels = np.r_[np.zeros(3_000, np.int32), np.ones(1_500, np.int32)]
    cloud = PointCloud(np.vstack([floor, wall]), fields={"label": labels}, name="ply")
    path = write_scan(cloud, tmp_path / "labelled.ply")
    code, out, err = run(
        capsys, "train", path, "--epochs", "1", "--batch", "1", "--crop", "512",
        "--crops-per-epoch", "1", "--voxel", "0.5", "--validation", "0", "--threads", "1",
        "--out", tmp_path / "w.pt", "--json",
    )  # fmt: skip
    assert code == 0, err
    card = load_checkpoint(tmp_path / "w.pt").card
    assert card.table.codes == (0, 1) and card.training["labels_field"] == "label"

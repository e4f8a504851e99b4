"""`buildscan make-scenes`: N labelled LAZ files, JSON keys, one-line errors."""

from __future__ import annotations

import json

import numpy as np

from app.cli.constants import COMMANDS
from processing.io import read_scan
from processing.semantic.classes import FACADE_CLASSES, SITE_CLASSES
from processing.semantic.labels import read_labels
from tests.app.cli_helpers import run


def test_make_scenes_writes_n_labelled_laz_files(capsys, tmp_path):
    out = tmp_path / "scenes"
    code, stdout, err = run(
        capsys, "make-scenes", "--kind", "site", "--count", 2, "--points", 8000,
        "--seed", 5, "--out", out, "--json",
    )  # fmt: skip
    assert code == 0, err
    result = json.loads(stdout)
    assert "make-scenes" in COMMANDS
    assert result["count"] == 2 and result["kind"] == "site"
    files = sorted(out.glob("*.laz"))
    assert [f.name for f in files] == ["site_scene_005.laz", "site_scene_006.laz"]
    assert [entry["seed"] for entry in result["files"]] == [5, 6]
    for entry, path in zip(result["files"], files, strict=True):
        cloud = read_scan(path)
        assert len(cloud) == entry["points"] == 8000
        codes, counts = np.unique(cloud.fields["classification"], return_counts=True)
        assert {str(c): int(n) for c, n in zip(codes, counts, strict=True)} == entry["classes"]
        assert set(codes.tolist()) <= set(SITE_CLASSES.codes)
        labels, names, field = read_labels(read_scan(path))
        assert field == "classification" and (SITE_CLASSES.to_index(labels) >= 0).all()
        assert names.get(88, "Site hut") == "Site hut"
    assert result["class_names"]["81"] == "Bridge deck"


def test_make_scenes_facade_summary(capsys, tmp_path):
    code, stdout, err = run(
        capsys, "make-scenes", "--kind", "facade", "--count", 1, "--points", 5000, "--out",
        tmp_path,
    )  # fmt: skip
    assert code == 0, err
    assert "wrote 1 facade scenes" in stdout and "Mullion" in stdout
    cloud = read_scan(tmp_path / "facade_scene_000.laz")
    assert set(np.unique(cloud.fields["classification"]).tolist()) == set(FACADE_CLASSES.codes)


def test_make_scenes_errors_are_one_line(capsys, tmp_path):
    code, _out, err = run(capsys, "make-scenes", "--out", tmp_path / "no" / "such")
    assert code == 2 and "does not exist" in err and len(err.strip().splitlines()) == 1
    code, _out, err = run(capsys, "make-scenes", "--points", 10, "--out", tmp_path)
    assert code == 2 and "1,000" in err
    assert not list(tmp_path.glob("*.laz"))

"""`buildscan denoise` and `buildscan quality`: JSON figures, written outputs with every field,
one-line errors (exit 2) for bad field names and cluster numbers."""

from __future__ import annotations

import contextlib
import csv
import io
import json

import numpy as np
import pytest

from app import cli
from processing.cloud import PointCloud
from processing.denoise import generate_noisy_facade
from processing.io import read_scan, write_scan
from tests.app.cli_helpers import assert_one_line_error, run, run_json

FAST = ("--epochs", "3", "--train-sample", "3000")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("denoise")
    facade = generate_noisy_facade(4_000, rng=2)
    return {
        "folder": folder,
        "ply": write_scan(facade, folder / "facade.ply"),
        "las": write_scan(facade, folder / "facade.las"),
        "n": len(facade),
    }


@pytest.fixture(scope="module")
def denoised(files):
    """One `denoise --json` run on the PLY: its JSON, output scan and CSV report."""
    folder = files["folder"]
    out, report = folder / "kept.ply", folder / "clusters.csv"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = cli.main(
            ["denoise", str(files["ply"]), *FAST, "--seed", "1"]
            + ["--out", str(out), "--report", str(report), "--json"]
        )
    assert code == 0
    return {"result": json.loads(stdout.getvalue()), "out": out, "report": report}


def test_denoise_json_has_metrics_cluster_means_and_counts(files, denoised):
    result = denoised["result"]
    assert result["method"] == "kmeans"
    assert result["features"] == [
        "reprojection_error",
        "projection_accuracy",
        "intersection_angle",
        "image_count",
        "camera_distance",
    ]
    assert set(result["metrics"]) == {"silhouette", "calinski_harabasz", "davies_bouldin"}
    assert all(isinstance(v, float) for v in result["metrics"].values())
    assert len(result["clusters"]) == 10
    assert sum(row["count"] for row in result["clusters"]) == files["n"]
    for row in result["clusters"]:
        assert set(row["means"]) == set(result["features"])
    assert result["kept"] + result["dropped"] == files["n"]
    dropped = sum(row["count"] for row in result["clusters"] if row["dropped"])
    assert result["dropped"] == dropped > 0
    assert result["dropped_clusters"] == sorted(result["suggested_drop"])
    for stage in ("features", "training", "encoding", "clustering"):
        assert result["timings"][stage] >= 0


def test_denoise_output_keeps_every_field_and_only_kept_points(files, denoised):
    original = read_scan(files["ply"])
    kept = read_scan(denoised["out"])
    assert len(kept) == denoised["result"]["kept"]
    assert sorted(kept.fields) == sorted(original.fields)
    # Injected noise is mostly gone from the kept points even after 3 epochs.
    assert kept.fields["truth"].mean() < 0.5 * original.fields["truth"].mean()
    with open(denoised["report"], newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 10
    assert {"cluster", "count", "noise_score", "dropped", "reprojection_error"} <= set(rows[0])
    assert sum(int(r["count"]) for r in rows) == files["n"]


def test_denoise_drops_the_clusters_given(capsys, files):
    out = files["folder"] / "two.las"
    result = run_json(
        capsys, "denoise", files["las"], *FAST, "--features", "reprojection_error,image_count",
        "--clusters", "4", "--drop", "0,2", "--out", out,
    )  # fmt: skip
    counts = {row["cluster"]: row["count"] for row in result["clusters"]}
    assert len(counts) == 4
    assert result["dropped"] == counts[0] + counts[2]
    assert result["dropped_clusters"] == [0, 2]
    kept = read_scan(out)
    assert len(kept) == result["kept"]
    assert {"reprojection_error", "camera_distance", "rgb"} <= set(kept.fields)


def test_denoise_threshold_method_reports_no_clustering_metrics(capsys, files):
    result = run_json(
        capsys, "denoise", files["ply"], "--method", "threshold",
        "--features", "reprojection_error,intersection_angle", "--out", files["folder"] / "t.ply",
    )  # fmt: skip
    assert result["metrics"] is None
    assert len(result["clusters"]) == 2
    assert result["dropped"] == result["clusters"][1]["count"] > 0


def test_bad_field_names_and_cluster_numbers_are_one_line_errors(capsys, files):
    out = files["folder"] / "bad.ply"
    code, _, err = run(
        capsys, "denoise", files["ply"], *FAST, "--features", "reprojection_error,nope",
        "--out", out,
    )  # fmt: skip
    assert_one_line_error(code, err, "'nope'", "available:", "image_count")
    assert not out.exists()
    code, _, err = run(capsys, "denoise", files["ply"], "--drop", "x,y", "--out", out)
    assert_one_line_error(code, err, "--drop")
    code, _, err = run(capsys, "denoise", files["ply"], *FAST, "--drop", "42", "--out", out)
    assert_one_line_error(code, err, "No cluster 42")
    assert not out.exists()
    code, _, err = run(capsys, "denoise", files["ply"], "--clusters", "1", "--out", out)
    assert_one_line_error(code, err, "Clusters must be an integer >= 2")
    code, _, err = run(capsys, "denoise", files["ply"], "--out", files["folder"] / "o.pcd")
    assert_one_line_error(code, err, ".pcd")


def test_quality_reports_planes_and_writes_density(capsys, tmp_path):
    generator = np.random.default_rng(0)
    floor = np.c_[generator.uniform(0, 3, (5000, 2)), 0.003 * generator.standard_normal(5000)]
    wall = np.c_[
        generator.uniform(0, 3, 4000),
        3.0 + 0.006 * generator.standard_normal(4000),
        generator.uniform(0.5, 2.5, 4000),
    ]
    plane_id = np.r_[np.zeros(5000), np.ones(4000)].astype(np.int32)
    path = write_scan(
        PointCloud(np.r_[floor, wall], fields={"plane_id": plane_id}), tmp_path / "room.ply"
    )
    out = tmp_path / "density.ply"
    result = run_json(capsys, "quality", path, "--planes", "--radius", "0.2", "--out", out)
    assert result["plane_source"] == "field" and result["radius"] == 0.2
    floor_row, wall_row = result["planes"]
    assert floor_row["rmse"] == pytest.approx(0.003, rel=0.1)
    assert wall_row["rmse"] == pytest.approx(0.006, rel=0.1)
    for key in ("std", "mae", "completeness", "density_mean", "density_median", "area"):
        assert key in floor_row
    assert sum(result["histogram"]["counts"]) == 9000
    assert read_scan(out).fields["density"].max() == result["density"]["max"]

    whole = run_json(capsys, "quality", tmp_path / "density.ply")
    assert whole["plane_source"] == "selection" and len(whole["planes"]) == 1
    code, out_text, _ = run(capsys, "quality", path)
    assert code == 0 and "RMSE" in out_text

    # Without a plane_id field, --planes segments the cloud by RANSAC first.
    bare = write_scan(PointCloud(np.r_[floor, wall]), tmp_path / "bare.ply")
    segmented = run_json(capsys, "quality", bare, "--planes")
    assert segmented["plane_source"] == "segmented"
    largest = sorted(segmented["planes"], key=lambda row: -row["points"])[:2]
    assert sum(row["points"] for row in largest) > 0.9 * 9000
    # Members are RANSAC inliers, so the wall's tails beyond the threshold are cut.
    assert all(0.002 < row["rmse"] < 0.0065 for row in largest)

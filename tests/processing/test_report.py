"""CSV and HTML reports of a risk analysis (processing.report)."""

from __future__ import annotations

import base64
import csv
import io
import math
import re

import matplotlib
import numpy as np
import pytest

from processing.cloud import PointCloud
from processing.distance import DistanceMap
from processing.errors import InvalidParameterError, ScanWriteError
from processing.report import histogram_png, write_html_report, write_objects_csv
from processing.risk import OBJECT_COLUMNS, ObjectParams, RiskThresholds, find_risk_objects

PNG = b"\x89PNG\r\n\x1a\n"


def _png(colour) -> bytes:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(1, 1), dpi=20, facecolor=colour)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return buffer.getvalue()


@pytest.fixture(scope="module")
def analysis_and_map():
    """Ground at distance 0, a 'Materials' block at 0.8 m and a far block beyond the radius."""
    rng = np.random.default_rng(2)
    xs, ys = np.meshgrid(np.arange(0, 8, 0.1), np.arange(0, 8, 0.1))
    ground = np.c_[xs.ravel(), ys.ravel(), np.zeros(xs.size)]
    block = rng.uniform([1, 1, 0.5], [2, 2, 1.0], (300, 3))
    far = rng.uniform([5, 5, 0.5], [6, 6, 1.0], (200, 3))
    points = np.vstack([ground, block, far])
    labels = np.r_[np.ones(len(ground)), np.full(300, 4), np.full(200, 5)].astype(np.uint8)
    cloud = PointCloud(
        points,
        fields={"label": labels},
        class_names={"label": {1: "ground", 4: "Materials", 5: "Machinery <big>"}},
    )
    distance = np.r_[np.zeros(len(ground)), np.full(300, 0.8), np.full(200, np.inf)]
    dmap = DistanceMap(distance=distance, nearest_element=np.full(len(points), -1), signed=False)
    analysis = find_risk_objects(
        cloud, dmap, RiskThresholds(0.1, 0.5), ObjectParams(label_field="label")
    )
    assert len(analysis.objects) == 2
    return analysis, dmap


def test_csv_has_a_row_per_object_that_reads_back_exactly(tmp_path, analysis_and_map):
    analysis, _ = analysis_and_map
    path = write_objects_csv(analysis, tmp_path / "objects.csv")
    with open(path, newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == list(OBJECT_COLUMNS)
    assert len(rows) == len(analysis.objects)
    for row, item in zip(rows, analysis.objects, strict=True):
        expected = item.to_row()
        assert int(row["id"]) == expected["id"]
        assert row["class_name"] == expected["class_name"]
        assert int(row["n_points"]) == expected["n_points"]
        for column in ("centroid_x", "centroid_y", "footprint_area", "distance_median"):
            assert float(row[column]) == expected[column]  # exact: written with repr
        assert row["risk_level"] == expected["risk_level"]
    by_name = {row["class_name"]: row for row in rows}
    assert math.isinf(float(by_name["Machinery <big>"]["distance_max"]))
    assert float(by_name["Materials"]["distance_median"]) == 0.8


def test_csv_into_a_missing_folder_is_our_error_and_leaves_no_file(tmp_path, analysis_and_map):
    analysis, _ = analysis_and_map
    with pytest.raises(ScanWriteError, match="does not exist"):
        write_objects_csv(analysis, tmp_path / "missing" / "objects.csv")
    target = tmp_path / "objects.csv"
    target.write_text("previous")
    write_objects_csv(analysis, target)
    assert target.read_text().startswith("id,")
    assert [p.name for p in tmp_path.iterdir()] == ["objects.csv"]  # no temporary left


def test_html_report_embeds_histogram_screenshots_settings_and_rows(tmp_path, analysis_and_map):
    analysis, dmap = analysis_and_map
    shots = [_png("red"), _png("blue")]
    path = write_html_report(
        analysis,
        tmp_path / "report.html",
        distance_map=dmap,
        title="Site A <north>",
        screenshots=shots,
        settings={"scan": "site.laz", "signed distances": False},
    )
    page = path.read_text(encoding="utf-8")
    assert page.startswith("<!DOCTYPE html>")
    assert "<title>Site A &lt;north&gt;</title>" in page
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(images) == 3  # the histogram and the two views
    decoded = [base64.b64decode(data) for data in images]
    assert all(data.startswith(PNG) for data in decoded)
    assert decoded[1:] == shots
    # Self-contained: nothing is fetched from elsewhere.
    assert "http://" not in page and "https://" not in page and "<script" not in page
    assert "caution threshold (m)" in page and "0.100" in page and "0.500" in page
    assert "site.laz" in page
    rows = re.findall(r'<tr class="object" data-id="(\d+)"', page)
    assert rows == [str(item.id) for item in analysis.objects]
    assert "Machinery &lt;big&gt;" in page and "Materials" in page
    assert f"safe: {analysis.bands['safe']:,} points" in page


def test_histogram_png_is_a_png_of_the_drawn_figure(analysis_and_map):
    analysis, dmap = analysis_and_map
    png = histogram_png(dmap.distance, analysis)
    assert png.startswith(PNG)
    image = matplotlib.image.imread(io.BytesIO(png))
    assert image.shape[:2] == (320, 700)
    # Bars in the band colours are drawn: green (safe) and amber (caution/danger) pixels.
    rgb = (image[..., :3] * 255).round().astype(int).reshape(-1, 3)
    assert ((rgb == (26, 152, 80)).all(axis=1)).any()
    assert ((rgb == (215, 48, 39)).all(axis=1)).any()


def test_html_report_refuses_non_png_screenshots(tmp_path, analysis_and_map):
    analysis, dmap = analysis_and_map
    with pytest.raises(InvalidParameterError, match="Screenshot 1"):
        write_html_report(analysis, tmp_path / "r.html", distance_map=dmap, screenshots=[b"GIF89a"])
    assert not (tmp_path / "r.html").exists()


def test_plan_views_are_three_pngs_with_danger_drawn_on_top():
    from processing.report import plan_views_png

    rng = np.random.default_rng(0)
    points = rng.random((5000, 3)) * [20, 10, 5]
    bands = (points[:, 0] > 15).astype(np.int8) * 2  # a danger strip at the east end
    views = plan_views_png(points, bands, max_points=2000)
    assert len(views) == 3
    assert all(v.startswith(b"\x89PNG\r\n\x1a\n") for v in views)
    import io

    from matplotlib.image import imread

    plan = imread(io.BytesIO(views[0]))[..., :3]
    red = (plan[..., 0] > 0.7) & (plan[..., 1] < 0.35) & (plan[..., 2] < 0.3)
    green = (plan[..., 1] > 0.45) & (plan[..., 0] < 0.3)
    assert red.any() and green.any()
    # The danger strip is on the right of the plan, the safe points on the left.
    assert np.flatnonzero(red.any(axis=0)).mean() > np.flatnonzero(green.any(axis=0)).mean()

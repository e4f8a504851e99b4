"""Labelled training data: labels from LAS / PLY / PCD / layer fields, features, index mapping."""

from __future__ import annotations

import numpy as np
import pytest

from processing.cloud import CLASSIFICATION, PointCloud
from processing.errors import InvalidCloudError, InvalidParameterError, ScanReadError
from processing.io import write_scan
from processing.semantic.classes import FACADE_CLASSES, SITE_CLASSES
from processing.semantic.data import (
    FEATURES,
    compute_features,
    height_above_ground,
    load_labelled,
    prepare_labelled,
    read_labels,
)
from processing.semantic.scenes import SEMANTIC_TRUTH, generate_scene


@pytest.fixture(scope="module")
def site():
    return generate_scene("site", 20_000, rng=4)


def test_las_round_trip_keeps_codes_and_site_class_names(site, tmp_path):
    path = write_scan(site, tmp_path / "site.laz", label_field=SEMANTIC_TRUTH)
    sample = load_labelled(path)
    assert sample.label_field == CLASSIFICATION
    truth = site.fields[SEMANTIC_TRUTH]
    assert sample.table.codes == tuple(sorted(set(truth.tolist())))
    np.testing.assert_array_equal(sample.table.to_codes(sample.labels), truth)
    for code, name in sample.table.names.items():
        assert name == SITE_CLASSES.names[code]
    # Against the fixed site table, the same indices a network trained on SITE_CLASSES uses.
    fixed = load_labelled(path, table=SITE_CLASSES)
    np.testing.assert_array_equal(fixed.labels, SITE_CLASSES.to_index(truth))
    assert fixed.feature_names == FEATURES and fixed.features.shape == (len(site), 5)
    assert np.abs(fixed.points - site.points).max() < 0.002


def test_asprs_classification_gets_asprs_names_and_ignored_codes():
    points = np.random.default_rng(0).uniform(0, 10, (300, 3))
    codes = np.repeat(np.array([1, 2, 6], dtype=np.uint8), 100)
    cloud = PointCloud(points, fields={CLASSIFICATION: codes}, name="airborne")
    from processing.classes import ASPRS_CLASS_NAMES

    cloud = cloud.replace(class_names={CLASSIFICATION: ASPRS_CLASS_NAMES})
    sample = prepare_labelled(cloud, ignore_codes=(1,))
    assert sample.table.names == {2: "Ground", 6: "Building"}
    assert (sample.labels[:100] == -1).all()
    assert sample.class_counts() == {2: 100, 6: 100}
    # Without colour or intensity only the height feature is left, unless they are required.
    assert sample.feature_names == ("height",)
    with pytest.raises(InvalidParameterError, match="lacks feature"):
        prepare_labelled(cloud, strict_features=True)


def test_ply_label_field_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    labels = rng.integers(0, 4, 500).astype(np.int32)
    cloud = PointCloud(rng.uniform(0, 5, (500, 3)), fields={"label": labels}, name="ply")
    path = write_scan(cloud, tmp_path / "labelled.ply")
    sample = load_labelled(path)
    assert sample.label_field == "label"
    assert sample.table.codes == (0, 1, 2, 3)
    np.testing.assert_array_equal(sample.table.to_codes(sample.labels), labels)


def test_pcd_label_field(tmp_path):
    rng = np.random.default_rng(2)
    xyz = rng.uniform(0, 5, (50, 3))
    labels = rng.integers(70, 73, 50)
    header = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z label\nSIZE 4 4 4 4\nTYPE F F F U\n"
        f"COUNT 1 1 1 1\nWIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {len(xyz)}\nDATA ascii\n"
    )
    body = "\n".join(
        f"{x:.4f} {y:.4f} {z:.4f} {c}" for (x, y, z), c in zip(xyz, labels, strict=True)
    )
    path = tmp_path / "facade.pcd"
    path.write_text(header + body + "\n")
    sample = load_labelled(path, table=FACADE_CLASSES)
    np.testing.assert_array_equal(sample.labels, FACADE_CLASSES.to_index(labels))
    assert (sample.labels >= 1).all()


def test_layer_class_field_edited_in_the_app():
    rng = np.random.default_rng(3)
    cloud = PointCloud(rng.uniform(0, 5, (40, 3)), name="edited")
    cloud = cloud.with_field("my_classes", np.repeat([5, 9], 20), {5: "kerb", 9: "lamp"})
    codes, names, field = read_labels(cloud)
    assert field == "my_classes" and names == {5: "kerb", 9: "lamp"}
    sample = prepare_labelled(cloud, label_field="my_classes")
    assert sample.table.names == {5: "kerb", 9: "lamp"}
    assert sample.labels.tolist() == [0] * 20 + [1] * 20


def test_missing_or_bad_label_fields_name_the_layer(tmp_path):
    cloud = PointCloud(np.zeros((5, 3)), fields={"height": np.arange(5.0)}, name="plain")
    with pytest.raises(InvalidParameterError, match="plain.*no label field"):
        prepare_labelled(cloud)
    with pytest.raises(InvalidParameterError, match="no field 'truth'"):
        prepare_labelled(cloud, label_field="truth")
    halves = cloud.with_field("label", np.array([0.5, 1, 2, 3, 4]))
    with pytest.raises(InvalidParameterError, match="whole-number"):
        prepare_labelled(halves)
    with pytest.raises(InvalidCloudError, match="no points"):
        prepare_labelled(PointCloud(np.zeros((0, 3)), name="empty"))
    with pytest.raises(ScanReadError):
        load_labelled(tmp_path / "missing.laz")
    with pytest.raises(InvalidParameterError, match="Unknown feature"):
        compute_features(cloud, ("normals",))


def test_features_are_scaled_the_same_for_las_and_generated_intensities(site, tmp_path):
    direct, names, columns = compute_features(site)
    assert columns == ("red", "green", "blue", "intensity", "height")
    assert direct[:, :4].min() >= 0.0 and direct[:, :4].max() <= 1.0
    path = write_scan(site, tmp_path / "i.las", label_field=SEMANTIC_TRUTH)
    again = load_labelled(path)
    # LAS stores 16-bit intensity stretched over its range; percentiles undo the stretch.
    assert np.abs(again.features[:, 3] - direct[:, 3]).max() < 0.01
    np.testing.assert_allclose(again.features[:, :3], direct[:, :3], atol=1.0 / 255.0)


def test_height_above_ground_on_a_slope_with_a_raised_slab():
    rng = np.random.default_rng(5)
    ground = rng.uniform(0, 60, (20_000, 2))
    ground_z = 0.05 * ground[:, 0] + rng.normal(0, 0.01, len(ground))
    # A 6 m wide slab 5 m above the slope, with no ground seen beneath it.
    under = (ground[:, 1] > 27) & (ground[:, 1] < 33)
    slab = rng.uniform((10, 27), (50, 33), (3_000, 2))
    slab_z = 0.05 * slab[:, 0] + 5.0
    points = np.vstack([np.c_[ground[~under], ground_z[~under]], np.c_[slab, slab_z]])
    height = height_above_ground(points)
    n = int((~under).sum())
    assert np.percentile(np.abs(height[:n]), 95) < 0.15
    assert np.abs(np.median(height[n:]) - 5.0) < 0.3
    known = height_above_ground(points, ground_mask=np.arange(len(points)) < n)
    assert np.abs(np.median(known[n:]) - 5.0) < 0.3
    with pytest.raises(InvalidParameterError, match="odd"):
        height_above_ground(points, window=4)


def test_select_keeps_table_and_features(site):
    sample = prepare_labelled(site, table=SITE_CLASSES)
    part = sample.select(np.arange(100))
    assert len(part) == 100 and part.table is sample.table
    assert part.features.shape == (100, sample.features.shape[1])
    assert sum(sample.class_counts().values()) == len(site)


def test_unnamed_codes_get_default_names_by_field():
    points = np.zeros((4, 3))
    codes = np.array([2, 6, 81, 200], dtype=np.uint8)
    las_like = PointCloud(points, fields={CLASSIFICATION: codes})
    _codes, names, _field = read_labels(las_like)
    assert names == {2: "Ground", 6: "Building", 81: "Bridge deck", 200: "Class 200"}
    ply_like = PointCloud(points, fields={"label": codes.astype(np.int32)})
    assert read_labels(ply_like)[1][2] == "Class 2"

"""Parts of the denoiser: features and robust standardisation, baseline filters,
the VAE, the four clustering algorithms and the paper's metrics against scikit-learn."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from sklearn.metrics import (
    adjusted_rand_score,
    calinski_harabasz_score,
    davies_bouldin_score,
    silhouette_score,
)

from processing.cloud import PointCloud
from processing.denoise import (
    ALGORITHMS,
    PAPER_BASELINES,
    ClusterParams,
    FeatureParams,
    ThresholdFilter,
    VaeParams,
    apply_baseline,
    available_features,
    cluster_latent,
    cluster_metrics,
    compare_clusterings,
    compute_features,
    default_features,
    noise_direction,
    robust_standardise,
    train_vae,
)
from processing.denoise.clustering import _seed
from processing.errors import InvalidParameterError
from processing.progress import make_rng


def _blobs(n: int, rng: int = 0) -> tuple[np.ndarray, np.ndarray]:
    generator = np.random.default_rng(rng)
    centres = np.array([[np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 11)[:10]]) * 6
    truth = generator.integers(0, 10, n)
    return centres[truth] + generator.normal(0, 0.5, (n, 2)), truth


# --- features ------------------------------------------------------------------------------
def test_robust_standardisation_uses_median_and_iqr_and_ignores_nan():
    values = np.array([[1.0, 5.0], [2.0, 5.0], [3.0, 5.0], [4.0, 5.0], [100.0, np.nan]])
    z, centre, scale = robust_standardise(values)
    assert centre.tolist() == [3.0, 5.0]
    assert scale[0] == 2.0  # IQR of 1..4,100
    assert scale[1] == 1.0  # no spread: unit scale
    assert z[:, 0].tolist() == [-1.0, -0.5, 0.0, 0.5, 48.5]
    assert z[4, 1] == 0.0  # a missing value sits at the median, never looks like noise


def test_geometric_features_single_out_an_off_plane_point():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(0, 1, (2000, 2)), 0.0005 * rng.standard_normal(2000)]
    points = np.r_[plane, [[0.5, 0.5, 0.2]]]
    cloud = PointCloud(points)
    table = compute_features(
        cloud, ("knn_distance", "plane_residual", "density", "normal_variation")
    )
    outlier = len(points) - 1
    assert np.argmax(table.column("plane_residual")) == outlier
    assert np.argmax(table.column("knn_distance")) == outlier
    assert np.argmin(table.column("density")) == outlier
    assert np.median(table.column("normal_variation")) < 0.01
    radius = compute_features(cloud, ("density",), FeatureParams(density_radius=0.05))
    brute = (np.linalg.norm(points[:50, None] - points[None], axis=2) <= 0.05).sum(axis=1) - 1
    np.testing.assert_array_equal(radius.column("density")[:50], brute)


def test_colour_features_in_hsv_and_lab():
    rgb = np.array([[255, 0, 0], [255, 255, 255], [0, 0, 255], [0, 0, 0]], dtype=np.uint8)
    cloud = PointCloud(np.random.default_rng(1).random((4, 3)), fields={"rgb": rgb})
    table = compute_features(cloud, ("hsv_h", "hsv_s", "hsv_v", "lab_l", "lab_a", "lab_b"))
    np.testing.assert_allclose(table.values[0, :3], [0.0, 1.0, 1.0])
    np.testing.assert_allclose(table.values[2, 0], 240.0)
    np.testing.assert_allclose(table.values[1, 3:], [100.0, 0.0, 0.0], atol=0.01)
    np.testing.assert_allclose(table.values[3, 3:], [0.0, 0.0, 0.0], atol=1e-9)
    # Pure sRGB red: L* 53.24, a* 80.09, b* 67.20 (CIE, D65).
    np.testing.assert_allclose(table.values[0, 3:], [53.24, 80.09, 67.20], atol=0.02)


def test_available_features_list_numeric_fields_but_no_labels():
    n = 10
    cloud = PointCloud(
        np.zeros((n, 3)),
        fields={
            "reprojection_error": np.ones(n, np.float32),
            "image_count": np.ones(n, np.int32),
            "classification": np.ones(n, np.uint8),
            "truth": np.zeros(n, np.uint8),
            "normals": np.zeros((n, 3)),
            "rgb": np.zeros((n, 3), np.uint8),
        },
    )
    names = [info.name for info in available_features(cloud)]
    assert names[:2] == ["reprojection_error", "image_count"]
    assert "classification" not in names and "truth" not in names and "normals" not in names
    assert "knn_distance" in names and "lab_l" in names
    assert default_features(cloud) == ("reprojection_error", "image_count")
    assert default_features(PointCloud(np.zeros((n, 3))))[0] == "knn_distance"
    assert noise_direction("reprojection_error") == 1
    assert noise_direction("image_count") == -1
    assert noise_direction("intersection_angle") == -1
    assert noise_direction("camera_distance") == 1
    assert noise_direction("intensity") == 0


# --- baselines -----------------------------------------------------------------------------
def test_baseline_filters_follow_the_paper():
    n = 100
    values = np.arange(n, dtype=np.float64)
    cloud = PointCloud(
        np.zeros((n, 3)),
        fields={name: values.copy() for name in [f.field for f in PAPER_BASELINES]},
    )
    reproj, angle, images, accuracy = (apply_baseline(cloud, f) for f in PAPER_BASELINES)
    assert reproj.threshold == pytest.approx(np.percentile(values, 90))
    assert reproj.kept == int(np.count_nonzero(values <= np.percentile(values, 90)))
    assert angle.kept == images.kept == 89  # values 11..99 exceed 10
    assert accuracy.kept == 11  # values 0..10
    assert reproj.filter.describe() == "reprojection_error <= p90"
    with_nan = cloud.with_field("image_count", np.r_[np.nan, values[1:]])
    assert apply_baseline(with_nan, PAPER_BASELINES[2]).keep[0]
    with pytest.raises(InvalidParameterError, match="exactly one"):
        ThresholdFilter("image_count", keep="above")
    with pytest.raises(InvalidParameterError, match="no feature"):
        apply_baseline(cloud, ThresholdFilter("missing", keep="above", value=1.0))


# --- VAE -----------------------------------------------------------------------------------
def test_vae_latent_separates_two_populations_and_is_seeded():
    rng = np.random.default_rng(0)
    x = np.r_[rng.normal(0, 0.5, (3000, 5)), rng.normal(3, 0.5, (300, 5))].astype(np.float32)
    params = VaeParams(epochs=4, train_sample=2000)
    vae = train_vae(x, params, rng=1)
    latent = vae.encode(x)
    assert latent.shape == (3300, 2)
    labels = cluster_latent(latent, ClusterParams(n_clusters=2, n_init=2), rng=0).labels
    truth = np.r_[np.zeros(3000), np.ones(300)]
    assert adjusted_rand_score(truth, labels) > 0.95
    np.testing.assert_array_equal(train_vae(x, params, rng=1).encode(x), latent)
    assert vae.loss_history[-1] < vae.loss_history[0]
    with pytest.raises(InvalidParameterError, match="trained on 5 features"):
        vae.encode(x[:, :3])


# --- clustering and metrics -------------------------------------------------------------------
def test_metrics_equal_scikit_learn_on_the_same_labels():
    latent, truth = _blobs(3000)
    full = cluster_metrics(latent, truth, silhouette_sample=10_000)
    assert full.silhouette == pytest.approx(silhouette_score(latent, truth), rel=1e-12)
    assert full.calinski_harabasz == pytest.approx(
        calinski_harabasz_score(latent, truth), rel=1e-12
    )
    assert full.davies_bouldin == pytest.approx(davies_bouldin_score(latent, truth), rel=1e-12)
    sampled = cluster_metrics(latent, truth, silhouette_sample=500, rng=4)
    expected = silhouette_score(latent, truth, sample_size=500, random_state=_seed(make_rng(4)))
    assert sampled.silhouette == pytest.approx(expected, rel=1e-12)
    assert abs(sampled.silhouette - full.silhouette) < 0.05
    one = cluster_metrics(latent, np.zeros(len(latent), int))
    assert np.isnan(one.silhouette) and np.isnan(one.davies_bouldin)


def test_the_four_algorithms_run_on_200k_points_within_memory():
    latent, truth = _blobs(200_000, rng=1)
    tracemalloc.start()
    try:
        results = compare_clusterings(latent, ClusterParams(silhouette_sample=2_000), rng=0)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # Ward on all 200k points would need a 160 GB distance matrix; samples keep it small.
    assert peak < 1.5e9, peak
    assert [r.algorithm for r in results] == list(ALGORITHMS)
    for result in results:
        assert result.labels.shape == (200_000,)
        assert result.n_clusters == 10
        assert adjusted_rand_score(truth, result.labels) > 0.9, result.algorithm
        reference = calinski_harabasz_score(latent, result.labels)
        assert result.metrics.calinski_harabasz == pytest.approx(reference, rel=1e-9)


def test_clustering_parameters_are_checked():
    with pytest.raises(InvalidParameterError, match="Unknown clustering"):
        ClusterParams(algorithm="dbscan")
    with pytest.raises(InvalidParameterError, match="at least the 10 clusters"):
        ClusterParams(fit_sample=5)
    with pytest.raises(InvalidParameterError, match="needs more than 10 points"):
        cluster_latent(np.zeros((5, 2)))
    with pytest.raises(InvalidParameterError, match="NaN"):
        cluster_latent(np.full((50, 2), np.nan))

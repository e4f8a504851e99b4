"""Label comparison measures on hand-computed confusion matrices."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from processing.errors import InvalidParameterError
from processing.metrics import compare_labels, filtering_quality


def test_two_class_example_by_hand():
    # truth:     1 1 1 2 2 2 2 2
    # predicted: 1 1 2 2 2 2 1 1
    truth = np.array([1, 1, 1, 2, 2, 2, 2, 2])
    predicted = np.array([1, 1, 2, 2, 2, 2, 1, 1])
    r = compare_labels(predicted, truth)
    assert r.classes == (1, 2)
    np.testing.assert_array_equal(r.confusion, [[2, 1], [2, 3]])
    assert r.overall_accuracy == pytest.approx(5 / 8)
    # class 1: TP 2, FP 2, FN 1; class 2: TP 3, FP 1, FN 2
    assert r.correctness == pytest.approx({1: 2 / 4, 2: 3 / 4})
    assert r.completeness == pytest.approx({1: 2 / 3, 2: 3 / 5})
    assert r.quality == pytest.approx({1: 2 / 5, 2: 3 / 6})
    assert r.iou == r.quality
    assert r.mean_iou == pytest.approx((2 / 5 + 3 / 6) / 2)
    assert r.mean_class_accuracy == pytest.approx((2 / 3 + 3 / 5) / 2)
    assert r.n_points == 8


def test_three_classes_with_a_class_never_predicted():
    truth = np.array([64, 64, 65, 65, 66, 66])
    predicted = np.array([64, 65, 65, 65, 65, 64])
    r = compare_labels(predicted, truth)
    np.testing.assert_array_equal(r.confusion, [[1, 1, 0], [0, 2, 0], [1, 1, 0]])
    assert math.isnan(r.correctness[66])  # never predicted: undefined
    assert r.completeness[66] == 0.0
    assert r.quality[66] == 0.0
    assert r.mean_class_accuracy == pytest.approx((0.5 + 1.0 + 0.0) / 3)
    assert r.overall_accuracy == pytest.approx(3 / 6)


def test_ignore_drops_truth_codes():
    truth = np.array([0, 0, 1, 1, 2])
    predicted = np.array([1, 2, 1, 1, 2])
    r = compare_labels(predicted, truth, ignore=0)
    assert r.classes == (1, 2) and r.overall_accuracy == 1.0
    r = compare_labels(predicted, truth, ignore=[0, 2])
    assert r.classes == (1,) and r.n_points == 2


def test_to_dict_is_json_ready():
    r = compare_labels(np.array([1, 1, 3]), np.array([1, 2, 2]))
    data = json.loads(json.dumps(r.to_dict()))
    assert data["classes"] == [1, 2, 3]
    assert data["confusion"] == [[1, 0, 0], [1, 0, 1], [0, 0, 0]]
    assert data["correctness"]["2"] is None  # NaN becomes null
    assert data["overall_accuracy"] == pytest.approx(1 / 3)


def test_float_codes_that_are_integers_are_accepted():
    r = compare_labels(np.array([1.0, 2.0]), np.array([1, 2]))
    assert r.overall_accuracy == 1.0


@pytest.mark.parametrize(
    ("predicted", "truth"),
    [
        (np.array([1, 2]), np.array([1, 2, 3])),
        (np.array([[1, 2]]), np.array([[1, 2]])),
        (np.array([1.5, 2.0]), np.array([1, 2])),
        (np.array(["a", "b"]), np.array([1, 2])),
        (np.array([], dtype=int), np.array([], dtype=int)),
    ],
    ids=["length", "2-D", "fractional", "strings", "empty"],
)
def test_bad_labels_raise(predicted, truth):
    with pytest.raises(InvalidParameterError):
        compare_labels(predicted, truth)


def test_filtering_quality_by_hand():
    truth = np.array([1, 1, 1, 0, 0, 0, 0, 1], dtype=bool)
    predicted = np.array([1, 1, 0, 1, 0, 0, 0, 0], dtype=bool)
    q = filtering_quality(predicted, truth)  # TP 2, FP 1, FN 2
    assert (q.true_positives, q.false_positives, q.false_negatives) == (2, 1, 2)
    assert q.correctness == pytest.approx(2 / 3)
    assert q.completeness == pytest.approx(2 / 4)
    assert q.quality == pytest.approx(2 / 5)
    # Agrees with the per-class measures of compare_labels.
    r = compare_labels(predicted.astype(int), truth.astype(int))
    assert (r.correctness[1], r.completeness[1], r.quality[1]) == pytest.approx(
        (q.correctness, q.completeness, q.quality)
    )
    empty = filtering_quality(np.zeros(3, bool), np.zeros(3, bool))
    assert math.isnan(empty.correctness) and math.isnan(empty.quality)


@pytest.mark.parametrize(
    ("predicted", "truth"),
    [
        (np.array([1, 0]), np.array([True, False])),
        (np.array([True]), np.array([True, False])),
        (np.ones((2, 2), bool), np.ones((2, 2), bool)),
    ],
    ids=["integers", "length", "2-D"],
)
def test_filtering_quality_rejects_bad_masks(predicted, truth):
    with pytest.raises(InvalidParameterError):
        filtering_quality(predicted, truth)

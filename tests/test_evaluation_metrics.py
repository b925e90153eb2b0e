"""Recall@N, the AR@N mean and PR / F1max on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from helios_lpr.evaluation.metrics import first_correct_rank, mean_recall, pr_curve, recall_at_n


def test_first_correct_rank():
    correct = np.array([[False, True, True], [False, False, False], [True, False, False]])
    np.testing.assert_array_equal(first_correct_rank(correct), [1, -1, 0])


def test_recall_at_n_counts_first_hits_over_evaluated_queries():
    recall = recall_at_n(np.array([0, 2, -1, 0]), num_evaluated=4, top_k=5)
    np.testing.assert_allclose(recall, [0.5, 0.5, 0.75, 0.75, 0.75])
    with pytest.raises(ValueError, match="num_evaluated"):
        recall_at_n(np.array([]), 0)


def test_mean_recall_is_unweighted_and_skips_none():
    assert mean_recall([[1.0, 1.0], None, [0.0, 0.5]]) == pytest.approx([0.5, 0.75])
    assert mean_recall([None, None]) is None


def test_pr_curve_and_f1max_by_hand():
    # distances 1, 2, 3, 4; correct, wrong, correct, (no true neighbour, wrong)
    curve = pr_curve(
        np.array([3.0, 1.0, 2.0, 4.0]),
        np.array([True, True, False, False]),
        np.array([True, True, True, False]),
    )
    np.testing.assert_allclose(curve.thresholds, [1, 2, 3, 4])
    np.testing.assert_allclose(curve.precision, [1, 1 / 2, 2 / 3, 2 / 4])
    np.testing.assert_allclose(curve.recall, [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    f1 = 2 * (2 / 3) * (2 / 3) / (4 / 3)
    assert curve.f1_max == pytest.approx(max(f1, 2 * 1 * (1 / 3) / (4 / 3)))


def test_pr_curve_of_no_queries_is_empty():
    curve = pr_curve(np.zeros(0), np.zeros(0, bool), np.zeros(0, bool))
    assert curve.thresholds.size == 0 and curve.f1_max == 0.0


def test_pr_curve_accepts_ties_together_and_validates():
    curve = pr_curve(np.array([1.0, 1.0]), np.array([True, False]), np.array([True, True]))
    np.testing.assert_allclose(curve.precision, [0.5])
    with pytest.raises(ValueError, match="without having a true neighbour"):
        pr_curve(np.array([1.0]), np.array([True]), np.array([False]))

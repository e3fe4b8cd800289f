"""Standard errors and paired differences (evaluation/stats.py) against hand-computed values."""

import math

import pytest

from bevbert_jax.evaluation import stats


def test_path_of():
    assert stats.path_of("syn0003_17_2") == "syn0003_17"
    assert stats.path_of("4032_0") == "4032"
    assert stats.path_of("noindex") == "noindex"
    assert stats.path_of("a_b") == "a_b"  # no instruction number: the id is its own path


def test_one_episode_a_path_is_binomial():
    # 3 successes of 5, every path once: sqrt(5/4 * (3 * 0.4^2 + 2 * 0.6^2)) / 5
    vals = [1, 1, 1, 0, 0]
    mean, se = stats.clustered_mean(vals, ["a", "b", "c", "d", "e"])
    assert mean == pytest.approx(0.6)
    assert se == pytest.approx(math.sqrt(5 / 4 * (3 * 0.16 + 2 * 0.36)) / 5)
    # ... which is the binomial error with the n / (n - 1) factor
    assert se == pytest.approx(math.sqrt(0.6 * 0.4 / 5 * 5 / 4))


def test_identical_episodes_of_a_path_count_once():
    # two paths, three identical episodes each (a blind agent): the error is that of two
    # episodes, not six
    vals = [1, 1, 1, 0, 0, 0]
    mean, se = stats.clustered_mean(vals, ["p", "p", "p", "q", "q", "q"])
    assert mean == pytest.approx(0.5)
    # residual sums +1.5 and -1.5: sqrt(2 * (2.25 + 2.25)) / 6 = 0.5
    assert se == pytest.approx(0.5)
    _, se_flat = stats.clustered_mean(vals, list("abcdef"))
    assert se_flat < se


def test_one_cluster_has_no_error():
    mean, se = stats.clustered_mean([1, 0], ["p", "p"])
    assert mean == 0.5 and math.isnan(se)
    assert all(math.isnan(x) for x in stats.clustered_mean([], []))


def test_paired_difference_uses_the_common_episodes():
    a = {"x_0": 1, "x_1": 1, "y_0": 1, "y_1": 0, "z_0": 1}
    b = {"x_0": 0, "x_1": 1, "y_0": 1, "y_1": 0, "w_0": 1}
    mean, se, n = stats.paired_difference(a, b)
    assert n == 4  # z_0 and w_0 are in one only
    # differences: x: 1, 0; y: 0, 0 -> mean 0.25; path sums of residuals: x 0.5, y -0.5
    assert mean == pytest.approx(0.25)
    assert se == pytest.approx(math.sqrt(2 * (0.25 + 0.25)) / 4)

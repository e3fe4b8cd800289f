"""The demo's standard-error table and the blind bound over all pairs, against hand values."""

import numpy as np
import pytest

from bevbert_jax import demo
from bevbert_jax.navigate import baselines
from bevbert_jax.world.scenes import NavGraph

# 0 - 1 - 2 on a line, 4 m apart: no node is within the 3 m success radius of another
LINE = NavGraph(
    scan="l",
    ids=["a", "b", "c"],
    positions=np.array([[0, 0, 0], [4, 0, 0], [8, 0, 0]], float),
    heights=np.zeros(3),
    edges=np.array([[0, 1], [1, 2]]),
    weights=np.array([4.0, 4.0]),
)


def test_blind_bound_over_all_pairs():
    # one-edge paths: from a the goal is b (sure), from c too; from b it is a or c, and no
    # node is within 3 m of both: 1/2. Pairs a-b, b-a, b-c, c-b: (1 + 2 * 0.5 + 1) / 4
    p, n = baselines.blind_bound_all_pairs(LINE, 1, 1)
    assert n == 4 and p == pytest.approx(0.75)
    # two-edge paths: a-c and c-a only, each sure
    assert baselines.blind_bound_all_pairs(LINE, 2, 2) == (pytest.approx(1.0), 2)


def test_stats_table_gives_se_and_paired_margins():
    agent = {"p_0": 1.0, "q_0": 1.0, "r_0": 0.0, "s_0": 1.0}
    blind = {"p_0": 1.0, "q_0": 0.0, "r_0": 0.0, "s_0": 0.0}
    text, vals = demo.stats_table(
        [("agent (x)", {"val_unseen": agent}), ("blind", {"val_unseen": blind})], ["val_unseen"]
    )
    # agent: 3 of 4, SE sqrt(4/3 * (3 * 0.25^2 + 0.75^2)) / 4 = 0.25
    assert vals["agent (x)"]["val_unseen/sr"] == pytest.approx(0.75)
    assert vals["agent (x)"]["val_unseen/sr_se"] == pytest.approx(0.25)
    # differences 0, 1, 0, 1: mean 0.5, SE sqrt(4/3 * 4 * 0.25) / 4 = 0.2887
    assert vals["blind"]["val_unseen/paired_diff"] == pytest.approx(0.5)
    assert vals["blind"]["val_unseen/paired_diff_se"] == pytest.approx(np.sqrt(4 / 3) / 4)
    lines = text.splitlines()
    assert lines[0] == "| agent | val_unseen SR | val_unseen: agent minus row |"
    assert lines[2] == "| agent (x) | 75.0 ± 25.0 | - |"
    assert lines[3] == "| blind | 25.0 ± 25.0 | +50.0 ± 28.9 |"

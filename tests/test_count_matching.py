"""The one counting rule of eval and bench/bench_count.py: found objects paired with true ones one to
one with the least total distance (scipy's linear_sum_assignment), within a radius."""

from __future__ import annotations

import numpy as np

from datagraph_cli.eval.score import match_objects


def test_the_pairing_that_matches_most_wins_over_nearest_first():
    # A lies nearest T1, but T1 is B's only true object within reach: nearest-first pairing gave A-T1,
    # B a duplicate and T2 missed; the least total distance pairs both.
    found = np.array([[0.3, 0.0], [-0.35, 0.0]])  # A, B
    true = np.array([[0.0, 0.0], [0.8, 0.0]])  # T1, T2
    m = match_objects(found, true, 0.6)
    assert sorted((i, j) for i, j, _ in m.pairs) == [(0, 1), (1, 0)]
    assert (m.duplicates, m.unmatched) == (0, 0)


def test_left_over_near_a_true_object_is_a_duplicate_far_from_all_unmatched():
    found = np.array([[0.0, 0.0], [0.2, 0.0], [5.0, 5.0]])
    m = match_objects(found, np.array([[0.1, 0.0]]), 0.5)
    assert len(m.pairs) == 1 and (m.duplicates, m.unmatched) == (1, 1)
    assert m.pairs[0][:2] == (0, 0) and abs(m.pairs[0][2] - 0.1) < 1e-12


def test_nothing_found_or_nothing_true():
    assert (match_objects(np.zeros((0, 2)), np.array([[0.0, 0.0]]), 1.0).pairs, 0) == ([], 0)
    m = match_objects(np.array([[0.0, 0.0]]), np.zeros((0, 2)), 1.0)
    assert (m.pairs, m.duplicates, m.unmatched) == ([], 0, 1)

"""Bidirectional matching (eq. 10-11) on constructed local and global grids."""
import numpy as np

from fixtures import constructed_grid
from onlinepg_ti.panoptic.matching import instance_features, match_instances


def grid(parts, D=4):
    return constructed_grid(parts, D)


def test_matches_overlapping_instances_and_leaves_new_ones():
    glob = grid([(range(0, 100), 10, 0), (range(100, 200), 11, 1), (range(1000, 1100), 12, 2)])
    local = grid([(range(0, 80), 0, 0), (list(range(100, 200)) + list(range(300, 350)), 1, 1),
                  (range(400, 450), 2, 0)])
    r = match_instances(local, glob)
    assert list(r.global_ids) == [10, 11]  # 12 is nowhere near the window: not a candidate
    assert r.pairs == [(0, 10), (1, 11)]
    # forward: local 0 covers all of A's observed part (80 of the 80 voxels the window saw) -> 1 + cos 1
    assert np.isclose(r.forward[0, 0], 2.0)
    # backward: the new region of local 1 does not count against it
    assert np.isclose(r.backward[1, 1], 2.0)


def test_a_match_must_agree_both_ways():
    # local 0 covers half of global 10; local 1 covers the other half and has its feature too
    glob = grid([(range(0, 100), 10, 0)])
    local = grid([(range(0, 50), 0, 0), (range(50, 100), 1, 0)])
    r = match_instances(local, glob)
    assert len(r.pairs) == 1 and r.pairs[0][1] == 10  # one-to-one


def test_no_candidates():
    glob = grid([(range(0, 10), 1, 0)])
    local = grid([(range(100, 110), 0, 0)])
    assert match_instances(local, glob).pairs == []


def test_instance_features_are_confidence_weighted_means():
    F = np.array([[1, 0], [0, 1], [1, 1]], np.float32)
    C = np.array([3.0, 1.0, 1.0], np.float32)
    T = np.array([5, 5, 7], np.int32)
    Z = instance_features(F, C, T, np.array([5, 7]))
    assert np.allclose(Z[0], np.array([3, 1]) / np.sqrt(10)) and np.allclose(Z[1], np.array([1, 1]) / np.sqrt(2))

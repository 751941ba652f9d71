"""Helpers of tools/make_results.py that shape published figures."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))


def test_depth_edges_marks_jumps_not_slopes():
    from make_results import depth_edges

    d = np.ones((6, 12))
    d[:, 6:] = 2.0  # a 1 m jump between columns 5 and 6
    d[:, :4] += (3 - np.arange(4)) * 0.02  # a 2 cm/px slope into the flat part: below max(5 cm, 3 %)
    got = depth_edges(d, margin=1)
    want = np.zeros((6, 12), bool)
    want[:, 4:8] = True  # the two columns of the jump, widened by one
    np.testing.assert_array_equal(got, want)
    assert not depth_edges(np.full((5, 5), 3.0)).any()

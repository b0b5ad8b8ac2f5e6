"""Per-vertex APs: the vectorised ranks against the reference's sort, ties included."""

import numpy as np
import pytest
from conftest import examples
from hypothesis import given, settings
from hypothesis import strategies as st

from olv2bench.metrics.kitsort import TieOrder, argsort
from olv2bench.metrics.top import confidence_cuts, vertex_aps
from olv2bench.testing import reference


@settings(max_examples=examples(120), deadline=None)
@given(st.integers(1, 6), st.integers(1, 40), st.integers(0, 2**31 - 1), st.sampled_from([TieOrder.KIT, TieOrder.STABLE]))
def test_vertex_aps_match_reference(rows, cols, seed, tie):
    rng = np.random.default_rng(seed)
    gt = rng.random((rows, cols)) < 0.3
    # Few distinct values: ties everywhere, relevant and irrelevant mixed, many rows above 16 entries.
    scores = rng.choice([0.2, 0.5, 0.5000001192092896, 0.75, 1.0], size=(rows, cols))
    aps, ranked = vertex_aps(gt, scores, 0.5, tie)
    for r in range(rows):
        want, nontrivial = reference._vertex_ap(list(np.flatnonzero(gt[r])), list(scores[r]), 0.5, tie)
        assert aps[r] == pytest.approx(want, rel=1e-6, abs=1e-7)
        assert ranked[r] == nontrivial


def test_confidence_cuts_match_reference():
    rng = np.random.default_rng(3)
    for _ in range(50):
        n = int(rng.integers(1, 40))
        conf = np.round(rng.random(n), 1)
        tp = rng.random(n) < 0.5
        order = argsort(-conf)
        n_gt = int(rng.integers(0, 30))
        got = confidence_cuts(conf, order, tp, n_gt)
        want = reference._cuts(list(conf), [int(x) for x in tp], n_gt, TieOrder.KIT)
        assert list(got) == want

"""Greedy matching of many frames in one pass equals the reference's frame-by-frame loop."""

import numpy as np
from conftest import examples
from hypothesis import given, settings
from hypothesis import strategies as st

from olv2bench.constants import TieOrder
from olv2bench.metrics.matching import greedy_match_frames
from olv2bench.testing.reference import _tpfp

THRESHOLDS = (1.0, 2.0, 3.0)


@st.composite
def frames(draw):
    out = []
    for _ in range(draw(st.integers(0, 4))):
        G, P = draw(st.integers(0, 5)), draw(st.integers(0, 6))
        # a few distinct values, so that nearest-GT ties and threshold ties occur
        d = np.array(draw(st.lists(st.sampled_from([0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 7.0, np.nan]),
                                   min_size=G * P, max_size=G * P)), dtype=np.float64).reshape(G, P)
        conf = draw(st.lists(st.sampled_from([0.1, 0.5, 0.9]), min_size=P, max_size=P))
        out.append((d, conf))
    return out


@settings(max_examples=examples(80), deadline=None)
@given(frames())
def test_frames_matched_together_equal_each_frame_matched_alone(fs):
    # the reference visits predictions by descending confidence, ties in index order (a stable sort)
    orders = [np.argsort(-np.asarray(conf, dtype=np.float64), kind="stable") for _, conf in fs]
    got = greedy_match_frames([d for d, _ in fs], orders, THRESHOLDS)
    assert len(got) == len(fs)
    for (d, conf), (tp, match) in zip(fs, got):
        assert tp.shape == match.shape == (len(THRESHOLDS), d.shape[1])
        for k, t in enumerate(THRESHOLDS):
            want_tp, want_match = _tpfp(d.tolist(), conf, t, TieOrder.STABLE)
            assert tp[k].tolist() == [bool(x) for x in want_tp]
            assert [int(m) for m, ok in zip(match[k], tp[k]) if ok] == [m for m in want_match if m is not None]

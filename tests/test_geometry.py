"""Distances: the vectorised geometry against similaritymeasures and the slow reference."""

import numpy as np
import pytest
from conftest import examples
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from olv2bench.frames.frame import gt_frame, pred_frame
from olv2bench.metrics import geometry
from olv2bench.testing import reference

similaritymeasures = pytest.importorskip("similaritymeasures")

def _frames(gts, preds):
    n = len(gts)
    gt = gt_frame(("val", "s", "0"), {
        "lane_centerline": [{"id": i, "points": g} for i, g in enumerate(gts)], "traffic_element": [],
        "topology_lclc": np.zeros((n, n)), "topology_lcte": np.zeros((n, 0))})
    m = len(preds)
    pred = pred_frame(("val", "s", "0"), {
        "lane_centerline": [{"id": i, "points": p, "confidence": 0.5} for i, p in enumerate(preds)],
        "traffic_element": [], "topology_lclc": np.zeros((m, m)), "topology_lcte": np.zeros((m, 0))})
    return gt, pred


curves = st.integers(1, 14).flatmap(
    lambda n: hnp.arrays(np.float64, (n, 3), elements=st.floats(-30, 30, allow_nan=False, width=32))
)


@settings(max_examples=examples(100), deadline=None)
@given(curves, curves)
def test_frechet_matches_similaritymeasures_and_reference(a, b):
    oracle = similaritymeasures.frechet_dist(b, a, p=2)
    slow = reference.frechet(a, b)
    c = np.sqrt(((b[:, None, :] - a[None, :, :]) ** 2).sum(-1))[None]
    fast = geometry.discrete_frechet(c)[0]
    assert slow == pytest.approx(oracle, rel=1e-12, abs=1e-12)
    assert fast == pytest.approx(oracle, rel=1e-12, abs=1e-12)


@settings(max_examples=examples(60), deadline=None)
@given(st.lists(curves.filter(lambda x: len(x) >= 2), min_size=1, max_size=4),
       st.lists(curves, min_size=1, max_size=5), st.floats(0, 2))
def test_lane_matrix_matches_reference(gts, preds, shift):
    gts = [g.astype(np.float32) for g in gts]
    preds = [p.astype(np.float32) for p in preds] + [gts[0] + np.float32(shift)]
    g, p = _frames(gts, preds)
    r = geometry.ego_relaxation(g.lanes.xyz, g.lanes.offsets, g.lanes.rank)
    fast = geometry.lane_distance_matrix(g, p)
    for i, g in enumerate(gts):
        ri = reference._relaxation(g)
        assert r[i] == pytest.approx(ri, rel=1e-7)
        for j, p in enumerate(preds):
            slow = reference.frechet(g, p) * ri if reference.chamfer(g, p) * ri < 3.0 else 1024.0
            if slow < 3.0 or fast[i, j] < 3.0:
                assert fast[i, j] == pytest.approx(slow, rel=1e-9)
            else:  # both too far to match at any threshold
                assert fast[i, j] >= 3.0 and slow >= 3.0


def test_closed_loop_gt_drops_its_repeated_point_for_the_prefilter():
    t = np.linspace(0, 2 * np.pi, 11)
    loop = np.column_stack([5 * np.cos(t), 5 * np.sin(t), np.zeros(11)]).astype(np.float32)
    loop[-1] = loop[0]
    pred = loop + np.float32(0.3)
    fast = geometry.lane_distance_matrix(*_frames([loop], [pred]))[0, 0]
    assert fast == pytest.approx(reference.frechet(loop, pred) * reference._relaxation(loop))


boxes = st.tuples(st.floats(0, 1900), st.floats(0, 1000), st.floats(1, 400), st.floats(1, 400)).map(
    lambda b: np.array([[b[0], b[1]], [b[0] + b[2], b[1] + b[3]]])
)


@settings(max_examples=examples(100), deadline=None)
@given(st.lists(boxes, min_size=1, max_size=4), st.lists(boxes, min_size=1, max_size=4),
       st.sampled_from([np.float16, np.float32, np.float64]))
def test_te_distance_matches_scalar_reference(gts, preds, pdtype):
    g = np.stack(gts).astype(np.float32)
    p = np.stack(preds).astype(pdtype)
    rank = {np.float16: 0, np.float32: 1, np.float64: 2}[pdtype]
    fast = geometry.te_distance_matrix(g.astype(np.float64), np.ones(len(g), int),
                                       p.astype(np.float64), np.full(len(p), rank))
    for i in range(len(g)):
        for j in range(len(p)):
            slow = reference.iou_distance(g[i], p[j])
            if np.isnan(slow):
                assert np.isnan(fast[i, j])
            else:
                assert fast[i, j] == slow


def test_float16_area_overflow_gives_nan():
    g = np.array([[[0.0, 0.0], [400.0, 400.0]]])
    p = np.array([[[10.0, 10.0], [310.0, 310.0]]])  # inside: 90,000 px^2 > float16 max
    d = geometry.te_distance_matrix(g, np.array([1]), p, np.array([0]))
    assert np.isnan(d[0, 0])  # intersection and union both overflow: inf - inf
    d32 = geometry.te_distance_matrix(g, np.array([1]), p, np.array([1]))
    assert d32[0, 0] == pytest.approx(1 - 90000 / 160000)


def test_lanes_piled_on_one_another_are_refused_past_the_frame_limit(monkeypatch):
    """Identical lanes by the hundred make every pair a candidate: a frame whose pairs need more than
    MAX_POINT_DISTANCES_PER_FRAME point distances is refused, naming the frame; one at the limit gets the same
    distances as without a limit."""
    from olv2bench.errors import InputError

    lane = np.stack([np.linspace(0.0, 20.0, 11), np.zeros(11), np.zeros(11)], axis=1)
    k, per_pair = 5, 11 * 11
    pair = _frames([lane] * k, [lane] * k)
    unlimited = geometry.lane_distance_matrices([pair])[0]
    monkeypatch.setattr(geometry, "MAX_POINT_DISTANCES_PER_FRAME", k * k * per_pair)
    np.testing.assert_array_equal(geometry.lane_distance_matrices([pair])[0], unlimited)
    assert (unlimited == 0).all()
    with pytest.raises(InputError) as refused:
        geometry.lane_distance_matrices([_frames([lane] * k, [lane] * (k + 1))])
    assert str(refused.value).startswith("frame val/s/0: ") and f"needs {k * (k + 1) * per_pair:.3g} point" in str(
        refused.value)

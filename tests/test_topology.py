"""Per-vertex APs: the vectorised ranks against the reference's sort, ties included."""

import math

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


@settings(max_examples=examples(40), deadline=None)
@given(st.lists(st.tuples(st.integers(0, 30), st.integers(0, 12), st.sampled_from([np.float16, np.float32, np.float64])),
                min_size=1, max_size=8), st.integers(0, 2**31 - 1))
def test_confidence_cuts_of_many_frames_equal_each_frame_alone(frames, seed):
    """The batch (frames of other sizes and dtypes, some empty, some without GT) is the reference frame by frame."""
    from olv2bench.metrics.top import _confidence_cuts_batch

    rng = np.random.default_rng(seed)
    confs = [np.round(rng.random(n), 1).astype(dtype) for n, _, dtype in frames]
    tps = [rng.random(n) < 0.5 for n, _, _ in frames]
    orders = [argsort(-c.astype(np.float64)) for c in confs]
    got = _confidence_cuts_batch(confs, orders, tps, [g for _, g, _ in frames])
    for n, (conf, tp, (_, n_gt, _)) in enumerate(zip(confs, tps, frames)):
        if not len(conf):
            assert np.all(got[n] == np.inf)  # nothing is kept
        else:
            assert list(got[n]) == reference._cuts(list(conf), [int(x) for x in tp], n_gt, TieOrder.KIT)


def _lcg_bits(n, seed):
    x, out = seed, []
    for _ in range(n):
        x = (1103515245 * x + 12345) % 2**31
        out.append((x >> 16) % 5 < 2)
    return np.array(out)


# np.dot(precisions, rel) of the kit's per-vertex AP, as numpy 1.23.5 with its
# OpenBLAS computes it on Zen (and Haswell) cores, the official numbers' machines.
_PINNED_DOTS = [(7, 1, "0x1.141d42p+0"), (31, 2, "0x1.99d77ep+2"), (32, 3, "0x1.f9e55cp+1"), (45, 4, "0x1.f417a8p+2"),
                (64, 5, "0x1.c4019ap+3"), (150, 6, "0x1.a32ec2p+4"), (257, 7, "0x1.555c32p+5")]


@pytest.mark.parametrize("n, seed, dot", _PINNED_DOTS)
def test_vertex_ap_sums_as_the_kits_blas_does(n, seed, dot):
    rel = _lcg_bits(n, seed)
    scores = np.linspace(1.0, 0.6, n)[None, :]  # distinct, all predicted, in rank order
    aps, ranked = vertex_aps(rel[None, :], scores, 0.5, TieOrder.KIT)
    assert ranked[0] and aps[0] == float.fromhex(dot) / rel.sum()


@settings(max_examples=examples(60), deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([1, 10]), st.sampled_from([1.0, 0.5000001192092896]),
       st.sampled_from([0.0, 0.5]), st.sampled_from([TieOrder.KIT, TieOrder.STABLE]), st.booleans())
def test_ranking_from_gt_entries_equals_building_the_rows(seed, n_cuts, scale, threshold, tie, repeat_cuts):
    """The fast path of TOP (ranks from the GT entries, every cut at once, equal consecutive cuts ranked once)
    against the general one (every distinct row built and ranked by vertex_aps), on frames with ties everywhere
    and wide rows."""
    from olv2bench.metrics import top

    rng = np.random.default_rng(seed)
    F, T = int(rng.integers(1, 5)), 3
    shapes = [(int(rng.integers(1, 30)), int(rng.integers(1, 30))) for _ in range(F)]
    R, C = max(r for r, _ in shapes), max(c for _, c in shapes)
    gt_values = np.zeros((F, R, C))
    x = np.full((F, T, R, C), -np.inf)
    rows_valid, cols_valid = np.zeros((F, R), bool), np.zeros((F, C), bool)
    for f, (r, c) in enumerate(shapes):
        gt_values[f, :r, :c] = rng.random((r, c)) < 0.3
        x[f, :, :r, :c] = rng.choice([0.0, 0.3, 0.5, scale, 0.75, 1.0], size=(T, r, c))
        rows_valid[f, :r], cols_valid[f, :c] = True, True
    unused = np.zeros((F, T, R)), np.zeros((F, T, C)), np.zeros((F, T, R), bool), np.zeros((F, T, C), bool)
    base = top._TermFrames(list(range(F)), gt_values != 0, gt_values, x, rows_valid, cols_valid, *unused,
                           cols_are_lanes=False, threshold=threshold)
    rows_kept = (rng.random((F, T, n_cuts, R)) < 0.7) & rows_valid[:, None, None, :]
    cols_kept = (rng.random((F, T, n_cuts, C)) < 0.7) & cols_valid[:, None, None, :]
    if repeat_cuts:  # runs of equal matrices, as consecutive confidence cuts often give
        for r in range(1, n_cuts):
            same = rng.random((F, T)) < 0.6
            rows_kept[:, :, r][same] = rows_kept[:, :, r - 1][same]
            cols_kept[:, :, r][same] = cols_kept[:, :, r - 1][same]
    fill = base.fill(scale)
    for b, fl, rk, ck in ((base, fill, rows_kept, cols_kept),
                          (base.transposed(), fill.transpose(0, 2, 1), cols_kept, rows_kept)):
        fast, _, _ = top._row_values(b, fl, rk, ck, threshold, tie)
        f, slow = top._rank_changed_rows(b, fl, rk, ck, threshold, tie)
        for frame in range(F):
            assert math.fsum(fast[frame]) == math.fsum(slow[f == frame].tolist())


@settings(max_examples=examples(10), deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["v1.0", "v1.1"]), st.sampled_from(["kit", "stable"]),
       st.sampled_from([64, 700, 5000]))
def test_working_memory_bounds_change_no_number(seed, protocol, tie_order, budget):
    """TOP cut into small pieces (GT entries a chunk at a time, a frame at a time, rows built in parts)
    gives the numbers of one piece, on frames with dense GT topology."""
    import olv2bench
    from olv2bench.metrics import top
    from olv2bench.testing import synthetic

    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=3, lanes=12, elements=4, segments=1),
                                   synthetic.PredSpec(quality=0.8, seed=seed), seed=seed)
    for entry in gt.values():  # dense GT topology: many entries a row
        ann = entry["annotation"]
        ann["topology_lclc"] = (np.random.default_rng(seed).random(ann["topology_lclc"].shape) < 0.6).astype(np.float32)
    whole = olv2bench.evaluate(gt, pred, protocol, tie_order=tie_order)
    saved = top._PAD_ENTRIES
    top._PAD_ENTRIES = budget
    try:
        pieces = olv2bench.evaluate(gt, pred, protocol, tie_order=tie_order)
    finally:
        top._PAD_ENTRIES = saved
    assert (pieces["TOP_ll"], pieces["TOP_lt"]) == (whole["TOP_ll"], whole["TOP_lt"])

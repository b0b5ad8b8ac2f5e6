"""The fast engine against the slow reference, and the properties a metric must keep."""

import copy
import warnings

import numpy as np
import pytest
from conftest import examples
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import olv2bench
from olv2bench.config import EvalConfig
from olv2bench.evaluator import pair_frames
from olv2bench.frames.dataset import ground_truth_from_dict, predictions_from_dict
from olv2bench.testing import synthetic
from olv2bench.testing.reference import reference_scores

METRICS = ("DET_l", "DET_t", "TOP_ll", "TOP_lt", "OLS")

cases = st.builds(
    lambda seed, frames, lanes, elements, q, dtype, dec, pts: synthetic.make_case(
        synthetic.SceneSpec(frames=frames, lanes=lanes, elements=elements, segments=2),
        synthetic.PredSpec(quality=q, dtype=dtype, confidence_decimals=dec, points=pts, seed=seed),
        seed=seed,
    ),
    st.integers(0, 10_000),
    st.integers(1, 3),
    st.integers(0, 7),
    st.integers(0, 4),
    st.floats(0.0, 1.0),
    st.sampled_from(["float32", "float16", "float64"]),
    st.sampled_from([None, 1, 2]),
    st.sampled_from([2, 5, 11]),
)


def _quiet(fn, *a, **k):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*a, **k)


@settings(max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cases, st.sampled_from(["v1.0", "v1.1"]), st.sampled_from(["kit", "stable"]))
def test_engine_equals_reference(case, protocol, tie_order):
    gt, pred = case
    g, p = ground_truth_from_dict(gt), predictions_from_dict(pred)
    pairs = list(pair_frames(g, p))
    fast = _quiet(olv2bench.evaluate, g, p, protocol, tie_order=tie_order)
    slow = _quiet(reference_scores, [a for a, _ in pairs], [b for _, b in pairs],
                  EvalConfig(protocol=protocol, tie_order=tie_order))
    for k in METRICS:
        assert fast[k] == pytest.approx(slow[k], abs=1e-9), k


def _perfect(gt, step=1e-3):
    results = {}
    for token, entry in gt.items():
        ann = copy.deepcopy(entry["annotation"])
        for i, lane in enumerate(ann["lane_centerline"]):
            lane["confidence"] = 1.0 - i * step
            lane["id"] = i
        for j, te in enumerate(ann["traffic_element"]):
            te["confidence"] = 1.0 - j * step
            te["id"] = 10_000 + j
        ann["topology_lclc"] = ann["topology_lclc"].astype(np.float32)
        ann["topology_lcte"] = ann["topology_lcte"].astype(np.float32)
        results[token] = {"predictions": ann}
    return {"method": "perfect", "results": results}


@settings(max_examples=examples(15), deadline=None)
@given(st.integers(0, 1000), st.sampled_from([("v1.0", 0.0), ("v1.1", 0.0), ("v1.1", 1e-3)]))
def test_perfect_predictions_score_one(seed, protocol_step):
    """A copy of the GT scores 1 everywhere: with every confidence 1.0 (the
    kit's dummy evaluation) under both protocols, with distinct ones under v1.1."""
    protocol, step = protocol_step
    gt = synthetic.make_ground_truth(synthetic.SceneSpec(frames=3, lanes=6, elements=3), seed=seed)
    assume(all(e["annotation"]["traffic_element"] and e["annotation"]["lane_centerline"] for e in gt.values()))
    r = _quiet(olv2bench.evaluate, gt, _perfect(gt, step), protocol)
    for k in METRICS:
        assert r[k] == pytest.approx(1.0, abs=1e-6), k


def test_v1_0_cuts_penalise_a_perfect_copy_with_graded_confidences():
    """Known v1.0 behaviour: at low cuts only the most confident matches fill S,
    and every other GT non-edge becomes a full-confidence false edge."""
    gt = synthetic.make_ground_truth(synthetic.SceneSpec(frames=3, lanes=8, elements=3), seed=1)
    r = _quiet(olv2bench.evaluate, gt, _perfect(gt, 1e-2), "v1.0")
    assert r["DET_l"] == pytest.approx(1.0) and r["TOP_ll"] < 0.9


@settings(max_examples=examples(20), deadline=None)
@given(cases, st.integers(0, 2**31 - 1), st.sampled_from(["v1.0", "v1.1"]))
def test_permuting_predictions_changes_nothing(case, seed, protocol):
    gt, pred = case
    rng = np.random.default_rng(seed)
    perm_pred = copy.deepcopy(pred)
    serial = iter(range(1, 10**6))
    for token, entry in perm_pred["results"].items():
        p = entry["predictions"]
        L, T = len(p["lane_centerline"]), len(p["traffic_element"])
        # Distinct confidences over all frames (AP ranks the frames' predictions
        # together), so that no tie order is involved.
        for lane in pred["results"][token]["predictions"]["lane_centerline"]:
            lane["confidence"] = float(lane["confidence"]) * 0.5 + next(serial) * 1e-9
        for te in pred["results"][token]["predictions"]["traffic_element"]:
            te["confidence"] = float(te["confidence"]) * 0.5 + next(serial) * 1e-9
        src = pred["results"][token]["predictions"]
        lp, tq = rng.permutation(L), rng.permutation(T)
        p["lane_centerline"] = [src["lane_centerline"][i] for i in lp]
        p["traffic_element"] = [src["traffic_element"][j] for j in tq]
        p["topology_lclc"] = src["topology_lclc"][np.ix_(lp, lp)]
        p["topology_lcte"] = src["topology_lcte"][np.ix_(lp, tq)]
    a = _quiet(olv2bench.evaluate, gt, pred, protocol)
    b = _quiet(olv2bench.evaluate, gt, perm_pred, protocol)
    for k in METRICS:
        assert a[k] == pytest.approx(b[k], abs=1e-12), k


@settings(max_examples=examples(20), deadline=None)
@given(cases, st.integers(1, 4), st.sampled_from(["v1.0", "v1.1"]))
def test_batching_streaming_merging_equal_one_shot(case, n_parts, protocol):
    gt, pred = case
    one = _quiet(olv2bench.evaluate, gt, pred, protocol)
    tokens = list(gt)
    # Contiguous shards in GT order, merged in order.
    shards = np.array_split(np.arange(len(tokens)), n_parts)
    evs = []
    for idx in shards:
        ev = olv2bench.Evaluator(protocols=protocol)
        for i in idx:
            t = tokens[i]
            ev.update(t, gt[t]["annotation"], pred["results"][t]["predictions"])
        evs.append(ev)
    merged = evs[0]
    for ev in evs[1:]:
        merged.merge(ev)
    m = _quiet(merged.compute)
    assert len(merged) == len(tokens) and [len(ev) for ev in evs[1:]] == [len(s) for s in shards[1:]]
    assert m.counts == one.counts
    for k in METRICS:
        assert m[k] == one[k], k


def test_jobs_give_identical_results():
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=12, lanes=8, elements=4),
                                   synthetic.PredSpec(quality=0.6, confidence_decimals=1))
    a = _quiet(olv2bench.evaluate, gt, pred, "v1.0").to_dict()
    b = _quiet(olv2bench.evaluate, gt, pred, "v1.0", jobs=2).to_dict()
    assert a == b


def test_evaluator_reset_and_duplicate_token():
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=2))
    ev = olv2bench.Evaluator()
    t = next(iter(gt))
    ev.update(t, gt[t]["annotation"], pred["results"][t]["predictions"])
    with pytest.raises(olv2bench.InputError, match="already added"):
        ev.update(t, gt[t]["annotation"], pred["results"][t]["predictions"])
    ev.reset()
    assert len(ev) == 0
    with pytest.raises(ValueError, match="different configurations"):
        olv2bench.Evaluator(protocols="v1.0").merge(olv2bench.Evaluator(protocols="v1.1"))


@settings(max_examples=examples(25), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cases, st.sampled_from(["v1.0", "v1.1"]), st.sampled_from([-0.5, 0.0, 0.3, 0.9, 1.0, 1.2]))
def test_engine_equals_reference_at_other_edge_thresholds(case, protocol, threshold):
    """Where fill entries are (or are not) predicted, and GT entries of unmatched vertices too (threshold < 0)."""
    gt, pred = case
    g, p = ground_truth_from_dict(gt), predictions_from_dict(pred)
    pairs = list(pair_frames(g, p))
    config = EvalConfig(protocol=protocol, edge_confidence_threshold=threshold)
    fast = _quiet(olv2bench.evaluate, g, p, config=config)
    slow = _quiet(reference_scores, [a for a, _ in pairs], [b for _, b in pairs], config)
    for k in ("TOP_ll", "TOP_lt"):
        assert fast[k] == pytest.approx(slow[k], abs=1e-9), k

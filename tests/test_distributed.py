"""Distributed validation: strided shards (DistributedSampler) merged in any order give the one-shot numbers under order=."""

import functools
import pickle
import warnings

import pytest
from conftest import examples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import olv2bench
from olv2bench.evaluator import pair_frames
from olv2bench.frames.dataset import ground_truth_from_dict, predictions_from_dict
from olv2bench.testing import synthetic

METRICS = ("DET_l", "DET_t", "TOP_ll", "TOP_lt", "OLS")


def _tie_heavy(seed, frames=12, dtype="float16"):
    gt, pred = synthetic.make_case(
        synthetic.SceneSpec(frames=frames, lanes=8, elements=4, segments=3),
        synthetic.PredSpec(quality=0.5, confidence_decimals=1, dtype=dtype, seed=seed),
        seed=seed,
    )
    return ground_truth_from_dict(gt), predictions_from_dict(pred)


CASES = {seed: _tie_heavy(seed) for seed in range(3)}


def _shards(g, p, world, tie_order, order=None):
    """What each rank's evaluator holds under DistributedSampler(shuffle=False): tokens[r::world]."""
    pairs = pair_frames(g, p)
    out = []
    for rank in range(world):
        ev = olv2bench.Evaluator(tie_order=tie_order, order=order)
        for gf, pf in pairs[rank::world]:
            ev.update(gf.token, gf, pf)
        out.append(ev)
    return out


def _merge(shards, ranks):
    gathered = [pickle.loads(pickle.dumps(shards[r])) for r in ranks]  # as all_gather_object does
    total = gathered[0]
    for other in gathered[1:]:
        total.merge(other)
    return total


def _same(a, b):
    da, db = a.to_dict(), b.to_dict()
    for key in ("warnings", "submission"):
        da.pop(key), db.pop(key)
    assert da == db


@functools.lru_cache(maxsize=None)
def _one_shot(seed, protocol, tie_order):
    """The one-shot result of a case, computed once for all the examples that shard it."""
    g, p = CASES[seed]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return olv2bench.evaluate(g, p, protocol, tie_order=tie_order)


@settings(max_examples=examples(25), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.sampled_from(sorted(CASES)),
    world=st.integers(2, 5),
    tie_order=st.sampled_from(["kit", "stable"]),
    protocol=st.sampled_from(["v1.0", "v1.1"]),
    where=st.sampled_from(["compute", "constructor"]),
    data=st.data(),
)
def test_strided_shards_merged_in_any_order_equal_one_shot(seed, world, tie_order, protocol, where, data):
    g, p = CASES[seed]
    tokens = list(g.frames)
    one = _one_shot(seed, protocol, tie_order)
    ranks = data.draw(st.permutations(range(world)))
    shards = []
    for rank in range(world):
        ev = olv2bench.Evaluator(protocols=protocol, tie_order=tie_order, order=tokens if where == "constructor" else None)
        for gf, pf in pair_frames(g, p)[rank::world]:
            ev.update(gf.token, gf, pf)
        shards.append(ev)
    total = _merge(shards, ranks)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # with an order there is nothing to warn about
        got = total.compute(order=tokens) if where == "compute" else total.compute()
    _same(got, one)
    assert all(got[m] == one[m] for m in METRICS)


def test_rank_order_merge_without_order_moves_det_l_and_warns():
    g, p = CASES[0]
    for tie_order in ("kit", "stable"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            one = olv2bench.evaluate(g, p, tie_order=tie_order)
        total = _merge(_shards(g, p, 3, tie_order), [0, 1, 2])
        with pytest.warns(olv2bench.OLV2BenchWarning, match="order="):
            merged = total.compute()
        assert merged["DET_l"] != one["DET_l"]  # the silent difference the order= fixes
        assert total.compute(order=list(g.frames))["DET_l"] == one["DET_l"]


def test_contiguous_shards_in_rank_order_do_not_warn():
    g, p = CASES[1]
    pairs = pair_frames(g, p)
    assert [gf.token for gf, _ in pairs] == sorted(g.frames)  # synthetic tokens are in token order
    parts = []
    for lo in range(0, len(pairs), 4):
        ev = olv2bench.Evaluator()
        for gf, pf in pairs[lo:lo + 4]:
            ev.update(gf.token, gf, pf)
        parts.append(ev)
    total = _merge(parts, range(len(parts)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        one = olv2bench.evaluate(g, p)
    with warnings.catch_warnings():
        warnings.simplefilter("error", olv2bench.OLV2BenchWarning)
        got = total.compute()
    assert all(got[m] == one[m] for m in METRICS)


def test_no_tie_no_warning():
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=6, lanes=5, elements=3),
                                   synthetic.PredSpec(seed=3, dtype="float64"))
    g, p = ground_truth_from_dict(gt), predictions_from_dict(pred)
    total = _merge(_shards(g, p, 2, "stable"), [1, 0])
    with warnings.catch_warnings():
        warnings.simplefilter("error", olv2bench.OLV2BenchWarning)
        total.compute()


def test_order_must_name_exactly_the_frames_added():
    g, p = CASES[2]
    tokens = list(g.frames)
    total = _merge(_shards(g, p, 2, "kit"), [0, 1])
    with pytest.raises(olv2bench.InputError, match="not in order"):
        total.compute(order=tokens[:-1])
    with pytest.raises(olv2bench.InputError, match="never added"):
        total.compute(order=tokens + [("val", "nope", "1")])
    with pytest.raises(olv2bench.InputError, match="more than once"):
        total.compute(order=tokens + tokens[:1])
    with pytest.raises(TypeError):
        total.compute(order="val/seg/1")
    half = _shards(g, p, 2, "kit")[0]
    with pytest.raises(olv2bench.InputError, match="never added"):  # dropped frames (drop_last) cannot pass silently
        half.compute(order=tokens)
    ordered = olv2bench.Evaluator(order=tokens[1:])
    gf, pf = pair_frames(g, p)[0]
    with pytest.raises(olv2bench.InputError, match="not in the evaluator's order"):  # refused at once, on its rank
        ordered.update(gf.token, gf, pf)
    with pytest.raises(olv2bench.InputError, match="not in the evaluator's order"):
        ordered.merge(_shards(g, p, 2, "kit")[0])
    assert len(ordered) == 0


def test_merge_refuses_different_orders_and_repeated_frames():
    g, p = CASES[2]
    tokens = list(g.frames)
    a = _shards(g, p, 2, "kit", order=tokens)
    b = _shards(g, p, 2, "kit", order=tokens[::-1])
    with pytest.raises(ValueError, match="different frame orders"):
        a[0].merge(b[1])
    c = _shards(g, p, 2, "kit")
    with pytest.raises(olv2bench.InputError, match="in both evaluators"):
        c[0].merge(_shards(g, p, 2, "kit")[0])
    # an evaluator without an order takes the other's
    merged = c[1].merge(a[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        one = olv2bench.evaluate(g, p)
    assert merged.compute()["DET_l"] == one["DET_l"]


def test_zero_frames_is_an_error():
    with pytest.raises(ValueError, match="no frame"):
        olv2bench.Evaluator().compute()
    ev = olv2bench.Evaluator()
    ev.merge(olv2bench.Evaluator())
    with pytest.raises(ValueError, match="no frame"):
        ev.compute()
    with pytest.raises(ValueError, match="no frame"):
        olv2bench.evaluate({}, {"method": "x", "results": {}})


def test_both_protocols_with_order():
    g, p = CASES[1]
    tokens = list(g.frames)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        one = olv2bench.evaluate_protocols(g, p, ("v1.0", "v1.1"))
    shards = []
    for rank in range(3):
        ev = olv2bench.Evaluator(protocols=("v1.0", "v1.1"), order=tokens)
        for gf, pf in pair_frames(g, p)[rank::3]:
            ev.update(gf.token, gf, pf)
        shards.append(ev)
    total = _merge(shards, [2, 0, 1])
    got = total.compute_all()
    for proto in ("v1.0", "v1.1"):
        _same(got[proto], one[proto])


def test_a_single_evaluator_fed_out_of_order_warns_too():
    g, p = CASES[0]
    pairs = pair_frames(g, p)
    ev = olv2bench.Evaluator()
    for gf, pf in pairs[::-1]:  # e.g. a shuffled loader
        ev.update(gf.token, gf, pf)
    with pytest.warns(olv2bench.OLV2BenchWarning, match="not in token order"):
        ev.compute()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        one = olv2bench.evaluate(g, p)
    _same(ev.compute(order=list(g.frames)), one)

"""Smaller pieces: evaluator pickling (multi-GPU), the evidence store, close/far, the human table."""

import pickle
import warnings

import numpy as np
import pytest
from conftest import case_paths
from helpers import run_cli

import olv2bench
from olv2bench.config import EvalConfig
from olv2bench.evaluator import pair_frames, result_from_evidence
from olv2bench.frames.dataset import ground_truth_from_dict, predictions_from_dict
from olv2bench.leaderboard.store import load_evidence, save_evidence
from olv2bench.metrics.breakdown import close_far_split, close_lanes
from olv2bench.parallel import evidence_for_pairs
from olv2bench.testing import synthetic
from olv2bench.testing.reference import reference_scores

METRICS = ("DET_l", "DET_t", "TOP_ll", "TOP_lt", "OLS")


@pytest.fixture(scope="module")
def case():
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=6, lanes=9, elements=4),
                                   synthetic.PredSpec(quality=0.6, confidence_decimals=1, seed=4))
    return ground_truth_from_dict(gt), predictions_from_dict(pred)


def test_evaluator_survives_pickling_as_all_gather_does(case):
    g, p = case
    pairs = list(pair_frames(g, p))
    a, b = olv2bench.Evaluator(protocols="v1.0"), olv2bench.Evaluator(protocols="v1.0")
    for gf, pf in pairs[:3]:
        a.update(gf.token, gf, pf)
    for gf, pf in pairs[3:]:
        b.update(gf.token, gf, pf)
    gathered = [pickle.loads(pickle.dumps(e)) for e in (a, b)]
    merged = gathered[0].merge(gathered[1]).compute()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        one = olv2bench.evaluate(g, p, "v1.0")
    assert all(merged[m] == one[m] for m in METRICS)


def test_evidence_store_round_trip(case, tmp_path):
    g, p = case
    ev = evidence_for_pairs(list(pair_frames(g, p)), EvalConfig(), ("v1.0", "v1.1"))
    save_evidence(ev, tmp_path / "e.npz")
    back = load_evidence(tmp_path / "e.npz")
    for proto in ("v1.0", "v1.1"):
        a = result_from_evidence(ev, EvalConfig(protocol=proto)).to_dict()
        b = result_from_evidence(back, EvalConfig(protocol=proto)).to_dict()
        assert a == b


def test_close_far_split(case):
    g, p = case
    parts = close_far_split(g, p)
    for token, frame in g.frames.items():
        close, far = parts["close"][0].frames[token], parts["far"][0].frames[token]
        assert close.num_lanes + far.num_lanes == frame.num_lanes
        assert (np.abs(close.lanes.xyz[:, 0]) <= 25).all()
        assert close.topology_ll.shape == (close.num_lanes, close.num_lanes)
        assert close.topology_lt.shape == (close.num_lanes, frame.num_elements)
        keep = close_lanes(frame)
        assert np.array_equal(close.topology_ll, frame.topology_ll[np.ix_(keep, keep)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = olv2bench.evaluate(*parts["close"], "v1.1")
    close_gt, close_pred = parts["close"]
    assert r.counts["gt_lanes"] == sum(f.num_lanes for f in close_gt.frames.values()) < g_lanes(g)
    assert r.counts["pred_lanes"] == sum(f.num_lanes for f in close_pred.frames.values())
    # The close part is scored as any prediction set: as the slow reference scores it.
    pairs = list(pair_frames(close_gt, close_pred))
    ref = reference_scores([a for a, _ in pairs], [b for _, b in pairs], EvalConfig(protocol="v1.1"))
    for k in ("DET_l", "DET_t", "TOP_ll", "TOP_lt", "OLS"):
        assert r[k] == pytest.approx(ref[k], abs=1e-9), k


def g_lanes(gt):
    return sum(f.num_lanes for f in gt.frames.values())


def test_human_table_names_the_protocol():
    pred, gt = case_paths("public-edge")
    out = run_cli("score", pred, gt, "--protocol", "v1.0")
    assert out.returncode == 0
    assert out.stdout.splitlines()[0].split()[0] == "protocol" and "v1.0" in out.stdout
    assert "kit crashes" not in out.stderr


def test_stable_tie_order_is_named_and_differs_only_with_ties():
    pred, gt = case_paths("public-ties")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kit = olv2bench.evaluate(gt, pred, tie_order="kit")
        stable = olv2bench.evaluate(gt, pred, tie_order="stable")
    assert stable.to_dict()["config"]["tie_order"] == "stable"
    assert kit.ties["lane_confidences_tied"] > 0
    assert kit["DET_l"] != stable["DET_l"]


def test_update_accepts_whole_collection_entries():
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=2, lanes=5, elements=2))
    a, b = olv2bench.Evaluator(), olv2bench.Evaluator()
    for token, entry in gt.items():
        a.update(token, entry["annotation"], pred["results"][token]["predictions"])
        b.update(token, entry, pred["results"][token])
    assert a.compute().to_dict() == b.compute().to_dict()

"""Breakdowns (close/far, intersection, segment), per-frame rows, to_kit_dict, the intersection flag in readers."""

import dataclasses
import json
import pickle
import warnings

import numpy as np
import pytest
from conftest import METRICS, ROOT, examples, expected
from helpers import run_cli
from hypothesis import given, settings
from hypothesis import strategies as st

import olv2bench
from olv2bench.config import Breakdowns, EvalConfig
from olv2bench.evaluator import pair_frames
from olv2bench.frames.dataset import GroundTruth, ground_truth_from_dict, predictions_from_dict
from olv2bench.frames.frame import INTERSECTION_KEY
from olv2bench.frames.polylines import Polylines
from olv2bench.metrics import geometry
from olv2bench.result import frame_table
from olv2bench.testing import reference, synthetic

BD_DIR = ROOT / "fixtures" / "breakdowns"
BD_CASES = sorted(p.name for p in BD_DIR.iterdir() if (p / "expected_breakdowns.json").exists())
PARTS = ("close", "far", "intersection", "non_intersection")
TOL = 1e-6


def _paths(case):
    return str(BD_DIR / case / "pred.pkl"), str(BD_DIR / case / "gt.pkl")


def _quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)
        return fn(*args, **kwargs)


def test_breakdown_cases_are_present():
    assert len(BD_CASES) >= 20


@pytest.mark.parametrize("case", BD_CASES)
def test_breakdown_conformance(case):
    pred, gt = _paths(case)
    with open(BD_DIR / case / "expected_breakdowns.json") as fh:
        exp = json.load(fh)
    assert exp["x_limit_m"] == 25
    res = _quiet(olv2bench.evaluate_protocols, gt, pred, ("v1.0", "v1.1"), breakdowns="close-far,intersection")
    for proto in ("v1.0", "v1.1"):
        for part in PARTS:
            want, got = exp[proto][part], res[proto].breakdowns[part]
            assert got.protocol == proto
            if "devkit_error" in want:
                # The kit raises: no GT topology of a kind; that term is 0 and the part warns.
                assert got.warnings and (got["TOP_ll"] == 0.0 or got["TOP_lt"] == 0.0)
                continue
            for m in METRICS:
                assert abs(got[m] - want[m]) <= TOL, (proto, part, m, got[m], want[m])


def test_smerf_fork_numbers_equal_v1_0():
    # Where SMERF's own functions run, their numbers are the v1.0 ones (and so ours).
    checked = 0
    for case in BD_CASES:
        with open(BD_DIR / case / "expected_breakdowns.json") as fh:
            exp = json.load(fh)
        for kind in ("distance", "intersection"):
            fork = exp["smerf_fork"][kind]
            if "error" in fork:
                continue
            for part, numbers in fork.items():
                part = {"close": "close", "far": "far"}.get(part, part)
                if "devkit_error" in exp["v1.0"][part]:
                    continue
                for m in METRICS:
                    assert abs(numbers[m] - exp["v1.0"][part][m]) <= TOL
                checked += 1
    assert checked > 0


def _scene(frames=6, seed=3, quality=0.6, flags=True):
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=frames, lanes=10, elements=3, segments=3),
                                   synthetic.PredSpec(quality=quality, seed=seed, lanes=16))
    rng = np.random.default_rng(seed)
    for entry in gt.values():
        for lane in entry["annotation"]["lane_centerline"]:
            lane[INTERSECTION_KEY] = bool(rng.random() < 0.3)  # more flags than the generator's turns
            if not flags:
                del lane[INTERSECTION_KEY]
    return ground_truth_from_dict(gt), predictions_from_dict(pred)


def _smerf_nearest(g, p):
    """SMERF's assignment, plainly: relaxed Chamfer gate (no closed-lane drop), relaxed Fréchet, argmin."""
    d = np.full((g.num_lanes, p.num_lanes), 1024.0)
    for i, gp in enumerate(g.lane_points):
        r = reference._relaxation(gp)
        for j, pp in enumerate(p.lane_points):
            gg, qq = gp.astype(np.float64), pp.astype(np.float64)
            dm = np.sqrt(((qq[:, None, :] - gg[None, :, :]) ** 2).sum(-1))
            ch = (dm.min(1).mean() + dm.min(0).mean()) / 2
            if ch * r < 3.0:
                d[i, j] = reference.frechet(gg, qq) * r
    return d.argmin(0)


@settings(max_examples=examples(6), deadline=None)
@given(seed=st.integers(0, 10_000), quality=st.floats(0.2, 0.9))
@pytest.mark.filterwarnings("ignore:.*inverted traffic-element box:UserWarning")  # synthetic boxes, scored as the kit does
def test_nearest_gt_lane_is_smerfs_argmin(seed, quality):
    g, p = _scene(frames=2, seed=seed, quality=quality)
    pairs = list(pair_frames(g, p))
    # Pull some predictions a few metres sideways: their columns hold no value below 3 m.
    moved = []
    for gf, pf in pairs:
        xyz = pf.lanes.xyz.copy()
        xyz[: len(xyz) // 2, 1] += 3.5
        moved.append((gf, dataclasses.replace(pf, lanes=dataclasses.replace(pf.lanes, xyz=xyz))))
    dists = geometry.lane_distance_matrices(moved)
    got = geometry.nearest_gt_lanes(moved, dists)
    for (gf, pf), near in zip(moved, got):
        assert np.array_equal(near, _smerf_nearest(gf, pf))


def test_nearest_gt_lane_edge_cases():
    g, p = _scene(frames=1)
    gf, pf = next(iter(pair_frames(g, p)))
    far = dataclasses.replace(pf, lanes=dataclasses.replace(pf.lanes, xyz=pf.lanes.xyz + 500.0))  # every column all-sentinel: argmin is 0
    assert not geometry.nearest_gt_lanes([(gf, far)], geometry.lane_distance_matrices([(gf, far)]))[0].any()
    empty = dataclasses.replace(gf, lanes=Polylines.empty(), ll=np.zeros((0, 0)),
                                lt=np.zeros((0, gf.num_elements)), lane_ids=(), lane_intersection=np.zeros(0, bool))
    assert geometry.nearest_gt_lanes([(empty, pf)], geometry.lane_distance_matrices([(empty, pf)]))[0].size == 0


def _drop_lanes(frame, gt):
    keep = np.zeros(frame.num_lanes, dtype=bool)
    from olv2bench.metrics.breakdown import keep_lanes

    return keep_lanes(frame, keep)


def test_frame_without_gt_lanes_sends_predictions_to_non_intersection():
    g, p = _scene(frames=3)
    token = next(iter(g.frames))
    frames = dict(g.frames)
    frames[token] = _drop_lanes(frames[token], True)
    g2 = GroundTruth(frames=frames, source="gt")
    res = _quiet(olv2bench.evaluate, g2, p, "v1.0", breakdowns="intersection")
    first = res.evidence[0]
    assert first.parts["intersection"].lane_conf.size == 0
    assert first.parts["non_intersection"].lane_conf.size == p.frames[token].num_lanes
    parts = res.breakdowns
    assert parts["intersection"].counts["pred_lanes"] + parts["non_intersection"].counts["pred_lanes"] == \
        res.counts["pred_lanes"]


def test_frame_without_predicted_lanes_has_empty_parts():
    g, p = _scene(frames=3)
    token = next(iter(p.frames))
    frames = dict(p.frames)
    frames[token] = _drop_lanes(frames[token], False)
    p2 = dataclasses.replace(p, frames=frames)
    res = _quiet(olv2bench.evaluate, g, p2, "v1.0", breakdowns="close-far,intersection")
    for part in PARTS:
        assert res.evidence[0].parts[part].lane_conf.size == 0
    gt_total = sum(res.breakdowns[part].counts["gt_lanes"] for part in ("close", "far"))
    assert gt_total == res.counts["gt_lanes"]


def test_gt_without_the_flag_is_an_input_error(tmp_path):
    g, p = _scene(frames=2, flags=False)
    with pytest.raises(olv2bench.InputError, match=INTERSECTION_KEY):
        olv2bench.evaluate(g, p, breakdowns=["intersection"])
    # The other breakdowns do not need it.
    _quiet(olv2bench.evaluate, g, p, breakdowns="close-far,segment")
    ev = olv2bench.Evaluator(breakdowns="intersection")
    gf, pf = next(iter(pair_frames(g, p)))
    with pytest.raises(olv2bench.InputError, match=INTERSECTION_KEY):
        ev.update(gf.token, gf, pf)
    pred, gt = _paths("public-edge")
    from olv2bench.io.pickle_io import dump_ground_truth

    plain = olv2bench.open_ground_truth(gt)
    stripped = GroundTruth({t: dataclasses.replace(f, lane_intersection=None) for t, f in plain.frames.items()})
    dump_ground_truth(stripped, tmp_path / "gt.pkl")
    out = run_cli("score", pred, str(tmp_path / "gt.pkl"), "--breakdown", "intersection")
    assert out.returncode == 2 and INTERSECTION_KEY in out.stderr and "Traceback" not in out.stderr


def test_part_without_gt_topology_scores_zero_and_warns():
    pred, gt = _paths("public-edge-f3")  # its close part has no GT lane at all
    with pytest.warns(olv2bench.OLV2BenchWarning, match="close"):
        res = olv2bench.evaluate(gt, pred, "v1.0", breakdowns="close-far")
    close = res.breakdowns["close"]
    assert close["TOP_ll"] == 0.0 and close["TOP_lt"] == 0.0 and close.top_vertices["TOP_ll"] == 0


@pytest.mark.parametrize("protocol", ["v1.0", "v1.1"])
def test_segment_parts_equal_scoring_each_segment_alone(protocol):
    g, p = _scene(frames=6)
    res = _quiet(olv2bench.evaluate, g, p, protocol, breakdowns="segment")
    segments = sorted({t[1] for t in g.frames})
    assert sorted(k for k, v in res.breakdown_kinds.items() if v == "segment") == segments
    for seg in segments:
        g_seg = GroundTruth({t: f for t, f in g.frames.items() if t[1] == seg})
        p_seg = dataclasses.replace(p, frames={t: f for t, f in p.frames.items() if t[1] == seg})
        alone = _quiet(olv2bench.evaluate, g_seg, p_seg, protocol)
        assert alone.to_dict()["counts"] == res.breakdowns[seg].counts
        for m in METRICS:
            assert alone[m] == res.breakdowns[seg][m]


def test_streaming_and_merging_equal_one_shot():
    g, p = _scene(frames=6)
    spec = "close-far,intersection,segment"
    one = _quiet(olv2bench.evaluate, g, p, "v1.0", breakdowns=spec, close_far_x_m=20.0)
    pairs = list(pair_frames(g, p))
    a = olv2bench.Evaluator(protocols="v1.0", breakdowns=spec, close_far_x_m=20.0)
    b = olv2bench.Evaluator(protocols="v1.0", breakdowns=spec, close_far_x_m=20.0)
    for gf, pf in pairs[:2]:
        a.update(gf.token, gf, pf)
    for gf, pf in pairs[2:]:
        b.update(gf.token, gf, pf)
    a, b = (pickle.loads(pickle.dumps(e)) for e in (a, b))
    merged = _quiet(a.merge(b).compute)
    assert set(merged.breakdowns) == set(one.breakdowns)
    for name, part in one.breakdowns.items():
        for m in METRICS:
            assert merged.breakdowns[name][m] == part[m], (name, m)
    with pytest.raises(ValueError, match="different configurations"):
        olv2bench.Evaluator(protocols="v1.0", breakdowns=spec).merge(olv2bench.Evaluator(protocols="v1.0", breakdowns="close-far"))
    jobs = _quiet(olv2bench.evaluate, g, p, "v1.0", breakdowns=spec, close_far_x_m=20.0, jobs=2)
    assert jobs.to_dict() == one.to_dict()


def test_close_far_limit_is_configurable():
    g, p = _scene(frames=3)
    near = _quiet(olv2bench.evaluate, g, p, breakdowns="close-far", close_far_x_m=10.0)
    wide = _quiet(olv2bench.evaluate, g, p, breakdowns="close-far", close_far_x_m=1000.0)
    assert near.breakdowns["close"].counts["gt_lanes"] < wide.breakdowns["close"].counts["gt_lanes"]
    assert wide.breakdowns["far"].counts["gt_lanes"] == 0
    assert wide.to_dict()["breakdown_config"]["close_far_x_m"] == 1000.0


def test_breakdown_names():
    assert Breakdowns.parse("close-far, segment") == Breakdowns(close_far=True, segment=True)
    assert Breakdowns.parse(["intersection"]).frame_parts == ("intersection", "non_intersection")
    assert not Breakdowns.parse(None)
    with pytest.raises(ValueError, match="unknown breakdown"):
        Breakdowns.parse("closefar")
    with pytest.raises(ValueError):
        Breakdowns(close_far_x_m=-1.0)


def test_per_frame_rows_add_up_to_the_whole(tmp_path):
    g, p = _scene(frames=6)
    res = _quiet(olv2bench.evaluate_protocols, g, p, ("v1.0", "v1.1"))
    for r in res.values():
        rows = r.per_frame
        assert [row.token for row in rows] == list(g.frames)
        assert sum(x.gt_lanes for x in rows) == r.counts["gt_lanes"]
        assert sum(x.pred_lanes for x in rows) == r.counts["pred_lanes"]
        assert sum(x.gt_elements for x in rows) == r.counts["gt_traffic_elements"]
        assert sum(x.pred_elements for x in rows) == r.counts["pred_traffic_elements"]
        total_tp = np.sum([ev.lane_tp.sum(axis=1) for ev in r.evidence], axis=0)
        assert tuple(np.sum([x.lane_tp for x in rows], axis=0)) == tuple(total_tp)
        for term in ("TOP_ll", "TOP_lt"):
            n = sum(getattr(x, term.lower() + "_vertices") for x in rows)
            assert n == r.top_vertices[term]
            s = sum(getattr(x, term.lower()) * getattr(x, term.lower() + "_vertices") for x in rows
                    if getattr(x, term.lower()) is not None)
            assert abs(s / n - r[term]) < 1e-9
    cols = frame_table(list(res.values()))
    assert {"TOP_ll_v1.0", "TOP_lt_v1.1", "lane_tp_1m", "element_tp"} <= set(cols)
    assert len(cols["timestamp"]) == len(g.frames)
    df = res["v1.1"].per_frame_pandas()
    assert len(df) == len(g.frames) and "TOP_ll" in df.columns


@pytest.mark.parametrize("ext", ["csv", "parquet"])
def test_cli_per_frame_file(tmp_path, ext):
    pred, gt = _paths("public-dense")
    out_file = tmp_path / f"frames.{ext}"
    out = run_cli("score", pred, gt, "--protocol", "both", "--per-frame", str(out_file), "--json")
    assert out.returncode == 0, out.stderr
    import pandas as pd

    df = pd.read_csv(out_file) if ext == "csv" else pd.read_parquet(out_file)
    payload = json.loads(out.stdout)
    assert len(df) == payload["v1.1"]["counts"]["frames"]
    assert df["pred_lanes"].sum() == payload["v1.1"]["counts"]["pred_lanes"]
    assert "TOP_ll_v1.0" in df.columns
    bad = run_cli("score", pred, gt, "--per-frame", str(tmp_path / "frames.txt"))
    assert bad.returncode == 2 and ".csv" in bad.stderr


def test_cli_breakdown_json_and_table():
    pred, gt = _paths("public-edge-f0")
    out = run_cli("score", pred, gt, "--protocol", "both", "--json", "--breakdown", "close-far,intersection,segment",
                  "--close-far-x-m", "25")
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    with open(BD_DIR / "public-edge-f0" / "expected_breakdowns.json") as fh:
        exp = json.load(fh)
    for proto in ("v1.0", "v1.1"):
        for part in PARTS:
            if "devkit_error" not in exp[proto][part]:
                for m in METRICS:
                    assert abs(got[proto]["breakdowns"][part][m] - exp[proto][part][m]) <= TOL
        assert any(v.get("kind") == "segment" for v in got[proto]["breakdowns"].values())
    table = run_cli("score", pred, gt, "--breakdown", "close-far")
    assert table.returncode == 0
    rows = [line.split() for line in table.stdout.splitlines()]
    assert ["v1.1", "close"] in [r[:2] for r in rows] and ["v1.1", "far"] in [r[:2] for r in rows]
    bad = run_cli("score", pred, gt, "--breakdown", "nearby")
    assert bad.returncode == 2 and "unknown breakdown" in bad.stderr


def test_to_kit_dict_has_the_kits_keys():
    pred, gt = _paths("public-dense")
    r = _quiet(olv2bench.evaluate, gt, pred, "v1.0")
    kit = r.to_kit_dict()
    assert set(kit["OpenLane-V2 Score"]) == {"score", "DET_l", "DET_t", "TOP_ll", "TOP_lt"}
    assert kit["OpenLane-V2 Score"]["score"] == r["OLS"]
    assert r.f_score is not None  # SciPy is a test dependency
    assert kit["F-Score for 3D Lane"] == {"score": r.f_score} == {"score": expected("public-dense")["F_score"]}


def test_readers_keep_the_intersection_flag(tmp_path):
    from olv2bench.io.json_tree import load_json_tree, write_json_tree
    from olv2bench.io.parquet_io import read_ground_truth, write_ground_truth
    from olv2bench.io.pickle_io import dump_ground_truth

    g = olv2bench.open_ground_truth(_paths("public-dense")[1])
    assert all(f.lane_intersection is not None for f in g.frames.values())
    write_ground_truth(g, tmp_path / "g.parquet")
    dump_ground_truth(g, tmp_path / "g.pkl")
    write_json_tree(g, tmp_path / "tree")
    for back in (read_ground_truth(tmp_path / "g.parquet"), olv2bench.open_ground_truth(tmp_path / "g.pkl"),
                 load_json_tree(tmp_path / "tree", point_interval=20)):
        for a, b in zip(g.frames.values(), back.frames.values()):
            assert np.array_equal(a.lane_intersection, b.lane_intersection)


def test_parquet_version_1_files_still_read(tmp_path):
    import pyarrow.parquet as pq

    from olv2bench.io.parquet_io import read_ground_truth, write_ground_truth

    g = olv2bench.open_ground_truth(_paths("public-edge")[1])
    write_ground_truth(g, tmp_path / "g.parquet")
    table = pq.read_table(tmp_path / "g.parquet")
    meta = dict(table.schema.metadata)
    assert meta[b"olv2bench.format_version"] == b"3"
    meta[b"olv2bench.format_version"] = b"1"
    old = table.drop(["lane_intersection", "source", "source_id"]).replace_schema_metadata(meta)
    pq.write_table(old, tmp_path / "old.parquet", data_page_version="1.0")
    with pytest.warns(olv2bench.OLV2BenchWarning, match="carry no checksum"):
        back = read_ground_truth(tmp_path / "old.parquet")
    assert all(f.lane_intersection is None for f in back.frames.values())
    a = _quiet(olv2bench.evaluate, g, _paths("public-edge")[0])
    b = _quiet(olv2bench.evaluate, back, _paths("public-edge")[0])
    assert a.metrics == b.metrics


def test_synthetic_ground_truth_flags_its_turning_lanes():
    gt = synthetic.make_ground_truth(synthetic.SceneSpec(frames=2, kind="intersection"))
    lanes = next(iter(gt.values()))["annotation"]["lane_centerline"]
    assert [lane[INTERSECTION_KEY] for lane in lanes][:4] == [True, False, False, True]


def test_bad_flag_is_an_input_error():
    gt, _ = synthetic.make_case(synthetic.SceneSpec(frames=1), synthetic.PredSpec())
    entry = next(iter(gt.values()))
    entry["annotation"]["lane_centerline"][0][INTERSECTION_KEY] = "yes"
    for lane in entry["annotation"]["lane_centerline"][1:]:
        lane[INTERSECTION_KEY] = False
    with pytest.raises(olv2bench.InputError, match=r"lane_centerline\[0\]\." + INTERSECTION_KEY):
        ground_truth_from_dict(gt)
    # A flag on only some lanes leaves the frame without flags (an error only for the intersection split).
    del entry["annotation"]["lane_centerline"][0][INTERSECTION_KEY]
    assert next(iter(ground_truth_from_dict(gt).frames.values())).lane_intersection is None


def test_result_from_evidence_without_parts_is_refused():
    g, p = _scene(frames=2)
    from olv2bench.evaluator import result_from_evidence
    from olv2bench.parallel import evidence_for_pairs

    ev = evidence_for_pairs(list(pair_frames(g, p)), EvalConfig(), ("v1.1",))
    with pytest.raises(ValueError, match="no 'close' part"):
        result_from_evidence(ev, EvalConfig(), breakdowns="close-far")
    assert result_from_evidence(ev, EvalConfig(), breakdowns="segment").breakdowns

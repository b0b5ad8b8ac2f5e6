"""The lane-segment task (OLUS): conformance with the official kit, both protocols, and its parts."""

import dataclasses
import json
import os
import pathlib
import pickle
import warnings

import numpy as np
import pytest
from conftest import examples, scored_both
from helpers import run_cli
from hypothesis import given, settings
from hypothesis import strategies as st

import olv2bench
from olv2bench.config import AREA_CATEGORIES, ATTRIBUTE_NAMES
from olv2bench.constants import Task, task_metrics
from olv2bench.errors import InputError
from olv2bench.evaluator import pair_frames
from olv2bench.frames.dataset import ground_truth_from_dict
from olv2bench.frames.lanesegment import ls_gt_frame, ls_pred_frame
from olv2bench.metrics.lanesegment import area_distance_matrices, lane_segment_distance_matrices
from olv2bench.metrics.lanesegment_eval import scored_areas
from olv2bench.result import frame_table
from olv2bench.testing import reference

ROOT = pathlib.Path(__file__).resolve().parent.parent
LS_DIR = ROOT / "fixtures" / "lanesegment"
LS_CASES = sorted(p.name for p in LS_DIR.iterdir() if (p / "expected.json").exists())
LS_METRICS = task_metrics(Task.LANESEGMENT)
TOL = 1e-6


def _expected(case):
    with open(LS_DIR / case / "expected.json") as fh:
        return json.load(fh)


def _paths(case):
    return str(LS_DIR / case / "pred.pkl"), str(LS_DIR / case / "gt.pkl")


def _terms(exp, proto):
    """The official numbers of a protocol (where the kit crashed, the terms it finished first)."""
    want = exp[proto] if "devkit_error" not in exp[proto] else exp["v1.0_partial"]
    return {k: v for k, v in want.items() if k in LS_METRICS}


def _quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)
        return fn(*args, **kwargs)


@pytest.fixture(scope="module")
def scored():
    """Every case scored once under both protocols."""
    out = {}
    for case in LS_CASES:
        pred, gt = _paths(case)
        out[case] = scored_both(pred, gt)
    return out


def test_cases_are_present():
    assert len(LS_CASES) == 21


@pytest.mark.parametrize("case", LS_CASES)
def test_conformance_both_protocols(case, scored):
    exp = _expected(case)
    for proto in ("v1.0", "v1.1"):
        res = scored[case][proto]
        assert res.task == "lanesegment" and res.protocol == proto
        want = _terms(exp, proto)
        for k, v in want.items():
            assert abs(res[k] - v) <= TOL, (proto, k, res[k], v)
        # The detection terms are float32 in the kit and reproduced to the last bit.
        for k in ("DET_l", "DET_a", "DET_t"):
            if k in want:
                assert res[k] == want[k], (proto, k)


@pytest.mark.parametrize("case", LS_CASES)
def test_breakdown_matches_kit(case, scored):
    exp = _expected(case)["kit_breakdown"]
    for proto, kit in exp.items():
        res = scored[case][proto]
        for t, ap in kit["DET_l"].items():
            assert res.lane_ap[f"{float(t):g}m"] == ap
        for cat, aps in kit["DET_a"].items():
            mine = res.area_ap[AREA_CATEGORIES[int(cat)]]["AP"]
            for t, ap in aps.items():
                assert mine[f"{float(t):g}m"] == ap, (proto, cat, t)
        for a, ap in kit["DET_t"].items():
            assert res.attribute_ap[ATTRIBUTE_NAMES[int(a)]]["AP"] == ap


CRASH_CASES = [c for c in LS_CASES if "devkit_error" in _expected(c)["v1.0"]]


@pytest.mark.parametrize("case", CRASH_CASES)
def test_v10_crash_scores_zero_and_warns(case):
    pred, gt = _paths(case)
    with pytest.warns(olv2bench.OLV2BenchWarning, match="v1.0 kit crashes"):
        res = olv2bench.evaluate(gt, pred, protocol="v1.0")
    partial = _expected(case)["v1.0_partial"]
    for k in ("TOP_ll", "TOP_lt"):
        if k not in partial:
            assert res[k] == 0.0


def test_closed_ring_rule_differs_between_protocols(scored):
    # Edge frame 2: the repeated GT closing point decides a crossing match at 0.5 m.
    v10 = scored["public-ls-edge-f2"]["v1.0"].area_ap["pedestrian_crossing"]["AP"]["0.5m"]
    v11 = scored["public-ls-edge-f2"]["v1.1"].area_ap["pedestrian_crossing"]["AP"]["0.5m"]
    assert v11 == 0.0 and v10 > 0.3


@pytest.mark.parametrize("case", ["public-ls-mixed-a", "public-ls-edge-f2"])
def test_cli_json_both(case):
    pred, gt = _paths(case)
    out = run_cli("score", pred, gt, "--protocol", "both", "--json", check=True)
    payload = json.loads(out.stdout)
    exp = _expected(case)
    for proto in ("v1.0", "v1.1"):
        assert payload[proto]["task"] == "lanesegment"
        want = _terms(exp, proto)
        for k, v in want.items():
            assert abs(payload[proto][k] - v) <= TOL
        assert set(LS_METRICS) <= set(payload[proto])


def test_cli_table_and_task_flag():
    pred, gt = _paths("public-ls-mixed-c")
    out = run_cli("score", pred, gt, "--task", "lanesegment", check=True)
    assert "OLUS" in out.stdout and "DET_a" in out.stdout and "road_boundary AP" in out.stdout
    bad = run_cli("score", pred, gt, "--task", "centerline")
    assert bad.returncode == 2 and "lanesegment task" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.parametrize("protocol", ["v1.0", "v1.1"])
def test_evaluator_stream_merge_pickle_equal_one_shot(protocol):
    pred, gt = _paths("public-ls-ties")
    g = olv2bench.open_ground_truth(gt)
    p = olv2bench.open_predictions(pred)
    raw_gt = pickle.loads(pathlib.Path(gt).read_bytes())
    raw_pred = pickle.loads(pathlib.Path(pred).read_bytes())["results"]
    one = _quiet(olv2bench.evaluate, g, p, protocol=protocol).to_dict()
    stream = olv2bench.Evaluator(protocols=protocol, task="lanesegment")
    a = olv2bench.Evaluator(protocols=protocol, task="lanesegment")
    b = olv2bench.Evaluator(protocols=protocol, task="lanesegment")
    pairs = list(pair_frames(g, p))
    for n, (gf, pf) in enumerate(pairs):
        # Official dicts (whole collection entries) and frames alike.
        stream.update(gf.token, raw_gt[gf.token], raw_pred[gf.token])
        (a if n < len(pairs) // 2 else b).update(gf.token, gf, pf)
    merged = pickle.loads(pickle.dumps(a)).merge(b)
    for ev in (stream, merged):
        got = _quiet(ev.compute).to_dict()
        for k in LS_METRICS:
            assert got[k] == one[k]
    with pytest.raises(ValueError, match="cannot merge"):
        olv2bench.Evaluator(protocols=protocol).merge(a)


def test_frame_sets_are_checked():
    pred, gt = _paths("public-ls-mixed-c")
    g = olv2bench.open_ground_truth(gt)
    p = olv2bench.open_predictions(pred)
    first = next(iter(p.frames))
    fewer = olv2bench.Predictions(frames={t: f for t, f in p.frames.items() if t != first}, task="lanesegment")
    with pytest.raises(InputError, match="have no prediction"):
        olv2bench.evaluate(g, fewer)
    res = _quiet(olv2bench.evaluate, g, fewer, allow_missing_frames=True)
    assert res.counts["frames"] == len(g)
    extra = dict(p.frames)
    extra[("val", "x", "1")] = p.frames[first]
    with pytest.raises(InputError, match="not in the ground truth"):
        olv2bench.evaluate(g, olv2bench.Predictions(frames=extra, task="lanesegment"))
    centerline = olv2bench.open_predictions(str(ROOT / "fixtures" / "conformance" / "public-edge" / "pred.pkl"))
    with pytest.raises(InputError, match="centerline task"):
        olv2bench.evaluate(g, centerline)


def _segment(y, x0=0.0, n=10, conf=None, ident=0):
    xs = np.linspace(x0, x0 + 30.0, n, dtype=np.float32)
    line = lambda dy: np.stack([xs, np.full(n, y + dy, np.float32), np.zeros(n, np.float32)], axis=1)  # noqa: E731
    seg = {"id": ident, "centerline": line(0.0), "left_laneline": line(1.75), "right_laneline": line(-1.75),
           "left_laneline_type": 1, "right_laneline_type": 2, "is_intersection_or_connector": False}
    if conf is not None:
        seg["confidence"] = conf
    return seg


def _frame(segments, areas=(), predictions=False):
    L = len(segments)
    return {"lane_segment": list(segments), "area": list(areas), "traffic_element": [],
            "topology_lsls": np.zeros((L, L), np.float32 if predictions else np.int8),
            "topology_lste": np.zeros((L, 0), np.float32 if predictions else np.int8)}


def test_validation_names_the_field():
    tok = ("val", "s", "1")
    bad = _segment(0.0, conf=0.5)
    bad["left_laneline"] = np.zeros((4, 2), np.float32)
    with pytest.raises(InputError, match=r"lane_segment\[0\]\.left_laneline: expected an array of shape"):
        ls_pred_frame(tok, _frame([bad], predictions=True))
    with pytest.raises(InputError, match=r"lane_segment\[0\]: missing key 'confidence'"):
        ls_pred_frame(tok, _frame([_segment(0.0)], predictions=True))
    area = {"id": 1, "category": 1, "points": np.zeros((3, 3)), "confidence": float("nan")}
    with pytest.raises(InputError, match=r"area\[0\]\.confidence: must be finite"):
        ls_pred_frame(tok, _frame([], [area], predictions=True))
    with pytest.raises(InputError, match="missing"):
        ls_gt_frame(tok, {"lane_segment": []})
    dup = [_segment(0.0, conf=0.5, ident=3), _segment(4.0, conf=0.5, ident=3)]
    with pytest.raises(InputError, match="used twice"):
        ls_pred_frame(tok, _frame(dup, predictions=True))


def test_prefilter_refuses_what_the_distance_would_accept():
    # Exact lanelines, centerline shifted: distance = 0.5 * r * shift, but the
    # kit computes it only where r * Chamfer(centerlines) < 3.
    tok = ("val", "s", "1")
    gt = ls_gt_frame(tok, _frame([_segment(0.0, x0=-15.0, n=11)]))  # through the ego origin: r = 1
    out = []
    for shift in (3.2, 2.9):
        seg = _segment(0.0, x0=-15.0, n=11, conf=0.9)
        seg["centerline"] = seg["centerline"] + np.array([0, shift, 0], np.float32)
        pred = ls_pred_frame(tok, _frame([seg], predictions=True))
        out.append(lane_segment_distance_matrices([(gt, pred)], True)[0][0, 0])
    assert out[0] == 1024.0
    assert abs(out[1] - 0.5 * 2.9) < 1e-5


def _ref_chamfer(gt, pred, drop):
    if drop:
        return reference.chamfer(gt, pred)
    d = [[reference._dist(p, g) for g in gt] for p in pred]
    return (sum(min(d[i][j] for i in range(len(pred))) for j in range(len(gt))) / len(gt)
            + sum(min(row) for row in d) / len(pred)) / 2


def _ref_ls(g, p, drop):
    r = reference._relaxation(g["centerline"])
    if _ref_chamfer(g["centerline"], p["centerline"], drop) * r >= 3.0:
        return 1024.0
    return 0.5 * (reference.frechet(g["centerline"], p["centerline"])
                  + _ref_chamfer(g["left_laneline"], p["left_laneline"], drop)
                  + _ref_chamfer(g["right_laneline"], p["right_laneline"], drop)) * r


_coord = st.floats(-4.0, 4.0, allow_nan=False, width=32)


@settings(max_examples=examples(25), deadline=None)
@given(st.lists(st.tuples(_coord, st.integers(2, 12), st.integers(2, 12), st.booleans()), min_size=1, max_size=4),
       st.lists(st.tuples(_coord, _coord, st.integers(1, 12)), min_size=1, max_size=5), st.booleans())
def test_distances_match_plain_reference(gts, preds, drop):
    tok = ("val", "s", "1")
    rng = np.random.default_rng(len(gts) * 7 + len(preds))
    g_segs = []
    for k, (y, n, m, closed) in enumerate(gts):
        s = _segment(y, x0=20.0 * k, n=n)
        s["left_laneline"] = _segment(y, x0=20.0 * k, n=m)["left_laneline"]
        if closed:  # a ring-like laneline whose ends coincide
            s["right_laneline"][-1] = s["right_laneline"][0]
        g_segs.append(s)
    p_segs = []
    for k, (dy, dx, n) in enumerate(preds):
        s = _segment(gts[k % len(gts)][0] + dy, x0=20.0 * (k % len(gts)) + dx, n=n, conf=0.5, ident=k)
        for key in ("centerline", "left_laneline", "right_laneline"):
            s[key] = s[key] + rng.normal(0, 0.3, s[key].shape).astype(np.float32)
        p_segs.append(s)
    areas_g = [{"id": 0, "category": 1, "points": np.concatenate([g_segs[0]["left_laneline"], g_segs[0]["left_laneline"][:1]])}]
    areas_p = [{"id": 0, "category": 1, "points": p_segs[0]["right_laneline"], "confidence": 0.4}]
    g = ls_gt_frame(tok, _frame(g_segs, areas_g))
    p = ls_pred_frame(tok, _frame(p_segs, areas_p, predictions=True))
    got = lane_segment_distance_matrices([(g, p)], drop)[0]
    for i, gs in enumerate(g_segs):
        for j, ps in enumerate(p_segs):
            want = _ref_ls(gs, ps, drop)
            if want < 3.0:
                assert abs(got[i, j] - want) <= 1e-9 * max(1.0, want), (i, j, got[i, j], want)
            else:
                assert got[i, j] >= 3.0 - 1e-9
    area = area_distance_matrices([(g, p)], drop)[0]
    assert abs(area[0, 0] - _ref_chamfer(areas_g[0]["points"], areas_p[0]["points"], drop)) <= 1e-12


def _geos_resample(curve, n):
    """Plain Python resampling as GEOS's LineString.interpolate walks a line."""
    p = [[float(v) for v in q] for q in curve]
    seg = [((p[i + 1][0] - p[i][0]) ** 2 + (p[i + 1][1] - p[i][1]) ** 2) ** 0.5 for i in range(len(p) - 1)]
    total = 0.0
    for s in seg:
        total += s
    out = []
    for x in np.linspace(0, total, n).tolist():
        if x <= 0.0:
            out.append(p[0])
            continue
        acc = 0.0
        for i, s in enumerate(seg):
            if acc + s > x:
                f = (x - acc) / s
                out.append(p[i] if f <= 0 else p[i + 1] if f >= 1 else [(b - a) * f + a for a, b in zip(p[i], p[i + 1])])
                break
            acc += s
        else:
            out.append(p[-1])
    return np.asarray(out, dtype=np.float32)


@settings(max_examples=examples(30), deadline=None)
@given(st.lists(st.tuples(st.integers(2, 40), st.sampled_from([0.01, 1.0, 20.0]), st.booleans(), st.booleans()),
                min_size=1, max_size=6), st.sampled_from([2, 3, 10, 20]), st.integers(0, 2**31))
def test_resampling_walks_lines_as_geos(specs, n, seed):
    from olv2bench.io.lanesegment_tree import resample_lines

    rng = np.random.default_rng(seed)
    lines = []
    for m, scale, closed, repeat in specs:
        c = np.cumsum(rng.normal(0, scale, (m, 3)), axis=0)
        if repeat and m > 2:
            c[1] = c[0]
        if closed:
            c[-1] = c[0]
        lines.append(c)
    got = resample_lines(lines, n)
    for c, g in zip(lines, got):
        assert g.dtype == np.float32 and g.shape == (n, 3)
        assert np.array_equal(g, _geos_resample(c, n))
        if np.array_equal(c[-1], c[0]):
            assert np.array_equal(g[-1], g[0])  # a closed ring keeps its closing point


def test_resampling_matches_shapely_when_installed():
    shapely = pytest.importorskip("shapely.geometry")
    from olv2bench.io.lanesegment_tree import resample_lines

    rng = np.random.default_rng(3)
    lines = [np.cumsum(rng.normal(0, 2.0, (int(m), 3)), axis=0) for m in rng.integers(2, 60, 40)]
    for c, g in zip(lines, resample_lines(lines, 20)):
        ls = shapely.LineString(c)
        want = np.array([ls.interpolate(d).coords[0] for d in np.linspace(0, ls.length, 20)], dtype=np.float32)
        assert np.array_equal(g, want)


def test_json_tree_round_trip(tmp_path):
    from olv2bench.io.lanesegment_tree import write_lanesegment_tree

    pred, gt = _paths("public-ls-edge")
    g = olv2bench.open_ground_truth(gt)
    write_lanesegment_tree(g, tmp_path)
    back = olv2bench.open_ground_truth(tmp_path, task="lanesegment")
    assert back.task == "lanesegment" and set(back.frames) == set(g.frames)
    for token, fr in g.frames.items():
        b = back.frames[token]
        assert np.array_equal(b.topology_ll, fr.topology_ll) and np.array_equal(b.topology_lt, fr.topology_lt)
        for side in ("centerline", "left", "right", "area"):
            pa, pb = getattr(fr, side), getattr(b, side)
            assert np.array_equal(pb.lengths, np.where(pa.lengths > 0, 20 if side == "area" else 10, 0))
            if side != "area":  # evenly spaced GT lines resample to themselves, up to rounding
                same = pa.lengths == pb.lengths
                for i in np.flatnonzero(same):
                    assert np.allclose(pa.line(i), pb.line(i), atol=1e-4)
    # Found without --task too (the folder holds only lane-segment files), and scored.
    res = _quiet(olv2bench.evaluate, str(tmp_path), pred, allow_missing_frames=False)
    assert res.task == "lanesegment"
    with pytest.raises(InputError, match="point_interval applies to centerline"):
        olv2bench.open_ground_truth(tmp_path, point_interval=5)


def test_stable_tie_order_moves_the_numbers_the_readme_names():
    # The case README: sorting stably changes edge f8 by -0.070 (DET_l) and
    # +0.080 (TOP_ll), and public-ls-ties by +0.0025 (DET_l) and +0.0038 (DET_a).
    for case, moves in (("public-ls-edge-f8", {"DET_l": -0.070, "TOP_ll": 0.080}),
                        ("public-ls-ties", {"DET_l": 0.0025, "DET_a": 0.0038})):
        pred, gt = _paths(case)
        kit = _expected(case)["v1.1"]
        stable = _quiet(olv2bench.evaluate, gt, pred, tie_order="stable")
        assert stable.config.tie_order.value == "stable"
        for k, d in moves.items():
            assert abs(stable[k] - kit[k] - d) < 5e-4, (case, k)


def test_jobs_give_identical_results():
    pred, gt = _paths("public-ls-sparse")
    parts = "close-far,intersection,segment"
    one = _quiet(olv2bench.evaluate_protocols, gt, pred, ("v1.0", "v1.1"), breakdowns=parts)
    two = _quiet(olv2bench.evaluate_protocols, gt, pred, ("v1.0", "v1.1"), jobs=2, breakdowns=parts)
    for proto in one:
        assert one[proto].to_dict()["area_ap"] == two[proto].to_dict()["area_ap"]
        assert one[proto].to_dict()["breakdowns"] == two[proto].to_dict()["breakdowns"]
        for k in LS_METRICS:
            assert one[proto][k] == two[proto][k]


def test_check_compares_lane_segment_results(tmp_path):
    from olv2bench.cli.main import main

    paths = {}
    for case in ("public-ls-mixed-a", "public-ls-mixed-b"):
        pred, gt = _paths(case)
        res = scored_both(pred, gt)
        paths[case] = tmp_path / f"{case}.json"
        paths[case].write_text(json.dumps({p: r.to_dict() for p, r in res.items()}))
    same = [str(paths["public-ls-mixed-a"]), "--baseline", str(paths["public-ls-mixed-a"])]
    assert main(["check"] + same) == 0
    other = [str(paths["public-ls-mixed-b"]), "--baseline", str(paths["public-ls-mixed-a"]), "--metrics", "DET_a", "OLUS"]
    assert main(["check"] + other) == 2  # another ground truth: not comparable
    assert main(["check"] + other + ["--allow-different-gt"]) == 1
    # A lane-segment result and a centerline one are never of the same experiment.
    cl = tmp_path / "centerline.json"
    cres = _quiet(olv2bench.evaluate_protocols, str(ROOT / "fixtures" / "conformance" / "public-edge" / "gt.pkl"),
                  str(ROOT / "fixtures" / "conformance" / "public-edge" / "pred.pkl"), ("v1.0", "v1.1"))
    cl.write_text(json.dumps({p: r.to_dict() for p, r in cres.items()}))
    assert main(["check", str(cl), "--baseline", str(paths["public-ls-mixed-a"]), "--allow-different-gt"]) == 2


@pytest.mark.parametrize("case", ["public-ls-float16", "public-ls-sparse", "public-ls-edge"])
def test_parquet_and_pickle_round_trips_change_no_number(case, tmp_path):
    from olv2bench.cli.main import main

    pred, gt = _paths(case)
    pq_pred, pq_gt, pkl_pred = tmp_path / "p.parquet", tmp_path / "g.parquet", tmp_path / "p.pkl"
    for src, dst in ((pred, pq_pred), (gt, pq_gt), (str(pq_pred), pkl_pred)):
        assert _quiet(main, ["convert", str(src), str(dst)]) == 0
    keys = LS_METRICS + ("lane_ap", "area_ap", "attribute_ap", "counts", "ties")
    want = scored_both(pred, gt)
    for g, p in ((str(pq_gt), str(pq_pred)), (gt, str(pkl_pred))):
        got = _quiet(olv2bench.evaluate_protocols, g, p, ("v1.0", "v1.1"))
        for proto in want:
            a, b = want[proto].to_dict(), got[proto].to_dict()
            assert all(a[k] == b[k] for k in keys), proto
    back = olv2bench.open_predictions(str(pq_pred))
    assert back.task == "lanesegment" and back.metadata == olv2bench.open_predictions(pred).metadata
    with pytest.raises(InputError, match="expected ground truth"):
        olv2bench.open_ground_truth(str(pq_pred))


@pytest.mark.parametrize("case", ["public-ls-mixed-c", "public-ls-edge"])
def test_bootstrap_with_unit_weights_gives_the_point_estimates(case):
    from olv2bench.config import EvalConfig, Protocol
    from olv2bench.leaderboard.bootstrap import frame_weights, from_evidence, resampled_metrics
    from olv2bench.metrics.lanesegment_eval import lanesegment_evidence

    pred, gt = _paths(case)
    pairs = list(pair_frames(olv2bench.open_ground_truth(gt), olv2bench.open_predictions(pred)))
    protos = (Protocol.V1_0, Protocol.V1_1)
    flat = from_evidence(lanesegment_evidence(pairs, EvalConfig(tie_order="stable"), protos))
    ones = np.ones((1, len(pairs)))
    got = resampled_metrics(flat, ones, protos)
    for p in protos:
        want = _quiet(olv2bench.evaluate, gt, pred, protocol=p.value, tie_order="stable")
        for k in LS_METRICS:
            assert abs(got[p][k][0] - want[k]) < 1e-5, (p, k)
    draws = resampled_metrics(flat, frame_weights(len(pairs), 20, np.random.default_rng(0)), protos)
    assert draws[Protocol.V1_1]["OLUS"].shape == (20,) and np.isfinite(draws[Protocol.V1_1]["OLUS"]).all()


def test_lane_segment_results_have_the_kits_dict_and_per_frame_rows():
    pred, gt = _paths("public-ls-mixed-a")
    res = _quiet(olv2bench.evaluate, gt, pred)
    assert res.task == "lanesegment" and res.keys() == LS_METRICS and "F_score" not in res.to_dict()
    kit = res.to_kit_dict()
    assert list(kit) == ["OpenLane-V2 UniScore"]
    assert kit["OpenLane-V2 UniScore"] == {"score": res["OLUS"], **{k: res[k] for k in LS_METRICS[:-1]}}
    assert abs(kit["OpenLane-V2 UniScore"]["score"] - _expected("public-ls-mixed-a")["v1.1"]["OLUS"]) <= TOL
    assert len(res.per_frame) == res.counts["frames"]


def test_lane_segment_parquet_goes_through_the_hardened_reader(tmp_path):
    from olv2bench.errors import InputError
    from olv2bench.io._parquet_meta import read_declared_path
    from olv2bench.io.parquet_lanesegment import write_ls_predictions

    pred, _ = _paths("public-ls-sparse")
    p = olv2bench.open_predictions(pred)
    out = tmp_path / "p.parquet"
    assert write_ls_predictions(p, out) == len(p.frames)
    declared = read_declared_path(str(out))
    assert declared.pages and declared.pages_without_checksum == 0  # written with page checksums
    back = olv2bench.open_predictions(out)
    assert back.task == "lanesegment" and list(back.frames) == list(p.frames)
    # One flipped byte inside the data pages: refused as damaged, never scored.
    raw = bytearray(out.read_bytes())
    raw[len(raw) // 3] ^= 0xFF
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(bytes(raw))
    with pytest.raises(InputError, match="checksum|corrupt"):
        olv2bench.open_predictions(bad)
    # A FIFO is refused before it is opened.
    fifo = tmp_path / "fifo.parquet"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="regular file"):
        olv2bench.open_predictions(fifo)


def test_lane_segment_names_have_one_source():
    from olv2bench import config, constants

    assert olv2bench.Task is constants.Task is config.Task
    assert olv2bench.LaneSegmentMetric is constants.LaneSegmentMetric is config.LaneSegmentMetric
    assert constants.task_metrics("lanesegment") == ("DET_l", "DET_a", "DET_t", "TOP_ll", "TOP_lt", "OLUS")
    assert constants.task_metrics("lanesegment") == constants.LANESEGMENT_METRIC_NAMES
    assert constants.task_metrics(olv2bench.Task.CENTERLINE) == constants.METRIC_NAMES
    assert config.AREA_THRESHOLDS_M is constants.AREA_THRESHOLDS_M
    assert config.AREA_CATEGORIES is constants.AREA_CATEGORIES


# ---------------------------------------------------------------- breakdowns

LS_PARTS = ("close", "far", "intersection", "non_intersection")


def _raw(case, frames=None):
    """A case's official GT collection and submission (its first ``frames`` frames)."""
    gt = pickle.loads((LS_DIR / case / "gt.pkl").read_bytes())
    sub = pickle.loads((LS_DIR / case / "pred.pkl").read_bytes())
    if frames is not None:
        gt = dict(list(gt.items())[:frames])
    return gt, dict(sub, results={t: sub["results"][t] for t in gt})


# The reference cuts every frame by plain loops (all pairs' distances in pure
# Python): the hand-made frames whole, the first frame of every generated case
# but public-ls-mixed-b (100 queries against two overlaid scenes: 6 s a frame).
REF_CASES = [("public-ls-edge", None)] + [(c, 1) for c in LS_CASES if "edge" not in c and c != "public-ls-mixed-b"]


@pytest.mark.parametrize("case,frames", REF_CASES)
def test_ls_breakdowns_equal_cutting_the_input_and_scoring_it_whole(case, frames):
    from olv2bench.testing.lanesegment_reference import reference_ls_parts

    gt, sub = _raw(case, frames)
    want = _quiet(reference_ls_parts, gt, sub, ("v1.0", "v1.1"), segments=True)
    got = _quiet(olv2bench.evaluate_protocols, gt, sub, ("v1.0", "v1.1"),
                 breakdowns="close-far,intersection,segment")
    for proto in ("v1.0", "v1.1"):
        parts = got[proto].breakdowns
        assert set(parts) == set(want[proto])
        for part, numbers in want[proto].items():
            assert parts[part].task == "lanesegment" and parts[part].protocol == proto
            for k in LS_METRICS:
                assert parts[part][k] == numbers[k], (proto, part, k, parts[part][k], numbers[k])


def test_ls_parts_split_segments_and_areas_and_keep_elements(scored):
    pred, gt = _paths("public-ls-mixed-b")
    res = _quiet(olv2bench.evaluate_protocols, gt, pred, ("v1.0", "v1.1"), breakdowns="close-far,intersection")
    for proto in ("v1.0", "v1.1"):
        whole, parts = res[proto], res[proto].breakdowns
        assert whole.to_dict()["OLUS"] == scored["public-ls-mixed-b"][proto]["OLUS"]  # the whole is unchanged
        for a, b in (("close", "far"), ("intersection", "non_intersection")):
            for key in ("gt_lane_segments", "pred_lane_segments", "gt_areas", "pred_areas"):
                if a == "intersection" and key.endswith("areas"):
                    # Areas carry no flag: both parts keep them all.
                    assert parts[a].counts[key] == parts[b].counts[key] == whole.counts[key]
                else:
                    assert parts[a].counts[key] + parts[b].counts[key] == whole.counts[key], (a, key)
                    assert parts[a].counts[key] > 0 and parts[b].counts[key] > 0
            for part in (a, b):
                assert parts[part]["DET_t"] == whole["DET_t"]
                assert parts[part].counts["pred_traffic_elements"] == whole.counts["pred_traffic_elements"]
    # The GT split follows the segments' own flag.
    g = olv2bench.open_ground_truth(gt)
    flagged = sum(int(f.lane_intersection.sum()) for f in g.frames.values())
    assert res["v1.1"].breakdowns["intersection"].counts["gt_lane_segments"] == flagged > 0


def _sentinel_column_frames():
    """GT A (flagged) and B; a prediction whose only pre-filtered pair, with B, cannot match."""
    tok = ("val", "s", "1")
    a = _segment(0.0, ident=1)
    a["is_intersection_or_connector"] = True
    b = _segment(20.0, ident=2)
    p = _segment(21.0, conf=0.9, ident=5)  # centerline 1 m off B: passes the pre-filter
    for side, dy in (("left_laneline", 9.0), ("right_laneline", -9.0)):
        p[side] = p[side] + np.array([0, dy, 0], np.float32)  # lanelines far off: distance above 3
    return ls_gt_frame(tok, _frame([a, b])), ls_pred_frame(tok, _frame([p], predictions=True))


def test_nearest_gt_segment_uses_the_kits_distance_beyond_the_pruning():
    from olv2bench.metrics.lanesegment import nearest_gt_segments

    g, p = _sentinel_column_frames()
    pruned = lane_segment_distance_matrices([(g, p)], True)[0]
    exact = lane_segment_distance_matrices([(g, p)], True, exact=True)[0]
    assert pruned[:, 0].tolist() == [1024.0, 1024.0]  # no pair can match ...
    assert exact[0, 0] == 1024.0 and 3.0 < exact[1, 0] < 1024.0  # ... but the kit's distance to B is known
    assert nearest_gt_segments([(g, p)], [pruned])[0].tolist() == [1]  # B, not the first GT segment
    gt = olv2bench.GroundTruth(frames={g.token: g}, task="lanesegment")
    pr = olv2bench.Predictions(frames={p.token: p}, task="lanesegment")
    parts = _quiet(olv2bench.evaluate, gt, pr, breakdowns="intersection").breakdowns
    assert parts["intersection"].counts["pred_lane_segments"] == 0
    assert parts["non_intersection"].counts["pred_lane_segments"] == 1
    # Without GT segments, a prediction goes to non_intersection.
    empty = ls_gt_frame(g.token, _frame([]))
    parts = _quiet(olv2bench.evaluate, olv2bench.GroundTruth(frames={g.token: empty}, task="lanesegment"), pr,
                   breakdowns="intersection").breakdowns
    assert parts["non_intersection"].counts["pred_lane_segments"] == 1
    assert parts["intersection"].counts["pred_lane_segments"] == 0


def test_ls_gt_without_the_flag_is_refused_by_the_intersection_breakdown():
    gt, sub = _raw("public-ls-edge", 2)
    first = next(iter(gt))
    seg = gt[first]["annotation"]["lane_segment"][0]
    del seg["is_intersection_or_connector"]
    assert ground_truth_from_dict(gt, task="lanesegment").frames[first].lane_intersection is None
    with pytest.raises(InputError, match=r"lane_segment: .*is_intersection_or_connector.* GT lane segment"):
        olv2bench.evaluate(gt, sub, breakdowns="intersection")
    _quiet(olv2bench.evaluate, gt, sub, breakdowns="close-far")  # the other splits need no flag
    seg["is_intersection_or_connector"] = 2
    with pytest.raises(InputError, match=r"lane_segment\[0\]\.is_intersection_or_connector: expected true or false"):
        ground_truth_from_dict(gt, task="lanesegment")


def test_ls_readers_and_writers_keep_the_flag(tmp_path):
    from olv2bench.io.lanesegment_tree import write_lanesegment_tree
    from olv2bench.io.parquet_lanesegment import write_ls_ground_truth
    from olv2bench.io.pickle_io import dump_ground_truth

    g = olv2bench.open_ground_truth(_paths("public-ls-mixed-b")[1])
    flags = {t: f.lane_intersection for t, f in g.frames.items()}
    assert all(v is not None for v in flags.values()) and any(v.any() for v in flags.values())
    dump_ground_truth(g, tmp_path / "gt.pkl")
    write_ls_ground_truth(g, tmp_path / "gt.parquet")
    write_lanesegment_tree(g, tmp_path / "tree")
    for path in (tmp_path / "gt.pkl", tmp_path / "gt.parquet", tmp_path / "tree"):
        back = olv2bench.open_ground_truth(path, task="lanesegment")
        for t, f in back.frames.items():
            assert np.array_equal(f.lane_intersection, flags[t]), path
    # A file written from frames without flags has no flag column, and reads back without flags.
    bare = olv2bench.GroundTruth(frames={t: dataclasses.replace(f, lane_intersection=None)
                                         for t, f in g.frames.items()}, task="lanesegment")
    write_ls_ground_truth(bare, tmp_path / "bare.parquet")
    import pyarrow.parquet as pq

    assert "ls_intersection" not in pq.read_schema(tmp_path / "bare.parquet").names
    back = olv2bench.open_ground_truth(tmp_path / "bare.parquet")
    assert all(f.lane_intersection is None for f in back.frames.values())
    with pytest.raises(InputError, match="is_intersection_or_connector"):
        olv2bench.evaluate(back, _paths("public-ls-mixed-b")[0], breakdowns="intersection")


def test_ls_breakdowns_stream_and_merge_as_one_shot():
    pred, gt = _paths("public-ls-ties")
    g, p = olv2bench.open_ground_truth(gt), olv2bench.open_predictions(pred)
    parts = "close-far,intersection,segment"
    one = _quiet(olv2bench.evaluate_protocols, g, p, ("v1.0", "v1.1"), breakdowns=parts)
    a = olv2bench.Evaluator(protocols=("v1.0", "v1.1"), task="lanesegment", breakdowns=parts)
    b = olv2bench.Evaluator(protocols=("v1.0", "v1.1"), task="lanesegment", breakdowns=parts)
    pairs = pair_frames(g, p)
    for n, (gf, pf) in enumerate(pairs):
        (a if n % 2 else b).update(gf.token, gf, pf)
    merged = pickle.loads(pickle.dumps(a)).merge(b)
    got = _quiet(merged.compute_all, order=list(g.frames))
    for proto in ("v1.0", "v1.1"):
        assert got[proto].to_dict()["breakdowns"] == one[proto].to_dict()["breakdowns"]


def test_ls_close_far_limit_moves_segments_between_parts():
    pred, gt = _paths("public-ls-mixed-c")
    near = _quiet(olv2bench.evaluate, gt, pred, breakdowns="close-far", close_far_x_m=10).breakdowns
    wide = _quiet(olv2bench.evaluate, gt, pred, breakdowns="close-far", close_far_x_m=60).breakdowns
    assert near["close"].counts["gt_lane_segments"] < wide["close"].counts["gt_lane_segments"]
    assert wide["far"].counts["gt_lane_segments"] == 0 and wide["far"].counts["gt_areas"] == 0


def test_ls_per_frame_rows_are_each_frame_scored_alone():
    gt, sub = _raw("public-ls-edge")
    res = _quiet(olv2bench.evaluate_protocols, gt, sub, ("v1.0", "v1.1"))
    for proto, r in res.items():
        rows = r.per_frame
        assert [row.token for row in rows] == list(gt)
        for key, name in (("gt_lanes", "gt_lane_segments"), ("pred_lanes", "pred_lane_segments"),
                          ("gt_areas", "gt_areas"), ("pred_areas", "pred_areas"),
                          ("gt_elements", "gt_traffic_elements"), ("pred_elements", "pred_traffic_elements")):
            assert sum(getattr(x, key) for x in rows) == r.counts[name]
        for row in rows:
            token = row.token
            alone = _quiet(olv2bench.evaluate, {token: gt[token]}, {"results": {token: sub["results"][token]}},
                           protocol=proto)
            ev = alone.evidence[0]
            assert row.lane_tp == tuple(int(t.sum()) for t in ev.lane_tp[alone.config.protocol])
            scored = scored_areas(ev.area_category)  # an area of another category is never a true positive
            assert row.area_tp == tuple(int(t[scored].sum()) for t in ev.area_tp[alone.config.protocol])
            for term in ("TOP_ll", "TOP_lt"):
                mean, n = getattr(row, term.lower()), getattr(row, term.lower() + "_vertices")
                assert n == alone.top_vertices[term]
                if n:
                    assert abs(mean - alone[term]) <= 1e-7, (token, term)
    cols = frame_table(list(res.values()))
    assert {"gt_areas", "pred_areas", "area_tp_0.5m_v1.0", "lane_tp_1m_v1.1", "TOP_ll_v1.0"} <= set(cols)
    # Edge frame 2 alone: the closed-ring rule gives the two protocols different area matches.
    differ = [i for i, (a, b) in enumerate(zip(cols["area_tp_0.5m_v1.0"], cols["area_tp_0.5m_v1.1"])) if a != b]
    assert [cols["timestamp"][i] for i in differ] == [next(iter(_raw("public-ls-edge-f2")[0]))[2]]


def test_cli_ls_breakdowns_and_per_frame_in_process(tmp_path, capsys):
    from olv2bench.cli.main import main

    pred, gt = _paths("public-ls-edge-f2")  # one frame: a segment, closed and open areas
    out_file = tmp_path / "frames.csv"
    code = main(["score", pred, gt, "--protocol", "both", "--json", "--breakdown", "close-far,intersection,segment",
                 "--close-far-x-m", "30", "--per-frame", str(out_file)])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    payload = json.loads(cap.out)
    api = _quiet(olv2bench.evaluate_protocols, gt, pred, ("v1.0", "v1.1"), breakdowns="close-far,intersection,segment",
                 close_far_x_m=30)
    for proto in ("v1.0", "v1.1"):
        assert payload[proto]["breakdown_config"]["close_far_x_m"] == 30
        for part in LS_PARTS:
            got = payload[proto]["breakdowns"][part]
            assert got["kind"] in ("close_far", "intersection")
            assert {k: got[k] for k in LS_METRICS} == {k: api[proto].breakdowns[part][k] for k in LS_METRICS}
        assert any(v["kind"] == "segment" for v in payload[proto]["breakdowns"].values())
    import pandas as pd

    df = pd.read_csv(out_file)
    assert len(df) == payload["v1.1"]["counts"]["frames"]
    assert df["pred_areas"].sum() == payload["v1.1"]["counts"]["pred_areas"]
    code = main(["score", pred, gt, "--breakdown", "close-far,intersection"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    rows = [line.split() for line in cap.out.splitlines()]
    for part in LS_PARTS:
        assert ["v1.1", part] in [r[:2] for r in rows]
    assert "GT/pred segments" in cap.out and "OLUS" in cap.out and "centerline point" in cap.out


@settings(max_examples=examples(30), deadline=None)
@given(st.lists(st.tuples(st.floats(-6.0, 6.0, width=32), st.integers(2, 8)), min_size=1, max_size=4),
       st.lists(st.tuples(st.floats(-9.0, 9.0, width=32), st.floats(-3.0, 3.0, width=32), st.floats(0.0, 6.0, width=32),
                          st.integers(1, 8)), min_size=1, max_size=6))
def test_nearest_gt_segment_is_the_plain_argmin(gts, preds):
    from olv2bench.config import EvalConfig
    from olv2bench.metrics.lanesegment import nearest_gt_segments
    from olv2bench.testing.lanesegment_reference import reference_nearest

    tok = ("val", "s", "1")
    g_segs = [_segment(y, x0=5.0 * k, n=n, ident=k) for k, (y, n) in enumerate(gts)]
    p_segs = []
    for k, (y, dx, spread, n) in enumerate(preds):
        s = _segment(y, x0=dx, n=n, conf=0.5, ident=k)
        # Lanelines pushed apart: pairs that pass the pre-filter but cannot match.
        s["left_laneline"] = s["left_laneline"] + np.array([0, spread, 0], np.float32)
        s["right_laneline"] = s["right_laneline"] - np.array([0, spread, 0], np.float32)
        p_segs.append(s)
    g = ls_gt_frame(tok, _frame(g_segs))
    p = ls_pred_frame(tok, _frame(p_segs, predictions=True))
    d = lane_segment_distance_matrices([(g, p)], True)
    got = nearest_gt_segments([(g, p)], d)[0].tolist()
    assert got == [reference_nearest(g_segs, s, EvalConfig()) for s in p_segs]


def test_area_counts_count_the_scored_categories_on_both_sides():
    """An area of a category DET_a does not score changes no number and neither area count (GT nor predicted)."""
    from olv2bench.frames.dataset import predictions_from_dict

    gt, sub = _raw("public-ls-mixed-a", 2)
    other = max(AREA_CATEGORIES) + 1
    token = next(iter(gt))
    points = np.array([[1.0, 0.0, 0.0], [2.0, 1.0, 0.0], [3.0, 0.0, 0.0]], np.float32)
    more_gt = {t: dict(f, annotation=dict(f["annotation"])) for t, f in gt.items()}
    more_gt[token]["annotation"]["area"] = list(gt[token]["annotation"]["area"]) + [
        {"id": 990, "category": other, "points": points}]
    results = {t: dict(f, predictions=dict(f["predictions"])) for t, f in sub["results"].items()}
    results[token]["predictions"]["area"] = list(sub["results"][token]["predictions"]["area"]) + [
        {"id": 990 + k, "category": other, "points": points + k, "confidence": 0.9} for k in range(3)]
    more_sub = dict(sub, results=results)
    base = _quiet(olv2bench.evaluate, ground_truth_from_dict(gt), predictions_from_dict(sub))
    more = _quiet(olv2bench.evaluate, ground_truth_from_dict(more_gt), predictions_from_dict(more_sub))
    assert {k: more[k] for k in LS_METRICS} == {k: base[k] for k in LS_METRICS}
    assert more.counts == base.counts
    scored = lambda areas: sum(a["category"] in AREA_CATEGORIES for a in areas)  # noqa: E731
    assert base.counts["gt_areas"] == sum(scored(f["annotation"]["area"]) for f in gt.values())
    assert base.counts["pred_areas"] == sum(scored(f["predictions"]["area"]) for f in sub["results"].values())
    assert [(r.gt_areas, r.pred_areas) for r in more.per_frame] == [(r.gt_areas, r.pred_areas) for r in base.per_frame]
    # Nor the per-frame true positives, though the first prediction of the other category lies on its GT area.
    assert more.evidence[0].area_tp[more.config.protocol][:, -3].all()
    assert [r.area_tp for r in more.per_frame] == [r.area_tp for r in base.per_frame]

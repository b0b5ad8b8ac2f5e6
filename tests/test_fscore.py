"""The kit's F-Score for 3D Lane: conformance, streaming, the tie solver, and a slow reference."""

import json
import warnings

import numpy as np
import pytest
from conftest import CASES, METRICS, ROOT, case_paths, examples, expected, scored_both
from helpers import run_cli
from hypothesis import given, settings
from hypothesis import strategies as st

import olv2bench
from olv2bench.evaluator import pair_frames
from olv2bench.frames.frame import gt_frame, pred_frame
from olv2bench.metrics import fscore, kitflow
from olv2bench.metrics.kitflow import kit_assignment
from olv2bench.testing.fscore_reference import reference_frame

pytest.importorskip("scipy")

TOL = 1e-9


def _evaluate(case, protocols=("v1.0", "v1.1")):
    pred, gt = case_paths(case)
    if tuple(protocols) == ("v1.0", "v1.1"):
        return scored_both(pred, gt)  # scored once for test_conformance and these tests
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)
        return olv2bench.evaluate_protocols(gt, pred, protocols)


@pytest.mark.parametrize("case", CASES)
def test_fscore_matches_the_kit(case):
    res = _evaluate(case)
    for r in res.values():
        assert abs(r["F_score"] - expected(case)["F_score"]) <= TOL, (r["F_score"], expected(case)["F_score"])


def test_ties_case_needs_the_kit_solver():
    # public-ties has frames whose optimal assignments count differently: any
    # exact assignment would not do, the kit solver's choice gives its number.
    res = _evaluate("public-ties", ("v1.1",))["v1.1"]
    assert res.fscore_counts["tied_frames"] >= 1
    assert res["F_score"] == expected("public-ties")["F_score"]


def test_cli_json_and_table_show_fscore():
    pred, gt = case_paths("public-mixed-a")
    out = run_cli("score", pred, gt, "--json", check=True)
    payload = json.loads(out.stdout)
    assert abs(payload["F_score"] - expected("public-mixed-a")["F_score"]) <= TOL
    assert list(payload)[:7] == ["protocol", "DET_l", "DET_t", "TOP_ll", "TOP_lt", "OLS", "F_score"]
    table = run_cli("score", pred, gt, check=True).stdout
    head, _, row = table.splitlines()[:3]
    assert head.split()[-2:] == ["OLS", "F_score"]
    assert row.split()[-1] == f"{expected('public-mixed-a')['F_score']:.4f}"


def test_streaming_and_merge_give_the_same_fscore():
    pred, gt = case_paths("public-ties")
    g, p = olv2bench.open_ground_truth(gt), olv2bench.open_predictions(pred)
    frames = list(pair_frames(g, p))
    a, b = olv2bench.Evaluator(), olv2bench.Evaluator()
    for k, (gf, pf) in enumerate(frames):
        (a if k % 2 else b).update(gf.token, gf, pf)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)
        merged = b.merge(a).compute()
    assert merged["F_score"] == expected("public-ties")["F_score"]


def test_fscore_is_none_without_scipy(monkeypatch):
    monkeypatch.setattr(fscore, "scipy_available", lambda: False)
    pred, gt = case_paths("public-edge-f0")
    with pytest.warns(olv2bench.OLV2BenchWarning, match="F_score: not computed"):
        res = olv2bench.evaluate(gt, pred)
    assert res.f_score is None and res.to_dict()["F_score"] is None
    with pytest.raises(KeyError, match="SciPy"):
        res["F_score"]


def test_f_score_formula_and_empty_sides():
    assert fscore.f_score(fscore.FScoreCounts()) == 0.0
    assert fscore.f_score(fscore.FScoreCounts(recalled=0, precise=0, gt=3, predicted=0)) == 0.0
    c = fscore.FScoreCounts(recalled=2, precise=3, gt=4, predicted=5)
    assert fscore.f_score(c) == 2 * 0.5 * 0.6 / (0.5 + 0.6)
    assert c + c == fscore.FScoreCounts(recalled=4, precise=6, gt=8, predicted=10)


def test_pairwise_sum_is_numpys():
    rng = np.random.default_rng(3)
    d = rng.standard_normal((50, 100)) * 10.0 ** rng.integers(-8, 8, size=(50, 100))
    ours = fscore._pairwise_sum_100(np.ascontiguousarray(d.T))
    assert all(ours[i] == np.sum(d[i]) for i in range(len(d)))


def test_int_cost_wraps_as_the_kit():
    total = np.array([0.0, 0.5, 1.0, 149.99, 2.0**31 + 5, 2.0**40, np.nan, np.inf, 1e300])
    got = fscore._int_cost(total).tolist()
    assert got == [0, 1, 1, 149, -(2**31) + 5, 0, 0, 0, 0]


# -- the kit's solver ---------------------------------------------------------------------------

def _kitflow_cases():
    with open(ROOT / "fixtures" / "kitflow" / "ortools_assignments.json") as fh:
        return json.load(fh)["cases"]


#: The kernel's ways to run: plain Python always, numba's compiled code where numba is installed.
KERNELS = [False, pytest.param(True, marks=pytest.mark.skipif(not kitflow.compiled_available(), reason="no numba"))]


@pytest.mark.parametrize("compiled", KERNELS)
def test_kitflow_returns_ortools_assignments(compiled):
    cases = _kitflow_cases()
    assert len(cases) >= 200
    for case in cases:
        rows, cols = kit_assignment(np.asarray(case["cost"]), compiled=compiled)
        assert sorted(map(list, zip(rows.tolist(), cols.tolist()))) == case["pairs"], case["cost"]


def test_kitflow_floor_stops_a_run():
    """A run whose potentials fall below the floor stops with status 1 (a compiled run is then redone plain)."""
    cost = np.array([[0, 5, 9], [5, 0, 9]])
    eps, n, _, state = kitflow._graph(cost)
    assert kitflow._solve(eps, -1, n, *[a.tolist() for a in state]) == 1
    assert kitflow._solve(eps, kitflow._NO_FLOOR, n, *[a.tolist() for a in state]) == 0


@pytest.mark.skipif(not kitflow.compiled_available(), reason="no numba")
def test_kitflow_compiled_agrees_on_large_frames(monkeypatch):
    """Frames of the validation set's size, with many equal costs; a compiled run that gives up is redone plain."""
    rng = np.random.default_rng(7)
    for G, P in ((33, 200), (40, 35), (5, 60)):
        cost = rng.integers(0, 4, size=(G, P)) * 150 + rng.integers(0, 2, size=(G, P))
        plain = kit_assignment(cost, compiled=False)
        assert all(np.array_equal(a, b) for a, b in zip(kit_assignment(cost, compiled=True), plain))
        with monkeypatch.context() as mp:
            mp.setattr(kitflow, "_FLOOR", 0)
            assert kitflow._run(cost, True) is None
            assert all(np.array_equal(a, b) for a, b in zip(kit_assignment(cost, compiled=True), plain))


def test_kitflow_switches_to_compiled_after_plain_work(monkeypatch):
    calls = []
    monkeypatch.setattr(kitflow, "_run", lambda cost, compiled: calls.append(compiled) or np.eye(*cost.shape))
    monkeypatch.setattr(kitflow, "_plain_pairs", 0)
    monkeypatch.setattr(kitflow, "_PLAIN_PAIRS", 10)
    for _ in range(3):
        kit_assignment(np.zeros((3, 3)))
    assert calls == [False, False, True]


@settings(max_examples=examples(60), deadline=None)
@given(st.integers(1, 7), st.integers(1, 9), st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_kitflow_is_an_optimal_assignment(G, P, spread, seed):
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(seed)
    cost = rng.integers(-spread, spread + 1, size=(G, P)) * rng.integers(1, 50)
    rows, cols = kit_assignment(cost)
    assert len(rows) == min(G, P) and len(set(rows.tolist())) == len(set(cols.tolist())) == min(G, P)
    r, c = linear_sum_assignment(cost)
    assert cost[rows, cols].sum() == cost[r, c].sum()


# -- against the slow reference -----------------------------------------------------------------

DTYPES = (np.float16, np.float32, np.float64)


@st.composite
def lane_sets(draw):
    """A few GT lanes and predictions near them, with duplicate x, reversals and all dtypes."""
    n_gt = draw(st.integers(0, 4))
    xs_pool = st.sampled_from([-70.0, -55.5, -50.0, -49.0, -20.25, 0.0, 3.5, 10.0, 48.5, 49.0, 60.0])
    def lane(min_pts):
        n = draw(st.integers(min_pts, 6))
        x = np.array(sorted(draw(st.lists(st.one_of(xs_pool, st.floats(-60, 60)), min_size=n, max_size=n))))
        if draw(st.booleans()):
            x = x[::-1]
        y = np.array(draw(st.lists(st.floats(-4, 4), min_size=n, max_size=n)))
        z = np.array(draw(st.lists(st.floats(-1, 1), min_size=n, max_size=n)))
        return np.stack([x, y, z], axis=1)
    gts = [lane(2).astype(draw(st.sampled_from(DTYPES))) for _ in range(n_gt)]
    preds = []
    for _ in range(draw(st.integers(0, 5))):
        if gts and draw(st.booleans()):
            base = gts[draw(st.integers(0, len(gts) - 1))].astype(np.float64)
            shift = np.array([0.0, draw(st.sampled_from([0.0, 0.3, 1.0, 1.49, 1.5, 2.5])), 0.0])
            pts = base + shift
        else:
            pts = lane(1)
        preds.append(pts.astype(draw(st.sampled_from(DTYPES))))
    return gts, preds


def _frames(gts, preds):
    token = ("val", "seg", "0")
    ann = {"lane_centerline": [{"id": i, "points": p} for i, p in enumerate(gts)], "traffic_element": [],
           "topology_lclc": np.zeros((len(gts), len(gts))), "topology_lcte": np.zeros((len(gts), 0))}
    pre = {"lane_centerline": [{"id": i, "points": p, "confidence": 0.5} for i, p in enumerate(preds)],
           "traffic_element": [], "topology_lclc": np.zeros((len(preds), len(preds))),
           "topology_lcte": np.zeros((len(preds), 0))}
    return gt_frame(token, ann), pred_frame(token, pre)


@settings(max_examples=examples(50), deadline=None)
@given(lane_sets())
def test_frame_counts_match_the_reference(lanes):
    gts, preds = lanes
    g, p = _frames(gts, preds)
    got = fscore.frame_fscore(g, p)
    n_gt, n_pred, outcomes = reference_frame(g.lane_points, p.lane_points)
    assert (got.gt, got.predicted) == (n_gt, n_pred)
    assert (got.recalled, got.precise) in outcomes
    assert bool(got.tied_frames) == (len({r for r, _ in outcomes}) > 1 or len({q for _, q in outcomes}) > 1)


def test_f_score_can_be_turned_off_without_changing_the_five_numbers(capsys):
    import json

    from olv2bench.cli import main

    pred, gt = case_paths("public-mixed-a")
    on = olv2bench.evaluate(gt, pred)
    off = olv2bench.evaluate(gt, pred, config=olv2bench.EvalConfig(f_score=False))
    assert off.f_score is None and on.f_score is not None and not any("F_score" in w for w in off.warnings)
    assert all(on[m] == off[m] for m in METRICS)
    with pytest.raises(KeyError, match="f_score=False"):
        off["F_score"]
    assert main(["score", pred, gt, "--json", "--no-f-score"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["F_score"] is None and payload["config"]["f_score"] is False


# -- the pruned path against the full matrices ---------------------------------------------------

@st.composite
def tie_heavy_lanes(draw):
    """Straight lanes on a coarse lattice (1 m apart, whole-metre ends) and cut or shifted copies of them:
    many equal integer costs between pairs that count and pairs that do not, and far pairs."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    def lane():
        x0 = float(rng.choice([-60.0, -50.0, -30.0, -10.0, 0.0, 20.0]))
        x = np.linspace(x0, x0 + float(rng.choice([10.0, 20.0, 40.0, 99.0, 120.0])), int(rng.integers(2, 5)))
        y = np.full(len(x), float(rng.integers(-3, 4))) + float(rng.choice([0.0, 0.0, 8.0]))
        z = np.full(len(x), float(rng.choice([0.0, 0.0, 0.5])))
        return np.stack([x, y, z], axis=1)
    def copy(base):
        lo, hi = base[:, 0].min(), base[:, 0].max()
        cut = float(rng.choice([0.0, 0.0, 0.25, 0.5, 0.5])) * (hi - lo)
        x = np.linspace(lo + cut * float(rng.integers(0, 2)), hi - cut, int(rng.integers(2, 5)))
        y = np.interp(x, base[:, 0], base[:, 1]) + float(rng.choice([0.0, 0.5, 0.75, 0.75, 1.0, 1.5, 2.0]))
        return np.stack([x, y, np.interp(x, base[:, 0], base[:, 2])], axis=1)
    gts = [lane() for _ in range(draw(st.integers(1, 7)))]
    preds = [copy(gts[int(rng.integers(len(gts)))]) if rng.random() < 0.7 else lane()
             for _ in range(draw(st.integers(1, 12)))]
    return ([g.astype(rng.choice(DTYPES)) for g in gts], [q.astype(rng.choice(DTYPES)) for q in preds])


@pytest.mark.fuzz
@settings(max_examples=examples(60), deadline=None)
@given(tie_heavy_lanes())
def test_pruned_path_agrees_with_the_full_matrices(lanes):
    g, p = _frames(*lanes)
    (gy, gz, gvis), (py, pz, pvis) = fscore._grid_lanes(g, p)
    if not len(gy) or not len(py):
        return
    cost, _ = fscore.pair_matrices(gy, gz, gvis, py, pz, pvis)
    bound = fscore.cost_lower_bounds(gy, gz, gvis, py, pz, pvis)
    assert (np.floor(bound) <= cost).all() and (cost[bound >= 151] >= 151).all()
    recalled, precise, tied = fscore._counts_exact(gy, gz, gvis, py, pz, pvis)
    pruned = fscore._counts_pruned(gy, gz, gvis, py, pz, pvis)
    assert pruned is not None or len(gy) * len(py) > 40  # small frames are settled without the full matrices
    if pruned is not None:
        assert pruned[2] == tied and (tied or pruned[:2] == (recalled, precise))
    got = fscore.frame_fscore(g, p)
    assert (got.recalled, got.precise, bool(got.tied_frames)) == (recalled, precise, tied)


@settings(max_examples=examples(40), deadline=None)
@given(st.lists(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                                   st.sampled_from([-50.0, -49.0, -0.5, 0.0, 48.999, 49.0, 1e30])),
                         min_size=1, max_size=6), min_size=1, max_size=5),
       st.sampled_from(DTYPES))
def test_count_below_is_the_comparison_per_step(lanes, dtype):
    with np.errstate(over="ignore"):  # 1e30 is inf in float16
        x = np.concatenate([np.sort(np.asarray(v, dtype=dtype)) for v in lanes])
    owner = np.repeat(np.arange(len(lanes)), [len(v) for v in lanes])
    want = np.array([[(x[owner == i] < s).sum() for s in fscore.FSCORE_GRID_X] for i in range(len(lanes))])
    assert (fscore._count_below(x, owner, len(lanes)) == want).all()



@pytest.mark.fuzz
@settings(max_examples=examples(60), deadline=None)
@given(st.lists(st.tuples(st.lists(st.sampled_from([-60.0, -50.0, -49.5, -3.0, 0.0, -0.0, 2.5, 49.0, 70.0, np.nan]),
                                   min_size=2, max_size=6), st.sampled_from(["as is", "rising", "falling"])),
                min_size=1, max_size=5),
       st.sampled_from(DTYPES))
def test_sorted_order_and_segments_are_the_stable_sort_and_clipped_search(lanes, dtype):
    """The per-lane stable sort (skipped or a reversal where it can be) and the segment of every grid step."""
    xs = []
    for v, how in lanes:
        v = np.asarray(v, dtype=dtype)
        xs.append(np.sort(v) if how == "rising" else np.sort(v)[::-1] if how == "falling" else v)
    x = np.concatenate(xs)
    sizes = np.array([len(v) for v in xs])
    sub_off = np.concatenate(([0], np.cumsum(sizes)))
    owner = np.repeat(np.arange(len(xs)), sizes)
    want = np.lexsort((x, owner))
    order = fscore._sorted_order(x, sizes, sub_off)
    assert (np.arange(len(x)) if order is None else order).tolist() == want.tolist()
    xs_sorted = x[want]
    below = fscore._count_below(xs_sorted, owner, len(xs))
    want_lo = np.clip(below, 1, (sizes - 1)[:, None]) + sub_off[:-1, None] - 1
    assert (fscore._segments(xs_sorted, owner, sub_off) == want_lo).all()

# -- SciPy's assignment without scipy.optimize ----------------------------------------------------

def test_lsap_module_alone_is_scipys_assignment():
    from scipy.optimize import linear_sum_assignment

    solve = fscore._load_lsap()
    assert solve is not None  # SciPy 1.10 and 1.17 lay it out so (both CI environments)
    rng = np.random.default_rng(3)
    for G, P in ((1, 1), (3, 7), (7, 3), (30, 200)):
        cost = rng.integers(0, 5, size=(G, P)).astype(np.float64) * 3.0
        assert all(np.array_equal(a, b) for a, b in zip(solve(cost), linear_sum_assignment(cost)))


def test_fscore_does_not_import_scipy_optimize():
    import subprocess
    import sys

    code = ("import sys, numpy as np; from test_fscore import _frames; from olv2bench.metrics import fscore;"
            "xyz = np.array([[-10.0, 0, 0], [10, 0, 0]]);"
            "print(fscore.frame_fscore(*_frames([xyz, xyz + [0, 3.5, 0]], [xyz, xyz + [0, 3.4, 0]])).recalled,"
            " 'scipy.optimize' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(ROOT / "tests"))
    assert out.stdout.split() == ["2", "False"], out.stderr


# -- the per-frame kernel: numpy, the kernel as plain Python, the kernel compiled ----------------

from olv2bench.metrics import fscore_kernel  # noqa: E402

#: The kernel's ways to run: plain Python always, numba's compiled code where numba is installed.
FRAME_KERNELS = [fscore_kernel.PLAIN, pytest.param(
    "compiled", marks=pytest.mark.skipif(fscore_kernel.compiled_kernels() is None, reason="no numba"))]


def _bits(a):
    return (a.dtype.str, a.shape, a.view(np.uint8).tobytes() if a.dtype.kind == "f" else a.tobytes())


def _kernel(which):
    return fscore_kernel.compiled_kernels() if which == "compiled" else which


@pytest.mark.fuzz
@pytest.mark.parametrize("which", FRAME_KERNELS)
@settings(max_examples=examples(40), deadline=None)
@given(st.one_of(lane_sets(), tie_heavy_lanes()))
def test_frame_kernel_gives_numpys_bits(which, lanes):
    """Resampled lanes, lower bounds, full matrices, filled pairs and counts: the kernel's equal numpy's in every bit."""
    kernels = _kernel(which)
    g, p = _frames(*lanes)
    with np.errstate(all="ignore"):
        want = fscore._grid_lanes(g, p)
        got = fscore._grid_lanes(g, p, kernels=kernels)
    assert [list(map(_bits, side)) for side in got] == [list(map(_bits, side)) for side in want]
    (gy, gz, gvis), (py, pz, pvis) = want
    if not len(gy) or not len(py):
        return
    args = (gy, gz, gvis, py, pz, pvis)
    G, P = len(gy), len(py)
    cost, matched = fscore.pair_matrices(*args)
    k_cost, k_matched = np.empty((G, P), np.int64), np.empty((G, P), np.int64)
    with np.errstate(all="ignore"):
        kernels.matrices(*args, k_cost, k_matched)
    assert (k_cost == cost).all() and (k_matched == matched).all()
    ii, jj = np.nonzero(np.arange(G * P).reshape(G, P) % 3 == 0)
    f_cost, f_matched, known = np.zeros((G, P), np.int64), np.zeros((G, P), np.int64), np.zeros((G, P), bool)
    with np.errstate(all="ignore"):
        kernels.fill(*args, ii, jj, f_cost, f_matched, known)
    assert known[ii, jj].all() and known.sum() == len(ii)
    assert (f_cost[ii, jj] == cost[ii, jj]).all() and (f_matched[ii, jj] == matched[ii, jj]).all()
    bound, both = np.empty((G, P)), np.empty((G, P), np.int64)
    tame = fscore._tame(gy, gz, gvis) and fscore._tame(py, pz, pvis)
    assert kernels.bounds(*args, fscore._TAME, bound, both) == tame
    if tame:
        assert _bits(bound) == _bits(fscore.cost_lower_bounds(*args))
        ga, gb = fscore._runs(gvis)
        pa, pb = fscore._runs(pvis)
        assert (both == np.maximum(np.minimum(gb[:, None], pb[None, :]) - np.maximum(ga[:, None], pa[None, :]), 0)).all()
        with np.errstate(all="ignore"):  # the plain kernel's scalar numpy arithmetic on inf and NaN
            assert fscore._counts_pruned(*args, kernels) == fscore._counts_pruned(*args)
    with np.errstate(all="ignore"):
        assert fscore._grid_counts(*args, kernels) == fscore._grid_counts(*args)


def test_frame_kernel_resamples_float32_and_float64_finite_lanes_only():
    lanes = [np.array([[-10.0, 0.0, 0.0], [10.0, 1.0, 0.0]], dtype=t) for t in (np.float32, np.float64)]
    g, _ = _frames(lanes, [])
    xyz, offsets, ranks = g.lanes.xyz, g.lanes.offsets, g.lanes.rank
    assert fscore._kernel_resample(fscore_kernel.PLAIN, xyz, offsets, ranks) is not None
    half, _ = _frames([lanes[0].astype(np.float16)], [])
    assert fscore._kernel_resample(fscore_kernel.PLAIN, half.lanes.xyz, half.lanes.offsets, half.lanes.rank) is None
    far = xyz.astype(np.float64)
    far[0, 1] = 1e300  # finite in float64, not in float32
    assert fscore._kernel_resample(fscore_kernel.PLAIN, far, offsets, ranks) is None


def test_frame_kernel_is_loaded_after_plain_work(monkeypatch):
    monkeypatch.setattr(fscore, "_plain_work", 0)
    monkeypatch.setattr(fscore, "_PLAIN_WORK", 10)
    monkeypatch.setattr(fscore_kernel, "compiled_kernels", lambda: "compiled")
    assert [fscore._kernels(6) for _ in range(3)] == [None, None, "compiled"]


def test_frame_kernel_check_refuses_a_kernel_that_differs(monkeypatch):
    """The compiled kernel is used only if it gives the plain run's bits on the sample frame."""
    real = fscore_kernel._run
    monkeypatch.setattr(fscore_kernel, "_compiled", None)
    monkeypatch.setattr(fscore_kernel, "_run", lambda k, grid: real(k, grid + (1e-9 if k.compiled else 0.0)))
    assert fscore_kernel.compiled_kernels() is None
    monkeypatch.setattr(fscore_kernel, "_compiled", None)
    monkeypatch.setattr(fscore_kernel, "_run", real)
    assert (fscore_kernel.compiled_kernels() is None) == (kitflow.compiled_available() is False)


@pytest.mark.parametrize("which", FRAME_KERNELS)
def test_frame_kernel_bounds_only_for_tame_lanes(which):
    """The bounds kernel declines (False) where a visible value exceeds the limit or is NaN, as ``_tame`` does."""
    kernels = _kernel(which)
    vis = np.zeros((1, 100), dtype=bool)
    vis[0, 10:20] = True
    y, z = np.zeros((1, 100)), np.zeros((1, 100))
    bound, both = np.empty((1, 1)), np.empty((1, 1), np.int64)
    for value, at, tame in ((2e6, 0, True), (2e6, 15, False), (np.nan, 15, False), (1e6, 19, True)):
        y2 = y.copy()
        y2[0, at] = value
        assert kernels.bounds(y2, z, vis, y, z, vis, fscore._TAME, bound, both) is tame == fscore._tame(y2, z, vis)


# -- the F-score beside the other metrics (one process and a forked worker) ----------------------

from olv2bench import parallel  # noqa: E402


def _aside_case(monkeypatch, chunk=2):
    """public-ties scored with the F-score in a forked worker (chunks of ``chunk`` frames)."""
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", 1)
    monkeypatch.setattr(parallel, "_ASIDE_CHUNK", chunk)
    return case_paths("public-ties")


def _scored(gt, pred):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)
        r = olv2bench.evaluate(gt, pred)
    return {m: r[m] for m in (*METRICS, "F_score")}, r.fscore_counts


needs_fork = pytest.mark.skipif(parallel.usable_cpus() < 2 or not hasattr(__import__("os"), "fork"),
                                reason="one CPU or no fork: the F-score is never computed aside")


@needs_fork
def test_fscore_aside_gives_the_same_numbers(monkeypatch):
    import multiprocessing

    pred, gt = _aside_case(monkeypatch)
    calls = []
    real = parallel._with_fscore_aside
    monkeypatch.setattr(parallel, "_with_fscore_aside", lambda *a: calls.append(1) or real(*a))
    aside = _scored(gt, pred)
    assert calls and multiprocessing.active_children() == []
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", None)
    assert _scored(gt, pred) == aside
    assert aside[0]["F_score"] == expected("public-ties")["F_score"] and aside[1]["tied_frames"] >= 1


@needs_fork
@pytest.mark.parametrize("how", ["raises", "dies"])
def test_fscore_aside_worker_failing_changes_nothing(monkeypatch, how):
    """What the worker does not send (it raised, or died) is computed by the parent; nothing is left behind."""
    import multiprocessing
    import os

    pred, gt = _aside_case(monkeypatch)
    parent = os.getpid()
    real = fscore.frames_counts

    def frames_counts(pairs):
        if os.getpid() != parent:
            if how == "dies":
                os._exit(3)
            raise MemoryError
        return real(pairs)

    monkeypatch.setattr(fscore, "frames_counts", frames_counts)
    got = _scored(gt, pred)
    assert multiprocessing.active_children() == []
    monkeypatch.setattr(fscore, "frames_counts", real)
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", None)
    assert _scored(gt, pred) == got


@needs_fork
def test_fscore_aside_worker_dying_with_the_claim_lock_held_changes_nothing(monkeypatch):
    """A worker killed while it holds the chunk claim's lock (which then stays locked): the parent reads the claim
    without it once the worker is dead, and computes everything itself."""
    import multiprocessing
    import os
    import signal

    pred, gt = _aside_case(monkeypatch)

    def dies_holding_the_lock(chunks, claim, out):
        claim.get_lock().acquire()
        os._exit(3)

    monkeypatch.setattr(parallel, "_aside_loop", dies_holding_the_lock)
    signal.signal(signal.SIGALRM, lambda *a: pytest.fail("the parent waited for a lock a dead worker held"))
    signal.alarm(120)
    try:
        got = _scored(gt, pred)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
    assert multiprocessing.active_children() == []
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", None)
    assert _scored(gt, pred) == got


def _score_in_a_pool_worker(paths):
    return _scored(*paths)


@needs_fork
def test_fscore_aside_not_in_a_daemonic_process(monkeypatch):
    """Inside a multiprocessing Pool's worker (daemonic: it may have no children) the F-score stays in the process
    (it was an AssertionError), with the same numbers."""
    import multiprocessing

    pred, gt = _aside_case(monkeypatch)
    with multiprocessing.get_context("fork").Pool(1) as pool:
        got = pool.apply(_score_in_a_pool_worker, ((gt, pred),))
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", None)
    assert got == _scored(gt, pred)


def test_fscore_aside_only_for_the_frames_the_fscore_reads(monkeypatch):
    """A registered task that says it has an F-score, with frames of its own: never the centerline worker (whose
    F-score reads centerline frames); its own evidence function gives its F-score."""
    monkeypatch.setattr(parallel, "usable_cpus", lambda: 2)
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", 1)

    class Other:
        num_lanes = 10

    assert not parallel._fscore_aside([(Other(), Other())], olv2bench.EvalConfig(), "centerline")


@needs_fork
def test_fscore_aside_error_in_parent_stops_the_worker(monkeypatch):
    import multiprocessing

    pred, gt = _aside_case(monkeypatch)

    def batched(*args, **kwargs):
        assert len(multiprocessing.active_children()) == 1  # the worker runs beside
        raise KeyboardInterrupt

    monkeypatch.setattr(parallel, "_batched", batched)
    with pytest.raises(KeyboardInterrupt):
        _scored(gt, pred)
    assert multiprocessing.active_children() == []


def test_fscore_aside_only_for_much_work(monkeypatch):
    pred, gt = case_paths("public-ties")
    g, p = olv2bench.open_ground_truth(gt), olv2bench.open_predictions(pred)
    pairs = list(pair_frames(g, p))
    work = sum(a.num_lanes * b.num_lanes for a, b in pairs)
    config = olv2bench.EvalConfig()
    monkeypatch.setattr(parallel, "usable_cpus", lambda: 2)
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", work)
    assert parallel._fscore_aside(pairs, config, "centerline") == hasattr(__import__("os"), "fork")
    assert not parallel._fscore_aside(pairs, olv2bench.EvalConfig(f_score=False), "centerline")
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", work + 1)
    assert not parallel._fscore_aside(pairs, config, "centerline")
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", 1)
    monkeypatch.setattr(parallel, "usable_cpus", lambda: 1)
    assert not parallel._fscore_aside(pairs, config, "centerline")


def test_fscore_aside_never_forks_a_process_with_other_python_threads(monkeypatch):
    import threading

    pred, gt = case_paths("public-ties")
    pairs = list(pair_frames(olv2bench.open_ground_truth(gt), olv2bench.open_predictions(pred)))
    monkeypatch.setattr(parallel, "usable_cpus", lambda: 2)
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", 1)
    alone = parallel._fscore_aside(pairs, olv2bench.EvalConfig(), "centerline")
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)  # a training loop's loader thread, say
    other.start()
    try:
        assert alone == hasattr(__import__("os"), "fork") and not parallel._fscore_aside(
            pairs, olv2bench.EvalConfig(), "centerline")
    finally:
        stop.set()
        other.join()


def test_fscore_counts_add_every_field():
    import dataclasses

    names = [f.name for f in dataclasses.fields(fscore.FScoreCounts)]
    a = fscore.FScoreCounts(**{n: i + 1 for i, n in enumerate(names)})
    b = fscore.FScoreCounts(**{n: 10 * (i + 1) for i, n in enumerate(names)})
    assert dataclasses.astuple(a + b) == tuple(11 * (i + 1) for i in range(len(names)))

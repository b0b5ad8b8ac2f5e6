"""`olv2bench check`: non-finite and malformed results refused, incomparable results refused, improvements reported."""

import contextlib
import copy
import io
import json
import os
import pickle

import pytest
from conftest import examples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from olv2bench.cli import main
from olv2bench.cli.check import MAX_RESULT_BYTES
from olv2bench.testing import synthetic


def _run(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code, err, *needles):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("olv2bench: error: "), err
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    """``score --json`` outputs: the base (both protocols), a subset GT, another tie order."""
    d = tmp_path_factory.mktemp("check")
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=6, lanes=6, elements=3),
                                   synthetic.PredSpec(seed=2, quality=0.6, confidence_decimals=2))
    sub = {k: gt[k] for k in list(gt)[:4]}
    for name, obj in (("gt.pkl", gt), ("sub.pkl", sub), ("pred.pkl", pred)):
        with open(d / name, "wb") as fh:
            pickle.dump(obj, fh)
    def score(*args):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(io.StringIO()):
            assert main(["score", *args, "--json"]) == 0
        return json.loads(buf.getvalue())

    out = {
        "base": score(str(d / "pred.pkl"), str(d / "gt.pkl"), "--protocol", "both"),
        "single": score(str(d / "pred.pkl"), str(d / "gt.pkl")),
        "subset": score(str(d / "pred.pkl"), str(d / "sub.pkl"), "--gt-frames-only"),
        "stable": score(str(d / "pred.pkl"), str(d / "gt.pkl"), "--tie-order", "stable"),
    }
    return d, out


def _write(tmp_path, name, data):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return str(path)


def test_same_result_passes(scored, tmp_path, capsys):
    _, r = scored
    base = _write(tmp_path, "base.json", r["base"])
    code, out, err = _run(capsys, "check", base, "--baseline", base)
    assert code == 0 and "no regression" in out and err == ""


def test_result_records_the_ground_truths_identity(scored):
    _, r = scored
    gt = r["single"]["ground_truth"]
    assert gt["frames"] == 6 and gt["splits"] == ["val"] and len(gt["tokens_sha256"]) == 64
    assert gt["point_interval"] is None  # a pickle stores its points as scored
    assert r["subset"]["ground_truth"]["frames"] == 4
    assert r["subset"]["ground_truth"]["tokens_sha256"] != gt["tokens_sha256"]
    assert r["single"]["config"]["tie_order"] == "kit" and r["stable"]["config"]["tie_order"] == "stable"


@pytest.mark.parametrize("where", ["result", "baseline"])
@pytest.mark.parametrize("value", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_metric_is_refused(scored, tmp_path, capsys, where, value):
    _, r = scored
    good = json.dumps(r["single"])
    bad = good.replace(f'"TOP_ll": {r["single"]["TOP_ll"]!r}', f'"TOP_ll": {value}')
    assert bad != good
    paths = {"result": _write(tmp_path, "r.json", bad), "baseline": _write(tmp_path, "b.json", good)}
    if where == "baseline":
        paths = {"result": paths["baseline"], "baseline": paths["result"]}
        paths["baseline"], paths["result"] = _write(tmp_path, "b2.json", bad), _write(tmp_path, "r2.json", good)
    code, _, err = _run(capsys, "check", paths["result"], "--baseline", paths["baseline"])
    _one_line_error(code, err, "TOP_ll", "non-finite")


@pytest.mark.parametrize("tol", ["nan", "inf", "-inf", "-0.1", "OLS=nan", "OLS=-1", "lots", "FOO=0.1"])
def test_bad_tolerance_is_refused(scored, tmp_path, capsys, tol):
    _, r = scored
    base = _write(tmp_path, "base.json", r["single"])
    code, _, err = _run(capsys, "check", base, "--baseline", base, f"--tolerance={tol}")
    _one_line_error(code, err, "--tolerance")


def _malformed(single):
    no_proto = {k: v for k, v in single.items() if k != "protocol"}
    yield "protocol-list", dict(single, protocol=[]), "protocol"
    yield "protocol-dict", dict(single, protocol={"a": 1}), "protocol"
    yield "protocol-unknown", dict(single, protocol="v9"), "protocol"
    yield "metric-string", dict(single, OLS="0.5"), "OLS"
    yield "metric-bool", dict(single, OLS=True), "OLS"
    yield "metric-null", dict(single, DET_l=None), "DET_l"
    yield "metric-missing", {k: v for k, v in single.items() if k != "DET_t"}, "DET_t"
    yield "top-list", [single], "JSON object"
    yield "top-number", 3, "JSON object"
    yield "empty", {}, "empty"
    yield "block-not-object", {"v1.1": [1, 2]}, "result object"
    yield "key-not-protocol", {"preds.parquet": single}, "several prediction files"
    yield "key-mismatch", {"v1.0": single}, "under the key"
    yield "no-protocol-key", {"v1.1": no_proto, "x": 1}, "'x'"
    yield "config-list", dict(single, config=[1]), "config"
    yield "counts-string", dict(single, counts="many"), "counts"
    yield "gt-count-negative", dict(single, counts=dict(single["counts"], gt_lanes=-1)), "gt_lanes"
    yield "identity-list", dict(single, ground_truth=[1]), "ground_truth"
    yield "identity-frames", dict(single, ground_truth=dict(single["ground_truth"], frames="6")), "frames"
    yield "identity-digest", dict(single, ground_truth=dict(single["ground_truth"], tokens_sha256="abc")), "SHA-256"
    yield "identity-splits", dict(single, ground_truth=dict(single["ground_truth"], splits="val")), "splits"
    yield "identity-interval", dict(single, ground_truth=dict(single["ground_truth"], point_interval=0)), "interval"


@pytest.mark.parametrize("kind", [k for k, _, _ in _malformed({"counts": {}, "ground_truth": {}})])
def test_malformed_result_is_refused_with_one_line(scored, tmp_path, capsys, kind):
    _, r = scored
    data, needle = next((d, n) for k, d, n in _malformed(copy.deepcopy(r["single"])) if k == kind)
    bad = _write(tmp_path, "bad.json", data)
    good = _write(tmp_path, "good.json", r["single"])
    for args in ((bad, "--baseline", good), (good, "--baseline", bad)):
        code, _, err = _run(capsys, "check", *args)
        _one_line_error(code, err, "bad.json", needle)


def test_unreadable_result_files(scored, tmp_path, capsys):
    _, r = scored
    good = _write(tmp_path, "good.json", r["single"])
    text = json.dumps(r["single"])
    cases = {
        "truncated": (_write(tmp_path, "t.json", text[: len(text) // 2]), "not valid JSON"),
        "missing": (str(tmp_path / "missing.json"), "no such file"),
        "folder": (str(tmp_path), "is a folder"),
        "deep": (_write(tmp_path, "deep.json", "[" * 200000 + "]" * 200000), "nested too deeply"),
    }
    (tmp_path / "latin1.json").write_bytes(b'{"protocol": "v1.1", "OLS": 0.5, "m\xe9thode": 1}')
    cases["non-utf8"] = (str(tmp_path / "latin1.json"), "not UTF-8")
    big = tmp_path / "big.json"
    with open(big, "wb") as fh:
        fh.truncate(MAX_RESULT_BYTES + 1)  # sparse: no disk used
    cases["huge"] = (str(big), "at most")
    if hasattr(os, "mkfifo"):
        os.mkfifo(tmp_path / "fifo.json")
        cases["fifo"] = (str(tmp_path / "fifo.json"), "not a regular file")
    for name, (path, needle) in cases.items():
        code, _, err = _run(capsys, "check", path, "--baseline", good)
        _one_line_error(code, err, needle)
        assert len(err) < 400, name


def test_different_ground_truth_is_refused_unless_allowed(scored, tmp_path, capsys):
    _, r = scored
    full = _write(tmp_path, "full.json", r["single"])
    sub = _write(tmp_path, "sub.json", r["subset"])
    code, _, err = _run(capsys, "check", sub, "--baseline", full)
    _one_line_error(code, err, "not comparable", "frames: result 4, baseline 6", "--allow-different-gt")
    code, out, err = _run(capsys, "check", sub, "--baseline", full, "--allow-different-gt", "--tolerance", "1")
    assert code == 0 and "no regression" in out
    assert "warning: compared although not comparable (v1.1): ground-truth frames: result 4, baseline 6" in err


def test_same_frame_count_other_tokens_is_refused(scored, tmp_path, capsys):
    _, r = scored
    other = copy.deepcopy(r["single"])
    other["ground_truth"]["tokens_sha256"] = "0" * 64
    code, _, err = _run(capsys, "check", _write(tmp_path, "o.json", other), "--baseline",
                        _write(tmp_path, "b.json", r["single"]))
    _one_line_error(code, err, "frame tokens differ")


@pytest.mark.parametrize("change, needle", [
    (lambda d: d["ground_truth"].update(point_interval=1), None),  # unknown (None) in the baseline: not refused
    (lambda d: d["ground_truth"].update(splits=["test"]), "split"),
    (lambda d: d["counts"].update(gt_lanes=d["counts"]["gt_lanes"] + 1), "gt lanes"),
    (lambda d: d["config"].update(edge_confidence_threshold=0.4), "edge_confidence_threshold"),
    (lambda d: d["config"].update(lane_thresholds_m=[1.0, 2.0]), "lane_thresholds_m"),
])
def test_identity_and_configuration_differences(scored, tmp_path, capsys, change, needle):
    _, r = scored
    other = copy.deepcopy(r["single"])
    change(other)
    code, out, err = _run(capsys, "check", _write(tmp_path, "o.json", other), "--baseline",
                          _write(tmp_path, "b.json", r["single"]))
    if needle is None:
        assert code == 0, err
    else:
        _one_line_error(code, err, "not comparable", needle)


def test_point_interval_difference_is_refused(scored, tmp_path, capsys):
    _, r = scored
    a, b = copy.deepcopy(r["single"]), copy.deepcopy(r["single"])
    a["ground_truth"]["point_interval"], b["ground_truth"]["point_interval"] = 1, 20
    code, _, err = _run(capsys, "check", _write(tmp_path, "a.json", a), "--baseline", _write(tmp_path, "b.json", b))
    _one_line_error(code, err, "point interval: result 1, baseline 20")


def test_other_tie_order_is_refused(scored, tmp_path, capsys):
    _, r = scored
    code, _, err = _run(capsys, "check", _write(tmp_path, "s.json", r["stable"]), "--baseline",
                        _write(tmp_path, "k.json", r["single"]))
    _one_line_error(code, err, "tie_order: result 'stable', baseline 'kit'")


def test_results_of_an_older_olv2bench_are_compared_with_a_warning(scored, tmp_path, capsys):
    _, r = scored
    old = {k: v for k, v in r["single"].items() if k != "ground_truth"}
    old_path = _write(tmp_path, "old.json", old)
    new_path = _write(tmp_path, "new.json", r["single"])
    code, out, err = _run(capsys, "check", new_path, "--baseline", old_path)
    assert code == 0 and "no regression" in out
    assert "old.json: records no ground-truth identity" in err and len(err.strip().splitlines()) == 1
    worse = dict(old, OLS=old["OLS"] - 0.1)
    code, out, _ = _run(capsys, "check", _write(tmp_path, "worse.json", worse), "--baseline", old_path)
    assert code == 1 and "OLS (v1.1) dropped" in out


def test_improvements_are_reported_without_failing(scored, tmp_path, capsys):
    _, r = scored
    better = copy.deepcopy(r["base"])
    better["v1.1"]["TOP_ll"] += 0.01
    better["v1.0"]["DET_l"] += 0.0005
    base = _write(tmp_path, "base.json", r["base"])
    path = _write(tmp_path, "better.json", better)
    code, out, err = _run(capsys, "check", path, "--baseline", base, "--tolerance", "0.001")
    assert code == 0, err
    lines = out.strip().splitlines()
    assert any("TOP_ll (v1.1) improved" in line and "+0.010000" in line and "refresh the baseline" in line
               for line in lines)
    assert not any("DET_l" in line for line in lines)  # within the tolerance
    assert lines[-1].startswith("no regression") and "1 improvement(s)" in lines[-1]
    code, out, _ = _run(capsys, "check", path, "--baseline", base, "--github")
    assert code == 0 and out.count("::notice title=olv2bench improvement::") == 2
    mixed = copy.deepcopy(better)
    mixed["v1.1"]["OLS"] -= 0.01
    code, out, _ = _run(capsys, "check", _write(tmp_path, "mixed.json", mixed), "--baseline", base)
    assert code == 1 and "OLS (v1.1) dropped" in out and "TOP_ll (v1.1) improved" in out


def test_regressions_still_fail(scored, tmp_path, capsys):
    _, r = scored
    worse = copy.deepcopy(r["base"])
    worse["v1.1"]["TOP_ll"] -= 0.01
    base = _write(tmp_path, "base.json", r["base"])
    code, out, _ = _run(capsys, "check", _write(tmp_path, "w.json", worse), "--baseline", base, "--github")
    assert code == 1 and out.startswith("::error title=olv2bench regression::TOP_ll (v1.1) dropped")


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-10 ** 20, 10 ** 20) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)


def _paths(value, prefix=()):
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, prefix + (k,))


@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_results_never_crash(scored, tmp_path, data):
    _, r = scored
    mutated = copy.deepcopy(r["base"])
    where = data.draw(st.sampled_from(list(_paths(mutated))))
    replacement = data.draw(_JSON)
    if where:
        node = mutated
        for k in where[:-1]:
            node = node[k]
        if data.draw(st.booleans()):
            node[where[-1]] = replacement
        else:
            del node[where[-1]]
    else:
        mutated = replacement
    path = tmp_path / "m.json"
    path.write_text(json.dumps(mutated))
    base = _write(tmp_path, "b.json", r["base"])
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["check", str(path), "--baseline", base])
        code2 = main(["check", base, "--baseline", str(path)])
    assert code in (0, 1, 2) and code2 in (0, 1, 2), err.getvalue()
    assert "internal error" not in err.getvalue()


# --- issue 21: check is a complete gate ------------------------------------------------------------------------


def test_f_score_is_checked_like_the_other_metrics(scored, tmp_path, capsys):
    _, r = scored
    assert isinstance(r["single"]["F_score"], float)
    base = _write(tmp_path, "base.json", r["single"])
    worse = _write(tmp_path, "worse.json", dict(r["single"], F_score=r["single"]["F_score"] - 0.2))
    code, out, _ = _run(capsys, "check", worse, "--baseline", base)
    assert code == 1 and "F_score (v1.1) dropped" in out
    code, out, _ = _run(capsys, "check", worse, "--baseline", base, "--metrics", "F_score", "OLS")
    assert code == 1 and "F_score (v1.1) dropped" in out
    code, out, _ = _run(capsys, "check", worse, "--baseline", base, "--tolerance", "F_score=0.3")
    assert code == 0 and "6 metric(s)" in out


@pytest.mark.parametrize("side", ["result", "baseline"])
def test_a_null_f_score_on_one_side_is_a_warning_naming_the_extra(scored, tmp_path, capsys, side):
    _, r = scored
    null = _write(tmp_path, "null.json", dict(r["single"], F_score=None, fscore_counts=None))
    full = _write(tmp_path, "full.json", r["single"])
    a, b = (null, full) if side == "result" else (full, null)
    code, out, err = _run(capsys, "check", a, "--baseline", b)
    assert code == 0 and "no regression (5 metric(s)" in out  # the F-score is not counted as checked
    assert "F_score (v1.1) not checked" in err and "olv2bench[fscore]" in err and len(err.strip().splitlines()) == 1
    code, out, err = _run(capsys, "check", null, "--baseline", null)  # neither has one: nothing to say
    assert code == 0 and err == "" and "no regression (5 metric(s)" in out
    # Asked for alone, an F-score one side lacks leaves nothing to check: exit 2, not a pass.
    code, out, err = _run(capsys, "check", a, "--baseline", b, "--metrics", "F_score")
    _one_line_error(code, err, "nothing to check", "F_score")
    code, out, err = _run(capsys, "check", null, "--baseline", null, "--metrics", "F_score")
    _one_line_error(code, err, "nothing to check", "olv2bench[fscore]")


def test_every_protocol_of_the_baseline_must_be_in_the_result(scored, tmp_path, capsys):
    _, r = scored
    base = _write(tmp_path, "base.json", r["base"])
    only = _write(tmp_path, "v11.json", r["single"])
    code, out, err = _run(capsys, "check", only, "--baseline", base)
    _one_line_error(code, err, "protocol v1.0", "--protocol")
    code, out, err = _run(capsys, "check", only, "--baseline", base, "--protocol", "v1.1")
    assert code == 0 and "protocol v1.1)" in out, err
    code, out, err = _run(capsys, "check", only, "--baseline", base, "--protocol", "v1.0")
    _one_line_error(code, err, "the result holds no protocol v1.0")
    code, out, err = _run(capsys, "check", base, "--baseline", only)  # more in the result: fine
    assert code == 0 and "protocol v1.1)" in out


def test_github_annotates_input_errors_too(scored, tmp_path, capsys):
    _, r = scored
    base = _write(tmp_path, "base.json", r["base"])
    only = _write(tmp_path, "v11.json", r["single"])
    code, out, err = _run(capsys, "check", only, "--baseline", base, "--github")
    assert code == 2 and out.startswith("::error title=olv2bench::") and "protocol v1.0" in out
    _one_line_error(code, err, "protocol v1.0")


@pytest.mark.parametrize("tols, needle", [
    (["0.002", "0.02"], "twice for all metrics"),
    (["OLS=0.002", "OLS=0.02"], "twice for OLS"),
])
def test_a_repeated_tolerance_is_refused(scored, tmp_path, capsys, tols, needle):
    _, r = scored
    base = _write(tmp_path, "base.json", r["single"])
    code, _, err = _run(capsys, "check", base, "--baseline", base, *[f"--tolerance={t}" for t in tols])
    _one_line_error(code, err, needle)


def test_a_metric_tolerance_wins_over_the_default_in_any_order(scored, tmp_path, capsys):
    _, r = scored
    base = _write(tmp_path, "base.json", r["single"])
    worse = _write(tmp_path, "worse.json", dict(r["single"], OLS=r["single"]["OLS"] - 0.01))
    for order in (["OLS=0.02", "0"], ["0", "OLS=0.02"]):
        code, out, _ = _run(capsys, "check", worse, "--baseline", base, *[f"--tolerance={t}" for t in order])
        assert code == 0, (order, out)


def _ls_result(capsys, tmp_path):
    from conftest import ROOT

    case = ROOT / "fixtures" / "lanesegment" / "public-ls-edge"
    assert main(["score", str(case / "pred.pkl"), str(case / "gt.pkl"), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_task_mismatch_names_both_tasks_and_lane_segment_results_are_checked(scored, tmp_path, capsys):
    _, r = scored
    ls = _ls_result(capsys, tmp_path)
    cl, lsp = _write(tmp_path, "cl.json", r["single"]), _write(tmp_path, "ls.json", ls)
    code, _, err = _run(capsys, "check", lsp, "--baseline", cl)
    _one_line_error(code, err, "lanesegment task", "centerline task")
    code, out, _ = _run(capsys, "check", lsp, "--baseline", lsp)
    assert code == 0 and "6 metric(s)" in out
    for m in ("DET_a", "OLUS"):
        worse = _write(tmp_path, f"w{m}.json", dict(ls, **{m: ls[m] - 0.05}))
        code, out, _ = _run(capsys, "check", worse, "--baseline", lsp)
        assert code == 1 and f"{m} (v1.1) dropped" in out
    code, _, err = _run(capsys, "check", cl, "--baseline", cl, "--metrics", "DET_a")
    _one_line_error(code, err, "DET_a", "not a metric of the centerline task")


def test_breakdown_parts_of_the_baseline_are_checked(tmp_path, capsys):
    from conftest import ROOT

    case = ROOT / "fixtures" / "lanesegment" / "public-ls-edge"
    assert main(["score", str(case / "pred.pkl"), str(case / "gt.pkl"), "--json", "--breakdown", "close-far"]) == 0
    parts = json.loads(capsys.readouterr().out)
    assert set(parts["breakdowns"]) == {"close", "far"}
    base = _write(tmp_path, "base.json", parts)
    code, out, err = _run(capsys, "check", base, "--baseline", base)
    assert code == 0 and "2 breakdown part(s)" in out, err
    plain = _write(tmp_path, "plain.json", {k: v for k, v in parts.items() if k not in ("breakdowns", "breakdown_config")})
    code, _, err = _run(capsys, "check", plain, "--baseline", base)
    _one_line_error(code, err, "breakdown part(s) close, far", "--breakdown")
    worse = copy.deepcopy(parts)
    worse["breakdowns"]["far"]["TOP_ll"] -= 0.05
    code, out, _ = _run(capsys, "check", _write(tmp_path, "w.json", worse), "--baseline", base)
    assert code == 1 and "TOP_ll (v1.1, breakdown part far) dropped" in out

"""The leaderboard of a lane-segment board: the manifest's task, OLUS columns, numbers equal to `score --json`,
one bootstrap path, and a cache keyed by the task."""

import dataclasses
import json
import pickle
import shutil
import subprocess
import warnings

import numpy as np
import pytest
from conftest import ROOT, case_paths
from helpers import run_cli

import olv2bench
from olv2bench.config import EvalConfig, Protocol, Task
from olv2bench.constants import task_metrics
from olv2bench.evaluator import OLV2BenchWarning, pair_frames
from olv2bench.leaderboard import render, store
from olv2bench.leaderboard.manifest import load_manifest
from olv2bench.leaderboard.run import cache_fields, run_leaderboard
from olv2bench.metrics.evidence import FrameEvidence
from olv2bench.metrics.lanesegment_eval import lanesegment_evidence

CASE = ROOT / "fixtures" / "lanesegment" / "public-ls-edge"  # 10 frames: the board scores in well under a second
LS_METRICS = task_metrics(Task.LANESEGMENT)
ENTRIES = ("kit", "inverted", "shifted")
_RENDER_PNG = render.render_png


def _variant(pred, name):
    """The case's submission as it is, with every confidence inverted, or with every segment moved 0.8 m in x."""
    out = pickle.loads(pickle.dumps(pred))
    for frame in out["results"].values():
        p = frame["predictions"]
        for seg in p["lane_segment"]:
            if name == "inverted":
                seg["confidence"] = 1.0 - seg["confidence"]
            elif name == "shifted":
                for key in ("centerline", "left_laneline", "right_laneline"):
                    seg[key] = seg[key] + np.array([0.8, 0.0, 0.0], dtype=seg[key].dtype)
        if name == "inverted":
            for te in p["traffic_element"]:
                te["confidence"] = 1.0 - te["confidence"]
    return out


def _write_board(root, **extra):
    shutil.copy(CASE / "gt.pkl", root / "gt.pkl")
    (root / "subs").mkdir()
    with open(CASE / "pred.pkl", "rb") as fh:  # a fixture of this repository, not foreign input
        pred = pickle.load(fh)
    for name in ENTRIES:
        with open(root / "subs" / f"{name}.pkl", "wb") as fh:
            pickle.dump(_variant(pred, name), fh)
    exp = json.loads((CASE / "expected.json").read_text())["v1.1"]
    manifest = {
        "title": "lane-segment board", "task": "lanesegment", "ground_truth": "gt.pkl", "baseline": "kit",
        "bootstrap": {"resamples": 40, "seed": 0},
        "entries": [{"name": n, "predictions": f"subs/{n}.pkl"} for n in ENTRIES],
        "published": {"source": "the case", "protocol": "v1.1", "baseline": "printed",
                      "rows": [dict({m: round(exp[m], 4) for m in LS_METRICS}, name="printed"),
                               dict({m: round(exp[m], 4) for m in LS_METRICS}, name="misprinted", OLUS=0.7)]},
    }
    manifest.update(extra)
    (root / "manifest.json").write_text(json.dumps(manifest))


@pytest.fixture(scope="module", autouse=True)
def no_png():
    """Boards here skip the chart (drawing it costs half a second a run); :func:`test_png` draws one."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(render, "render_png", lambda report: None)
        yield


@pytest.fixture(scope="module")
def board(tmp_path_factory, no_png):
    root = tmp_path_factory.mktemp("lsboard")
    _write_board(root)
    res = run_cli("leaderboard", root)
    assert res.returncode == 0, res.stderr
    return root


def _report(root):
    return json.loads((root / "leaderboard.json").read_text())


def test_board_numbers_equal_score_json_under_both_protocols(board):
    report = _report(board)
    assert report["task"] == "lanesegment" and report["metrics"] == list(LS_METRICS) and not report["breakdowns"]
    by = {e["name"]: e for e in report["entries"]}
    olus = set()
    for name in ENTRIES:
        res = run_cli("score", board / "subs" / f"{name}.pkl", board / "gt.pkl", "--protocol", "both", "--json")
        assert res.returncode == 0, res.stderr
        want = json.loads(res.stdout)
        for p in ("v1.0", "v1.1"):
            got = by[name]["results"][p]
            assert got["metrics"] == {m: want[p][m] for m in LS_METRICS}, (name, p)  # exact, not approximate
            for key in ("lane_ap", "area_ap", "attribute_ap", "counts", "ties"):
                assert got[key] == want[p][key], (name, p, key)
            assert by[name]["breakdown"][p] == {}
            olus.add(got["metrics"]["OLUS"])
    assert len(olus) == 6  # three entries that differ, under two protocols that differ


def test_bootstrap_and_deltas_use_the_lane_segment_metrics(board):
    by = {e["name"]: e for e in _report(board)["entries"]}
    for p in ("v1.0", "v1.1"):
        kit, inv = by["kit"]["results"][p], by["inverted"]["results"][p]
        assert set(kit["ci"]) == set(LS_METRICS) == set(inv["delta"])
        for m in LS_METRICS:
            lo, hi = kit["ci"][m]
            assert 0 <= lo <= hi <= 1 and np.isfinite([lo, hi]).all(), (p, m)
        # segments moved 0.8 m miss the 1 m threshold: detection falls, and the paired interval says so
        shifted = by["shifted"]["results"][p]["delta"]
        assert shifted["DET_l"]["abs"] < 0 and shifted["DET_l"]["ci"][1] < 0 and shifted["DET_l"]["significant"]
        assert inv["delta"]["OLUS"]["abs"] == inv["metrics"]["OLUS"] - kit["metrics"]["OLUS"]
        assert not by["kit"]["results"][p].get("delta")  # the baseline


def test_outputs_show_the_six_metrics_and_rank_by_olus(board):
    md = (board / "LEADERBOARD.md").read_text()
    assert "| DET_l | DET_a | DET_t | TOP_ll | TOP_lt | OLUS |" in md and "| OLS |" not in md
    assert "Breakdowns" not in md and "pedestrian\\_crossing@0.5m" in md and "OLUS check" in md
    csv_head = (board / "leaderboard.csv").read_text().splitlines()[0].split(",")
    assert {"DET_a", "OLUS", "OLUS_ci_lo", "olus_consistent"} <= set(csv_head) and "OLS" not in csv_head
    tex = (board / "leaderboard.tex").read_text()
    assert "DET$_a$" in tex and "OLUS" in tex and "OLS " not in tex
    assert "dOLUS" in (board / "leaderboard.html").read_text()
    pub = {r["name"]: r for r in _report(board)["published"]["rows"]}
    assert pub["printed"]["score_check"]["consistent"] and not pub["misprinted"]["score_check"]["consistent"]
    assert "INCONSISTENT (five metrics give" in md


def test_second_run_comes_from_the_cache_unchanged(board, tmp_path):
    root = tmp_path / "b"
    shutil.copytree(board, root)
    before = {n: (root / n).read_bytes() for n in ("LEADERBOARD.md", "leaderboard.json", "leaderboard.csv")}
    scored = []
    summary = run_leaderboard(root, log=scored.append)
    assert scored == [] and "0 scored now, 3 from cache" in summary
    for name, data in before.items():
        assert (root / name).read_bytes() == data, name
    keys = [json.loads(p.read_text())["key"] for p in (root / ".cache").glob("*.json")]
    assert len(keys) == 3 and all(k["task"] == "lanesegment" for k in keys)


def test_cache_key_names_the_task(board):
    manifest = load_manifest(board)
    assert manifest.task is Task.LANESEGMENT
    ls = cache_fields(manifest, "p", "g")
    cl = cache_fields(dataclasses.replace(manifest, task=Task.CENTERLINE), "p", "g")
    assert ls["task"] == "lanesegment" and cl["task"] == "centerline"
    assert store.cache_key(ls) != store.cache_key(cl)


def _evidence():
    gt, pred = str(CASE / "gt.pkl"), str(CASE / "pred.pkl")
    pairs = list(pair_frames(olv2bench.open_ground_truth(gt), olv2bench.open_predictions(pred)))
    return lanesegment_evidence(pairs, EvalConfig(), (Protocol.V1_0, Protocol.V1_1))


def test_lane_segment_evidence_round_trips_through_the_cache():
    evidence = _evidence()
    back = store.evidence_from_bytes(store.evidence_bytes(evidence))
    assert len(back) == len(evidence)
    for a, b in zip(evidence, back):
        assert type(a) is type(b)
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if isinstance(x, dict):
                assert list(x) == list(y)
                for k in x:
                    assert np.array_equal(x[k], y[k]) if isinstance(x[k], np.ndarray) else x[k] == y[k], f.name
            elif isinstance(x, np.ndarray):
                assert x.dtype == y.dtype and np.array_equal(x, y), f.name
            else:
                assert x == y, f.name


def test_a_centerline_entry_is_never_served_to_a_lane_segment_board(board, tmp_path):
    """Even one written under the board's own key, checksums and all: its evidence is of the other task."""
    root = tmp_path / "b"
    shutil.copytree(board, root)
    manifest = load_manifest(root)
    ls_ev = _evidence()
    as_centerline = [FrameEvidence(token=e.token, n_gt_lanes=e.n_gt_lanes, n_gt_te=e.n_gt_te, lane_conf=e.lane_conf,
                                   lane_tp=e.lane_tp[Protocol.V1_1], lane_match=e.lane_match[Protocol.V1_1],
                                   te_conf=e.te_conf, te_attr=e.te_attr, te_tp=e.te_tp, te_match=e.te_match,
                                   te_tp_attr=e.te_tp_attr, gt_attr_counts=e.gt_attr_counts, top=e.top)
                     for e in ls_ev]
    from olv2bench.leaderboard.run import _file_digest

    fields = cache_fields(manifest, _file_digest(manifest.entries[0].predictions, manifest.folder),
                          _file_digest(manifest.ground_truth, manifest.folder))
    key = store.cache_key(fields)
    record = json.loads((root / ".cache" / f"{key}.json").read_text())
    store.write_entry(str(root / ".cache"), fields, as_centerline, record["payload"])
    with pytest.raises(store.CacheError, match="evidence of the centerline task"):
        store.read_entry(str(root / ".cache"), fields, [e.token for e in ls_ev])
    scored = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run_leaderboard(root, log=scored.append)
    assert scored == ["scoring 'kit'"]
    assert any("centerline task; scoring it again" in str(w.message) for w in caught
               if issubclass(w.category, OLV2BenchWarning))
    assert _report(root)["entries"][0]["results"] == _report(board)["entries"][0]["results"]


def _edit(root, **change):
    m = json.loads((root / "manifest.json").read_text())
    m.update(change)
    (root / "manifest.json").write_text(json.dumps(m))


def test_png(board):
    pytest.importorskip("matplotlib")
    png = _RENDER_PNG(_report(board))
    assert png is not None and png[:8] == b"\x89PNG\r\n\x1a\n"


def test_task_mismatch_is_exit_2_naming_the_file(tmp_path):
    _write_board(tmp_path, bootstrap={"resamples": 0}, published={})
    _edit(tmp_path, task="centerline")  # a centerline manifest over lane-segment files
    res = run_cli("leaderboard", tmp_path)
    assert res.returncode == 2 and "gt.pkl" in res.stderr and "lanesegment task" in res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    _edit(tmp_path, task="lanesegment")
    cl_pred, _ = case_paths("public-edge-f2")
    shutil.copy(cl_pred, tmp_path / "subs" / "shifted.pkl")  # a centerline submission on a lane-segment board
    res = run_cli("leaderboard", tmp_path)
    assert res.returncode == 2 and "shifted.pkl" in res.stderr and "centerline task" in res.stderr
    assert "manifest's task is lanesegment" in res.stderr


@pytest.mark.parametrize("change, field", [({"task": "lanes"}, "task"), ({"task": 1}, "task"),
                                           ({"point_interval": 5}, "point_interval")])
def test_bad_task_values_are_exit_2(tmp_path, change, field):
    _write_board(tmp_path, bootstrap={"resamples": 0})
    _edit(tmp_path, **change)
    res = run_cli("leaderboard", tmp_path)
    assert res.returncode == 2 and field in res.stderr and "Traceback" not in res.stderr


def test_one_protocol_board(tmp_path):
    _write_board(tmp_path, protocols=["v1.0"], bootstrap={"resamples": 0})
    assert run_cli("leaderboard", tmp_path).returncode == 0
    report = _report(tmp_path)
    assert report["protocols"] == ["v1.0"]
    want = json.loads(run_cli("score", tmp_path / "subs" / "kit.pkl", tmp_path / "gt.pkl", "--protocol", "v1.0",
                              "--json").stdout)
    assert report["entries"][0]["results"]["v1.0"]["metrics"] == {m: want[m] for m in LS_METRICS}


def test_json_tree_ground_truth(tmp_path):
    """A lane-segment JSON tree (``-ls.json`` files) as the board's ground truth: the manifest's task reads it."""
    from olv2bench.io.lanesegment_tree import write_lanesegment_tree

    _write_board(tmp_path, bootstrap={"resamples": 0}, published={}, ground_truth="tree")
    write_lanesegment_tree(olv2bench.open_ground_truth(str(tmp_path / "gt.pkl")), tmp_path / "tree")
    res = run_cli("leaderboard", tmp_path)
    assert res.returncode == 0, res.stderr
    want = json.loads(run_cli("score", tmp_path / "subs" / "kit.pkl", tmp_path / "tree", "--protocol", "both",
                              "--json").stdout)
    got = _report(tmp_path)["entries"][0]["results"]
    for p in ("v1.0", "v1.1"):
        assert got[p]["metrics"] == {m: want[p][m] for m in LS_METRICS}


def test_the_documented_manifest_scores(tmp_path):
    """docs/lanesegment.md's example manifest, with a pickle and a Parquet submission, runs as written."""
    pytest.importorskip("pyarrow")
    text = (ROOT / "docs" / "lanesegment.md").read_text()
    block = text.split("## A lane-segment leaderboard", 1)[1].split("```json", 1)[1].split("```", 1)[0]
    _write_board(tmp_path)
    (tmp_path / "manifest.json").write_text(block)
    olv2bench.write_predictions(olv2bench.open_predictions(str(tmp_path / "subs" / "shifted.pkl")),
                                str(tmp_path / "subs" / "ours.parquet"))
    res = run_cli("leaderboard", tmp_path, "--bootstrap", "20")
    assert res.returncode == 0, res.stderr
    report = _report(tmp_path)
    assert report["task"] == "lanesegment" and report["published"]["rows"][0]["score_check"]["consistent"]
    by = {e["name"]: e["results"]["v1.1"]["metrics"] for e in report["entries"]}
    want = json.loads(run_cli("score", tmp_path / "subs" / "shifted.pkl", tmp_path / "gt.pkl", "--json").stdout)
    assert by["ours"] == {m: want[m] for m in LS_METRICS}  # the Parquet copy scores as the pickle


def test_six_metric_tables_fit_the_column(board, tmp_path):
    """The narrow LaTeX tables of a lane-segment board fit ``\\columnwidth`` (the published ones all in bold)."""
    if shutil.which("pdflatex") is None:
        pytest.skip("no pdflatex")
    shutil.copy(board / "leaderboard.tex", tmp_path / "t.tex")
    (tmp_path / "doc.tex").write_text("\\documentclass[twocolumn]{article}\\usepackage{booktabs}\\begin{document}"
                                      "\\input{t.tex}\\end{document}\n")
    res = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", "-no-shell-escape", "doc.tex"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    log = (tmp_path / "doc.log").read_text(errors="replace")
    assert res.returncode == 0, log[-2000:]
    assert "Overfull" not in log
    assert (board / "leaderboard.tex").read_text().count("\\footnotesize") == 3


def test_a_manifest_without_a_task_is_a_centerline_board():
    """The shipped manifest predates the key: it reads as centerline, and its committed report says so."""
    assert "task" not in json.loads((ROOT / "leaderboard" / "manifest.json").read_text())
    assert load_manifest(ROOT / "leaderboard").task is Task.CENTERLINE
    report = json.loads((ROOT / "leaderboard" / "leaderboard.json").read_text())
    assert report["task"] == "centerline" and report["metrics"][-1] == "OLS" and report["breakdowns"]


# ------------------------------------------------------------------ breakdowns

BD_ARGS = ("--breakdown", "close-far,intersection,segment", "--protocol", "both", "--json")


def _flag_and_split(frames, gt):
    """Frames 5 and on moved to a second scene segment; in the GT, every third segment an intersection."""
    out = {}
    for i, (token, frame) in enumerate(frames.items()):
        if gt:
            for j, seg in enumerate(frame["annotation"]["lane_segment"]):
                seg["is_intersection_or_connector"] = j % 3 == 0
        out[(token[0], "00012000", token[2]) if i >= 5 else token] = frame
    return out


def _write_bd_board(root, **extra):
    """The board of :func:`_write_board` over two scenes with intersection flags, breakdowns declared."""
    _write_board(root, breakdowns=True, **extra)
    with open(root / "gt.pkl", "rb") as fh:
        gt = pickle.load(fh)
    with open(root / "gt.pkl", "wb") as fh:
        pickle.dump(_flag_and_split(gt, gt=True), fh)
    for name in ENTRIES:
        path = root / "subs" / f"{name}.pkl"
        with open(path, "rb") as fh:
            pred = pickle.load(fh)
        pred["results"] = _flag_and_split(pred["results"], gt=False)
        with open(path, "wb") as fh:
            pickle.dump(pred, fh)


@pytest.fixture(scope="module")
def bd_board(tmp_path_factory, no_png):
    root = tmp_path_factory.mktemp("lsbdboard")
    _write_bd_board(root)
    res = run_cli("leaderboard", root)
    assert res.returncode == 0, res.stderr
    return root


def test_breakdowns_equal_score_breakdown_json_under_both_protocols(bd_board):
    report = _report(bd_board)
    assert report["breakdowns"] is True
    by = {e["name"]: e for e in report["entries"]}
    seen = set()
    for name in ENTRIES:
        res = run_cli("score", bd_board / "subs" / f"{name}.pkl", bd_board / "gt.pkl", *BD_ARGS)
        assert res.returncode == 0, res.stderr
        want = json.loads(res.stdout)
        for p in ("v1.0", "v1.1"):
            got, exp = by[name]["breakdown"][p], want[p]["breakdowns"]
            assert list(got) == list(exp) == ["close", "far", "intersection", "non_intersection",
                                              "00011000", "00012000"], (name, p)
            for part, row in got.items():
                assert {m: row[m] for m in LS_METRICS} == {m: exp[part][m] for m in LS_METRICS}, (name, p, part)
                assert row["gt_lane_segments"] == exp[part]["counts"]["gt_lane_segments"]
                assert row["gt_areas"] == exp[part]["counts"]["gt_areas"] and row["kind"] == exp[part]["kind"]
                seen.add(row["OLUS"])
            # the whole entry's numbers are those of `score --json` without breakdowns too
            assert by[name]["results"][p]["metrics"] == {m: want[p][m] for m in LS_METRICS}
            total = by[name]["results"][p]["counts"]["gt_lane_segments"]
            for pair in (("close", "far"), ("intersection", "non_intersection"), ("00011000", "00012000")):
                assert sum(got[k]["gt_lane_segments"] for k in pair) == total and all(
                    got[k]["gt_lane_segments"] for k in pair), (name, p, pair)
    assert len(seen) > 12  # parts, entries and protocols that differ


def test_breakdown_tables_speak_of_segments_with_the_six_metrics(bd_board):
    md = (bd_board / "LEADERBOARD.md").read_text()
    assert md.count("### Breakdowns, protocol") == 2
    assert "| Entry | part | GT lane segments | GT areas | DET_l | DET_a | DET_t | TOP_ll | TOP_lt | OLUS |" in md
    assert "every centerline point \\|x\\| at most 25 m) and far lane segments" in md
    assert "nearest GT segment" in md and "nearest GT lane" not in md and "GT lanes |" not in md
    kit = _report(bd_board)["entries"][0]["breakdown"]["v1.1"]["intersection"]
    row = (f"| kit | intersection | {kit['gt_lane_segments']} | {kit['gt_areas']} | "
           + " | ".join(f"{kit[m]:.4f}" for m in LS_METRICS) + " |")
    assert row in md


def test_breakdowns_come_back_from_the_cache_unchanged(bd_board, tmp_path):
    root = tmp_path / "b"
    shutil.copytree(bd_board, root)
    before = {n: (root / n).read_bytes() for n in ("LEADERBOARD.md", "leaderboard.json", "leaderboard.csv")}
    scored = []
    assert "0 scored now, 3 from cache" in run_leaderboard(root, log=scored.append) and scored == []
    for name, data in before.items():
        assert (root / name).read_bytes() == data, name
    keys = [json.loads(p.read_text())["key"] for p in (root / ".cache").glob("*.json")]
    assert len(keys) == 3 and all(k["task"] == "lanesegment" and k["breakdowns"] for k in keys)
    # Without breakdowns the key differs: every entry is scored again, and the board has no table.
    _edit(root, breakdowns=False)
    scored = []
    run_leaderboard(root, log=scored.append)
    assert len(scored) == 3 and "Breakdowns" not in (root / "LEADERBOARD.md").read_text()
    report = _report(root)
    assert not report["breakdowns"] and all(e["breakdown"] == {"v1.0": {}, "v1.1": {}} for e in report["entries"])
    assert [e["results"] for e in report["entries"]] == [e["results"] for e in _report(bd_board)["entries"]]


@pytest.mark.parametrize("damage", ["drop a count", "count as text", "extra key", "no far part"])
def test_a_bad_breakdown_record_in_the_cache_is_scored_again(bd_board, tmp_path, damage):
    """A consistent entry (checksums and all) whose breakdown record is not what the board writes: rescored."""
    root = tmp_path / "b"
    shutil.copytree(bd_board, root)
    manifest = load_manifest(root)
    from olv2bench.leaderboard.run import _file_digest

    fields = cache_fields(manifest, _file_digest(manifest.entries[0].predictions, manifest.folder),
                          _file_digest(manifest.ground_truth, manifest.folder))
    record = json.loads((root / ".cache" / f"{store.cache_key(fields)}.json").read_text())
    payload = record["payload"]
    rows = payload["breakdown"]["v1.1"]
    if damage == "drop a count":
        del rows["close"]["gt_areas"]
    elif damage == "count as text":
        rows["intersection"]["gt_lane_segments"] = "3"
    elif damage == "extra key":
        rows["far"]["gt_lanes"] = 3
    else:
        del rows["far"]
    evidence = store.evidence_from_bytes((root / ".cache" / f"{store.cache_key(fields)}.npz").read_bytes())
    store.write_entry(str(root / ".cache"), fields, evidence, payload)
    scored = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run_leaderboard(root, log=scored.append)
    assert scored == ["scoring 'kit'"]
    assert any("scoring it again" in str(w.message) for w in caught if issubclass(w.category, OLV2BenchWarning))
    assert _report(root)["entries"] == _report(bd_board)["entries"]


def test_one_protocol_breakdown_board(tmp_path):
    _write_bd_board(tmp_path, protocols=["v1.0"], bootstrap={"resamples": 0}, published={})
    assert run_cli("leaderboard", tmp_path).returncode == 0
    got = _report(tmp_path)["entries"][1]["breakdown"]
    want = json.loads(run_cli("score", tmp_path / "subs" / "inverted.pkl", tmp_path / "gt.pkl",
                              *BD_ARGS[:2], "--protocol", "v1.0", "--json").stdout)["breakdowns"]
    assert list(got) == ["v1.0"] and list(got["v1.0"]) == list(want)
    for part, row in got["v1.0"].items():
        assert {m: row[m] for m in LS_METRICS} == {m: want[part][m] for m in LS_METRICS}, part


def test_breakdowns_without_ground_truth_flags_skip_intersection(tmp_path):
    """GT segments without ``is_intersection_or_connector``: close/far and segments, no intersection split."""
    _write_bd_board(tmp_path, bootstrap={"resamples": 0}, published={})
    with open(tmp_path / "gt.pkl", "rb") as fh:
        gt = pickle.load(fh)
    for frame in gt.values():
        for seg in frame["annotation"]["lane_segment"]:
            del seg["is_intersection_or_connector"]
    with open(tmp_path / "gt.pkl", "wb") as fh:
        pickle.dump(gt, fh)
    res = run_cli("leaderboard", tmp_path)
    assert res.returncode == 0, res.stderr
    parts = _report(tmp_path)["entries"][0]["breakdown"]["v1.1"]
    assert list(parts) == ["close", "far", "00011000", "00012000"]


@pytest.mark.parametrize("value", ["yes", 1, [True]])
def test_a_bad_breakdowns_value_is_exit_2(tmp_path, value):
    _write_board(tmp_path, bootstrap={"resamples": 0}, breakdowns=value)
    res = run_cli("leaderboard", tmp_path)
    assert res.returncode == 2 and "breakdowns" in res.stderr and "expected bool" in res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_a_submission_of_another_task_is_refused_before_any_is_scored(tmp_path, monkeypatch):
    """The first entry of another task is refused before the others are scored (nothing is cached), on a quick
    reading of each file that the refused one's whole reading confirms."""
    import olv2bench.leaderboard.run as run

    _write_board(tmp_path, bootstrap={"resamples": 0}, published={})
    cl_pred, _ = case_paths("public-edge-f2")
    shutil.copy(cl_pred, tmp_path / "subs" / "shifted.pkl")  # the last entry: kit and inverted come first
    scored, real = [], run.evidence_for_pairs
    monkeypatch.setattr(run, "evidence_for_pairs", lambda *a, **k: scored.append(a) or real(*a, **k))
    res = run_cli("leaderboard", tmp_path)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "shifted.pkl" in res.stderr and "centerline task" in res.stderr and "task is lanesegment" in res.stderr
    assert scored == [] and not any((tmp_path / ".cache").glob("*"))


def test_an_empty_submission_is_an_entry_of_missing_frames(tmp_path):
    """A submission without frames is of no task: on a lane-segment board it is not refused as centerline but
    scored as frames without a prediction, which the board refuses, naming the file, as score does."""
    _write_board(tmp_path, bootstrap={"resamples": 0}, published={})
    with open(CASE / "pred.pkl", "rb") as fh:  # a fixture of this repository, not foreign input
        sub = pickle.load(fh)
    with open(tmp_path / "subs" / "shifted.pkl", "wb") as fh:
        pickle.dump(dict(sub, results={}), fh)
    res = run_cli("leaderboard", tmp_path)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "shifted.pkl" in res.stderr and "have no prediction" in res.stderr and "task" not in res.stderr

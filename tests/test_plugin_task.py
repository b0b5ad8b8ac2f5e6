"""A toy third task added as docs/architecture.md ("Adding a task") says, scored by every engine path.

The task is tests/plugin_points.py (one module: frame type, builders,
evidence, aggregate, spec, readers); registered in-process by importing it,
and for the command line through an entry point (``olv2bench.tasks``) of a
distribution the test writes. Its numbers are checked against values worked
out by hand (the module docstring gives the rule):

* frame 1 (segment s1), GT (0,0), (10,0); predicted (0.5,0) @0.9 TP, (20,0) @0.8 FP, (10,0.2) @0.4 TP;
* frame 2 (segment s1), GT (0,0); predicted (0,3) @0.7 FP, (0,0.9) @0.6 TP;
* frame 3 (segment s2), GT (5,5); nothing predicted.

Ranked: TP FP FP TP TP over 4 GT points: AP = (1/1 + 2/4 + 3/5) / 4 = 0.525;
segment s1 alone (3 GT points): 2.1 / 3 = 0.7; s2: 0.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import warnings

import pytest

import olv2bench
from olv2bench import Evaluator, evaluate
from olv2bench.table import format_breakdowns
from olv2bench.tasks import TASKS, task_spec

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import plugin_points  # noqa: E402  (registers the task)
from helpers import run_cli  # noqa: E402

TOKENS = [("train", "s1", "1"), ("train", "s1", "2"), ("train", "s2", "3")]
GT = [{"points": [[0, 0], [10, 0]]}, {"points": [[0, 0]]}, {"points": [[5, 5]]}]
PRED = [{"points": [[0.5, 0], [20, 0], [10, 0.2]], "confidence": [0.9, 0.8, 0.4]},
        {"points": [[0, 3], [0, 0.9]], "confidence": [0.7, 0.6]},
        {"points": [], "confidence": []}]
AP = (1 / 1 + 2 / 4 + 3 / 5) / 4


def _gt_dict():
    return {t: {"annotation": g} for t, g in zip(TOKENS, GT)}


def _pred_dict(n=3):
    return {"method": "toy", "results": {t: {"predictions": p} for t, p in list(zip(TOKENS, PRED))[:n]}}


def test_registered():
    assert "points" in TASKS and task_spec("points") is plugin_points.SPEC
    assert task_spec("points").metrics == ("DET_p", "PS")


def test_evaluate_reads_the_task_off_the_frames():
    r = evaluate(_gt_dict(), _pred_dict())
    assert r.task == "points"
    assert r["DET_p"] == pytest.approx(AP, abs=1e-12) and r["PS"] == r["DET_p"]
    assert dict(r) == {"DET_p": r["DET_p"], "PS": r["PS"]}
    assert r.counts == {"frames": 3, "gt_points": 4, "pred_points": 5}
    d = r.to_dict()
    assert d["task"] == "points" and d["PS"] == pytest.approx(AP) and "F_score" not in d
    assert "PS = DET_p" in str(r) and "points 4 GT / 5 predicted" in str(r)
    with pytest.raises(KeyError, match="DET_p, PS"):
        r["OLS"]


def test_missing_frame_scored_empty_and_segment_breakdown():
    with pytest.warns(olv2bench.OLV2BenchWarning, match="no prediction"):
        r = evaluate(_gt_dict(), _pred_dict(2), allow_missing_frames=True, breakdowns="segment", task="points")
    assert r["PS"] == pytest.approx(AP)
    assert r.breakdowns["s1"]["DET_p"] == pytest.approx(2.1 / 3) and r.breakdowns["s2"]["DET_p"] == 0.0
    assert "GT/pred points" in format_breakdowns([r])
    with pytest.raises(ValueError, match="no close-far breakdown"):
        evaluate(_gt_dict(), _pred_dict(), breakdowns="close-far")


def test_evaluator_update_merge_compute():
    whole = Evaluator(task="points")
    a, b = Evaluator(task="points"), Evaluator(task="points")
    for i, (t, g, p) in enumerate(zip(TOKENS, GT, PRED)):
        whole.update(t, g, p)
        (a if i == 0 else b).update(t, {"annotation": g}, {"predictions": p})
    assert whole.task == "points" and whole.compute()["PS"] == pytest.approx(AP)
    assert a.merge(b).compute(order=TOKENS)["PS"] == pytest.approx(AP)
    rows = whole.compute().per_frame
    assert [(r.gt_points, r.pred_points, r.point_tp) for r in rows] == [(2, 3, 2), (1, 2, 1), (1, 0, 0)]
    with pytest.raises(ValueError, match="cannot merge"):
        Evaluator().merge(whole)
    with pytest.raises(ValueError, match="cannot be saved"):
        whole.to_bytes()


def test_other_tasks_frames_refused():
    with pytest.raises(olv2bench.InputError, match="of the points task"):
        evaluate(_gt_dict(), _pred_dict(), task="centerline")


def _write(path, kind, frames):
    """A file of the points task's own format (tests/plugin_points.py)."""
    doc = {"olv2bench_points": kind, "method": "toy",
           "frames": [dict(f, token=list(t)) for t, f in zip(TOKENS, frames)]}
    with open(path, "w") as fh:
        json.dump(doc, fh)


def test_score_command_with_per_frame(tmp_path):
    """``olv2bench score`` in a fresh process: the task comes from an installed distribution's entry point."""
    dist = tmp_path / "points_task-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: points-task\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[olv2bench.tasks]\npoints = plugin_points:SPEC\n")
    gt, pred, table = tmp_path / "gt.json", tmp_path / "pred.json", tmp_path / "frames.csv"
    _write(gt, "ground_truth", GT)
    _write(pred, "predictions", PRED)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), HERE, os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "olv2bench", "score", str(pred), str(gt), "--json", "--protocol", "both",
           "--per-frame", str(table), "--task", "points"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0 and "could not be loaded" not in out.stderr, out.stderr  # the entry point loads
    payload = json.loads(out.stdout)
    assert set(payload) == {"v1.0", "v1.1"}
    assert all(p["task"] == "points" and p["PS"] == pytest.approx(AP) for p in payload.values())
    with open(table, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["segment_id"], r["gt_points"], r["pred_points"], r["point_tp"]) for r in rows] == [
        ("s1", "2", "3", "2"), ("s1", "1", "2", "1"), ("s2", "1", "0", "0")]
    # In this process (the task registered by the import above): the table, the task read off the files,
    # refusals in one line, check reading the result back, report refusing the task.
    out = run_cli("score", pred, gt)
    assert out.returncode == 0, out.stderr
    assert "0.5250" in out.stdout and "PS = DET_p" in out.stdout
    out = run_cli("score", pred, gt, "--task", "nosuch")
    assert out.returncode == 2 and "nosuch" in out.stderr and "points" in out.stderr
    out = run_cli("score", pred, gt, "--breakdown", "close-far")
    assert out.returncode == 2 and "no close-far breakdown" in out.stderr
    result = tmp_path / "r.json"
    result.write_text(json.dumps(payload["v1.1"]))
    assert run_cli("check", result, "--baseline", result).returncode == 0
    out = run_cli("report", pred, gt, "--out", tmp_path / "r.html")
    assert out.returncode == 2 and "points task" in out.stderr and "internal error" not in out.stderr
    out = run_cli("convert", pred, tmp_path / "pred.parquet")
    assert out.returncode == 2 and "a registered task's own file format is not converted" in out.stderr


def test_registry_refuses_clashes_and_incomplete_specs():
    import dataclasses

    from olv2bench.tasks import TaskSpec, register_task, unregister_task

    with pytest.raises(ValueError, match="already registered"):
        register_task(plugin_points.SPEC)
    with pytest.raises(ValueError, match="frame key 'points' is task 'points'"):
        register_task(dataclasses.replace(plugin_points.SPEC, task="points2"))
    with pytest.raises(ValueError, match="needs evidence_fn"):
        dataclasses.replace(plugin_points.SPEC, task="points3", evidence_fn=None)
    with pytest.raises(TypeError):
        register_task(object())
    for name in ("", "two\nlines", "x" * 41, "-dash", "a b", "évian"):  # shown in messages, tables and --task
        with pytest.raises(ValueError, match="a task's name is a letter"):
            register_task(dataclasses.replace(plugin_points.SPEC, task=name, frame_key="points5"))
    with pytest.raises(ValueError, match="built-in"):
        unregister_task("centerline")
    other = register_task(dataclasses.replace(plugin_points.SPEC, task="points4", frame_key="points4"))
    try:
        assert task_spec("points4") is other and isinstance(other, TaskSpec)
    finally:
        unregister_task("points4")
    assert evaluate(_gt_dict(), _pred_dict()).task == "points"  # its frame class's range rule stays the points task's
    with pytest.raises(ValueError, match="task must be one of"):
        task_spec("points4")


def test_a_broken_plugin_is_a_warning(monkeypatch):
    from olv2bench.frames import tasks as registry

    class Point:
        name, value = "broken", "nowhere:SPEC"

        def load(self):
            raise ImportError("no module named nowhere")

    class Found(dict):
        def select(self, group):
            return [Point()] if group == registry.ENTRY_POINT_GROUP else []

    import importlib.metadata

    monkeypatch.setattr(importlib.metadata, "entry_points", lambda: Found())
    monkeypatch.setattr(registry, "_PLUGINS_LOADED", [False])
    with pytest.warns(olv2bench.OLV2BenchWarning, match="'broken'.*could not be loaded"):
        registry.load_plugins()
    assert "broken" not in TASKS


def _plugins(monkeypatch, *loaded, names=None):
    """``load_plugins`` over entry points whose ``load()`` gives (or, for an exception, raises) each of ``loaded``."""
    from olv2bench.frames import tasks as registry

    class Point:
        def __init__(self, name, obj):
            self.name, self.value, self.obj = name, "somewhere:SPEC", obj

        def load(self):
            if isinstance(self.obj, BaseException):
                raise self.obj
            return self.obj

    points = [Point(n, o) for n, o in zip(names or [f"p{i}" for i in range(len(loaded))], loaded)]

    class Found(dict):
        def select(self, group):
            return points if group == registry.ENTRY_POINT_GROUP else []

    import importlib.metadata

    monkeypatch.setattr(importlib.metadata, "entry_points", lambda: Found())
    monkeypatch.setattr(registry, "_PLUGINS_LOADED", [False])
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        registry.load_plugins()
    return [str(w.message) for w in seen if issubclass(w.category, olv2bench.OLV2BenchWarning)]


def test_plugins_that_are_no_task_or_clash_are_warned_about_and_left_out(monkeypatch):
    import dataclasses

    from olv2bench.frames.tasks import FRAME_SPECS, FrameSpec
    from olv2bench.tasks import register_task

    builtin = TASKS["centerline"]
    half = FrameSpec(task="half", frame_key="half", gt_frame=plugin_points.gt_frame, pred_frame=plugin_points.pred_frame,
                     empty_pred_frame=plugin_points.empty_pred_frame, frame_types=(plugin_points.PointFrame,))
    shadow = dataclasses.replace(plugin_points.SPEC, task="centerline", frame_key="shadow")
    twin = dataclasses.replace(plugin_points.SPEC)  # another package's task of a registered name
    said = _plugins(monkeypatch, plugin_points.SPEC, half, shadow, twin, 42,
                    lambda: register_task(dataclasses.replace(shadow, frame_key="lane_centerline"), replace=True),
                    SystemExit(1), ImportError("x" * 500))
    assert len(said) == 7, said  # all but the first (the module registered itself as it was imported)
    assert "FrameSpec, not a TaskSpec" in said[0] and "half" not in FRAME_SPECS
    assert "'centerline' is already registered" in said[1] and "'points' is already registered" in said[2]
    assert "neither a TaskSpec nor a callable" in said[3] and "built-in task" in said[4] and "SystemExit" in said[5]
    assert len(said[6]) < 300
    assert TASKS["centerline"] is builtin and task_spec("points") is plugin_points.SPEC


def test_a_hostile_plugin_name_or_unreadable_metadata_is_one_short_warning(monkeypatch):
    said = _plugins(monkeypatch, ImportError("no"), names=["evil\n" + "y" * 5000])
    assert len(said) == 1 and "\n" not in said[0] and len(said[0]) < 300
    import importlib.metadata

    from olv2bench.frames import tasks as registry

    def broken():
        raise ValueError("bad entry_points.txt")

    monkeypatch.setattr(importlib.metadata, "entry_points", broken)
    monkeypatch.setattr(registry, "_PLUGINS_LOADED", [False])
    with pytest.warns(olv2bench.OLV2BenchWarning, match="entry points could not be read"):
        registry.load_plugins()


def test_a_task_without_per_frame_rows_is_refused_in_one_line(tmp_path):
    import dataclasses

    from olv2bench.result import frame_table
    from olv2bench.tasks import register_task

    gt, pred = tmp_path / "gt.json", tmp_path / "pred.json"
    _write(gt, "ground_truth", GT)
    _write(pred, "predictions", PRED)
    try:
        register_task(dataclasses.replace(plugin_points.SPEC, frame_rows=None, frame_table=None), replace=True)
        r = evaluate(_gt_dict(), _pred_dict())
        with pytest.raises(olv2bench.InputError, match="no per-frame rows"):
            _ = r.per_frame
        with pytest.raises(olv2bench.InputError, match="no per-frame table"):
            frame_table([r])
        out = run_cli("score", pred, gt, "--per-frame", tmp_path / "rows.csv")
        assert out.returncode == 2 and "no per-frame table" in out.stderr and "internal error" not in out.stderr
        register_task(dataclasses.replace(plugin_points.SPEC, frame_table=None), replace=True)  # rows, no table
        r = evaluate(_gt_dict(), _pred_dict())
        assert len(r.per_frame) == 3
        with pytest.raises(olv2bench.InputError, match="no per-frame table"):
            frame_table([r])
    finally:
        register_task(plugin_points.SPEC, replace=True)


def test_a_claims_check_that_raises_leaves_the_other_tasks_working():
    import dataclasses

    from olv2bench.tasks import register_task, unregister_task
    from olv2bench.testing import synthetic

    def fussy(data):  # a plug-in's check that assumes its own dicts
        return data["kind"] == "fussy"

    register_task(dataclasses.replace(plugin_points.SPEC, task="fussy", frame_key="fussy", claims=fussy))
    try:
        gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=2, segments=1, lanes=3, elements=2),
                                       synthetic.PredSpec(quality=0.6, seed=2), seed=2)
        assert evaluate(gt, pred).task == "centerline"
        assert evaluate(_gt_dict(), _pred_dict()).task == "points"
        with pytest.raises(olv2bench.InputError):
            evaluate({TOKENS[0]: {"annotation": {"kind": []}}}, _pred_dict(1))  # unhashable: no claim, refused
    finally:
        unregister_task("fussy")


def test_a_leaderboard_entry_of_a_registered_task_is_refused_in_one_line(tmp_path):
    import shutil

    board = tmp_path / "board"
    shutil.copytree(os.path.join(HERE, os.pardir, "fixtures", "demo", "gt"), board / "gt")
    shutil.copy(os.path.join(HERE, os.pardir, "fixtures", "demo", "preds.parquet"), board / "preds.parquet")
    _write(board / "points.json", "predictions", PRED)
    (board / "manifest.json").write_text(json.dumps({"title": "t", "ground_truth": "gt", "protocols": ["v1.1"], "entries": [
        {"name": "A", "predictions": "preds.parquet"}, {"name": "B", "predictions": "points.json"}]}))
    out = run_cli("leaderboard", board)
    assert out.returncode == 2 and "of the points task, but the manifest's task is centerline" in out.stderr, out.stderr


def test_an_accepts_check_that_raises_leaves_the_built_in_readers_working(tmp_path):
    """A plug-in's ``accepts`` that fails on a file it never expected (here: not UTF-8 text) is "not mine", not a
    crash of every read."""
    import dataclasses

    from olv2bench.tasks import register_task, unregister_task

    def picky(path, kind):
        with open(path, encoding="utf-8") as fh:
            return fh.read(16).startswith("picky")

    readers = dataclasses.replace(plugin_points.SPEC.readers, accepts=picky)
    register_task(dataclasses.replace(plugin_points.SPEC, task="picky", frame_key="picky", readers=readers))
    try:
        case = os.path.join(HERE, os.pardir, "fixtures", "conformance", "public-edge")
        junk = tmp_path / "preds.bin"
        junk.write_bytes(b"\xff\xfe\x00 not any format olv2bench reads")  # offered to the plug-ins' readers
        with pytest.raises(olv2bench.InputError, match="unknown prediction format"):
            olv2bench.open_predictions(str(junk))
        out = run_cli("score", junk, os.path.join(case, "gt.pkl"), "--json", "--no-f-score")
        assert out.returncode == 2 and "unknown prediction format" in out.stderr, out.stderr
    finally:
        unregister_task("picky")


# B's predictions: frame 1 both GT points hit, frame 2 nothing, frame 3 its point: TP TP TP over 4 GT points.
PRED_B = [{"points": [[0, 0], [10, 0]], "confidence": [0.9, 0.8]}, {"points": [], "confidence": []},
          {"points": [[5, 5]], "confidence": [0.5]}]
AP_B = (1 / 1 + 2 / 2 + 3 / 3) / 4


def _points_board(tmp_path, **manifest):
    board = tmp_path / "board"
    board.mkdir()
    _write(board / "gt.json", "ground_truth", GT)
    _write(board / "a.json", "predictions", PRED)
    _write(board / "b.json", "predictions", PRED_B)
    doc = {"title": "points board", "task": "points", "ground_truth": "gt.json", "protocols": ["v1.1"],
           "bootstrap": {"resamples": 50, "seed": 1},
           "entries": [{"name": "A", "predictions": "a.json"}, {"name": "B", "predictions": "b.json"}],
           "published": {"source": "paper", "rows": [{"name": "P", "DET_p": 0.5, "PS": 0.5}]}}
    doc.update(manifest)
    (board / "manifest.json").write_text(json.dumps(doc))
    return board


def test_a_leaderboard_of_a_registered_task(tmp_path):
    """``olv2bench leaderboard`` of a board whose manifest names the points task: scored rows, bootstrap through the
    task's own aggregate, the score cache (with the task's evidence codec) reused on the second run."""
    import dataclasses

    from olv2bench.tasks import register_task

    board = _points_board(tmp_path, groups="groups.csv")
    (board / "groups.csv").write_text("segment_id,city\ns1,north\ns2,south\n")
    register_task(dataclasses.replace(plugin_points.SPEC, evidence_codec=plugin_points.CODEC), replace=True)
    try:
        out = run_cli("leaderboard", board)
        assert out.returncode == 0, out.stderr
        assert "2 scored now, 0 from cache" in out.stdout
        report = json.loads((board / "leaderboard.json").read_text())
        assert report["task"] == "points" and report["metrics"] == ["DET_p", "PS"] and not report["breakdowns"]
        a, b = ({e["name"]: e for e in report["entries"]}[n]["results"]["v1.1"] for n in "AB")
        assert a["metrics"] == {"DET_p": pytest.approx(AP, abs=1e-12), "PS": pytest.approx(AP, abs=1e-12)}
        assert b["metrics"]["PS"] == pytest.approx(AP_B, abs=1e-12)
        assert b["delta"]["PS"]["abs"] == pytest.approx(AP_B - AP, abs=1e-12)
        assert all(0 <= lo <= hi <= 1 for lo, hi in (a["ci"]["PS"], b["ci"]["PS"], a["ci_segments"]["PS"]))
        assert report["published"]["rows"][0]["score_check"] == {"computed": 0.5, "consistent": True}
        north = report["groups"]["parts"][0]  # segment s1: A 2.1/3 (as its segment breakdown), B TP TP over 3 GT
        assert north["label"] == "north" and north["frames"] == 2
        assert north["entries"]["A"]["v1.1"]["metrics"]["PS"] == pytest.approx(2.1 / 3, abs=1e-12)
        assert north["entries"]["B"]["v1.1"]["metrics"]["PS"] == pytest.approx(2 / 3, abs=1e-12)
        md = (board / "LEADERBOARD.md").read_text()
        assert "| lambda | DET_p | PS |" in md and "<u>0.5250</u>" in md and "**0.7500**" in md
        assert "Lane AP" not in md  # the task has no lanes: no table of lane APs
        assert "DET\\_p & PS" in (board / "leaderboard.tex").read_text()
        again = run_cli("leaderboard", board)
        assert again.returncode == 0 and "0 scored now, 2 from cache" in again.stdout, again.stderr
        assert json.loads((board / "leaderboard.json").read_text())["entries"] == report["entries"]
    finally:
        register_task(plugin_points.SPEC, replace=True)
    # Without an evidence codec the board is scored without the cache (one warning line), to the same numbers.
    out = run_cli("leaderboard", board)
    assert out.returncode == 0 and "no evidence codec" in out.stderr and "2 scored now" in out.stdout, out.stderr
    assert json.loads((board / "leaderboard.json").read_text())["entries"] == report["entries"]


def test_the_bootstrap_of_a_registered_task_is_its_own_aggregate():
    import numpy as np

    from olv2bench import Protocol
    from olv2bench.leaderboard import bootstrap

    ev = Evaluator(task="points")
    for t, g, p in zip(TOKENS, GT, PRED):
        ev.update(t, g, p)
    resample = bootstrap.resampler(list(ev._evidence), plugin_points.SPEC)
    got = resample(np.array([[1.0, 1, 1], [2, 0, 1], [0, 0, 1]]), [Protocol.V1_1])[Protocol.V1_1]
    # frame 1 twice, frame 3 once: .9 TP, .9 TP, .8 FP, .8 FP, .4 TP, .4 TP over 5 GT points; frame 3 alone: 0
    assert got["PS"] == pytest.approx([AP, (1 + 1 + 3 / 5 + 4 / 6) / 5, 0.0], abs=1e-12)
    assert list(got) == ["DET_p", "PS"]


@pytest.mark.parametrize("change, said", [
    ({"breakdowns": True}, "the points task has no close-far breakdown"),
    ({"point_interval": 5}, "the points task has no point interval"),
    ({"task": "nosuch"}, "expected one of 'centerline', 'lanesegment', 'points'"),
    ({"published": {"rows": [{"name": "P", "OLS": 0.5}]}}, "DET_p"),
])
def test_a_registered_task_board_refuses_what_the_task_lacks_in_one_line(tmp_path, change, said):
    out = run_cli("leaderboard", _points_board(tmp_path, **change))
    assert out.returncode == 2 and said in out.stderr and "internal error" not in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1

"""`olv2bench report` and `plot` on lane segments: the page's numbers are `score --json`'s, the pictures mark
what the metrics matched."""

import json
import re

import numpy as np
import pytest
from conftest import ROOT
from helpers import run_cli

import olv2bench
from olv2bench.config import EvalConfig, Protocol
from olv2bench.constants import Task, task_metrics
from olv2bench.evaluator import pair_frames
from olv2bench.metrics.lanesegment_eval import lanesegment_evidence
from olv2bench.plots.bev import frame_view

pytest.importorskip("matplotlib")

CASE = ROOT / "fixtures" / "lanesegment" / "public-ls-edge"  # 10 frames, segments, closed and open areas
PRED, GT = str(CASE / "pred.pkl"), str(CASE / "gt.pkl")
LS_METRICS = task_metrics(Task.LANESEGMENT)


def _pairs():
    return list(pair_frames(olv2bench.open_ground_truth(GT), olv2bench.open_predictions(PRED)))


def _cells(page, first):
    """The text of the cells of the table row whose first cell is ``first``."""
    row = re.search(r"<tr><td[^>]*>" + re.escape(first) + r"</td>(.*?)</tr>", page)
    assert row, first
    return re.findall(r"<td[^>]*>([^<]*)</td>", row.group(1))


@pytest.mark.parametrize("protocol", ["v1.0", "v1.1"])
def test_report_page_shows_what_score_says(tmp_path, protocol):
    res = run_cli("report", PRED, GT, "--out", tmp_path, "--worst", "0", "--protocol", protocol)
    assert res.returncode == 0, res.stderr
    page = (tmp_path / "index.html").read_text()
    want = json.loads(run_cli("score", PRED, GT, "--protocol", protocol, "--json", "--breakdown",
                              "close-far,intersection,segment").stdout)
    assert not re.search(r"(src|href)=\"(https?:)?//", page) and "Every frame" in page
    name = "synthetic-ls-edge-public"
    assert _cells(page, name) == [f"{want[m]:.4f}" for m in LS_METRICS]  # six numbers, no F-score
    assert ">F_score<" not in page and ">OLUS<" in page and "GT segments" in page
    for part, sub in want["breakdowns"].items():
        assert _cells(page, part) == [f"{sub[m]:.4f}" for m in LS_METRICS] + [
            str(sub["counts"]["gt_lane_segments"]), str(sub["counts"]["gt_areas"])], part
    for cat, info in want["area_ap"].items():
        assert _cells(page, cat) == [str(info["gt"]), str(info["predicted"])] + [
            f"{v:.4f}" for v in info["AP"].values()], cat


def test_report_frames_add_up_and_the_worst_is_pictured():
    from olv2bench.analysis.report import analyse

    a = analyse(olv2bench.open_ground_truth(GT), olv2bench.open_predictions(PRED), EvalConfig(), worst=1)
    counts = a.result.counts
    assert sum(r.gt_lanes for r in a.rows) == counts["gt_lane_segments"]
    assert sum(r.pred_areas for r in a.rows) == counts["pred_areas"]
    assert sum(r.gt_areas for r in a.rows) == counts["gt_areas"]
    worst = max(range(len(a.rows)), key=lambda i: a.rows[i].lane_errors(0))
    assert list(a.pictures) == [worst] and a.pictures[worst][:8] == b"\x89PNG\r\n\x1a\n"


def test_comparison_of_two_lane_segment_submissions(tmp_path):
    import pickle

    from olv2bench.analysis.report import compare

    with open(PRED, "rb") as fh:  # a fixture of this repository
        pred = pickle.load(fh)
    for frame in pred["results"].values():
        for seg in frame["predictions"]["lane_segment"]:
            seg["confidence"] = 1.0 - seg["confidence"]
    with open(tmp_path / "inv.pkl", "wb") as fh:
        pickle.dump(pred, fh)
    gt = olv2bench.open_ground_truth(GT)
    c = compare(gt, olv2bench.open_predictions(PRED), olv2bench.open_predictions(str(tmp_path / "inv.pkl")),
                EvalConfig(), resamples=50, worst=0)
    assert list(c.change) == list(LS_METRICS)
    for m, (delta, lo, hi) in c.change.items():
        assert delta == c.b.result[m] - c.a.result[m] and lo <= hi, m
    assert c.change["DET_l"][0] != 0 and c.change["DET_a"] == (0.0, 0.0, 0.0)  # areas untouched
    res = run_cli("report", PRED, tmp_path / "inv.pkl", GT, "--out", tmp_path / "c", "--worst", "0",
                  "--bootstrap", "50")
    assert res.returncode == 0, res.stderr
    page = (tmp_path / "c" / "index.html").read_text()
    assert "Change B - A" in page and ">OLUS<" in page and ">GT segments<" in page


@pytest.mark.parametrize("threshold", [1.0, 2.0, 3.0])
def test_picture_marks_follow_the_metrics_matching(threshold):
    config = EvalConfig()
    k = config.lane_thresholds_m.index(threshold)
    for g, p in _pairs():
        view = frame_view(g, p, config, threshold)
        ev = lanesegment_evidence([(g, p)], config, [Protocol.V1_1])[0]
        tp, fp, missed = view.counts
        assert tp == int(ev.lane_tp[Protocol.V1_1][k].sum()) and fp == p.num_lanes - tp
        assert missed == g.num_lanes - tp
        seg = view.segments
        assert seg is not None and seg.area_threshold_m == (0.5, 1.0, 1.5)[k]
        assert seg.area_counts == (int(ev.area_tp[Protocol.V1_1][k].sum()),
                                   p.num_areas - int(ev.area_tp[Protocol.V1_1][k].sum()))
        assert len(seg.gt_lanelines) == 2 * g.num_lanes and len(seg.pred_lanelines) == 2 * p.num_lanes
        assert len(seg.gt_areas) == g.num_areas and len(seg.pred_areas) == p.num_areas
        assert all(np.array_equal(seg.gt_lanelines[2 * i], g.left.line(i)) for i in range(g.num_lanes))
        pred_edges = int((np.asarray(p.topology_lsls, dtype=float) > config.edge_confidence_threshold).sum())
        statuses = [e[0] for e in view.edges]
        assert statuses.count("correct") + statuses.count("spurious") == pred_edges


def test_plot_command_draws_a_lane_segment_frame(tmp_path):
    """One frame with segments and closed and open areas (drawing determinism: tests/test_plots.py)."""
    res = run_cli("plot", PRED, GT, "--out", tmp_path, "--frame", "315970000200000000")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"{tmp_path / '00011000_315970000200000000.png'}: TP 1 FP 0 missed 0 at 1 m"
    assert (tmp_path / "00011000_315970000200000000.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_picture_of_either_task_needs_frames_of_one_task():
    from conftest import case_paths

    cl_pred, cl_gt = case_paths("public-edge-f2")
    (cg, _), = pair_frames(olv2bench.open_ground_truth(cl_gt), olv2bench.open_predictions(cl_pred))
    g, p = _pairs()[2]
    with pytest.raises(ValueError, match="different tasks"):
        frame_view(cg, p, EvalConfig(), 1.0)

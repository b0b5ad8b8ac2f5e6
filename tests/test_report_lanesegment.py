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
from olv2bench.metrics.lanesegment_eval import lanesegment_evidence, scored_areas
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


@pytest.mark.filterwarnings("ignore:intersection .v1.1.. TOP_ll and TOP_lt. no frame has GT topology:UserWarning")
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
        scored = scored_areas(p.area_category)  # DET_a's categories: the fixture predicts one of another
        tp_k = int(ev.area_tp[Protocol.V1_1][k][scored].sum())
        assert seg.area_counts == (tp_k, int(scored.sum()) - tp_k)
        assert seg.unscored_counts == (int((~scored_areas(g.area_category)).sum()), int((~scored).sum()))
        assert len(seg.gt_lanelines) == 2 * g.num_lanes and len(seg.pred_lanelines) == 2 * p.num_lanes
        assert len(seg.gt_areas) == g.num_areas and len(seg.pred_areas) == p.num_areas
        assert all(np.array_equal(seg.gt_lanelines[2 * i], g.left.line(i)) for i in range(g.num_lanes))
        pred_edges = int((np.asarray(p.topology_ll, dtype=float) > config.edge_confidence_threshold).sum())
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


def _with_unscored_areas():
    """The case with, in its third frame, a GT area of a category DET_a does not score, a prediction of that
    category on it (the class-filtered matching pairs them) and one far from any area (an open line each)."""
    import pickle

    from olv2bench.constants import AREA_CATEGORIES
    from olv2bench.frames.dataset import ground_truth_from_dict, predictions_from_dict

    with open(GT, "rb") as fh:  # fixtures of this repository
        gt = pickle.load(fh)
    with open(PRED, "rb") as fh:
        sub = pickle.load(fh)
    token = list(gt)[2]
    other = max(AREA_CATEGORIES) + 1
    line = np.stack([np.linspace(30.0, 40.0, 20), np.full(20, -20.0), np.zeros(20)], axis=1).astype(np.float32)
    gt[token]["annotation"]["area"].append({"id": 990, "category": other, "points": line})
    sub["results"][token]["predictions"]["area"] += [
        {"id": 990, "category": other, "points": line, "confidence": 0.9},
        {"id": 991, "category": other, "points": line + np.float32([0.0, 40.0, 0.0]), "confidence": 0.8}]
    return ground_truth_from_dict(gt), predictions_from_dict(sub), token


@pytest.mark.filterwarnings("ignore:intersection .v1.1.. TOP_ll and TOP_lt. no frame has GT topology:UserWarning")
def test_areas_of_unscored_categories_are_drawn_and_counted_as_the_metric_counts_them():
    """Neither a true nor a false positive, nor a GT area to find: drawn grey, left out of every count the picture
    and the page show, which are those of the case without the added ones (whose third frame already predicts an
    area of another category)."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_hex

    from olv2bench.analysis.report import analyse, render_analysis
    from olv2bench.plots.bev import FP_COLOUR, TP_COLOUR, UNSCORED_COLOUR, draw_frame

    gt, pred, token = _with_unscored_areas()
    base_gt, base_pred = olv2bench.open_ground_truth(GT), olv2bench.open_predictions(PRED)
    config = EvalConfig()
    ev = lanesegment_evidence([(gt.frames[token], pred.frames[token])], config, [Protocol.V1_1])[0]
    assert ev.area_tp[Protocol.V1_1][:, -2].all()  # the matching pairs the two of the other category
    for threshold in config.lane_thresholds_m:
        seg = frame_view(gt.frames[token], pred.frames[token], config, threshold).segments
        base = frame_view(base_gt.frames[token], base_pred.frames[token], config, threshold).segments
        assert seg.area_counts == base.area_counts
        assert base.area_counts[0] + base.area_counts[1] == base_pred.frames[token].num_areas - 1
        assert base.unscored_counts == (0, 1) and seg.unscored_counts == (1, 3)
        assert not seg.pred_area_tp[~seg.pred_area_scored].any()

    def drawn(g, p):
        fig = draw_frame(frame_view(g.frames[token], p.frames[token], config, 1.0))
        bev = fig.axes[0]
        colours = [to_hex(x.get_color()) for x in bev.lines] + [to_hex(x.get_edgecolor()) for x in bev.patches]
        texts = [t.get_text() for t in fig.legends[0].get_texts()], fig._suptitle.get_text()
        plt.close(fig)
        return {c: colours.count(c) for c in (TP_COLOUR, FP_COLOUR, UNSCORED_COLOUR)}, texts

    (base_colours, (base_legend, base_title)), (colours, (legend, title)) = drawn(base_gt, base_pred), drawn(gt, pred)
    assert colours[UNSCORED_COLOUR] == base_colours[UNSCORED_COLOUR] + 3  # the GT area and both predictions
    assert base_colours[UNSCORED_COLOUR] >= 1  # the case's own prediction of another category
    assert colours[TP_COLOUR] == base_colours[TP_COLOUR] and colours[FP_COLOUR] == base_colours[FP_COLOUR]
    assert any("not scored (1 GT, 3 predicted)" in t for t in legend)
    assert any("not scored (0 GT, 1 predicted)" in t for t in base_legend)
    assert "(4 not scored)" in title and "(1 not scored)" in base_title
    # The page: the frame's areas and area true positives are those DET_a counts, as without the added ones.
    a, b = (analyse(g, p, config, worst=0) for g, p in ((gt, pred), (base_gt, base_pred)))
    assert {m: a.result[m] for m in LS_METRICS} == {m: b.result[m] for m in LS_METRICS}
    assert a.result.counts == b.result.counts
    assert [(r.gt_areas, r.pred_areas, r.area_tp) for r in a.rows] == [
        (r.gt_areas, r.pred_areas, r.area_tp) for r in b.rows]
    assert sum(r.pred_areas for r in a.rows) == a.result.counts["pred_areas"]
    assert _cells(render_analysis(a), "/".join(token)) == _cells(render_analysis(b), "/".join(token))

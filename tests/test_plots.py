"""Bird's-eye-view pictures and the checkpoint trend: what they mark agrees with the metrics."""

import json

import numpy as np
import pytest
from conftest import case_paths

import olv2bench
from olv2bench.cli import main
from olv2bench.config import EvalConfig
from olv2bench.evaluator import pair_frames
from olv2bench.metrics.evidence import frames_evidence
from olv2bench.metrics.per_frame import frame_rows, worst_rows
from olv2bench.plots.bev import frame_view, picture_name, save_frame_png
from olv2bench.plots.trend import best_index, checkpoint_order

pytest.importorskip("matplotlib")


def _pairs(case):
    pred, gt = case_paths(case)
    return list(pair_frames(olv2bench.open_ground_truth(gt), olv2bench.open_predictions(pred)))


@pytest.mark.parametrize("threshold", [1.0, 2.0, 3.0])
def test_marks_follow_the_metrics_matching(threshold):
    config = EvalConfig()
    k = config.lane_thresholds_m.index(threshold)
    for g, p in _pairs("public-mixed-a")[:4]:
        view = frame_view(g, p, config, threshold)
        ev = frames_evidence([(g, p)], config, [config.protocol])[0]
        tp, fp, missed = view.counts
        assert tp == int(ev.lane_tp[k].sum())
        assert fp == p.num_lanes - tp
        assert missed == g.num_lanes - tp
        # Every predicted edge above the cut is correct or spurious; every GT edge is covered or missed.
        pred_edges = int((np.asarray(p.topology_ll, dtype=float) > config.edge_confidence_threshold).sum())
        statuses = [e[0] for e in view.edges]
        assert statuses.count("correct") + statuses.count("spurious") == pred_edges
        covered = {(int(view.pred_match[i]), int(view.pred_match[j])) for s, _, i, j in view.edges if s == "correct"}
        assert len(covered) + statuses.count("missed") == int((np.asarray(g.topology_ll) > 0).sum())


def test_perfect_copy_is_all_correct():
    (g, p), = _pairs("public-edge-f0")
    view = frame_view(g, p, EvalConfig(), 1.0)
    assert view.counts == (g.num_lanes, 0, 0)
    assert all(status == "correct" for status, *_ in view.edges)
    assert view.top_ll == 1.0


def test_threshold_must_be_a_lane_threshold():
    (g, p), = _pairs("public-edge-f0")
    with pytest.raises(ValueError, match="threshold_m"):
        frame_view(g, p, EvalConfig(), 1.5)


def test_pictures_are_deterministic(tmp_path):
    g, p = _pairs("public-mixed-a")[0]
    view = frame_view(g, p, EvalConfig(), 1.0)
    save_frame_png(view, str(tmp_path / "a.png"))
    save_frame_png(view, str(tmp_path / "b.png"))
    a, b = (tmp_path / "a.png").read_bytes(), (tmp_path / "b.png").read_bytes()
    assert a[:8] == b"\x89PNG\r\n\x1a\n" and a == b


def test_worst_frames_rank_by_lane_errors():
    config = EvalConfig()
    pairs = _pairs("public-mixed-b")
    ev = frames_evidence(pairs, config, [config.protocol])
    errors = [int(len(e.lane_tp[0]) - e.lane_tp[0].sum() + e.n_gt_lanes - e.lane_tp[0].sum()) for e in ev]
    chosen = worst_rows(frame_rows(ev, config), 0, 3)
    assert [errors[i] for i in chosen] == sorted(errors, reverse=True)[:3]


def test_picture_names_cannot_escape_the_folder():
    assert picture_name(("val", "../../etc", "pa$$wd\n")) == "_.._etc_pa__wd_.png"
    assert "/" not in picture_name(("val", "a/b", "c")) and not picture_name((".", ".", "..")).startswith(".")


def test_plot_command(tmp_path, capsys, monkeypatch):
    import olv2bench.plots.bev as bev

    pred, gt = case_paths("public-mixed-a")
    out = tmp_path / "pics"
    drawn = []

    def save(view, path):  # the worst frames' pictures: which, and where (drawing them is test_pictures_...'s)
        drawn.append(view)
        with open(path, "wb") as fh:
            fh.write(b"\x89PNG\r\n\x1a\n")

    with monkeypatch.context() as mp:
        mp.setattr(bev, "save_frame_png", save)
        assert main(["plot", pred, gt, "--worst", "2", "--out", str(out), "--threshold-m", "2"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and len(list(out.glob("*.png"))) == 2 and "at 2 m" in lines[0]
    assert len(drawn) == 2 and all(v.threshold_m == 2.0 for v in drawn)
    first = next(iter(olv2bench.open_ground_truth(gt).frames))
    token = "/".join(first)
    assert main(["plot", pred, gt, "--frame", token, "--out", str(out)]) == 0  # drawn for real
    picture = (out / picture_name(first)).read_bytes()
    assert picture[:8] == b"\x89PNG\r\n\x1a\n" and len(picture) > 1000
    assert main(["plot", pred, gt, "--frame", "nope", "--out", str(out)]) == 2
    assert "no GT frame" in capsys.readouterr().err
    assert main(["plot", pred, gt, "--worst", "1", "--threshold-m", "1.5", "--out", str(out)]) == 2


def test_checkpoint_order_and_best():
    files = ["run/ckpt_10.pkl", "run/ckpt_2.pkl", "run/ckpt_1.pkl"]
    assert checkpoint_order(files) == [("run/ckpt_1.pkl", 1.0), ("run/ckpt_2.pkl", 2.0), ("run/ckpt_10.pkl", 10.0)]
    assert [x for _, x in checkpoint_order(["e3_s9.pkl", "e1_s7.pkl"], r"e(\d+)_")] == [1.0, 3.0]
    assert [p for p, _ in checkpoint_order(["b.pkl", "a.pkl"])] == ["a.pkl", "b.pkl"]
    with pytest.raises(ValueError, match="group"):
        checkpoint_order(files, r"\d+")
    assert best_index([0.1, float("nan"), 0.3, 0.3]) == 2 and best_index([float("nan")]) is None


def test_trend_scores_each_file_and_reads_gt_once(tmp_path, capsys, monkeypatch):
    import olv2bench.io as io

    files = []
    for i, case in enumerate(("public-mixed-a", "public-mixed-a")):
        pred, gt = case_paths(case)
        link = tmp_path / f"epoch_{3 - i}.pkl"
        link.write_bytes(open(pred, "rb").read())
        files.append(str(link))
    calls = []
    real = io.open_ground_truth
    monkeypatch.setattr(io, "open_ground_truth", lambda *a, **k: calls.append(a) or real(*a, **k))
    out = tmp_path / "trend.png"
    assert main(["trend", *files, gt, "--out", str(out), "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert len(calls) == 1 and out.read_bytes()[:4] == b"\x89PNG"
    alone = olv2bench.evaluate(gt, files[0])
    assert payload[files[0]]["v1.1"]["OLS"] == alone["OLS"]  # keyed by the path as given
    assert payload[files[1]]["x"] == 2.0


def test_missing_matplotlib_is_a_clear_error(monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    pred, gt = case_paths("public-edge-f0")
    assert main(["plot", pred, gt, "--worst", "1", "--out", "unused"]) == 2
    assert "[plot] extra: pip install matplotlib" in capsys.readouterr().err


def _synthetic_pair(tmp_path):
    import pickle

    from olv2bench.testing import synthetic

    gt = synthetic.make_ground_truth(synthetic.SceneSpec(frames=6, segments=2, lanes=8, elements=3), seed=4)
    paths = []
    for name, quality in (("weak", 0.4), ("strong", 0.9)):
        pred = synthetic.make_predictions(gt, synthetic.PredSpec(quality=quality, seed=7), method=name)
        paths.append(str(tmp_path / f"{name}.pkl"))
        with open(paths[-1], "wb") as fh:
            pickle.dump(pred, fh)
    gt_path = str(tmp_path / "gt.pkl")
    with open(gt_path, "wb") as fh:
        pickle.dump(gt, fh)
    return paths, gt_path


def test_report_page_is_self_contained_and_consistent(tmp_path, capsys):
    import re

    from olv2bench.analysis.report import analyse
    from olv2bench.metrics.per_frame import frame_rows

    (weak, strong), gt = _synthetic_pair(tmp_path)
    assert main(["report", strong, gt, "--out", str(tmp_path / "r"), "--worst", "2"]) == 0
    page = (tmp_path / "r" / "index.html").read_text()
    assert not re.search(r"(src|href)=\"(https?:)?//", page) and page.count("data:image/png;base64,") == 2
    assert "sortTable" in page and "Every frame" in page
    assert "<th onclick=\"sortTable(this)\" title=\"click to sort\">F_score</th>" in page
    assert "Breakdowns" in page and ">close<" in page and ">far<" in page  # and each segment
    a = analyse(olv2bench.open_ground_truth(gt), olv2bench.open_predictions(strong), EvalConfig(), pictures=False)
    # The rows add up to the whole.
    assert sum(r.gt_lanes for r in a.rows) == a.result.counts["gt_lanes"]
    assert sum(r.pred_lanes for r in a.rows) == a.result.counts["pred_lanes"]
    # The pictured frames are the worst by lane errors.
    worst = max(r.lane_errors(0) for r in a.rows)
    assert any(f"{worst} lane errors" in line for line in page.splitlines())
    assert frame_rows(a.evidence, EvalConfig())[0] == a.rows[0]


@pytest.mark.filterwarnings("ignore:.*inverted traffic-element box:UserWarning")  # synthetic boxes, scored as the kit does
def test_comparison_of_two_submissions(tmp_path, monkeypatch):
    import olv2bench.analysis.report as report
    from olv2bench.analysis.report import compare

    (weak, strong), gt = _synthetic_pair(tmp_path)
    g = olv2bench.open_ground_truth(gt)
    c = compare(g, olv2bench.open_predictions(weak), olv2bench.open_predictions(strong), EvalConfig(), resamples=200,
                worst=0)
    for metric, (delta, lo, hi) in c.change.items():
        assert delta == pytest.approx(c.b.result[metric] - c.a.result[metric])
        assert lo <= hi
    assert c.change["DET_l"][0] > 0 and c.change["DET_l"][1] > 0  # a much better submission: a clear gain
    same = compare(g, olv2bench.open_predictions(weak), olv2bench.open_predictions(weak), EvalConfig(), resamples=50,
                   worst=0)
    assert all(v == (0.0, 0.0, 0.0) for v in same.change.values())
    drawn = []  # the worst frames' pictures, recorded (test_report_page_is_self_contained_... draws them)
    monkeypatch.setattr(report, "_picture", lambda pair, *a: drawn.append(pair[0].token) or b"\x89PNG-recorded")
    assert main(["report", weak, strong, gt, "--out", str(tmp_path / "c"), "--worst", "1", "--bootstrap", "100"]) == 0
    page = (tmp_path / "c" / "index.html").read_text()
    assert "Change B - A" in page and "Frame by frame" in page
    assert drawn and page.count("data:image/png;base64,") == len(drawn)


def test_report_escapes_what_submissions_say(tmp_path):
    import pickle

    (weak, strong), gt = _synthetic_pair(tmp_path)
    with open(weak, "rb") as fh:
        pred = pickle.load(fh)
    pred["method"] = "<script>alert(1)</script>"
    with open(weak, "wb") as fh:
        pickle.dump(pred, fh)
    assert main(["report", weak, gt, "--out", str(tmp_path / "x"), "--worst", "0"]) == 0
    page = (tmp_path / "x" / "index.html").read_text()
    assert "<script>alert" not in page and "&lt;script&gt;alert(1)" in page

"""Error-analysis pages: one submission, or two side by side, as self-contained HTML.

:func:`analyse` scores a submission once and keeps what the page needs (the
result, the per-frame rows, the worst frames' pictures); :func:`compare`
does it for two submissions on the same GT and adds per-frame deltas and the
paired bootstrap interval of every metric's change; :func:`render_analysis`
and :func:`render_comparison` turn them into one HTML page with no external
reference (pictures are embedded as data URIs, the sorting script inline).

Both tasks: a lane-segment page shows the six numbers (OLUS last), area AP per
category and threshold, the breakdowns with their GT segments and areas, the
frames' areas, and lane-segment pictures (:mod:`olv2bench.plots.bev`).
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io
import os
import warnings
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..bounds import check_pictures, check_resamples
from ..config import FRAME_PARTS, EvalConfig
from ..constants import AREA_THRESHOLDS_M
from ..errors import OLV2BenchWarning
from ..evaluator import evaluate_protocols
from ..frames.dataset import GroundTruth, Predictions
from ..frames.pairing import pair_frames
from ..leaderboard import bootstrap
from ..leaderboard.render import SORT_SCRIPT
from ..metrics.breakdown import has_intersection_flags
from ..metrics.per_frame import FrameRow, frame_rows, worst_rows
from ..result import Result
from ..tasks import task_spec

__all__ = ["Analysis", "Comparison", "default_breakdowns", "analyse", "compare", "render_analysis", "render_comparison"]

Progress = Optional[Callable[[int, int], None]]


@dataclasses.dataclass(frozen=True)
class Analysis:
    """One scored submission and what its page shows.

    Attributes
    ----------
    name : str
    result : Result
    rows : list of FrameRow
        In GT order.
    pictures : dict of int to bytes
        PNG of each pictured frame, by its index in ``rows``.
    threshold_m : float
    evidence : list of FrameEvidence or list of LaneSegmentEvidence
        As the task of the ground truth.
    """

    name: str
    result: Result
    rows: List[FrameRow]
    pictures: Dict[int, bytes]
    threshold_m: float
    evidence: List[Any]


def _picture(pair: Tuple[Any, Any], evidence: Any, config: EvalConfig, threshold_m: float) -> bytes:
    """The PNG of one frame's bird's-eye view, small enough to embed."""
    from ..plots.bev import draw_frame, frame_view, require_matplotlib

    plt = require_matplotlib()
    fig = draw_frame(frame_view(pair[0], pair[1], config, threshold_m, evidence=evidence))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=70, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def default_breakdowns(gt: GroundTruth) -> str:
    """The breakdowns a page shows: close/far and each segment, and the intersection split where the GT has flags."""
    return "close-far,segment" + (",intersection" if has_intersection_flags(gt) else "")


def analyse(gt: GroundTruth, pred: Predictions, config: EvalConfig, *, threshold_m: float = 1.0, worst: int = 8,
            pictures: bool = True, allow_missing_frames: bool = False, jobs: int = 1,
            progress: Progress = None, breakdowns: Optional[str] = None, groups: Any = None,
            gt_frames_only: bool = False) -> Analysis:
    """Score ``pred`` once and choose the frames to picture (the ``worst`` by lane errors at ``threshold_m``).

    ``breakdowns`` (as :func:`olv2bench.evaluate` takes them) defaults to :func:`default_breakdowns`;
    ``groups`` (a group map, as :func:`olv2bench.evaluate` takes it) adds a table of the groups.
    """
    if threshold_m not in config.lane_thresholds_m:
        raise ValueError(f"threshold_m must be one of {list(config.lane_thresholds_m)}, got {threshold_m!r}")
    if worst < 0:
        raise ValueError(f"worst must be >= 0, got {worst}")
    check_pictures(worst, option="worst")
    result = evaluate_protocols(gt, pred, (config.protocol,), config=config, allow_missing_frames=allow_missing_frames,
                                gt_frames_only=gt_frames_only, jobs=jobs,
                                breakdowns=default_breakdowns(gt) if breakdowns is None else breakdowns,
                                groups=groups)[config.protocol.value]
    evidence = list(result.evidence)
    rows = frame_rows(evidence, config)
    k = config.lane_thresholds_m.index(threshold_m)
    chosen = worst_rows(rows, k, worst)
    pics: Dict[int, bytes] = {}
    if pictures and chosen:
        with warnings.catch_warnings():  # evaluate_protocols has already said what pairing the frames found
            warnings.simplefilter("ignore", OLV2BenchWarning)
            pairs = list(pair_frames(gt, pred, allow_missing_frames, gt_frames_only))
        for n, i in enumerate(chosen, 1):
            pics[i] = _picture(pairs[i], evidence[i], config, threshold_m)
            if progress:
                progress(n, len(chosen))
    name = str(pred.metadata.get("method") or os.path.basename(pred.source))
    return Analysis(name=name, result=result, rows=rows, pictures=pics, threshold_m=threshold_m, evidence=evidence)


@dataclasses.dataclass(frozen=True)
class Comparison:
    """Two submissions on one GT.

    Attributes
    ----------
    a, b : Analysis
    change : dict of str to (float, float, float)
        Per metric: the change ``b - a`` and its 95% paired bootstrap interval.
    resamples : int
    """

    a: Analysis
    b: Analysis
    change: Dict[str, Tuple[float, float, float]]
    resamples: int


def compare(gt: GroundTruth, pred_a: Predictions, pred_b: Predictions, config: EvalConfig, *, resamples: int = 1000,
            seed: int = 0, threshold_m: float = 1.0, worst: int = 4, allow_missing_frames: bool = False,
            jobs: int = 1, progress: Progress = None, gt_frames_only: bool = False) -> Comparison:
    """Score both submissions and bootstrap the change of every metric (frames resampled, paired)."""
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    check_resamples(resamples, len(gt.frames), option="resamples")
    a, b = (analyse(gt, pred, config, threshold_m=threshold_m, worst=worst, allow_missing_frames=allow_missing_frames,
                    gt_frames_only=gt_frames_only, jobs=jobs, progress=progress, breakdowns="") for pred in (pred_a, pred_b))
    rng = np.random.default_rng(seed)
    weights = bootstrap.frame_weights(len(a.rows), resamples, rng)
    sa = bootstrap.resampled_metrics(bootstrap.from_evidence(a.evidence), weights, [config.protocol])[config.protocol]
    sb = bootstrap.resampled_metrics(bootstrap.from_evidence(b.evidence), weights, [config.protocol])[config.protocol]
    change = {}
    for m in task_spec(a.result.task).metrics:
        lo, hi = bootstrap.interval(sb[m] - sa[m])
        change[m] = (b.result[m] - a.result[m], lo, hi)
    return Comparison(a=a, b=b, change=change, resamples=resamples)


# ---------------------------------------------------------------------- HTML

_STYLE = ("body{font-family:sans-serif;margin:2em;max-width:1400px}table{border-collapse:collapse;margin:1em 0}"
          "td,th{border:1px solid #ccc;padding:3px 7px;text-align:right;font-size:13px}"
          "th{cursor:pointer;background:#f4f4f4}td:first-child{text-align:left;font-family:monospace}"
          ".scroll{max-height:480px;overflow:auto;display:inline-block}.gain{color:#006400}.loss{color:#a40000}"
          "figure{margin:1em 0}figcaption{font-family:monospace}img{max-width:100%}")


def _num(x: Optional[float], digits: int = 4) -> Tuple[str, str, str]:
    if x is None or not np.isfinite(x):
        return ("-", "", "")
    return (f"{x:.{digits}f}", repr(float(x)), "")


def _table(headers: Sequence[str], rows: Sequence[Sequence[Tuple[str, str, str]]], scroll: bool = False) -> str:
    """A sortable table; cells are ``(text, sort value, css class)``, all escaped here."""
    out = ["<div class=\"scroll\">" if scroll else "", "<table><thead><tr>"]
    out += [f'<th onclick="sortTable(this)" title="click to sort">{html.escape(h)}</th>' for h in headers]
    out.append("</tr></thead><tbody>")
    for row in rows:
        cells = []
        for text, value, cls in row:
            attrs = (f' data-v="{html.escape(value)}"' if value else "") + (f' class="{html.escape(cls)}"' if cls else "")
            cells.append(f"<td{attrs}>{html.escape(text)}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table>" + ("</div>" if scroll else ""))
    return "".join(out)


def _txt(x: object) -> Tuple[str, str, str]:
    return (str(x), "", "")


def _int(x: int) -> Tuple[str, str, str]:
    return (str(x), str(x), "")


def _page(title: str, body: Sequence[str]) -> str:
    return ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>" + html.escape(title)
            + f"</title><style>{_STYLE}</style><script>{SORT_SCRIPT}</script></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")


def _segments(r: Result) -> bool:
    return task_spec(r.task).areas


def _summary(results: Sequence[Tuple[str, Result]]) -> str:
    """The task's metrics of each result, and the F-score (centerline task)."""
    names = list(task_spec(results[0][1].task).metrics)
    fscore = task_spec(results[0][1].task).f_score
    rows = [[_txt(n)] + [_num(r[m]) for m in names] + ([_num(r.f_score)] if fscore else []) for n, r in results]
    return _table(["submission"] + names + (["F_score"] if fscore else []), rows)


def _ap_tables(r: Result) -> List[str]:
    """Lane AP per threshold; lane segments add area AP per category and Chamfer threshold."""
    what = "Lane-segment" if _segments(r) else "Lane"
    out = [f"<h2>{what} AP per threshold</h2>", _table(list(r.lane_ap), [[_num(v) for v in r.lane_ap.values()]])]
    if r.area_ap:
        thresholds = [f"{t:g}m" for t in AREA_THRESHOLDS_M]
        rows = [[_txt(c), _int(info["gt"]), _int(info["predicted"])]
                + [_txt("1 (vacuous)") if info["vacuous"] else _num(info["AP"][t]) for t in thresholds]
                for c, info in r.area_ap.items()]
        out += ["<h2>Area AP per category and Chamfer threshold</h2>",
                _table(["category", "GT", "predicted"] + [f"AP@{t}" for t in thresholds], rows)]
    return out


def _breakdowns(r: Result) -> List[str]:
    """One sortable table of the result's breakdown parts (close/far, intersection, segments), if any."""
    if not r.breakdowns:
        return []
    names = list(task_spec(r.task).metrics)
    counts = task_spec(r.task).breakdown_counts
    grouped = {part: p for part, p in r.breakdowns.items() if r.breakdown_kinds.get(part) == "group"}
    rows = [[_txt(part)] + [_num(p[m]) for m in names] + [_int(p.counts.get(k, 0)) for k, _ in counts]
            for part, p in r.breakdowns.items() if part not in grouped]
    has = set(r.breakdowns) - set(grouped)
    labels = {"close_far": "SMERF's close/far split", "intersection": "SMERF's intersection split"}
    kinds = [labels[name] for name, parts in FRAME_PARTS.items() if set(parts) & has]
    if has - {part for parts in FRAME_PARTS.values() for part in parts}:
        kinds.append("each segment")
    out = []
    if rows:
        out += [f"<h2>Breakdowns</h2><p>Each part scored on its own ({html.escape(', '.join(kinds))}), matching and "
                "TOP redone inside the part.</p>",
                _table(["part"] + names + [h for _, h in counts], rows)]
    if grouped:
        group_rows = [[_txt(part), _int(len(p.evidence)), _int(p.segment_count)] + [_num(p[m]) for m in names]
                      for part, p in grouped.items()]
        out += ["<h2>Groups</h2><p>Each group of frames (a city, say) scored on its own, as if it were the whole "
                "set; a group of few segments gives numbers of little weight (see docs/geography.md).</p>",
                _table(["group", "frames", "segments"] + names, group_rows)]
    return out


def _frame_table(rows: Sequence[FrameRow], thresholds: Sequence[float]) -> str:
    areas = bool(rows) and rows[0].gt_areas is not None  # lane segments
    lanes = "segments" if areas else "lanes"
    headers = ["frame", f"GT {lanes}", f"pred {lanes}"] + [f"TP {t:g} m" for t in thresholds]
    headers += [f"missed {thresholds[0]:g} m"]
    if areas:
        headers += ["GT areas", "pred areas"] + [f"area TP {t:g} m" for t in AREA_THRESHOLDS_M]
    headers += ["GT TEs", "pred TEs", "TE TP", "TOP_ll", "TOP_lt"]
    body = []
    for r in rows:
        cells = [_txt("/".join(r.token)), _int(r.gt_lanes), _int(r.pred_lanes)] + [_int(t) for t in r.lane_tp]
        cells += [_int(r.gt_lanes - r.lane_tp[0])]
        if areas:
            cells += [_int(r.gt_areas or 0), _int(r.pred_areas or 0)] + [_int(t) for t in r.area_tp]
        cells += [_int(r.gt_elements), _int(r.pred_elements), _int(r.element_tp), _num(r.top_ll, 3),
                  _num(r.top_lt, 3)]
        body.append(cells)
    return _table(headers, body, scroll=True)


def _figures(a: Analysis) -> List[str]:
    out = []
    for i, png in a.pictures.items():
        token = "/".join(a.rows[i].token)
        data = base64.b64encode(png).decode("ascii")
        out.append(f'<figure><img alt="{html.escape(token)}" src="data:image/png;base64,{data}">'
                   f"<figcaption>{html.escape(token)}: {a.rows[i].lane_errors(0)} lane errors at "
                   f"{a.threshold_m:g} m</figcaption></figure>")
    return out


def render_analysis(a: Analysis, title: Optional[str] = None) -> str:
    """The error-analysis page of one submission."""
    r = a.result
    thresholds = r.config.lane_thresholds_m
    k = thresholds.index(a.threshold_m)
    title = title or f"olv2bench error analysis: {a.name}"
    body = [f"<h1>{html.escape(title)}</h1>",
            f"<p>Protocol {html.escape(r.protocol)}, tie order {html.escape(r.config.tie_order.value)}, "
            f"{len(a.rows)} frames, olv2bench {html.escape(r.version)}. Click a column to sort.</p>",
            "<h2>Scores</h2>", _summary([(a.name, r)])] + _ap_tables(r) + _breakdowns(r)
    by_errors = worst_rows(a.rows, k, 10)
    by_top = sorted(range(len(a.rows)), key=lambda i: -a.rows[i].top_ll_loss())[:10]
    body.append(f"<h2>Frames that cost most</h2><p>By lane errors (false positives plus missed GT) at "
                f"{a.threshold_m:g} m, and by what they take off TOP_ll (vertices times 1 - the frame's mean).</p>")
    body.append(_table(["frame", "lane errors", "missed", "false positives"],
                       [[_txt("/".join(a.rows[i].token)), _int(a.rows[i].lane_errors(k)),
                         _int(a.rows[i].gt_lanes - a.rows[i].lane_tp[k]),
                         _int(a.rows[i].pred_lanes - a.rows[i].lane_tp[k])] for i in by_errors]))
    body.append(_table(["frame", "TOP_ll loss", "TOP_ll", "vertices"],
                       [[_txt("/".join(a.rows[i].token)), _num(a.rows[i].top_ll_loss(), 3),
                         _num(a.rows[i].top_ll, 3), _int(a.rows[i].top_ll_vertices)] for i in by_top]))
    body.append("<h2>Every frame</h2>")
    body.append(_frame_table(a.rows, thresholds))
    if a.pictures:
        body.append(f"<h2>The worst frames in the bird's-eye view ({a.threshold_m:g} m)</h2>")
        body.extend(_figures(a))
    return _page(title, body)


def render_comparison(c: Comparison, title: Optional[str] = None) -> str:
    """The page comparing ``c.b`` against ``c.a``, frame by frame."""
    a, b = c.a, c.b
    thresholds = a.result.config.lane_thresholds_m
    title = title or f"olv2bench comparison: {b.name} against {a.name}"
    body = [f"<h1>{html.escape(title)}</h1>",
            f"<p>Protocol {html.escape(a.result.protocol)}, {len(a.rows)} frames. Intervals: 95% paired bootstrap "
            f"over frames, {c.resamples} resamples.</p>",
            "<h2>Scores</h2>", _summary([("A: " + a.name, a.result), ("B: " + b.name, b.result)]),
            "<h2>Change B - A</h2>"]
    rows = []
    for m, (d, lo, hi) in c.change.items():
        significant = lo > 0 or hi < 0
        cls = ("gain" if d > 0 else "loss") if significant else ""
        rows.append([_txt(m), (f"{d:+.4f}", repr(d), cls), _num(lo), _num(hi), _txt("yes" if significant else "no")])
    body.append(_table(["metric", "B - A", "95% low", "95% high", "interval excludes 0"], rows))
    deltas = []
    for ra, rb in zip(a.rows, b.rows):
        d_tp = rb.lane_tp[0] - ra.lane_tp[0]
        d_fp = (rb.pred_lanes - rb.lane_tp[0]) - (ra.pred_lanes - ra.lane_tp[0])
        d_top = None if ra.top_ll is None or rb.top_ll is None else rb.top_ll - ra.top_ll
        deltas.append((ra, rb, d_tp, d_fp, d_top))
    deltas.sort(key=lambda t: (t[2] - t[3], t[4] or 0.0))
    body.append(f"<h2>Frame by frame</h2><p>Sorted from B's largest loss to its largest gain (true positives "
                f"gained minus false positives added at {thresholds[0]:g} m).</p>")
    table_rows = []
    for ra, rb, d_tp, d_fp, d_top in deltas:
        table_rows.append([_txt("/".join(ra.token)), _int(ra.gt_lanes), _int(ra.lane_tp[0]), _int(rb.lane_tp[0]),
                           (f"{d_tp:+d}", str(d_tp), "gain" if d_tp > 0 else "loss" if d_tp < 0 else ""),
                           (f"{d_fp:+d}", str(d_fp), "loss" if d_fp > 0 else "gain" if d_fp < 0 else ""),
                           _num(ra.top_ll, 3), _num(rb.top_ll, 3),
                           ("-", "", "") if d_top is None else (f"{d_top:+.3f}", repr(d_top), "")])
    lanes = "GT segments" if _segments(a.result) else "GT lanes"
    body.append(_table(["frame", lanes, f"TP A {thresholds[0]:g} m", f"TP B {thresholds[0]:g} m", "dTP", "dFP",
                        "TOP_ll A", "TOP_ll B", "dTOP_ll"], table_rows, scroll=True))
    for side, an in (("A", a), ("B", b)):
        if an.pictures:
            body.append(f"<h2>{side}: its worst frames ({html.escape(an.name)})</h2>")
            body.extend(_figures(an))
    return _page(title, body)

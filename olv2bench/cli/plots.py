"""Error analysis commands: ``plot`` (bird's-eye views of frames), ``report`` (an HTML page of one submission,
or two compared) and ``trend`` (metrics across checkpoints)."""

from __future__ import annotations

import argparse
import json
import os
from typing import Any, Dict, List, Optional

from ..bounds import check_pictures, check_resamples
from ..config import EvalConfig
from ..constants import DEFAULT_PROTOCOL, MAX_BOOTSTRAP_RESAMPLES, MAX_PICTURES, PROTOCOL_NAMES
from ..errors import InputError, clip
from ..io._atomic import TEMP_SUFFIX, check_target, os_error, refuse_inputs, write_atomic
from ..tasks import task_spec
from .inputs import (
    POINT_INTERVAL_HELP,
    add_frames_option,
    add_groups_option,
    add_pairing_options,
    add_task_option,
    open_inputs,
    read_selection,
    reading,
)
from .output import write_out
from .progress import progress_bar

__all__ = ["add_parsers", "run_plot", "run_report", "run_trend"]


def add_parsers(sub: Any) -> None:
    """Add the ``plot``, ``report`` and ``trend`` sub-commands to the CLI's sub-parsers."""
    thresholds = EvalConfig().lane_thresholds_m
    threshold_choices = "{" + ",".join(f"{t:g}" for t in thresholds) + "}"
    plot = sub.add_parser("plot", help="draw frames in the bird's-eye view: predictions against the ground truth")
    plot.add_argument("pred", metavar="PRED", help="predictions: submission pickle or Parquet")
    plot.add_argument("gt", metavar="GT", help="ground truth: GT pickle, Parquet, or the dataset's JSON folder")
    which = plot.add_mutually_exclusive_group(required=True)
    which.add_argument("--frame", action="append", metavar="TOKEN",
                       help="a frame, as split/segment/timestamp or its timestamp alone (repeatable)")
    which.add_argument("--segment", metavar="ID", help="every frame of one segment")
    which.add_argument("--worst", type=int, metavar="N", help=f"the N frames with most lane errors (at most {MAX_PICTURES:,})")
    plot.add_argument("--out", required=True, metavar="DIR", help="folder for the PNG files (created if needed)")
    plot.add_argument("--threshold-m", type=float, default=1.0, metavar=threshold_choices,
                      help="lane threshold (metres) of the true/false-positive marks (default 1)")
    plot.add_argument("--protocol", choices=PROTOCOL_NAMES, default=DEFAULT_PROTOCOL.value, help="TOP protocol of the title's numbers")
    add_pairing_options(plot, missing_help="draw GT frames without a prediction as empty")
    plot.add_argument("--split", default=None, help="split to read when GT is the root of a JSON tree")
    plot.add_argument("--point-interval", type=int, default=None, metavar="N",
                      help=POINT_INTERVAL_HELP)
    add_frames_option(plot)

    rep = sub.add_parser("report", help="write an HTML error-analysis page (PRED GT), or compare two (A B GT)")
    rep.add_argument("files", nargs="+", metavar="FILE", help="PRED GT, or A B GT: one or two prediction files, then the ground truth")
    rep.add_argument("--out", required=True, metavar="DIR", help="folder for index.html (created if needed)")
    rep.add_argument("--protocol", choices=PROTOCOL_NAMES, default=DEFAULT_PROTOCOL.value,
                     help="TOP protocol: v1.0 (SMERF era) or v1.1 (current leaderboard; default)")
    rep.add_argument("--worst", type=int, default=8, metavar="N",
                     help=f"frames to picture (default 8; 0 for none; at most {MAX_PICTURES:,})")
    rep.add_argument("--threshold-m", type=float, default=1.0, metavar=threshold_choices,
                     help="lane threshold (metres) of the marks and rankings (default 1)")
    rep.add_argument("--bootstrap", type=int, default=1000, metavar="N",
                     help=f"resamples of a comparison (default 1000; at most {MAX_BOOTSTRAP_RESAMPLES:,})")
    rep.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    add_pairing_options(rep, missing_help="score GT frames without a prediction as empty (warns)")
    rep.add_argument("--jobs", type=int, default=1, metavar="N", help="processes to spread frames over")
    rep.add_argument("--no-f-score", action="store_true", help="skip the F-Score for 3D Lane (its slowest number)")
    rep.add_argument("--split", default=None, help="split to read when GT is the root of a JSON tree")
    rep.add_argument("--point-interval", type=int, default=None, metavar="N",
                     help=POINT_INTERVAL_HELP)
    add_frames_option(rep)
    add_groups_option(rep, needs_breakdown=False)

    trend = sub.add_parser("trend", help="plot each metric across checkpoints (one prediction file each)",
                           usage="olv2bench trend PRED [PRED ...] GT --out PNG [options]")
    trend.add_argument("files", nargs="+", metavar="PRED... GT", help="prediction files, then the ground truth")
    trend.add_argument("--out", required=True, metavar="PNG", help="the chart to write")
    trend.add_argument("--x", dest="x_pattern", default=None, metavar="REGEX",
                       help="regular expression with one group: the checkpoint number in each file name "
                            "(default: the last number in the name, else natural order)")
    trend.add_argument("--protocol", choices=(*PROTOCOL_NAMES, "both"), default=DEFAULT_PROTOCOL.value,
                       help="TOP protocol: v1.0 (SMERF era), v1.1 (current leaderboard; default), or both")
    trend.add_argument("--json", action="store_true", help="print the scores as one JSON object keyed by each file's path as given")
    add_task_option(trend)
    add_pairing_options(trend, missing_help="score GT frames without a prediction as empty (warns)")
    trend.add_argument("--split", default=None, help="split to read when GT is the root of a JSON tree")
    trend.add_argument("--point-interval", type=int, default=None, metavar="N",
                       help=POINT_INTERVAL_HELP)
    add_frames_option(trend)


def _select(tokens: List[tuple], args: argparse.Namespace) -> List[int]:
    if args.segment is not None:
        chosen = [i for i, t in enumerate(tokens) if len(t) > 1 and t[1] == args.segment]
        if not chosen:
            raise InputError(f"no GT frame of segment {args.segment[:100]!r}", source=args.gt)
        return chosen
    chosen = []
    for wanted in args.frame:
        hits = [i for i, t in enumerate(tokens) if "/".join(t) == wanted or t[-1] == wanted]
        if not hits:
            raise InputError(f"no GT frame {wanted[:100]!r} (give split/segment/timestamp or the timestamp)",
                             source=args.gt)
        if len(hits) > 1:
            raise InputError(f"{wanted[:100]!r} names {len(hits)} frames; give split/segment/timestamp", source=args.gt)
        chosen.extend(h for h in hits if h not in chosen)
    return chosen


def _check_out_folder(out: str, page: Optional[str] = None) -> None:
    """Refuse now an ``--out`` folder that could not be made or written, before anything is read or scored.

    ``page`` is a file the command will write inside it (checked as such); without it, the folder is checked
    for taking a new file (:func:`~olv2bench.io._atomic.check_target`, which leaves nothing behind).
    """
    if os.path.isdir(out):
        if page is not None:
            check_target(page)
            return
        folder = out
    else:
        folder = os.path.abspath(out)
        while not os.path.lexists(folder) and os.path.dirname(folder) != folder:
            folder = os.path.dirname(folder)
        if not os.path.isdir(folder):
            shown = "it" if folder == os.path.abspath(out) else clip(folder, 60)
            raise InputError(f"cannot create the folder ({shown} is a file, not a folder)", source=out)
    try:
        check_target(os.path.join(folder, TEMP_SUFFIX))  # the folder (or where it will be made) takes a new entry
    except InputError as err:
        reason = str(err.message)
        reason = reason[len("cannot write ("):-1] if reason.startswith("cannot write (") else reason
        raise InputError(f"cannot write into the folder ({reason})", source=out) from None


def run_plot(args: argparse.Namespace) -> int:
    from ..frames.pairing import pair_frames
    from ..io import open_predictions
    from ..metrics.per_frame import frame_rows, worst_rows
    from ..parallel import evidence_for_pairs
    from ..plots.bev import frame_view, picture_names, require_matplotlib, save_frame_png

    config = EvalConfig(protocol=args.protocol)
    if args.threshold_m not in config.lane_thresholds_m:
        raise InputError(f"--threshold-m must be one of {', '.join(f'{t:g}' for t in config.lane_thresholds_m)}")
    if args.worst is not None and args.worst < 1:
        raise InputError("--worst must be a positive integer")
    if args.worst is not None:
        check_pictures(args.worst, option="worst")
    require_matplotlib()
    _check_out_folder(args.out)
    frames, _ = read_selection(args)
    gt = open_inputs([args.pred], args.gt, task=None, split=args.split, point_interval=args.point_interval,
                     frames=frames)
    _check_frame_views(gt.task, "plot")
    with reading(args.pred):
        pred = open_predictions(args.pred)
    pairs = list(pair_frames(gt, pred, args.allow_missing_frames, args.gt_frames_only))
    k = config.lane_thresholds_m.index(args.threshold_m)
    if args.worst is not None:
        evidence = evidence_for_pairs(pairs, config, (config.protocol,), task=gt.task)
        chosen = worst_rows(frame_rows(evidence, config), k, args.worst)
        ev_of = {i: evidence[i] for i in chosen}
    else:
        chosen = _select([g.token for g, _ in pairs], args)
        if len(chosen) > MAX_PICTURES:
            raise InputError(f"the frames chosen ask for {len(chosen):,} pictures, over the bound of {MAX_PICTURES:,} "
                             "pictures a run (MAX_PICTURES); choose fewer frames")
        ev_of = {}
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the output folder: {exc.strerror or exc}", source=args.out) from None
    names = picture_names([pairs[i][0].token for i in chosen])
    for i, name in zip(chosen, names):
        g, p = pairs[i]
        view = frame_view(g, p, config, args.threshold_m, evidence=ev_of.get(i))
        path = os.path.join(args.out, name)
        refuse_inputs(path, [args.pred, args.gt], "--out folder")
        save_frame_png(view, path)
        tp, fp, fn = view.counts
        write_out(f"{path}: TP {tp} FP {fp} missed {fn} at {args.threshold_m:g} m\n")
    return 0


def run_trend(args: argparse.Namespace) -> int:
    from ..evaluator import evaluate_protocols
    from ..io import open_predictions
    from ..plots.bev import require_matplotlib
    from ..plots.trend import Checkpoint, best_index, checkpoint_order, save_trend_png

    if len(args.files) < 2:
        raise InputError("give at least one prediction file and the ground truth")
    preds, gt_path = args.files[:-1], args.files[-1]
    require_matplotlib()
    try:
        order = checkpoint_order(preds, args.x_pattern)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    frames, _ = read_selection(args)
    # Every checkpoint's task is checked (cheaply) before the GT is read and any checkpoint scored.
    refuse_inputs(args.out, args.files, "--out file")
    check_target(args.out)  # before any checkpoint is scored: a typo in its folder must not cost the run
    gt = open_inputs(preds, gt_path, task=args.task, split=args.split, point_interval=args.point_interval,
                     frames=frames)
    protocols = PROTOCOL_NAMES if args.protocol == "both" else (args.protocol,)
    checkpoints = []
    for path, x in order:
        with reading(path):
            pred = open_predictions(path)
        results = evaluate_protocols(gt, pred, protocols, task=args.task, allow_missing_frames=args.allow_missing_frames,
                                     gt_frames_only=args.gt_frames_only)
        del pred
        checkpoints.append(Checkpoint(path=path, x=x, results=results))
    save_trend_png(checkpoints, args.out)
    names = task_spec(gt.task).metrics
    if args.json:
        payload: Dict[str, Any] = {
            c.path: {"x": c.x, **{p: r.to_dict() for p, r in c.results.items()}} for c in checkpoints
        }  # keyed by the path as given: unique (run1/ckpt_5.pkl and run2/ckpt_5.pkl are two keys)
        write_out(json.dumps(payload, indent=2) + "\n")
        return 0
    shown = [c.path for c in checkpoints]  # as given: unique, where basenames need not be
    width = max([32] + [len(s) for s in shown])
    for proto in protocols:
        best = {n: best_index([c.results[proto][n] for c in checkpoints]) for n in names}
        write_out(f"protocol {proto} (* best)\n")
        write_out(f"{'checkpoint':<{width}} {'x':>8} " + " ".join(f"{n:>9}" for n in names) + "\n")
        for i, c in enumerate(checkpoints):
            cells = " ".join(f"{c.results[proto][n]:>8.4f}{'*' if best[n] == i else ' '}" for n in names)
            write_out(f"{shown[i]:<{width}} {c.x:>8g} {cells}\n")
    write_out(f"wrote {args.out}\n")
    return 0


def run_report(args: argparse.Namespace) -> int:
    from ..analysis.report import analyse, compare, render_analysis, render_comparison
    from ..io import open_predictions

    if len(args.files) not in (2, 3):
        raise InputError("give PRED GT, or A B GT")
    config = EvalConfig(protocol=args.protocol, f_score=not args.no_f_score)
    if args.threshold_m not in config.lane_thresholds_m:
        raise InputError(f"--threshold-m must be one of {', '.join(f'{t:g}' for t in config.lane_thresholds_m)}")
    if args.worst < 0 or args.bootstrap < 1:
        raise InputError("--worst must be >= 0 and --bootstrap >= 1")
    if args.seed < 0:
        raise InputError(f"--seed must be 0 or more (a non-negative integer), got {args.seed}")
    check_pictures(args.worst, option="worst")
    if len(args.files) == 3:
        check_resamples(args.bootstrap, 0, option="bootstrap")
    if args.worst:
        from ..plots.bev import require_matplotlib

        require_matplotlib()
    page_path = os.path.join(args.out, "index.html")
    refuse_inputs(page_path, args.files, "--out folder")
    _check_out_folder(args.out, page_path)
    frames, groups = read_selection(args)
    if groups is not None and len(args.files) == 3:
        raise InputError("--groups adds a table of the groups to the page of one PRED; give PRED GT")
    # Both files' tasks are checked (cheaply) before the GT is read and A is scored.
    gt = open_inputs(args.files[:-1], args.files[-1], task=None, split=args.split, point_interval=args.point_interval,
                     frames=frames)
    _check_frame_views(gt.task, "report")
    if len(args.files) == 3:
        check_resamples(args.bootstrap, len(gt.frames), option="bootstrap")
    preds = []
    for path in args.files[:-1]:
        with reading(path):
            preds.append(open_predictions(path))
    common = dict(threshold_m=args.threshold_m, allow_missing_frames=args.allow_missing_frames,
                  gt_frames_only=args.gt_frames_only, jobs=args.jobs,
                  progress=progress_bar("pictures", unit="pictures"))
    if len(preds) == 1:
        page = render_analysis(analyse(gt, preds[0], config, worst=args.worst, groups=groups, **common))
    else:
        page = render_comparison(compare(gt, preds[0], preds[1], config, resamples=args.bootstrap, seed=args.seed,
                                         worst=args.worst, **common))
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as exc:
        raise os_error(exc, args.out, "cannot create the folder") from None
    write_atomic(page_path, page.encode("utf-8", "backslashreplace"))  # a lone surrogate of a token shown as \udcff
    write_out(f"wrote {page_path}\n")
    return 0


def _check_frame_views(task: str, command: str) -> None:
    """Refuse a task whose frames the bird's-eye plots and the report cannot show (:attr:`TaskSpec.frame_views`)."""
    if not task_spec(task).frame_views:
        raise InputError(f"olv2bench {command} draws and analyses lane frames; the {task} task's frames are not "
                         "of those (score them with olv2bench score)")

"""The ``olv2bench`` command line. The only module that prints."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import warnings
from typing import Any, Dict, Optional, Sequence

from .._version import __version__
from ..config import Task, task_metrics
from ..errors import InputError
from .table import format_table

__all__ = ["main"]

EXIT_OK, EXIT_REGRESSION, EXIT_INPUT = 0, 1, 2
EXIT_INTERNAL = 3
#: Metric names ``check --metrics`` accepts (every task's).
CHECK_METRICS = tuple(dict.fromkeys(m for t in Task for m in task_metrics(t)))


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="olv2bench",
        description="The OpenLane-V2 lane-topology metrics (DET_l, DET_t, TOP_ll, TOP_lt, OLS), exact and fast.",
    )
    parser.add_argument("--version", action="version", version=f"olv2bench {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    score = sub.add_parser("score", help="score predictions against ground truth")
    score.add_argument("pred", metavar="PRED", help="predictions: submission pickle (.pkl) or Parquet (.parquet)")
    score.add_argument("gt", metavar="GT", help="ground truth: GT pickle, Parquet, or the dataset's JSON folder")
    score.add_argument("--protocol", choices=("v1.0", "v1.1", "both"), default="v1.1",
                       help="TOP protocol: v1.0 (SMERF era), v1.1 (current leaderboard; default), or both")
    score.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    score.add_argument("--task", choices=("centerline", "lanesegment"), default=None,
                       help="insist on a task (default: read from the files; lane segments give DET_a and OLUS)")
    score.add_argument("--allow-missing-frames", action="store_true",
                       help="score GT frames without a prediction as empty predictions (warns)")
    score.add_argument("--tie-order", choices=("kit", "stable"), default="kit",
                       help="order of tied confidences: as the official kit (default) or input order")
    score.add_argument("--jobs", type=int, default=1, metavar="N", help="processes to spread frames over (default 1)")
    score.add_argument("--split", default=None, help="split to read when GT is the root of a JSON tree")
    score.add_argument("--point-interval", type=int, default=None, metavar="N",
                       help="keep every N-th GT lane point from a JSON tree (default: 20 for val/test, 1 for train)")

    conv = sub.add_parser("convert", help="convert between submission/GT pickles, Parquet and the JSON tree")
    conv.add_argument("src", metavar="IN", help="a .pkl submission or GT, a .parquet file, or a JSON-tree folder")
    conv.add_argument("dst", metavar="OUT", help="the output: a .parquet or a .pkl file")
    conv.add_argument("--keep-all-edges", action="store_true",
                      help="keep every topology entry, not only those above 0.5 (which alone can change TOP)")
    conv.add_argument("--split", default=None, help="split to read when IN is the root of a JSON tree")
    conv.add_argument("--point-interval", type=int, default=None, metavar="N",
                      help="keep every N-th GT lane point from a JSON tree (default: 20 for val/test, 1 for train)")

    chk = sub.add_parser("check", help="fail (exit 1) when a metric dropped below a baseline result")
    chk.add_argument("result", metavar="RESULT.json", help="what 'olv2bench score --json' printed")
    chk.add_argument("--baseline", required=True, metavar="BASELINE.json", help="the reference result")
    chk.add_argument("--tolerance", action="append", metavar="T|METRIC=T",
                     help="allowed drop, for all metrics or one (repeatable; default 0)")
    chk.add_argument("--metrics", nargs="+", choices=list(CHECK_METRICS), default=None,
                     help="metrics to check (default: all of the task's: five, six for lane segments)")
    chk.add_argument("--github", action="store_true", help="print regressions as GitHub Actions error annotations")

    lb = sub.add_parser("leaderboard", help="score every entry of a leaderboard folder and render its tables")
    lb.add_argument("folder", metavar="FOLDER", help="a folder with manifest.json (see leaderboard/README.md)")
    lb.add_argument("--bootstrap", type=int, default=None, metavar="N", help="resamples (default: manifest, else 1000)")
    lb.add_argument("--seed", type=int, default=None, help="bootstrap seed (default: manifest, else 0)")
    lb.add_argument("--no-cache", action="store_true", help="rescore every entry")
    return parser


def _check(args: argparse.Namespace) -> int:
    from .check import find_regressions, load_result, parse_tolerances

    current = load_result(args.result)
    baseline = load_result(args.baseline)
    metrics = args.metrics or list(next(iter(baseline.values())))
    tolerances = parse_tolerances(args.tolerance, metrics)
    regressions = find_regressions(current, baseline, metrics, tolerances)
    for r in regressions:
        if args.github:
            sys.stdout.write(f"::error title=olv2bench regression::{r.line()}\n")
        else:
            sys.stdout.write(r.line() + "\n")
    if not regressions:
        checked = ", ".join(p for p in baseline if p in current)
        sys.stdout.write(f"no regression ({len(metrics)} metric(s), protocol {checked})\n")
        return EXIT_OK
    return EXIT_REGRESSION


def _leaderboard(args: argparse.Namespace) -> int:
    from ..leaderboard.run import run_leaderboard

    report = run_leaderboard(args.folder, bootstrap=args.bootstrap, seed=args.seed, use_cache=not args.no_cache,
                             log=lambda line: sys.stderr.write(f"olv2bench: {line}\n"))
    sys.stdout.write(report + "\n")
    return EXIT_OK


def _progress(label: str):
    """A one-line progress bar on stderr (only on a terminal)."""
    if not sys.stderr.isatty():
        return None

    def show(done: int, total: int) -> None:
        width = 30
        filled = int(width * done / max(total, 1))
        sys.stderr.write(f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} frames")
        if done >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show


def _convert(args: argparse.Namespace) -> int:
    from ..io.convert import convert

    kind, n = convert(args.src, args.dst, keep_all_edges=args.keep_all_edges, split=args.split,
                      point_interval=args.point_interval, progress=_progress("converting"))
    sys.stderr.write(f"olv2bench: wrote {n} {kind.replace('_', ' ')} frame(s) to {args.dst}\n")
    return EXIT_OK


def _score(args: argparse.Namespace) -> int:
    from ..evaluator import evaluate_protocols
    from ..io import open_ground_truth, open_predictions

    if args.jobs < 1:
        raise InputError(f"--jobs must be a positive integer, got {args.jobs}")
    if args.task is None and os.path.isdir(args.gt):
        # A JSON tree holds both tasks' files: read the predictions' task.
        pred = open_predictions(args.pred)
        gt = open_ground_truth(args.gt, split=args.split, point_interval=args.point_interval, task=pred.task)
    else:
        gt = open_ground_truth(args.gt, split=args.split, point_interval=args.point_interval, task=args.task)
        pred = open_predictions(args.pred)
    protocols = ("v1.0", "v1.1") if args.protocol == "both" else (args.protocol,)
    results = evaluate_protocols(
        gt, pred, protocols, tie_order=args.tie_order, allow_missing_frames=args.allow_missing_frames, jobs=args.jobs,
        task=args.task,
    )
    if args.json:
        if args.protocol == "both":
            payload: Dict[str, Any] = {p: r.to_dict() for p, r in results.items()}
        else:
            payload = results[args.protocol].to_dict()
        sys.stdout.write(json.dumps(payload, indent=2) + "\n")
    else:
        sys.stdout.write(format_table(list(results.values())) + "\n")
    return EXIT_OK


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    sys.stderr.write(f"olv2bench: warning: {message}\n")


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command line; returns the exit code."""
    parser = _parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING, format="olv2bench: %(message)s")
    warnings.showwarning = _show_warning
    handlers = {"score": _score, "convert": _convert, "check": _check, "leaderboard": _leaderboard}
    try:
        return handlers[args.command](args)
    except InputError as err:
        sys.stderr.write(f"olv2bench: error: {err}\n")
        return EXIT_INPUT
    except KeyboardInterrupt:
        sys.stderr.write("olv2bench: interrupted\n")
        return 130
    except Exception as exc:  # never a traceback for users; --debug shows it
        if args.debug:
            raise
        sys.stderr.write(f"olv2bench: internal error: {type(exc).__name__}: {exc} (rerun with --debug for details)\n")
        return EXIT_INTERNAL


def entry() -> None:
    """The console script: :func:`main`, then a fast exit.

    A scored split leaves millions of small objects behind; freeing them one
    by one at interpreter exit costs a noticeable share of a short run, and
    nothing needs it. Output is flushed first; no olv2bench code registers
    exit handlers.
    """
    code = main()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

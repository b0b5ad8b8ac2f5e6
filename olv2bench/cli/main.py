"""The ``olv2bench`` command line. The only module that prints."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import warnings
from typing import Any, Dict, List, NoReturn, Optional, Sequence

from .._version import __version__
from ..config import Breakdowns, EvalConfig
from ..constants import DEFAULT_PROTOCOL, JOBS_PER_CPU, MAX_BOOTSTRAP_RESAMPLES, PROTOCOL_NAMES
from ..errors import InputError, clip, one_line, printable_lines, quote
from ..evaluator import OLV2BenchWarning
from ..io._atomic import refuse_inputs
from ..table import format_breakdowns, format_table
from . import plots
from .check import CHECK_METRIC_NAMES
from .inputs import (
    POINT_INTERVAL_HELP,
    add_frames_option,
    add_groups_option,
    add_task_option,
    check_order,
    open_inputs,
    read_selection,
    reading,
)
from .output import stdout_closed, write_err, write_out
from .progress import progress_bar

__all__ = ["main"]

EXIT_OK, EXIT_REGRESSION, EXIT_INPUT = 0, 1, 2
EXIT_INTERNAL = 3

#: Characters of a warning shown on one line.
_MAX_WARNING_CHARS = 600


class _Parser(argparse.ArgumentParser):
    """argparse's parser whose usage errors are escaped: they quote the command line (a stranger's file name)."""

    def error(self, message: str) -> NoReturn:
        super().error(printable_lines(message))


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="olv2bench",
        description="The OpenLane-V2 lane-topology metrics (DET_l, DET_t, TOP_ll, TOP_lt, OLS and the F-score; for lane "
                    "segments DET_a and OLUS), exact and fast.",
    )
    parser.add_argument("--version", action="version", version=f"olv2bench {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    score = sub.add_parser("score", help="score predictions against ground truth",
                           usage="olv2bench score PRED [PRED ...] GT [options]")
    score.add_argument("paths", nargs="+", metavar="PRED... GT",
                       help="one or more prediction files (submission pickle .pkl or Parquet .parquet), then the "
                            "ground truth (GT pickle, Parquet, or the dataset's JSON folder), read once for all")
    score.add_argument("--protocol", choices=(*PROTOCOL_NAMES, "both"), default=DEFAULT_PROTOCOL.value,
                       help="TOP protocol: v1.0 (SMERF era), v1.1 (current leaderboard; default), or both")
    score.add_argument("--json", action="store_true",
                       help="print one JSON object on stdout (with several PRED files: one per file, keyed by "
                            "the file name as given)")
    add_task_option(score)
    score.add_argument("--allow-missing-frames", action="store_true",
                       help="score GT frames without a prediction as empty predictions (warns)")
    score.add_argument("--gt-frames-only", action="store_true",
                       help="score a prediction file that covers more frames than GT on GT's frames only, and "
                            "say how many were left out (without it, extra frames are an error)")
    score.add_argument("--tie-order", choices=("kit", "stable"), default="kit",
                       help="order of tied confidences: as the official kit (default) or input order")
    score.add_argument("--jobs", type=int, default=1, metavar="N",
                       help=f"processes to spread frames over (default 1; at most {JOBS_PER_CPU} per CPU)")
    score.add_argument("--split", default=None, help="split to read when GT is the root of a JSON tree")
    score.add_argument("--point-interval", type=int, default=None, metavar="N",
                       help=POINT_INTERVAL_HELP)
    score.add_argument("--breakdown", default=None, metavar="PARTS",
                       help="also score parts, comma-separated: close-far (SMERF's |x| split), intersection "
                            "(needs the GT flag is_intersection_or_connector), segment, group (needs --groups)")
    score.add_argument("--close-far-x-m", type=float, default=None, metavar="M",
                       help="close/far limit in metres (default 25)")
    score.add_argument("--no-f-score", action="store_true",
                       help="skip the F-Score for 3D Lane (not part of OLS; the slowest number to compute)")
    score.add_argument("--per-frame", default=None, metavar="FILE",
                       help="write one row a frame (counts, true positives, TOP means) to FILE (.csv or .parquet)")
    add_frames_option(score)
    add_groups_option(score)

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
    chk.add_argument("--metrics", nargs="+", choices=list(CHECK_METRIC_NAMES), default=None, metavar="METRIC",
                     help=f"metrics to check, among {', '.join(CHECK_METRIC_NAMES)} (default: all of the task's: "
                          "the five and F_score, six for lane segments)")
    chk.add_argument("--protocol", choices=(*PROTOCOL_NAMES, "both"), default=None,
                     help="check only this protocol (default: every protocol of the baseline, which the result "
                          "must hold too)")
    chk.add_argument("--github", action="store_true",
                     help="print regressions, improvements, warnings and exit-2 errors as GitHub Actions annotations")
    chk.add_argument("--allow-different-gt", action="store_true",
                     help="compare even when the results' ground truth (frames, split, point interval, counts) or "
                          "configuration differ (each difference is printed as a warning)")

    lb = sub.add_parser("leaderboard", help="score every entry of a leaderboard folder and render its tables")
    lb.add_argument("folder", metavar="FOLDER", help="a folder with manifest.json (see leaderboard/README.md)")
    lb.add_argument("--bootstrap", type=int, default=None, metavar="N",
                    help=f"resamples (default: manifest, else 1000; at most {MAX_BOOTSTRAP_RESAMPLES:,})")
    lb.add_argument("--seed", type=int, default=None, help="bootstrap seed (default: manifest, else 0)")
    lb.add_argument("--no-cache", action="store_true", help="rescore every entry")
    plots.add_parsers(sub)
    return parser


def _gh(text: str) -> str:
    """A value for a GitHub Actions workflow command."""
    return text.replace("%", "%25").replace("\r", "%0D").replace("\n", "%0A")


def _warn_line(text: str, github: bool) -> None:
    if github:
        write_out(f"::warning title=olv2bench::{_gh(text)}\n")
    else:
        write_err(f"olv2bench: warning: {text}\n")


def _check(args: argparse.Namespace) -> int:
    from .check import check_metrics, compare, incomparabilities, load_result, parse_tolerances

    parse_tolerances(args.tolerance, args.metrics or [])  # a bad --tolerance fails before any file is read
    current = load_result(args.result)
    baseline = load_result(args.baseline)
    metrics = args.metrics or list(check_metrics(next(iter(baseline.values())).task))  # the task's metrics
    tolerances = parse_tolerances(args.tolerance, metrics)
    protocols = None if args.protocol is None else (PROTOCOL_NAMES if args.protocol == "both" else (args.protocol,))
    comparison = compare(current, baseline, metrics, tolerances, protocols)
    for proto in comparison.protocols:
        for name, block in ((args.result, current[proto]), (args.baseline, baseline[proto])):
            if block.ground_truth is None:
                _warn_line(
                    f"{clip(name)}: records no ground-truth identity (written by an olv2bench that did not); "
                    f"compared ({proto}) without checking that both results scored the same frames; rescore it to "
                    "record one", args.github)
        diffs = incomparabilities(current[proto], baseline[proto])
        if diffs and not args.allow_different_gt:
            raise InputError(
                f"the result and the baseline are not comparable ({proto}): " + "; ".join(diffs)
                + " (--allow-different-gt compares them anyway)"
            )
        for d in diffs:
            _warn_line(f"compared although not comparable ({proto}): {d}", args.github)
    for w in comparison.warnings:
        _warn_line(w, args.github)
    for r in comparison.regressions:
        write_out(f"::error title=olv2bench regression::{_gh(r.line())}\n" if args.github else r.line() + "\n")
    for r in comparison.improvements:
        write_out(f"::notice title=olv2bench improvement::{_gh(r.line())}\n" if args.github else r.line() + "\n")
    if comparison.regressions:
        return EXIT_REGRESSION
    gains = len(comparison.improvements)
    parts = f" and {comparison.parts} breakdown part(s)" if comparison.parts else ""
    write_out(f"no regression ({len(comparison.checked)} metric(s){parts}, protocol {', '.join(comparison.protocols)})"
         + (f"; {gains} improvement(s) beyond the tolerance" if gains else "") + "\n")
    return EXIT_OK


def _leaderboard(args: argparse.Namespace) -> int:
    from ..leaderboard.run import run_leaderboard

    def log(line: str) -> None:  # progress: on a terminal only
        if sys.stderr.isatty():
            write_err(f"olv2bench: {line}\n")

    def warn(line: str) -> None:  # the run's warnings: on stderr, as every warning
        write_err(f"olv2bench: warning: {line}\n")

    report = run_leaderboard(args.folder, bootstrap=args.bootstrap, seed=args.seed, use_cache=not args.no_cache,
                             log=log, warn=warn)
    write_out(report + "\n")
    return EXIT_OK


#: Scoring fewer frames than this is too quick to deserve a progress bar.
_PROGRESS_MIN_FRAMES = 500


def _convert(args: argparse.Namespace) -> int:
    from ..io import require_regular_file
    from ..io.convert import convert

    if not os.path.isdir(args.src):
        require_regular_file(args.src)  # a FIFO would block the reader
    with reading(args.src):
        kind, n = convert(args.src, args.dst, keep_all_edges=args.keep_all_edges, split=args.split,
                          point_interval=args.point_interval, progress=progress_bar("converting"))
    write_err(f"olv2bench: wrote {n} {kind.replace('_', ' ')} frame(s) to {clip(args.dst)}\n")
    return EXIT_OK


def _score(args: argparse.Namespace) -> int:
    from ..evaluator import evaluate_protocols
    from ..io import open_predictions, require_regular_file
    from ..parallel import check_jobs

    if len(args.paths) < 2:
        raise InputError("expected one or more PRED files and then GT, got one path")
    *preds, gt_path = args.paths
    check_jobs(args.jobs)
    check_order(preds, gt_path)
    seen = set()
    for p in preds:  # every PRED path before the GT is read: a typo fails at once
        if p in seen:
            raise InputError("is given twice as PRED", source=p)
        seen.add(p)
        require_regular_file(p)
    if args.per_frame:
        if len(preds) > 1:
            raise InputError("--per-frame writes the frames of one PRED file; give one")
        refuse_inputs(args.per_frame, args.paths, "--per-frame file")
        from ..io.frame_table import check_frame_table_path

        check_frame_table_path(args.per_frame)  # a typo in its name or folder must not cost the run
    frames, groups = read_selection(args)  # small files read first: a bad line fails before the GT is read
    # Every PRED's task is checked (cheaply) before the GT is read and any PRED scored.
    gt = open_inputs(preds, gt_path, task=args.task, split=args.split, point_interval=args.point_interval,
                     frames=frames)
    if args.split is not None and not os.path.isdir(gt_path):
        held = sorted({t[0] for t in gt.frames})
        if held != [args.split]:  # a file holds its split: never score another one silently
            raise InputError(f"--split {quote(args.split, 40)} does not match the split(s) this file holds "
                             f"({clip(', '.join(held), 60)})", source=gt_path)
    if args.point_interval is not None and gt.point_interval is None:
        write_err(f"olv2bench: warning: {clip(gt_path)}: --point-interval applies to a JSON tree only; this "
                         "file stores its lane points as they are scored\n")
    protocols = PROTOCOL_NAMES if args.protocol == "both" else (args.protocol,)
    try:
        breakdowns = Breakdowns.parse(args.breakdown, args.close_far_x_m)
    except ValueError as exc:
        raise InputError(f"--breakdown / --close-far-x-m: {exc}") from None
    if args.close_far_x_m is not None and not breakdowns.close_far:
        raise InputError("--close-far-x-m needs --breakdown close-far")
    if groups is not None and not breakdowns.group:
        raise InputError("--groups needs --breakdown group")
    payloads: Dict[str, Any] = {}
    tables: List[str] = []  # printed once every PRED file was read and scored: a damaged last file prints nothing
    for path in preds:
        with reading(path):
            pred = open_predictions(path)
        results = evaluate_protocols(
            gt, pred, protocols, config=EvalConfig(tie_order=args.tie_order, f_score=not args.no_f_score),
            allow_missing_frames=args.allow_missing_frames,
            gt_frames_only=args.gt_frames_only, jobs=args.jobs,
            progress=progress_bar("scoring", min_total=_PROGRESS_MIN_FRAMES), breakdowns=breakdowns, task=args.task,
            groups=groups,
        )
        del pred
        if args.per_frame:
            from ..io.frame_table import write_frame_table
            from ..result import frame_table

            n = write_frame_table(frame_table(list(results.values())), args.per_frame)
            write_err(f"olv2bench: wrote {n} frame row(s) to {clip(args.per_frame)}\n")
        if args.json:
            if args.protocol == "both":
                payloads[path] = {p: r.to_dict() for p, r in results.items()}
            else:
                payloads[path] = results[args.protocol].to_dict()
        else:
            header = f"== {one_line(path)}\n" if len(preds) > 1 else ""
            table = format_table(list(results.values()))
            if breakdowns:
                table += "\n\n" + format_breakdowns(list(results.values()))
            tables.append(header + table + "\n")
    if tables:
        write_out("".join(tables))
    if args.json:
        payload = payloads[preds[0]] if len(preds) == 1 else payloads
        write_out(json.dumps(payload, indent=2) + "\n")
    return EXIT_OK


def _flag(option: str) -> str:
    """The flag of an API option: ``allow_missing_frames=True`` -> ``--allow-missing-frames``, ``split=NAME`` -> ``--split NAME``."""
    name, _, value = option.partition("=")
    flag = "--" + name.replace("_", "-")
    return flag if value in ("", "True") else f"{flag} {value}"


def _subparsers(parser: argparse.ArgumentParser) -> Dict[str, argparse.ArgumentParser]:
    """Each sub-command's parser, by name."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _flag_style(parser: argparse.ArgumentParser, command: str) -> Any:
    """:func:`_flag`, for hints of ``command``: a flag it does not accept names the commands that do."""
    parsers = _subparsers(parser)
    accepted = set(parsers[command]._option_string_actions) if command in parsers else set()

    def style(option: str) -> str:
        text = _flag(option)
        flag = text.split(" ", 1)[0]
        if flag in accepted:
            return text
        owners = [name for name, p in parsers.items() if flag in p._option_string_actions]
        return f"{text} (an option of {' and '.join('olv2bench ' + o for o in owners) or 'the API'})"

    return style


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    write_err(f"olv2bench: warning: {clip(message, _MAX_WARNING_CHARS)}\n")


def _os_message(exc: OSError) -> str:
    """``file: what is wrong`` for an operating-system error."""
    name = exc.filename2 if exc.filename2 is not None else exc.filename
    what = exc.strerror or str(exc) or type(exc).__name__
    if name is not None:
        return f"{clip(os.fsdecode(name) if isinstance(name, bytes) else name)}: {clip(what)}"
    return clip(what)


class _LineFormatter(logging.Formatter):
    """Log records as the command line writes every line: control characters escaped."""

    def format(self, record: logging.LogRecord) -> str:
        return one_line(super().format(record))


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command line; returns the exit code."""
    parser = _parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # an unknown option: the sub-command's usage, not the top level's
        sub = _subparsers(parser).get(getattr(args, "command", None) or "")
        (sub or parser).error(f"unrecognized arguments: {' '.join(extra)}")
    # Logging and warning display are set for this call only, so that main() can run in-process too.
    logger = logging.getLogger("olv2bench")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_LineFormatter("olv2bench: %(message)s"))
    old_level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG if args.debug else logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default", OLV2BenchWarning)
            warnings.showwarning = _show_warning
            return _run(args, _flag_style(parser, args.command))
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)


def _run(args: argparse.Namespace, flag_style: Any = _flag) -> int:
    handlers = {"score": _score, "convert": _convert, "check": _check, "leaderboard": _leaderboard,
                "plot": plots.run_plot, "report": plots.run_report, "trend": plots.run_trend}
    # Exit 2 for every input or environment problem, one line each; exit 3 only for bugs.
    github = bool(getattr(args, "github", False))  # check --github: its errors are annotations too
    if stdout_closed() and args.command != "convert":  # before any work: its results could not be printed
        return _fail("standard output: is closed; there is nowhere to print the output")
    try:
        return handlers[args.command](args)
    except InputError as err:
        return _fail(err.render(flag_style), github)
    except OSError as exc:  # a missing folder, a full disk, a permission, ... where a reader did not say
        return _fail(_os_message(exc), github)
    except UnicodeEncodeError as exc:  # text UTF-8 cannot hold (a lone surrogate) on its way out
        return _fail(f"cannot write text that UTF-8 cannot hold ({clip(exc)})", github)
    except UnicodeError as exc:
        return _fail(f"an input is not valid UTF-8 text ({clip(exc)})", github)
    except RecursionError:
        return _fail("an input is nested too deeply to be read", github)
    except MemoryError:
        return _fail("not enough memory to read the input", github)
    except KeyboardInterrupt:
        write_err("olv2bench: interrupted\n")
        return 130
    except Exception as exc:  # never a traceback for users; --debug shows it
        if args.debug:
            raise
        write_err(f"olv2bench: internal error: {type(exc).__name__}: {clip(exc, 200)} "
                         "(rerun with --debug for details)\n")
        return EXIT_INTERNAL


def _fail(line: str, github: bool = False) -> int:
    """The one error line on stderr (and, for ``check --github``, as a GitHub Actions annotation on stdout)."""
    if github:
        try:
            write_out(f"::error title=olv2bench::{_gh(line)}\n")
        except InputError:
            pass  # stdout is gone; the line still goes to stderr
    write_err(f"olv2bench: error: {line}\n")
    return EXIT_INPUT


def entry() -> None:
    """The console script: :func:`main`, then a fast exit.

    A scored split leaves millions of small objects behind; freeing them one
    by one at interpreter exit costs a noticeable share of a short run, and
    nothing needs it. Output is flushed first; no olv2bench code registers
    exit handlers.
    """
    try:
        code = main()
    except KeyboardInterrupt:  # a Ctrl-C outside a command's own handling (while the arguments are parsed)
        write_err("olv2bench: interrupted\n")
        code = 130
    try:
        for stream in (sys.stdout, sys.stderr):
            if stream is not None:  # None: closed when the process started
                stream.flush()
    except (OSError, ValueError):
        pass
    finally:
        os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

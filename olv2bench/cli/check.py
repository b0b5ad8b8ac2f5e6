"""Regression checks for CI: compare a result with a baseline result.

Both are what ``olv2bench score --json`` prints: one protocol's object, or
``{"v1.0": {...}, "v1.1": {...}}`` from ``--protocol both``.

Two results are compared only when they are results of the same experiment:
the same ground truth (frame count, digest of the frame tokens, splits,
point interval, GT lane and traffic-element counts) and the same
configuration (tie order, thresholds, ...). Results written by an olv2bench
that did not record the ground truth's identity are compared with a warning
that says so (refusing them would break every existing CI baseline at the
upgrade; the warning asks for a rescore).

The check covers everything the baseline holds: each of its protocols (unless
restricted to some on purpose) and each of its breakdown parts must be in the
result too, or the two are refused; the centerline task's ``F_score`` is
checked like the other numbers where both results hold it, and a warning
names the side that does not (scored without the ``[fscore]`` extra).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from typing import Any, Dict, List, Mapping, Optional, Sequence

from ..constants import (
    COUNT_GT_AREAS,
    COUNT_GT_LANE_SEGMENTS,
    COUNT_GT_LANES,
    COUNT_GT_TRAFFIC_ELEMENTS,
    FSCORE_KEY,
    Protocol,
)
from ..errors import InputError, clip, quote
from ..frames.tasks import DEFAULT_TASK
from ..io.limits import read_regular_file
from ..tasks import TASKS, task_spec

__all__ = [
    "Change",
    "Regression",
    "ResultBlock",
    "Comparison",
    "CHECK_METRIC_NAMES",
    "MAX_RESULT_BYTES",
    "check_metrics",
    "load_result",
    "parse_tolerances",
    "incomparabilities",
    "compare",
    "find_regressions",
]

PROTOCOLS = tuple(p.value for p in Protocol)
#: A result file larger than this is refused unread (``score --json`` writes a few kilobytes).
MAX_RESULT_BYTES = 4 << 20
#: Differences below this are rounding, never a change.
_EPS = 1e-12
#: GT counts that belong to the ground truth's identity.
_GT_COUNTS = (COUNT_GT_LANES, COUNT_GT_LANE_SEGMENTS, COUNT_GT_AREAS, COUNT_GT_TRAFFIC_ELEMENTS)
_SHA256 = re.compile(r"[0-9a-f]{64}")


def check_metrics(task: str) -> tuple:
    """The numbers ``check`` compares for a task: the task's metrics, and the centerline task's ``F_score``."""
    spec = task_spec(task)
    return spec.metrics + (FSCORE_KEY,) if spec.f_score else spec.metrics


#: Every name ``check --metrics`` accepts (every task's, each once).
CHECK_METRIC_NAMES = tuple(dict.fromkeys(m for t in TASKS for m in check_metrics(t)))
#: Why a result has no F-score (``score`` without SciPy, or with ``--no-f-score``).
_NO_FSCORE = "scored without the F-score: install olv2bench[fscore] (SciPy) and rescore without --no-f-score"


@dataclasses.dataclass(frozen=True)
class Change:
    """A metric that moved by more than its tolerance (down: a regression; up: an improvement)."""

    protocol: str
    metric: str
    baseline: float
    current: float
    tolerance: float
    part: str = ""

    @property
    def delta(self) -> float:
        return self.current - self.baseline

    @property
    def improved(self) -> bool:
        return self.delta > 0

    def line(self) -> str:
        what = "improved" if self.improved else "dropped"
        where = f"{self.protocol}, breakdown part {self.part}" if self.part else self.protocol
        text = (f"{self.metric} ({where}) {what}: baseline {self.baseline:.6f}, now {self.current:.6f}, "
                f"delta {self.delta:+.6f} (tolerance {self.tolerance:g})")
        if self.improved:
            text += "; refresh the baseline if this is intended"
        return text


#: The name a drop had before improvements were reported too.
Regression = Change


@dataclasses.dataclass(frozen=True)
class ResultBlock:
    """One protocol's result as read from a ``score --json`` file.

    Attributes
    ----------
    protocol : str
    metrics : dict of str to float
        The task's numbers (five; six for lane segments), all finite, and the
        centerline task's ``F_score`` where the file holds it as a number.
    config : dict or None
        The configuration, None when the file does not record it.
    ground_truth : dict or None
        The ground truth's identity (``frames``, ``tokens_sha256``, ``splits``,
        ``point_interval``, and the ``frames_sha256`` / ``groups_sha256`` of
        a frame list and a group map, None where unused), None when the file
        does not record it.
    gt_counts : dict of str to int
        GT lanes and traffic elements, where recorded.
    version : str
        The olv2bench that wrote it ("" if unknown).
    task : str
        ``"centerline"`` or ``"lanesegment"``.
    breakdowns : dict of str to dict of str to float
        Each breakdown part's numbers (the task's metrics), where recorded.
    """

    protocol: str
    metrics: Dict[str, float]
    config: Optional[Dict[str, Any]]
    ground_truth: Optional[Dict[str, Any]]
    gt_counts: Dict[str, int]
    version: str = ""
    task: str = DEFAULT_TASK
    breakdowns: Dict[str, Dict[str, float]] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Comparison:
    """What :func:`compare` found.

    Attributes
    ----------
    protocols : list of str
        The protocols compared.
    regressions, improvements : list of Change
    warnings : list of str
        Numbers that could not be compared (an F-score one side does not hold).
    parts : int
        Breakdown parts compared (per protocol).
    checked : list of str
        The metrics compared under at least one protocol (an F-score neither side holds is not among them).
    """

    protocols: List[str]
    regressions: List[Change]
    improvements: List[Change]
    warnings: List[str] = dataclasses.field(default_factory=list)
    parts: int = 0
    checked: List[str] = dataclasses.field(default_factory=list)


def _read_json(source: str) -> Any:
    """The JSON value in ``source``: a regular UTF-8 file of at most :data:`MAX_RESULT_BYTES`."""
    raw = read_regular_file(source, MAX_RESULT_BYTES, "result (what 'olv2bench score --json' prints)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"is not UTF-8 text (byte {exc.start})", source=source) from None
    try:
        return json.loads(text)
    except RecursionError:
        raise InputError("is nested too deeply to be a result", source=source) from None
    except ValueError as exc:
        raise InputError(f"is not valid JSON ({clip(exc)})", source=source) from None


def _number(value: Any, source: str, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"expected a number, got {quote(value, 40)}", source=source, field=field)
    try:
        v = float(value)
    except OverflowError:  # a huge JSON integer
        v = math.inf
    if not math.isfinite(v):
        raise InputError(f"is {v}: a result with a non-finite metric cannot be compared", source=source, field=field)
    return v


def _unit(value: Any, source: str, field: str) -> float:
    """A metric: a finite number in [0, 1] (every metric is a mean of scores in [0, 1])."""
    v = _number(value, source, field)
    if not 0.0 <= v <= 1.0:
        raise InputError(f"is {v!r}, outside [0, 1]: not a result olv2bench wrote", source=source, field=field)
    return v


def _parts(value: Any, task: str, source: str, field: str) -> Dict[str, Dict[str, float]]:
    """Each breakdown part's numbers (``score --breakdown``), ``{}`` where none are recorded."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise InputError(f"expected an object, got {type(value).__name__}", source=source, field=field)
    out: Dict[str, Dict[str, float]] = {}
    for name, part in value.items():
        where = f"{field}.{clip(name, 40)}"
        if not isinstance(part, dict):
            raise InputError(f"expected a breakdown part, got {type(part).__name__}", source=source, field=where)
        numbers = {}
        for m in task_spec(task).metrics:
            if m not in part:
                raise InputError(f"missing {m!r}", source=source, field=f"{where}.{m}")
            numbers[m] = _unit(part[m], source, f"{where}.{m}")
        out[name] = numbers
    return out


def _identity(value: Any, source: str, field: str) -> Optional[Dict[str, Any]]:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise InputError(f"expected an object, got {type(value).__name__}", source=source, field=field)
    frames, digest = value.get("frames"), value.get("tokens_sha256")
    splits, interval = value.get("splits"), value.get("point_interval")
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0:
        raise InputError("'frames' is not a frame count", source=source, field=field)
    if not isinstance(digest, str) or not _SHA256.fullmatch(digest):
        raise InputError("'tokens_sha256' is not a SHA-256 hex digest", source=source, field=field)
    if not isinstance(splits, list) or not all(isinstance(s, str) for s in splits):
        raise InputError("'splits' is not a list of split names", source=source, field=field)
    if interval is not None and (isinstance(interval, bool) or not isinstance(interval, int) or interval < 1):
        raise InputError("'point_interval' is neither null nor a positive integer", source=source, field=field)
    out = {"frames": frames, "tokens_sha256": digest, "splits": sorted(splits), "point_interval": interval}
    for key in _SELECTION_DIGESTS:  # the frame list's and group map's hashes, where the result used one
        found = value.get(key)
        if found is not None and (not isinstance(found, str) or not _SHA256.fullmatch(found)):
            raise InputError(f"{key!r} is neither null nor a SHA-256 hex digest", source=source, field=field)
        out[key] = found
    return out


#: The ground-truth identity's digests of the files that chose (``--frames``) and grouped (``--groups``) the
#: frames: another file, or one on one side only, is another experiment.
_SELECTION_DIGESTS = {"frames_sha256": "frame list", "groups_sha256": "group map"}


def _block(block: Any, key: Optional[str], source: str) -> ResultBlock:
    where = key or ""
    if not isinstance(block, dict):
        raise InputError(f"expected a result object, got {type(block).__name__}", source=source, field=where or None)
    proto = block.get("protocol", key)
    if not isinstance(proto, str) or proto not in PROTOCOLS:
        raise InputError(f"'protocol' is {quote(proto, 40)}; expected one of {', '.join(PROTOCOLS)}",
                         source=source, field=where or None)
    if key is not None and proto != key:
        raise InputError(f"holds a result of protocol {quote(proto, 40)} under the key {quote(key, 40)}",
                         source=source)
    prefix = f"{key}." if key else ""
    task = block.get("task", DEFAULT_TASK)
    try:
        names = task_spec(task).metrics
    except (ValueError, TypeError):
        raise InputError(f"unknown task {quote(task, 40)}", source=source, field=f"{prefix}task") from None
    metrics = {}
    for m in names:
        if m not in block:
            other = [t for t in TASKS if t != task and all(k in block for k in task_spec(t).metrics)]
            said = f"its 'task' is {quote(task, 40)}" if "task" in block else "it has no 'task' key"
            hint = f" ({said}, but the {other[0]} task's metrics)" if other else ""
            raise InputError(f"missing {m!r}{hint}", source=source, field=f"{prefix}{m}")
        metrics[m] = _unit(block[m], source, f"{prefix}{m}")
    if FSCORE_KEY in check_metrics(task) and block.get(FSCORE_KEY) is not None:  # null: not computed
        metrics[FSCORE_KEY] = _unit(block[FSCORE_KEY], source, f"{prefix}{FSCORE_KEY}")
    config = block.get("config")
    if config is not None and not isinstance(config, dict):
        raise InputError(f"expected an object, got {type(config).__name__}", source=source, field=f"{prefix}config")
    counts = block.get("counts")
    gt_counts: Dict[str, int] = {}
    if counts is not None:
        if not isinstance(counts, dict):
            raise InputError(f"expected an object, got {type(counts).__name__}", source=source, field=f"{prefix}counts")
        for name in _GT_COUNTS:
            v = counts.get(name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise InputError("expected a count", source=source, field=f"{prefix}counts.{name}")
            gt_counts[name] = v
    version = block.get("olv2bench_version")
    return ResultBlock(
        protocol=proto,
        metrics=metrics,
        config=config,
        ground_truth=_identity(block.get("ground_truth"), source, f"{prefix}ground_truth"),
        gt_counts=gt_counts,
        version=version if isinstance(version, str) else "",
        task=task_spec(task).name,
        breakdowns=_parts(block.get("breakdowns"), task, source, f"{prefix}breakdowns"),
    )


def load_result(path) -> Dict[str, ResultBlock]:
    """``{protocol: ResultBlock}`` from a ``score --json`` file.

    Raises
    ------
    InputError
        Not a readable regular UTF-8 JSON file within :data:`MAX_RESULT_BYTES`;
        not a result; a metric that is not a finite number; a malformed field.
    """
    source = os.fspath(path)
    data = _read_json(source)
    if not isinstance(data, dict):
        raise InputError(f"expected the JSON object that 'olv2bench score --json' prints, got {type(data).__name__}",
                         source=source)
    if "protocol" in data:
        blocks = {None: data}
    else:
        odd = [k for k in data if k not in PROTOCOLS]
        if odd or not data:
            raise InputError(
                "expected one protocol's result or {protocol: result}"
                + (f"; found the key {quote(odd[0], 60)}" if odd else "; found an empty object")
                + (" (the output of 'score' on several prediction files: check each file's object)" if odd else ""),
                source=source,
            )
        blocks = dict(data)
    out: Dict[str, ResultBlock] = {}
    for key, block in blocks.items():
        b = _block(block, key, source)
        out[b.protocol] = b
    return out


def parse_tolerances(items: Optional[Sequence[str]], metrics: Sequence[str]) -> Dict[str, float]:
    """``["0.001"]`` or ``["OLS=0.001", "TOP_ll=0.005"]`` -> a tolerance per metric (default 0).

    A ``METRIC=T`` item sets that metric's, whatever the order; a bare ``T``
    sets every other metric's. Giving one twice (two bare ``T``, or the same
    metric twice) is refused: which one was meant cannot be told.
    """
    default: Optional[float] = None
    named: Dict[str, float] = {}
    for item in items or []:
        name, _, value = item.rpartition("=")
        try:
            t = float(value)
        except ValueError:
            raise InputError(f"--tolerance expects T or METRIC=T with T a number, got {quote(item, 60)}") from None
        if not math.isfinite(t) or t < 0:
            raise InputError(f"--tolerance must be a finite number >= 0, got {quote(item, 60)}")
        if name:
            if name not in CHECK_METRIC_NAMES:
                raise InputError(
                    f"--tolerance names an unknown metric {quote(name, 40)}; expected one of {', '.join(CHECK_METRIC_NAMES)}")
            if name in named:
                raise InputError(f"--tolerance is given twice for {name} ({named[name]:g} and {t:g}); give it once")
            named[name] = t
        else:
            if default is not None:
                raise InputError(f"--tolerance is given twice for all metrics ({default:g} and {t:g}); give it once, "
                                 "and METRIC=T for the metrics that need another")
            default = t
    return {m: named.get(m, default or 0.0) for m in metrics}


def _show(value: Any) -> str:
    return quote(value, 40) if isinstance(value, str) else clip(json.dumps(value), 40)


def incomparabilities(current: ResultBlock, baseline: ResultBlock) -> List[str]:
    """Why two results of one protocol are not results of the same experiment (empty: comparable)."""
    out: List[str] = []
    if current.task != baseline.task:
        out.append(f"task: result {current.task}, baseline {baseline.task}")
    a, b = current.ground_truth, baseline.ground_truth
    if a is not None and b is not None:
        if a["frames"] != b["frames"]:
            out.append(f"ground-truth frames: result {a['frames']}, baseline {b['frames']}")
        elif a["tokens_sha256"] != b["tokens_sha256"]:
            out.append(f"ground-truth frame tokens differ (digests {a['tokens_sha256'][:12]} and "
                       f"{b['tokens_sha256'][:12]})")
        if a["splits"] != b["splits"]:
            out.append(f"split: result {_show(a['splits'])}, baseline {_show(b['splits'])}")
        if a["point_interval"] is not None and b["point_interval"] is not None \
                and a["point_interval"] != b["point_interval"]:
            out.append(f"point interval: result {a['point_interval']}, baseline {b['point_interval']}")
        for key, what in _SELECTION_DIGESTS.items():
            x, y = a.get(key), b.get(key)
            if x != y:
                out.append(f"{what}: result {'none' if x is None else x[:12]}, baseline "
                           f"{'none' if y is None else y[:12]} (SHA-256)")
    for name in _GT_COUNTS:
        x, y = current.gt_counts.get(name), baseline.gt_counts.get(name)
        if x is not None and y is not None and x != y:
            out.append(f"{name.replace('_', ' ')}: result {x}, baseline {y}")
    if current.config is not None and baseline.config is not None:
        for key in sorted(set(current.config) | set(baseline.config)):
            if key in _NOT_COMPARED:
                continue
            x, y = current.config.get(key), baseline.config.get(key)
            if x != y:
                out.append(f"{clip(key, 40)}: result {_show(x)}, baseline {_show(y)}")
    return out


#: Configuration entries that do not change the checked numbers: the protocol is checked per block, and
#: whether the F-score was computed leaves the five numbers as they are.
_NOT_COMPARED = ("protocol", "f_score")


def compare(
    current: Mapping[str, ResultBlock],
    baseline: Mapping[str, ResultBlock],
    metrics: Sequence[str],
    tolerances: Mapping[str, float],
    protocols: Optional[Sequence[str]] = None,
) -> Comparison:
    """Every (protocol, metric) that moved by more than its tolerance, down or up.

    Parameters
    ----------
    current, baseline : dict of str to ResultBlock
    metrics : sequence of str
        The numbers to compare (names of :data:`CHECK_METRIC_NAMES` of the results' task).
    tolerances : dict of str to float
    protocols : sequence of str, optional
        The protocols to compare, each in both results; by default every
        protocol of the baseline, which the result must hold too.

    Raises
    ------
    InputError
        The results are of different tasks; a metric is not one of their
        task; the result lacks a protocol or a breakdown part of the baseline;
        no metric asked for is held by both (an F-score scored without).
    """
    c_task, b_task = _task(current), _task(baseline)
    if c_task != b_task:
        raise InputError(f"the result is of the {c_task} task and the baseline of the {b_task} task: "
                         "their numbers are not comparable")
    known = check_metrics(b_task)
    odd = [m for m in metrics if m not in known]
    if odd:
        raise InputError(f"{', '.join(odd)}: not a metric of the {b_task} task (its metrics: {', '.join(known)})")
    if not any(p in current for p in baseline):
        raise InputError(
            f"the result ({', '.join(current)}) and the baseline ({', '.join(baseline)}) share no protocol; "
            "numbers from different protocols are not comparable"
        )
    if protocols is None:
        wanted = list(baseline)
        missing = [p for p in wanted if p not in current]
        if missing:
            raise InputError(
                f"the baseline holds protocol {', '.join(missing)}, which the result does not "
                f"(the result holds {', '.join(current)}): score with --protocol "
                f"{'both' if len(baseline) > 1 else missing[0]}, or check only the result's with --protocol")
    else:
        wanted = list(dict.fromkeys(protocols))
        for name, side in (("result", current), ("baseline", baseline)):
            absent = [p for p in wanted if p not in side]
            if absent:
                raise InputError(f"the {name} holds no protocol {', '.join(absent)} (it holds {', '.join(side)})")
    drops: List[Change] = []
    gains: List[Change] = []
    notes: List[str] = []
    parts = 0
    checked: Dict[str, None] = {}

    def one(proto: str, m: str, b: float, c: float, part: str = "") -> None:
        t = tolerances.get(m, 0.0)
        if b - c > t + _EPS:
            drops.append(Change(proto, m, b, c, t, part))
        elif c - b > t + _EPS:
            gains.append(Change(proto, m, b, c, t, part))

    for proto in wanted:
        cur, base = current[proto], baseline[proto]
        for m in metrics:
            if m in base.metrics and m in cur.metrics:
                one(proto, m, base.metrics[m], cur.metrics[m])
                checked[m] = None
            elif m in base.metrics or m in cur.metrics:  # only the F-score may be null
                holder = "the result" if m in base.metrics else "the baseline"
                notes.append(f"{m} ({proto}) not checked: {holder} has none ({_NO_FSCORE})")
        absent = [p for p in base.breakdowns if p not in cur.breakdowns]
        if absent:
            raise InputError(f"the baseline holds breakdown part(s) {clip(', '.join(absent), 120)} ({proto}), which the "
                             "result does not: score it with the baseline's --breakdown")
        for part, numbers in base.breakdowns.items():
            for m in metrics:
                if m in numbers:
                    one(proto, m, numbers[m], cur.breakdowns[part][m], part)
        parts = max(parts, len(base.breakdowns))
    if not checked:  # (only an F-score may be missing: asked for alone, and held by neither side)
        raise InputError(f"nothing to check: no metric of {', '.join(metrics)} is held by both the result and the "
                         f"baseline ({_NO_FSCORE})")
    return Comparison(protocols=wanted, regressions=drops, improvements=gains, warnings=notes, parts=parts,
                      checked=list(checked))


def _task(result: Mapping[str, ResultBlock]) -> str:
    """The task of a result's blocks (a file of several tasks is refused)."""
    tasks = sorted({b.task for b in result.values()})
    if len(tasks) != 1:
        raise InputError(f"holds results of several tasks ({', '.join(tasks)})")
    return tasks[0]


def find_regressions(
    current: Mapping[str, ResultBlock],
    baseline: Mapping[str, ResultBlock],
    metrics: Sequence[str],
    tolerances: Mapping[str, float],
) -> List[Change]:
    """Every (protocol, metric) that dropped by more than its tolerance."""
    return compare(current, baseline, metrics, tolerances).regressions

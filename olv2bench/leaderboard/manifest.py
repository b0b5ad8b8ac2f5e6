"""The leaderboard manifest (``manifest.json``), validated (see ``leaderboard/README.md``).

Every path in a manifest is relative to the leaderboard folder and must
resolve, after symbolic links, to a file inside it: a manifest cannot make
olv2bench read (or tell whether there is) a file anywhere else.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from typing import Any, Dict, List, Optional, Tuple, Union

from ..config import Breakdowns
from ..constants import Protocol, Task, TieOrder
from ..errors import InputError
from ..frames.tasks import DEFAULT_TASK
from ..tasks import TaskSpec, task_names, task_spec

__all__ = ["Entry", "PublishedRow", "Manifest", "load_manifest", "resolve_inside", "parse_params", "format_params", "quote",
           "MAX_MANIFEST_BYTES", "MAX_TEXT_CHARS"]

#: A manifest larger than this is refused (a real one is a few kilobytes).
MAX_MANIFEST_BYTES = 4 << 20
#: The longest name or metadata string a manifest may hold.
MAX_TEXT_CHARS = 2000
#: How much of a user string a message quotes.
QUOTE_CHARS = 100
_SUFFIX = {"": 1, "K": 10**3, "M": 10**6, "B": 10**9, "G": 10**9}
_PARAMS_RE = re.compile(r"^\s*([0-9]+(?:\.[0-9]+)?)\s*([KMBG]?)\s*$", re.IGNORECASE)


def quote(value: Any) -> str:
    """``repr`` of a user string, cut to :data:`QUOTE_CHARS` characters."""
    text = str(value)
    return repr(text if len(text) <= QUOTE_CHARS else text[:QUOTE_CHARS] + "...")


def parse_params(value: Any) -> Optional[int]:
    """A trainable-parameter count from an integer or a printed form such as ``"39.62M"`` or ``"132K"``.

    Returns None for None or ``""``; raises ValueError for anything else that is not a count.
    """
    if value is None or value == "":
        return None
    if isinstance(value, bool):
        raise ValueError("expected a count")
    if isinstance(value, int):
        if value < 0:
            raise ValueError("expected a non-negative count")
        return value
    if not isinstance(value, str):
        raise ValueError("expected an integer or a string such as '39.62M'")
    m = _PARAMS_RE.match(value)
    if not m:
        raise ValueError("expected an integer or a string such as '39.62M' or '132K'")
    number, suffix = m.group(1), m.group(2).upper()
    whole, _, frac = number.partition(".")
    scale = _SUFFIX[suffix]
    # exact decimal arithmetic: "39.62M" is 39620000, not 39619999.99...
    count = int(whole) * scale + (int(frac) * scale // 10 ** len(frac) if frac else 0)
    if frac and int(frac) * scale % 10 ** len(frac):
        raise ValueError(f"{value!r} is not a whole number of parameters")
    return count


def format_params(count: Optional[int]) -> str:
    """How every output writes a parameter count: ``39620000`` -> ``"39.62M"``, ``132000`` -> ``"132K"``.

    Exact (no rounding: ``1234567`` -> ``"1.234567M"``), so :func:`parse_params` reads it back; ``"-"`` for None.
    """
    if count is None:
        return "-"
    for suffix, unit in (("B", 10**9), ("M", 10**6), ("K", 10**3)):
        if count >= unit:
            whole, frac = divmod(count, unit)
            digits = str(frac).rjust(len(str(unit)) - 1, "0").rstrip("0")
            return f"{whole}.{digits}{suffix}" if digits else f"{whole}{suffix}"
    return str(count)


def resolve_inside(folder_real: str, value: str, path: str, field: str, directory_ok: bool = False) -> str:
    """The real path of ``value`` (relative to ``folder_real``), refused unless it stays inside the folder.

    The refusal does not depend on whether the target exists, so it tells nothing about files
    outside the folder.
    """
    outside = (f"{quote(value)} is not inside the leaderboard folder: paths must be relative to it, "
               "without '..', and must not lead out of it through a symbolic link")
    if not value or "\0" in value:
        _fail(path, field, f"{quote(value)} is not a usable path")
    parts = re.split(r"[\\/]+", value)
    if os.path.isabs(value) or value.startswith(("/", "\\")) or ".." in parts or re.match(r"^[A-Za-z]:", value):
        _fail(path, field, outside)
    real = os.path.realpath(os.path.join(folder_real, value))
    if real == folder_real or os.path.commonpath([real, folder_real]) != folder_real:
        _fail(path, field, outside)
    if directory_ok and os.path.isdir(real):
        return real
    if os.path.exists(real) and not os.path.isfile(real):
        _fail(path, field, f"{quote(value)} is not a regular file")
    if not os.path.isfile(real):
        _fail(path, field, f"no such file in the leaderboard folder: {quote(value)}"
              + (" (a file or a JSON-tree folder is expected)" if directory_ok else ""))
    return real


@dataclasses.dataclass(frozen=True)
class Entry:
    """A scored entry: a prediction file and what it is."""

    name: str
    predictions: str  # real path, inside the leaderboard folder
    base_model: str = ""
    training: str = ""
    fusion: str = ""
    trainable_params: Optional[int] = None
    lambda_: Optional[float] = None
    notes: str = ""


@dataclasses.dataclass(frozen=True)
class PublishedRow:
    """Numbers copied from a paper: shown beside scored entries, never rescored."""

    name: str
    metrics: Dict[str, float]
    trainable_params: Optional[int] = None
    lambda_: Optional[float] = None
    notes: str = ""


@dataclasses.dataclass(frozen=True)
class Manifest:
    path: str  # real path of manifest.json
    title: str
    note: str
    synthetic: bool
    ground_truth: str
    split: Optional[str]
    point_interval: Optional[int]
    protocols: Tuple[Protocol, ...]
    tie_order: TieOrder
    baseline: str
    entries: Tuple[Entry, ...]
    resamples: int
    seed: int
    close_far_x_m: float
    published_source: str
    published_protocol: str
    published_baseline: Optional[str]
    published: Tuple[PublishedRow, ...]
    #: The task every file of the board is of (``"task"`` in the manifest; default centerline): the
    #: :class:`~olv2bench.constants.Task` of a built-in task, a registered task's name otherwise.
    task: Union[Task, str] = Task(DEFAULT_TASK)
    #: Whether the board shows breakdowns: close/far, intersection (where the GT has its flags) and each
    #: segment (``"breakdowns"`` in the manifest; default true for centerline boards, false for lane segments).
    breakdowns: bool = True
    #: A frame list choosing the GT frames (``"frames"``: real path inside the folder), None for all.
    frames: Optional[str] = None
    #: A group map (``"groups"``: real path inside the folder): a table per group (city), None for none.
    groups: Optional[str] = None

    @property
    def folder(self) -> str:
        return os.path.dirname(self.path)

    @property
    def spec(self) -> TaskSpec:
        """The task's spec (:func:`~olv2bench.tasks.task_spec`): what the board scores, caches and shows."""
        return task_spec(self.task)

    @property
    def metrics(self) -> Tuple[str, ...]:
        """The task's metric names, the overall score (the ranking key: OLS or OLUS) last."""
        return self.spec.metrics


def _fail(path: str, field: str, message: str):
    raise InputError(message, source=path, field=field or None)


def _no_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


_ENTRY_KEYS = {"name", "predictions", "base_model", "training", "fusion", "trainable_params", "lambda", "notes"}


def _get(d: Dict[str, Any], key: str, kind, path: str, field: str, default=None, required=False):
    if key not in d or d[key] is None:
        if required:
            _fail(path, f"{field}{key}", "missing")
        return default
    v = d[key]
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, kind) or (kind in (int, float) and isinstance(v, bool)):
        _fail(path, f"{field}{key}", f"expected {getattr(kind, '__name__', kind)}, got {type(v).__name__}")
    if isinstance(v, float) and not math.isfinite(v):
        _fail(path, f"{field}{key}", f"expected a finite number, got {v}")
    if isinstance(v, str) and len(v) > MAX_TEXT_CHARS:
        _fail(path, f"{field}{key}", f"longer than {MAX_TEXT_CHARS} characters")
    return v


def _params(d: Dict[str, Any], path: str, field: str) -> Optional[int]:
    try:
        return parse_params(d.get("trainable_params"))
    except ValueError as exc:
        _fail(path, field + "trainable_params", f"{exc}, got {quote(d.get('trainable_params'))}")
    return None


def load_manifest(folder) -> Manifest:
    """Read and validate ``<folder>/manifest.json``.

    Raises
    ------
    InputError
        A missing or unreadable manifest, a bad field, or a path that leaves the folder.
    """
    given = os.fspath(folder)
    if not os.path.isdir(given):
        raise InputError("not a folder (expected a leaderboard folder with manifest.json)", source=given)
    base = os.path.realpath(given)
    path = os.path.join(given, "manifest.json")
    if not os.path.lexists(path):
        raise InputError("no manifest.json in this folder", source=given)
    real = resolve_inside(base, "manifest.json", path, "")
    raw = _read_json(real, path)
    if not isinstance(raw, dict):
        _fail(path, "", "expected a JSON object")
    known = {"title", "note", "synthetic", "task", "ground_truth", "split", "point_interval", "protocols",
             "tie_order", "baseline", "entries", "bootstrap", "close_far_x_m", "breakdowns", "published",
             "frames", "groups"}
    for k in raw:
        if k not in known:
            _fail(path, quote(k), f"unknown key; expected one of {', '.join(sorted(known))}")
    task = _task(raw, path)
    gt = _get(raw, "ground_truth", str, path, "", required=True)
    gt_path = resolve_inside(base, gt, path, "ground_truth", directory_ok=True)
    protocols = raw.get("protocols", ["v1.0", "v1.1"])
    if (not isinstance(protocols, list) or not protocols or not all(isinstance(p, str) for p in protocols)
            or len(set(protocols)) != len(protocols)):
        _fail(path, "protocols", "expected a non-empty list of distinct 'v1.0' / 'v1.1'")
    try:
        protos = tuple(Protocol(p) for p in protocols)
    except ValueError:
        _fail(path, "protocols", f"expected 'v1.0' and/or 'v1.1', got {quote(protocols)}")
    tie = _get(raw, "tie_order", str, path, "", "kit")
    try:
        tie_order = TieOrder(tie)
    except ValueError:
        _fail(path, "tie_order", f"expected 'kit' or 'stable', got {quote(tie)}")
    entries = _entries(raw, base, path)
    names = {e.name for e in entries}
    baseline = _get(raw, "baseline", str, path, "", default=entries[0].name if entries else "")
    if entries and baseline not in names:
        _fail(path, "baseline", f"names no entry ({quote(baseline)}); expected one of the entries' names")
    resamples, seed = _bootstrap(raw, path)
    close_far = _get(raw, "close_far_x_m", float, path, "", 25.0)
    if close_far < 0:
        _fail(path, "close_far_x_m", f"must not be negative, got {close_far}")
    breakdowns, point_interval = _task_options(raw, task_spec(task), path)

    pub = raw.get("published", {})
    pub = {} if pub is None else pub
    if not isinstance(pub, dict):
        _fail(path, "published", "expected an object with 'source', 'protocol', 'baseline' and 'rows'")
    rows, pub_base = _published(pub, task, path)
    return Manifest(
        path=real,
        title=_get(raw, "title", str, path, "", "Leaderboard"),
        note=_get(raw, "note", str, path, "", ""),
        synthetic=bool(_get(raw, "synthetic", bool, path, "", False)),
        ground_truth=gt_path,
        split=_get(raw, "split", str, path, ""),
        point_interval=point_interval,
        protocols=protos,
        tie_order=tie_order,
        baseline=baseline,
        entries=tuple(entries),
        resamples=resamples,
        seed=seed,
        close_far_x_m=close_far,
        published_source=_get(pub, "source", str, path, "published.", ""),
        published_protocol=_get(pub, "protocol", str, path, "published.", "not stated"),
        published_baseline=pub_base,
        published=tuple(rows),
        task=task,
        breakdowns=breakdowns,
        frames=_inside_or_none(raw, "frames", base, path),
        groups=_inside_or_none(raw, "groups", base, path),
    )

def _task(raw: Dict[str, Any], path: str) -> Union[Task, str]:
    """The manifest's task: any registered task (the built-in ones, a plug-in's), refused in one line otherwise."""
    name = _get(raw, "task", str, path, "", DEFAULT_TASK)
    names = task_names()  # the installed packages' tasks too
    if name not in names:
        _fail(path, "task", f"expected one of {', '.join(repr(t) for t in names)}, got {quote(name)}")
    return task_spec(name).task


def _task_options(raw: Dict[str, Any], spec: TaskSpec, path: str) -> Tuple[bool, Optional[int]]:
    """The manifest's ``breakdowns`` and ``point_interval``, each refused where the task has none."""
    # Lane-segment boards show breakdowns only when asked: scoring every part takes about 4x as long.
    breakdowns = _get(raw, "breakdowns", bool, path, "", spec.board_breakdowns)
    if breakdowns:
        try:  # a board's breakdowns: close/far and each segment (intersection where the GT has its flags)
            spec.check_breakdowns(Breakdowns(close_far=True, segment=True))
        except InputError as exc:
            _fail(path, "breakdowns", f"{exc.message}; set \"breakdowns\": false")
    point_interval = _get(raw, "point_interval", int, path, "")
    if point_interval is not None and point_interval < 1:
        _fail(path, "point_interval", f"must be a positive integer, got {point_interval}")
    if point_interval is not None and not spec.point_interval:
        _fail(path, "point_interval", f"applies to centerline JSON trees; the {spec.name} task has no point interval")
    return breakdowns, point_interval


def _read_json(real: str, path: str) -> Any:
    """The manifest's JSON value (bounded in size; one line naming the file where it is not JSON text)."""
    try:
        with open(real, "rb") as fh:
            data = fh.read(MAX_MANIFEST_BYTES + 1)
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror or type(exc).__name__})", source=path) from None
    if len(data) > MAX_MANIFEST_BYTES:
        raise InputError(f"larger than {MAX_MANIFEST_BYTES >> 20} MiB; a manifest is a few kilobytes", source=path)
    try:
        raw = json.loads(data.decode("utf-8"), parse_constant=_no_constant)
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", source=path) from None
    except RecursionError:
        raise InputError("not valid JSON (nested too deeply)", source=path) from None
    except ValueError as exc:
        raise InputError(f"not valid JSON ({str(exc)[:QUOTE_CHARS]})", source=path) from None
    return raw


def _entries(raw: Dict[str, Any], base: str, path: str) -> List[Entry]:
    """The manifest's scored entries, each path kept inside the folder."""
    entries: List[Entry] = []
    names = set()
    raw_entries = raw.get("entries", [])
    if not isinstance(raw_entries, list):
        _fail(path, "entries", "expected a list")
    for i, e in enumerate(raw_entries):
        f = f"entries[{i}]."
        if not isinstance(e, dict):
            _fail(path, f"entries[{i}]", "expected an object")
        for k in e:
            if k not in _ENTRY_KEYS:
                _fail(path, f + quote(k), f"unknown key; expected one of {', '.join(sorted(_ENTRY_KEYS))}")
        name = _get(e, "name", str, path, f, required=True)
        if not name.strip():
            _fail(path, f + "name", "must not be empty")
        if name in names:
            _fail(path, f + "name", f"duplicate entry name {quote(name)}")
        names.add(name)
        pred = _get(e, "predictions", str, path, f, required=True)
        pred_path = resolve_inside(base, pred, path, f + "predictions")
        params = _params(e, path, f)
        lam = _get(e, "lambda", float, path, f)
        entries.append(Entry(
            name=name, predictions=pred_path, base_model=_get(e, "base_model", str, path, f, ""),
            training=_get(e, "training", str, path, f, ""), fusion=_get(e, "fusion", str, path, f, ""),
            trainable_params=params, lambda_=lam, notes=_get(e, "notes", str, path, f, ""),
        ))
    return entries


def _bootstrap(raw: Dict[str, Any], path: str) -> Tuple[int, int]:
    """The manifest's bootstrap resamples and seed."""
    boot = raw.get("bootstrap", {})
    boot = {} if boot is None else boot
    if not isinstance(boot, dict):
        _fail(path, "bootstrap", "expected an object with 'resamples' and 'seed'")
    resamples = _get(boot, "resamples", int, path, "bootstrap.", 1000)
    seed = _get(boot, "seed", int, path, "bootstrap.", 0)
    if resamples < 0:
        _fail(path, "bootstrap.resamples", "must not be negative")
    if seed < 0:
        _fail(path, "bootstrap.seed", "must not be negative")
    return resamples, seed


def _published(pub: Dict[str, Any], task: Union[Task, str], path: str) -> Tuple[List[PublishedRow], Optional[str]]:
    """The published rows and the published baseline's name."""
    rows: List[PublishedRow] = []
    pub_names = set()
    raw_rows = pub.get("rows", [])
    if raw_rows is None:
        raw_rows = []
    if not isinstance(raw_rows, list):
        _fail(path, "published.rows", "expected a list")
    for i, r in enumerate(raw_rows):
        f = f"published.rows[{i}]."
        if not isinstance(r, dict):
            _fail(path, f"published.rows[{i}]", "expected an object")
        name = _get(r, "name", str, path, f, required=True)
        if name in pub_names:
            _fail(path, f + "name", f"duplicate published row name {quote(name)}")
        pub_names.add(name)
        metrics = {}
        for m in task_spec(task).metrics:
            v = _get(r, m, float, path, f, required=True)
            if not (math.isfinite(v) and 0 <= v <= 1):
                _fail(path, f + m, f"expected a number in [0, 1], got {v}")
            metrics[m] = v
        rows.append(PublishedRow(name=name, metrics=metrics, trainable_params=_params(r, path, f),
                                 lambda_=_get(r, "lambda", float, path, f), notes=_get(r, "notes", str, path, f, "")))
    pub_base = _get(pub, "baseline", str, path, "published.", rows[0].name if rows else None)
    if rows and pub_base not in pub_names:
        _fail(path, "published.baseline", f"names no published row ({quote(pub_base)})")
    return rows, pub_base


def _inside_or_none(raw: Dict[str, Any], key: str, base: str, path: str) -> Optional[str]:
    """The real path of the file that ``raw[key]`` names inside the folder, None where not given."""
    value = _get(raw, key, str, path, "")
    return None if value is None else resolve_inside(base, value, path, key)

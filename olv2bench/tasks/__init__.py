"""The registry of tasks: each task olv2bench scores, as the parts that differ between tasks.

A :class:`TaskSpec` is the one description of a task: how its per-frame dicts
become frames (the :class:`~olv2bench.frames.tasks.FrameSpec` half, which the
readers use), how frames become per-frame evidence and evidence a result, its
metric names and overall score, what its result, table and per-frame rows
show, and which breakdowns it supports. The rest of the engine (evaluator
streaming and merging, frame pairing, parallel workers, breakdown parts,
result assembly, the command line) takes the spec and never asks which task
it runs.

Each built-in task's spec is in its own module: :mod:`.centerline` (lane
centerlines and traffic elements; the OpenLane-V2 Score) and
:mod:`.lanesegment` (lane segments, areas and traffic elements; the
OpenLane-V2 UniScore). Another task is one module that builds a
:class:`TaskSpec` and calls :func:`register_task` (``docs/architecture.md``,
"Adding a task"); a package can name it under the entry-point group
``olv2bench.tasks`` so that the command line finds it.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ..config import FRAME_PARTS, Breakdowns, EvalConfig
from ..constants import Protocol, Task
from ..errors import InputError
from ..frames.tasks import (
    DEFAULT_TASK,
    FRAME_SPECS,
    FrameSpec,
    as_task,
    detect_task,
    load_plugins,
    register_frame_spec,
    unregister_frame_spec,
)

__all__ = ["TaskSpec", "TaskReaders", "TaskFormats", "EvidenceCodec", "TOP_PROTOCOL_NOTE", "task_spec",
           "register_task", "unregister_task", "detect_task", "TASKS", "task_names", "evidence_spec"]

#: A metric's name: one short word (tables, CSV columns, LaTeX, Markdown and JSON keys show it as it is).
_METRIC_NAME_CHARS = 32
_METRIC_NAME = re.compile(rf"[A-Za-z][A-Za-z0-9_]{{0,{_METRIC_NAME_CHARS - 1}}}")

#: ``evidence(pairs, config, protocols, breakdowns) -> list``: per-frame evidence of ``(gt, pred)`` frame pairs.
EvidenceFn = Callable[[Sequence[Tuple[Any, Any]], EvalConfig, Sequence[Protocol], Optional[Breakdowns]], List[Any]]


#: Under the score table of a task whose TOP terms follow the protocol (both built-in tasks).
TOP_PROTOCOL_NOTE = ("TOP_ll and TOP_lt (and so the overall score) of v1.0 and v1.1 are computed differently: "
                     "compare numbers of the same protocol only")


@dataclasses.dataclass(frozen=True)
class TaskReaders:
    """A task's own file format: how the readers' dispatch (:func:`olv2bench.open_ground_truth`,
    :func:`olv2bench.open_predictions`) recognises and reads it.

    The built-in formats (pickle, Parquet, the dataset's JSON tree) are tried
    first; a file they do not read (a JSON file, or one of no format they
    know) is offered to each registered task's readers in turn.

    Attributes
    ----------
    accepts : callable ``(path, kind) -> bool``
        Whether the file ``path`` (a regular file) is of this format; ``kind`` is
        ``"ground_truth"`` or ``"predictions"``. It should read no more than it needs.
    ground_truth : callable ``(path) -> GroundTruth``
    predictions : callable ``(path) -> Predictions``
        Read and validate the file (raising :class:`~olv2bench.errors.InputError` for bad input).
    """

    accepts: Callable[[str, str], bool]
    ground_truth: Callable[[str], Any]
    predictions: Callable[[str], Any]


@dataclasses.dataclass(frozen=True)
class TaskFormats:
    """A task's readers and writers of the formats the readers' dispatch routes by task
    (:mod:`olv2bench.io`): the dataset's JSON tree and olv2bench's Parquet.

    Attributes
    ----------
    tree_files : callable ``(root, split) -> list``, optional
        The task's frame files in a JSON tree (raising :class:`~olv2bench.errors.InputError` where it has none).
    read_tree : callable ``(root, split, point_interval, frames) -> GroundTruth``, optional
    read_parquet : callable ``(path, kind) -> GroundTruth or Predictions``, optional
        ``kind`` is ``"ground_truth"`` or ``"predictions"``.
    write_parquet : callable ``(data, path, kind, options) -> int``, optional
        Frames written; ``options`` are the writer's keyword options (``progress`` among them).
    parquet_kind : callable ``(path) -> str``, optional
        Whether a Parquet file of the task holds ``"predictions"`` or ``"ground_truth"``.
    to_official : callable ``(frame, predictions) -> dict``, optional
        A frame as the official per-frame dict (``predictions``: with confidences), for the official pickles.
    """

    tree_files: Optional[Callable[[str, Optional[str]], Any]] = None
    read_tree: Optional[Callable[[str, Optional[str], Optional[int], Any], Any]] = None
    read_parquet: Optional[Callable[[str, str], Any]] = None
    write_parquet: Optional[Callable[[Any, str, str, Mapping[str, Any]], int]] = None
    parquet_kind: Optional[Callable[[str], str]] = None
    to_official: Optional[Callable[[Any, bool], Dict[str, Any]]] = None


@dataclasses.dataclass(frozen=True)
class EvidenceCodec:
    """How a task's per-frame evidence becomes checked plain arrays and back: the ``.npz`` format of
    :meth:`olv2bench.Evaluator.save` and of the leaderboard's score cache
    (:mod:`olv2bench.metrics.evidence_io` adds the header and the members' prefix).

    Attributes
    ----------
    evidence_type : type
        The class of the task's per-frame evidence (how evidence is known to be of the task).
    members : tuple of str
        Every member name :attr:`encode` may write (no prefix); any other is refused before it is read.
    encode : callable ``(evidence, protocols, n_thresholds) -> dict of str to numpy.ndarray``
        The arrays of the evidence of frames (in order); ``n_thresholds`` (the lane thresholds' count) and
        ``protocols`` size the arrays where there is no evidence.
    decode : callable ``(z, protocols, tokens, prefix, n_thresholds) -> list``
        The evidence back from a :class:`~olv2bench.io.checked_npz.CheckedNpz` (members named ``prefix + name``),
        every array checked (raising :class:`~olv2bench.errors.InputError` naming the member);
        ``n_thresholds`` is None where the file says it.
    """

    evidence_type: type
    members: Tuple[str, ...]
    encode: Callable[[Sequence[Any], Sequence[Protocol], int], Dict[str, Any]]
    decode: Callable[[Any, Sequence[Protocol], Sequence[Tuple[str, str, str]], str, Optional[int]], List[Any]]


@dataclasses.dataclass(frozen=True)
class TaskSpec(FrameSpec):
    """Everything particular to one task: its frames (:class:`~olv2bench.frames.tasks.FrameSpec`'s
    attributes) and how they become per-frame evidence, metrics and the overall score.

    Attributes
    ----------
    metric_names : tuple of str
        The task's metric names, the overall score last: distinct, each a letter then at most 31 letters, digits
        or ``_`` (tables show them as they are).
    overall_score : callable ``(parts) -> float or array``
        The overall score from the other metrics (``parts`` maps every name of
        :attr:`metric_names` but the last to a scalar, or to one value per bootstrap resample).
    evidence_fn : callable ``(pairs, config, protocols, breakdowns) -> list``
        Per-frame evidence of validated frame pairs, under every protocol; each
        evidence has ``token`` and ``parts`` (a dict of breakdown part name to
        that part's evidence; empty unless ``breakdowns`` asks for parts).
    aggregate_fn : callable ``(evidence, config) -> Aggregate``
        The metrics of evidence (in evaluation order) under ``config.protocol``: a finite real number for
        each name of :attr:`metric_names` (anything else is refused in one line, :meth:`check_aggregate`).
    aggregate_protocols : callable ``(evidence, config, protocols) -> dict``, optional
        :attr:`aggregate_fn` under several protocols at once, where work can be
        shared between them (None: one :attr:`aggregate_fn` a protocol).
    breakdown_kinds : tuple of str
        The breakdowns the task supports, among ``close_far``, ``intersection``,
        ``segment`` and ``group`` (the first two need parts in the evidence).
    f_score : bool
        Whether results carry the kit's F-score (``F_score``).
    areas : bool
        Whether results carry area APs (``area_ap``) and the per-frame rows areas.
    kit_dict : callable ``(result) -> dict``, optional
        The official kit's own result structure (:meth:`~olv2bench.result.Result.to_kit_dict`).
    count_line : callable ``(counts) -> str``
        The line of counts under the score table (``counts`` is ``Result.counts``).
    part_columns : tuple of (str, str, str, int)
        The count columns of the breakdown table: heading, GT count key, predicted count key, width.
    breakdown_counts : tuple of (str, str)
        The GT counts a breakdown row of a report or leaderboard carries: count key and heading.
    legend : str
        What the overall score is made of, under the score table.
    protocol_note : str
        How the protocols differ, under the score table (:data:`TOP_PROTOCOL_NOTE` for the built-in tasks).
    close_far_note : str
        What close and far mean, under the breakdown table (``{x}``: the limit in metres).
    breakdowns_note_md : str
        What each breakdown keeps, above the leaderboard's Markdown breakdown table (``{x}`` as above).
    frame_rows : callable ``(evidence, config) -> list``, optional
        The per-frame rows of :attr:`~olv2bench.result.Result.per_frame` (the built-in tasks':
        :func:`~olv2bench.metrics.per_frame.frame_rows`; None: the task has none, and ``per_frame`` and
        ``--per-frame`` are refused in one line).
    frame_table : callable ``(results) -> dict of str to list``, optional
        The per-frame table of results of one frame set (``--per-frame``; None: with the built-in tasks'
        rows, their :func:`~olv2bench.result.lane_frame_table`; with rows of the task's own, refused).
    frame_views : bool
        Whether its frames can be drawn and analysed frame by frame (``olv2bench plot``, ``report``; the
        built-in tasks' lanes).
    board_breakdowns : bool
        Whether a leaderboard of the task shows its breakdowns unless its manifest says otherwise.
    readers : TaskReaders, optional
        The task's own file format, where it has one.
    formats : TaskFormats, optional
        Its readers and writers of the JSON tree and of olv2bench's Parquet (the built-in tasks').
    evidence_codec : EvidenceCodec, optional
        Its evidence as checked arrays: what :meth:`~olv2bench.Evaluator.save` and the leaderboard's score
        cache need (None: a task whose evaluator cannot be saved, refused in one line).
    resample : bool
        Whether the leaderboard can bootstrap its metrics from its evidence as flat arrays
        (:mod:`olv2bench.leaderboard.bootstrap`: evidence with the built-in tasks' fields; with
        :attr:`areas`, area APs besides). Without it, each resample is scored by :attr:`aggregate_fn`
        (:func:`~olv2bench.leaderboard.bootstrap.resampler`).
    """

    metric_names: Tuple[str, ...] = ()
    overall_score: Optional[Callable[[Mapping[str, Any]], Any]] = None
    evidence_fn: Optional[EvidenceFn] = None
    aggregate_fn: Optional[Callable[[Sequence[Any], EvalConfig], Any]] = None
    aggregate_protocols: Optional[Callable[[Sequence[Any], EvalConfig, Sequence[Protocol]], Dict[Protocol, Any]]] = None
    breakdown_kinds: Tuple[str, ...] = ("segment", "group")
    f_score: bool = False
    areas: bool = False
    kit_dict: Optional[Callable[[Any], Dict[str, Dict[str, float]]]] = None
    count_line: Optional[Callable[[Mapping[str, int]], str]] = None
    part_columns: Tuple[Tuple[str, str, str, int], ...] = ()
    breakdown_counts: Tuple[Tuple[str, str], ...] = ()
    legend: str = ""
    protocol_note: str = ""
    close_far_note: str = ""
    breakdowns_note_md: str = "Each breakdown part on its own:"
    frame_rows: Optional[Callable[[Sequence[Any], EvalConfig], List[Any]]] = None
    frame_table: Optional[Callable[[Sequence[Any]], Dict[str, List[Any]]]] = None
    frame_views: bool = False
    board_breakdowns: bool = False
    readers: Optional[TaskReaders] = None
    formats: Optional[TaskFormats] = None
    evidence_codec: Optional[EvidenceCodec] = None
    resample: bool = False

    def __post_init__(self) -> None:
        missing = [n for n in ("evidence_fn", "aggregate_fn", "overall_score", "count_line") if getattr(self, n) is None]
        if not self.metric_names:
            missing.insert(0, "metric_names")
        if not self.frame_types:
            missing.append("frame_types")
        if missing:
            raise ValueError(f"task {self.name!r}: its TaskSpec needs {', '.join(missing)}")
        bad = [n for n in self.metric_names if not isinstance(n, str) or not _METRIC_NAME.fullmatch(n)]
        if bad or len(set(self.metric_names)) != len(self.metric_names):
            # Tables, CSV columns, LaTeX, Markdown and JSON keys show the names as they are.
            raise ValueError(f"task {self.name!r}: its metric names must be distinct, each a letter then at most "
                             f"{_METRIC_NAME_CHARS - 1} letters, digits or '_' (got {', '.join(map(repr, bad))[:80]})"
                             if bad else f"task {self.name!r}: its metric names must be distinct")

    def evidence(self, pairs: Sequence[Tuple[Any, Any]], config: EvalConfig, protocols: Sequence[Protocol],
                 breakdowns: Optional[Breakdowns] = None) -> List[Any]:
        """Per-frame evidence of ``pairs`` (validated frames of this task) under ``protocols``.

        ``breakdowns`` adds each frame part's evidence (``evidence.parts``)
        (:mod:`~olv2bench.metrics.breakdown` for the built-in tasks).
        """
        assert self.evidence_fn is not None  # __post_init__ refuses a spec without it
        return list(self.evidence_fn(pairs, config, protocols, breakdowns))

    @property
    def metrics(self) -> Tuple[str, ...]:
        """The task's metric names, the overall score last."""
        return self.metric_names

    def overall(self, parts: Mapping[str, Any]) -> Any:
        """The task's overall score (OLS, OLUS, ...) from its other metrics.

        Parameters
        ----------
        parts : mapping of str to float or numpy.ndarray of float64, shape (B,)
            Every name of :attr:`metrics` but the last (scalars, or one value per bootstrap resample).
        """
        assert self.overall_score is not None  # __post_init__ refuses a spec without it
        return self.overall_score(parts)

    def aggregate(self, evidence: Sequence[Any], config: EvalConfig):
        """The metrics of per-frame evidence (in evaluation order), as an :class:`~olv2bench.metrics.aggregate.Aggregate`.

        Raises
        ------
        InputError
            The task's aggregate gave no finite number for one of :attr:`metrics` (:meth:`check_aggregate`).
        """
        assert self.aggregate_fn is not None  # __post_init__ refuses a spec without it
        return self.check_aggregate(self.aggregate_fn(evidence, config))

    def check_aggregate(self, agg: Any) -> Any:
        """``agg`` (what :attr:`aggregate_fn` or :attr:`aggregate_protocols` gave), refused in one line unless its
        ``metrics`` give every name of :attr:`metrics` a finite real number: a NaN, a string or a missing name
        would otherwise be printed, cached, ranked and bootstrapped as if it were a score.

        Raises
        ------
        InputError
            A metric missing or not a finite number.
        """
        metrics = getattr(agg, "metrics", None)
        if not isinstance(metrics, Mapping):
            raise InputError(f"the {self.name} task's aggregate gave {type(agg).__name__}, not an Aggregate with its "
                             "metrics")
        for name in self.metrics:
            value = metrics.get(name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not math.isfinite(value):
                shown = "nothing" if name not in metrics else repr(value)[:40]
                raise InputError(f"the {self.name} task's aggregate gave {name} = {shown}, not a finite number")
        return agg

    def check_breakdowns(self, breakdowns: Breakdowns) -> None:
        """Refuse breakdowns the task does not support.

        Raises
        ------
        InputError
            ``breakdowns`` names one that is not among :attr:`breakdown_kinds` (an InputError is a ValueError).
        """
        kinds = tuple(FRAME_PARTS) + ("segment", "group")
        missing = [k for k in kinds if getattr(breakdowns, k, False) and k not in self.breakdown_kinds]
        if missing:
            raise InputError(f"the {self.name} task has no {missing[0].replace('_', '-')} breakdown "
                             f"(it has: {', '.join(k.replace('_', '-') for k in self.breakdown_kinds) or 'none'})")


class _Tasks(Mapping[str, TaskSpec]):
    """The registered tasks by name (a read-only view; :func:`register_task` adds to it)."""

    def __getitem__(self, key: Union[str, Task]) -> TaskSpec:
        spec = FRAME_SPECS[key.value if isinstance(key, Task) else key]
        if not isinstance(spec, TaskSpec):
            raise KeyError(key)
        return spec

    def __iter__(self) -> Iterator[str]:
        return iter([k for k, v in FRAME_SPECS.items() if isinstance(v, TaskSpec)])

    def __len__(self) -> int:
        return sum(1 for v in FRAME_SPECS.values() if isinstance(v, TaskSpec))

    def __repr__(self) -> str:
        return f"TASKS({list(self)})"


#: Every registered task's spec, by name (``TASKS["centerline"]``; a :class:`~olv2bench.constants.Task` works too).
TASKS: Mapping[str, TaskSpec] = _Tasks()


def register_task(spec: TaskSpec, replace: bool = False) -> TaskSpec:
    """Register a task: the evaluator, :func:`~olv2bench.evaluate`, the readers and the command line then know it.

    Parameters
    ----------
    spec : TaskSpec
        Its name must be new (unless ``replace``) and one short word (a letter, then at most 39 letters,
        digits, ``_``, ``-`` or ``.``), and its frame key no other task's.
    replace : bool
        Replace a registered task of the same name (not a built-in one).

    Returns
    -------
    TaskSpec
        ``spec``.

    Raises
    ------
    TypeError
        ``spec`` is not a :class:`TaskSpec`.
    ValueError
        The name is taken (a built-in task's, even with ``replace``), or the frame key is another task's (a
        :class:`TaskSpec` that lacks a part every task needs is refused as it is made).
    """
    if not isinstance(spec, TaskSpec):
        raise TypeError(f"register_task takes a TaskSpec, got {type(spec).__name__}")
    if isinstance(FRAME_SPECS.get(spec.name), TaskSpec) and spec.name in {t.value for t in Task}:
        raise ValueError(f"{spec.name} is a built-in task: it cannot be replaced (register a task of another name)")
    return register_frame_spec(spec, replace=replace)  # type: ignore[return-value]


def unregister_task(name: Union[str, Task]) -> None:
    """Forget a task registered by :func:`register_task` (the built-in tasks stay).

    Raises
    ------
    ValueError
        A built-in task, or no task of that name.
    """
    key = name.value if isinstance(name, Task) else name
    if key in {t.value for t in Task}:
        raise ValueError(f"{key} is a built-in task")
    if key not in FRAME_SPECS:
        raise ValueError(f"no task named {key!r} is registered")
    unregister_frame_spec(key)


def task_names() -> Tuple[str, ...]:
    """The names of every registered task (and of installed packages' tasks), the built-in ones first."""
    load_plugins()
    return tuple(TASKS)


def task_spec(task: Union[str, Task, TaskSpec]) -> TaskSpec:
    """The :class:`TaskSpec` of a task name (``"centerline"``, ``"lanesegment"`` or a registered one).

    Raises
    ------
    ValueError
        No task of that name is registered.
    """
    if isinstance(task, TaskSpec):
        return task
    found = as_task(task)
    return TASKS[found.value if isinstance(found, Task) else found]


def evidence_spec(evidence: Sequence[Any], default: Any = None) -> TaskSpec:
    """The spec of the task whose evidence ``evidence`` is (by its :attr:`EvidenceCodec.evidence_type`).

    Parameters
    ----------
    evidence : sequence
        Per-frame evidence, every frame of one task.
    default : TaskSpec, Task or str, optional
        The task of no evidence (default: :data:`~olv2bench.frames.tasks.DEFAULT_TASK`).

    Raises
    ------
    ValueError
        Evidence of no registered task with an evidence codec, or frames of several tasks.
    """
    if not evidence:
        return task_spec(DEFAULT_TASK if default is None else default)
    kind = type(evidence[0])
    found = [s for s in TASKS.values() if s.evidence_codec is not None and s.evidence_codec.evidence_type is kind]
    if not found:
        raise ValueError(f"{kind.__name__} is the evidence of no task with an evidence codec "
                         "(TaskSpec.evidence_codec): it cannot be saved, cached or resampled")
    if any(type(e) is not kind for e in evidence):
        raise ValueError("per-frame evidence of several tasks (the evidence of one evaluation is of one)")
    return found[0]


from . import centerline, lanesegment  # noqa: E402,F401  (the built-in tasks register themselves)

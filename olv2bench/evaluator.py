"""The public engine: :func:`evaluate` (one shot) and :class:`Evaluator` (streamed).

Both run the same stages — validate frames, :func:`~olv2bench.metrics.evidence.frame_evidence`
per frame, :func:`~olv2bench.metrics.aggregate.aggregate` over the evidence — so a
stream, a batch or a merge of evaluators gives exactly the one-shot numbers
when frames arrive in the same order.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import warnings
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ._version import __version__
from .config import FRAME_PARTS, Breakdowns, EvalConfig
from .constants import UNGROUPED_PART, Protocol, Task, TieOrder
from .errors import InputError, OLV2BenchWarning, clip
from .frames.dataset import GroundTruth, Predictions, ground_truth_from_dict, predictions_from_dict
from .frames.frame import Frame, Token, as_token
from .frames.rules import RangeCounts, count_out_of_range, raw_lanes_warning
from .frames.selection import GroupMap, group_labels, select_frames
from .frames.tasks import DEFAULT_TASK
from .io._atomic import write_atomic
from .metrics import kitsort
from .metrics.aggregate import Aggregate
from .metrics.breakdown import check_intersection_flags
from .metrics.evidence import FrameEvidence
from .result import GroundTruthIdentity, Result
from .tasks import TaskSpec, task_spec
from .transport import EvaluatorState, read_state_file, state_bytes, state_from_bytes

__all__ = [
    "Evaluator",
    "evaluate",
    "evaluate_protocols",
    "make_config",
    "result_from_evidence",
    "pair_frames",
    "OLV2BenchWarning",
]

#: ``progress(done, total)``: told how many frames are scored so far.
Progress = Callable[[int, int], None]

log = logging.getLogger(__name__)

#: What ``breakdowns=`` accepts.
BreakdownsLike = Union[None, str, Sequence[str], Breakdowns]


_Choice = Union[str, Protocol, None]


def make_config(
    config: Optional[EvalConfig] = None,
    protocol: Union[str, Protocol, None] = None,
    tie_order: Union[str, TieOrder, None] = None,
) -> EvalConfig:
    """``config`` (default :class:`EvalConfig()`) with the shortcuts ``protocol`` and ``tie_order`` applied.

    Raises
    ------
    TypeError
        ``config`` is not an :class:`EvalConfig`.
    ValueError
        An unknown protocol or tie order.
    """
    if config is None:
        config = EvalConfig()
    elif not isinstance(config, EvalConfig):
        raise TypeError(f"config must be an EvalConfig, got {type(config).__name__}")
    changes: Dict[str, Any] = {}
    if protocol is not None:
        changes["protocol"] = protocol
    if tie_order is not None:
        changes["tie_order"] = tie_order
    return dataclasses.replace(config, **changes) if changes else config


def _protocol_set(protocols: Iterable[Union[str, Protocol]]) -> Tuple[Protocol, ...]:
    if isinstance(protocols, (str, Protocol)):
        protocols = (protocols,)
    out: List[Protocol] = []
    for p in protocols:
        try:
            proto = Protocol(p)
        except ValueError:
            raise ValueError(f"protocol must be one of {[q.value for q in Protocol]}, got {p!r}") from None
        if proto not in out:
            out.append(proto)
    if not out:
        raise ValueError("protocols must name at least one protocol")
    return tuple(out)


class Evaluator:
    """Streamed evaluation with ``update`` / ``merge`` / ``compute`` / ``reset``.

    Its state is the per-frame evidence (confidences, tp flags, matches and
    topology APs), a few kilobytes a frame, so evaluators on several workers
    can be merged and a result computed once.

    Parameters
    ----------
    protocol : {"v1.1", "v1.0"}, optional
        TOP protocol of :meth:`compute` (a shortcut for ``config.protocol``).
    tie_order : {"kit", "stable"}, optional
        Order of tied confidences (a shortcut for ``config.tie_order``);
        ``"kit"`` reproduces the official kit.
    config : EvalConfig, optional
        Everything else that decides the numbers (default: ``EvalConfig()``).
    protocols : sequence of {"v1.0", "v1.1"}, optional
        Protocols to keep evidence for (default: the one protocol). Geometry,
        matching and DET are computed once for all of them; only the TOP step
        is repeated. :meth:`compute` gives the first of them (or ``protocol``
        where given), :meth:`compute_all` every one.
    order : sequence of tokens, optional
        The ground truth's frame order (``list(gt.frames)``, or the dataset's
        token list). :meth:`compute` then ranks the frames in this order,
        whatever order they were added or merged in; a frame outside it is
        refused when added, and :meth:`compute` refuses an order naming
        frames that were never added.
    breakdowns : str, sequence of str or Breakdowns, optional
        Also score parts: ``"close-far"``, ``"intersection"``, ``"segment"``
        (see :func:`evaluate`); ``compute()`` then fills ``Result.breakdowns``.
    close_far_x_m : float, optional
        The close/far limit (default 25 m).
    task : {"centerline", "lanesegment"} or a registered task's name, optional
        Which task the frames are of (the per-frame dicts differ; default
        centerline). Both tasks have the same breakdowns.
    point_interval : int, optional
        Keep every N-th point of each GT lane given to :meth:`update` as a
        dict, as float32, as the official preprocessing does (N = 20 for val
        and test annotations read straight from the dataset's info files;
        centerline task). Without it, GT lanes of the info files' 201 points
        on val or test are scored as given, with one warning at
        :meth:`compute`.

    Notes
    -----
    AP ranks all predictions of all frames together, so tied confidences in
    *different* frames are ordered by where their frames stand, as in the
    official kit (under ``tie_order="kit"``, any tie can move with the
    frames' order). A one-shot :func:`evaluate` uses the GT's order. To get
    exactly its numbers from frames added in another order -- for example
    the strided shards of ``torch.utils.data.DistributedSampler``, merged
    rank by rank -- pass ``order`` here or to :meth:`compute`. Without it,
    :meth:`compute` warns (:class:`OLV2BenchWarning`) when the frames, as
    added and merged, are not in token order (the order of the dataset's
    collections and JSON tree) and hold ties that the order can move.

    Examples
    --------
    >>> ev = Evaluator(protocols=("v1.0", "v1.1"))          # doctest: +SKIP
    >>> for token, gt, pred in batches:                    # doctest: +SKIP
    ...     ev.update(token, gt["annotation"], pred)
    >>> ev.compute()["OLS"], ev.compute_all()["v1.1"]["OLS"]  # doctest: +SKIP
    """

    def __init__(
        self,
        protocol: _Choice = None,
        tie_order: Union[str, TieOrder, None] = None,
        *,
        config: Optional[EvalConfig] = None,
        protocols: Optional[Sequence[Union[str, Protocol]]] = None,
        order: Optional[Iterable[Any]] = None,
        breakdowns: BreakdownsLike = None,
        close_far_x_m: Optional[float] = None,
        task: Union[str, Task] = DEFAULT_TASK,
        point_interval: Optional[int] = None,
    ) -> None:
        self._task: TaskSpec = task_spec(task)
        self.point_interval = _check_interval(point_interval, self._task)
        self.breakdowns = Breakdowns.parse(breakdowns, close_far_x_m)
        _no_group(self.breakdowns)
        self._task.check_breakdowns(self.breakdowns)
        base = make_config(config, protocol, tie_order)
        if protocols is None:
            self._protocols: Tuple[Protocol, ...] = (base.protocol,)
        else:
            self._protocols = _protocol_set(protocols)
            if protocol is None and config is None:
                base = make_config(base, self._protocols[0])
            elif base.protocol not in self._protocols:
                raise ValueError(
                    f"protocol {base.protocol.value} is not among protocols {[p.value for p in self._protocols]}"
                )
        self.config = base
        self._evidence: List[Any] = []
        self._tokens: Dict[Token, int] = {}
        self._order: Optional[Tuple[Token, ...]] = None
        self._placed: frozenset = frozenset()
        self._ranges = RangeCounts()
        self._raw_lanes = (0, 0)  # GT lanes of the info files' 201 points, and their frames
        self._ranges_silenced = False
        if order is not None:
            self._set_order(_as_order(order))

    def _set_order(self, order: Optional[Tuple[Token, ...]]) -> None:
        self._order = order
        self._placed = frozenset(order) if order is not None else frozenset()

    def _check_placed(self, tokens: Iterable[Token]) -> None:
        """Refuse, as soon as it is added, a frame that the evaluator's order does not name."""
        if self._order is None:
            return
        stray = [t for t in tokens if t not in self._placed]
        if stray:
            raise ValueError(
                f"frame {clip('/'.join(stray[0]))} is not in the evaluator's order"
                + (f" ({len(stray)} such frames)" if len(stray) > 1 else "")
            )

    @property
    def protocols(self) -> Tuple[Protocol, ...]:
        """The protocols this evaluator keeps evidence for (the first is :meth:`compute`'s)."""
        return self._protocols

    def update(self, token: Any, gt: Union[Mapping[str, Any], Frame], pred: Union[Mapping[str, Any], Frame]) -> None:
        """Add one frame.

        Parameters
        ----------
        token : tuple of str
            ``(split, segment_id, timestamp)``.
        gt : dict or frame
            The frame's official ``annotation`` dict (or its collection
            entry, ``{..., "annotation": {...}}``), of the evaluator's task.
        pred : dict or frame
            The frame's official ``predictions`` dict (or ``{"predictions":
            {...}}``); arrays may be numpy arrays, lists or CPU torch tensors.
        """
        tok = as_token(token)
        if tok in self._tokens:
            raise ValueError(f"frame {clip('/'.join(tok))} was already added; each frame counts once")
        self._check_placed([tok])
        spec = self._task
        if isinstance(gt, spec.frame_types):
            g: Any = gt
        else:
            ann = _unwrap(gt, "annotation", spec)
            if self.point_interval is not None:
                from .io.json_tree import subsample_lanes

                ann = subsample_lanes(ann, self.point_interval)
            g = spec.gt_frame(tok, ann)
        p: Any = pred if isinstance(pred, spec.frame_types) else spec.pred_frame(tok, _unwrap(pred, "predictions", spec))
        if self.breakdowns.intersection:
            check_intersection_flags([g], source="gt")
        self._add(spec.evidence([(g, p)], self.config, self._protocols, breakdowns=self.breakdowns)[0])
        # Frames built here from dicts have not been through a reader's warning.
        for fr, built in ((g, not isinstance(gt, spec.frame_types)), (p, not isinstance(pred, spec.frame_types))):
            if built:
                c = count_out_of_range(fr)
                if c.frames:
                    self._ranges = self._ranges + c
        if not isinstance(gt, spec.frame_types) and spec.raw_lanes is not None:
            raw = spec.raw_lanes(g)
            if raw:
                self._raw_lanes = (self._raw_lanes[0] + raw, self._raw_lanes[1] + 1)

    @property
    def task(self) -> str:
        """The task scored: ``"centerline"``, ``"lanesegment"`` or a registered task's name."""
        return self._task.name

    def _add(self, ev: Any) -> None:
        if ev.token in self._tokens:
            raise ValueError(f"frame {clip('/'.join(ev.token))} was already added; each frame counts once")
        self._tokens[ev.token] = len(self._evidence)
        self._evidence.append(ev)

    def merge(self, other: "Evaluator") -> "Evaluator":
        """Append another evaluator's frames after this one's (returns self).

        Raises
        ------
        ValueError
            Different configurations, protocols or orders; a frame both hold;
            a frame outside the order.
        """
        if not isinstance(other, Evaluator):
            raise TypeError(f"other must be an Evaluator, got {type(other).__name__}")
        if other._task.name != self._task.name:
            raise ValueError(f"cannot merge a {other.task} evaluator into a {self.task} one")
        if other.config != self.config or other.breakdowns != self.breakdowns:
            raise ValueError(
                f"cannot merge evaluators with different configurations: {self.config.to_dict()}, "
                f"{self.breakdowns.to_dict()} vs {other.config.to_dict()}, {other.breakdowns.to_dict()}"
            )
        if set(other._protocols) != set(self._protocols):
            raise ValueError(
                f"cannot merge evaluators holding different protocols: {[p.value for p in self._protocols]} "
                f"vs {[p.value for p in other._protocols]}"
            )
        if self._order is not None and other._order is not None and self._order != other._order:
            raise ValueError("cannot merge evaluators built with different frame orders")
        clash = [ev.token for ev in other._evidence if ev.token in self._tokens]
        if clash:
            raise ValueError(
                f"{len(clash)} frame(s) are in both evaluators, e.g. {clip('/'.join(clash[0]))}; each frame counts "
                "once (a sampler that pads the last shard repeats frames: drop the padding)"
            )
        if self._order is None and other._order is not None:
            saved = self._order
            self._set_order(other._order)
            try:
                self._check_placed(self._tokens)
            except ValueError:
                self._set_order(saved)
                raise
        self._check_placed([ev.token for ev in other._evidence])
        for ev in other._evidence:
            self._add(ev)
        self._ranges = self._ranges + other._ranges
        self._raw_lanes = (self._raw_lanes[0] + other._raw_lanes[0], self._raw_lanes[1] + other._raw_lanes[1])
        return self

    def reset(self) -> None:
        """Forget every frame (the configuration and ``order`` stay)."""
        self._evidence.clear()
        self._tokens.clear()
        self._ranges = RangeCounts()
        self._raw_lanes = (0, 0)

    def __len__(self) -> int:
        return len(self._evidence)

    def _state(self) -> EvaluatorState:
        task = self._task.task
        if not isinstance(task, Task):
            raise ValueError(f"a {self.task} evaluator cannot be saved: the checked format holds the evidence of "
                             "the built-in tasks only")
        return EvaluatorState(task=task, config=self.config, protocols=self._protocols,
                              breakdowns=self.breakdowns, order=self._order, ranges=self._ranges,
                              evidence=tuple(self._evidence), point_interval=self.point_interval,
                              raw_lanes=self._raw_lanes)

    @classmethod
    def _from_state(cls, state: EvaluatorState, source: str) -> "Evaluator":
        ev = cls(config=state.config, protocols=state.protocols, breakdowns=state.breakdowns, task=state.task,
                 order=state.order, point_interval=state.point_interval)
        try:
            for e in state.evidence:
                ev._add(e)
        except ValueError as exc:  # the state's checks rule this out; kept as an InputError all the same
            raise InputError(str(exc), source=source) from None
        ev._ranges = state.ranges
        ev._raw_lanes = state.raw_lanes
        return ev

    def to_bytes(self) -> bytes:
        """This evaluator as bytes of a checked, non-executable format (an ``.npz`` of plain arrays).

        The state is the per-frame evidence (with the breakdown parts'), the
        configuration, protocols, breakdowns, order and the frames' tokens (the
        ground truth's identity): :meth:`from_bytes` gives an evaluator whose
        :meth:`compute` is exactly this one's. See :mod:`olv2bench.transport`.
        """
        return state_bytes(self._state())

    @classmethod
    def from_bytes(cls, data: bytes) -> "Evaluator":
        """The evaluator of :meth:`to_bytes`, every array checked (structure, dtypes, sizes, consistency).

        The checks cannot prove the evidence true: a shard is as trustworthy
        as whoever wrote it.

        Raises
        ------
        InputError
            Naming the field that is malformed or inconsistent.
        """
        return cls._from_state(state_from_bytes(data), "evaluator bytes")

    def save(self, path: Union[str, "os.PathLike[str]"]) -> None:
        """Write :meth:`to_bytes` to ``path`` atomically (InputError naming the file when it cannot)."""
        write_atomic(os.fspath(path), self.to_bytes())

    @classmethod
    def load(cls, path: Union[str, "os.PathLike[str]"]) -> "Evaluator":
        """Read an evaluator written by :meth:`save` (checked as :meth:`from_bytes` checks it)."""
        source = os.fsdecode(os.fspath(path))
        return cls._from_state(state_from_bytes(read_state_file(path), source=source), source)

    def __getstate__(self) -> Dict[str, Any]:
        # Pickling (torch's all_gather_object) goes through the checked format, uncompressed: an unpickled
        # evaluator holds consistent evidence. pickle.loads itself still runs whatever a crafted stream
        # asks for, before this is reached: unpickle only what a trusted process wrote.
        return {"olv2bench_evaluator": state_bytes(self._state(), compress=False)}

    def __setstate__(self, state: Dict[str, Any]) -> None:
        data = state.get("olv2bench_evaluator") if isinstance(state, dict) else None
        if not isinstance(data, bytes):
            raise InputError("not the state of an Evaluator of this olv2bench version", source="pickled Evaluator")
        source = "pickled Evaluator"
        self.__dict__.update(self._from_state(state_from_bytes(data, source=source), source).__dict__)

    def compute(
        self,
        submission: Optional[Mapping[str, Any]] = None,
        *,
        protocol: Union[str, Protocol, None] = None,
        order: Optional[Iterable[Any]] = None,
    ) -> Result:
        """The metrics over every frame added so far, under ``protocol`` (default: this evaluator's).

        Parameters
        ----------
        submission : dict, optional
            Metadata to record in the result.
        protocol : {"v1.0", "v1.1"}, optional
            One of the protocols the evaluator keeps evidence for.
        order : sequence of tokens, optional
            Rank the frames in this order (the ground truth's), overriding the
            evaluator's own ``order``; it must name every frame added, and only
            those.

        Values outside the documented ranges in frames given as dicts (see
        :mod:`olv2bench.frames.rules`) are warned about here, once, with
        their counts.

        Raises
        ------
        ValueError
            No frame was added; ``order`` misses a frame that was added or
            names one that was not; a protocol without evidence.
        """
        if not self._evidence:
            raise ValueError("no frame was added: there is nothing to compute")
        if not self._ranges_silenced:
            self._warn_ranges()
        config = self.config
        if protocol is not None:
            config = make_config(config, protocol)
            if config.protocol not in self._protocols:
                raise ValueError(
                    f"this evaluator keeps no evidence for {config.protocol.value}; "
                    f"create it with protocols=({', '.join(repr(p.value) for p in self._protocols + (config.protocol,))})"
                )
        wanted = _as_order(order) if order is not None else self._order
        if wanted is not None:
            evidence = self._in_order(wanted)
        else:
            evidence = self._evidence
            _warn_if_order_sensitive(evidence, config.tie_order)
        return _result(evidence, config, submission or {}, breakdowns=self.breakdowns, spec=self._task,
                       point_interval=self.point_interval)

    def compute_all(
        self, submission: Optional[Mapping[str, Any]] = None, *, order: Optional[Iterable[Any]] = None
    ) -> Dict[str, Result]:
        """One result per protocol held, keyed by version (``"v1.0"``, ``"v1.1"``); ``order`` as in :meth:`compute`."""
        if self._evidence:
            self._warn_ranges()
        self._ranges_silenced = True
        try:
            return {p.value: self.compute(submission, protocol=p, order=order) for p in self._protocols}
        finally:
            self._ranges_silenced = False

    def _warn_ranges(self) -> None:
        if self._raw_lanes[0]:
            warnings.warn(raw_lanes_warning(*self._raw_lanes, lanesegment=not self._task.point_interval),
                          OLV2BenchWarning, stacklevel=3)
        if self._ranges.total:
            warnings.warn(
                f"frames added: {self._ranges.describe()} in {self._ranges.frames} frame(s); "
                "scored as the official kit scores them",
                OLV2BenchWarning,
                stacklevel=3,
            )

    def _in_order(self, order: Tuple[Token, ...]) -> List[Any]:
        unknown = [t for t in order if t not in self._tokens]
        if unknown:
            raise ValueError(
                f"order names {len(unknown)} frame(s) that were never added, e.g. {clip('/'.join(unknown[0]))}; "
                "the numbers would not be those of the full ordered set (pass only the tokens of the frames added "
                "to score a subset)"
            )
        if len(order) != len(self._tokens):
            placed = set(order)
            missing = [t for t in self._tokens if t not in placed]
            raise ValueError(
                f"{len(missing)} frame(s) that were added are not in order, e.g. {clip('/'.join(missing[0]))}"
            )
        return [self._evidence[self._tokens[t]] for t in order]


def _as_order(order: Iterable[Any]) -> Tuple[Token, ...]:
    """Validated tokens of a frame order (no repeats)."""
    if isinstance(order, (str, bytes)):
        raise TypeError("order must be a sequence of frame tokens, not a string")
    tokens = tuple(as_token(t) for t in order)
    if len(set(tokens)) != len(tokens):
        seen: set = set()
        dup = next(t for t in tokens if t in seen or seen.add(t))  # type: ignore[func-returns-value]
        raise ValueError(f"order names frame {clip('/'.join(dup))} more than once")
    return tokens


def _token_key(token: Token) -> Tuple[str, str, int, str]:
    """Sort key of the dataset's order: split, segment, then timestamps numerically."""
    return (token[0], token[1], len(token[2]), token[2])


def _order_sensitive_ties(evidence: Sequence[FrameEvidence], tie_order: TieOrder) -> int:
    """Confidences whose rank can change when the frames are reordered.

    Under ``"stable"`` these are the confidences tied with one in another
    frame; under ``"kit"`` (an unstable sort) every tied confidence.
    """
    total = 0
    for name in ("lane_conf", "area_conf", "te_conf"):
        if evidence and not hasattr(evidence[0], name):
            continue  # areas: lane-segment task only
        parts = [getattr(e, name) for e in evidence]
        conf = np.concatenate(parts) if parts else np.zeros(0)
        if len(conf) < 2:
            continue
        if TieOrder(tie_order) is TieOrder.KIT:
            total += kitsort.count_tied(conf)
            continue
        frame = np.repeat(np.arange(len(parts)), [len(p) for p in parts])
        by = np.lexsort((frame, conf))
        c, f = conf[by], frame[by]
        starts = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
        spans = np.maximum.reduceat(f, starts) > np.minimum.reduceat(f, starts)
        sizes = np.diff(np.r_[starts, len(c)])
        total += int(sizes[spans].sum())
    return total


def _warn_if_order_sensitive(evidence: Sequence[FrameEvidence], tie_order: TieOrder) -> None:
    keys = [_token_key(e.token) for e in evidence]
    if all(a <= b for a, b in zip(keys, keys[1:])):
        return  # in the dataset's token order, as the GT collections and the JSON tree are
    tied = _order_sensitive_ties(evidence, tie_order)
    if tied:
        warnings.warn(
            f"the frames, as added and merged, are not in token order, and {tied} tied confidence(s) can change rank "
            "with the frames' order, so the numbers may differ from a one-shot evaluation; pass the ground truth's "
            "token order as order=... to Evaluator or compute()",
            OLV2BenchWarning,
            stacklevel=3,
        )


def result_from_evidence(
    evidence: Sequence[Any],
    config: EvalConfig,
    submission: Optional[Mapping[str, Any]] = None,
    *,
    point_interval: Optional[int] = None,
    breakdowns: BreakdownsLike = None,
    task: Union[str, Task] = DEFAULT_TASK,
) -> Result:
    """Aggregate per-frame evidence (in evaluation order) into a :class:`Result`.

    ``breakdowns`` may name ``close-far`` and ``intersection`` only where the
    evidence was computed with them (``FrameEvidence.parts``); ``task`` is the
    task the evidence is of (lane-segment evidence comes from
    :func:`~olv2bench.metrics.lanesegment_eval.lanesegment_evidence`).

    Raises
    ------
    ValueError
        ``evidence`` is empty, or lacks a part that ``breakdowns`` names.
    """
    spec = task_spec(task)
    parts = Breakdowns.parse(breakdowns)
    _no_group(parts)
    spec.check_breakdowns(parts)
    return _result(evidence, config, submission or {}, point_interval=point_interval, breakdowns=parts, spec=spec)


def _no_group(breakdowns: Breakdowns) -> None:
    """Refuse the group breakdown where no ground truth labels the frames."""
    if breakdowns.group:
        raise ValueError("the group breakdown labels frames through the ground truth: use evaluate() or "
                         "evaluate_protocols() with groups=...")


def _unwrap(entry: Any, key: str, spec: TaskSpec) -> Any:
    """Accept a whole collection entry (``{"annotation": ...}``) where its inner dict is expected."""
    if isinstance(entry, Mapping) and key in entry and spec.frame_key not in entry:
        return entry[key]
    return entry


def _result(
    evidence: Sequence[Any],
    config: EvalConfig,
    submission: Mapping[str, Any],
    *,
    notes: Sequence[str] = (),
    point_interval: Optional[int] = None,
    breakdowns: Optional[Breakdowns] = None,
    label: str = "",
    spec: Optional[TaskSpec] = None,
    agg: Optional[Aggregate] = None,
    groups: Optional[Mapping[Token, Optional[str]]] = None,
    frames_sha256: Optional[str] = None,
    groups_sha256: Optional[str] = None,
) -> Result:
    """The result of ``evidence``; ``notes`` (already warned about) join its warnings.

    ``breakdowns`` adds the parts' results; ``label`` names the part in its
    warnings; ``spec`` is the task of the evidence (default centerline); ``agg``
    is the aggregate of ``evidence`` under ``config`` where already computed
    (:func:`~olv2bench.metrics.aggregate.aggregate_protocols` shares DET between protocols).
    ``groups`` labels every frame for the group breakdown (None: no label);
    ``frames_sha256`` and ``groups_sha256`` go into the ground-truth identity.
    """
    spec = task_spec(DEFAULT_TASK) if spec is None else spec
    if not evidence:
        raise ValueError("no frame to score: a result needs at least one frame")
    if agg is None:
        agg = spec.aggregate(evidence, config)
    for w in agg.warnings:
        warnings.warn(f"{label}: {w}" if label else w, OLV2BenchWarning, stacklevel=3)
    parts: Dict[str, Result] = {}
    kinds: Dict[str, str] = {}
    if breakdowns:
        for kind, names in FRAME_PARTS.items():
            if not getattr(breakdowns, kind):
                continue
            for name in names:
                if any(name not in ev.parts for ev in evidence):
                    raise ValueError(f"the evidence has no {name!r} part; compute it with breakdowns={kind!r}")
                parts[name] = _result([ev.parts[name] for ev in evidence], config, {}, point_interval=point_interval,
                                      label=f"{name} ({config.protocol.value})", spec=spec)
                kinds[name] = kind
        if breakdowns.segment:
            for name, seg in _segments(evidence).items():
                if name in parts:
                    raise InputError(f"segment id {clip(name)!r} is also the name of a breakdown part; "
                                     "score the segment breakdown on its own")
                parts[name] = _result(seg, config, {}, point_interval=point_interval,
                                      label=f"segment {clip(name)} ({config.protocol.value})", spec=spec)
                kinds[name] = "segment"
        if breakdowns.group:
            if groups is None:
                raise ValueError("the group breakdown needs every frame's group label")
            for name, members in _groups(evidence, groups).items():
                if name in parts:
                    raise InputError(f"group label {clip(name)!r} is also the name of another breakdown part; "
                                     "score the group breakdown on its own")
                parts[name] = _result(members, config, {}, point_interval=point_interval,
                                      label=f"group {clip(name)} ({config.protocol.value})", spec=spec)
                kinds[name] = "group"
    return Result(
        config=config,
        metrics=agg.metrics,
        lane_ap=agg.lane_ap,
        attribute_ap=agg.attribute_ap,
        counts=agg.counts,
        ties=agg.ties,
        top_vertices=agg.top_vertices,
        warnings=tuple(notes) + agg.warnings,
        f_score=agg.f_score,
        fscore_counts=agg.fscore_counts,
        submission=dict(submission),
        version=__version__,
        task=spec.name,
        area_ap=agg.area_ap,
        ground_truth=GroundTruthIdentity.of([e.token for e in evidence], point_interval,
                                            frames_sha256=frames_sha256, groups_sha256=groups_sha256),
        breakdowns=parts,
        breakdown_kinds=kinds,
        breakdown_config=breakdowns if breakdowns else None,
        evidence=tuple(evidence),
    )


def _segments(evidence: Sequence[FrameEvidence]) -> Dict[str, List[FrameEvidence]]:
    """Frames by segment, in order of first appearance (keyed ``split/segment`` where ids repeat across splits)."""
    groups: Dict[Tuple[str, str], List[FrameEvidence]] = {}
    for ev in evidence:
        groups.setdefault((ev.token[0], ev.token[1]), []).append(ev)
    seen: Dict[str, int] = {}
    for _, seg in groups:
        seen[seg] = seen.get(seg, 0) + 1
    return {(f"{split}/{seg}" if seen[seg] > 1 else seg): evs for (split, seg), evs in groups.items()}


def _groups(evidence: Sequence[FrameEvidence], labels: Mapping[Token, Optional[str]]) -> Dict[str, List[FrameEvidence]]:
    """Frames by group label, in order of first appearance; the unlabelled ones last, as :data:`UNGROUPED_PART`."""
    out: Dict[str, List[FrameEvidence]] = {}
    rest: List[FrameEvidence] = []
    for ev in evidence:
        name = labels.get(ev.token)
        if name is None:
            rest.append(ev)
        else:
            out.setdefault(name, []).append(ev)
    if rest:
        if UNGROUPED_PART in out:
            raise InputError(f"the group map uses the label {UNGROUPED_PART!r}, which names the frames without a "
                             "label; rename it")
        out[UNGROUPED_PART] = rest
    return out


def _check_interval(point_interval: Optional[int], task: Union[str, Task, TaskSpec]) -> Optional[int]:
    if point_interval is None:
        return None
    if isinstance(point_interval, bool) or not isinstance(point_interval, (int, np.integer)) or point_interval < 1:
        raise ValueError(f"point_interval must be a positive integer, got {point_interval!r}")
    spec = task_spec(task)
    if not spec.point_interval:
        raise ValueError(f"point_interval applies to the centerline task, not to the {spec.name} task (lane segments "
                         "are resampled to fixed point counts: olv2bench.open_ground_truth reads the -ls.json tree "
                         "that way)")
    return int(point_interval)


def _as_ground_truth(gt: Any, task: Optional[str] = None, point_interval: Optional[int] = None,
                     frames: Any = None) -> GroundTruth:
    if isinstance(gt, GroundTruth):
        if point_interval is not None:
            raise ValueError("point_interval applies to ground truth given as dicts or as a JSON tree, not to a "
                             "GroundTruth already read")
        out = gt
    elif isinstance(gt, (str, os.PathLike)):
        from .io import open_ground_truth

        out = open_ground_truth(gt, task=task, point_interval=point_interval, frames=frames)
        frames = None  # chosen while reading
    else:
        if point_interval is not None:
            from .io.json_tree import subsample_lanes

            _check_interval(point_interval, task or DEFAULT_TASK)
            if isinstance(gt, Mapping) and "results" not in gt:
                gt = {k: (dict(v, annotation=subsample_lanes(v["annotation"], point_interval))
                          if isinstance(v, Mapping) and "annotation" in v else v) for k, v in gt.items()}
        out = ground_truth_from_dict(gt, source="ground_truth", task=task)
        if point_interval is not None:
            _check_interval(point_interval, out.task)
            out = dataclasses.replace(out, point_interval=int(point_interval))
        spec = task_spec(out.task)
        count = spec.raw_lanes
        raw = [n for n in (count(f) for f in out.frames.values()) if n] if count is not None else []
        if raw:
            warnings.warn(raw_lanes_warning(sum(raw), len(raw), lanesegment=not spec.point_interval),
                          OLV2BenchWarning, stacklevel=4)
    if frames is not None:
        from .io import as_frame_list

        out = select_frames(out, as_frame_list(frames))
    out.check_not_empty()  # of no task: that is what is wrong with it
    _same_task(out.task, task, out.source)
    return out


def _as_predictions(pred: Any, task: Optional[str] = None) -> Predictions:
    if isinstance(pred, Predictions):
        out = pred
    elif isinstance(pred, (str, os.PathLike)):
        from .io import open_predictions

        out = open_predictions(pred)
    else:
        return predictions_from_dict(pred, source="predictions", task=task)
    if task is not None and not out.is_of(task_spec(task).name):
        _same_task(out.task, task, out.source)
    return out


def _same_task(found: str, wanted: Optional[str], source: str) -> None:
    if wanted is not None and task_spec(found).name != task_spec(wanted).name:
        raise InputError(f"the frames are of the {found} task, not {task_spec(wanted).name}", source=source)


def _pairs(
    gt: GroundTruth, pred: Predictions, allow_missing_frames: bool, gt_frames_only: bool
) -> Tuple[List[Tuple[Any, Any]], List[str]]:
    """The pairs of :func:`pair_frames` and the notes to warn about."""
    if not pred.is_of(gt.task):
        raise InputError(
            f"the predictions are of the {pred.task} task but the ground truth ({clip(gt.source)}) is of the "
            f"{gt.task} task",
            source=pred.source,
        )
    notes = []
    extra = [t for t in pred.frames if t not in gt.frames]
    if extra and not gt_frames_only:
        raise InputError(
            f"{len(extra)} predicted frame(s) are not in the ground truth ({clip(gt.source)}), e.g. "
            + ", ".join(clip("/".join(t), 60) for t in extra[:3])
            + " (use {option} to score the ground truth's frames only)",
            source=pred.source,
            option="gt_frames_only=True",
        )
    if extra:
        notes.append(
            f"{clip(pred.source)}: left out {len(extra)} of {len(pred.frames)} predicted frame(s) that are not in "
            f"the ground truth; scored its {len(gt.frames)} frame(s) only"
        )
    missing = [t for t in gt.frames if t not in pred.frames]
    if missing and not allow_missing_frames:
        raise InputError(
            f"{len(missing)} of {len(gt.frames)} ground-truth frame(s) have no prediction, e.g. "
            + ", ".join(clip("/".join(t), 60) for t in missing[:3])
            + " (use {option} to score them as empty)",
            source=pred.source,
            option="allow_missing_frames=True",
        )
    if missing:
        notes.append(
            f"{clip(pred.source)}: {len(missing)} of {len(gt.frames)} frames have no prediction and are scored as empty"
        )
    empty = task_spec(gt.task).empty_pred_frame
    pairs = []
    for token, g in gt.frames.items():
        p = pred.frames.get(token)
        pairs.append((g, p if p is not None else empty(token)))
    return pairs, notes


def pair_frames(
    gt: GroundTruth, pred: Predictions, allow_missing_frames: bool = False, gt_frames_only: bool = False
) -> List[Tuple[Any, Any]]:
    """GT and predicted frames side by side, in GT order, after checking the sets.

    Parameters
    ----------
    gt : GroundTruth
    pred : Predictions
    allow_missing_frames : bool
        Pair GT frames without a prediction with an empty prediction (warns).
    gt_frames_only : bool
        Leave out predicted frames the GT does not have (warns with the count).

    Raises
    ------
    InputError
        GT and predictions of different tasks; predictions for frames the GT
        does not have (unless ``gt_frames_only``); frames without a prediction
        (unless ``allow_missing_frames``).
    """
    pairs, notes = _pairs(gt, pred, allow_missing_frames, gt_frames_only)
    for note in notes:
        warnings.warn(note, OLV2BenchWarning, stacklevel=2)
    return pairs


def evaluate_protocols(
    ground_truth: Any,
    predictions: Any,
    protocols: Sequence[Union[str, Protocol]] = ("v1.1",),
    *,
    config: Optional[EvalConfig] = None,
    tie_order: Union[str, TieOrder, None] = None,
    allow_missing_frames: bool = False,
    gt_frames_only: bool = False,
    jobs: int = 1,
    progress: Optional[Progress] = None,
    breakdowns: BreakdownsLike = None,
    close_far_x_m: Optional[float] = None,
    task: Optional[str] = None,
    point_interval: Optional[int] = None,
    frames: Any = None,
    groups: Any = None,
) -> Dict[str, Result]:
    """Score one prediction set under several protocols at the cost of about one.

    Geometry, matching, DET and the evidence the protocols share are computed
    once; only the protocol-specific TOP step runs per protocol.

    Parameters
    ----------
    ground_truth, predictions, config, tie_order, allow_missing_frames, gt_frames_only, jobs, progress
        As in :func:`evaluate` (``config.protocol`` is ignored).
    point_interval
        As in :func:`evaluate`.
    breakdowns, close_far_x_m, frames, groups
        As in :func:`evaluate`.
    protocols : sequence of {"v1.0", "v1.1"}

    The task (centerline or lane segment) is read from the inputs; ``task``
    insists on one (bad input of the other task is refused).

    Returns
    -------
    dict of str to Result
        Keyed by protocol version, in the order asked.
    """
    from .parallel import check_jobs, evidence_for_pairs

    check_jobs(jobs)
    protos = _protocol_set(protocols)
    base = make_config(config, protos[0], tie_order)
    gt = _as_ground_truth(ground_truth, task, point_interval, frames)
    spec = task_spec(gt.task)
    parts = Breakdowns.parse(breakdowns, close_far_x_m)
    spec.check_breakdowns(parts)
    group_map: Optional[GroupMap] = None
    labels: Optional[Dict[Token, Optional[str]]] = None
    if groups is not None:
        from .io import as_group_map

        group_map = as_group_map(groups)
        parts = dataclasses.replace(parts, group=True)
        labels = group_labels(gt, group_map)
        unlabelled = sum(1 for v in labels.values() if v is None)
        if unlabelled:
            warnings.warn(f"{clip(group_map.source)}: {unlabelled} of {len(labels)} frame(s) have no group (neither "
                          f"their segment id nor their log id is in the map); scored together as {UNGROUPED_PART!r}",
                          OLV2BenchWarning, stacklevel=3)
    elif parts.group:
        raise InputError("the group breakdown needs a group map: {option}", option="groups=FILE")
    if parts.intersection:
        check_intersection_flags(list(gt.frames.values()), source=gt.source)
    pred = _as_predictions(predictions, task)
    pairs, notes = _pairs(gt, pred, allow_missing_frames, gt_frames_only)
    for note in notes:
        warnings.warn(note, OLV2BenchWarning, stacklevel=3)
    evidence = evidence_for_pairs(pairs, base, protos, jobs=jobs, progress=progress, breakdowns=parts,
                                  task=spec.name)
    log.debug("scored %d frames", len(evidence))
    # Where the task shares work between protocols (centerline: DET and counts once), every protocol's at once.
    aggs: Dict[Protocol, Aggregate] = (spec.aggregate_protocols(evidence, base, protos)
                                       if evidence and spec.aggregate_protocols is not None else {})
    return {
        p.value: _result(evidence, make_config(base, p), pred.metadata, notes=notes, point_interval=gt.point_interval,
                         breakdowns=parts, spec=spec, agg=aggs.get(p), groups=labels,
                         frames_sha256=gt.frames_sha256,
                         groups_sha256=None if group_map is None else group_map.sha256)
        for p in protos
    }


def evaluate(
    ground_truth: Any,
    predictions: Any,
    protocol: Union[str, Protocol, None] = None,
    *,
    config: Optional[EvalConfig] = None,
    tie_order: Union[str, TieOrder, None] = None,
    allow_missing_frames: bool = False,
    gt_frames_only: bool = False,
    jobs: int = 1,
    progress: Optional[Progress] = None,
    breakdowns: BreakdownsLike = None,
    close_far_x_m: Optional[float] = None,
    task: Optional[str] = None,
    point_interval: Optional[int] = None,
    frames: Any = None,
    groups: Any = None,
) -> Result:
    """Score a prediction set against ground truth.

    Parameters
    ----------
    ground_truth : GroundTruth, path, or the official GT dict
        ``{(split, segment_id, timestamp): {..., "annotation": {...}}}``; a
        path is read as ``olv2bench score`` reads GT (pickle, Parquet, JSON tree).
    predictions : Predictions, path, or the official submission dict
        ``{"method": ..., "results": {token: {"predictions": {...}}}}``.
    protocol : {"v1.1", "v1.0"}, optional
        Shortcut for ``config.protocol`` (default v1.1).
    config : EvalConfig, optional
        Everything that decides the numbers (default: ``EvalConfig()``, the
        official leaderboard's settings).
    tie_order : {"kit", "stable"}, optional
        Shortcut for ``config.tie_order`` (default ``"kit"``).
    allow_missing_frames : bool
        Score GT frames without a prediction as empty predictions (warns).
    gt_frames_only : bool
        Score a prediction set that covers more frames than the GT on the GT's
        frames only, leaving the others out (warns with the count); without
        it, predicted frames outside the GT are an error.
    jobs : int
        Processes to spread frames over (results are identical); at most
        :data:`~olv2bench.parallel.JOBS_PER_CPU` per usable CPU.
    progress : callable, optional
        Called as ``progress(done, total)`` while frames are scored (the
        command line draws a bar on a terminal with it).
    breakdowns : str, sequence of str or Breakdowns, optional
        Parts to score on their own besides the whole set, as
        ``"close-far,intersection,segment"`` or a list of those names:
        ``close`` / ``far`` (every lane point within ``|x| <= close_far_x_m``,
        SMERF's split), ``intersection`` / ``non_intersection`` (GT lanes by
        their ``is_intersection_or_connector`` flag, which the GT must then
        carry; predicted lanes by their nearest GT lane), every segment, and
        ``group`` (every group of ``groups``). The parts are in
        ``Result.breakdowns``, as Results.
    close_far_x_m : float, optional
        The close/far limit in metres (default 25).
    task : {"centerline", "lanesegment"} or a registered task's name, optional
        Insist on a task (by default it is read from the inputs; bad input
        of another task is refused; ``olv2bench.tasks.register_task`` adds tasks). Both tasks have the same breakdowns
        (for lane segments see ``docs/lanesegment.md``).
    point_interval : int, optional
        Centerline ground truth given as dicts: keep every N-th point of each
        GT lane, as float32, as the official preprocessing does (20 for val
        and test annotations read straight from the dataset's info files);
        a JSON-tree path: as :func:`~olv2bench.io.open_ground_truth`. Without
        it, GT dicts whose val or test lanes have the info files' 201 points
        are scored as given, with one warning (:class:`OLV2BenchWarning`).
    frames : path, FrameList, list of tokens or data dict, optional
        Score only these GT frames, in this order: a frame-list file
        (SMERF's ``split segment_id timestamp`` lines, a JSON list of such
        triples, or the kit's data dict ``{split: {segment_id: [timestamps]}}``),
        or the same as Python values. A JSON-tree GT given at its root reads
        them from every split folder they name. Listed frames the GT lacks
        are an error; predictions outside the list follow ``gt_frames_only``.
        The result records the list's SHA-256.
    groups : path, GroupMap or dict, optional
        A group map (segment id or log id ``meta_data.source_id`` to label,
        as SMERF's city pickles): adds the ``group`` breakdown, one part a
        label, plus one for frames without a label (warns with the count).
        The result records the map's SHA-256 (``docs/geography.md``).

    Returns
    -------
    Result

    Raises
    ------
    InputError
        Bad input, including a ground truth without frames (an InputError is
        a ValueError), or ``breakdowns`` names ``intersection`` and a GT lane
        has no ``is_intersection_or_connector`` flag.

    Examples
    --------
    >>> evaluate(gt, pred, config=EvalConfig(protocol="v1.0"))["OLS"]  # doctest: +SKIP
    """
    cfg = make_config(config, protocol, tie_order)
    return evaluate_protocols(
        ground_truth,
        predictions,
        (cfg.protocol,),
        config=cfg,
        allow_missing_frames=allow_missing_frames,
        gt_frames_only=gt_frames_only,
        jobs=jobs,
        progress=progress,
        breakdowns=breakdowns,
        close_far_x_m=close_far_x_m,
        task=task,
        point_interval=point_interval,
        frames=frames,
        groups=groups,
    )[cfg.protocol.value]

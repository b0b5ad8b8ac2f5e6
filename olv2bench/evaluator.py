"""The public engine: :func:`evaluate` (one shot) and :class:`Evaluator` (streamed).

Both run the same stages, each the task's (:class:`~olv2bench.tasks.TaskSpec`) —
validate frames, per-frame evidence, the aggregate over the evidence — so a
stream, a batch or a merge of evaluators gives exactly the one-shot numbers
when frames arrive in the same order.

The protocol is given one way in each API: ``protocol=`` to :func:`evaluate`
(one result), ``protocols=`` to :func:`evaluate_protocols` and to
:class:`Evaluator` (one result per protocol; ``Evaluator.compute`` gives the
first). It is an argument of the call, not a field of the configuration,
because the call decides what it returns and, for the evaluator, which
evidence it keeps; it is what ``--protocol`` maps to on the command line, and
a training loop names it without building an :class:`EvalConfig`.
``EvalConfig.protocol`` records it in ``Result.config``.
``evaluate(config=EvalConfig(protocol=...))``, ``Evaluator(protocol=...)``
and ``Evaluator.compute(protocol=...)`` still work for one release, with a
DeprecationWarning naming the replacement.

:func:`evaluate` and :func:`evaluate_protocols` share one implementation
(``_evaluate``), one record of their keyword options (``_Options``) and one
text of their parameters. Frame pairing is :mod:`olv2bench.frames.pairing`,
result assembly :func:`olv2bench.result.assemble_result`.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import warnings
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, TypeVar, Union

import numpy as np

from .config import Breakdowns, EvalConfig
from .constants import DEFAULT_PROTOCOL, UNGROUPED_PART, Protocol, Task, TieOrder
from .errors import InputError, OLV2BenchWarning, clip
from .frames.dataset import GroundTruth, Predictions, ground_truth_from_dict, predictions_from_dict
from .frames.frame import Frame, Token, as_token
from .frames.pairing import frame_pairs, pair_frames
from .frames.rules import RangeCounts, count_out_of_range, raw_lanes_warning
from .frames.selection import GroupMap, group_labels, select_frames
from .frames.tasks import DEFAULT_TASK
from .io._atomic import write_atomic
from .metrics import kitsort
from .metrics.aggregate import Aggregate
from .metrics.breakdown import check_intersection_flags
from .metrics.evidence import FrameEvidence
from .result import Result, assemble_result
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


def _deprecated(message: str, stacklevel: int) -> None:
    """A :class:`DeprecationWarning` for a way of giving the protocol kept for one release (``stacklevel``: the caller's)."""
    warnings.warn(message + " (the old way is removed in the next release; the numbers are the same)",
                  DeprecationWarning, stacklevel=stacklevel + 1)


def _evaluate_config(protocol: _Choice, config: Optional[EvalConfig], tie_order: Union[str, TieOrder, None]) -> EvalConfig:
    """:func:`evaluate`'s configuration: ``protocol=`` decides; a config's own protocol, where it is not the
    default and ``protocol`` is not given, is the deprecated way (still followed, with a warning)."""
    if protocol is None and isinstance(config, EvalConfig) and config.protocol is not DEFAULT_PROTOCOL:
        _deprecated(f"evaluate(config=EvalConfig(protocol={config.protocol.value!r})) is deprecated: pass "
                    f"protocol={config.protocol.value!r} to evaluate() (config.protocol only records the protocol "
                    "in Result.config)", stacklevel=3)
    return make_config(config, protocol, tie_order)


def _evaluator_protocols(
    protocol: _Choice, base: EvalConfig, config_given: bool,
    protocols: Union[str, Protocol, Sequence[Union[str, Protocol]], None],
) -> Tuple[EvalConfig, Tuple[Protocol, ...]]:
    """An :class:`Evaluator`'s configuration (its protocol :meth:`~Evaluator.compute`'s) and the protocols it keeps.

    ``protocols=`` is the one way; ``protocol=`` and a config's own protocol are followed as before for one
    release, with a DeprecationWarning naming the replacement.
    """
    if protocol is not None:
        cfg = make_config(base, protocol)
        named = cfg.protocol.value
        if protocols is None:
            _deprecated(f"Evaluator(protocol={named!r}) is deprecated: use Evaluator(protocols={named!r})", stacklevel=3)
            return cfg, (cfg.protocol,)
        held = _protocol_set(protocols)
        _deprecated(f"Evaluator(protocol={named!r}, protocols=...) is deprecated: list {named!r} first in protocols= "
                    "(compute() gives the first)", stacklevel=3)
        if cfg.protocol not in held:
            raise ValueError(f"protocol {named} is not among protocols {[p.value for p in held]}")
        return cfg, held
    if protocols is None:
        if config_given and base.protocol is not DEFAULT_PROTOCOL:
            named = base.protocol.value
            _deprecated(f"Evaluator(config=EvalConfig(protocol={named!r})) is deprecated: use "
                        f"Evaluator(protocols={named!r}, config=...)", stacklevel=3)
        return base, (base.protocol,)
    held = _protocol_set(protocols)
    if not config_given or base.protocol is held[0]:
        return make_config(base, held[0]), held
    if base.protocol in held:  # the config's protocol chose compute()'s among protocols
        _deprecated(f"choosing compute()'s protocol through config.protocol ({base.protocol.value!r}) is deprecated: "
                    f"list {base.protocol.value!r} first in protocols= (compute() gives the first)", stacklevel=3)
        return base, held
    if base.protocol is DEFAULT_PROTOCOL:  # a config that names no protocol but its default
        return make_config(base, held[0]), held
    raise ValueError(f"protocol {base.protocol.value} (config.protocol) is not among protocols "
                     f"{[p.value for p in held]}")


class Evaluator:
    """Streamed evaluation with ``update`` / ``merge`` / ``compute`` / ``reset``.

    Its state is the per-frame evidence (confidences, tp flags, matches and
    topology APs), a few kilobytes a frame, so evaluators on several workers
    can be merged and a result computed once.

    Parameters
    ----------
    protocol : {"v1.1", "v1.0"}, optional
        .. deprecated:: (removed in the next release)
           Use ``protocols="v1.0"`` (the same numbers).
    tie_order : {"kit", "stable"}, optional
        Order of tied confidences (a shortcut for ``config.tie_order``);
        ``"kit"`` reproduces the official kit.
    config : EvalConfig, optional
        Everything else that decides the numbers (default: ``EvalConfig()``).
        Its ``protocol`` is not the way to choose one (use ``protocols``):
        a non-default one is still followed, with a DeprecationWarning, for
        one release.
    protocols : {"v1.0", "v1.1"} or a sequence of them, optional
        The protocols to score, chosen here and only here (default
        ``"v1.1"``): one name, or several to keep evidence for each.
        Geometry, matching and DET are computed once for all of them; only
        the TOP step is repeated. :meth:`compute` gives the first of them,
        :meth:`compute_all` every one. (The constructor is where the
        evidence is decided, so a training loop names its protocols once;
        ``olv2bench score --protocol both`` is ``protocols=("v1.0", "v1.1")``.)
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
        centerline). The built-in tasks have the same breakdowns; a registered
        task, those of its ``breakdown_kinds``.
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
        protocols: Union[str, Protocol, Sequence[Union[str, Protocol]], None] = None,
        order: Optional[Iterable[Any]] = None,
        breakdowns: BreakdownsLike = None,
        close_far_x_m: Optional[float] = None,
        task: Union[str, Task] = DEFAULT_TASK,
        point_interval: Optional[int] = None,
    ) -> None:
        base, held = _evaluator_protocols(protocol, make_config(config, None, tie_order), config is not None, protocols)
        self._setup(base, held, task, Breakdowns.parse(breakdowns, close_far_x_m), point_interval, order)

    def _setup(self, config: EvalConfig, protocols: Tuple[Protocol, ...], task: Union[str, Task],
               breakdowns: Breakdowns, point_interval: Optional[int], order: Optional[Iterable[Any]]) -> None:
        """Everything the constructor sets, from settled values (``config.protocol`` is :meth:`compute`'s)."""
        self._task: TaskSpec = task_spec(task)
        self.point_interval = _check_interval(point_interval, self._task)
        self.breakdowns = breakdowns
        _no_group(self.breakdowns)
        self._task.check_breakdowns(self.breakdowns)
        self._protocols: Tuple[Protocol, ...] = protocols
        self.config = config
        self._evidence: List[Any] = []
        self._tokens: Dict[Token, int] = {}
        self._order: Optional[Tuple[Token, ...]] = None
        self._placed: frozenset = frozenset()
        self._ranges = RangeCounts()
        self._raw_lanes = (0, 0)  # GT lanes of the info files' 201 points, and their frames
        self._computing_all = False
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
            raise InputError(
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

        Raises
        ------
        InputError
            The frame was already added (a sampler that pads its last shard
            repeats frames) or is not in the evaluator's ``order``; a frame
            that breaks the frame rules.
        """
        tok = as_token(token)
        if tok in self._tokens:
            raise InputError(f"frame {clip('/'.join(tok))} was already added; each frame counts once")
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
            raise InputError(f"frame {clip('/'.join(ev.token))} was already added; each frame counts once")
        self._tokens[ev.token] = len(self._evidence)
        self._evidence.append(ev)

    def merge(self, other: "Evaluator") -> "Evaluator":
        """Append another evaluator's frames after this one's (returns self).

        Raises
        ------
        ValueError
            Different configurations, protocols or orders.
        InputError
            A frame both hold; a frame outside the order (an ``InputError`` is
            a ``ValueError``).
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
            raise InputError(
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
        if self._task.evidence_codec is None:
            raise ValueError(f"a {self.task} evaluator cannot be saved: the checked format holds the evidence of "
                             "tasks with an evidence codec only (TaskSpec.evidence_codec)")
        return EvaluatorState(task=task, config=self.config, protocols=self._protocols,
                              breakdowns=self.breakdowns, order=self._order, ranges=self._ranges,
                              evidence=tuple(self._evidence), point_interval=self.point_interval,
                              raw_lanes=self._raw_lanes)

    @classmethod
    def _from_state(cls, state: EvaluatorState, source: str) -> "Evaluator":
        ev = cls.__new__(cls)  # the state's protocols and configuration as saved, through no deprecated argument
        ev._setup(state.config, tuple(state.protocols), state.task, state.breakdowns, state.point_interval, state.order)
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

        Raises
        ------
        ValueError
            The evaluator's task has no evidence codec
            (:attr:`~olv2bench.tasks.TaskSpec.evidence_codec`; the built-in
            tasks have one): the checked format lays out only such evidence
            (so do :meth:`save` and pickling).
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
        """The metrics over every frame added so far, under the first of :attr:`protocols`.

        Parameters
        ----------
        submission : dict, optional
            Metadata to record in the result.
        protocol : {"v1.0", "v1.1"}, optional
            .. deprecated:: (removed in the next release)
               One of the protocols held; use ``compute_all()[protocol]``
               (the same numbers): the protocols are chosen once, by the
               constructor's ``protocols``.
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
            No frame was added; a protocol without evidence.
        InputError
            ``order`` misses a frame that was added, names one that was not,
            or names one twice (an ``InputError`` is a ``ValueError``).
        """
        if protocol is not None and not self._computing_all:  # compute_all asks for each protocol
            _deprecated(f"Evaluator.compute(protocol={str(getattr(protocol, 'value', protocol))[:20]!r}) is "
                        "deprecated: use compute_all()[protocol] (the protocols are the constructor's protocols=)",
                        stacklevel=2)
        if not self._evidence:
            raise ValueError("no frame was added: there is nothing to compute")
        if not self._computing_all:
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
        return assemble_result(evidence, config, submission or {}, breakdowns=self.breakdowns, spec=self._task,
                               point_interval=self.point_interval)

    def compute_all(
        self, submission: Optional[Mapping[str, Any]] = None, *, order: Optional[Iterable[Any]] = None
    ) -> Dict[str, Result]:
        """One result per protocol held, keyed by version (``"v1.0"``, ``"v1.1"``); ``order`` as in :meth:`compute`."""
        if self._evidence:
            self._warn_ranges()
        self._computing_all = True
        try:
            return {p.value: self.compute(submission, protocol=p, order=order) for p in self._protocols}
        finally:
            self._computing_all = False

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
            raise InputError(
                f"order names {len(unknown)} frame(s) that were never added, e.g. {clip('/'.join(unknown[0]))}; "
                "the numbers would not be those of the full ordered set (pass only the tokens of the frames added "
                "to score a subset)"
            )
        if len(order) != len(self._tokens):
            placed = set(order)
            missing = [t for t in self._tokens if t not in placed]
            raise InputError(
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
        raise InputError(f"order names frame {clip('/'.join(dup))} more than once")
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
    return assemble_result(evidence, config, submission or {}, point_interval=point_interval, breakdowns=parts, spec=spec)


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
                          OLV2BenchWarning, stacklevel=3)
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


#: The parameters :func:`evaluate` and :func:`evaluate_protocols` share, written once: the inputs ...
_INPUTS_DOC = """\
    ground_truth : GroundTruth, path, or the official GT dict
        ``{(split, segment_id, timestamp): {..., "annotation": {...}}}``; a
        path is read as ``olv2bench score`` reads GT (pickle, Parquet, JSON tree).
    predictions : Predictions, path, or the official submission dict
        ``{"method": ..., "results": {token: {"predictions": {...}}}}``.
"""

#: ... and the keyword options (in :class:`_Options`, besides ``config`` and ``tie_order``).
_OPTIONS_DOC = """\
    config : EvalConfig, optional
        Everything else that decides the numbers (default: ``EvalConfig()``,
        the official leaderboard's settings). Its ``protocol`` is not the way
        to choose one (see above).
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
        of another task is refused; ``olv2bench.tasks.register_task`` adds tasks). The built-in tasks have the
        same breakdowns (for lane segments see ``docs/lanesegment.md``); a registered task, those of its
        ``breakdown_kinds``.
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
"""

_F = TypeVar("_F", bound=Callable[..., Any])


def _shared_parameters(func: _F) -> _F:
    """Write :data:`_INPUTS_DOC` and :data:`_OPTIONS_DOC` into ``func``'s docstring at its markers."""
    if func.__doc__:  # None under python -OO
        func.__doc__ = func.__doc__.replace("    {inputs}\n", _INPUTS_DOC).replace("    {options}\n", _OPTIONS_DOC)
    return func


@dataclasses.dataclass(frozen=True)
class _Options:
    """The keyword options of :func:`evaluate` and :func:`evaluate_protocols` but ``config`` and ``tie_order``
    (which settle the configuration, each API its own way): one record, so that the two share one implementation.

    Each field is the keyword argument of the same name (documented in :data:`_OPTIONS_DOC`);
    ``tests/test_api.py`` checks that both signatures carry exactly these, with these defaults.
    """

    allow_missing_frames: bool = False
    gt_frames_only: bool = False
    jobs: int = 1
    progress: Optional[Progress] = None
    breakdowns: BreakdownsLike = None
    close_far_x_m: Optional[float] = None
    task: Optional[str] = None
    point_interval: Optional[int] = None
    frames: Any = None
    groups: Any = None

    @classmethod
    def of(cls, arguments: Mapping[str, Any]) -> "_Options":
        """The options among a call's arguments (its ``locals()``)."""
        return cls(**{f.name: arguments[f.name] for f in dataclasses.fields(cls)})


def _evaluate(ground_truth: Any, predictions: Any, protos: Tuple[Protocol, ...], base: EvalConfig,
              options: _Options) -> Dict[str, Result]:
    """The one implementation of :func:`evaluate` and :func:`evaluate_protocols`: ``protos`` under ``base``."""
    from .parallel import check_jobs, evidence_for_pairs

    allow_missing_frames, gt_frames_only = options.allow_missing_frames, options.gt_frames_only
    jobs, progress, task = options.jobs, options.progress, options.task
    check_jobs(jobs)
    gt = _as_ground_truth(ground_truth, task, options.point_interval, options.frames)
    spec = task_spec(gt.task)
    parts = Breakdowns.parse(options.breakdowns, options.close_far_x_m)
    spec.check_breakdowns(parts)
    group_map: Optional[GroupMap] = None
    labels: Optional[Dict[Token, Optional[str]]] = None
    if options.groups is not None:
        from .io import as_group_map

        group_map = as_group_map(options.groups)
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
    pairs, notes = frame_pairs(gt, pred, allow_missing_frames, gt_frames_only)
    for note in notes:
        warnings.warn(note, OLV2BenchWarning, stacklevel=3)
    evidence = evidence_for_pairs(pairs, base, protos, jobs=jobs, progress=progress, breakdowns=parts,
                                  task=spec.name)
    log.debug("scored %d frames", len(evidence))
    # Where the task shares work between protocols (centerline: DET and counts once), every protocol's at once.
    aggs: Dict[Protocol, Aggregate] = (spec.aggregate_protocols(evidence, base, protos)
                                       if evidence and spec.aggregate_protocols is not None else {})
    return {
        p.value: assemble_result(evidence, make_config(base, p), pred.metadata, notes=notes, point_interval=gt.point_interval,
                         breakdowns=parts, spec=spec, agg=None if p not in aggs else spec.check_aggregate(aggs[p]), groups=labels,
                         frames_sha256=gt.frames_sha256,
                         groups_sha256=None if group_map is None else group_map.sha256)
        for p in protos
    }


@_shared_parameters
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
    {inputs}
    protocols : {"v1.0", "v1.1"} or a sequence of them
        The protocols to score (default ``("v1.1",)``): the one way to choose them here
        (``config.protocol`` is not read; ``olv2bench score --protocol both``
        is ``("v1.0", "v1.1")``).
    {options}

    Returns
    -------
    dict of str to Result
        Keyed by protocol version, in the order asked.

    Raises
    ------
    InputError
        As :func:`evaluate`.
    """
    protos = _protocol_set(protocols)
    return _evaluate(ground_truth, predictions, protos, make_config(config, protos[0], tie_order),
                     _Options.of(locals()))


@_shared_parameters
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
    {inputs}
    protocol : {"v1.1", "v1.0"}, optional
        The protocol to score (default v1.1): the one way to choose it, as
        ``--protocol`` on the command line. A config whose own ``protocol``
        is not the default, without ``protocol``, is still followed for one
        release, with a DeprecationWarning (``config.protocol`` records the
        protocol in ``Result.config``; it does not choose it).
    {options}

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
    >>> evaluate(gt, pred, protocol="v1.0")["OLS"]  # doctest: +SKIP
    """
    cfg = _evaluate_config(protocol, config, tie_order)
    return _evaluate(ground_truth, predictions, (cfg.protocol,), cfg, _Options.of(locals()))[cfg.protocol.value]

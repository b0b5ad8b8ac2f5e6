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

from ._version import __version__
from .config import EvalConfig
from .constants import Protocol, TieOrder
from .errors import InputError
from .frames.dataset import GroundTruth, Predictions, ground_truth_from_dict, predictions_from_dict
from .frames.frame import Frame, Token, as_token, empty_pred_frame, gt_frame, pred_frame
from .metrics.aggregate import aggregate_protocols
from .metrics.evidence import FrameEvidence, frame_evidence
from .result import Result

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


class OLV2BenchWarning(UserWarning):
    """A condition that changes how a number should be read."""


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

    Notes
    -----
    AP ranks all predictions of all frames together, so tied confidences in
    *different* frames are ordered by where their frames stand in the
    concatenation, as in the official kit. Feed frames in the ground truth's
    order (and merge evaluators in that order) to reproduce its numbers
    exactly; with ``tie_order="stable"`` ties follow that order too.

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
    ) -> None:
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
        self._evidence: List[FrameEvidence] = []
        self._tokens: Dict[Token, int] = {}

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
        gt : dict or Frame
            The frame's official ``annotation`` dict (or its collection
            entry, ``{..., "annotation": {...}}``).
        pred : dict or Frame
            The frame's official ``predictions`` dict (or ``{"predictions":
            {...}}``); arrays may be numpy arrays, lists or CPU torch tensors.
        """
        tok = as_token(token)
        if tok in self._tokens:
            raise ValueError(f"frame {'/'.join(tok)} was already added; each frame counts once")
        g = gt if isinstance(gt, Frame) else gt_frame(tok, _unwrap(gt, "annotation"))
        p = pred if isinstance(pred, Frame) else pred_frame(tok, _unwrap(pred, "predictions"))
        self._add(frame_evidence(g, p, self.config, self._protocols))

    def _add(self, ev: FrameEvidence) -> None:
        if ev.token in self._tokens:
            raise ValueError(f"frame {'/'.join(ev.token)} was already added; each frame counts once")
        self._tokens[ev.token] = len(self._evidence)
        self._evidence.append(ev)

    def merge(self, other: "Evaluator") -> "Evaluator":
        """Append another evaluator's frames after this one's (returns self)."""
        if not isinstance(other, Evaluator):
            raise TypeError(f"other must be an Evaluator, got {type(other).__name__}")
        if other.config != self.config:
            raise ValueError(
                f"cannot merge evaluators with different configurations: {self.config.to_dict()} "
                f"vs {other.config.to_dict()}"
            )
        if set(other._protocols) != set(self._protocols):
            raise ValueError(
                f"cannot merge evaluators holding different protocols: {[p.value for p in self._protocols]} "
                f"vs {[p.value for p in other._protocols]}"
            )
        for ev in other._evidence:
            self._add(ev)
        return self

    def reset(self) -> None:
        """Forget every frame."""
        self._evidence.clear()
        self._tokens.clear()

    def __len__(self) -> int:
        return len(self._evidence)

    def __getstate__(self) -> Dict[str, Any]:
        return {"config": self.config, "evidence": self._evidence, "protocols": self._protocols}

    def __setstate__(self, state: Dict[str, Any]) -> None:
        self.config = state["config"]
        self._protocols = tuple(state.get("protocols", (self.config.protocol,)))
        self._evidence = []
        self._tokens = {}
        for ev in state["evidence"]:
            self._add(ev)

    def compute(
        self, submission: Optional[Mapping[str, Any]] = None, *, protocol: Union[str, Protocol, None] = None
    ) -> Result:
        """The metrics over every frame added so far, under ``protocol`` (default: this evaluator's)."""
        config = self.config
        if protocol is not None:
            config = make_config(config, protocol)
            if config.protocol not in self._protocols:
                raise ValueError(
                    f"this evaluator keeps no evidence for {config.protocol.value}; "
                    f"create it with protocols=({', '.join(repr(p.value) for p in self._protocols + (config.protocol,))})"
                )
        return _result(self._evidence, config, submission or {})

    def compute_all(self, submission: Optional[Mapping[str, Any]] = None) -> Dict[str, Result]:
        """One result per protocol held, keyed by version (``"v1.0"``, ``"v1.1"``)."""
        return _results(self._evidence, self.config, self._protocols, submission or {})


def result_from_evidence(
    evidence: Sequence[FrameEvidence], config: EvalConfig, submission: Optional[Mapping[str, Any]] = None
) -> Result:
    """Aggregate per-frame evidence (in evaluation order) into a :class:`Result`."""
    return _result(evidence, config, submission or {})


def _unwrap(entry: Any, key: str) -> Any:
    """Accept a whole collection entry (``{"annotation": ...}``) where its inner dict is expected."""
    if isinstance(entry, Mapping) and key in entry and "lane_centerline" not in entry:
        return entry[key]
    return entry


def _result(evidence: Sequence[FrameEvidence], config: EvalConfig, submission: Mapping[str, Any]) -> Result:
    return _results(evidence, config, (config.protocol,), submission, stacklevel=4)[config.protocol.value]


def _results(
    evidence: Sequence[FrameEvidence],
    config: EvalConfig,
    protocols: Sequence[Protocol],
    submission: Mapping[str, Any],
    stacklevel: int = 3,
) -> Dict[str, Result]:
    """One result per protocol; DET and the counts are aggregated once."""
    out: Dict[str, Result] = {}
    for proto, agg in aggregate_protocols(evidence, config, protocols).items():
        for w in agg.warnings:
            warnings.warn(w, OLV2BenchWarning, stacklevel=stacklevel)
        out[proto.value] = Result(
            config=make_config(config, proto),
            metrics=agg.metrics,
            lane_ap=agg.lane_ap,
            attribute_ap=agg.attribute_ap,
            counts=agg.counts,
            ties=agg.ties,
            top_vertices=agg.top_vertices,
            warnings=agg.warnings,
            submission=dict(submission),
            version=__version__,
        )
    return out


def _as_ground_truth(gt: Any) -> GroundTruth:
    if isinstance(gt, GroundTruth):
        return gt
    if isinstance(gt, (str, os.PathLike)):
        from .io import open_ground_truth

        return open_ground_truth(gt)
    return ground_truth_from_dict(gt, source="ground_truth")


def _as_predictions(pred: Any) -> Predictions:
    if isinstance(pred, Predictions):
        return pred
    if isinstance(pred, (str, os.PathLike)):
        from .io import open_predictions

        return open_predictions(pred)
    return predictions_from_dict(pred, source="predictions")


def pair_frames(
    gt: GroundTruth, pred: Predictions, allow_missing_frames: bool = False
) -> Iterable[Tuple[Frame, Frame]]:
    """GT and predicted frames side by side, in GT order, after checking the sets.

    Raises
    ------
    InputError
        Predictions for frames the GT does not have; frames without a
        prediction (unless ``allow_missing_frames``).
    """
    extra = [t for t in pred.frames if t not in gt.frames]
    if extra:
        raise InputError(
            f"{len(extra)} predicted frame(s) are not in the ground truth ({gt.source}), e.g. "
            + ", ".join("/".join(t) for t in extra[:3]),
            source=pred.source,
        )
    missing = [t for t in gt.frames if t not in pred.frames]
    if missing and not allow_missing_frames:
        raise InputError(
            f"{len(missing)} of {len(gt.frames)} ground-truth frame(s) have no prediction, e.g. "
            + ", ".join("/".join(t) for t in missing[:3])
            + " (use {option} to score them as empty)",
            source=pred.source,
            option="allow_missing_frames=True",
        )
    if missing:
        warnings.warn(
            f"{len(missing)} of {len(gt.frames)} frames have no prediction and are scored as empty",
            OLV2BenchWarning,
            stacklevel=3,
        )
    for token, g in gt.frames.items():
        p = pred.frames.get(token)
        yield g, (p if p is not None else empty_pred_frame(token))


def evaluate_protocols(
    ground_truth: Any,
    predictions: Any,
    protocols: Sequence[Union[str, Protocol]] = ("v1.1",),
    *,
    config: Optional[EvalConfig] = None,
    tie_order: Union[str, TieOrder, None] = None,
    allow_missing_frames: bool = False,
    jobs: int = 1,
    progress: Optional[Progress] = None,
) -> Dict[str, Result]:
    """Score one prediction set under several protocols at the cost of about one.

    Geometry, matching, DET and the evidence the protocols share are computed
    once; only the protocol-specific TOP step runs per protocol.

    Parameters
    ----------
    ground_truth, predictions, config, tie_order, allow_missing_frames, jobs, progress
        As in :func:`evaluate` (``config.protocol`` is ignored).
    protocols : sequence of {"v1.0", "v1.1"}

    Returns
    -------
    dict of str to Result
        Keyed by protocol version, in the order asked.
    """
    protos = _protocol_set(protocols)
    base = make_config(config, protos[0], tie_order)
    gt = _as_ground_truth(ground_truth)
    pred = _as_predictions(predictions)
    pairs = list(pair_frames(gt, pred, allow_missing_frames))
    from .metrics.parallel import evidence_for_pairs

    evidence = evidence_for_pairs(pairs, base, protos, jobs=jobs, progress=progress)
    log.debug("scored %d frames", len(evidence))
    return _results(evidence, base, protos, pred.metadata)


def evaluate(
    ground_truth: Any,
    predictions: Any,
    protocol: Union[str, Protocol, None] = None,
    *,
    config: Optional[EvalConfig] = None,
    tie_order: Union[str, TieOrder, None] = None,
    allow_missing_frames: bool = False,
    jobs: int = 1,
    progress: Optional[Progress] = None,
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
    jobs : int
        Processes to spread frames over (results are identical).
    progress : callable, optional
        Called as ``progress(done, total)`` while frames are scored (the
        command line draws a bar on a terminal with it).

    Returns
    -------
    Result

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
        jobs=jobs,
        progress=progress,
    )[cfg.protocol.value]

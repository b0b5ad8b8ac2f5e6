"""The public engine: :func:`evaluate` (one shot) and :class:`Evaluator` (streamed).

Both run the same stages — validate frames, :func:`~olv2bench.metrics.evidence.frame_evidence`
per frame, :func:`~olv2bench.metrics.aggregate.aggregate` over the evidence — so a
stream, a batch or a merge of evaluators gives exactly the one-shot numbers
when frames arrive in the same order.
"""

from __future__ import annotations

import logging
import os
import warnings
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

from ._version import __version__
from .config import EvalConfig, Protocol
from .errors import InputError, OLV2BenchWarning
from .frames.dataset import GroundTruth, Predictions, ground_truth_from_dict, predictions_from_dict
from .frames.frame import Frame, Token, as_token, empty_pred_frame, gt_frame, pred_frame
from .frames.rules import RangeCounts, count_out_of_range
from .metrics.aggregate import aggregate
from .metrics.evidence import FrameEvidence, frame_evidence
from .metrics.kitsort import TieOrder
from .result import Result

__all__ = ["Evaluator", "evaluate", "evaluate_protocols", "result_from_evidence", "pair_frames", "OLV2BenchWarning"]

log = logging.getLogger(__name__)


def _config(protocol: Union[str, Protocol], tie_order: Union[str, TieOrder]) -> EvalConfig:
    return EvalConfig(protocol=protocol, tie_order=tie_order)


class Evaluator:
    """Streamed evaluation with ``update`` / ``merge`` / ``compute`` / ``reset``.

    Its state is the per-frame evidence (confidences, tp flags, matches and
    topology APs), a few kilobytes a frame, so evaluators on several workers
    can be merged and a result computed once.

    Parameters
    ----------
    protocol : {"v1.1", "v1.0"}
        TOP protocol version.
    tie_order : {"kit", "stable"}
        Order of tied confidences; ``"kit"`` reproduces the official kit.

    Notes
    -----
    AP ranks all predictions of all frames together, so tied confidences in
    *different* frames are ordered by where their frames stand in the
    concatenation, as in the official kit. Feed frames in the ground truth's
    order (and merge evaluators in that order) to reproduce its numbers
    exactly; with ``tie_order="stable"`` ties follow that order too.

    Examples
    --------
    >>> ev = Evaluator(protocol="v1.1")                    # doctest: +SKIP
    >>> for token, gt, pred in batches:                    # doctest: +SKIP
    ...     ev.update(token, gt["annotation"], pred)
    >>> ev.compute()["OLS"]                                # doctest: +SKIP
    """

    def __init__(self, protocol: Union[str, Protocol] = "v1.1", tie_order: Union[str, TieOrder] = "kit") -> None:
        self.config = _config(protocol, tie_order)
        self._protocols: Tuple[Protocol, ...] = (self.config.protocol,)
        self._evidence: List[FrameEvidence] = []
        self._tokens: Dict[Token, int] = {}
        self._ranges = RangeCounts()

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
        # Frames built here from dicts have not been through a reader's warning.
        for fr, built in ((g, not isinstance(gt, Frame)), (p, not isinstance(pred, Frame))):
            if built:
                c = count_out_of_range(fr)
                if c.frames:
                    self._ranges = self._ranges + c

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
        for ev in other._evidence:
            self._add(ev)
        self._ranges = self._ranges + other._ranges
        return self

    def reset(self) -> None:
        """Forget every frame."""
        self._evidence.clear()
        self._tokens.clear()
        self._ranges = RangeCounts()

    def __len__(self) -> int:
        return len(self._evidence)

    def __getstate__(self) -> Dict[str, Any]:
        return {"config": self.config, "evidence": self._evidence, "ranges": self._ranges}

    def __setstate__(self, state: Dict[str, Any]) -> None:
        self.config = state["config"]
        self._protocols = (self.config.protocol,)
        self._evidence = []
        self._tokens = {}
        self._ranges = state.get("ranges", RangeCounts())
        for ev in state["evidence"]:
            self._add(ev)

    def compute(self, submission: Optional[Mapping[str, Any]] = None) -> Result:
        """The metrics over every frame added so far.

        Values outside the documented ranges in the frames given as dicts
        (see :mod:`olv2bench.frames.rules`) are warned about here, once, with
        their counts.
        """
        if self._ranges.total:
            warnings.warn(
                f"frames added: {self._ranges.describe()} in {self._ranges.frames} frame(s); "
                "scored as the official kit scores them",
                OLV2BenchWarning,
                stacklevel=2,
            )
        return _result(self._evidence, self.config, submission or {})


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
    agg = aggregate(evidence, config)
    for w in agg.warnings:
        warnings.warn(w, OLV2BenchWarning, stacklevel=3)
    return Result(
        config=config,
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
            + " (use --allow-missing-frames / allow_missing_frames=True to score them as empty)",
            source=pred.source,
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
    tie_order: Union[str, TieOrder] = "kit",
    allow_missing_frames: bool = False,
    jobs: int = 1,
) -> Dict[str, Result]:
    """Score one prediction set under several protocols, sharing the geometry.

    Returns
    -------
    dict of str to Result
        Keyed by protocol version.
    """
    gt = _as_ground_truth(ground_truth)
    pred = _as_predictions(predictions)
    configs = [_config(p, tie_order) for p in protocols]
    protos = tuple(c.protocol for c in configs)
    pairs = list(pair_frames(gt, pred, allow_missing_frames))
    from .metrics.parallel import evidence_for_pairs

    evidence = evidence_for_pairs(pairs, configs[0], protos, jobs=jobs)
    log.debug("scored %d frames", len(evidence))
    out: Dict[str, Result] = {}
    for cfg in configs:
        out[cfg.protocol.value] = _result(evidence, cfg, pred.metadata)
    return out


def evaluate(
    ground_truth: Any,
    predictions: Any,
    protocol: Union[str, Protocol] = "v1.1",
    *,
    tie_order: Union[str, TieOrder] = "kit",
    allow_missing_frames: bool = False,
    jobs: int = 1,
) -> Result:
    """Score a prediction set against ground truth.

    Parameters
    ----------
    ground_truth : GroundTruth, path, or the official GT dict
        ``{(split, segment_id, timestamp): {..., "annotation": {...}}}``; a
        path is read as ``olv2bench score`` reads GT (pickle, Parquet, JSON tree).
    predictions : Predictions, path, or the official submission dict
        ``{"method": ..., "results": {token: {"predictions": {...}}}}``.
    protocol : {"v1.1", "v1.0"}
    tie_order : {"kit", "stable"}
    allow_missing_frames : bool
        Score GT frames without a prediction as empty predictions (warns).
    jobs : int
        Processes to spread frames over (results are identical).

    Returns
    -------
    Result
    """
    return evaluate_protocols(
        ground_truth,
        predictions,
        (protocol,),
        tie_order=tie_order,
        allow_missing_frames=allow_missing_frames,
        jobs=jobs,
    )[Protocol(protocol).value]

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
from .config import EvalConfig, Protocol, Task
from .errors import InputError
from .frames.dataset import GroundTruth, Predictions, ground_truth_from_dict, predictions_from_dict
from .frames.frame import Frame, Token, as_token
from .metrics.kitsort import TieOrder
from .result import Result
from .tasks import TaskSpec, task_spec

__all__ = ["Evaluator", "evaluate", "evaluate_protocols", "result_from_evidence", "pair_frames", "OLV2BenchWarning"]

log = logging.getLogger(__name__)


class OLV2BenchWarning(UserWarning):
    """A condition that changes how a number should be read."""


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
    task : {"centerline", "lanesegment"}
        Which task the frames are of (the per-frame dicts differ).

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

    def __init__(self, protocol: Union[str, Protocol] = "v1.1", tie_order: Union[str, TieOrder] = "kit",
                 task: Union[str, Task] = "centerline") -> None:
        self.config = _config(protocol, tie_order)
        self._task: TaskSpec = task_spec(task)
        self._protocols: Tuple[Protocol, ...] = (self.config.protocol,)
        self._evidence: List[Any] = []
        self._tokens: Dict[Token, int] = {}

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
            raise ValueError(f"frame {'/'.join(tok)} was already added; each frame counts once")
        spec = self._task
        g = gt if isinstance(gt, spec.frame_types) else spec.gt_frame(tok, _unwrap(gt, "annotation", spec))
        p = pred if isinstance(pred, spec.frame_types) else spec.pred_frame(tok, _unwrap(pred, "predictions", spec))
        self._add(spec.evidence([(g, p)], self.config, self._protocols)[0])

    @property
    def task(self) -> str:
        """The task scored: ``"centerline"`` or ``"lanesegment"``."""
        return self._task.task.value

    def _add(self, ev: Any) -> None:
        if ev.token in self._tokens:
            raise ValueError(f"frame {'/'.join(ev.token)} was already added; each frame counts once")
        self._tokens[ev.token] = len(self._evidence)
        self._evidence.append(ev)

    def merge(self, other: "Evaluator") -> "Evaluator":
        """Append another evaluator's frames after this one's (returns self)."""
        if not isinstance(other, Evaluator):
            raise TypeError(f"other must be an Evaluator, got {type(other).__name__}")
        if other._task.task is not self._task.task:
            raise ValueError(f"cannot merge a {other.task} evaluator into a {self.task} one")
        if other.config != self.config:
            raise ValueError(
                f"cannot merge evaluators with different configurations: {self.config.to_dict()} "
                f"vs {other.config.to_dict()}"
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
        return {"config": self.config, "evidence": self._evidence, "task": self.task}

    def __setstate__(self, state: Dict[str, Any]) -> None:
        self.config = state["config"]
        self._task = task_spec(state.get("task", "centerline"))
        self._protocols = (self.config.protocol,)
        self._evidence = []
        self._tokens = {}
        for ev in state["evidence"]:
            self._add(ev)

    def compute(self, submission: Optional[Mapping[str, Any]] = None) -> Result:
        """The metrics over every frame added so far."""
        return _result(self._evidence, self.config, submission or {}, self._task)


def result_from_evidence(
    evidence: Sequence[Any], config: EvalConfig, submission: Optional[Mapping[str, Any]] = None,
    task: Union[str, Task] = "centerline",
) -> Result:
    """Aggregate per-frame evidence (in evaluation order) into a :class:`Result`."""
    return _result(evidence, config, submission or {}, task_spec(task))


def _unwrap(entry: Any, key: str, spec: TaskSpec) -> Any:
    """Accept a whole collection entry (``{"annotation": ...}``) where its inner dict is expected."""
    if isinstance(entry, Mapping) and key in entry and spec.frame_key not in entry:
        return entry[key]
    return entry


def _result(evidence: Sequence[Any], config: EvalConfig, submission: Mapping[str, Any], spec: TaskSpec) -> Result:
    agg = spec.aggregate(evidence, config)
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
        task=spec.task.value,
        area_ap=agg.area_ap,
    )


def _as_ground_truth(gt: Any, task: Optional[str] = None) -> GroundTruth:
    if isinstance(gt, GroundTruth):
        out = gt
    elif isinstance(gt, (str, os.PathLike)):
        from .io import open_ground_truth

        out = open_ground_truth(gt)
    else:
        return ground_truth_from_dict(gt, source="ground_truth", task=task)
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
    _same_task(out.task, task, out.source)
    return out


def _same_task(found: str, wanted: Optional[str], source: str) -> None:
    if wanted is not None and Task(found) is not Task(wanted):
        raise InputError(f"the frames are of the {found} task, not {Task(wanted).value}", source=source)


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
    if gt.task != pred.task:
        raise InputError(
            f"the predictions are of the {pred.task} task but the ground truth ({gt.source}) is of the {gt.task} task",
            source=pred.source,
        )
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
    empty = task_spec(gt.task).empty_pred_frame
    for token, g in gt.frames.items():
        p = pred.frames.get(token)
        yield g, (p if p is not None else empty(token))


def evaluate_protocols(
    ground_truth: Any,
    predictions: Any,
    protocols: Sequence[Union[str, Protocol]] = ("v1.1",),
    *,
    tie_order: Union[str, TieOrder] = "kit",
    allow_missing_frames: bool = False,
    jobs: int = 1,
    task: Optional[str] = None,
) -> Dict[str, Result]:
    """Score one prediction set under several protocols, sharing the geometry.

    The task (centerline or lane segment) is read from the inputs; ``task``
    insists on one (bad input of the other task is refused).

    Returns
    -------
    dict of str to Result
        Keyed by protocol version.
    """
    gt = _as_ground_truth(ground_truth, task)
    pred = _as_predictions(predictions, task)
    configs = [_config(p, tie_order) for p in protocols]
    protos = tuple(c.protocol for c in configs)
    pairs = list(pair_frames(gt, pred, allow_missing_frames))
    from .metrics.parallel import evidence_for_pairs

    spec = task_spec(gt.task)
    evidence = evidence_for_pairs(pairs, configs[0], protos, jobs=jobs, task=spec.task.value)
    log.debug("scored %d frames", len(evidence))
    out: Dict[str, Result] = {}
    for cfg in configs:
        out[cfg.protocol.value] = _result(evidence, cfg, pred.metadata, spec)
    return out


def evaluate(
    ground_truth: Any,
    predictions: Any,
    protocol: Union[str, Protocol] = "v1.1",
    *,
    tie_order: Union[str, TieOrder] = "kit",
    allow_missing_frames: bool = False,
    jobs: int = 1,
    task: Optional[str] = None,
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
    task : {"centerline", "lanesegment"}, optional
        Insist on a task (by default it is read from the inputs).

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
        task=task,
    )[Protocol(protocol).value]

"""Paired bootstrap of the metrics from per-frame evidence (no geometry again), for both tasks.

A resample is a vector of frame weights (how many times each frame is
drawn); the same weights serve every entry, so differences are paired.
Resampling whole segments gives every frame of a drawn segment its
segment's count.

With weights, AP is computed on one global confidence order: drawn copies of
a prediction sit next to each other, and the 11-point AP only looks at a
run's last copy (precision rises along a run of true positives and falls
along a run of false ones, so no other copy can hold a maximum). Ties follow
input order here (the intervals describe sampling variability; the point
estimates use the kit's tie order), and sums are float64.

One path serves both tasks: :func:`from_evidence` flattens centerline
evidence (:class:`~olv2bench.metrics.evidence.FrameEvidence`) or lane-segment
evidence (:class:`~olv2bench.metrics.lanesegment_eval.LaneSegmentEvidence`:
areas besides, and lane matches that may differ between protocols, the
closed-ring rule), and :func:`resampled_metrics` gives the task's metrics
(:func:`~olv2bench.constants.task_metrics`), the overall score through
:meth:`~olv2bench.tasks.TaskSpec.overall`. Another task (a plug-in) is
resampled through its own aggregate (:func:`resampler`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Dict, List, Mapping, Sequence, Tuple, Union

import numpy as np

from ..config import EvalConfig
from ..constants import (
    AREA_CATEGORIES,
    AREA_THRESHOLDS_M,
    FLOAT32_EPS,
    LANE_THRESHOLDS_M,
    MAX_BOOTSTRAP_CELLS,
    NUM_ATTRIBUTES,
    NUM_RECALL_LEVELS,
    RECALL_LEVELS,
    LaneSegmentMetric,
    Metric,
    Protocol,
    Task,
    TieOrder,
)
from ..metrics.evidence import FrameEvidence
from ..metrics.lanesegment_eval import LaneSegmentEvidence
from ..tasks import TaskSpec, evidence_spec, task_spec

__all__ = ["Evidence", "from_evidence", "frame_weights", "segment_weights", "resampled_metrics", "resampler",
           "Resampler", "interval", "MAX_WEIGHT_CELLS"]

#: Bound on resamples x frames (:data:`~olv2bench.constants.MAX_BOOTSTRAP_CELLS`, checked by
#: :func:`olv2bench.bounds.check_resamples`).
MAX_WEIGHT_CELLS = MAX_BOOTSTRAP_CELLS

_LEVELS = RECALL_LEVELS
_EPS = FLOAT32_EPS
_CHUNK = 200


@dataclasses.dataclass(frozen=True)
class Evidence:
    """One entry's evidence as flat arrays (frames in evaluation order).

    Attributes
    ----------
    task : Task or str
        The task's name (its spec's :attr:`~olv2bench.frames.tasks.FrameSpec.task`).
    n_frames : int
        F.
    lane_conf : numpy.ndarray of float64, shape (N,)
    lane_tp : dict of Protocol to numpy.ndarray of bool, shape (thresholds, N)
        The lane matches of each protocol (one array for all where they cannot differ: centerlines).
    lane_frame : numpy.ndarray of int64, shape (N,)
    n_gt_lanes : numpy.ndarray of float64, shape (F,)
    area_conf : numpy.ndarray of float64, shape (M,)
        Lane-segment task (M = 0 for centerlines), as ``area_cat``, ``area_tp``, ``area_frame``, ``gt_area``.
    area_cat : numpy.ndarray of int64, shape (M,)
    area_tp : dict of Protocol to numpy.ndarray of bool, shape (thresholds, M)
    area_frame : numpy.ndarray of int64, shape (M,)
    gt_area : numpy.ndarray of float64, shape (F, len(AREA_CATEGORIES))
    te_conf, te_attr, te_tp_attr, te_frame : numpy.ndarray, shape (Q,)
    gt_attr : numpy.ndarray of float64, shape (F, NUM_ATTRIBUTES)
    top : dict of Protocol to numpy.ndarray of float64, shape (F, 4)
        Per frame: TOP_ll sum, TOP_ll count, TOP_lt sum, TOP_lt count.
    """

    task: Union[Task, str]
    n_frames: int
    lane_conf: np.ndarray
    lane_tp: Mapping[Protocol, np.ndarray]
    lane_frame: np.ndarray
    n_gt_lanes: np.ndarray
    area_conf: np.ndarray
    area_cat: np.ndarray
    area_tp: Mapping[Protocol, np.ndarray]
    area_frame: np.ndarray
    gt_area: np.ndarray
    te_conf: np.ndarray
    te_attr: np.ndarray
    te_tp_attr: np.ndarray
    te_frame: np.ndarray
    gt_attr: np.ndarray
    top: Mapping[Protocol, np.ndarray]


def from_evidence(evidence: Sequence[Union[FrameEvidence, LaneSegmentEvidence]]) -> Evidence:
    """Flatten per-frame evidence of one task (every frame of one task, holding the same protocols).

    The task (:func:`~olv2bench.tasks.evidence_spec`) must allow resampling
    (:attr:`~olv2bench.tasks.TaskSpec.resample`); with :attr:`~olv2bench.tasks.TaskSpec.areas` its areas are
    flattened too. Lane and area matches are one array a frame (the same under every protocol) or a dict of
    protocol to array.

    Raises
    ------
    ValueError
        Evidence of a task that cannot be resampled, or of several tasks.
    """
    F = len(evidence)
    spec = evidence_spec(evidence)
    if not spec.resample:
        raise ValueError(f"the {spec.name} task's metrics cannot be bootstrapped (its TaskSpec has no resample)")
    protos = list(evidence[0].top) if evidence else []

    def cat(key: str, empty: np.ndarray) -> np.ndarray:
        return np.concatenate([getattr(e, key) for e in evidence]) if F else empty

    def frame_of(key: str) -> np.ndarray:
        return np.repeat(np.arange(F), [len(getattr(e, key)) for e in evidence]).astype(np.int64)

    def per_protocol(key: str, n: int) -> Dict[Protocol, np.ndarray]:
        if not F:
            return {p: np.zeros((n, 0), bool) for p in protos}
        if not isinstance(getattr(evidence[0], key), Mapping):  # matches of every protocol: one array for all
            one = np.concatenate([getattr(e, key) for e in evidence], axis=1)
            return {p: one for p in protos}
        return {p: np.concatenate([getattr(e, key)[p] for e in evidence], axis=1) for p in protos}

    n_cat = len(AREA_CATEGORIES)
    if spec.areas:
        area_conf, area_cat = cat("area_conf", np.zeros(0)), cat("area_category", np.zeros(0, np.int64))
        area_tp, area_frame = per_protocol("area_tp", len(AREA_THRESHOLDS_M)), frame_of("area_conf")
        counts = [getattr(e, "gt_area_counts") for e in evidence]  # noqa: B009 (evidence with areas only)
        gt_area = np.array(counts, dtype=np.float64).reshape(F, n_cat)
    else:
        area_conf, area_cat, area_frame = np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64)
        area_tp = {p: np.zeros((len(AREA_THRESHOLDS_M), 0), bool) for p in protos}
        gt_area = np.zeros((F, n_cat))
    return Evidence(
        task=spec.task,
        n_frames=F,
        lane_conf=cat("lane_conf", np.zeros(0)),
        lane_tp=per_protocol("lane_tp", len(LANE_THRESHOLDS_M)),
        lane_frame=frame_of("lane_conf"),
        n_gt_lanes=np.array([e.n_gt_lanes for e in evidence], float),
        area_conf=area_conf,
        area_cat=area_cat,
        area_tp=area_tp,
        area_frame=area_frame,
        gt_area=gt_area,
        te_conf=cat("te_conf", np.zeros(0)),
        te_attr=cat("te_attr", np.zeros(0, int)),
        te_tp_attr=cat("te_tp_attr", np.zeros(0, bool)),
        te_frame=frame_of("te_conf"),
        gt_attr=np.array([e.gt_attr_counts for e in evidence], float).reshape(F, NUM_ATTRIBUTES),
        top={p: np.array([[e.top[p][0][0], e.top[p][0][1], e.top[p][1][0], e.top[p][1][1]] for e in evidence],
                         float).reshape(F, 4)
             for p in protos},
    )


def frame_weights(n_frames: int, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """``(resamples, n_frames)`` draw counts of a frame bootstrap."""
    out = np.empty((resamples, n_frames))
    for lo in range(0, resamples, _CHUNK):  # drawn in blocks (the same stream as one draw), to bound memory
        draws = rng.integers(0, n_frames, size=(min(_CHUNK, resamples - lo), n_frames))
        for i, d in enumerate(draws):
            out[lo + i] = np.bincount(d, minlength=n_frames)
    return out


def segment_weights(segment_of_frame: Sequence[str], resamples: int, rng: np.random.Generator) -> np.ndarray:
    """``(resamples, n_frames)`` weights of a bootstrap over whole segments."""
    names, seg = np.unique(np.asarray(segment_of_frame), return_inverse=True)
    S = len(names)
    draws = rng.integers(0, S, size=(resamples, S))
    counts = np.stack([np.bincount(d, minlength=S) for d in draws]).astype(float)
    return counts[:, seg.reshape(-1)]


def _weighted_ap(conf: np.ndarray, tp: np.ndarray, frame: np.ndarray, n_gt: np.ndarray, W: np.ndarray) -> np.ndarray:
    """11-point AP for every row of weights ``W (B, F)``."""
    B = W.shape[0]
    ngt = W @ n_gt
    out = np.empty(B)
    if len(conf) == 0:
        out[:] = np.where(ngt == 0, 1.0, 0.0)
        return out
    order = np.argsort(-conf, kind="stable")
    tp_s, f_s = tp[order].astype(float), frame[order]
    for lo in range(0, B, _CHUNK):
        w = W[lo : lo + _CHUNK][:, f_s]
        ctp = np.cumsum(w * tp_s, axis=1)
        cn = np.cumsum(w, axis=1)
        g = ngt[lo : lo + _CHUNK]
        recall = ctp / np.maximum(g, _EPS)[:, None]
        prec = np.where(w > 0, ctp / np.maximum(cn, _EPS), 0.0)
        suffix = np.maximum.accumulate(prec[:, ::-1], axis=1)[:, ::-1]
        ap = np.zeros(len(w))
        n = w.shape[1]
        for s in _LEVELS:
            first = (recall < s - 1e-12).sum(axis=1)  # recall never decreases along a row
            hit = first < n
            ap[hit] += suffix[np.flatnonzero(hit), first[hit]]
        ap /= NUM_RECALL_LEVELS
        none = (cn[:, -1] == 0) & (g == 0)
        ap[none] = 1.0
        out[lo : lo + _CHUNK] = ap
    return out


class _Shared:
    """Samples of a term computed once for the protocols whose matches are equal (a small memo)."""

    def __init__(self) -> None:
        self._seen: List[Tuple[np.ndarray, np.ndarray]] = []

    def get(self, tp: np.ndarray, compute: Callable[[], np.ndarray]) -> np.ndarray:
        for known, samples in self._seen:
            if known is tp or (known.shape == tp.shape and np.array_equal(known, tp)):
                return samples
        samples = compute()
        self._seen.append((tp, samples))
        return samples


def det_t_samples(ev, W: np.ndarray) -> np.ndarray:
    """DET_t for every resample ``W (B, F)``: the mean of the attributes' weighted APs.

    ``ev`` is any flat evidence with ``te_conf``, ``te_attr``, ``te_tp_attr``, ``te_frame`` and ``gt_attr``
    (:class:`Evidence`, or the lane-segment task's).
    """
    attr = []
    for a in range(NUM_ATTRIBUTES):
        sel = ev.te_attr == a
        attr.append(_weighted_ap(ev.te_conf[sel], ev.te_tp_attr[sel], ev.te_frame[sel], ev.gt_attr[:, a], W))
    return np.mean(attr, axis=0)


def _det_l(ev: Evidence, tp: np.ndarray, W: np.ndarray) -> np.ndarray:
    """DET_l for every resample: the mean over the lane thresholds of the weighted APs."""
    return np.mean([_weighted_ap(ev.lane_conf, tp[t], ev.lane_frame, ev.n_gt_lanes, W) for t in range(tp.shape[0])],
                   axis=0)


def _det_a(ev: Evidence, tp: np.ndarray, W: np.ndarray) -> np.ndarray:
    """DET_a for every resample: the mean over area categories and Chamfer thresholds of the weighted APs."""
    aps = []
    for k, code in enumerate(sorted(AREA_CATEGORIES)):
        sel = ev.area_cat == code
        for t in range(tp.shape[0]):
            aps.append(_weighted_ap(ev.area_conf[sel], tp[t][sel], ev.area_frame[sel], ev.gt_area[:, k], W))
    return np.mean(aps, axis=0)


def resampled_metrics(ev: Evidence, W: np.ndarray, protocols: Sequence[Protocol]) -> Dict[Protocol, Dict[str, np.ndarray]]:
    """The task's metrics for every resample ``W (B, F)``, per protocol.

    Returns
    -------
    dict of Protocol to dict of str to numpy.ndarray of float64, shape (B,)
        Keyed by :func:`~olv2bench.constants.task_metrics` of ``ev.task``, in that order.
    """
    spec = task_spec(ev.task)
    det_t = det_t_samples(ev, W)
    lanes, areas = _Shared(), _Shared()
    out: Dict[Protocol, Dict[str, np.ndarray]] = {}
    for p in protocols:
        p = Protocol(p)
        t = W @ ev.top[p]
        with np.errstate(invalid="ignore", divide="ignore"):
            ll = np.where(t[:, 1] > 0, t[:, 0] / np.maximum(t[:, 1], 1), 0.0)
            lt = np.where(t[:, 3] > 0, t[:, 2] / np.maximum(t[:, 3], 1), 0.0)
        parts = {Metric.DET_L.value: lanes.get(ev.lane_tp[p], functools.partial(_det_l, ev, ev.lane_tp[p], W))}
        if spec.areas:
            parts[LaneSegmentMetric.DET_A.value] = areas.get(ev.area_tp[p], functools.partial(_det_a, ev, ev.area_tp[p], W))
        parts.update({Metric.DET_T.value: det_t, Metric.TOP_LL.value: ll, Metric.TOP_LT.value: lt})
        parts[spec.metrics[-1]] = spec.overall(parts)
        out[p] = {m: parts[m] for m in spec.metrics}
    return out


#: ``(W, protocols) -> {protocol: {metric: samples}}``: one entry's metrics for every resample ``W (B, F)``.
Resampler = Callable[[np.ndarray, Sequence[Protocol]], Dict[Protocol, Dict[str, np.ndarray]]]


def resampler(evidence: Sequence[Any], spec: TaskSpec, tie_order: TieOrder = TieOrder.KIT) -> Resampler:
    """How one entry's metrics are resampled: a function of frame weights ``W (B, F)`` and the protocols.

    Evidence of a task whose spec says :attr:`~olv2bench.tasks.TaskSpec.resample` (the built-in tasks) is
    flattened once (:func:`from_evidence`) and every resample computed on the flat arrays
    (:func:`resampled_metrics`). Any other task's metrics are its own aggregate
    (:meth:`~olv2bench.tasks.TaskSpec.aggregate`) of each resample's frames, each drawn frame as many times as
    its weight, in order (one aggregate a resample and protocol: slower, and exact for whatever the task
    computes).

    Parameters
    ----------
    evidence : sequence
        Per-frame evidence of ``spec``'s task, in evaluation order.
    spec : TaskSpec
    tie_order : TieOrder
        The tie order of the aggregates (the flat path breaks ties in input order).
    """
    if spec.resample:
        flat = from_evidence(evidence)
        return functools.partial(resampled_metrics, flat)
    frames = list(evidence)

    def by_aggregate(W: np.ndarray, protocols: Sequence[Protocol]) -> Dict[Protocol, Dict[str, np.ndarray]]:
        out: Dict[Protocol, Dict[str, np.ndarray]] = {}
        for p in protocols:
            config = EvalConfig(protocol=Protocol(p), tie_order=tie_order)
            rows = [spec.aggregate([frames[i] for i in np.repeat(np.arange(len(frames)), w.astype(np.int64))],
                                   config).metrics for w in W]
            out[Protocol(p)] = {m: np.array([r[m] for r in rows], dtype=np.float64) for m in spec.metrics}
        return out

    return by_aggregate


def interval(samples: np.ndarray, level: float = 0.95) -> List[float]:
    """Percentile interval ``[lo, hi]`` of bootstrap samples."""
    a = (1 - level) / 2
    lo, hi = np.percentile(samples, [100 * a, 100 * (1 - a)])
    return [float(lo), float(hi)]

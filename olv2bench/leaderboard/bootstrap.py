"""Paired bootstrap of the metrics from per-frame evidence (no geometry again).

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
"""

from __future__ import annotations

import dataclasses
from typing import Dict, List, Mapping, Sequence

import numpy as np

from ..constants import FLOAT32_EPS, NUM_ATTRIBUTES, NUM_RECALL_LEVELS, RECALL_LEVELS, Metric, Protocol
from ..metrics.evidence import FrameEvidence
from ..metrics.ols import ols

__all__ = ["Evidence", "from_evidence", "frame_weights", "segment_weights", "resampled_metrics", "interval",
           "MAX_WEIGHT_CELLS"]

#: Bound on resamples x frames: the weight matrices hold 8 bytes a cell (20 million: 160 MB each).
MAX_WEIGHT_CELLS = 20_000_000

_LEVELS = RECALL_LEVELS
_EPS = FLOAT32_EPS
_CHUNK = 200


@dataclasses.dataclass(frozen=True)
class Evidence:
    """One entry's evidence as flat arrays (frames in evaluation order)."""

    n_frames: int
    lane_conf: np.ndarray
    lane_tp: np.ndarray  # (thresholds, N)
    lane_frame: np.ndarray
    n_gt_lanes: np.ndarray  # (F,)
    te_conf: np.ndarray
    te_attr: np.ndarray
    te_tp_attr: np.ndarray
    te_frame: np.ndarray
    gt_attr: np.ndarray  # (F, NUM_ATTRIBUTES)
    top: Mapping[Protocol, np.ndarray]  # (F, 4): ll sum, ll count, lt sum, lt count


def from_evidence(evidence: Sequence[FrameEvidence]) -> Evidence:
    F = len(evidence)
    lane_n = [len(e.lane_conf) for e in evidence]
    te_n = [len(e.te_conf) for e in evidence]
    protos = list(evidence[0].top) if evidence else []
    top = {
        p: np.array([[e.top[p][0][0], e.top[p][0][1], e.top[p][1][0], e.top[p][1][1]] for e in evidence], float)
        for p in protos
    }
    return Evidence(
        n_frames=F,
        lane_conf=np.concatenate([e.lane_conf for e in evidence]) if F else np.zeros(0),
        lane_tp=np.concatenate([e.lane_tp for e in evidence], axis=1) if F else np.zeros((3, 0), bool),
        lane_frame=np.repeat(np.arange(F), lane_n),
        n_gt_lanes=np.array([e.n_gt_lanes for e in evidence], float),
        te_conf=np.concatenate([e.te_conf for e in evidence]) if F else np.zeros(0),
        te_attr=np.concatenate([e.te_attr for e in evidence]) if F else np.zeros(0, int),
        te_tp_attr=np.concatenate([e.te_tp_attr for e in evidence]) if F else np.zeros(0, bool),
        te_frame=np.repeat(np.arange(F), te_n),
        gt_attr=np.array([e.gt_attr_counts for e in evidence], float).reshape(F, NUM_ATTRIBUTES),
        top=top,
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


def resampled_metrics(ev: Evidence, W: np.ndarray, protocols: Sequence[Protocol]) -> Dict[Protocol, Dict[str, np.ndarray]]:
    """The five metrics (and DET parts) for every resample, per protocol."""
    det_l = np.mean([_weighted_ap(ev.lane_conf, ev.lane_tp[t], ev.lane_frame, ev.n_gt_lanes, W)
                     for t in range(ev.lane_tp.shape[0])], axis=0)
    det_t = det_t_samples(ev, W)
    out: Dict[Protocol, Dict[str, np.ndarray]] = {}
    for p in protocols:
        t = W @ ev.top[p]
        with np.errstate(invalid="ignore", divide="ignore"):
            ll = np.where(t[:, 1] > 0, t[:, 0] / np.maximum(t[:, 1], 1), 0.0)
            lt = np.where(t[:, 3] > 0, t[:, 2] / np.maximum(t[:, 3], 1), 0.0)
        out[p] = {
            Metric.DET_L.value: det_l,
            Metric.DET_T.value: det_t,
            Metric.TOP_LL.value: ll,
            Metric.TOP_LT.value: lt,
            Metric.OLS.value: ols(det_l, det_t, ll, lt),
        }
    return out


def interval(samples: np.ndarray, level: float = 0.95) -> List[float]:
    """Percentile interval ``[lo, hi]`` of bootstrap samples."""
    a = (1 - level) / 2
    lo, hi = np.percentile(samples, [100 * a, 100 * (1 - a)])
    return [float(lo), float(hi)]

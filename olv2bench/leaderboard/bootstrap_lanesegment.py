"""Paired bootstrap of the lane-segment metrics from per-frame evidence.

The lane-segment sibling of :mod:`olv2bench.leaderboard.bootstrap`: the same
frame weights (:func:`~olv2bench.leaderboard.bootstrap.frame_weights`,
:func:`~olv2bench.leaderboard.bootstrap.segment_weights`), the same weighted
11-point AP, and DET_a and OLUS besides. Matches that depend on the protocol
(the closed-ring rule) are taken per protocol.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Mapping, Sequence

import numpy as np

from ..constants import AREA_CATEGORIES, NUM_ATTRIBUTES, LaneSegmentMetric, Protocol
from ..metrics.lanesegment_eval import LaneSegmentEvidence
from ..metrics.ols import olus
from .bootstrap import _weighted_ap, det_t_samples

__all__ = ["LaneSegmentFlat", "ls_from_evidence", "ls_resampled_metrics"]


@dataclasses.dataclass(frozen=True)
class LaneSegmentFlat:
    """One entry's lane-segment evidence as flat arrays (frames in evaluation order)."""

    n_frames: int
    lane_conf: np.ndarray
    lane_tp: Mapping[Protocol, np.ndarray]  # (thresholds, N)
    lane_frame: np.ndarray
    n_gt_lanes: np.ndarray  # (F,)
    area_conf: np.ndarray
    area_cat: np.ndarray
    area_tp: Mapping[Protocol, np.ndarray]  # (thresholds, M)
    area_frame: np.ndarray
    gt_area: np.ndarray  # (F, categories)
    te_conf: np.ndarray
    te_attr: np.ndarray
    te_tp_attr: np.ndarray
    te_frame: np.ndarray
    gt_attr: np.ndarray  # (F, 13)
    top: Mapping[Protocol, np.ndarray]  # (F, 4): ll sum, ll count, lt sum, lt count


def ls_from_evidence(evidence: Sequence[LaneSegmentEvidence]) -> LaneSegmentFlat:
    """Flatten per-frame lane-segment evidence (each frame must hold the same protocols)."""
    if not evidence:
        raise ValueError("no frames to bootstrap")
    F = len(evidence)
    protos = list(evidence[0].top)
    cat = lambda key: np.concatenate([getattr(e, key) for e in evidence])  # noqa: E731
    return LaneSegmentFlat(
        n_frames=F,
        lane_conf=cat("lane_conf"),
        lane_tp={p: np.concatenate([e.lane_tp[p] for e in evidence], axis=1) for p in protos},
        lane_frame=np.repeat(np.arange(F), [len(e.lane_conf) for e in evidence]),
        n_gt_lanes=np.array([e.n_gt_lanes for e in evidence], float),
        area_conf=cat("area_conf"),
        area_cat=cat("area_category"),
        area_tp={p: np.concatenate([e.area_tp[p] for e in evidence], axis=1) for p in protos},
        area_frame=np.repeat(np.arange(F), [len(e.area_conf) for e in evidence]),
        gt_area=np.array([e.gt_area_counts for e in evidence], float).reshape(F, len(AREA_CATEGORIES)),
        te_conf=cat("te_conf"),
        te_attr=cat("te_attr"),
        te_tp_attr=cat("te_tp_attr"),
        te_frame=np.repeat(np.arange(F), [len(e.te_conf) for e in evidence]),
        gt_attr=np.array([e.gt_attr_counts for e in evidence], float).reshape(F, NUM_ATTRIBUTES),
        top={p: np.array([[e.top[p][0][0], e.top[p][0][1], e.top[p][1][0], e.top[p][1][1]] for e in evidence], float)
             for p in protos},
    )


def ls_resampled_metrics(ev: LaneSegmentFlat, W: np.ndarray,
                         protocols: Sequence[Protocol]) -> Dict[Protocol, Dict[str, np.ndarray]]:
    """The six metrics for every resample ``W (B, F)``, per protocol."""
    det_t = det_t_samples(ev, W)
    out: Dict[Protocol, Dict[str, np.ndarray]] = {}
    for p in protocols:
        p = Protocol(p)
        lane_tp = ev.lane_tp[p]
        det_l = np.mean([_weighted_ap(ev.lane_conf, lane_tp[t], ev.lane_frame, ev.n_gt_lanes, W)
                         for t in range(lane_tp.shape[0])], axis=0)
        area_aps = []
        for k, code in enumerate(sorted(AREA_CATEGORIES)):
            sel = ev.area_cat == code
            for t in range(ev.area_tp[p].shape[0]):
                area_aps.append(_weighted_ap(ev.area_conf[sel], ev.area_tp[p][t][sel], ev.area_frame[sel],
                                             ev.gt_area[:, k], W))
        det_a = np.mean(area_aps, axis=0)
        t = W @ ev.top[p]
        with np.errstate(invalid="ignore", divide="ignore"):
            ll = np.where(t[:, 1] > 0, t[:, 0] / np.maximum(t[:, 1], 1), 0.0)
            lt = np.where(t[:, 3] > 0, t[:, 2] / np.maximum(t[:, 3], 1), 0.0)
        M = LaneSegmentMetric
        out[p] = {M.DET_L.value: det_l, M.DET_A.value: det_a, M.DET_T.value: det_t, M.TOP_LL.value: ll,
                  M.TOP_LT.value: lt, M.OLUS.value: olus(det_l, det_a, det_t, ll, lt)}
    return out

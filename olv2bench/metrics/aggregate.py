"""Aggregation: frame evidence -> AP, DET_l, DET_t, TOP_ll, TOP_lt, OLS.

Every number is computed in the precision the official kit computes it (its
tp/fp, recalls and precisions are float32, so are its APs and their means),
so that results match it to the last bit where the same operations allow.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..config import ATTRIBUTE_NAMES, NUM_ATTRIBUTES, EvalConfig, Protocol
from . import kitsort
from .evidence import FrameEvidence, combine_top
from .kitsort import TieOrder
from .topology import VertexAPs

__all__ = ["average_precision", "Aggregate", "aggregate", "threshold_aps", "attribute_aps", "top_warnings",
           "overflow_warnings"]

_EPS32 = np.float32(np.finfo(np.float32).eps)
#: The kit's 11 recall levels, compared with float32 recalls in float32.
_RECALL_LEVELS = np.arange(0, 1 + 1e-3, 0.1).astype(np.float32)


def average_precision(
    conf: np.ndarray, tp: np.ndarray, n_gt: int, tie_order: TieOrder, order: Optional[np.ndarray] = None
) -> np.float32:
    """11-point interpolated AP over a concatenation of frames.

    Parameters
    ----------
    conf : numpy.ndarray, shape (N,)
        Confidences, frame by frame in evaluation order.
    tp : numpy.ndarray of bool, shape (N,)
    n_gt : int
    tie_order : TieOrder
    order : numpy.ndarray of int, shape (N,), optional
        ``argsort(-conf)`` in ``tie_order``, when already known.

    Returns
    -------
    numpy.float32
        1 when there is neither a prediction nor a GT.
    """
    n = len(conf)
    if n == 0 and n_gt == 0:
        return np.float32(1)
    if order is None:
        order = kitsort.argsort(-np.asarray(conf, dtype=np.float64), tie_order)
    tpf = tp[order].astype(np.float32)
    tps = np.cumsum(tpf, dtype=np.float32)
    fps = np.cumsum(np.float32(1) - tpf, dtype=np.float32)
    recall = tps / np.float32(max(float(n_gt), float(_EPS32)))
    precision = tps / np.maximum(tps + fps, _EPS32)
    # Largest precision at recall >= s: a suffix maximum, since recall never decreases.
    suffix_max = np.maximum.accumulate(precision[::-1])[::-1] if n else precision
    first = np.searchsorted(recall, _RECALL_LEVELS, side="left")
    ap = np.float32(0)
    for f in first.tolist():
        if f < n:
            ap = np.float32(ap + suffix_max[f])
    return np.float32(ap / np.float32(11))


def _mean32(values: Sequence[np.float32]) -> float:
    return float(np.asarray(values, dtype=np.float32).mean())


def _top_mean(total: float, count: int, nontrivial: bool) -> float:
    if count == 0:
        return 0.0
    if nontrivial:
        return total / count
    # All per-vertex APs were the kit's float32 constants: its mean is float32.
    return float(np.float32(total / count))


@dataclasses.dataclass(frozen=True)
class Aggregate:
    """The numbers of one evaluation (see :class:`~olv2bench.result.Result`)."""

    metrics: Dict[str, float]
    lane_ap: Dict[str, float]
    attribute_ap: Dict[str, Dict[str, object]]
    counts: Dict[str, int]
    ties: Dict[str, int]
    top_vertices: Dict[str, int]
    warnings: Tuple[str, ...]
    #: Lane-segment task: per area category, its APs (empty for the centerline task).
    area_ap: Dict[str, Dict[str, object]] = dataclasses.field(default_factory=dict)


def aggregate(evidence: Sequence[FrameEvidence], config: EvalConfig) -> Aggregate:
    """Turn per-frame evidence (in evaluation order) into the metrics."""
    tie = config.tie_order
    warns: List[str] = []
    if evidence:
        lane_conf = np.concatenate([e.lane_conf for e in evidence])
        lane_tp = np.concatenate([e.lane_tp for e in evidence], axis=1)
        te_conf = np.concatenate([e.te_conf for e in evidence])
        te_attr = np.concatenate([e.te_attr for e in evidence])
        te_tp_attr = np.concatenate([e.te_tp_attr for e in evidence])
    else:
        lane_conf = te_conf = np.zeros(0)
        lane_tp = np.zeros((len(config.lane_thresholds_m), 0), bool)
        te_attr = np.zeros(0, np.int64)
        te_tp_attr = np.zeros(0, bool)
    n_gt_lanes = sum(e.n_gt_lanes for e in evidence)
    n_gt_te = sum(e.n_gt_te for e in evidence)
    gt_attr = np.sum([e.gt_attr_counts for e in evidence], axis=0) if evidence else np.zeros(NUM_ATTRIBUTES, int)

    lane_aps = threshold_aps(lane_conf, lane_tp, n_gt_lanes, tie)
    det_l = _mean32(lane_aps)
    attr_aps, attribute_ap = attribute_aps(te_conf, te_attr, te_tp_attr, gt_attr, tie)
    det_t = _mean32(attr_aps)

    ll, lt = combine_top(evidence, config.protocol)
    warns.extend(top_warnings(ll, lt, config.protocol))
    top_ll = _top_mean(*ll.as_tuple())
    top_lt = _top_mean(*lt.as_tuple())
    ols = float(np.asarray([det_l, det_t, math.sqrt(top_ll), math.sqrt(top_lt)], dtype=np.float64).mean())
    warns.extend(overflow_warnings(sum(e.te_overflow for e in evidence)))

    return Aggregate(
        metrics={"DET_l": det_l, "DET_t": det_t, "TOP_ll": top_ll, "TOP_lt": top_lt, "OLS": ols},
        lane_ap={f"{t:g}m": float(ap) for t, ap in zip(config.lane_thresholds_m, lane_aps)},
        attribute_ap=attribute_ap,
        counts={
            "frames": len(evidence),
            "gt_lanes": n_gt_lanes,
            "pred_lanes": int(len(lane_conf)),
            "gt_traffic_elements": n_gt_te,
            "pred_traffic_elements": int(len(te_conf)),
        },
        ties={
            "lane_confidences_tied": kitsort.count_tied(lane_conf),
            "traffic_element_confidences_tied": kitsort.count_tied(te_conf),
        },
        top_vertices={"TOP_ll": ll.count, "TOP_lt": lt.count},
        warnings=tuple(warns),
    )


def threshold_aps(conf: np.ndarray, tp: np.ndarray, n_gt: int, tie_order: TieOrder) -> List[np.float32]:
    """AP at every threshold of one class: ``tp`` is ``(n_thresholds, N)``; the confidences are sorted once."""
    order = kitsort.argsort(-np.asarray(conf, dtype=np.float64), tie_order)
    return [average_precision(conf, tp[i], n_gt, tie_order, order) for i in range(tp.shape[0])]


def attribute_aps(
    te_conf: np.ndarray, te_attr: np.ndarray, te_tp_attr: np.ndarray, gt_attr: np.ndarray, tie_order: TieOrder
) -> Tuple[List[np.float32], Dict[str, Dict[str, object]]]:
    """The 13 traffic-element attribute APs of DET_t, and their details by attribute name."""
    aps: List[np.float32] = []
    details: Dict[str, Dict[str, object]] = {}
    for a in range(NUM_ATTRIBUTES):
        sel = te_attr == a
        ap = average_precision(te_conf[sel], te_tp_attr[sel], int(gt_attr[a]), tie_order)
        aps.append(ap)
        details[ATTRIBUTE_NAMES[a]] = {
            "code": a,
            "AP": float(ap),
            "gt": int(gt_attr[a]),
            "predicted": int(sel.sum()),
            "vacuous": bool(gt_attr[a] == 0 and not sel.any()),
        }
    return aps, details


def top_warnings(ll: VertexAPs, lt: VertexAPs, protocol: Protocol) -> List[str]:
    """The warning for TOP terms that no frame contributes to (the v1.0 kit crashes there)."""
    missing = [name for name, v in (("TOP_ll", ll), ("TOP_lt", lt)) if v.count == 0]
    if not missing:
        return []
    if protocol is Protocol.V1_0:
        return [
            f"{' and '.join(missing)}: no frame has GT topology of that kind; the official v1.0 kit "
            "crashes here ('need at least one array to concatenate'); scored 0 as v1.1 does"
        ]
    return [f"{' and '.join(missing)}: no frame has GT topology of that kind; scored 0"]


def overflow_warnings(overflow: int) -> List[str]:
    """The warning for float16 boxes whose area overflows (``overflow`` of them)."""
    if not overflow:
        return []
    return [
        f"{overflow} traffic-element prediction(s) are float16 boxes whose area overflows (above 65,504 px^2): "
        "their IoU distance becomes 1 or NaN, as in the official kit, so they match nothing; cast the "
        "boxes to float32 to avoid it"
    ]

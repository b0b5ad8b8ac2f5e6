"""Aggregation: frame evidence -> every number of a :class:`~olv2bench.result.Result`.

Each metric lives in its own module; this one only gathers the evidence of
all frames and calls them:

* DET_l, DET_t: :mod:`olv2bench.metrics.det`;
* TOP_ll, TOP_lt (and how the protocols differ): :mod:`olv2bench.metrics.top`;
* OLS: :mod:`olv2bench.metrics.ols`.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..config import EvalConfig
from ..constants import (
    ATTRIBUTE_NAMES,
    COUNT_FRAMES,
    COUNT_GT_LANES,
    COUNT_GT_TRAFFIC_ELEMENTS,
    COUNT_PRED_LANES,
    COUNT_PRED_TRAFFIC_ELEMENTS,
    NUM_ATTRIBUTES,
    Metric,
    Protocol,
)
from . import fscore, kitsort
from .det import average_precision, det_l, det_t
from .evidence import FrameEvidence
from .ols import ols
from .top import top_scores

__all__ = ["average_precision", "Aggregate", "aggregate", "aggregate_protocols", "attribute_details",
           "overflow_warnings"]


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
    f_score: Optional[float] = None
    fscore_counts: Optional[Dict[str, int]] = None
    #: Lane-segment task: per area category, its APs (empty for the centerline task).
    area_ap: Dict[str, Dict[str, object]] = dataclasses.field(default_factory=dict)


def _fscore(evidence: Sequence[FrameEvidence], config: EvalConfig,
            warns: List[str]) -> Tuple[Optional[float], Optional[Dict[str, int]]]:
    """The F-score over all frames (None where it was turned off, or with a warning where SciPy is missing)."""
    if not config.f_score:
        return None, None
    if any(e.fscore is None for e in evidence):  # SciPy missing, or a breakdown part (the F-score is whole-frame)
        if not fscore.scipy_available():
            warns.append("F_score: not computed, it needs SciPy (olv2bench's [fscore] extra: pip install scipy)")
        return None, None
    total = fscore.FScoreCounts()
    for e in evidence:
        total = total + e.fscore  # type: ignore[operator]
    return fscore.f_score(total), dataclasses.asdict(total)


def aggregate(evidence: Sequence[FrameEvidence], config: EvalConfig) -> Aggregate:
    """Turn per-frame evidence (in evaluation order) into the metrics."""
    return aggregate_protocols(evidence, config, (config.protocol,))[config.protocol]


def aggregate_protocols(
    evidence: Sequence[FrameEvidence], config: EvalConfig, protocols: Sequence[Protocol]
) -> Dict[Protocol, Aggregate]:
    """:func:`aggregate` under several protocols: DET, the F-score and the counts once, TOP per protocol.

    ``config.protocol`` is ignored.
    """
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

    det_l_value, lane_aps = det_l(lane_conf, lane_tp, n_gt_lanes, tie)
    det_t_value, attr_aps = det_t(te_conf, te_attr, te_tp_attr, gt_attr, tie)
    attribute_ap = attribute_details(attr_aps, te_attr, gt_attr)
    warns.extend(overflow_warnings(sum(e.te_overflow for e in evidence)))
    f_value, f_counts = _fscore(evidence, config, warns)
    lane_ap = {f"{t:g}m": float(ap) for t, ap in zip(config.lane_thresholds_m, lane_aps)}
    counts = {
        COUNT_FRAMES: len(evidence),
        COUNT_GT_LANES: n_gt_lanes,
        COUNT_PRED_LANES: int(len(lane_conf)),
        COUNT_GT_TRAFFIC_ELEMENTS: n_gt_te,
        COUNT_PRED_TRAFFIC_ELEMENTS: int(len(te_conf)),
    }
    ties = {
        "lane_confidences_tied": kitsort.count_tied(lane_conf),
        "traffic_element_confidences_tied": kitsort.count_tied(te_conf),
    }

    out: Dict[Protocol, Aggregate] = {}
    for proto in [Protocol(p) for p in protocols]:
        top = top_scores(evidence, proto)
        out[proto] = Aggregate(
            metrics={
                Metric.DET_L.value: det_l_value,
                Metric.DET_T.value: det_t_value,
                Metric.TOP_LL.value: top.top_ll,
                Metric.TOP_LT.value: top.top_lt,
                Metric.OLS.value: ols(det_l_value, det_t_value, top.top_ll, top.top_lt, float32=top.float32),
            },
            lane_ap=dict(lane_ap),
            attribute_ap={k: dict(v) for k, v in attribute_ap.items()},
            counts=dict(counts),
            ties=dict(ties),
            top_vertices={Metric.TOP_LL.value: top.ll_vertices, Metric.TOP_LT.value: top.lt_vertices},
            warnings=tuple(([top.warning] if top.warning else []) + warns),
            f_score=f_value,
            fscore_counts=None if f_counts is None else dict(f_counts),
        )
    return out


def attribute_details(attr_aps: Sequence[np.float32], te_attr: np.ndarray,
                      gt_attr: np.ndarray) -> Dict[str, Dict[str, object]]:
    """The details of DET_t by attribute name (shared by every task).

    Parameters
    ----------
    attr_aps : sequence of numpy.float32, one per attribute code
    te_attr : numpy.ndarray of int64, shape (Q,)
        Attribute codes of every predicted traffic element.
    gt_attr : numpy.ndarray of int, shape (NUM_ATTRIBUTES,)
        GT elements of each attribute.
    """
    details: Dict[str, Dict[str, object]] = {}
    for a in range(NUM_ATTRIBUTES):
        n_pred = int((te_attr == a).sum())
        details[ATTRIBUTE_NAMES[a]] = {
            "code": a,
            "AP": float(attr_aps[a]),
            "gt": int(gt_attr[a]),
            "predicted": n_pred,
            "vacuous": bool(gt_attr[a] == 0 and n_pred == 0),
        }
    return details


def overflow_warnings(overflow: int) -> List[str]:
    """The warning for float16 boxes whose area overflows (``overflow`` of them; none when 0)."""
    if not overflow:
        return []
    return [
        f"{overflow} traffic-element prediction(s) are float16 boxes whose area overflows (above 65,504 px^2): "
        "their IoU distance becomes 1 or NaN, as in the official kit, so they match nothing; cast the "
        "boxes to float32 to avoid it"
    ]

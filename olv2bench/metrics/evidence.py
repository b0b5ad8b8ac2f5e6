"""Per-frame evidence: everything aggregation needs, and nothing more.

:func:`frame_evidence` runs geometry and matching on one frame and keeps the
small result — confidences with tp flags at every threshold, the matches, the
GT counts and the frame's topology APs — so that AP, TOP and OLS (and the
bootstrap of the leaderboard) never need the geometry again.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..config import NUM_ATTRIBUTES, EvalConfig, Protocol
from ..frames.frame import Frame, Token
from . import geometry, kitsort
from .kitsort import TieOrder
from .matching import greedy_match, greedy_match_thresholds
from .topology import VertexAPs, frame_blocks, score_blocks

__all__ = ["FrameEvidence", "frame_evidence", "frames_evidence", "kit_order", "kit_orders", "class_orders",
           "combine_top", "te_matches", "class_matches", "TopInputs", "top_evidence"]


@dataclasses.dataclass(frozen=True, eq=False)
class FrameEvidence:
    """What one frame contributes to every metric.

    Attributes
    ----------
    token : tuple of str
    n_gt_lanes, n_gt_te : int
    lane_conf : numpy.ndarray of float64, shape (P,)
    lane_tp : numpy.ndarray of bool, shape (n_thresholds, P)
    lane_match : numpy.ndarray of int64, shape (n_thresholds, P)
        Matched GT lane where ``lane_tp``.
    te_conf : numpy.ndarray of float64, shape (Q,)
    te_attr : numpy.ndarray of int64, shape (Q,)
    te_tp : numpy.ndarray of bool, shape (Q,)
        Matches at the traffic threshold without attribute filter.
    te_match : numpy.ndarray of int64, shape (Q,)
    te_tp_attr : numpy.ndarray of bool, shape (Q,)
        Matches when only elements of the prediction's own attribute count.
    gt_attr_counts : numpy.ndarray of int64, shape (13,)
    top : dict
        ``{protocol: (TOP_ll APs, TOP_lt APs)}`` as ``(sum, count, nontrivial)``.
    te_overflow : int
        Predicted float16 boxes whose area overflows (above 65,504 px^2): as
        in the official kit, they match nothing.
    """

    token: Token
    n_gt_lanes: int
    n_gt_te: int
    lane_conf: np.ndarray
    lane_tp: np.ndarray
    lane_match: np.ndarray
    te_conf: np.ndarray
    te_attr: np.ndarray
    te_tp: np.ndarray
    te_match: np.ndarray
    te_tp_attr: np.ndarray
    gt_attr_counts: np.ndarray
    top: Dict[Protocol, Tuple[Tuple[float, int, bool], Tuple[float, int, bool]]]
    te_overflow: int = 0


def kit_order(conf: np.ndarray, tie_order) -> np.ndarray:
    """Visiting order ``argsort(-conf)`` in the chosen tie order."""
    return kitsort.argsort(-np.asarray(conf, dtype=np.float64), tie_order)


def frame_evidence(
    gt: Frame,
    pred: Frame,
    config: EvalConfig,
    protocols: Sequence[Protocol],
    lane_dist: Optional[np.ndarray] = None,
) -> FrameEvidence:
    """Compute one frame's evidence (see :func:`frames_evidence`)."""
    return frames_evidence([(gt, pred)], config, protocols, None if lane_dist is None else [lane_dist])[0]


def frames_evidence(
    pairs: Sequence[Tuple[Frame, Frame]],
    config: EvalConfig,
    protocols: Sequence[Protocol],
    lane_dists: Optional[Sequence[np.ndarray]] = None,
) -> List[FrameEvidence]:
    """Evidence of several frames; their topology is scored in one pass.

    Parameters
    ----------
    pairs : sequence of (Frame, Frame)
        Validated ground truth and predictions of the same token.
    config : EvalConfig
    protocols : sequence of Protocol
        TOP evidence is kept for each of these.
    lane_dists : sequence of numpy.ndarray, optional
        Precomputed lane distance matrices (the batched geometry path).
    """
    if lane_dists is None:
        lane_dists = geometry.lane_distance_matrices(pairs, config.chamfer_prefilter_m, config.sentinel_distance_m)
    protocols = [Protocol(p) for p in protocols]
    partial = [_matches(g, p, d, config) for (g, p), d in zip(pairs, lane_dists)]
    tops = top_evidence(
        [
            TopInputs(g.topology_lclc, g.topology_lcte, p.topology_lclc, p.topology_lcte, p.lane_conf,
                      m["lane_order"], m["lane_tp"], m["lane_match"], g.num_lanes,
                      p.te_conf, m["te_order"], m["te_tp"], m["te_match"], g.num_elements)
            for (g, p), m in zip(pairs, partial)
        ],
        config,
        protocols,
    )
    out = []
    for (g, p), m, top in zip(pairs, partial, tops):
        out.append(
            FrameEvidence(
                token=g.token,
                n_gt_lanes=g.num_lanes,
                n_gt_te=g.num_elements,
                lane_conf=p.lane_conf,
                lane_tp=m["lane_tp"],
                lane_match=m["lane_match"],
                te_conf=p.te_conf,
                te_attr=p.te_attr,
                te_tp=m["te_tp"],
                te_match=m["te_match"],
                te_tp_attr=m["te_tp_attr"],
                gt_attr_counts=np.bincount(g.te_attr, minlength=NUM_ATTRIBUTES).astype(np.int64),
                top=top,
                te_overflow=m["te_overflow"],
            )
        )
    return out


def _matches(gt: Frame, pred: Frame, lane_dist: np.ndarray, config: EvalConfig) -> Dict[str, object]:
    """Matching of one frame at every threshold, with the orders it used."""
    lane_order = kit_order(pred.lane_conf, config.tie_order)
    lane_tp, lane_match = greedy_match_thresholds(lane_dist, lane_order, config.lane_thresholds_m)
    out: Dict[str, object] = {"lane_order": lane_order, "lane_tp": lane_tp, "lane_match": lane_match}
    out.update(te_matches(gt, pred, config))
    return out


def te_matches(gt, pred, config: EvalConfig, orders: Optional[Tuple[np.ndarray, np.ndarray]] = None) -> Dict[str, Any]:
    """Traffic-element matching of one frame (shared by every task).

    Parameters
    ----------
    gt, pred : frames with ``te_boxes``, ``te_box_rank``, ``te_attr`` (and ``te_conf``)
    config : EvalConfig
    orders : (numpy.ndarray, numpy.ndarray), optional
        The kit order of the confidences and the attribute-filtered visiting
        order (:func:`kit_orders`, :func:`class_orders`), when already known.

    Returns
    -------
    dict
        ``te_order``, ``te_tp``, ``te_match`` (no attribute filter, for TOP),
        ``te_tp_attr`` (GT and predictions filtered by attribute alike, for
        DET_t) and ``te_overflow`` (float16 boxes whose area overflows).
    """
    tie = config.tie_order
    te_dist = geometry.te_distance_matrix(gt.te_boxes, gt.te_box_rank, pred.te_boxes, pred.te_box_rank)
    te_order = kit_order(pred.te_conf, tie) if orders is None else orders[0]
    thr = config.te_iou_distance_threshold
    te_tp, te_match = greedy_match(te_dist, te_order, thr)
    attr_order = None if orders is None else orders[1]
    return {
        "te_order": te_order,
        "te_tp": te_tp,
        "te_match": te_match,
        "te_tp_attr": class_matches(te_dist, gt.te_attr, pred.te_attr, pred.te_conf, (thr,), tie, attr_order)[0],
        "te_overflow": int(geometry.float16_area_overflow(pred.te_boxes, pred.te_box_rank).sum()),
    }


@dataclasses.dataclass(frozen=True, eq=False)
class TopInputs:
    """What the topology terms of one frame read (any task).

    ``gt_ll (L, L)`` / ``gt_lt (L, T)`` are the GT adjacencies, ``pred_ll`` /
    ``pred_lt`` the predicted edge confidences; the lane and element fields
    are the matching's (confidences, visiting order, tp and matched GT per
    lane threshold, GT counts).
    """

    gt_ll: np.ndarray
    gt_lt: np.ndarray
    pred_ll: np.ndarray
    pred_lt: np.ndarray
    lane_conf: np.ndarray
    lane_order: np.ndarray
    lane_tp: Any  # (n_thresholds, P) bool, or a sequence of (P,)
    lane_match: Any
    n_gt_lanes: int
    te_conf: np.ndarray
    te_order: np.ndarray
    te_tp: np.ndarray
    te_match: np.ndarray
    n_gt_te: int


TopEvidence = Dict[Protocol, Tuple[Tuple[float, int, bool], Tuple[float, int, bool]]]


def top_evidence(items: Sequence[TopInputs], config: EvalConfig, protocols: Sequence[Protocol]) -> List[TopEvidence]:
    """Per-frame TOP evidence of many frames, scored in one pass per protocol.

    Returns
    -------
    list of dict
        One per item: ``{protocol: (TOP_ll APs, TOP_lt APs)}`` as ``(sum, count, nontrivial)``.
    """
    tops: List[Dict[Protocol, Dict[str, Tuple[float, int, bool]]]] = [dict() for _ in items]
    for proto in protocols:
        proto = Protocol(proto)
        blocks, owners = [], []
        for f, it in enumerate(items):
            for b in frame_blocks(
                proto, it.gt_ll, it.gt_lt, it.pred_ll, it.pred_lt,
                it.lane_conf, it.lane_order, it.lane_tp, it.lane_match, it.n_gt_lanes,
                it.te_conf, it.te_order, it.te_tp, it.te_match, it.n_gt_te,
                config.edge_confidence_threshold, config.tie_order,
            ):
                blocks.append(b)
                owners.append(f)
        scored = score_blocks(blocks, config.edge_confidence_threshold, config.tie_order)
        for f in range(len(items)):
            tops[f][proto] = {"ll": VertexAPs().as_tuple(), "lt": VertexAPs().as_tuple()}
        for f, b, v in zip(owners, blocks, scored):
            tops[f][proto][b.kind] = v.as_tuple()
    return [{proto: (t["ll"], t["lt"]) for proto, t in top.items()} for top in tops]


def class_matches(dist, gt_cls, pred_cls, conf, thresholds: Sequence[float], tie,
                  order: Optional[np.ndarray] = None) -> np.ndarray:
    """Matches when GT and predictions are filtered by class alike, at several thresholds.

    Classes never compete for a GT item, so one greedy pass a threshold
    suffices: a prediction sees only GT of its own class (others at +inf; a
    NaN of its own class still blocks it, as numpy's ``min`` does), and each
    class's predictions are visited in the kit order of that subset.

    Parameters
    ----------
    dist : numpy.ndarray, shape (G, P)
    gt_cls : numpy.ndarray of int, shape (G,)
    pred_cls : numpy.ndarray of int, shape (P,)
    conf : numpy.ndarray, shape (P,)
    thresholds : sequence of float
    tie : TieOrder
    order : numpy.ndarray of int, shape (P,), optional
        The visiting order, when already known (see :func:`class_orders`).

    Returns
    -------
    numpy.ndarray of bool, shape (len(thresholds), P)
    """
    P = len(conf)
    if P == 0 or len(gt_cls) == 0:
        return np.zeros((len(thresholds), P), dtype=bool)
    masked = np.where(gt_cls[:, None] == pred_cls[None, :], dist, np.inf)
    if order is None:
        order = class_orders([conf], [pred_cls], tie)[0]
    tp, _ = greedy_match_thresholds(masked, order, thresholds)
    return tp


def _segment_orders(values: Sequence[np.ndarray], groups: Sequence[np.ndarray], tie) -> List[np.ndarray]:
    """For each array, ``argsort(values)`` within each run of equal ``groups`` (runs in array order)."""
    sizes = [len(v) for v in values]
    base = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
    if base[-1] == 0:
        return [np.zeros(0, np.int64) for _ in values]
    keys = np.concatenate([np.asarray(v, dtype=np.float64) for v in values])
    # Segment ids: the frame, then the group within it.
    seg = np.concatenate([np.full(n, f, np.int64) for f, n in enumerate(sizes)])
    grp = np.concatenate([np.asarray(g, dtype=np.int64) for g in groups])
    starts = np.flatnonzero(np.concatenate(([True], (seg[1:] != seg[:-1]) | (grp[1:] != grp[:-1]))))
    if tie is TieOrder.KIT:
        perm = kitsort.segmented_argsort(keys, np.append(starts, len(keys)))
    else:
        seg_id = np.cumsum(np.isin(np.arange(len(keys)), starts)) - 1
        perm = np.lexsort((keys, seg_id))
    return [perm[base[f] : base[f + 1]] - base[f] for f in range(len(values))]


def kit_orders(confs: Sequence[np.ndarray], tie) -> List[np.ndarray]:
    """:func:`kit_order` of many arrays at once (one sort call)."""
    return _segment_orders([-np.asarray(c, dtype=np.float64) for c in confs], [np.zeros(len(c)) for c in confs], tie)


def class_orders(confs: Sequence[np.ndarray], classes: Sequence[np.ndarray], tie) -> List[np.ndarray]:
    """Visiting orders of class-filtered matching, many frames at once.

    For each frame: its predictions grouped by class (ascending), each class
    in the kit order of its own subset (``argsort(-conf)`` of the subset).
    """
    by_cls = [np.argsort(np.asarray(c), kind="stable") for c in classes]
    local = _segment_orders([-np.asarray(conf, dtype=np.float64)[b] for conf, b in zip(confs, by_cls)],
                            [np.asarray(c)[b] for c, b in zip(classes, by_cls)], tie)
    return [b[loc] for b, loc in zip(by_cls, local)]


def combine_top(evidence: Sequence[FrameEvidence], protocol: Protocol) -> Tuple[VertexAPs, VertexAPs]:
    """Sum the topology APs of many frames (order-independent)."""
    ll, lt = VertexAPs(), VertexAPs()
    for ev in evidence:
        a, b = ev.top[protocol]
        ll.add(VertexAPs(*a))
        lt.add(VertexAPs(*b))
    return ll, lt

"""Per-frame evidence: everything aggregation needs, and nothing more.

:func:`frame_evidence` runs geometry and matching on one frame and keeps the
small result — confidences with tp flags at every threshold, the matches, the
GT counts and the frame's topology APs — so that AP, TOP and OLS (and the
bootstrap of the leaderboard) never need the geometry again.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..config import NUM_ATTRIBUTES, Breakdowns, EvalConfig, Protocol
from ..frames.frame import Frame, Token
from . import geometry, kitsort
from .kitsort import TieOrder
from .matching import greedy_match, greedy_match_thresholds
from .topology import VertexAPs, frame_blocks, score_blocks

__all__ = ["FrameEvidence", "frame_evidence", "frames_evidence", "kit_order", "combine_top"]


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
    parts : dict of str to FrameEvidence
        The evidence of each breakdown part of the frame (``close``, ``far``,
        ``intersection``, ``non_intersection``), where asked for.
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
    parts: Mapping[str, "FrameEvidence"] = dataclasses.field(default_factory=dict)


def kit_order(conf: np.ndarray, tie_order) -> np.ndarray:
    """Visiting order ``argsort(-conf)`` in the chosen tie order."""
    return kitsort.argsort(-np.asarray(conf, dtype=np.float64), tie_order)


def frame_evidence(
    gt: Frame,
    pred: Frame,
    config: EvalConfig,
    protocols: Sequence[Protocol],
    lane_dist: Optional[np.ndarray] = None,
    breakdowns: Optional[Breakdowns] = None,
) -> FrameEvidence:
    """Compute one frame's evidence (see :func:`frames_evidence`)."""
    return frames_evidence([(gt, pred)], config, protocols, None if lane_dist is None else [lane_dist],
                           breakdowns)[0]


def frames_evidence(
    pairs: Sequence[Tuple[Frame, Frame]],
    config: EvalConfig,
    protocols: Sequence[Protocol],
    lane_dists: Optional[Sequence[np.ndarray]] = None,
    breakdowns: Optional[Breakdowns] = None,
    _elements: Optional[Sequence[Dict[str, object]]] = None,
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
    breakdowns : Breakdowns, optional
        Also keep the evidence of each frame part it names
        (:attr:`FrameEvidence.parts`).
    _elements : sequence of dict, optional
        Traffic-element matches of each pair, already made (the parts of a
        frame keep all its elements, so they reuse the whole frame's).
    """
    if lane_dists is None:
        lane_dists = geometry.lane_distance_matrices(pairs, config.chamfer_prefilter_m, config.sentinel_distance_m)
    elements = _elements if _elements is not None else [_element_matches(g, p, config) for g, p in pairs]
    partial = [dict(_lane_matches(p, d, config), **e) for (_, p), d, e in zip(pairs, lane_dists, elements)]
    part_names = breakdowns.frame_parts if breakdowns is not None else ()
    parts: List[Dict[str, FrameEvidence]] = [{} for _ in pairs]
    if breakdowns is not None and part_names:
        from .breakdown import cut_parts, frame_part_masks

        # Every part of every frame in one pass (the topology is scored in one batch).
        masks = frame_part_masks(pairs, lane_dists, breakdowns, config)
        all_pairs: List[Tuple[Frame, Frame]] = []
        all_dists: List[np.ndarray] = []
        for name in part_names:
            sub_pairs, sub_dists = cut_parts(pairs, lane_dists, masks, name)
            all_pairs += sub_pairs
            all_dists += sub_dists
        evs = frames_evidence(all_pairs, config, protocols, all_dists, _elements=list(elements) * len(part_names))
        for k, name in enumerate(part_names):
            for f in range(len(pairs)):
                parts[f][name] = evs[k * len(pairs) + f]
    protocols = [Protocol(p) for p in protocols]
    tops: List[Dict[Protocol, Tuple]] = [dict() for _ in pairs]
    for proto in protocols:
        blocks, owners = [], []
        for f, ((g, p), m) in enumerate(zip(pairs, partial)):
            for b in frame_blocks(
                proto, g.topology_lclc, g.topology_lcte, p.topology_lclc, p.topology_lcte,
                p.lane_conf, m["lane_order"], m["lane_tp"], m["lane_match"], g.num_lanes,
                p.te_conf, m["te_order"], m["te_tp"], m["te_match"], g.num_elements,
                config.edge_confidence_threshold, config.tie_order,
            ):
                blocks.append(b)
                owners.append(f)
        scored = score_blocks(blocks, config.edge_confidence_threshold, config.tie_order)
        for f in range(len(pairs)):
            tops[f][proto] = {"ll": VertexAPs().as_tuple(), "lt": VertexAPs().as_tuple()}
        for f, b, v in zip(owners, blocks, scored):
            tops[f][proto][b.kind] = v.as_tuple()
    out = []
    for (g, p), m, top, part in zip(pairs, partial, tops, parts):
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
                top={proto: (t["ll"], t["lt"]) for proto, t in top.items()},
                te_overflow=m["te_overflow"],
                parts=part,
            )
        )
    return out


def _lane_matches(pred: Frame, lane_dist: np.ndarray, config: EvalConfig) -> Dict[str, object]:
    """Lane matching of one frame at every threshold, with the order it used."""
    lane_order = kit_order(pred.lane_conf, config.tie_order)
    lane_tp, lane_match = greedy_match_thresholds(lane_dist, lane_order, config.lane_thresholds_m)
    return {"lane_order": lane_order, "lane_tp": lane_tp, "lane_match": lane_match}


def _element_matches(gt: Frame, pred: Frame, config: EvalConfig) -> Dict[str, object]:
    """Traffic-element matching of one frame, with and without the attribute filter."""
    tie = config.tie_order
    te_dist = geometry.te_distance_matrix(gt.te_boxes, gt.te_box_rank, pred.te_boxes, pred.te_box_rank)
    te_order = kit_order(pred.te_conf, tie)
    thr = config.te_iou_distance_threshold
    te_tp, te_match = greedy_match(te_dist, te_order, thr)
    return {
        "te_order": te_order,
        "te_tp": te_tp,
        "te_match": te_match,
        # Per attribute: GT and predictions filtered alike, matched on their own.
        "te_tp_attr": _attribute_matches(te_dist, gt.te_attr, pred.te_attr, pred.te_conf, thr, tie),
        "te_overflow": int(geometry.float16_area_overflow(pred.te_boxes, pred.te_box_rank).sum()),
    }


def _attribute_matches(te_dist, gt_attr, pred_attr, conf, threshold, tie) -> np.ndarray:
    """Matches when GT and predictions are filtered by attribute alike.

    Attributes never compete for a GT element, so one greedy pass suffices:
    a prediction sees only GT of its own attribute (others at +inf; a NaN of
    its own attribute still blocks it, as numpy's ``min`` does), and each
    attribute's predictions are visited in the kit order of that subset.
    """
    P = len(conf)
    if P == 0 or len(gt_attr) == 0:
        return np.zeros(P, dtype=bool)
    masked = np.where(gt_attr[:, None] == pred_attr[None, :], te_dist, np.inf)
    by_attr = np.argsort(pred_attr, kind="stable")
    bounds = np.flatnonzero(np.diff(pred_attr[by_attr])) + 1
    offsets = np.concatenate(([0], bounds, [P]))
    if tie is TieOrder.KIT and np.diff(offsets).max() > 16:
        local = kitsort.segmented_argsort(-conf[by_attr], offsets)
    else:
        keys = -conf[by_attr]
        local = np.lexsort((keys, np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))))
    tp, _ = greedy_match(masked, by_attr[local], threshold)
    return tp


def combine_top(evidence: Sequence[FrameEvidence], protocol: Protocol) -> Tuple[VertexAPs, VertexAPs]:
    """Sum the topology APs of many frames (order-independent)."""
    ll, lt = VertexAPs(), VertexAPs()
    for ev in evidence:
        a, b = ev.top[protocol]
        ll.add(VertexAPs(*a))
        lt.add(VertexAPs(*b))
    return ll, lt

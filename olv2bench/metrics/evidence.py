"""Per-frame evidence: everything aggregation needs, and nothing more.

:func:`frame_evidence` runs geometry and matching on one frame and keeps the
small result — confidences with tp flags at every threshold, the matches, the
GT counts and the frame's topology APs — so that AP, TOP and OLS (and the
bootstrap of the leaderboard) never need the geometry again.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..config import Breakdowns, EvalConfig
from ..constants import Protocol, TieOrder
from ..frames.frame import Frame, Token
from . import fscore, geometry, kitsort
from .det import attribute_counts
from .matching import ElementMatches, FrameMatches, greedy_match_frames
from .top import FrameTop, TopTerm, combine_top, frames_top

__all__ = ["FrameEvidence", "LaneEvidenceFields", "ElementEvidenceFields", "frame_evidence", "frames_evidence",
           "kit_orders", "class_orders", "combine_top", "te_matches", "class_matches", "class_matches_frames"]


@dataclasses.dataclass(frozen=True, eq=False)
class LaneEvidenceFields:
    """The first fields of every built-in task's per-frame evidence: the frame, its GT counts, its lane
    detections (:class:`FrameEvidence`, :class:`~olv2bench.metrics.lanesegment_eval.LaneSegmentEvidence`).

    The evidence classes take their fields from this block and :class:`ElementEvidenceFields` (a task's own
    fields between them, as a base of its own), so that both keep their field order on Python 3.8 (no
    ``kw_only``); each redeclares ``lane_tp`` and ``lane_match`` with its own type.

    Attributes
    ----------
    token : tuple of str
    n_gt_lanes, n_gt_te : int
    lane_conf : numpy.ndarray of float64, shape (P,)
    lane_tp, lane_match
        The lane matches at each threshold (the task's type: see the evidence class).
    """

    token: Token
    n_gt_lanes: int
    n_gt_te: int
    lane_conf: np.ndarray
    lane_tp: Any
    lane_match: Any


@dataclasses.dataclass(frozen=True, eq=False)
class ElementEvidenceFields:
    """The traffic-element and topology fields of every built-in task's per-frame evidence (after the
    task's lane and area fields: see :class:`LaneEvidenceFields`).

    Attributes
    ----------
    te_conf : numpy.ndarray of float64, shape (Q,)
    te_attr : numpy.ndarray of int64, shape (Q,)
    te_tp : numpy.ndarray of bool, shape (Q,)
        Matches at the traffic threshold without attribute filter.
    te_match : numpy.ndarray of int64, shape (Q,)
    te_tp_attr : numpy.ndarray of bool, shape (Q,)
        Matches when only elements of the prediction's own attribute count.
    gt_attr_counts : numpy.ndarray of int64, shape (NUM_ATTRIBUTES,)
    top : dict of Protocol to FrameTop
        ``{protocol: FrameTop(ll, lt)}``, each term a ``TopTerm(total, count,
        nontrivial)`` (see :func:`~olv2bench.metrics.top.frames_top`).
    te_overflow : int
        Predicted float16 boxes whose area overflows (above 65,504 px^2): as
        in the official kit, they match nothing.
    """

    te_conf: np.ndarray
    te_attr: np.ndarray
    te_tp: np.ndarray
    te_match: np.ndarray
    te_tp_attr: np.ndarray
    gt_attr_counts: np.ndarray
    top: Dict[Protocol, FrameTop]
    te_overflow: int = 0


# Bases in reverse field order: a dataclass's fields are its bases' from the last base to the first, then its own.
@dataclasses.dataclass(frozen=True, eq=False)
class FrameEvidence(ElementEvidenceFields, LaneEvidenceFields):
    """What one frame contributes to every metric.

    Its fields are, in order, :class:`LaneEvidenceFields`' (``token``,
    ``n_gt_lanes``, ``n_gt_te``, ``lane_conf``, ``lane_tp``, ``lane_match``),
    :class:`ElementEvidenceFields`' (``te_conf`` ... ``top``, ``te_overflow``),
    then ``fscore`` and ``parts``.

    Attributes
    ----------
    lane_tp : numpy.ndarray of bool, shape (n_thresholds, P)
    lane_match : numpy.ndarray of int64, shape (n_thresholds, P)
        Matched GT lane where ``lane_tp``.
    top : dict of Protocol to FrameTop
        As in :class:`ElementEvidenceFields`; plain nested tuples are accepted and converted.
    fscore : FScoreCounts or None
        The frame's F-score counts (None without SciPy).
    parts : dict of str to FrameEvidence
        The evidence of each breakdown part of the frame (``close``, ``far``,
        ``intersection``, ``non_intersection``), where asked for.
    """

    lane_tp: np.ndarray
    lane_match: np.ndarray
    fscore: Optional[fscore.FScoreCounts] = None
    parts: Mapping[str, "FrameEvidence"] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        top = {}
        for proto, (ll, lt) in self.top.items():
            top[Protocol(proto)] = FrameTop(TopTerm(*ll), TopTerm(*lt))
        object.__setattr__(self, "top", top)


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
    _elements: Optional[Sequence[FrameMatches]] = None,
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
    _elements : sequence of FrameMatches, optional
        Matches whose traffic-element fields to reuse, one a pair (the parts
        of a frame keep all its elements, so they reuse the whole frame's).
    """
    if lane_dists is None:
        lane_dists = geometry.lane_distance_matrices(pairs, config.chamfer_prefilter_m, config.sentinel_distance_m)
    # Every frame's visiting orders in one sort call each.
    tie = config.tie_order
    lane_orders = kit_orders([p.confidences[0] for _, p in pairs], tie)
    lanes = greedy_match_frames(lane_dists, lane_orders, config.lane_thresholds_m)
    whole = _elements is None
    elements: Sequence[ElementMatches] = te_matches(pairs, config) if _elements is None else _elements
    partial = [FrameMatches.joining(e, o, tp, m) for e, o, (tp, m) in zip(elements, lane_orders, lanes)]
    tops = frames_top(pairs, partial, protocols, config)
    # The F-score is a whole-frame number: breakdown parts (scored through _elements) do not repeat it.
    with_fscore = config.f_score and whole and fscore.scipy_available()
    part_names = breakdowns.frame_parts if breakdowns is not None else ()
    parts: List[Dict[str, FrameEvidence]] = [{} for _ in pairs]
    if breakdowns is not None and part_names:
        from .breakdown import cut_parts, part_masks

        dists = lane_dists
        masks = part_masks(pairs, breakdowns, lambda: geometry.nearest_gt_lanes(
            pairs, dists, config.chamfer_prefilter_m, config.sentinel_distance_m))
        # Every part of every frame in one pass (their topology is scored in one batch).
        all_pairs, all_dists, _ = cut_parts(pairs, masks, part_names, {None: lane_dists})
        evs = frames_evidence(all_pairs, config, protocols, all_dists[None], _elements=list(partial) * len(part_names))
        for k, name in enumerate(part_names):
            for f in range(len(pairs)):
                parts[f][name] = evs[k * len(pairs) + f]
    fscores: Sequence[Optional[fscore.FScoreCounts]] = fscore.frames_counts(pairs) if with_fscore else [None] * len(pairs)
    out = []
    for (g, p), m, top, part, f_counts in zip(pairs, partial, tops, parts, fscores):
        lane_conf, te_conf = p.confidences
        out.append(
            FrameEvidence(
                token=g.token,
                n_gt_lanes=g.num_lanes,
                n_gt_te=g.num_elements,
                lane_conf=lane_conf,
                lane_tp=m.lane_tp,
                lane_match=m.lane_match,
                te_conf=te_conf,
                te_attr=p.elements.attr,
                te_tp=m.te_tp,
                te_match=m.te_match,
                te_tp_attr=m.te_tp_attr,
                gt_attr_counts=attribute_counts(g.elements.attr),
                top=top,
                te_overflow=m.te_overflow,
                fscore=f_counts,
                parts=part,
            )
        )
    return out


def te_matches(pairs: Sequence[Tuple[Any, Any]], config: EvalConfig) -> List[ElementMatches]:
    """Traffic-element matching of many frames (shared by every task), their greedy passes run together.

    Parameters
    ----------
    pairs : sequence of (GT frame, predicted frame)
        Frames with ``elements`` (:class:`~olv2bench.frames.fields.TrafficElements`: boxes, ranks, attributes, confidences).
    config : EvalConfig

    Returns
    -------
    list of ElementMatches
        One a frame: without attribute filter (for TOP), with GT and
        predictions filtered by attribute alike (for DET_t), and the float16
        boxes whose area overflows.
    """
    tie = config.tie_order
    thr = config.te_iou_distance_threshold
    confs = [np.zeros(0) if p.elements.conf is None else p.elements.conf for _, p in pairs]
    orders = kit_orders(confs, tie)
    attr_orders = class_orders(confs, [p.elements.attr for _, p in pairs], tie)
    dists = [geometry.te_distance_matrix(g.elements.boxes, g.elements.box_rank, p.elements.boxes, p.elements.box_rank) for g, p in pairs]
    plain = greedy_match_frames(dists, orders, (thr,))
    # Per attribute: GT and predictions filtered alike, matched on their own.
    by_attr = class_matches_frames(dists, [g.elements.attr for g, _ in pairs], [p.elements.attr for _, p in pairs], attr_orders,
                                   (thr,))
    return [
        ElementMatches(
            te_order=order,
            te_tp=tp[0],
            te_match=match[0],
            te_tp_attr=attr_tp[0],
            te_overflow=int(geometry.float16_area_overflow(p.elements.boxes, p.elements.box_rank).sum()),
        )
        for (_, p), order, (tp, match), attr_tp in zip(pairs, orders, plain, by_attr)
    ]


def class_matches(dist: np.ndarray, gt_cls: np.ndarray, pred_cls: np.ndarray, conf: np.ndarray,
                  thresholds: Sequence[float], tie: TieOrder, order: Optional[np.ndarray] = None) -> np.ndarray:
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
    if order is None:
        order = class_orders([conf], [pred_cls], tie)[0]
    return class_matches_frames([dist], [gt_cls], [pred_cls], [order], thresholds)[0]


def class_matches_frames(dists: Sequence[np.ndarray], gt_cls: Sequence[np.ndarray], pred_cls: Sequence[np.ndarray],
                         orders: Sequence[np.ndarray], thresholds: Sequence[float]) -> List[np.ndarray]:
    """:func:`class_matches` of many frames, in their visiting orders (:func:`class_orders`), in one pass.

    Parameters
    ----------
    dists : sequence of numpy.ndarray, shape (G_f, P_f) each
    gt_cls : sequence of numpy.ndarray of int, shape (G_f,) each
    pred_cls : sequence of numpy.ndarray of int, shape (P_f,) each
    orders : sequence of numpy.ndarray of int, shape (P_f,) each
    thresholds : sequence of float

    Returns
    -------
    list of numpy.ndarray of bool, shape (len(thresholds), P_f) each
    """
    masked = [np.where(g[:, None] == p[None, :], d, np.inf) for d, g, p in zip(dists, gt_cls, pred_cls)]
    return [tp for tp, _ in greedy_match_frames(masked, orders, thresholds)]


def _segment_orders(values: Sequence[np.ndarray], groups: Sequence[np.ndarray], tie: TieOrder) -> List[np.ndarray]:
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


def kit_orders(confs: Sequence[np.ndarray], tie: TieOrder) -> List[np.ndarray]:
    """Visiting order ``argsort(-conf)`` of each array, in the chosen tie order (one sort call for all)."""
    return _segment_orders([-np.asarray(c, dtype=np.float64) for c in confs], [np.zeros(len(c)) for c in confs], tie)


def class_orders(confs: Sequence[np.ndarray], classes: Sequence[np.ndarray], tie: TieOrder) -> List[np.ndarray]:
    """Visiting orders of class-filtered matching, many frames at once.

    For each frame: its predictions grouped by class (ascending), each class
    in the kit order of its own subset (``argsort(-conf)`` of the subset).
    """
    by_cls = [np.argsort(np.asarray(c), kind="stable") for c in classes]
    local = _segment_orders([-np.asarray(conf, dtype=np.float64)[b] for conf, b in zip(confs, by_cls)],
                            [np.asarray(c)[b] for c, b in zip(classes, by_cls)], tie)
    return [b[loc] for b, loc in zip(by_cls, local)]

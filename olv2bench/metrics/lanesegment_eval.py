"""The lane-segment task: per-frame evidence and the OpenLane-V2 UniScore.

The engine's parts are shared with the centerline task: kit-order sorting,
greedy matching (:mod:`.matching`, :func:`.evidence.class_matches_frames`), the
traffic-element matching (:func:`.evidence.te_matches`), both TOP protocols
(:func:`.top.top_evidence`), the 11-point AP (:mod:`.det`) and the OLUS
formula (:func:`.ols.olus`).
What is the task's own: the distances (:mod:`.lanesegment`), the area AP
(DET_a), and that the distances, so every match, can differ between the
protocols: their Chamfer distances treat a closed GT ring differently.
Everything that depends on the protocol is therefore kept per protocol.

    OLUS = mean(DET_l, DET_a, DET_t, sqrt(TOP_ll), sqrt(TOP_lt))

computed in the precision the kit computes it (float32 where every term is).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..config import Breakdowns, EvalConfig
from ..constants import (
    AREA_CATEGORIES,
    AREA_THRESHOLDS_M,
    COUNT_FRAMES,
    COUNT_GT_AREAS,
    COUNT_GT_LANE_SEGMENTS,
    COUNT_GT_TRAFFIC_ELEMENTS,
    COUNT_PRED_AREAS,
    COUNT_PRED_LANE_SEGMENTS,
    COUNT_PRED_TRAFFIC_ELEMENTS,
    LaneSegmentMetric,
    Protocol,
)
from ..frames.lanesegment import LaneSegmentFrame
from . import kitsort
from .aggregate import Aggregate, detection_scores
from .breakdown import cut_parts, part_masks
from .det import attribute_counts
from .det import det_l as det_l_aps
from .evidence import ElementEvidenceFields, LaneEvidenceFields, class_matches_frames, class_orders, kit_orders, te_matches
from .lanesegment import (
    area_distance_matrices_rules,
    closed_ground_truth,
    lane_segment_distance_matrices,
    nearest_gt_segments,
)
from .matching import ElementMatches, greedy_match_frames
from .ols import olus
from .top import FrameTop, TopInputs, VertexAPs, combine_top, top_evidence, top_scores

__all__ = ["LaneSegmentEvidence", "AreaEvidenceFields", "lanesegment_evidence", "aggregate_lanesegment", "drops_closing_point",
           "is_lanesegment", "scored_areas"]


def drops_closing_point(protocol: Protocol) -> bool:
    """Whether the protocol's Chamfer distance drops a GT ring's repeated closing point (v1.1 does)."""
    return Protocol(protocol) is Protocol.V1_1


@dataclasses.dataclass(frozen=True, eq=False)
class AreaEvidenceFields:
    """The area fields of lane-segment evidence, between its lane and its traffic-element fields.

    Attributes
    ----------
    area_conf : numpy.ndarray of float64, shape (A,)
    area_category : numpy.ndarray of int64, shape (A,)
    area_tp : dict of Protocol to numpy.ndarray of bool, shape (3, A)
        Matches at each area threshold, GT and predictions filtered by category alike.
    gt_area_counts : numpy.ndarray of int64, shape (len(AREA_CATEGORIES),)
    """

    area_conf: np.ndarray
    area_category: np.ndarray
    area_tp: Dict[Protocol, np.ndarray]
    gt_area_counts: np.ndarray


# Bases in reverse field order (see metrics/evidence.py): lanes, areas, traffic elements, then its own.
@dataclasses.dataclass(frozen=True, eq=False)
class LaneSegmentEvidence(ElementEvidenceFields, AreaEvidenceFields, LaneEvidenceFields):
    """What one lane-segment frame contributes to every metric.

    Its fields are, in order, :class:`~olv2bench.metrics.evidence.LaneEvidenceFields`' (``token``,
    ``n_gt_lanes``, ``n_gt_te``, ``lane_conf``, ``lane_tp``, ``lane_match``), :class:`AreaEvidenceFields`'
    (``area_conf``, ``area_category``, ``area_tp``, ``gt_area_counts``),
    :class:`~olv2bench.metrics.evidence.ElementEvidenceFields`' (``te_conf`` ... ``top``, ``te_overflow``),
    then ``parts``.

    Attributes
    ----------
    lane_tp, lane_match : dict of Protocol to numpy.ndarray, shape (3, P)
        Matches at each lane threshold (the same arrays where the protocols agree).
    parts : dict of str to LaneSegmentEvidence
        The evidence of each breakdown part of the frame (``close``, ``far``,
        ``intersection``, ``non_intersection``), where asked for.
    """

    lane_tp: Dict[Protocol, np.ndarray]
    lane_match: Dict[Protocol, np.ndarray]
    parts: Mapping[str, "LaneSegmentEvidence"] = dataclasses.field(default_factory=dict)


def scored_areas(category: np.ndarray) -> np.ndarray:
    """Which areas DET_a scores: those of :data:`~olv2bench.constants.AREA_CATEGORIES` (shape (A,), bool).

    The area counts (GT and predicted alike) count these only: an area of
    another category is carried, and may match a GT area of its own
    category, but DET_a never counts it as a true or a false positive.
    """
    return np.isin(np.asarray(category, dtype=np.int64), np.asarray(sorted(AREA_CATEGORIES), dtype=np.int64))


def is_lanesegment(evidence: Sequence[object]) -> bool:
    """Whether per-frame evidence is of the lane-segment task (False where empty).

    Raises
    ------
    ValueError
        Where the frames are of both tasks (the evidence of one evaluation is of one).
    """
    lanesegment = bool(evidence) and isinstance(evidence[0], LaneSegmentEvidence)
    if any(isinstance(e, LaneSegmentEvidence) is not lanesegment for e in evidence):
        raise ValueError("evidence of both tasks: give one evaluation's evidence at a time")
    return lanesegment


def _conf(values: Optional[np.ndarray]) -> np.ndarray:
    """Confidences of a predicted frame (never None there)."""
    return np.zeros(0) if values is None else values


def _rule(protocol: Protocol, closed: bool) -> bool:
    """The closed-ring rule a protocol's distances are computed under.

    Where no GT ring is closed, the rules cannot differ, and every protocol
    shares the distances of one (v1.1's).
    """
    return drops_closing_point(protocol) if closed else True


def lanesegment_evidence(
    pairs: Sequence[Tuple[LaneSegmentFrame, LaneSegmentFrame]],
    config: EvalConfig,
    protocols: Sequence[Protocol],
    breakdowns: Optional[Breakdowns] = None,
) -> List[LaneSegmentEvidence]:
    """Evidence of several lane-segment frames under each of ``protocols``.

    Parameters
    ----------
    pairs : sequence of (LaneSegmentFrame, LaneSegmentFrame)
        Validated ground truth and predictions of the same token.
    config : EvalConfig
        Its lane thresholds, traffic threshold, pre-filter, sentinel and tie order are used.
    protocols : sequence of Protocol
    breakdowns : Breakdowns, optional
        Also keep the evidence of each frame part it names
        (:attr:`LaneSegmentEvidence.parts`, see :mod:`.breakdown`). A part's
        distances are the whole frame's, cut to its segments and areas, and
        its traffic-element matches are the whole frame's (it keeps them all).
    """
    protocols = list(dict.fromkeys(Protocol(p) for p in protocols))
    closed = closed_ground_truth(pairs)
    # The distance matrices by closed-ring rule; a protocol reads those of its rule.
    lane_rule = {q: _rule(q, closed["lanes"]) for q in protocols}
    area_rule = {q: _rule(q, closed["areas"]) for q in protocols}
    lane_by_rule = {r: lane_segment_distance_matrices(pairs, r, config.chamfer_prefilter_m, config.sentinel_distance_m)
                    for r in dict.fromkeys(lane_rule.values())}
    area_by_rule = area_distance_matrices_rules(pairs, list(dict.fromkeys(area_rule.values())),
                                                max(AREA_THRESHOLDS_M), config.sentinel_distance_m)
    lane_d = {q: lane_by_rule[lane_rule[q]] for q in protocols}
    area_d = {q: area_by_rule[area_rule[q]] for q in protocols}
    out, te = _evidence(pairs, config, protocols, lane_d, area_d)
    names = breakdowns.frame_parts if breakdowns is not None else ()
    if not names:
        return out
    assert breakdowns is not None

    def nearest() -> List[np.ndarray]:
        # The nearest GT segment under v1.1's closed-ring rule, whichever protocols are scored.
        nearest_d = lane_by_rule[True] if True in lane_by_rule else lane_segment_distance_matrices(
            pairs, True, config.chamfer_prefilter_m, config.sentinel_distance_m)
        return nearest_gt_segments(pairs, nearest_d, config.chamfer_prefilter_m, config.sentinel_distance_m)

    masks = part_masks(pairs, breakdowns, nearest)
    # Every part of every frame in one pass (their topology is scored in one batch); each rule's
    # matrices are cut once, so that protocols sharing them still share the parts'.
    sub_pairs, lane_parts, area_parts = cut_parts(pairs, masks, names, lane_by_rule, area_by_rule)
    sub_lane = {q: lane_parts[lane_rule[q]] for q in protocols}
    sub_area = {q: area_parts[area_rule[q]] for q in protocols}
    sub_te = list(te) * len(names)
    evs, _ = _evidence(sub_pairs, config, protocols, sub_lane, sub_area, sub_te)
    n = len(pairs)
    return [dataclasses.replace(ev, parts={name: evs[k * n + f] for k, name in enumerate(names)})
            for f, ev in enumerate(out)]


def _own_matrices(dists: Dict[Protocol, List[np.ndarray]], earlier: Sequence[Protocol], proto: Protocol, n: int,
                  matches: List[Dict[Protocol, Any]]) -> List[int]:
    """The frames whose ``proto`` matrix is no earlier protocol's object; the others get that protocol's matches."""
    own = []
    for f in range(n):
        shared = next((q for q in earlier if dists[q][f] is dists[proto][f]), None)
        if shared is None:
            own.append(f)
        else:
            matches[f][proto] = matches[f][shared]
    return own


def _sharing_lane_matches(protocols: Sequence[Protocol],
                          lanes: Sequence[Dict[Protocol, Tuple[np.ndarray, np.ndarray]]]) -> List[List[Protocol]]:
    """The protocols grouped so that, in every frame, those of a group read the same lane matches.

    Topology reads only the lane and element matches, so each group's TOP
    evidence comes from one pass of :func:`.top.top_evidence` (what the
    protocols share computed once); where no GT ring is closed, that is one
    group of all.
    """
    groups: List[List[Protocol]] = []
    for proto in protocols:
        for group in groups:
            if all(lane[proto] is lane[group[0]] for lane in lanes):
                group.append(proto)
                break
        else:
            groups.append([proto])
    return groups


def _evidence(
    pairs: Sequence[Tuple[LaneSegmentFrame, LaneSegmentFrame]],
    config: EvalConfig,
    protocols: Sequence[Protocol],
    lane_d: Dict[Protocol, List[np.ndarray]],
    area_d: Dict[Protocol, List[np.ndarray]],
    te_given: Optional[Sequence[ElementMatches]] = None,
) -> Tuple[List[LaneSegmentEvidence], List[ElementMatches]]:
    """Evidence of frames whose distance matrices (per protocol) are known; the element matches too, where given.

    Protocols whose matrices of a frame are the same object share its matches.
    """
    tie = config.tie_order
    # Every visiting order of the batch in one sort call a kind.
    lane_orders = kit_orders([_conf(p.lane_conf) for _, p in pairs], tie)
    area_orders = class_orders([_conf(p.area_conf) for _, p in pairs], [p.area_category for _, p in pairs], tie)
    if te_given is None:
        te_all = te_matches(pairs, config)
    else:
        te_all = list(te_given)
    lanes: List[Dict[Protocol, Tuple[np.ndarray, np.ndarray]]] = [dict() for _ in pairs]
    areas: List[Dict[Protocol, np.ndarray]] = [dict() for _ in pairs]
    for k, proto in enumerate(protocols):
        # A frame whose matrix is an earlier protocol's object takes its matches; the others of the batch are
        # matched together.
        lane_own = _own_matrices(lane_d, protocols[:k], proto, len(pairs), lanes)
        for f, m in zip(lane_own, greedy_match_frames([lane_d[proto][f] for f in lane_own],
                                                      [lane_orders[f] for f in lane_own], config.lane_thresholds_m)):
            lanes[f][proto] = m
        area_own = _own_matrices(area_d, protocols[:k], proto, len(pairs), areas)
        found = class_matches_frames([area_d[proto][f] for f in area_own], [pairs[f][0].area_category for f in area_own],
                                     [pairs[f][1].area_category for f in area_own], [area_orders[f] for f in area_own],
                                     AREA_THRESHOLDS_M)
        for f, tp in zip(area_own, found):
            areas[f][proto] = tp
    frames = [(te_all[f], lane_orders[f], lanes[f], areas[f]) for f in range(len(pairs))]

    tops: List[Dict[Protocol, FrameTop]] = [dict() for _ in pairs]
    for group in _sharing_lane_matches(protocols, lanes):
        proto = group[0]
        items = [
            TopInputs(g.topology_ll, g.topology_lt, p.topology_ll, p.topology_lt, _conf(p.lane_conf),
                      lane_order, lane[proto][0], lane[proto][1], g.num_lanes,
                      _conf(p.elements.conf), te.te_order, te.te_tp, te.te_match, g.num_elements)
            for (g, p), (te, lane_order, lane, _) in zip(pairs, frames)
        ]
        for f, t in enumerate(top_evidence(items, config, group)):
            tops[f].update(t)

    out = []
    cats = np.asarray(sorted(AREA_CATEGORIES))
    for (g, p), (te, _, lane, area), top in zip(pairs, frames, tops):
        out.append(
            LaneSegmentEvidence(
                token=g.token,
                n_gt_lanes=g.num_lanes,
                n_gt_te=g.num_elements,
                lane_conf=_conf(p.lane_conf),
                lane_tp={q: v[0] for q, v in lane.items()},
                lane_match={q: v[1] for q, v in lane.items()},
                area_conf=_conf(p.area_conf),
                area_category=p.area_category,
                area_tp=area,
                gt_area_counts=(g.area_category[:, None] == cats[None, :]).sum(axis=0).astype(np.int64),
                te_conf=_conf(p.elements.conf),
                te_attr=p.elements.attr,
                te_tp=te.te_tp,
                te_match=te.te_match,
                te_tp_attr=te.te_tp_attr,
                gt_attr_counts=attribute_counts(g.elements.attr),
                top=top,
                te_overflow=te.te_overflow,
            )
        )
    return out, te_all


def _kit_top(v: VertexAPs) -> np.floating:
    """A TOP term as the kit's ``np.hstack(acc).mean()`` types it.

    float64 where any per-vertex AP came from the ranking formula; float32
    where all were the constants 0 and 1 (or no frame contributed).
    """
    if v.count == 0:
        return np.float32(0)
    if v.nontrivial:
        return np.float64(v.total / v.count)
    return np.float32(v.total / v.count)


def aggregate_lanesegment(evidence: Sequence[LaneSegmentEvidence], config: EvalConfig) -> Aggregate:
    """Turn lane-segment evidence (in evaluation order) into the six metrics and their details."""
    proto = config.protocol
    tie = config.tie_order
    shared = detection_scores(evidence, [e.lane_tp[proto] for e in evidence], config)
    if evidence:
        area_conf = np.concatenate([e.area_conf for e in evidence])
        area_cat = np.concatenate([e.area_category for e in evidence])
        area_tp = np.concatenate([e.area_tp[proto] for e in evidence], axis=1)
        gt_area = np.sum([e.gt_area_counts for e in evidence], axis=0)
    else:
        area_conf = np.zeros(0)
        area_tp = np.zeros((len(AREA_THRESHOLDS_M), 0), bool)
        area_cat = np.zeros(0, np.int64)
        gt_area = np.zeros(len(AREA_CATEGORIES), np.int64)
    det_l = np.float32(shared.det_l)

    area_aps: List[np.float32] = []
    area_ap: Dict[str, Dict[str, object]] = {}
    for k, (code, name) in enumerate(sorted(AREA_CATEGORIES.items())):
        sel = area_cat == code
        _, aps = det_l_aps(area_conf[sel], area_tp[:, sel], int(gt_area[k]), tie)
        area_aps.extend(aps)
        area_ap[name] = {
            "code": code,
            "AP": {f"{t:g}m": float(ap) for t, ap in zip(AREA_THRESHOLDS_M, aps)},
            "gt": int(gt_area[k]),
            "predicted": int(sel.sum()),
            "vacuous": bool(gt_area[k] == 0 and not sel.any()),
        }
    det_a = np.float32(np.asarray(area_aps, dtype=np.float32).mean())

    det_t = np.float32(shared.det_t)

    ll, lt = combine_top(evidence, proto)
    warning = top_scores(evidence, proto).warning
    warns = [] if warning is None else [warning]
    top_ll, top_lt = _kit_top(ll), _kit_top(lt)
    olus_value = olus(det_l, det_a, det_t, top_ll, top_lt)
    warns.extend(shared.warnings)

    return Aggregate(
        metrics={
            LaneSegmentMetric.DET_L.value: float(det_l),
            LaneSegmentMetric.DET_A.value: float(det_a),
            LaneSegmentMetric.DET_T.value: float(det_t),
            LaneSegmentMetric.TOP_LL.value: float(top_ll),
            LaneSegmentMetric.TOP_LT.value: float(top_lt),
            LaneSegmentMetric.OLUS.value: olus_value,
        },
        lane_ap=shared.lane_ap,
        attribute_ap=shared.attribute_ap,
        counts={
            COUNT_FRAMES: len(evidence),
            COUNT_GT_LANE_SEGMENTS: shared.n_gt_lanes,
            COUNT_PRED_LANE_SEGMENTS: shared.n_pred_lanes,
            COUNT_GT_AREAS: int(gt_area.sum()),
            COUNT_PRED_AREAS: int(scored_areas(area_cat).sum()),
            COUNT_GT_TRAFFIC_ELEMENTS: shared.n_gt_te,
            COUNT_PRED_TRAFFIC_ELEMENTS: shared.n_pred_te,
        },
        ties={
            "lane_confidences_tied": shared.lane_ties,
            "area_confidences_tied": kitsort.count_tied(area_conf),
            "traffic_element_confidences_tied": shared.te_ties,
        },
        top_vertices={LaneSegmentMetric.TOP_LL.value: ll.count, LaneSegmentMetric.TOP_LT.value: lt.count},
        warnings=tuple(warns),
        area_ap=area_ap,
    )


"""Per-frame numbers: one record a frame, from its evidence (the command line's per-frame table, the report's rows).

Both tasks give the same record; a lane-segment frame's "lanes" are its lane
segments, and it adds its areas (counts and category-filtered true positives
at each area threshold). Lane-segment matches can differ between the
protocols (closed GT rings), so its true positives are the row's protocol's.
"""

from __future__ import annotations

import dataclasses
from typing import Any, List, Optional, Sequence, Tuple

import numpy as np

from ..config import AREA_THRESHOLDS_M, EvalConfig
from .lanesegment_eval import LaneSegmentEvidence, scored_areas

__all__ = ["FrameRow", "frame_rows", "worst_rows"]


@dataclasses.dataclass(frozen=True)
class FrameRow:
    """One frame's own numbers.

    Attributes
    ----------
    token : tuple of str
    gt_lanes, pred_lanes, gt_elements, pred_elements : int
    lane_tp : tuple of int
        True positives at each lane threshold.
    element_tp : int
        Traffic-element true positives (no attribute filter).
    top_ll, top_lt : float or None
        Per-vertex TOP means of the frame (None where it has no vertex).
    top_ll_vertices, top_lt_vertices : int
    gt_areas, pred_areas : int or None
        Lane-segment task: the frame's areas of the categories DET_a scores
        (:func:`~olv2bench.metrics.lanesegment_eval.scored_areas`; None for the centerline task).
    area_tp : tuple of int
        Lane-segment task: true positives among those predicted areas at each
        area threshold, GT and predictions filtered by category alike (an area
        of another category can match one of its own, but DET_a never counts
        it); empty for the centerline task.
    """

    token: Tuple[str, ...]
    gt_lanes: int
    pred_lanes: int
    gt_elements: int
    pred_elements: int
    lane_tp: Tuple[int, ...]
    element_tp: int
    top_ll: Optional[float]
    top_lt: Optional[float]
    top_ll_vertices: int
    top_lt_vertices: int
    gt_areas: Optional[int] = None
    pred_areas: Optional[int] = None
    area_tp: Tuple[int, ...] = ()

    def lane_errors(self, k: int) -> int:
        """False positives plus missed GT lanes at the ``k``-th threshold."""
        return (self.pred_lanes - self.lane_tp[k]) + (self.gt_lanes - self.lane_tp[k])

    def top_ll_loss(self) -> float:
        """What the frame takes off TOP_ll: its vertices times their shortfall from 1."""
        return 0.0 if self.top_ll is None else self.top_ll_vertices * (1.0 - self.top_ll)


def _tp(tp: np.ndarray, n: int) -> Tuple[int, ...]:
    """True positives at each of ``n`` thresholds from a ``(n, P)`` flag array (P may be 0)."""
    return tuple(int(t.sum()) for t in tp) if tp.size else (0,) * n


def frame_rows(evidence: Sequence[Any], config: EvalConfig) -> List[FrameRow]:
    """Per-frame rows from evidence (either task's), under ``config.protocol``."""
    rows = []
    n_lane = len(config.lane_thresholds_m)
    for ev in evidence:
        (ll_sum, ll_n, _), (lt_sum, lt_n, _) = ev.top[config.protocol]
        areas = isinstance(ev, LaneSegmentEvidence)
        lane_tp = ev.lane_tp[config.protocol] if areas else ev.lane_tp
        rows.append(FrameRow(
            token=tuple(ev.token),
            gt_lanes=int(ev.n_gt_lanes),
            pred_lanes=int(len(ev.lane_conf)),
            gt_elements=int(ev.n_gt_te),
            pred_elements=int(len(ev.te_conf)),
            lane_tp=_tp(np.asarray(lane_tp), n_lane),
            element_tp=int(np.asarray(ev.te_tp).sum()),
            top_ll=ll_sum / ll_n if ll_n else None,
            top_lt=lt_sum / lt_n if lt_n else None,
            top_ll_vertices=int(ll_n),
            top_lt_vertices=int(lt_n),
            gt_areas=int(ev.gt_area_counts.sum()) if areas else None,
            pred_areas=int(scored_areas(ev.area_category).sum()) if areas else None,
            area_tp=_tp(np.asarray(ev.area_tp[config.protocol])[:, scored_areas(ev.area_category)],
                        len(AREA_THRESHOLDS_M)) if areas else (),
        ))
    return rows


def worst_rows(rows: Sequence[FrameRow], k: int, n: int) -> List[int]:
    """Indices of the ``n`` rows with most lane errors at the ``k``-th threshold (ties in evaluation order)."""
    return sorted(range(len(rows)), key=lambda i: -rows[i].lane_errors(k))[:n]

"""Per-frame numbers: one record a frame, from its evidence (the command line's per-frame table, the report's rows)."""

from __future__ import annotations

import dataclasses
from typing import List, Optional, Sequence, Tuple

import numpy as np

from ..config import EvalConfig
from .evidence import FrameEvidence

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

    def lane_errors(self, k: int) -> int:
        """False positives plus missed GT lanes at the ``k``-th threshold."""
        return (self.pred_lanes - self.lane_tp[k]) + (self.gt_lanes - self.lane_tp[k])

    def top_ll_loss(self) -> float:
        """What the frame takes off TOP_ll: its vertices times their shortfall from 1."""
        return 0.0 if self.top_ll is None else self.top_ll_vertices * (1.0 - self.top_ll)


def frame_rows(evidence: Sequence[FrameEvidence], config: EvalConfig) -> List[FrameRow]:
    """Per-frame rows from evidence, under ``config.protocol``."""
    rows = []
    for ev in evidence:
        (ll_sum, ll_n, _), (lt_sum, lt_n, _) = ev.top[config.protocol]
        rows.append(FrameRow(
            token=tuple(ev.token),
            gt_lanes=int(ev.n_gt_lanes),
            pred_lanes=int(len(ev.lane_conf)),
            gt_elements=int(ev.n_gt_te),
            pred_elements=int(len(ev.te_conf)),
            lane_tp=tuple(int(t.sum()) for t in ev.lane_tp) if len(ev.lane_conf) else (0,) * len(config.lane_thresholds_m),
            element_tp=int(np.asarray(ev.te_tp).sum()),
            top_ll=ll_sum / ll_n if ll_n else None,
            top_lt=lt_sum / lt_n if lt_n else None,
            top_ll_vertices=int(ll_n),
            top_lt_vertices=int(lt_n),
        ))
    return rows


def worst_rows(rows: Sequence[FrameRow], k: int, n: int) -> List[int]:
    """Indices of the ``n`` rows with most lane errors at the ``k``-th threshold (ties in evaluation order)."""
    return sorted(range(len(rows)), key=lambda i: -rows[i].lane_errors(k))[:n]

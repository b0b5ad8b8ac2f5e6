"""The evaluation configuration (its defaults come from :mod:`olv2bench.constants`).

``Protocol``, ``Metric``, ``TieOrder`` and the attribute names are re-exported
from :mod:`olv2bench.constants`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Tuple

from .constants import (
    ATTRIBUTE_NAMES,
    CHAMFER_PREFILTER_M,
    EDGE_CONFIDENCE_THRESHOLD,
    LANE_THRESHOLDS_M,
    NUM_ATTRIBUTES,
    SENTINEL_DISTANCE_M,
    TE_IOU_DISTANCE_THRESHOLD,
    Metric,
    Protocol,
    TieOrder,
)

__all__ = ["Protocol", "Metric", "TieOrder", "EvalConfig", "NUM_ATTRIBUTES", "ATTRIBUTE_NAMES"]


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """How to score; the defaults reproduce the official leaderboard (v1.1).

    Attributes
    ----------
    protocol : Protocol
        TOP protocol version.
    tie_order : TieOrder
        ``"kit"`` reproduces the official kit's pinned numpy; ``"stable"``
        keeps tied entries in input order.
    lane_thresholds_m : tuple of float
        Relaxed Fréchet thresholds of DET_l, in metres.
    te_iou_distance_threshold : float
        Traffic elements match where ``1 - IoU`` is below this.
    edge_confidence_threshold : float
        Topology entries count as predicted where strictly above this.
    chamfer_prefilter_m : float
        Pairs whose relaxed Chamfer distance is not below this keep the sentinel.
    sentinel_distance_m : float
        Distance stored for pairs that are too far apart to match.
    """

    protocol: Protocol = Protocol.V1_1
    tie_order: TieOrder = TieOrder.KIT
    lane_thresholds_m: Tuple[float, ...] = LANE_THRESHOLDS_M
    te_iou_distance_threshold: float = TE_IOU_DISTANCE_THRESHOLD
    edge_confidence_threshold: float = EDGE_CONFIDENCE_THRESHOLD
    chamfer_prefilter_m: float = CHAMFER_PREFILTER_M
    sentinel_distance_m: float = SENTINEL_DISTANCE_M

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "protocol", Protocol(self.protocol))
        except ValueError:
            raise ValueError(
                f"protocol must be one of {[p.value for p in Protocol]}, got {self.protocol!r}"
            ) from None
        try:
            object.__setattr__(self, "tie_order", TieOrder(self.tie_order))
        except ValueError:
            raise ValueError(
                f"tie_order must be one of {[t.value for t in TieOrder]}, got {self.tie_order!r}"
            ) from None
        object.__setattr__(self, "lane_thresholds_m", tuple(float(t) for t in self.lane_thresholds_m))
        if max(self.lane_thresholds_m) > self.chamfer_prefilter_m:
            raise ValueError("lane_thresholds_m must not exceed chamfer_prefilter_m")

    def to_dict(self) -> Dict[str, Any]:
        return {
            "protocol": self.protocol.value,
            "tie_order": self.tie_order.value,
            "lane_thresholds_m": list(self.lane_thresholds_m),
            "te_iou_distance_threshold": self.te_iou_distance_threshold,
            "edge_confidence_threshold": self.edge_confidence_threshold,
            "chamfer_prefilter_m": self.chamfer_prefilter_m,
            "sentinel_distance_m": self.sentinel_distance_m,
        }

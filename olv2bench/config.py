"""Protocol versions, metric names and the evaluation configuration."""

from __future__ import annotations

import dataclasses
import enum
from typing import Any, Dict, Tuple

from .metrics.kitsort import TieOrder

__all__ = ["Protocol", "Metric", "LaneSegmentMetric", "Task", "TieOrder", "EvalConfig", "NUM_ATTRIBUTES",
           "ATTRIBUTE_NAMES", "AREA_CATEGORIES", "AREA_THRESHOLDS_M", "task_metrics"]


class Protocol(str, enum.Enum):
    """The official kit's TOP protocol versions."""

    #: Kit before November 2023 (SMERF and the papers built on it).
    V1_0 = "v1.0"
    #: The current protocol (the centerline task of kit v2.1).
    V1_1 = "v1.1"


class Metric(str, enum.Enum):
    """The five numbers of the OpenLane-V2 Score."""

    DET_L = "DET_l"
    DET_T = "DET_t"
    TOP_LL = "TOP_ll"
    TOP_LT = "TOP_lt"
    OLS = "OLS"


class Task(str, enum.Enum):
    """The OpenLane-V2 tasks that olv2bench scores."""

    #: Lane centerlines ("OpenLane Topology"), scored by the OpenLane-V2 Score (OLS).
    CENTERLINE = "centerline"
    #: Lane segments with lanelines and areas, scored by the OpenLane-V2 UniScore (OLUS).
    LANESEGMENT = "lanesegment"


class LaneSegmentMetric(str, enum.Enum):
    """The six numbers of the OpenLane-V2 UniScore (lane-segment task)."""

    DET_L = "DET_l"
    DET_A = "DET_a"
    DET_T = "DET_t"
    TOP_LL = "TOP_ll"
    TOP_LT = "TOP_lt"
    OLUS = "OLUS"


def task_metrics(task) -> Tuple[str, ...]:
    """The metric names of a task, the overall score last."""
    metrics = LaneSegmentMetric if Task(task) is Task.LANESEGMENT else Metric
    return tuple(m.value for m in metrics)


#: Area categories that DET_a scores, by code (others are carried, never scored).
AREA_CATEGORIES: Dict[int, str] = {1: "pedestrian_crossing", 2: "road_boundary"}
#: Chamfer thresholds of DET_a, in metres (no relaxation).
AREA_THRESHOLDS_M: Tuple[float, ...] = (0.5, 1.0, 1.5)

#: Traffic-element attribute names, by their integer code.
ATTRIBUTE_NAMES: Tuple[str, ...] = (
    "unknown",
    "red",
    "green",
    "yellow",
    "go_straight",
    "turn_left",
    "turn_right",
    "no_left_turn",
    "no_right_turn",
    "u_turn",
    "no_u_turn",
    "slight_left",
    "slight_right",
)
NUM_ATTRIBUTES = len(ATTRIBUTE_NAMES)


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
    lane_thresholds_m: Tuple[float, ...] = (1.0, 2.0, 3.0)
    te_iou_distance_threshold: float = 0.75
    edge_confidence_threshold: float = 0.5
    chamfer_prefilter_m: float = 3.0
    sentinel_distance_m: float = 1024.0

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

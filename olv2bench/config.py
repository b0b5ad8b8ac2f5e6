"""The evaluation configuration (its defaults come from :mod:`olv2bench.constants`).

``Protocol``, ``Metric``, ``Task``, ``LaneSegmentMetric``, ``TieOrder``, the
attribute names and the area categories are re-exported from
:mod:`olv2bench.constants`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Iterable, Optional, Tuple, Union

from .constants import (
    AREA_CATEGORIES,
    AREA_THRESHOLDS_M,
    ATTRIBUTE_NAMES,
    CHAMFER_PREFILTER_M,
    CLOSE_FAR_X_M,
    DEFAULT_PROTOCOL,
    EDGE_CONFIDENCE_THRESHOLD,
    LANE_THRESHOLDS_M,
    NUM_ATTRIBUTES,
    SENTINEL_DISTANCE_M,
    TE_IOU_DISTANCE_THRESHOLD,
    LaneSegmentMetric,
    Metric,
    Protocol,
    Task,
    TieOrder,
    task_metrics,
)

__all__ = ["Protocol", "Metric", "LaneSegmentMetric", "Task", "TieOrder", "EvalConfig", "NUM_ATTRIBUTES",
           "ATTRIBUTE_NAMES", "AREA_CATEGORIES", "AREA_THRESHOLDS_M", "task_metrics", "Breakdowns", "CLOSE_FAR_X_M",
           "FRAME_PARTS"]


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """How to score; the defaults reproduce the official leaderboard (v1.1).

    Attributes
    ----------
    protocol : Protocol
        TOP protocol version: the one a result was scored under
        (``Result.config``). The call chooses it, not the configuration:
        ``protocol=`` to :func:`~olv2bench.evaluate`, ``protocols=`` to
        :func:`~olv2bench.evaluate_protocols` and :class:`~olv2bench.Evaluator`
        (set here, a non-default one given to ``evaluate`` or ``Evaluator``
        is still followed for one release, with a DeprecationWarning;
        ``evaluate_protocols`` does not read it).
        :func:`~olv2bench.evaluator.result_from_evidence` reads it.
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
    f_score : bool
        Also compute the kit's F-Score for 3D Lane (needs SciPy). It is not
        part of OLS and costs more than the five numbers together (about
        20 ms a frame of 200 predicted lanes); a training loop that only
        watches OLS may turn it off.
    """

    protocol: Protocol = DEFAULT_PROTOCOL
    tie_order: TieOrder = TieOrder.KIT
    lane_thresholds_m: Tuple[float, ...] = LANE_THRESHOLDS_M
    te_iou_distance_threshold: float = TE_IOU_DISTANCE_THRESHOLD
    edge_confidence_threshold: float = EDGE_CONFIDENCE_THRESHOLD
    chamfer_prefilter_m: float = CHAMFER_PREFILTER_M
    sentinel_distance_m: float = SENTINEL_DISTANCE_M
    f_score: bool = True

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
            "f_score": self.f_score,
        }


#: The parts that cut every frame, in report order, by breakdown.
FRAME_PARTS: Dict[str, Tuple[str, str]] = {
    "close_far": ("close", "far"),
    "intersection": ("intersection", "non_intersection"),
}
_BREAKDOWN_NAMES = ("close_far", "intersection", "segment", "group")


@dataclasses.dataclass(frozen=True)
class Breakdowns:
    """Which breakdowns to compute besides the whole set.

    Attributes
    ----------
    close_far : bool
        ``close`` / ``far``: lanes (GT and predicted, each by its own points)
        with every point within ``|x| <= close_far_x_m``, and the others.
    intersection : bool
        ``intersection`` / ``non_intersection``: GT lanes by their
        ``is_intersection_or_connector`` flag, predicted lanes by the flag of
        their nearest GT lane (SMERF's assignment).
    segment : bool
        Every segment on its own, keyed by segment id.
    group : bool
        Every group of frames (a city, say) on its own, keyed by its label:
        frames labelled by a group map (``groups=``) through their segment
        id or their log (``meta_data.source_id``); see ``docs/geography.md``.
    close_far_x_m : float
        The close/far limit in metres.

    The lane-segment task has the same splits: a segment by its centerline's
    points and its own flag, a predicted one by its nearest GT segment; areas
    split by their own points in close / far (``docs/lanesegment.md``).
    """

    close_far: bool = False
    intersection: bool = False
    segment: bool = False
    close_far_x_m: float = CLOSE_FAR_X_M
    group: bool = False

    def __post_init__(self) -> None:
        try:
            x = float(self.close_far_x_m)
        except OverflowError:  # an int too large for a float (10**400): not a finite limit
            x = float("inf")
        if not (x >= 0.0 and x != float("inf")):
            raise ValueError(f"close_far_x_m must be a finite number >= 0, got {self.close_far_x_m!r}")
        object.__setattr__(self, "close_far_x_m", x)

    @classmethod
    def parse(
        cls, value: Union[None, str, Iterable[str], "Breakdowns"], close_far_x_m: Optional[float] = None
    ) -> "Breakdowns":
        """From ``"close-far,intersection,segment,group"``, a list of such names, or None (none).

        Names take ``-`` or ``_``; ``close_far_x_m`` overrides the limit.
        """
        if isinstance(value, Breakdowns):
            return value if close_far_x_m is None else dataclasses.replace(value, close_far_x_m=close_far_x_m)
        names = [] if value is None else (value.split(",") if isinstance(value, str) else list(value))
        flags = {}
        for raw in names:
            if not isinstance(raw, str):
                raise TypeError(f"breakdown names must be strings, got {type(raw).__name__}")
            name = raw.strip().replace("-", "_")
            if not name:
                continue
            if name not in _BREAKDOWN_NAMES:
                raise ValueError(
                    f"unknown breakdown {raw.strip()[:40]!r}; expected some of "
                    + ", ".join(n.replace("_", "-") for n in _BREAKDOWN_NAMES)
                )
            flags[name] = True
        return cls(close_far_x_m=CLOSE_FAR_X_M if close_far_x_m is None else close_far_x_m, **flags)

    @property
    def frame_parts(self) -> Tuple[str, ...]:
        """Names of the parts that cut every frame (``close``, ``far``, ...)."""
        out: Tuple[str, ...] = ()
        for name, parts in FRAME_PARTS.items():
            if getattr(self, name):
                out += parts
        return out

    def __bool__(self) -> bool:
        return self.close_far or self.intersection or self.segment or self.group

    def to_dict(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {"close_far": self.close_far, "intersection": self.intersection,
                               "segment": self.segment, "close_far_x_m": self.close_far_x_m}
        if self.group:  # only where asked: results and cache keys without it stay as they were
            out["group"] = True
        return out

"""Value rules that every reader applies to validated frames.

The structural rules (required keys, shapes, finiteness, binary GT topology,
attribute codes) are enforced when a frame is built (:mod:`.frame`), and
every reader builds its frames there or applies the same checks. This
module holds the rules for values that the official kit *accepts* but that
lie outside the documented ranges:

* confidences of lanes and traffic elements outside [0, 1];
* traffic-element boxes whose second corner is not below-right of the first
  (``x2 < x1`` or ``y2 < y1``, "inverted");
* predicted topology values outside [0, 1];
* traffic-element attribute codes outside 0..12, in ground truth or
  predictions: such an element matches no attribute class, so DET_t leaves
  it out, while TOP_lt, which matches elements without regard to their
  attribute, counts it (the kit's ``filter`` on ``attribute == idx``; a
  14-way head's background index gives such codes).

They are scored exactly as the kit scores them (nothing is clipped or
reordered), and :func:`warn_out_of_range` warns once per collection of
frames, with the counts.

Readers call, once per loaded collection::

    warn_out_of_range(frames.values(), what="predictions", source=path)
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, Callable, Dict, Iterable, Optional

import numpy as np

from ..constants import GT_POINT_INTERVAL, GT_SUBSAMPLED_SPLITS, NUM_ATTRIBUTES, RAW_LANE_POINTS
from ..errors import OLV2BenchWarning
from .frame import Edges, Frame

__all__ = ["RangeCounts", "RANGE_RULES", "count_out_of_range", "lane_out_of_range", "no_range_rule",
           "warn_out_of_range", "count_raw_lanes", "raw_lanes_warning"]


@dataclasses.dataclass(frozen=True)
class RangeCounts:
    """How many values of a set of frames lie outside the documented ranges.

    Attributes
    ----------
    lane_confidence, te_confidence : int
        Confidences outside [0, 1].
    inverted_boxes : int
        Traffic-element boxes with ``x2 < x1`` or ``y2 < y1``.
    topology : int
        Topology entries outside [0, 1] (predictions only; ground truth must
        be 0 or 1 and is refused otherwise).
    frames : int
        Frames with at least one of the above.
    area_confidence : int
        Area confidences outside [0, 1] (lane-segment task).
    te_attribute : int
        Traffic-element attribute codes outside 0..12.
    """

    lane_confidence: int = 0
    te_confidence: int = 0
    inverted_boxes: int = 0
    topology: int = 0
    frames: int = 0
    area_confidence: int = 0
    te_attribute: int = 0

    def __add__(self, other: "RangeCounts") -> "RangeCounts":
        return RangeCounts(*(a + b for a, b in zip(dataclasses.astuple(self), dataclasses.astuple(other))))

    @property
    def total(self) -> int:
        return (self.lane_confidence + self.te_confidence + self.inverted_boxes + self.topology + self.area_confidence
                + self.te_attribute)

    def describe(self) -> str:
        parts = []
        if self.lane_confidence:
            parts.append(f"{self.lane_confidence} lane confidence(s) outside [0, 1]")
        if self.area_confidence:
            parts.append(f"{self.area_confidence} area confidence(s) outside [0, 1]")
        if self.te_confidence:
            parts.append(f"{self.te_confidence} traffic-element confidence(s) outside [0, 1]")
        if self.inverted_boxes:
            parts.append(f"{self.inverted_boxes} inverted traffic-element box(es) (x2 < x1 or y2 < y1)")
        if self.topology:
            parts.append(f"{self.topology} topology value(s) outside [0, 1]")
        if self.te_attribute:
            parts.append(f"{self.te_attribute} traffic-element attribute(s) outside 0..{NUM_ATTRIBUTES - 1} (they match "
                         "no attribute class in DET_t; TOP_lt matches them)")
        return ", ".join(parts)


#: Unsigned view and bit pattern of 1.0 for each IEEE float width: a float is in [+0, 1] exactly when its
#: bits, read as an unsigned integer, are at most those of 1.0 (a sign bit, NaN, inf or more than 1 is above).
_UNIT_BITS = {2: (np.uint16, 0x3C00), 4: (np.uint32, 0x3F800000), 8: (np.uint64, 0x3FF0000000000000)}


def _outside_unit(values: Optional[np.ndarray]) -> int:
    if values is None or np.size(values) == 0:
        return 0
    v = np.asarray(values)
    bits = _UNIT_BITS.get(v.dtype.itemsize) if v.dtype.kind == "f" and v.dtype.isnative else None
    if bits is not None and int(v.view(bits[0]).max()) <= bits[1]:
        return 0  # the usual case, without float comparisons (slow in float16)
    return int(np.count_nonzero((v < 0.0) | (v > 1.0)))


def _topology_values(mat: object) -> np.ndarray:
    return mat.values if isinstance(mat, Edges) else np.asarray(mat)


#: The range rule of each registered task's frame class (:func:`~olv2bench.frames.tasks.register_frame_spec`
#: files it); a frame of no class here is checked by :func:`lane_out_of_range`.
RANGE_RULES: Dict[type, Callable[[Any], RangeCounts]] = {}


def count_out_of_range(frame: Any) -> RangeCounts:
    """The out-of-range values of one frame (see the module docstring), by its task's rule
    (:attr:`~olv2bench.frames.tasks.FrameSpec.out_of_range`, filed in :data:`RANGE_RULES`).
    """
    for cls in type(frame).__mro__:
        rule = RANGE_RULES.get(cls)
        if rule is not None:
            return rule(frame)
    return lane_out_of_range(frame)


def no_range_rule(frame: Any) -> RangeCounts:
    """The range rule of a task that has none: no value is out of range."""
    return RangeCounts()


def lane_out_of_range(frame: Any) -> RangeCounts:
    """The out-of-range values of a frame of the built-in tasks.

    ``frame`` is a :class:`~olv2bench.frames.frame.Frame` or a lane-segment
    frame (:class:`~olv2bench.frames.lanesegment.LaneSegmentFrame`, which
    has areas); both hold their topology as ``ll`` / ``lt``.
    """
    boxes = frame.elements.boxes
    inverted = int(np.count_nonzero((boxes[:, 1, 0] < boxes[:, 0, 0]) | (boxes[:, 1, 1] < boxes[:, 0, 1]))) if len(
        boxes) else 0
    predictions = frame.lane_conf is not None
    lane_c = _outside_unit(frame.lane_conf) if predictions else 0
    te_c = _outside_unit(frame.elements.conf) if predictions else 0
    topo = (_outside_unit(_topology_values(frame.ll)) + _outside_unit(_topology_values(frame.lt))) if predictions else 0
    area_c = _outside_unit(getattr(frame, "area_conf", None)) if predictions else 0
    attrs = frame.elements.attr
    attr = int(np.count_nonzero((attrs < 0) | (attrs >= NUM_ATTRIBUTES))) if len(attrs) else 0
    any_ = 1 if (inverted or lane_c or te_c or topo or area_c or attr) else 0
    return RangeCounts(lane_c, te_c, inverted, topo, any_, area_c, attr)


def warn_out_of_range(frames: Iterable[Any], what: str, source: Optional[str] = None) -> RangeCounts:
    """Count out-of-range values over ``frames`` and warn once if there are any.

    Parameters
    ----------
    frames : iterable of Frame
    what : str
        "predictions" or "ground truth", for the message.
    source : str, optional
        The file, for the message.

    Returns
    -------
    RangeCounts
        The totals (all zero when nothing is out of range).
    """
    total = RangeCounts()
    for fr in frames:
        c = count_out_of_range(fr)
        if c.frames:
            total = total + c
    if total.total:
        where = f"{source}: " if source else ""
        warnings.warn(
            f"{where}{what}: {total.describe()} in {total.frames} frame(s); scored as the official kit scores them",
            OLV2BenchWarning,
            stacklevel=3,
        )
    return total


def count_raw_lanes(frame: Any) -> int:
    """GT lanes of ``frame`` that still have the dataset's raw :data:`~olv2bench.constants.RAW_LANE_POINTS` points.

    The rule: a ground-truth lane of exactly 201 points where the official
    preprocessing would have changed it. That is a centerline of a val or
    test frame (the collection keeps every 20th point: 11; a train frame
    keeps all 201, so 201 points there are what the kit scores), and a lane
    segment's centerline in any split (the lane-segment collection resamples
    every line to 10 points). Exactly 201 is the count of every centerline in
    the info files, so this catches an annotation read straight from them
    and nothing else: a ground truth with other point counts was made so
    on purpose, and the kit scores it as given.
    """
    if isinstance(frame, Frame):
        if frame.token[0] not in GT_SUBSAMPLED_SPLITS:
            return 0
        lengths = np.diff(frame.lanes.offsets)
    else:
        lengths = frame.centerline.lengths
    return int(np.count_nonzero(lengths == RAW_LANE_POINTS)) if len(lengths) else 0


def raw_lanes_warning(lanes: int, frames: int, lanesegment: bool) -> str:
    """The warning about :func:`count_raw_lanes`'s lanes: the count and the fix."""
    if lanesegment:
        fix = ("the official lane-segment preprocessing resamples every line to 10 points first; "
               "olv2bench.open_ground_truth reads the JSON tree that way")
    else:
        fix = (f"the official preprocessing keeps every {GT_POINT_INTERVAL}th point on "
               f"{' and '.join(GT_SUBSAMPLED_SPLITS)} ({(RAW_LANE_POINTS - 1) // GT_POINT_INTERVAL + 1} points) first; "
               f"olv2bench.open_ground_truth reads the JSON tree that way, or pass point_interval={GT_POINT_INTERVAL}")
    return (f"ground truth: {lanes} lane(s) in {frames} frame(s) have {RAW_LANE_POINTS} points, as in the dataset's "
            f"info files, so the numbers are not the kit's on the official collection: {fix}")

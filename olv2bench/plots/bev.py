"""Bird's-eye-view pictures of one frame: predictions against the ground truth.

What a picture shows is computed here (:func:`frame_view`, no matplotlib);
:func:`draw_frame` only draws it. Each prediction is marked a true positive or
a false positive by the same matching the metrics use, at one of the lane
thresholds; GT lanes that no prediction matched are marked missed. Lane-lane
edges are compared through those matches: a predicted edge (confidence
strictly above the edge threshold) between two matched lanes is *correct*
when the GT has the edge between their matches, *spurious* otherwise; a GT
edge that no correct predicted edge covers is *missed*.

Lane segments are drawn the same way by their centerlines (marks, arrows,
edges, labels), each with its two lanelines as thin lines of its colour; areas
are drawn as polygons where closed (last point equal to the first) and as
polylines where open, GT areas light green, predicted ones dash-dotted, blue
where they are true positives at the area threshold of the same rank as the
lane threshold (0.5, 1 or 1.5 m) and red where not. Areas are classified as
DET_a classifies them (:func:`~olv2bench.metrics.lanesegment_eval.scored_areas`):
one of a category it does not score is neither a true nor a false positive
nor a GT area to find, and is drawn grey ("not scored"), GT and predicted alike.

Only what lies in the drawing box :data:`BEV_DRAW_BOX_M` (the evaluated range
widened by :data:`~olv2bench.constants.BEV_DRAW_MARGIN_M`, beyond the axes'
limits) reaches matplotlib: lines are cut at it (:func:`clip_polyline`),
closed areas clipped to it as polygons (:func:`clip_polygon`), and marks
anchored outside it left out. Geometry inside the box is drawn as it is; a
lane of points 1e38 m away would otherwise keep matplotlib's dash generator
busy for ever.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from typing import Any, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..config import EvalConfig
from ..constants import AREA_THRESHOLDS_M, BEV_DRAW_MARGIN_M
from ..errors import InputError, one_line
from ..frames.frame import Frame
from ..frames.lanesegment import LaneSegmentFrame
from ..frames.polylines import Polylines
from ..io._atomic import AtomicFile
from ..metrics.evidence import FrameEvidence, frames_evidence
from ..metrics.lanesegment_eval import LaneSegmentEvidence, lanesegment_evidence, scored_areas

__all__ = ["FrameView", "SegmentLayers", "frame_view", "draw_frame", "save_frame_png", "BEV_RANGE_M", "require_matplotlib",
           "picture_name", "picture_names", "BEV_DRAW_BOX_M", "inside_box", "clip_polyline", "clip_polygon"]

#: The evaluated bird's-eye-view range, ``(x_min, x_max, y_min, y_max)`` in metres.
BEV_RANGE_M = (-50.0, 50.0, -25.0, 25.0)
#: The axes' limits are ``BEV_RANGE_M`` widened by this, in metres.
_AXES_PAD_M = 2.0
#: The drawing box, ``(x_min, x_max, y_min, y_max)`` in metres: ``BEV_RANGE_M`` widened by
#: ``BEV_DRAW_MARGIN_M`` on every side. Geometry is cut at it before it reaches matplotlib.
BEV_DRAW_BOX_M = (BEV_RANGE_M[0] - BEV_DRAW_MARGIN_M, BEV_RANGE_M[1] + BEV_DRAW_MARGIN_M,
                  BEV_RANGE_M[2] - BEV_DRAW_MARGIN_M, BEV_RANGE_M[3] + BEV_DRAW_MARGIN_M)
#: Front-camera image size ``(width, height)`` in pixels, the frame of traffic-element boxes.
FRONT_IMAGE_PX = (2048, 1550)
#: How far beyond the front image traffic-element boxes and their labels are drawn, in pixels: a box is
#: cut there (its edges beyond are off the picture), and one wholly beyond, or a label anchored beyond,
#: is left out (text at 1e9 pixels overflows the font rasteriser).
_FRONT_DRAW_MARGIN_PX = 100.0
#: The front drawing frame, ``(u_min, u_max, v_min, v_max)`` in pixels: the image widened by that margin.
_FRONT_DRAW_BOX_PX = (-_FRONT_DRAW_MARGIN_PX, FRONT_IMAGE_PX[0] + _FRONT_DRAW_MARGIN_PX,
                      -_FRONT_DRAW_MARGIN_PX, FRONT_IMAGE_PX[1] + _FRONT_DRAW_MARGIN_PX)

GT_COLOUR = "#2ca02c"
MISSED_COLOUR = "#9467bd"
TP_COLOUR = "#1f77b4"
FP_COLOUR = "#d62728"
#: Areas of a category DET_a does not score (GT and predicted).
UNSCORED_COLOUR = "#8c8c8c"
EDGE_COLOURS = {"correct": "#111111", "missed": "#ff7f0e", "spurious": "#e377c2"}


@dataclasses.dataclass(frozen=True)
class FrameView:
    """Everything one picture shows.

    Attributes
    ----------
    token : tuple of str
    threshold_m : float
        The lane threshold the marks refer to.
    gt_lanes, pred_lanes : tuple of numpy.ndarray, each of shape (n, 3)
    pred_conf : numpy.ndarray of float64, shape (P,)
    pred_tp : numpy.ndarray of bool, shape (P,)
    pred_match : numpy.ndarray of int64, shape (P,)
        Matched GT lane where ``pred_tp``.
    gt_missed : numpy.ndarray of bool, shape (G,)
    edges : tuple of (str, str, int, int)
        ``(status, side, i, j)``: ``status`` is ``"correct"``, ``"missed"`` or
        ``"spurious"``; ``side`` says whose lanes ``i -> j`` index (``"gt"`` or
        ``"pred"``).
    gt_boxes, pred_boxes : numpy.ndarray, shape (T, 2, 2)
    gt_te_attr, pred_te_attr : numpy.ndarray of int64
    pred_te_tp : numpy.ndarray of bool
    gt_lcte, pred_lcte : tuple of (int, int)
        Lane-element associations ``(lane, element)`` (predictions: above the
        edge threshold).
    top_ll, top_lt : float or None
        The frame's own per-vertex TOP means (None where it has no vertex).
    protocol : str
    segments : SegmentLayers or None
        Lane segments: their lanelines and the areas (``gt_lanes`` and
        ``pred_lanes`` are then the segments' centerlines); None for a
        centerline view.
    """

    token: Tuple[str, ...]
    threshold_m: float
    gt_lanes: Tuple[np.ndarray, ...]
    pred_lanes: Tuple[np.ndarray, ...]
    pred_conf: np.ndarray
    pred_tp: np.ndarray
    pred_match: np.ndarray
    gt_missed: np.ndarray
    edges: Tuple[Tuple[str, str, int, int], ...]
    gt_boxes: np.ndarray
    pred_boxes: np.ndarray
    gt_te_attr: np.ndarray
    pred_te_attr: np.ndarray
    pred_te_tp: np.ndarray
    gt_lcte: Tuple[Tuple[int, int], ...]
    pred_lcte: Tuple[Tuple[int, int], ...]
    top_ll: Optional[float]
    top_lt: Optional[float]
    protocol: str
    segments: Optional["SegmentLayers"] = None

    @property
    def counts(self) -> Tuple[int, int, int]:
        """``(true positives, false positives, missed GT)`` at the threshold."""
        tp = int(self.pred_tp.sum())
        return tp, len(self.pred_tp) - tp, int(self.gt_missed.sum())


@dataclasses.dataclass(frozen=True)
class SegmentLayers:
    """What a lane-segment picture draws besides the centerlines.

    Attributes
    ----------
    gt_lanelines, pred_lanelines : tuple of numpy.ndarray, each of shape (n, 3)
        The left and right laneline of every segment, in that order
        (``2 * G`` and ``2 * P`` lines).
    gt_areas, pred_areas : tuple of numpy.ndarray, each of shape (n, 3)
    gt_area_scored, pred_area_scored : numpy.ndarray of bool, shapes (GA,) and (PA,)
        Whether each area is of a category DET_a scores.
    pred_area_tp : numpy.ndarray of bool, shape (PA,)
        True positives at ``area_threshold_m`` (of scored areas only: the
        metric never counts another one as a true or a false positive).
    area_threshold_m : float
        The area threshold the marks refer to.
    """

    gt_lanelines: Tuple[np.ndarray, ...]
    pred_lanelines: Tuple[np.ndarray, ...]
    gt_areas: Tuple[np.ndarray, ...]
    pred_areas: Tuple[np.ndarray, ...]
    gt_area_scored: np.ndarray
    pred_area_scored: np.ndarray
    pred_area_tp: np.ndarray
    area_threshold_m: float

    @property
    def area_counts(self) -> Tuple[int, int]:
        """``(true positives, false positives)`` of the scored predicted areas at ``area_threshold_m``."""
        tp = int(self.pred_area_tp.sum())  # of scored areas only
        return tp, int(self.pred_area_scored.sum()) - tp

    @property
    def unscored_counts(self) -> Tuple[int, int]:
        """``(GT, predicted)`` areas of categories DET_a does not score."""
        return int((~self.gt_area_scored).sum()), int((~self.pred_area_scored).sum())


def frame_view(gt: Union[Frame, LaneSegmentFrame], pred: Union[Frame, LaneSegmentFrame], config: EvalConfig,
               threshold_m: float = 1.0, evidence: Optional[Union[FrameEvidence, LaneSegmentEvidence]] = None
               ) -> FrameView:
    """What the picture of one frame shows, from the metrics' own matching.

    Parameters
    ----------
    gt, pred : Frame or LaneSegmentFrame
        Validated frames of the same token and task.
    config : EvalConfig
        Its protocol gives the frame's TOP numbers; its lane thresholds must
        include ``threshold_m``.
    threshold_m : float
        One of ``config.lane_thresholds_m``.
    evidence : FrameEvidence or LaneSegmentEvidence, optional
        The frame's evidence under ``config`` when already computed.
    """
    if threshold_m not in config.lane_thresholds_m:
        raise ValueError(f"threshold_m must be one of the lane thresholds {list(config.lane_thresholds_m)}, "
                         f"got {threshold_m!r}")
    k = config.lane_thresholds_m.index(threshold_m)
    proto = config.protocol
    t = _task_view(gt, pred, config, k, evidence)
    tp, match, ev = t.tp, t.match, t.evidence
    missed = np.ones(gt.num_lanes, dtype=bool)
    missed[match[tp]] = False

    cut = config.edge_confidence_threshold
    gt_ll = np.asarray(t.gt_ll) > 0
    with np.errstate(invalid="ignore"):
        pred_ll = np.asarray(t.pred_ll, dtype=np.float64) > cut
    edges: List[Tuple[str, str, int, int]] = []
    covered = np.zeros_like(gt_ll)
    for i, j in zip(*np.nonzero(pred_ll)):
        i, j = int(i), int(j)
        if tp[i] and tp[j] and gt_ll[match[i], match[j]]:
            covered[match[i], match[j]] = True
            edges.append(("correct", "pred", i, j))
        else:
            edges.append(("spurious", "pred", i, j))
    for a, b in zip(*np.nonzero(gt_ll & ~covered)):
        edges.append(("missed", "gt", int(a), int(b)))

    gt_lt = np.asarray(t.gt_lt) > 0
    with np.errstate(invalid="ignore"):
        pred_lt = np.asarray(t.pred_lt, dtype=np.float64) > cut
    ll, lt = ev.top[proto]
    return FrameView(
        token=tuple(gt.token),
        threshold_m=float(threshold_m),
        gt_lanes=t.gt_lanes,
        pred_lanes=t.pred_lanes,
        pred_conf=np.asarray(pred.lane_conf if pred.lane_conf is not None else np.zeros(0), dtype=np.float64),
        pred_tp=tp,
        pred_match=match,
        gt_missed=missed,
        edges=tuple(edges),
        gt_boxes=np.asarray(gt.elements.boxes, dtype=np.float64),
        pred_boxes=np.asarray(pred.elements.boxes, dtype=np.float64),
        gt_te_attr=np.asarray(gt.elements.attr),
        pred_te_attr=np.asarray(pred.elements.attr),
        pred_te_tp=np.asarray(ev.te_tp, dtype=bool),
        gt_lcte=tuple((int(a), int(b)) for a, b in zip(*np.nonzero(gt_lt))),
        pred_lcte=tuple((int(a), int(b)) for a, b in zip(*np.nonzero(pred_lt))),
        top_ll=(ll[0] / ll[1]) if ll[1] else None,
        top_lt=(lt[0] / lt[1]) if lt[1] else None,
        protocol=proto.value,
        segments=t.segments,
    )


@dataclasses.dataclass(frozen=True)
class _TaskView:
    """What :func:`frame_view` takes from a frame pair of either task: matches, graphs, lines to draw.
    """

    evidence: Any
    tp: np.ndarray
    match: np.ndarray
    gt_ll: np.ndarray
    pred_ll: np.ndarray
    gt_lt: np.ndarray
    pred_lt: np.ndarray
    gt_lanes: Tuple[np.ndarray, ...]
    pred_lanes: Tuple[np.ndarray, ...]
    segments: Optional[SegmentLayers] = None


def _task_view(gt: Union[Frame, LaneSegmentFrame], pred: Union[Frame, LaneSegmentFrame], config: EvalConfig, k: int,
               evidence: Optional[Union[FrameEvidence, LaneSegmentEvidence]]) -> _TaskView:
    proto = config.protocol
    if isinstance(gt, LaneSegmentFrame) and isinstance(pred, LaneSegmentFrame):
        if len(config.lane_thresholds_m) != len(AREA_THRESHOLDS_M):
            raise ValueError(f"lane-segment pictures pair each lane threshold with the area threshold of the same "
                             f"rank: config.lane_thresholds_m needs {len(AREA_THRESHOLDS_M)} thresholds, got "
                             f"{len(config.lane_thresholds_m)}")
        ls = evidence if isinstance(evidence, LaneSegmentEvidence) else lanesegment_evidence(
            [(gt, pred)], config, [proto])[0]
        return _TaskView(ls, np.asarray(ls.lane_tp[proto][k], dtype=bool),
                         np.asarray(ls.lane_match[proto][k], dtype=np.int64), gt.topology_ll, pred.topology_ll,
                         gt.topology_lt, pred.topology_lt, _lines(gt.centerline), _lines(pred.centerline),
                         _segment_layers(gt, pred, np.asarray(ls.area_tp[proto][k], dtype=bool),
                                         float(AREA_THRESHOLDS_M[k])))
    if isinstance(gt, Frame) and isinstance(pred, Frame):
        ev = evidence if isinstance(evidence, FrameEvidence) else frames_evidence([(gt, pred)], config, [proto])[0]
        lanes = lambda f: tuple(np.asarray(p, dtype=np.float64) for p in f.lane_points)  # noqa: E731
        return _TaskView(ev, np.asarray(ev.lane_tp[k], dtype=bool), np.asarray(ev.lane_match[k], dtype=np.int64),
                         gt.topology_ll, pred.topology_ll, gt.topology_lt, pred.topology_lt,
                         lanes(gt), lanes(pred))
    raise ValueError("the ground truth and the predictions are frames of different tasks")


def _segment_layers(gt: LaneSegmentFrame, pred: LaneSegmentFrame, area_tp: np.ndarray,
                    area_threshold_m: float) -> SegmentLayers:
    """The lanelines and areas of a frame pair, each area classified as DET_a classifies it."""
    gt_scored, pred_scored = scored_areas(gt.area_category), scored_areas(pred.area_category)
    return SegmentLayers(_lanelines(gt), _lanelines(pred), _lines(gt.area), _lines(pred.area), gt_scored,
                         pred_scored, area_tp & pred_scored, area_threshold_m)


def _lines(lines: Polylines) -> Tuple[np.ndarray, ...]:
    """Every line of ``lines`` as its own float64 array (n, 3)."""
    xyz = np.asarray(lines.xyz, dtype=np.float64)
    return tuple(xyz[lines.offsets[i]:lines.offsets[i + 1]] for i in range(lines.count))


def _lanelines(frame: LaneSegmentFrame) -> Tuple[np.ndarray, ...]:
    """The left and right laneline of every segment, in that order."""
    left, right = _lines(frame.left), _lines(frame.right)
    return tuple(line for pair in zip(left, right) for line in pair)


def require_matplotlib():
    """Import matplotlib with the non-interactive Agg backend, or explain how to get it."""
    try:
        import matplotlib

        matplotlib.use("Agg", force=True)
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError("pictures need matplotlib (olv2bench's [plot] extra: pip install matplotlib)") from None
    return plt


Box = Tuple[float, float, float, float]
#: The four sides of a box ``(x_min, x_max, y_min, y_max)``: ``(axis, index of the bound in the box, lower)``
#: for the half-planes ``xy[:, axis] >= bound`` (lower) and ``xy[:, axis] <= bound``.
_SIDES = ((0, 0, True), (0, 1, False), (1, 2, True), (1, 3, False))


def inside_box(xy: np.ndarray, box: Box = BEV_DRAW_BOX_M) -> np.ndarray:
    """Which points are finite and in ``box`` (its sides included).

    Parameters
    ----------
    xy : numpy.ndarray, shape (n, k) with k >= 2
        Points; columns 0 and 1 are x and y, any further ones are ignored.
    box : tuple of float
        ``(x_min, x_max, y_min, y_max)``.

    Returns
    -------
    numpy.ndarray of bool, shape (n,)
    """
    xy = np.asarray(xy, dtype=np.float64)
    x0, x1, y0, y1 = box
    return (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)  # False for NaN


def _in_side(xy: np.ndarray, axis: int, bound: float, lower: bool) -> np.ndarray:
    """Which points (m, 2) are in the half-plane of one side of a box (False for NaN)."""
    return xy[:, axis] >= bound if lower else xy[:, axis] <= bound


def _crossing(inner: np.ndarray, outer: np.ndarray, axis: int, bound: float) -> np.ndarray:
    """Where the segments ``inner -> outer`` (each (m, 2)) cross the line ``xy[:, axis] == bound``.

    Measured from the inner end, so a far outer end costs no precision near the box; computed on halved
    coordinates (exact scaling), so differences of coordinates near the float64 limit do not overflow.
    Rows whose ends are on the same side give meaningless values, to be discarded by the caller.
    """
    with np.errstate(all="ignore"):
        hi, ho = 0.5 * inner, 0.5 * outer
        dh = ho - hi
        s = (0.5 * bound - hi[:, axis]) / dh[:, axis]
        out = 2.0 * (hi + s[:, None] * dh)
    out[:, axis] = bound
    return out


def _clamp(xy: np.ndarray, box: Box) -> np.ndarray:
    """``xy`` (m, 2) moved into ``box`` coordinate by coordinate (a no-op on points inside it): crossing
    points computed far from the box may be off it by rounding."""
    x0, x1, y0, y1 = box
    return np.stack([np.clip(xy[:, 0], x0, x1), np.clip(xy[:, 1], y0, y1)], axis=1)


def _front_rect(box: np.ndarray) -> Optional[Tuple[float, float, float, float]]:
    """A traffic-element box ``((u0, v0), (u1, v1))`` cut to the front drawing frame, or None where none of it is in.

    Returns
    -------
    (u0, v0, u1, v1) or None
        The corners, each coordinate moved into the frame (the exact cut of an axis-aligned box); a box
        inside the frame comes back as it is.
    """
    corners = np.asarray(box, dtype=np.float64).reshape(2, 2)
    if not np.isfinite(corners).all():
        return None
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    u_min, u_max, v_min, v_max = _FRONT_DRAW_BOX_PX
    if hi[0] < u_min or lo[0] > u_max or hi[1] < v_min or lo[1] > v_max:
        return None
    (u0, v0), (u1, v1) = _clamp(corners, _FRONT_DRAW_BOX_PX).tolist()
    return u0, v0, u1, v1


def _in_front(u: float, v: float) -> bool:
    """Whether a label anchor lies in the front drawing frame."""
    return bool(inside_box(np.array([[u, v]]), _FRONT_DRAW_BOX_PX)[0])


def clip_polyline(xyz: np.ndarray, box: Box = BEV_DRAW_BOX_M) -> np.ndarray:
    """The parts of a polyline inside ``box``, each segment clipped to it, the parts separated by NaN rows.

    Every segment is clipped to the box on its own (against the four sides in turn, each crossing point
    measured from the segment's end inside that side); consecutive clipped segments that share an
    original point are joined, others are separated by a row of NaN, where matplotlib breaks the line.
    Points inside the box are kept exactly (so is the whole line when it lies inside: the same values
    reach matplotlib); a clipped piece lies on its original segment and keeps its direction. Points with
    a non-finite coordinate are dropped with both their segments.

    Parameters
    ----------
    xyz : numpy.ndarray, shape (n, k) with k >= 2
        The polyline's points; columns 0 and 1 are x and y, any further ones are ignored.
    box : tuple of float
        ``(x_min, x_max, y_min, y_max)``.

    Returns
    -------
    numpy.ndarray of float64, shape (m, 2)
        x and y of the clipped pieces, NaN rows between them; ``xyz[:, :2]`` itself when every point is
        inside the box, and no rows when nothing is.
    """
    xy = np.asarray(xyz, dtype=np.float64)[:, :2]
    if inside_box(xy, box).all():
        return xy
    if len(xy) < 2:
        return xy[:0]
    p, q = xy[:-1].copy(), xy[1:].copy()
    keep = np.isfinite(p).all(axis=1) & np.isfinite(q).all(axis=1)
    moved_p, moved_q = np.zeros_like(keep), np.zeros_like(keep)
    for axis, k, lower in _SIDES:
        bound = box[k]
        p_in, q_in = _in_side(p, axis, bound, lower), _in_side(q, axis, bound, lower)
        keep &= p_in | q_in
        move_p, move_q = keep & ~p_in, keep & ~q_in
        p = np.where(move_p[:, None], _crossing(q, p, axis, bound), p)
        q = np.where(move_q[:, None], _crossing(p, q, axis, bound), q)
        moved_p |= move_p
        moved_q |= move_q
    p, q = _clamp(p, box), _clamp(q, box)
    joined = np.zeros_like(keep)  # segment i continues segment i - 1 through their shared original point
    joined[1:] = keep[:-1] & keep[1:] & ~moved_q[:-1] & ~moved_p[1:]
    starts = keep & ~joined
    rows = np.stack([np.full_like(p, np.nan), p, q], axis=1)  # (n - 1, 3, 2): break, start, end
    mask = np.stack([starts & (np.cumsum(starts) > 1), starts, keep], axis=1)
    return rows[mask]


def clip_polygon(xyz: np.ndarray, box: Box = BEV_DRAW_BOX_M) -> np.ndarray:
    """A polygon clipped to ``box`` (Sutherland-Hodgman, against the four sides in turn), so that a fill
    stays a fill.

    The ring is taken closed (a last point equal to the first is dropped before clipping, and the result
    ends with its first point again). Points inside the box are kept exactly (so is the whole ring when
    it lies inside: the same values reach matplotlib); the clipped ring may run along the box's sides,
    beyond the axes' limits. Points with a non-finite coordinate are dropped.

    Parameters
    ----------
    xyz : numpy.ndarray, shape (n, k) with k >= 2
        The ring's points; columns 0 and 1 are x and y, any further ones are ignored.
    box : tuple of float
        ``(x_min, x_max, y_min, y_max)``.

    Returns
    -------
    numpy.ndarray of float64, shape (m, 2)
        x and y of the clipped ring, last point equal to the first; ``xyz[:, :2]`` itself when every
        point is inside the box, and no rows when fewer than three points remain.
    """
    xy = np.asarray(xyz, dtype=np.float64)[:, :2]
    if inside_box(xy, box).all():
        return xy
    ring = xy[np.isfinite(xy).all(axis=1)]
    if len(ring) > 1 and np.array_equal(ring[0], ring[-1]):
        ring = ring[:-1]
    for axis, k, lower in _SIDES:
        if not len(ring):
            break
        bound = box[k]
        nxt = np.roll(ring, -1, axis=0)
        here_in, next_in = _in_side(ring, axis, bound, lower), _in_side(nxt, axis, bound, lower)
        inner = np.where(here_in[:, None], ring, nxt)
        outer = np.where(here_in[:, None], nxt, ring)
        rows = np.stack([_crossing(inner, outer, axis, bound), nxt], axis=1)  # (m, 2, 2): crossing, next point
        ring = rows[np.stack([here_in != next_in, next_in], axis=1)]
    if len(ring) < 3:
        return xy[:0]
    ring = _clamp(ring, box)
    return np.concatenate([ring, ring[:1]])


def _bev(xyz: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Plot coordinates: x forward drawn up, y left drawn left (the axis is inverted)."""
    return xyz[:, 1], xyz[:, 0]


def _along(xyz: np.ndarray, fraction: float) -> np.ndarray:
    """The lane's point nearest ``fraction`` of the way along its points."""
    return xyz[int(round(fraction * (len(xyz) - 1)))]


def _draw_lane(ax, xyz: np.ndarray, colour: str, *, width: float, style: str = "-", alpha: float = 1.0,
               zorder: int = 2) -> None:
    """A lane, cut at the drawing box, with an arrowhead on its last segment where its last point is in
    the box (else it would be off the picture); the arrow starts where that segment enters the box."""
    shown = clip_polyline(xyz)
    if len(shown):
        h, v = _bev(shown)
        ax.plot(h, v, style, color=colour, lw=width, alpha=alpha, zorder=zorder, solid_capstyle="round")
    if len(xyz) >= 2 and inside_box(xyz[-1:])[0]:  # direction: an arrowhead on the last segment
        last = clip_polyline(xyz[-2:])  # empty where the previous point is not finite
        if len(last) == 2:
            h, v = _bev(last)
            ax.annotate("", xy=(h[-1], v[-1]), xytext=(h[-2], v[-2]), zorder=zorder,
                        arrowprops=dict(arrowstyle="-|>", color=colour, lw=width * 0.8, alpha=alpha,
                                        shrinkA=0, shrinkB=0, mutation_scale=8 + 2 * width))


def _draw_area(ax, xyz: np.ndarray, colour: str, polygon: Any, *, gt: bool) -> None:
    """An area: a polygon where its ring is closed, else a polyline; GT light and wide, predictions dash-dotted.

    Polygons are clipped to the drawing box, polylines cut at it; nothing is drawn of an area outside it.
    """
    if len(xyz) >= 3 and np.array_equal(xyz[0], xyz[-1]):
        ring = clip_polygon(xyz)
        if len(ring):
            h, v = _bev(ring)
            ax.add_patch(polygon(np.stack([h, v], axis=1), closed=True, fill=gt, fc=colour,
                                 alpha=0.15 if gt else 1.0, ec=colour, lw=2.5 if gt else 1.0, ls="-" if gt else "-.",
                                 zorder=1 if gt else 3))
    else:
        shown = clip_polyline(xyz)
        if len(shown):
            h, v = _bev(shown)
            ax.plot(h, v, "-" if gt else "-.", color=colour, lw=3.0 if gt else 1.0, alpha=0.35 if gt else 1.0,
                    zorder=1 if gt else 3)


def _area_title(view: FrameView) -> str:
    """The title's area counts (lane-segment views only; of the scored categories)."""
    if view.segments is None:
        return ""
    tp, fp = view.segments.area_counts
    unscored = sum(view.segments.unscored_counts)
    return (f"   areas TP {tp}  FP {fp} at {view.segments.area_threshold_m:g} m"
            + (f" ({unscored} not scored)" if unscored else ""))


def _fmt(value: Optional[float]) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.3f}"


def draw_frame(view: FrameView, title_extra: str = ""):
    """A matplotlib figure of one :class:`FrameView`: BEV on the left, front-view boxes on the right.

    Only the drawing box :data:`BEV_DRAW_BOX_M` of the BEV is drawn: lanes, lanelines and open areas are
    cut at it, closed areas clipped to it; arrowheads of lanes whose last point is outside it, edge arrows
    with an end outside it, joining points and lane labels outside it are left out (they would be off the
    picture). Traffic-element boxes are cut at the front image widened by ``_FRONT_DRAW_MARGIN_PX``; a box
    wholly beyond it, and a label anchored beyond it, are left out. A frame whose geometry lies inside the
    box is drawn exactly as it is.

    Parameters
    ----------
    view : FrameView
    title_extra : str
        Appended to the title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    plt = require_matplotlib()
    with plt.rc_context({"text.usetex": False, "text.parse_math": False, "svg.hashsalt": "olv2bench"}):
        fig = plt.figure(figsize=(12.0, 8.0), dpi=100)
        bev = fig.add_axes([0.05, 0.08, 0.5, 0.82])
        front = fig.add_axes([0.6, 0.45, 0.38, 0.4])
        _draw_bev(bev, view)
        _draw_front(front, view)
        handles = _legend_handles(view)
        fig.legend(handles=handles, loc="lower right", bbox_to_anchor=(0.98, 0.06), fontsize=8, frameon=False)
        tp, fp, fn = view.counts
        what = "lanes" if view.segments is None else "segments"
        fig.suptitle(
            f"{one_line('/'.join(view.token))}   {what} TP {tp}  FP {fp}  missed {fn} at {view.threshold_m:g} m   "
            f"TOP_ll {_fmt(view.top_ll)}  TOP_lt {_fmt(view.top_lt)} ({view.protocol}){_area_title(view)}"
            f"{title_extra}",
            fontsize=10,
        )
    return fig


def _draw_bev(bev, view: FrameView) -> None:
    """The BEV half of :func:`draw_frame`: lanes (segments, lanelines, areas), edges, joins, labels, the axes."""
    from matplotlib.patches import Polygon, Rectangle

    x0, x1, y0, y1 = BEV_RANGE_M
    bev.add_patch(Rectangle((y0, x0), y1 - y0, x1 - x0, fill=False, ls=":", lw=0.8, ec="#888888", zorder=0))
    for i, xyz in enumerate(view.gt_lanes):
        if view.gt_missed[i]:
            _draw_lane(bev, xyz, MISSED_COLOUR, width=2.2, style="--", zorder=2)
        else:
            _draw_lane(bev, xyz, GT_COLOUR, width=4.0, alpha=0.45, zorder=1)
    for i, xyz in enumerate(view.pred_lanes):
        _draw_lane(bev, xyz, TP_COLOUR if view.pred_tp[i] else FP_COLOUR, width=1.4, zorder=3)
    seg = view.segments
    if seg is not None:
        for i, xyz in enumerate(seg.gt_lanelines):
            h, v = _bev(clip_polyline(xyz))
            if len(h):
                bev.plot(h, v, "-", color=MISSED_COLOUR if view.gt_missed[i // 2] else GT_COLOUR, lw=0.8,
                         alpha=0.6, zorder=1)
        for i, xyz in enumerate(seg.pred_lanelines):
            h, v = _bev(clip_polyline(xyz))
            if len(h):
                bev.plot(h, v, "-", color=TP_COLOUR if view.pred_tp[i // 2] else FP_COLOUR, lw=0.6, alpha=0.7,
                         zorder=3)
        for i, xyz in enumerate(seg.gt_areas):
            _draw_area(bev, xyz, GT_COLOUR if seg.gt_area_scored[i] else UNSCORED_COLOUR, Polygon, gt=True)
        for i, xyz in enumerate(seg.pred_areas):
            colour = (UNSCORED_COLOUR if not seg.pred_area_scored[i] else
                      TP_COLOUR if seg.pred_area_tp[i] else FP_COLOUR)
            _draw_area(bev, xyz, colour, Polygon, gt=False)
    joins_gt: List[np.ndarray] = []
    joins_pred: List[np.ndarray] = []
    for status, side, i, j in view.edges:
        lanes = view.gt_lanes if side == "gt" else view.pred_lanes
        a, b = lanes[i], lanes[j]
        with np.errstate(over="ignore", invalid="ignore"):  # a point off the box is not drawn
            (joins_gt if side == "gt" else joins_pred).append(0.5 * (a[-1] + b[0]))
        ends = np.stack([_along(a, 0.8), _along(b, 0.2)])
        if not inside_box(ends).all():
            continue
        ha, va = _bev(ends)
        style = {"correct": "-", "missed": "--", "spurious": ":"}[status]
        bev.annotate("", xy=(ha[1], va[1]), xytext=(ha[0], va[0]), zorder=4,
                     arrowprops=dict(arrowstyle="->", color=EDGE_COLOURS[status], lw=1.0, ls=style,
                                     connectionstyle="arc3,rad=0.25", shrinkA=2, shrinkB=2))
    for points, colour in ((joins_gt, GT_COLOUR), (joins_pred, TP_COLOUR)):
        shown = np.asarray(points)[inside_box(np.asarray(points))] if points else np.zeros((0, 3))
        if len(shown):
            h, v = _bev(shown)
            bev.scatter(h, v, s=14, color=colour, edgecolors="black", linewidths=0.4, zorder=5)
    for side, lanes, pairs, colour in (("GT", view.gt_lanes, view.gt_lcte, GT_COLOUR),
                                       ("P", view.pred_lanes, view.pred_lcte, TP_COLOUR)):
        for lane in sorted({a for a, _ in pairs}):  # label the lanes that traffic elements govern
            anchor = _along(lanes[lane], 0.5)[None, :]
            if not inside_box(anchor)[0]:
                continue
            h, v = _bev(anchor)
            bev.text(h[0], v[0], f"{side} {lane}", fontsize=6, color=colour, zorder=6,
                     bbox=dict(boxstyle="round,pad=0.1", fc="white", ec="none", alpha=0.7))
    bev.scatter([0.0], [0.0], marker="^", s=60, color="black", zorder=6)
    bev.set_xlim(y1 + _AXES_PAD_M, y0 - _AXES_PAD_M)  # y (left) drawn to the left
    bev.set_ylim(x0 - _AXES_PAD_M, x1 + _AXES_PAD_M)
    bev.set_aspect("equal")
    bev.set_xlabel("y (m, left)")
    bev.set_ylabel("x (m, forward)")
    bev.grid(True, lw=0.3, alpha=0.5)


def _draw_front(front, view: FrameView) -> None:
    """The front-view half of :func:`draw_frame`: traffic-element boxes and their labels."""
    from matplotlib.patches import Rectangle

    width_px, height_px = FRONT_IMAGE_PX
    front.add_patch(Rectangle((0, 0), width_px, height_px, fill=False, lw=0.8, ec="#888888"))
    for t, box in enumerate(view.gt_boxes):
        rect = _front_rect(box)
        if rect is None:
            continue
        u0, v0, u1, v1 = rect
        front.add_patch(Rectangle((u0, v0), u1 - u0, v1 - v0, fill=False, lw=2.0, ec=GT_COLOUR, alpha=0.6))
        governed = [a for a, b in view.gt_lcte if b == t]
        label = f"a{view.gt_te_attr[t]}" + (f" -> GT {','.join(map(str, governed))}" if governed else "")
        if _in_front(u0, v0 - 12):
            front.text(u0, v0 - 12, label, fontsize=6, color=GT_COLOUR)
    for t, box in enumerate(view.pred_boxes):
        rect = _front_rect(box)
        if rect is None:
            continue
        u0, v0, u1, v1 = rect
        colour = TP_COLOUR if view.pred_te_tp[t] else FP_COLOUR
        front.add_patch(Rectangle((u0, v0), u1 - u0, v1 - v0, fill=False, lw=1.0, ec=colour))
        governed = [a for a, b in view.pred_lcte if b == t]
        label = f"a{view.pred_te_attr[t]}" + (f" -> P {','.join(map(str, governed))}" if governed else "")
        if _in_front(u0, v1 + 30):
            front.text(u0, v1 + 30, label, fontsize=6, color=colour)
    front.set_xlim(0, width_px)
    front.set_ylim(height_px, 0)
    front.set_aspect("equal")
    front.set_title("front view: traffic elements (attribute -> governed lanes)", fontsize=8)
    front.tick_params(labelsize=6)


def _legend_handles(view: FrameView) -> List[Any]:
    """The legend entries of :func:`draw_frame` (segment and area entries for a lane-segment view)."""
    from matplotlib.lines import Line2D

    seg = view.segments
    handles = [
        Line2D([], [], color=GT_COLOUR, lw=4, alpha=0.45, label="GT lane (matched)"),
        Line2D([], [], color=MISSED_COLOUR, lw=2, ls="--", label="GT lane missed"),
        Line2D([], [], color=TP_COLOUR, lw=1.4, label=f"prediction, true positive (< {view.threshold_m:g} m)"),
        Line2D([], [], color=FP_COLOUR, lw=1.4, label="prediction, false positive"),
        Line2D([], [], color=EDGE_COLOURS["correct"], lw=1, label="edge correct"),
        Line2D([], [], color=EDGE_COLOURS["missed"], lw=1, ls="--", label="edge missed (GT)"),
        Line2D([], [], color=EDGE_COLOURS["spurious"], lw=1, ls=":", label="edge spurious"),
        Line2D([], [], marker="o", ls="", color=GT_COLOUR, mec="black", label="joining point (GT / predicted)"),
    ]
    if seg is not None:  # the lane entries become segment entries, followed by the areas'
        area_handles = [
            Line2D([], [], color=GT_COLOUR, lw=3, alpha=0.35, label="GT area (closed: polygon)"),
            Line2D([], [], color=TP_COLOUR, lw=1, ls="-.",
                   label=f"area, true positive (< {seg.area_threshold_m:g} m) / red: false positive"),
        ]
        gt_other, pred_other = seg.unscored_counts
        if gt_other or pred_other:
            area_handles.append(Line2D([], [], color=UNSCORED_COLOUR, lw=2, ls="-.",
                                       label=f"area of a category DET_a does not score: not scored "
                                             f"({gt_other} GT, {pred_other} predicted)"))
        handles[0:4] = [
            Line2D([], [], color=GT_COLOUR, lw=4, alpha=0.45, label="GT segment (matched), thin: its lanelines"),
            Line2D([], [], color=MISSED_COLOUR, lw=2, ls="--", label="GT segment missed"),
            Line2D([], [], color=TP_COLOUR, lw=1.4, label=f"segment, true positive (< {view.threshold_m:g} m)"),
            Line2D([], [], color=FP_COLOUR, lw=1.4, label="segment, false positive"),
            *area_handles,
        ]
    return handles


def save_frame_png(view: FrameView, path: str) -> None:
    """Draw ``view`` and write it as a PNG; the same view gives the same bytes."""
    plt = require_matplotlib()
    fig = draw_frame(view)
    try:
        with AtomicFile(path) as fh:  # complete or absent; OS errors are InputError
            fig.savefig(fh, format="png", metadata={"Software": None})
    finally:
        plt.close(fig)


def picture_name(token: Sequence[str]) -> str:
    """A safe file name for a frame's picture: tokens come from strangers' files."""
    raw = "_".join(str(t) for t in token[1:] or token)
    safe = "".join(c if (c.isascii() and (c.isalnum() or c in "-_.")) else "_" for c in raw).lstrip(".")
    return (safe[:120] or "frame") + ".png"


def picture_names(tokens: Sequence[Sequence[str]]) -> List[str]:
    """One safe file name a token, all different (also to a file system that ignores case).

    A token's :func:`picture_name`, or, where that is taken (two tokens that
    differ only in characters a file name cannot hold, or beyond its length,
    or a token whose name equals another's collision name), the name with a
    digest of the token, then a counter, until it is free.
    """
    used: set = set()
    out: List[str] = []
    for token in tokens:
        name = picture_name(token)
        if name.lower() in used:
            digest = hashlib.sha1("\x00".join(str(t) for t in token).encode("utf-8", "surrogatepass")).hexdigest()[:10]
            stem = f"{name[:-4]}-{digest}"
            name, k = f"{stem}.png", 2
            while name.lower() in used:
                name, k = f"{stem}-{k}.png", k + 1
        used.add(name.lower())
        out.append(name)
    return out

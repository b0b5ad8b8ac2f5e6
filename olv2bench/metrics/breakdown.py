"""Breakdowns that recompute the metrics on part of every frame.

SMERF reports two splits, and olv2bench computes both, on either protocol:

* *close* / *far*: a lane (GT or predicted, each judged by its own points)
  is close when every one of its points has ``|x| <= 25 m`` (configurable),
  far otherwise;
* *intersection* / *non_intersection*: a GT lane by its
  ``is_intersection_or_connector`` flag; a predicted lane takes the flag of
  its nearest GT lane (:func:`~olv2bench.metrics.geometry.nearest_gt_lanes`);
  the predicted lanes of a frame without GT lanes go to *non_intersection*.

In every part, traffic elements are all kept, the lane-lane topology is cut
to the kept lanes on both axes and the lane-element topology to the kept
lanes' rows; matching and TOP then run on the part as on a whole evaluation.
A pair's lane distance does not depend on the other lanes, so each part's
distance matrix is the whole frame's, cut alike.

The lane-segment task has the same two splits, by the same code
(:func:`part_masks`, :func:`cut_parts`): a segment is judged by its
centerline's points (close / far) and by its own flag (GT) or its nearest GT
segment's (:func:`~olv2bench.metrics.lanesegment.nearest_gt_segments`); areas
are split by their own points in close / far and all kept in intersection /
non_intersection (they carry no flag); traffic elements are all kept. What
differs between the tasks is behind :func:`judged_lines`, :func:`area_lines`
and :func:`cut_frame`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, TypeVar, Union, cast

import numpy as np

from ..config import CLOSE_FAR_X_M, FRAME_PARTS, Breakdowns
from ..errors import InputError
from ..frames.dataset import GroundTruth, Predictions
from ..frames.frame import INTERSECTION_KEY, Frame
from ..frames.lanesegment import LaneSegmentFrame

__all__ = ["close_lines", "close_lanes", "keep_lanes", "close_far_split", "check_intersection_flags", "has_intersection_flags",
           "PartMasks", "judged_lines", "area_lines", "cut_frame", "part_masks", "cut_parts", "keep_segments"]

#: A frame of either task.
AnyFrame = Union[Frame, LaneSegmentFrame]
_F = TypeVar("_F", Frame, LaneSegmentFrame)
_K = TypeVar("_K")


def close_lines(xyz: np.ndarray, offsets: np.ndarray, x_limit_m: float = CLOSE_FAR_X_M) -> np.ndarray:
    """Which lines have every point within ``|x| <= x_limit_m``.

    Parameters
    ----------
    xyz : numpy.ndarray, shape (N, 3)
        The points of every line, concatenated.
    offsets : numpy.ndarray of int64, shape (K + 1,)
        Line ``i`` is ``xyz[offsets[i]:offsets[i + 1]]`` (at least one point each).
    x_limit_m : float

    Returns
    -------
    numpy.ndarray of bool, shape (K,)
    """
    if len(offsets) <= 1:
        return np.zeros(0, dtype=bool)
    far_point = np.abs(xyz[:, 0].astype(np.float64)) > x_limit_m
    counts = np.add.reduceat(far_point.astype(np.int64), offsets[:-1])
    return counts == 0


def close_lanes(frame: Frame, x_limit_m: float = CLOSE_FAR_X_M) -> np.ndarray:
    """Which lanes have every point within ``|x| <= x_limit_m`` (shape (L,), bool)."""
    return close_lines(frame.lanes.xyz, frame.lanes.offsets, x_limit_m)


def keep_lanes(frame: Frame, keep: np.ndarray, keep_ids: bool = True) -> Frame:
    """The frame with only the lanes where ``keep`` holds (topology restricted alike).

    ``keep_ids=False`` drops the lane ids (which no metric reads) instead of cutting them.
    """
    idx = np.flatnonzero(keep)
    flags = frame.lane_intersection
    return dataclasses.replace(
        frame,
        lanes=frame.lanes.subset(idx),
        lane_conf=None if frame.lane_conf is None else frame.lane_conf[idx],
        ll=frame.topology_ll[np.ix_(idx, idx)],
        lt=frame.topology_lt[idx],
        lane_ids=tuple(frame.lane_ids[i] for i in idx) if frame.lane_ids and keep_ids else (),
        lane_intersection=None if flags is None else flags[idx],
    )


def close_far_split(
    gt: GroundTruth, pred: Predictions, x_limit_m: float = CLOSE_FAR_X_M
) -> Dict[str, Tuple[GroundTruth, Predictions]]:
    """``{"close": (gt, pred), "far": (gt, pred)}`` filtered as SMERF does."""
    out = {}
    for part, want_close in zip(FRAME_PARTS["close_far"], (True, False)):
        g_frames, p_frames = {}, {}
        for token, g in gt.frames.items():
            g_frames[token] = keep_lanes(g, close_lanes(g, x_limit_m) == want_close)
        for token, p in pred.frames.items():
            p_frames[token] = keep_lanes(p, close_lanes(p, x_limit_m) == want_close)
        out[part] = (
            GroundTruth(frames=g_frames, source=f"{gt.source} ({part})"),
            Predictions(frames=p_frames, metadata=pred.metadata, source=f"{pred.source} ({part})"),
        )
    return out


def has_intersection_flags(gt: GroundTruth) -> bool:
    """Whether the intersection breakdown can cut ``gt``: it has frames, and every one carries the flags."""
    return bool(gt.frames) and all(f.lane_intersection is not None for f in gt.frames.values())


def check_intersection_flags(frames: Sequence[Any], source: str = "<ground truth>") -> None:
    """Refuse ground truth whose lanes (or lane segments) do not all carry the intersection flag.

    Raises
    ------
    InputError
        Naming the first frame with a lane without the flag.
    """
    for fr in frames:
        if fr.lane_intersection is None:
            segments = isinstance(fr, LaneSegmentFrame)
            raise InputError(
                f"the intersection breakdown needs '{INTERSECTION_KEY}' on every GT "
                f"{'lane segment' if segments else 'lane'}; this frame has one without it",
                source=source, token=fr.token, field="lane_segment" if segments else "lane_centerline",
            )


def keep_segments(frame: LaneSegmentFrame, keep: np.ndarray, keep_areas: Optional[np.ndarray] = None,
                  keep_ids: bool = True) -> LaneSegmentFrame:
    """The frame with only the lane segments where ``keep`` holds, and the areas where ``keep_areas`` does.

    The lane-lane topology is cut to the kept segments on both axes, the
    lane-element topology to their rows; traffic elements are all kept, and
    so are the areas where ``keep_areas`` is None. ``keep_ids=False`` drops
    the ids (which no metric reads) instead of cutting them.
    """
    idx = np.flatnonzero(keep)
    flags = frame.lane_intersection
    changes: Dict[str, Any] = dict(
        centerline=frame.centerline.subset(idx),
        left=frame.left.subset(idx),
        right=frame.right.subset(idx),
        lane_conf=None if frame.lane_conf is None else frame.lane_conf[idx],
        ll=frame.topology_ll[np.ix_(idx, idx)],
        lt=frame.topology_lt[idx],
        lane_ids=tuple(frame.lane_ids[i] for i in idx) if frame.lane_ids and keep_ids else (),
        lane_intersection=None if flags is None else flags[idx],
    )
    if keep_areas is not None:
        a = np.flatnonzero(keep_areas)
        changes.update(
            area=frame.area.subset(a),
            area_category=frame.area_category[a],
            area_conf=None if frame.area_conf is None else frame.area_conf[a],
            area_ids=tuple(frame.area_ids[i] for i in a) if frame.area_ids and keep_ids else (),
        )
    elif not keep_ids:
        changes["area_ids"] = ()
    return dataclasses.replace(frame, **changes)


@dataclasses.dataclass(frozen=True)
class PartMasks:
    """Keep masks of one part of one frame (either task).

    Attributes
    ----------
    gt_lanes : numpy.ndarray of bool, shape (G,)
        GT lanes (or lane segments) kept.
    pred_lanes : numpy.ndarray of bool, shape (P,)
    gt_areas : numpy.ndarray of bool, shape (GA,), or None
        None: every area is kept (the part's area distances are the frame's);
        always None for centerlines, which have no areas.
    pred_areas : numpy.ndarray of bool, shape (PA,), or None
    """

    gt_lanes: np.ndarray
    pred_lanes: np.ndarray
    gt_areas: Optional[np.ndarray] = None
    pred_areas: Optional[np.ndarray] = None


def judged_lines(frame: AnyFrame) -> Tuple[np.ndarray, np.ndarray]:
    """The points a frame's lanes are judged by in close / far: ``(xyz (N, 3), offsets (L + 1,))``.

    A lane's own points; a lane segment's centerline's.
    """
    if isinstance(frame, LaneSegmentFrame):
        return frame.centerline.xyz, frame.centerline.offsets
    return frame.lanes.xyz, frame.lanes.offsets


def area_lines(frame: AnyFrame) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """A frame's area points ``(xyz (N, 3), offsets (A + 1,))``; None where the task has no areas."""
    if isinstance(frame, LaneSegmentFrame):
        return frame.area.xyz, frame.area.offsets
    return None


def cut_frame(frame: _F, lanes: np.ndarray, areas: Optional[np.ndarray]) -> _F:
    """The frame with only the kept lanes (and areas, where ``areas`` is not None), ids dropped."""
    if isinstance(frame, LaneSegmentFrame):
        return cast(_F, keep_segments(frame, lanes, areas, keep_ids=False))
    return keep_lanes(frame, lanes, keep_ids=False)


def part_masks(
    pairs: Sequence[Tuple[AnyFrame, AnyFrame]],
    breakdowns: Breakdowns,
    nearest: Optional[Callable[[], Sequence[np.ndarray]]] = None,
) -> List[Dict[str, PartMasks]]:
    """Keep masks of every frame part, frame by frame (either task).

    Parameters
    ----------
    pairs : sequence of (Frame, Frame) or of (LaneSegmentFrame, LaneSegmentFrame)
    breakdowns : Breakdowns
    nearest : callable returning a sequence of numpy.ndarray of int64, shape (P_f,) each, optional
        The nearest GT lane of every predicted lane
        (:func:`~olv2bench.metrics.geometry.nearest_gt_lanes`,
        :func:`~olv2bench.metrics.lanesegment.nearest_gt_segments`), called
        once the GT flags are checked; needed by the intersection breakdown only.

    Returns
    -------
    list of dict of str to PartMasks
        Keyed by the part names of :data:`~olv2bench.config.FRAME_PARTS`.
    """
    out: List[Dict[str, PartMasks]] = [{} for _ in pairs]
    if breakdowns.close_far:
        close, far = FRAME_PARTS["close_far"]
        x = breakdowns.close_far_x_m
        for masks, (g, p) in zip(out, pairs):
            gc, pc = close_lines(*judged_lines(g), x), close_lines(*judged_lines(p), x)
            g_areas, p_areas = area_lines(g), area_lines(p)
            ga = None if g_areas is None else close_lines(*g_areas, x)
            pa = None if p_areas is None else close_lines(*p_areas, x)
            masks[close] = PartMasks(gc, pc, ga, pa)
            masks[far] = PartMasks(~gc, ~pc, None if ga is None else ~ga, None if pa is None else ~pa)
    if breakdowns.intersection:
        if nearest is None:
            raise ValueError("the intersection breakdown needs the nearest GT lane of every prediction")
        inside, outside = FRAME_PARTS["intersection"]
        check_intersection_flags([g for g, _ in pairs])
        for masks, (g, p), near in zip(out, pairs, nearest()):
            gi = np.asarray(g.lane_intersection, dtype=bool)
            # Without GT lanes, predicted lanes go to non_intersection.
            pi = gi[near] if g.num_lanes else np.zeros(p.num_lanes, dtype=bool)
            masks[inside] = PartMasks(gi, pi)
            masks[outside] = PartMasks(~gi, ~pi)
    return out


def cut_parts(
    pairs: Sequence[Tuple[_F, _F]],
    masks: Sequence[Mapping[str, PartMasks]],
    names: Sequence[str],
    lane_dists: Mapping[_K, Sequence[np.ndarray]],
    area_dists: Optional[Mapping[_K, Sequence[np.ndarray]]] = None,
) -> Tuple[List[Tuple[_F, _F]], Dict[_K, List[np.ndarray]], Dict[_K, List[np.ndarray]]]:
    """Every part of every frame: its frames and its distance matrices, part by part, frame by frame.

    Parameters
    ----------
    pairs : sequence of (Frame, Frame) or of (LaneSegmentFrame, LaneSegmentFrame)
    masks : sequence of mapping of str to PartMasks
        :func:`part_masks` of ``pairs``.
    names : sequence of str
        The parts to cut.
    lane_dists : mapping to sequence of numpy.ndarray, shape (G_f, P_f) each
        Lane distance matrices of the frames, under any keys (one set per
        closed-ring rule, say); each is cut once a part.
    area_dists : mapping to sequence of numpy.ndarray, shape (GA_f, PA_f) each, optional
        Area distance matrices alike; a part that keeps every area keeps them whole.

    Returns
    -------
    pairs : list of (frame, frame), ``len(names) * len(pairs)``
        Part ``k`` of frame ``f`` at ``k * len(pairs) + f``.
    lane_dists, area_dists : dict to list of numpy.ndarray
        Under the keys given, in the order of ``pairs``.
    """
    area_dists = {} if area_dists is None else area_dists
    sub_pairs: List[Tuple[_F, _F]] = []
    sub_lane: Dict[_K, List[np.ndarray]] = {k: [] for k in lane_dists}
    sub_area: Dict[_K, List[np.ndarray]] = {k: [] for k in area_dists}
    for name in names:
        for f, (g, p) in enumerate(pairs):
            m = masks[f][name]
            sub_pairs.append((cut_frame(g, m.gt_lanes, m.gt_areas), cut_frame(p, m.pred_lanes, m.pred_areas)))
            for k, ds in lane_dists.items():
                sub_lane[k].append(ds[f][np.ix_(m.gt_lanes, m.pred_lanes)])
            ga, pa = m.gt_areas, m.pred_areas
            for k, ds in area_dists.items():
                sub_area[k].append(ds[f] if ga is None or pa is None else ds[f][np.ix_(ga, pa)])
    return sub_pairs, sub_lane, sub_area

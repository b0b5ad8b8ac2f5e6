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

The lane-segment task has the same two splits (:func:`ls_part_masks`,
:func:`keep_segments`): a segment is judged by its centerline's points (close
/ far) and by its own flag (GT) or its nearest GT segment's
(:func:`~olv2bench.metrics.lanesegment.nearest_gt_segments`); areas are split
by their own points in close / far and all kept in intersection /
non_intersection (they carry no flag); traffic elements are all kept.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..config import CLOSE_FAR_X_M, Breakdowns, EvalConfig
from ..errors import InputError
from ..frames.dataset import GroundTruth, Predictions
from ..frames.frame import INTERSECTION_KEY, Frame
from ..frames.lanesegment import LaneSegmentFrame
from . import geometry

__all__ = ["close_lines", "close_lanes", "keep_lanes", "close_far_split", "check_intersection_flags",
           "frame_part_masks", "cut_parts", "SegmentMasks", "keep_segments", "ls_part_masks"]

#: Keep masks of one part of one frame: (GT lanes, predicted lanes).
Masks = Tuple[np.ndarray, np.ndarray]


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
    return close_lines(frame.lane_xyz, frame.lane_offsets, x_limit_m)


def keep_lanes(frame: Frame, keep: np.ndarray, keep_ids: bool = True) -> Frame:
    """The frame with only the lanes where ``keep`` holds (topology restricted alike).

    ``keep_ids=False`` drops the lane ids (which no metric reads) instead of cutting them.
    """
    idx = np.flatnonzero(keep)
    o = frame.lane_offsets
    lengths = np.diff(o)[idx]
    offsets = np.zeros(len(idx) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(lengths)
    # Point rows of the kept lanes: each lane's start, shifted to its new place.
    pts = np.repeat(o[idx] - offsets[:-1], lengths) + np.arange(offsets[-1])
    flags = frame.lane_intersection
    return dataclasses.replace(
        frame,
        lane_xyz=frame.lane_xyz[pts],
        lane_offsets=offsets,
        lane_rank=frame.lane_rank[idx],
        lane_conf=None if frame.lane_conf is None else frame.lane_conf[idx],
        lclc=frame.topology_lclc[np.ix_(idx, idx)],
        lcte=frame.topology_lcte[idx],
        lane_ids=tuple(frame.lane_ids[i] for i in idx) if frame.lane_ids and keep_ids else (),
        lane_intersection=None if flags is None else flags[idx],
    )


def close_far_split(
    gt: GroundTruth, pred: Predictions, x_limit_m: float = CLOSE_FAR_X_M
) -> Dict[str, Tuple[GroundTruth, Predictions]]:
    """``{"close": (gt, pred), "far": (gt, pred)}`` filtered as SMERF does."""
    out = {}
    for part, want_close in (("close", True), ("far", False)):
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


def frame_part_masks(
    pairs: Sequence[Tuple[Frame, Frame]],
    lane_dists: Sequence[np.ndarray],
    breakdowns: Breakdowns,
    config: EvalConfig,
) -> List[Dict[str, Masks]]:
    """Keep masks of every frame part, frame by frame.

    Parameters
    ----------
    pairs : sequence of (Frame, Frame)
    lane_dists : sequence of numpy.ndarray, shape (G_f, P_f) each
        The frames' lane distance matrices.
    breakdowns : Breakdowns
    config : EvalConfig

    Returns
    -------
    list of dict of str to (numpy.ndarray of bool (G,), numpy.ndarray of bool (P,))
    """
    out: List[Dict[str, Masks]] = [{} for _ in pairs]
    if breakdowns.close_far:
        x = breakdowns.close_far_x_m
        for masks, (g, p) in zip(out, pairs):
            gc, pc = close_lanes(g, x), close_lanes(p, x)
            masks["close"] = (gc, pc)
            masks["far"] = (~gc, ~pc)
    if breakdowns.intersection:
        check_intersection_flags([g for g, _ in pairs])
        nearest = geometry.nearest_gt_lanes(pairs, lane_dists, config.chamfer_prefilter_m,
                                            config.sentinel_distance_m)
        for masks, (g, p), near in zip(out, pairs, nearest):
            gi = np.asarray(g.lane_intersection, dtype=bool)
            # Without GT lanes, predicted lanes go to non_intersection.
            pi = gi[near] if g.num_lanes else np.zeros(p.num_lanes, dtype=bool)
            masks["intersection"] = (gi, pi)
            masks["non_intersection"] = (~gi, ~pi)
    return out


def cut_parts(
    pairs: Sequence[Tuple[Frame, Frame]],
    lane_dists: Sequence[np.ndarray],
    masks: Sequence[Dict[str, Masks]],
    part: str,
) -> Tuple[List[Tuple[Frame, Frame]], List[np.ndarray]]:
    """One part of every frame: its frames and its lane distance matrices."""
    sub_pairs, sub_dists = [], []
    for (g, p), d, m in zip(pairs, lane_dists, masks):
        gk, pk = m[part]
        sub_pairs.append((keep_lanes(g, gk, keep_ids=False), keep_lanes(p, pk, keep_ids=False)))
        sub_dists.append(d[np.ix_(gk, pk)])
    return sub_pairs, sub_dists


@dataclasses.dataclass(frozen=True)
class SegmentMasks:
    """Keep masks of one part of one lane-segment frame.

    Attributes
    ----------
    gt_lanes : numpy.ndarray of bool, shape (G,)
    pred_lanes : numpy.ndarray of bool, shape (P,)
    gt_areas : numpy.ndarray of bool, shape (GA,), or None
        None: every area is kept (the part's area distances are the frame's).
    pred_areas : numpy.ndarray of bool, shape (PA,), or None
    """

    gt_lanes: np.ndarray
    pred_lanes: np.ndarray
    gt_areas: Optional[np.ndarray] = None
    pred_areas: Optional[np.ndarray] = None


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
        topology_lsls=frame.topology_lsls[np.ix_(idx, idx)],
        topology_lste=frame.topology_lste[idx],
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


def ls_part_masks(
    pairs: Sequence[Tuple[LaneSegmentFrame, LaneSegmentFrame]],
    nearest: Optional[Sequence[np.ndarray]],
    breakdowns: Breakdowns,
) -> List[Dict[str, SegmentMasks]]:
    """Keep masks of every part of every lane-segment frame.

    Parameters
    ----------
    pairs : sequence of (LaneSegmentFrame, LaneSegmentFrame)
    nearest : sequence of numpy.ndarray of int64, shape (P_f,) each, or None
        The nearest GT segment of every predicted segment
        (:func:`~olv2bench.metrics.lanesegment.nearest_gt_segments`); needed
        by the intersection breakdown only.
    breakdowns : Breakdowns

    Returns
    -------
    list of dict of str to SegmentMasks
    """
    out: List[Dict[str, SegmentMasks]] = [{} for _ in pairs]
    if breakdowns.close_far:
        x = breakdowns.close_far_x_m
        for masks, (g, p) in zip(out, pairs):
            gc = close_lines(g.centerline.xyz, g.centerline.offsets, x)
            pc = close_lines(p.centerline.xyz, p.centerline.offsets, x)
            ga, pa = close_lines(g.area.xyz, g.area.offsets, x), close_lines(p.area.xyz, p.area.offsets, x)
            masks["close"] = SegmentMasks(gc, pc, ga, pa)
            masks["far"] = SegmentMasks(~gc, ~pc, ~ga, ~pa)
    if breakdowns.intersection:
        if nearest is None:
            raise ValueError("the intersection breakdown needs the nearest GT segment of every prediction")
        check_intersection_flags([g for g, _ in pairs])
        for masks, (g, p), near in zip(out, pairs, nearest):
            gi = np.asarray(g.lane_intersection, dtype=bool)
            # Without GT segments, predicted segments go to non_intersection.
            pi = gi[near] if g.num_lanes else np.zeros(p.num_lanes, dtype=bool)
            masks["intersection"] = SegmentMasks(gi, pi)
            masks["non_intersection"] = SegmentMasks(~gi, ~pi)
    return out

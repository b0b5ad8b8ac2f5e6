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
"""

from __future__ import annotations

import dataclasses
from typing import Dict, List, Sequence, Tuple

import numpy as np

from ..config import CLOSE_FAR_X_M, Breakdowns, EvalConfig
from ..errors import InputError
from ..frames.dataset import GroundTruth, Predictions
from ..frames.frame import INTERSECTION_KEY, Frame
from . import geometry

__all__ = ["close_lanes", "keep_lanes", "close_far_split", "check_intersection_flags", "frame_part_masks",
           "cut_parts"]

#: Keep masks of one part of one frame: (GT lanes, predicted lanes).
Masks = Tuple[np.ndarray, np.ndarray]


def close_lanes(frame: Frame, x_limit_m: float = CLOSE_FAR_X_M) -> np.ndarray:
    """Which lanes have every point within ``|x| <= x_limit_m`` (shape (L,), bool)."""
    if frame.num_lanes == 0:
        return np.zeros(0, dtype=bool)
    far_point = np.abs(frame.lane_xyz[:, 0].astype(np.float64)) > x_limit_m
    counts = np.add.reduceat(far_point.astype(np.int64), frame.lane_offsets[:-1])
    return counts == 0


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


def check_intersection_flags(frames: Sequence[Frame], source: str = "<ground truth>") -> None:
    """Refuse ground truth whose lanes do not all carry the intersection flag.

    Raises
    ------
    InputError
        Naming the first frame with a lane without the flag.
    """
    for fr in frames:
        if fr.lane_intersection is None:
            raise InputError(
                f"the intersection breakdown needs '{INTERSECTION_KEY}' on every GT lane; "
                "this frame has a lane without it",
                source=source, token=fr.token, field="lane_centerline",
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

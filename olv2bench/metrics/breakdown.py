"""Breakdowns that recompute the metrics on part of every frame.

SMERF reports a close/far split: a lane is *close* when every one of its
points has ``|x| <= 25 m``. Ground truth and predictions are filtered alike,
topology is restricted to the kept lanes (traffic elements are all kept), and
the metrics are recomputed on each part.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Tuple

import numpy as np

from ..frames.dataset import GroundTruth, Predictions
from ..frames.frame import Frame

__all__ = ["close_lanes", "keep_lanes", "close_far_split"]


def close_lanes(frame: Frame, x_limit_m: float = 25.0) -> np.ndarray:
    """Which lanes have every point within ``|x| <= x_limit_m`` (shape (L,), bool)."""
    if frame.num_lanes == 0:
        return np.zeros(0, dtype=bool)
    far_point = np.abs(frame.lane_xyz[:, 0].astype(np.float64)) > x_limit_m
    counts = np.add.reduceat(far_point.astype(np.int64), frame.lane_offsets[:-1])
    return counts == 0


def keep_lanes(frame: Frame, keep: np.ndarray) -> Frame:
    """The frame with only the lanes where ``keep`` holds (topology restricted alike)."""
    idx = np.flatnonzero(keep)
    o = frame.lane_offsets
    pieces = [np.arange(o[i], o[i + 1]) for i in idx]
    pts = np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.int64)
    offsets = np.zeros(len(idx) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(np.diff(o)[idx])
    lclc = frame.topology_lclc[np.ix_(idx, idx)]
    lcte = frame.topology_lcte[idx]
    return dataclasses.replace(
        frame,
        lane_xyz=frame.lane_xyz[pts],
        lane_offsets=offsets,
        lane_rank=frame.lane_rank[idx],
        lane_conf=None if frame.lane_conf is None else frame.lane_conf[idx],
        lclc=lclc,
        lcte=lcte,
        lane_ids=tuple(frame.lane_ids[i] for i in idx) if frame.lane_ids else (),
    )


def close_far_split(
    gt: GroundTruth, pred: Predictions, x_limit_m: float = 25.0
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


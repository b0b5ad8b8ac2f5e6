"""A slow, literal F-score for tests: lane by lane, pair by pair, every assignment.

It follows the kit's description step by step with scalars (the one array
operation is the kit's own ``numpy.sum`` of the 100 point distances, whose
pairwise order the integer cost depends on), and it finds *all* optimal
assignments by enumeration, so it tells which (recalled, precise) counts the
optima allow. Only for small frames (enumeration grows factorially).
"""

from __future__ import annotations

import itertools
import math
from typing import List, Sequence, Set, Tuple

import numpy as np

from ..constants import FSCORE_DISTANCE_M, FSCORE_GRID_X, FSCORE_RATIO

__all__ = ["reference_frame"]

_STEPS = [float(s) for s in FSCORE_GRID_X]


def _resample(lane: np.ndarray) -> Tuple[List[float], List[float], List[bool]]:
    """y, z and visibility of one lane at each grid step (slopes in the lane's dtype)."""
    order = np.argsort(lane[:, 0], kind="mergesort")
    xs, ys, zs = lane[order, 0], lane[order, 1], lane[order, 2]
    n = len(xs)
    y_out, z_out, vis = [], [], []
    lo_x, hi_x = float(lane[:, 0].min()), float(lane[:, 0].max())
    for s in _STEPS:
        below = sum(1 for v in xs.tolist() if v < s)
        hi = min(max(below, 1), n - 1)
        lo = hi - 1
        with np.errstate(all="ignore"):
            dx = xs[hi] - xs[lo]
            sy = float((ys[hi] - ys[lo]) / dx)
            sz = float((zs[hi] - zs[lo]) / dx)
        y_out.append(sy * (s - float(xs[lo])) + float(ys[lo]))
        z_out.append(sz * (s - float(xs[lo])) + float(zs[lo]))
        vis.append(lo_x <= s <= hi_x)
    return y_out, z_out, vis


def _lanes(lanes: Sequence[np.ndarray]) -> List[Tuple[List[float], List[float], List[bool]]]:
    out = []
    for lane in lanes:
        if lane.shape[0] < 2 or not (lane[0, 0] < _STEPS[-1] and lane[-1, 0] > _STEPS[0]):
            continue
        y, z, vis = _resample(lane)
        if sum(vis) > 1:
            out.append((y, z, vis))
    return out


def _int32_cost(total: float) -> int:
    if 0 < total < 1:
        c = 1
    elif math.isfinite(total) and abs(total) < 2.0**63:
        c = int(total)
    else:
        c = -(2**63)
    return (c + 2**31) % 2**32 - 2**31


def reference_frame(gt_lanes: Sequence[np.ndarray], pred_lanes: Sequence[np.ndarray]) -> Tuple[int, int, Set[Tuple[int, int]]]:
    """Kept GT and predicted lanes, and the (recalled, precise) of every optimal assignment.

    Parameters
    ----------
    gt_lanes, pred_lanes : sequence of numpy.ndarray, shape (n, 3)
        Points in the dtype they were given in.
    """
    gts, preds = _lanes(gt_lanes), _lanes(pred_lanes)
    G, P = len(gts), len(preds)
    if G == 0 or P == 0:
        return G, P, {(0, 0)}
    cost = [[0] * P for _ in range(G)]
    good_r = [[False] * P for _ in range(G)]
    good_p = [[False] * P for _ in range(G)]
    for i, (gy, gz, gv) in enumerate(gts):
        for j, (py, pz, pv) in enumerate(preds):
            dist, matched = [], 0
            for k in range(len(_STEPS)):
                if gv[k] and pv[k]:
                    with np.errstate(all="ignore"):
                        dy, dz = np.float64(gy[k]) - np.float64(py[k]), np.float64(gz[k]) - np.float64(pz[k])
                        d = float(np.sqrt(dy * dy + dz * dz))
                    matched += d < FSCORE_DISTANCE_M
                elif gv[k] or pv[k]:
                    d = FSCORE_DISTANCE_M
                else:
                    d = 0.0
                dist.append(d)
            with np.errstate(all="ignore"):
                cost[i][j] = _int32_cost(float(np.sum(np.asarray(dist, dtype=np.float64))))
            counted = cost[i][j] < FSCORE_DISTANCE_M * len(_STEPS)
            good_r[i][j] = counted and matched / float(sum(gv)) >= FSCORE_RATIO
            good_p[i][j] = counted and matched / float(sum(pv)) >= FSCORE_RATIO
    if G <= P:
        assignments = [list(enumerate(perm)) for perm in itertools.permutations(range(P), G)]
    else:
        assignments = [[(i, j) for j, i in enumerate(perm)] for perm in itertools.permutations(range(G), P)]
    totals = [sum(cost[i][j] for i, j in a) for a in assignments]
    best = min(totals)
    outcomes = {
        (sum(good_r[i][j] for i, j in a), sum(good_p[i][j] for i, j in a))
        for a, t in zip(assignments, totals)
        if t == best
    }
    return G, P, outcomes

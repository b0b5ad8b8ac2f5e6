"""Distances between ground truth and predictions, for all pairs of a batch of frames at once.

* :func:`ego_relaxation` — the factor ``r_g = max(0.5, 1 - 0.005 e_g)``;
* :func:`lane_distance_matrix` — ``LD[g, p] = r_g * Fréchet(g, p)`` where the
  relaxed Chamfer pre-filter passes, else the sentinel;
* :func:`te_distance_matrix` — ``1 - IoU`` of traffic-element boxes, in the
  precision the official kit computes it.

Pairs whose relaxed Fréchet distance is provably at least the pre-filter
threshold keep the sentinel without being computed: a distance of 3 m or more
can match at no threshold, and the arg-min of a column that matters is always
below it, so no number changes (see the spec).

Shared with the lane-segment task (:mod:`olv2bench.metrics.lanesegment`), whose
distances are built of the same parts: :func:`pair_distances` (point distances
of many pairs at once), :func:`chamfer` and :func:`nearest_along` (Chamfer
means and nearest-point distances from them), :func:`discrete_frechet`,
:func:`ego_relaxation`, :func:`pair_batch`, :func:`check_frame_work`,
:class:`LineBatch` (the lines of a batch of frames) and :class:`FrameMatrices`.
"""

from __future__ import annotations

from typing import List, Sequence, Tuple

import numpy as np

from ..constants import (
    CHAMFER_PREFILTER_M,
    EGO_RELAXATION_FLOOR,
    EGO_RELAXATION_PER_M,
    GEOMETRY_BATCH_PAIRS,
    LOWER_BOUND_MARGIN,
    MAX_POINT_DISTANCES_PER_FRAME,
    MAX_POINT_DISTANCES_PER_PAIR,
    POINT_DISTANCES_PER_BATCH,
    PREFILTER_RECHECK_MARGIN,
    SENTINEL_DISTANCE_M,
)
from ..errors import InputError

__all__ = ["ego_relaxation", "check_frame_work", "FrameMatrices", "lane_distance_matrix", "lane_distance_matrices", "te_distance_matrix",
           "float16_area_overflow", "discrete_frechet", "nearest_gt_lanes",
           # the parts the lane-segment distances share (see the module's docstring)
           "LineBatch", "pair_batch", "pair_distances", "chamfer", "nearest_along"]



def pair_batch(*sizes: int) -> int:
    """Pairs of lines per batch, for pairs whose point-distance matrices have ``sizes`` entries.

    At most :data:`~olv2bench.constants.GEOMETRY_BATCH_PAIRS`, and few enough
    that a batch holds at most
    :data:`~olv2bench.constants.POINT_DISTANCES_PER_BATCH` point distances.

    Raises
    ------
    InputError
        One pair alone needs more than :data:`~olv2bench.constants.MAX_POINT_DISTANCES_PER_PAIR`.
    """
    largest = max((1,) + sizes)
    if largest > MAX_POINT_DISTANCES_PER_PAIR:
        raise InputError(f"lines too long to compare: one pair needs {largest:,} point distances, more than the "
                         f"{MAX_POINT_DISTANCES_PER_PAIR:,} olv2bench computes for a pair (the dataset's lines have "
                         "at most a few hundred points; resample longer ones)")
    return max(1, min(GEOMETRY_BATCH_PAIRS, POINT_DISTANCES_PER_BATCH // largest))


def check_frame_work(pairs: Sequence[Tuple[object, object]], frame: np.ndarray, work: np.ndarray, what: str) -> None:
    """Refuse a frame whose candidate pairs need more than :data:`~olv2bench.constants.MAX_POINT_DISTANCES_PER_FRAME` point distances.

    Parameters
    ----------
    pairs : sequence of (frame, frame)
        The batch's GT and predicted frames (the GT's ``token`` names the frame).
    frame : numpy.ndarray of int, shape (K,)
        The frame of each candidate pair.
    work : numpy.ndarray of int, shape (K,)
        The point distances each candidate pair needs.
    what : str
        What the pairs are ("lanes", "lane segments", "areas").

    Raises
    ------
    InputError
        Names the first such frame and its count.
    """
    if not len(frame):
        return
    per = np.bincount(frame, weights=work.astype(np.float64), minlength=len(pairs))
    over = np.flatnonzero(per > MAX_POINT_DISTANCES_PER_FRAME)
    if over.size:
        f = int(over[0])
        raise InputError(f"its GT and predicted {what} lie so close together that comparing them needs "
                         f"{per[f]:.3g} point distances, more than the {MAX_POINT_DISTANCES_PER_FRAME:,} olv2bench "
                         "computes for a frame (a frame of the dataset needs a few million at most)",
                         token=getattr(pairs[f][0], "token", None))


def ego_relaxation(xyz: np.ndarray, offsets: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """Relaxation factor of each ground-truth lane.

    The minimum distance to the ego origin is taken in the lane's own dtype
    (squares summed in float32 for float32 and float16 lanes, as numpy does);
    the factor ``max(0.5, 1 - 0.005 e)`` is then computed in float64.

    Parameters
    ----------
    xyz : numpy.ndarray of float64, shape (N, 3)
        Points of all lanes, concatenated.
    offsets : numpy.ndarray of int, shape (G + 1,)
    rank : numpy.ndarray of int, shape (G,)
        0 float16, 1 float32, 2 float64.

    Returns
    -------
    numpy.ndarray of float64, shape (G,)
    """
    G = len(rank)
    if G == 0:
        return np.zeros(0)
    xyz = np.asarray(xyz, dtype=np.float64)
    point_rank = np.repeat(np.asarray(rank), np.diff(offsets))
    norms = np.sqrt(np.sum(xyz * xyz, axis=1))
    low = point_rank < 2
    if low.any():
        p32 = xyz[low].astype(np.float32)
        sq = (p32[:, 0] * p32[:, 0] + p32[:, 1] * p32[:, 1]) + p32[:, 2] * p32[:, 2]
        half = point_rank[low] == 0
        n32 = np.sqrt(sq).astype(np.float64)
        if half.any():
            n32[half] = np.sqrt(sq[half].astype(np.float16)).astype(np.float64)
        norms[low] = n32
    ego = np.minimum.reduceat(norms, np.asarray(offsets[:-1]))
    return np.maximum(EGO_RELAXATION_FLOOR, 1.0 - EGO_RELAXATION_PER_M * ego)


def discrete_frechet(c: np.ndarray) -> np.ndarray:
    """Discrete Fréchet distance of many pairs from their point distances.

    Parameters
    ----------
    c : numpy.ndarray, shape (K, m, n)
        ``c[k, i, j]`` is the distance between point ``i`` of one curve and
        point ``j`` of the other, for pair ``k``.

    Returns
    -------
    numpy.ndarray of float64, shape (K,)
        The coupling distance (Eiter and Mannila), one entry of ``c`` each.
    """
    return _coupling(np.ascontiguousarray(np.moveaxis(c, 0, -1)))


def _coupling(s: np.ndarray) -> np.ndarray:
    """:func:`discrete_frechet` of point distances laid out pairs last, ``s[i, j, k]``; shape (K,).

    With the pairs on the last axis every step works on long contiguous runs.
    The recurrence takes only minima and maxima of entries of ``s``, so it
    commutes with any non-decreasing map of the entries: run on squared
    distances, its square root is bit for bit the result on distances.
    """
    if s.shape[0] > s.shape[1]:
        s = s.transpose(1, 0, 2)  # the recurrence is symmetric; run over the shorter side
    m, n, K = s.shape
    if K == 0:
        return np.zeros(0)
    # Skew so that anti-diagonal d (cells i + j = d) is row d: t[d, 1 + i] = s[i, d - i];
    # column 0 is padding (+inf), standing for the cell left of i = 0.
    ii, jj = np.meshgrid(np.arange(m), np.arange(n), indexing="ij")
    t = np.full((m + n - 1, m + 1, K), np.inf)
    t[(ii + jj).ravel(), (ii + 1).ravel()] = s.reshape(m * n, K)
    prev2 = np.full((m + 1, K), np.inf)
    prev1 = t[0].copy()
    cur = np.empty((m + 1, K))
    cur[0] = np.inf
    tmp = np.empty((m, K))
    for d in range(1, m + n - 1):
        # cell (i, j) <- max(s, min(cell (i, j-1), cell (i-1, j), cell (i-1, j-1)))
        np.minimum(prev1[1:], prev1[:-1], out=tmp)
        np.minimum(tmp, prev2[:-1], out=tmp)
        np.maximum(t[d, 1:], tmp, out=cur[1:])
        prev2, prev1, cur = prev1, cur, prev2
    return prev1[m].copy()


def _squared_distances(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """Squared point distances ``s[i, j, k]`` of pred point ``i`` to GT point ``j`` in pair ``k``.

    Parameters
    ----------
    gt : numpy.ndarray of float64, shape (3, n, K)
    pred : numpy.ndarray of float64, shape (3, m, K)

    Returns
    -------
    numpy.ndarray of float64, shape (m, n, K)
        ``(dx^2 + dy^2) + dz^2``, the order of scipy's ``cdist``.
    """
    total = pred[0][:, None, :] - gt[0][None, :, :]
    total *= total
    for k in (1, 2):
        d = pred[k][:, None, :] - gt[k][None, :, :]
        d *= d
        np.add(total, d, out=total)
    return total


def pair_distances(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """Point distances between pred (rows) and GT (columns) of each pair.

    Parameters
    ----------
    gt : numpy.ndarray of float64, shape (K, n, 3)
    pred : numpy.ndarray of float64, shape (K, m, 3)

    Returns
    -------
    numpy.ndarray of float64, shape (K, m, n)
        Summed in scipy's ``cdist`` order, ``sqrt((dx^2 + dy^2) + dz^2)``
        (computed pairs last, see :func:`_squared_distances`, and returned as
        a view in this order).
    """
    sq = _squared_distances(np.ascontiguousarray(gt.transpose(2, 1, 0)), np.ascontiguousarray(pred.transpose(2, 1, 0)))
    return np.sqrt(sq, out=sq).transpose(2, 0, 1)


class LineBatch:
    """One kind of polyline of every frame of a batch, concatenated, with global indices.

    Parameters
    ----------
    xyz : sequence of numpy.ndarray, shape (N_f, 3) each
        Each frame's points, its lines one after the other.
    offsets : sequence of numpy.ndarray of int, shape (L_f + 1,) each
        Where each line of the frame starts in its ``xyz`` (and where the last ends).
    rank : sequence of numpy.ndarray of int, shape (L_f,) each
        Each line's precision (0 float16, 1 float32, 2 float64).

    Attributes
    ----------
    base : numpy.ndarray of int64, shape (F + 1,)
        Frame ``f``'s lines are ``base[f]:base[f + 1]`` of the batch.
    xyz : numpy.ndarray of float64, shape (N, 3)
    start, length : numpy.ndarray of int64, shape (L,)
        Each line's first point in ``xyz`` and its number of points.
    rank : numpy.ndarray of int, shape (L,)
    closed : numpy.ndarray of bool, shape (L,)
        Lines whose last point equals the first.
    """

    def __init__(self, xyz: Sequence[np.ndarray], offsets: Sequence[np.ndarray], rank: Sequence[np.ndarray]) -> None:
        counts = np.asarray([len(r) for r in rank], dtype=np.int64)
        self.base = np.concatenate(([0], np.cumsum(counts))).astype(np.int64)
        pt_base = np.concatenate(([0], np.cumsum([len(x) for x in xyz]))).astype(np.int64)
        # (upcast while concatenating: one pass, the same values as concatenating first)
        self.xyz = np.concatenate(list(xyz), dtype=np.float64) if len(xyz) else np.zeros((0, 3))
        if len(offsets):
            # Each frame's line starts, shifted by the points of the frames before it.
            starts = np.concatenate([o[:-1] for o in offsets]).astype(np.int64)
            self.start = starts + np.repeat(pt_base[:-1], counts)
            ends = np.concatenate([o[1:] for o in offsets]).astype(np.int64)
            self.length = ends - starts
        else:
            self.start = np.zeros(0, dtype=np.int64)
            self.length = np.zeros(0, dtype=np.int64)
        self.rank = np.concatenate(list(rank)) if len(rank) else np.zeros(0, np.int8)
        if len(self.start):
            self.closed = np.all(self.xyz[self.start] == self.xyz[self.start + self.length - 1], axis=1)
        else:
            self.closed = np.zeros(0, dtype=bool)

    @classmethod
    def of(cls, polylines: Sequence) -> "LineBatch":
        """The batch of one :class:`~olv2bench.frames.polylines.Polylines` a frame."""
        return cls([p.xyz for p in polylines], [p.offsets for p in polylines], [p.rank for p in polylines])

    @classmethod
    def lanes(cls, frames: Sequence) -> "LineBatch":
        """The batch of the lanes of :class:`~olv2bench.frames.frame.Frame` objects."""
        return cls([f.lanes.xyz for f in frames], [f.lanes.offsets for f in frames], [f.lanes.rank for f in frames])

    @classmethod
    def pair_lanes(cls, pairs: Sequence[Tuple[object, object]]) -> Tuple["LineBatch", "LineBatch"]:
        """The GT and the predicted lanes of ``(Frame, Frame)`` pairs."""
        return cls.lanes([g for g, _ in pairs]), cls.lanes([p for _, p in pairs])

    def points(self, idx: np.ndarray, n: int) -> np.ndarray:
        """The points of lines ``idx`` (all of ``n`` points), shape (K, n, 3)."""
        xyz = self.xyz
        if n < 1 or len(xyz) < n or xyz.ndim != 2:
            return xyz[self.start[idx][:, None] + np.arange(n)]
        # Every run of n points as a read-only view (N - n + 1, n, 3): one row a line start, taken in one gather
        # (the same values as indexing each point, several times faster).
        runs = np.lib.stride_tricks.as_strided(xyz, shape=(len(xyz) - n + 1, n, xyz.shape[1]),
                                               strides=(xyz.strides[0], xyz.strides[0], xyz.strides[1]),
                                               writeable=False)
        return runs[self.start[idx]]

    def ends(self) -> Tuple[np.ndarray, np.ndarray]:
        """The first and the last point of every line, shape (L, 3) each."""
        return self.xyz[self.start], self.xyz[self.start + self.length - 1]

    def relaxation(self) -> np.ndarray:
        """:func:`ego_relaxation` of every line, shape (L,)."""
        return ego_relaxation(self.xyz, np.append(self.start, len(self.xyz)), self.rank) if len(self.rank) else np.zeros(0)

    def boxes(self) -> Tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box of every line, ``(L, 3)`` lows and highs."""
        if not len(self.start):
            return np.zeros((0, 3)), np.zeros((0, 3))
        return np.minimum.reduceat(self.xyz, self.start, axis=0), np.maximum.reduceat(self.xyz, self.start, axis=0)


class FrameMatrices:
    """One ``(G_f, P_f)`` matrix a frame, all views of one buffer, so that pairs of many frames are written at once.

    Parameters
    ----------
    shapes : sequence of (int, int)
        ``(G_f, P_f)`` of each frame.
    fill : float
        The value of every entry not written.

    Attributes
    ----------
    mats : list of numpy.ndarray of float64, shape (G_f, P_f) each
    """

    def __init__(self, shapes: Sequence[Tuple[int, int]], fill: float) -> None:
        rows = np.array([g for g, _ in shapes], dtype=np.int64)
        self._width = np.array([p for _, p in shapes], dtype=np.int64)
        self._base = np.concatenate(([0], np.cumsum(rows * self._width)))
        self._flat = np.full(int(self._base[-1]), fill, dtype=np.float64)
        self.mats = [self._flat[self._base[f]:self._base[f + 1]].reshape(int(rows[f]), int(self._width[f]))
                     for f in range(len(rows))]

    def put(self, f: np.ndarray, i: np.ndarray, j: np.ndarray, values: np.ndarray) -> None:
        """Set entry ``(i[k], j[k])`` of frame ``f[k]``'s matrix to ``values[k]``, for every ``k``.

        Parameters
        ----------
        f, i, j : numpy.ndarray of int, shape (K,)
            Frame, row (GT) and column (prediction) of each entry.
        values : numpy.ndarray of float, shape (K,)
        """
        self._flat[self._base[f] + i * self._width[f] + j] = values


def lane_distance_matrix(
    gt, pred, prefilter_m: float = CHAMFER_PREFILTER_M, sentinel: float = SENTINEL_DISTANCE_M
) -> np.ndarray:
    """Relaxed Fréchet distances of every GT lane of a frame to every predicted lane.

    Parameters
    ----------
    gt, pred : Frame
    prefilter_m : float
        Pairs with relaxed Chamfer distance not below this keep ``sentinel``.
    sentinel : float

    Returns
    -------
    numpy.ndarray of float64, shape (G, P)
    """
    return lane_distance_matrices([(gt, pred)], prefilter_m, sentinel)[0]


def lane_distance_matrices(
    pairs, prefilter_m: float = CHAMFER_PREFILTER_M, sentinel: float = SENTINEL_DISTANCE_M
) -> List[np.ndarray]:
    """:func:`lane_distance_matrix` of many frames, batching the pairs of all frames.

    Parameters
    ----------
    pairs : sequence of (Frame, Frame)
        Ground truth and predictions of each frame.

    Returns
    -------
    list of numpy.ndarray, shape (G_f, P_f) each
    """
    matrices = FrameMatrices([(g.num_lanes, p.num_lanes) for g, p in pairs], sentinel)
    outs = matrices.mats
    limit = prefilter_m * (1.0 + LOWER_BOUND_MARGIN)
    if not pairs:
        return outs
    gl, pl = LineBatch.pair_lanes(pairs)  # global views of every frame's lanes
    g_base, g_xyz, g_start, g_len = gl.base, gl.xyz, gl.start, gl.length
    p_base, p_xyz, p_start, p_len = pl.base, pl.xyz, pl.start, pl.length
    r_all = gl.relaxation()
    (g_first, g_last), (p_first, p_last) = gl.ends(), pl.ends()
    closed_all = gl.closed

    # Both curves' first points are coupled, and so are their last points:
    # either distance is a lower bound of the Fréchet distance. A frame's
    # pairs are first cut on the first points' larger distance along x or y
    # (at most their distance, with a margin), then the survivors take the
    # exact bound.
    cheap = limit * (1.0 + LOWER_BOUND_MARGIN)
    cand_f, cand_g, cand_p = [], [], []
    for f, (g, p) in enumerate(pairs):
        if g.num_lanes == 0 or p.num_lanes == 0:
            continue
        gs, ge, ps, pe = g_base[f], g_base[f + 1], p_base[f], p_base[f + 1]
        gp, pp = g_first[gs:ge], p_first[ps:pe]
        apart = np.maximum(np.abs(gp[:, 0][:, None] - pp[:, 0][None, :]), np.abs(gp[:, 1][:, None] - pp[:, 1][None, :]))
        gi, pi = np.nonzero(r_all[gs:ge][:, None] * apart < cheap)
        cand_f.append(np.full(gi.size, f))
        cand_g.append(gi)
        cand_p.append(pi)
    if not cand_f:
        return outs
    cf, cg, cp = np.concatenate(cand_f), np.concatenate(cand_g), np.concatenate(cand_p)
    G_idx = g_base[cf] + cg
    P_idx = p_base[cf] + cp
    ends = []
    for g_end, p_end in ((g_first, p_first), (g_last, p_last)):
        d = g_end[G_idx] - p_end[P_idx]
        ends.append((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2])
    r = r_all[G_idx]
    near = (r * r) * np.maximum(ends[0], ends[1]) < limit * limit
    cf, cg, cp, G_idx, P_idx = cf[near], cg[near], cp[near], G_idx[near], P_idx[near]
    if cf.size == 0:
        return outs

    n_of, m_of = g_len[G_idx], p_len[P_idx]
    check_frame_work(pairs, cf, n_of * m_of, "lanes")
    key = n_of.astype(np.int64) * (int(m_of.max()) + 1) + m_of
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    g_cols = np.ascontiguousarray(g_xyz.T)  # (3, N): coordinates gathered pairs last
    p_cols = np.ascontiguousarray(p_xyz.T)
    for grp in np.split(order, bounds):
        n, m = int(n_of[grp[0]]), int(m_of[grp[0]])
        step = pair_batch(n * m)
        for lo in range(0, len(grp), step):
            sel = grp[lo : lo + step]
            pr = p_cols[:, p_start[P_idx[sel]][None, :] + np.arange(m)[:, None]]  # (3, m, K)
            r = r_all[G_idx[sel]]
            # Every GT point is coupled with some predicted point: the middle
            # GT point's distance to the nearest predicted point bounds too.
            dm = pr - g_cols[:, g_start[G_idx[sel]] + n // 2][:, None, :]
            mid = np.sqrt(np.min((dm[0] * dm[0] + dm[1] * dm[1]) + dm[2] * dm[2], axis=0))
            near_enough = r * mid < limit
            if not near_enough.all():
                sel, pr, r = sel[near_enough], pr[..., near_enough], r[near_enough]
                if not sel.size:
                    continue
            gt = g_cols[:, g_start[G_idx[sel]][None, :] + np.arange(n)[:, None]]  # (3, n, K)
            sq = _squared_distances(gt, pr)  # (m, n, K)
            vals = np.sqrt(_coupling(sq)) * r
            keep = vals < limit
            # Chamfer is a lower bound of Fréchet, so the kit's pre-filter only
            # matters where float rounding could put it above a distance that
            # is itself just below the threshold: check those pairs exactly.
            near = keep & (vals >= prefilter_m * (1.0 - PREFILTER_RECHECK_MARGIN))
            if near.any():
                c = np.ascontiguousarray(np.sqrt(sq[..., near]).transpose(2, 0, 1))  # (k, m, n)
                keep[near] = chamfer(c, closed_all[G_idx[sel][near]]) * r[near] < prefilter_m
            ks = sel[keep]
            matrices.put(cf[ks], cg[ks], cp[ks], vals[keep])
    return outs


def nearest_along(c: np.ndarray, axis: int) -> np.ndarray:
    """``c.min(axis=axis)`` of point distances ``(K, m, n)`` along axis 1 or 2.

    The minimum of a short axis as a loop of :func:`numpy.minimum` over its
    slices: the same values (a minimum does not depend on the order), a few
    times faster than numpy's reduction over an axis of ten.

    Parameters
    ----------
    c : numpy.ndarray of float64, shape (K, m, n)
        Point distances, pred rows and GT columns (:func:`pair_distances`).
    axis : int
        2: each predicted point's distance to the nearest GT point, shape
        (K, m); 1: each GT point's to the nearest predicted point, shape (K, n).

    Returns
    -------
    numpy.ndarray of float64
    """
    k = c.shape[axis]
    if k == 0 or k > 256:
        return c.min(axis=axis)
    part = c[:, 0] if axis == 1 else c[:, :, 0]
    out = part.copy()
    for j in range(1, k):
        np.minimum(out, c[:, j] if axis == 1 else c[:, :, j], out=out)
    return out


def chamfer(c: np.ndarray, closed: np.ndarray) -> np.ndarray:
    """Chamfer distance from point distances ``(K, m, n)`` (pred rows, GT columns).

    The mean of the two sides' mean nearest-point distances. A closed GT
    (first point equal to the last) drops its last point.

    Parameters
    ----------
    c : numpy.ndarray of float64, shape (K, m, n)
        Point distances (:func:`pair_distances`).
    closed : numpy.ndarray of bool, shape (K,)
        Which pairs' GT line drops its closing point.

    Returns
    -------
    numpy.ndarray of float64, shape (K,)
    """
    n = c.shape[2]
    out = np.empty(len(c))
    for flag in (False, True):
        sel = closed == flag
        if not sel.any():
            continue
        cc = c[sel][:, :, : n - 1] if flag and n > 1 else c[sel]
        out[sel] = (nearest_along(cc, 2).mean(axis=1) + nearest_along(cc, 1).mean(axis=1)) / 2
    return out


_INT = 3  # rank of a Python int in the emulated scalar maths


def _round(x: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """Round float64 values to the dtype of each entry's rank (0 f16, 1 f32)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.where(
            rank == 0,
            x.astype(np.float16).astype(np.float64),
            np.where(rank == 1, x.astype(np.float32).astype(np.float64), x),
        )


def _promote(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Legacy (numpy < 2) result rank of a binary op on two scalars."""
    both_int = (a == _INT) & (b == _INT)
    one_int = (a == _INT) ^ (b == _INT)
    return np.where(both_int, _INT, np.where(one_int, 2, np.maximum(a, b)))


def _te_distance_float32(gt_boxes: np.ndarray, pred_boxes: np.ndarray) -> np.ndarray:
    """:func:`te_distance_matrix` when every box is float32 (the common case).

    All intermediates are then float32, except where a side is negative: the
    kit's ``max(side, 0)`` returns a Python 0, the intersection is a float64
    zero and the distance exactly 1.
    """
    g = gt_boxes.astype(np.float32)
    p = pred_boxes.astype(np.float32)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        w = np.minimum(p[None, :, 1, 0], g[:, None, 1, 0]) - np.maximum(p[None, :, 0, 0], g[:, None, 0, 0])
        h = np.minimum(p[None, :, 1, 1], g[:, None, 1, 1]) - np.maximum(p[None, :, 0, 1], g[:, None, 0, 1])
        inter = w * h
        p_area = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1])
        g_area = (g[:, 1, 0] - g[:, 0, 0]) * (g[:, 1, 1] - g[:, 0, 1])
        union = (p_area[None, :] + g_area[:, None]) - inter
        ratio = inter / union
    out = 1.0 - ratio.astype(np.float64)
    out[(w < 0) | (h < 0)] = 1.0
    return out


def float16_area_overflow(boxes: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """Which float16 boxes have an area that overflows float16 (the kit's IoU then fails).

    Parameters
    ----------
    boxes : numpy.ndarray, shape (T, 2, 2)
    rank : numpy.ndarray of int, shape (T,)

    Returns
    -------
    numpy.ndarray of bool, shape (T,)
    """
    half = np.asarray(rank) == 0
    if not half.any():
        return np.zeros(len(half), dtype=bool)
    with np.errstate(over="ignore"):
        b = boxes.astype(np.float16)
        area = (b[:, 1, 0] - b[:, 0, 0]) * (b[:, 1, 1] - b[:, 0, 1])
    return half & ~np.isfinite(area)


def te_distance_matrix(
    gt_boxes: np.ndarray, gt_rank: np.ndarray, pred_boxes: np.ndarray, pred_rank: np.ndarray
) -> np.ndarray:
    """``1 - IoU`` of every GT box with every predicted box.

    The official kit computes this with numpy scalars, so every intermediate
    takes the precision of its operands under numpy's legacy promotion rules
    (a float16 predicted area above 65,504 px^2 overflows; ``inf - inf`` gives
    NaN). This function reproduces that, vectorised.

    Parameters
    ----------
    gt_boxes : numpy.ndarray, shape (G, 2, 2)
    gt_rank : numpy.ndarray of int, shape (G,)
        Precision of each GT box: 0 float16, 1 float32, 2 float64.
    pred_boxes : numpy.ndarray, shape (P, 2, 2)
    pred_rank : numpy.ndarray of int, shape (P,)

    Returns
    -------
    numpy.ndarray of float64, shape (G, P)
    """
    G, P = len(gt_boxes), len(pred_boxes)
    if G == 0 or P == 0:
        return np.full((G, P), SENTINEL_DISTANCE_M, dtype=np.float64)
    if (np.asarray(gt_rank) == 1).all() and (np.asarray(pred_rank) == 1).all():
        return _te_distance_float32(gt_boxes, pred_boxes)
    gr = np.broadcast_to(np.asarray(gt_rank, np.int64)[:, None], (G, P))
    pr = np.broadcast_to(np.asarray(pred_rank, np.int64)[None, :], (G, P))

    def corner(a: int, b: int):
        return (
            np.broadcast_to(gt_boxes[:, a, b][:, None], (G, P)),
            np.broadcast_to(pred_boxes[:, a, b][None, :], (G, P)),
        )

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        sides = []
        for axis in (0, 1):
            g_lo, p_lo = corner(0, axis)
            g_hi, p_hi = corner(1, axis)
            # Python's max(pred, gt) / min(pred, gt): the first argument wins ties.
            take_g_lo = g_lo > p_lo
            lo, lo_r = np.where(take_g_lo, g_lo, p_lo), np.where(take_g_lo, gr, pr)
            take_g_hi = g_hi < p_hi
            hi, hi_r = np.where(take_g_hi, g_hi, p_hi), np.where(take_g_hi, gr, pr)
            w_r = _promote(hi_r, lo_r)
            w = _round(hi - lo, w_r)
            neg = 0 > w
            sides.append((np.where(neg, 0.0, w), np.where(neg, _INT, w_r)))
        (w, w_r), (h, h_r) = sides
        inter_r = _promote(w_r, h_r)
        inter = _round(w * h, inter_r)

        def area(boxes: np.ndarray, rank: np.ndarray) -> np.ndarray:
            dx = _round(boxes[:, 1, 0] - boxes[:, 0, 0], rank)
            dy = _round(boxes[:, 1, 1] - boxes[:, 0, 1], rank)
            return _round(dx * dy, rank)

        p_area = np.broadcast_to(area(pred_boxes, np.asarray(pred_rank))[None, :], (G, P))
        g_area = np.broadcast_to(area(gt_boxes, np.asarray(gt_rank))[:, None], (G, P))
        s_r = np.maximum(pr, gr)
        s = _round(p_area + g_area, s_r)
        union_r = _promote(s_r, inter_r)
        union = _round(s - inter, union_r)
        ratio = _round(inter / union, _promote(inter_r, union_r))
    return 1.0 - ratio


def nearest_gt_lanes(pairs, lane_dists, prefilter_m: float = CHAMFER_PREFILTER_M,
                     sentinel: float = SENTINEL_DISTANCE_M) -> List[np.ndarray]:
    """For every predicted lane, the GT lane of its frame nearest by relaxed Fréchet distance.

    The distance is the one of SMERF's intersection split: ``r_g * Fréchet``
    where the relaxed Chamfer distance (the GT's last point kept, as in the
    v1.0 kit) is below ``prefilter_m``, ``sentinel`` elsewhere; the nearest is
    its ``argmin`` (the first GT lane on ties, and where every entry is the
    sentinel). Columns of ``lane_dists`` with a value below the sentinel are
    decided by it (no other pair can be nearer: pruned pairs are provably
    farther). In the other columns every pair whose Chamfer distance can be
    under the gate gets its exact Fréchet distance; the others are skipped by
    two lower bounds of Chamfer (the distance between the lanes' bounding
    boxes, then each point's distance to the other lane's box, averaged as
    Chamfer averages).

    Parameters
    ----------
    pairs : sequence of (Frame, Frame)
    lane_dists : sequence of numpy.ndarray, shape (G_f, P_f) each
        :func:`lane_distance_matrices` of ``pairs``.

    Returns
    -------
    list of numpy.ndarray of int64, shape (P_f,) each
        Empty where the frame has no GT lane.
    """
    outs: List[np.ndarray] = []
    limit = prefilter_m * (1.0 + LOWER_BOUND_MARGIN)
    if not pairs:
        return outs
    gl, pl = LineBatch.pair_lanes(pairs)
    g_base, g_xyz, g_start, g_len = gl.base, gl.xyz, gl.start, gl.length
    p_base, p_xyz, p_start, p_len = pl.base, pl.xyz, pl.start, pl.length
    if len(g_start) and len(p_start):
        r_all = gl.relaxation()
        (g_lo, g_hi), (p_lo, p_hi) = gl.boxes(), pl.boxes()
        g_pieces, p_pieces = _piece_boxes(g_xyz, g_start, g_len), _piece_boxes(p_xyz, p_start, p_len)
    todo_f, todo_g, todo_p = [], [], []
    for f, d in enumerate(lane_dists):
        G, P = d.shape
        if G == 0:
            outs.append(np.zeros(0, dtype=np.int64))
            continue
        outs.append(np.argmin(d, axis=0).astype(np.int64) if P else np.zeros(0, dtype=np.int64))
        open_cols = np.flatnonzero((d >= sentinel).all(axis=0)) if P else np.zeros(0, dtype=np.int64)
        if not open_cols.size:
            continue
        gs, ge, pc = g_base[f], g_base[f + 1], p_base[f] + open_cols
        # Chamfer >= the distance between the two lanes' bounding boxes.
        box = _box_gap(g_lo[gs:ge, None, :], g_hi[gs:ge, None, :], p_lo[None, pc], p_hi[None, pc])
        gi, ci = np.nonzero(r_all[gs:ge, None] * box < limit)
        todo_f.append(np.full(gi.size, f))
        todo_g.append(gs + gi)
        todo_p.append(pc[ci])
    if not todo_f:
        return outs
    cf, cg, cp = np.concatenate(todo_f), np.concatenate(todo_g), np.concatenate(todo_p)
    # Each term of Chamfer is a mean over one lane's points of their distance to the other
    # lane: at least the mean distance of its pieces' boxes to the other lane's box.
    to_g = _box_gap(p_pieces[0][cp], p_pieces[1][cp], g_lo[cg][:, None], g_hi[cg][:, None])  # (K, k)
    to_p = _box_gap(g_pieces[0][cg], g_pieces[1][cg], p_lo[cp][:, None], p_hi[cp][:, None])
    bound = (np.einsum("kj,kj->k", to_g, p_pieces[2][cp]) + np.einsum("kj,kj->k", to_p, g_pieces[2][cg])) / 2
    near = r_all[cg] * bound < limit
    cf, cg, cp = cf[near], cg[near], cp[near]
    if not cf.size:
        return outs
    vals = np.full(cf.size, sentinel)
    hit = np.zeros(cf.size, dtype=bool)
    # Lanes of one point count (the usual case) are gathered as whole blocks.
    g_uniform = g_xyz.reshape(len(g_len), -1, 3) if len(g_len) and (g_len == g_len[0]).all() else None
    p_uniform = p_xyz.reshape(len(p_len), -1, 3) if len(p_len) and (p_len == p_len[0]).all() else None
    n_of, m_of = g_len[cg], p_len[cp]
    key = n_of * (int(m_of.max()) + 1) + m_of
    order = np.argsort(key, kind="stable")
    for grp in np.split(order, np.flatnonzero(np.diff(key[order])) + 1):
        n, m = int(n_of[grp[0]]), int(m_of[grp[0]])
        step = pair_batch(n * m)
        for lo in range(0, len(grp), step):
            sel = grp[lo : lo + step]
            gl, pl = cg[sel], cp[sel]
            gt = g_uniform[gl] if g_uniform is not None else g_xyz[g_start[gl][:, None] + np.arange(n)]
            pr = p_uniform[pl] if p_uniform is not None else p_xyz[p_start[pl][:, None] + np.arange(m)]
            r = r_all[gl]
            # Each point is at least as far from the other lane as from its box.
            bound = (_mean_box_distance(pr, g_lo[gl], g_hi[gl]) + _mean_box_distance(gt, p_lo[pl], p_hi[pl])) / 2
            near = r * bound < limit
            if not near.any():
                continue
            sel, gt, pr, r = sel[near], gt[near], pr[near], r[near]
            c = pair_distances(gt, pr)
            gate = chamfer(c, np.zeros(len(sel), dtype=bool)) * r < prefilter_m
            if gate.any():
                vals[sel[gate]] = discrete_frechet(c[gate]) * r[gate]
                hit[sel[gate]] = True
    for f in np.unique(cf[hit]).tolist():
        mine = hit & (cf == f)
        g, p = pairs[f]
        cols = np.unique(cp[mine] - p_base[f])
        block = np.full((g.num_lanes, len(cols)), sentinel)
        block[cg[mine] - g_base[f], np.searchsorted(cols, cp[mine] - p_base[f])] = vals[mine]
        outs[f][cols] = np.argmin(block, axis=0)
    return outs


def _mean_box_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Mean distance of each curve's points ``(K, n, 3)`` to a box ``lo, hi`` ``(K, 3)``; shape (K,)."""
    d = np.clip(points, lo[:, None, :], hi[:, None, :])
    np.subtract(points, d, out=d)
    return np.sqrt(np.einsum("kni,kni->kn", d, d)).mean(axis=1)


#: Pieces a lane is cut into for the box bounds of :func:`nearest_gt_lanes`.
_PIECES = 4


def _piece_boxes(xyz: np.ndarray, start: np.ndarray, length: np.ndarray):
    """Bounding boxes of each lane's ``_PIECES`` consecutive pieces, with each piece's share of the points.

    Returns
    -------
    lo, hi : numpy.ndarray, shape (L, _PIECES, 3)
    weight : numpy.ndarray, shape (L, _PIECES)
        Points in the piece divided by points in the lane (0 for an empty piece).
    """
    cuts = start[:, None] + (np.arange(_PIECES + 1)[None, :] * length[:, None]) // _PIECES  # (L, k + 1)
    first = cuts[:, :-1].reshape(-1)
    lo = np.minimum.reduceat(xyz, first, axis=0).reshape(len(start), _PIECES, 3)
    hi = np.maximum.reduceat(xyz, first, axis=0).reshape(len(start), _PIECES, 3)
    return lo, hi, np.diff(cuts, axis=1) / length[:, None]


def _box_gap(lo_a, hi_a, lo_b, hi_b) -> np.ndarray:
    """Distance between boxes (broadcast over leading axes; last axis the 3 coordinates)."""
    gap = np.maximum(lo_a - hi_b, lo_b - hi_a)
    np.maximum(gap, 0.0, out=gap)
    gap *= gap
    return np.sqrt((gap[..., 0] + gap[..., 1]) + gap[..., 2])

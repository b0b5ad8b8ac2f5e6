"""Distances between ground truth and predictions, all pairs of a frame at once.

* :func:`ego_relaxation` — the factor ``r_g = max(0.5, 1 - 0.005 e_g)``;
* :func:`lane_distance_matrix` — ``LD[g, p] = r_g * Fréchet(g, p)`` where the
  relaxed Chamfer pre-filter passes, else the sentinel;
* :func:`te_distance_matrix` — ``1 - IoU`` of traffic-element boxes, in the
  precision the official kit computes it.

Pairs whose relaxed Fréchet distance is provably at least the pre-filter
threshold keep the sentinel without being computed: a distance of 3 m or more
can match at no threshold, and the arg-min of a column that matters is always
below it, so no number changes (see the spec).
"""

from __future__ import annotations

from typing import Dict, List, Sequence, Tuple

import numpy as np

__all__ = ["ego_relaxation", "lane_distance_matrix", "te_distance_matrix", "discrete_frechet"]

#: Lower bounds are compared with this relative margin, so float rounding of a
#: bound can never prune a pair that the kit would keep.
_MARGIN = 1e-9
#: Pairs per vectorised Fréchet batch (bounds the working memory).
_CHUNK = 8192


def ego_relaxation(lane_points: Sequence[np.ndarray]) -> np.ndarray:
    """Relaxation factor of each ground-truth lane.

    The minimum distance to the ego origin is taken in the lane's own dtype,
    as ``scipy.spatial.distance.euclidean`` does in the kit; the factor is
    then computed in float64.

    Parameters
    ----------
    lane_points : sequence of numpy.ndarray, each of shape (n_i, 3)

    Returns
    -------
    numpy.ndarray of float64, shape (G,)
    """
    out = np.empty(len(lane_points), dtype=np.float64)
    for g, pts in enumerate(lane_points):
        if pts.dtype == np.float64:
            norms = np.sqrt(np.sum(pts * pts, axis=1))
        else:
            # float32 and float16 norms: squares summed in float32, then
            # rounded to the lane's dtype and square-rooted there.
            p32 = pts.astype(np.float32)
            sq = (p32[:, 0] * p32[:, 0] + p32[:, 1] * p32[:, 1]) + p32[:, 2] * p32[:, 2]
            norms = np.sqrt(sq.astype(pts.dtype))
        out[g] = max(0.5, 1.0 - 5e-3 * float(norms.min()))
    return out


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
    if c.shape[1] > c.shape[2]:
        c = np.swapaxes(c, 1, 2)  # the recurrence is symmetric; run over the shorter side
    K, m, n = c.shape
    if K == 0:
        return np.zeros(0)
    # Skew so that anti-diagonal k (cells i + j = k) is row k: s[:, k, i] = c[:, i, k - i].
    ii, jj = np.meshgrid(np.arange(m), np.arange(n), indexing="ij")
    s = np.full((K, m + n - 1, m), np.inf)
    s[:, ii + jj, ii] = c
    inf_col = np.full((K, 1), np.inf)
    prev2 = np.full((K, m), np.inf)
    prev1 = s[:, 0, :].copy()
    for k in range(1, m + n - 1):
        up = np.concatenate((inf_col, prev1[:, :-1]), axis=1)  # cell (i-1, j)
        diag = np.concatenate((inf_col, prev2[:, :-1]), axis=1)  # cell (i-1, j-1)
        cur = np.maximum(s[:, k, :], np.minimum(np.minimum(prev1, up), diag))
        prev2, prev1 = prev1, cur
    return prev1[:, m - 1]


def _pair_distances(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """Point distances ``(K, m, n)`` between pred (rows) and GT (columns)."""
    d = pred[:, :, None, :] - gt[:, None, :, :]
    return np.sqrt((d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2])


def lane_distance_matrix(
    gt_lanes: Sequence[np.ndarray],
    pred_lanes: Sequence[np.ndarray],
    relaxation: np.ndarray,
    prefilter_m: float = 3.0,
    sentinel: float = 1024.0,
) -> np.ndarray:
    """Relaxed Fréchet distances of every GT lane to every predicted lane.

    Parameters
    ----------
    gt_lanes : sequence of numpy.ndarray, each of shape (n_g, 3)
    pred_lanes : sequence of numpy.ndarray, each of shape (m_p, 3)
    relaxation : numpy.ndarray, shape (G,)
        From :func:`ego_relaxation`.
    prefilter_m : float
        Pairs with relaxed Chamfer distance not below this keep ``sentinel``.
    sentinel : float

    Returns
    -------
    numpy.ndarray of float64, shape (G, P)
    """
    G, P = len(gt_lanes), len(pred_lanes)
    out = np.full((G, P), sentinel, dtype=np.float64)
    if G == 0 or P == 0:
        return out
    g64 = [np.asarray(x, dtype=np.float64) for x in gt_lanes]
    p64 = [np.asarray(x, dtype=np.float64) for x in pred_lanes]
    g_ends = np.stack([np.stack((x[0], x[-1])) for x in g64])  # (G, 2, 3)
    p_ends = np.stack([np.stack((x[0], x[-1])) for x in p64])
    d = g_ends[:, None, :, :] - p_ends[None, :, :, :]
    bound = np.sqrt(np.max(np.sum(d * d, axis=-1), axis=-1))  # (G, P), <= Fréchet
    limit = prefilter_m * (1.0 + _MARGIN)
    gi, pi = np.nonzero(relaxation[:, None] * bound < limit)
    if gi.size == 0:
        return out
    g_n = np.array([len(x) for x in g64])
    p_n = np.array([len(x) for x in p64])
    closed = np.array([bool((x[0] == x[-1]).all()) for x in g64])
    groups: Dict[Tuple[int, int], List[int]] = {}
    keys = list(zip(g_n[gi].tolist(), p_n[pi].tolist()))
    for idx, key in enumerate(keys):
        groups.setdefault(key, []).append(idx)
    for (n, m), members in groups.items():
        sel = np.asarray(members)
        for lo in range(0, len(sel), _CHUNK):
            chunk = sel[lo : lo + _CHUNK]
            cg, cp = gi[chunk], pi[chunk]
            gt = np.stack([g64[g] for g in cg])
            pr = np.stack([p64[p] for p in cp])
            c = _pair_distances(gt, pr)  # (K, m, n)
            r = relaxation[cg]
            # Relaxed Chamfer pre-filter, dropping a closed GT's repeated last point.
            cl = closed[cg]
            col_min = c.min(axis=1)  # (K, n): per GT point
            if cl.any() and n > 1:
                cmask = np.where(cl[:, None, None], np.arange(n)[None, None, :] < n - 1, True)
                c_ch = np.where(cmask, c, np.inf)
                dist_pred = c_ch.min(axis=2).mean(axis=1)
                n_eff = np.where(cl, n - 1, n)
                dist_gt = np.where(cmask[:, 0, :], col_min, 0.0).sum(axis=1) / n_eff
                dist_gt = np.where(cl, dist_gt, col_min.mean(axis=1))
            else:
                dist_pred = c.min(axis=2).mean(axis=1)
                dist_gt = col_min.mean(axis=1)
            chamfer = (dist_pred + dist_gt) / 2
            keep = chamfer * r < prefilter_m
            # Hausdorff distance is a lower bound of Fréchet: prune further.
            haus = np.maximum(c.min(axis=2).max(axis=1), col_min.max(axis=1))
            keep &= r * haus < limit
            if not keep.any():
                continue
            fre = discrete_frechet(c[keep])
            out[cg[keep], cp[keep]] = fre * r[keep]
    # Entries at or above the pre-filter can never match; keep them comparable.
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
        return np.ones((G, P), dtype=np.float64) * 1024.0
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

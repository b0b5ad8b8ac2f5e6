"""Per-frame topology evidence: per-vertex average precisions of one frame.

For a GT adjacency ``A (R, C)`` and a scored matrix ``S (R, C)`` built from the
matched predictions, every row (and, in a second call on the transposes, every
column) gets an average precision over the entries of ``S`` strictly above the
edge-confidence threshold, ranked by descending score. The protocols differ
only in which matches build ``S`` and how unmatched entries are filled; both
are in :func:`frame_topology`.
"""

from __future__ import annotations

import math
from typing import Dict, List, Sequence, Tuple

import numpy as np

from . import kitsort
from .config import Protocol
from .kitsort import TieOrder

__all__ = ["VertexAPs", "vertex_aps", "scored_matrix", "confidence_cuts", "frame_topology"]

_EPS32 = float(np.finfo(np.float32).eps)
#: Weak false edge of protocol v1.1: ``0.5 + float32 eps`` (computed in float64).
WEAK_FILL = 0.5 + _EPS32


class VertexAPs:
    """Sum, count and kind of a batch of per-vertex APs.

    ``nontrivial`` records whether any value came from the ranking formula
    (a float64 in the kit) rather than the constant 0 or 1 (float32 there),
    which decides the precision of the kit's mean.
    """

    __slots__ = ("total", "count", "nontrivial")

    def __init__(self, total: float = 0.0, count: int = 0, nontrivial: bool = False) -> None:
        self.total = total
        self.count = count
        self.nontrivial = nontrivial

    def add_values(self, values: np.ndarray, nontrivial: bool) -> None:
        self.total = math.fsum((self.total, math.fsum(values.tolist())))
        self.count += int(values.size)
        self.nontrivial = self.nontrivial or nontrivial

    def add(self, other: "VertexAPs") -> None:
        self.total = math.fsum((self.total, other.total))
        self.count += other.count
        self.nontrivial = self.nontrivial or other.nontrivial

    def as_tuple(self) -> Tuple[float, int, bool]:
        return (self.total, self.count, self.nontrivial)


def vertex_aps(
    gt: np.ndarray, scores: np.ndarray, threshold: float, tie_order: TieOrder
) -> Tuple[np.ndarray, bool]:
    """Average precision of every row.

    Parameters
    ----------
    gt : numpy.ndarray of bool, shape (R, C)
        GT neighbours of each row.
    scores : numpy.ndarray of float64, shape (R, C)
        Scored neighbours; entries ``> threshold`` count as predicted.
    threshold : float
    tie_order : TieOrder

    Returns
    -------
    aps : numpy.ndarray of float64, shape (R,)
        1 where a row has neither GT nor predicted neighbours, 0 where it has
        only one of them, else ``sum_k P_k rel_k / |N|`` with float32 precisions.
    nontrivial : bool
        Whether any row used the ranking formula.
    """
    R, C = gt.shape
    aps = np.zeros(R, dtype=np.float64)
    if R == 0:
        return aps, False
    pred = scores > threshold
    n_pred = pred.sum(axis=1)
    n_gt = gt.sum(axis=1)
    aps[(n_pred == 0) & (n_gt == 0)] = 1.0
    rows = np.flatnonzero((n_pred > 0) & (n_gt > 0))
    if rows.size == 0:
        return aps, False
    sub_pred, sub_gt = pred[rows], gt[rows]
    keys = np.where(sub_pred, -scores[rows], np.inf)
    order = np.argsort(keys, axis=1, kind="stable")
    rel = np.take_along_axis(sub_gt & sub_pred, order, axis=1)
    if tie_order is TieOrder.KIT:
        sk = np.take_along_axis(keys, order, axis=1)
        mixed = ((sk[:, 1:] == sk[:, :-1]) & (rel[:, 1:] != rel[:, :-1]) & np.isfinite(sk[:, 1:])).any(axis=1)
        mixed &= n_pred[rows] > 16  # up to 16 entries numpy's sort is an insertion sort: stable
        if mixed.any():
            rel = rel.copy()
            _rerank_kit(rel, sub_gt, sub_pred, scores[rows], np.flatnonzero(mixed))
    relf = rel.astype(np.float32)
    tp = np.cumsum(relf, axis=1, dtype=np.float32)
    k = np.arange(1, C + 1, dtype=np.float32)
    prec = tp / k
    num = np.sum(prec * relf, axis=1, dtype=np.float32)
    aps[rows] = num.astype(np.float64) / n_gt[rows]
    return aps, True


def _rerank_kit(rel, sub_gt, sub_pred, scores, which) -> None:
    """Recompute the relevance order of rows ``which`` in kit order."""
    vals, offs, cols = [], [0], []
    for r in which:
        c = np.flatnonzero(sub_pred[r])
        cols.append(c)
        vals.append(-scores[r, c])
        offs.append(offs[-1] + len(c))
    perm = kitsort.segmented_argsort(np.concatenate(vals), np.asarray(offs))
    allcols = np.concatenate(cols)
    for n, r in enumerate(which):
        lo, hi = offs[n], offs[n + 1]
        ranked = allcols[perm[lo:hi]]
        rel[r, :] = False
        rel[r, : hi - lo] = sub_gt[r, ranked]


def scored_matrix(
    gt: np.ndarray,
    pred_matrix: np.ndarray,
    row_gt: np.ndarray,
    row_pred: np.ndarray,
    col_gt: np.ndarray,
    col_pred: np.ndarray,
    fill_weak: bool,
) -> np.ndarray:
    """Build ``S`` from matched rows and columns, filling the rest.

    Parameters
    ----------
    gt : numpy.ndarray of float64, shape (R, C)
        GT 0/1 adjacency.
    pred_matrix : numpy.ndarray, shape (P_rows, P_cols)
        Predicted edge confidences.
    row_gt, row_pred : numpy.ndarray of int, shape (M,)
        Matched GT rows and the predictions matched to them.
    col_gt, col_pred : numpy.ndarray of int, shape (N,)
    fill_weak : bool
        v1.1 fills unmatched entries with ``(1 - GT) * (0.5 + eps)``; v1.0
        with ``1 - GT``.
    """
    S = (1.0 - gt) * WEAK_FILL if fill_weak else 1.0 - gt
    if row_gt.size and col_gt.size:
        S[row_gt[:, None], col_gt[None, :]] = pred_matrix[row_pred][:, col_pred]
    return S


def _closest_observation_index(n: int) -> np.ndarray:
    """numpy 1.2x ``percentile(method='closest_observation')`` positions."""
    q = np.true_divide(np.arange(10, 101, 10), 100)
    index = (n * q) - 1 - 0.5
    prev = np.floor(index)
    gamma = index - prev
    res = np.where((gamma == 0) & (prev % 2 == 0), prev, prev + 1).astype(np.int64)
    res[res < 0] = 0
    return res


def confidence_cuts(conf: np.ndarray, order: np.ndarray, tp: np.ndarray, n_gt: int) -> np.ndarray:
    """The ten v1.0 confidence cuts of one frame.

    Parameters
    ----------
    conf : numpy.ndarray, shape (P,), P >= 1
    order : numpy.ndarray of int, shape (P,)
        Descending-confidence order (the matching order).
    tp : numpy.ndarray of bool, shape (P,)
    n_gt : int

    Returns
    -------
    numpy.ndarray, shape (10,)
        Cut r is the sorted confidence at the last position whose recall
        equals the closest-observation recall percentile ``10 (r + 1)``.
    """
    sorted_conf = conf[order]
    tps = np.cumsum(tp[order].astype(np.float32), dtype=np.float32)
    recall = tps / np.float32(max(n_gt, _EPS32))
    taken = recall[_closest_observation_index(len(recall))]
    # Recall never decreases: the last position holding a value is found by bisection.
    last = np.searchsorted(recall, taken, side="right") - 1
    return sorted_conf[last]


def frame_topology(
    protocol: Protocol,
    gt_lclc: np.ndarray,
    gt_lcte: np.ndarray,
    pred_lclc: np.ndarray,
    pred_lcte: np.ndarray,
    lane_conf: np.ndarray,
    lane_order: np.ndarray,
    lane_tp: Sequence[np.ndarray],
    lane_match: Sequence[np.ndarray],
    n_gt_lanes: int,
    te_conf: np.ndarray,
    te_order: np.ndarray,
    te_tp: np.ndarray,
    te_match: np.ndarray,
    n_gt_te: int,
    threshold: float,
    tie_order: TieOrder,
) -> Tuple[VertexAPs, VertexAPs]:
    """TOP_ll and TOP_lt evidence of one frame under one protocol.

    The kit collects per-vertex APs for every lane threshold (and, in v1.0,
    every one of the ten confidence cuts); many of those combinations select
    the same matches, so each distinct matched set is scored once and its
    APs counted as often as the kit counts them.

    Returns
    -------
    (VertexAPs, VertexAPs)
        The per-vertex APs of the frame for TOP_ll and for TOP_lt.
    """
    ll, lt = VertexAPs(), VertexAPs()
    lclc_on = 0 not in gt_lclc.shape
    lcte_on = 0 not in gt_lcte.shape
    if not (lclc_on or lcte_on):
        return ll, lt
    weak = protocol is Protocol.V1_1
    # (lane keep mask, lane threshold index, te keep mask), one per combination the kit visits.
    combos: List[Tuple[np.ndarray, int, np.ndarray]] = []
    if weak:
        combos = [(lane_tp[t], t, te_tp) for t in range(len(lane_tp))]
    else:
        lane_cuts = [
            confidence_cuts(lane_conf, lane_order, lane_tp[t], n_gt_lanes) if len(lane_conf) else None
            for t in range(len(lane_tp))
        ]
        te_cuts = confidence_cuts(te_conf, te_order, te_tp, n_gt_te) if len(te_conf) else None
        for r in range(10):
            keep_te = te_tp & (te_conf >= te_cuts[r]) if te_cuts is not None else te_tp
            for t in range(len(lane_tp)):
                cut = lane_cuts[t]
                combos.append((lane_tp[t] & (lane_conf >= cut[r]) if cut is not None else lane_tp[t], t, keep_te))
    if lclc_on:
        _score_combos(ll, gt_lclc, pred_lclc, [(k, t, None) for k, t, _ in combos], lane_match, None, weak,
                      threshold, tie_order)
    if lcte_on:
        _score_combos(lt, gt_lcte, pred_lcte, combos, lane_match, te_match, weak, threshold, tie_order)
    return ll, lt


def _score_combos(target, gt, pred_matrix, combos, lane_match, te_match, weak, threshold, tie_order) -> None:
    """Per-vertex APs (rows, then columns) of every combination, scored once per distinct one."""
    distinct: Dict[Tuple[bytes, bytes, bytes], int] = {}
    mult: List[int] = []
    mats: List[np.ndarray] = []
    for keep_l, t, keep_t in combos:
        lg, lp = lane_match[t][keep_l], np.flatnonzero(keep_l)
        key = (lg.tobytes(), lp.tobytes(), b"" if keep_t is None else keep_t.tobytes())
        if key in distinct:
            mult[distinct[key]] += 1
            continue
        distinct[key] = len(mats)
        mult.append(1)
        if keep_t is None:
            S = scored_matrix(gt, pred_matrix, lg, lp, lg, lp, weak)
        else:
            S = scored_matrix(gt, pred_matrix, lg, lp, te_match[keep_t], np.flatnonzero(keep_t), weak)
        mats.append(S)
    R, C = gt.shape
    n = len(mats)
    width = max(R, C)
    gt_b = gt.astype(bool)
    # Rows of every S, then columns of every S, padded to one width with
    # entries that are neither GT nor predicted (they change no AP).
    all_gt = np.zeros((n * (R + C), width), dtype=bool)
    all_s = np.zeros((n * (R + C), width), dtype=np.float64)
    stack = np.stack(mats)
    all_gt[: n * R, :C] = np.tile(gt_b, (n, 1))
    all_gt[n * R :, :R] = np.tile(gt_b.T, (n, 1))
    all_s[: n * R, :C] = stack.reshape(n * R, C)
    all_s[n * R :, :R] = stack.transpose(0, 2, 1).reshape(n * C, R)
    aps, nontrivial = vertex_aps(all_gt, all_s, threshold, tie_order)
    counts = np.concatenate([np.repeat(mult, R), np.repeat(mult, C)])
    target.add_values(np.repeat(aps, counts), nontrivial)

"""TOP_ll and TOP_lt: topology scores, and the one place where the protocols differ.

TOP_ll scores the lane-lane adjacency, TOP_lt the lane-traffic-element
adjacency. For a GT adjacency ``A (R, C)`` and a scored matrix ``S (R, C)``
built from the matched predictions (``matching.py``: the matches DET uses),
every row and every column of ``S`` gets an average precision over its entries
strictly above the edge-confidence threshold, ranked by descending score.
TOP is the mean of all these per-vertex APs over every frame, lane threshold
and (v1.0) confidence cut (``docs/metrics.md``).

The pipeline in this module:

* :func:`frame_sides` finds, for one frame, the prediction matched to each GT
  vertex and the predicted topology in GT index space (shared by the protocols);
* :func:`_kept_masks` says which GT vertices keep their match in each matrix
  ``S`` the kit scores (the protocol's own step);
* :func:`top_evidence` counts the per-vertex APs of every row and column of
  every ``S`` of a batch of frames in a few vectorised passes, ranking
  (:func:`vertex_aps`) only the rows whose AP is not a constant;
* :func:`frames_top` runs it on a batch of centerline frames for each
  protocol asked (the per-frame evidence keeps the sums);
* :func:`top_scores` turns the sums of all frames into TOP_ll and TOP_lt.

How the protocols differ (:data:`RULES`, used by :func:`_kept_masks` and :func:`_term_batch`, and
:func:`top_scores`):

* **v1.1** scores one ``S`` per lane threshold. An entry between vertices
  that are not both matched scores ``(1 - A) * (0.5 + eps)``
  (:data:`~olv2bench.constants.WEAK_FALSE_EDGE`): a false edge just above the
  threshold, so a missed GT vertex costs precision as well as recall.
* **v1.0** scores ten ``S`` per lane threshold, one per confidence cut (the
  recall percentiles 10, 20, ..., 100 of the frame's predictions, see
  :func:`confidence_cuts`): only matched predictions at or above the cut keep
  their vertices. An entry between vertices that are not both kept scores
  ``1 - A``: missed GT edges score 0 (never predicted), absent ones 1 (a
  strong false edge).
* Where no frame has GT topology of a kind, the v1.0 kit crashes; both
  protocols score that term 0 here (with a warning).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import TYPE_CHECKING, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from ..constants import FLOAT32_EPS, KIT_INSERTION_SORT_MAX, NUM_CONFIDENCE_CUTS, WEAK_FALSE_EDGE, Protocol, TieOrder
from . import kitsort

if TYPE_CHECKING:  # pragma: no cover
    from ..config import EvalConfig
    from ..frames.frame import Frame
    from .evidence import FrameEvidence
    from .matching import FrameMatches

__all__ = [
    "RULES",
    "ProtocolRules",
    "VertexAPs",
    "vertex_aps",
    "confidence_cuts",
    "frames_top",
    "TopInputs",
    "top_evidence",
    "FrameSides",
    "frame_sides",
    "TopScores",
    "top_scores",
    "top_mean",
    "combine_top",
    "FrameTop",
    "TopTerm",
]

#: Weak false edge of protocol v1.1 (kept under its former name).
WEAK_FILL = WEAK_FALSE_EDGE


@dataclasses.dataclass(frozen=True)
class ProtocolRules:
    """What a TOP protocol does differently.

    Attributes
    ----------
    confidence_cuts : bool
        Score one matrix per confidence cut (v1.0) instead of one per lane
        threshold (v1.1).
    unmatched_scale : float
        Entries between vertices that are not both matched (or kept) score
        ``(1 - A) * unmatched_scale``.
    crashes_without_gt_topology : bool
        The official kit of this protocol crashes where no frame has GT
        topology of a kind (we score 0 and warn).
    """

    confidence_cuts: bool
    unmatched_scale: float
    crashes_without_gt_topology: bool


#: The rules of each protocol: the whole difference between v1.0 and v1.1.
RULES: Dict[Protocol, ProtocolRules] = {
    Protocol.V1_0: ProtocolRules(confidence_cuts=True, unmatched_scale=1.0, crashes_without_gt_topology=True),
    Protocol.V1_1: ProtocolRules(confidence_cuts=False, unmatched_scale=WEAK_FALSE_EDGE,
                                 crashes_without_gt_topology=False),
}


class TopTerm(NamedTuple):
    """One frame's per-vertex APs of one TOP term, summed (see :class:`VertexAPs`)."""

    total: float
    vertices: int  # how many per-vertex APs (``count`` would shadow ``tuple.count``)
    nontrivial: bool


class FrameTop(NamedTuple):
    """One frame's TOP evidence under one protocol."""

    ll: TopTerm
    lt: TopTerm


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

    def as_tuple(self) -> TopTerm:
        return TopTerm(self.total, self.count, self.nontrivial)


#: Relevant entries scored per vectorised chunk (bounds the working memory).
_ENTRY_CHUNK = 16384
#: Entries of a padded batch of TOP matrices, and of the rows built from it at once (bounds the working memory).
_PAD_ENTRIES = 1 << 21


def vertex_aps(
    gt: np.ndarray, scores: np.ndarray, threshold: float, tie_order: TieOrder
) -> Tuple[np.ndarray, np.ndarray]:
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
    ranked : numpy.ndarray of bool, shape (R,)
        Rows whose AP came from the ranking formula (not a constant).

    Notes
    -----
    Only the rank ``k`` of each relevant entry (a GT neighbour that is also
    predicted) matters: ``P_k = i / k`` for the ``i``-th relevant entry. So
    instead of sorting every row, each relevant entry counts the predicted
    entries ranked before it (higher scores, and equal scores at lower
    columns: input order). Where a row's tie order is the kit's and a tie
    mixes relevant and other entries (possible only above 16 entries, where
    numpy's sort stops being an insertion sort), the row is ranked by
    :func:`kitsort.segmented_argsort` instead.
    """
    R, C = gt.shape
    aps = np.zeros(R, dtype=np.float64)
    if R == 0:
        return aps, np.zeros(0, dtype=bool)
    pred = scores > threshold
    n_pred = pred.sum(axis=1)
    n_gt = gt.sum(axis=1)
    aps[(n_pred == 0) & (n_gt == 0)] = 1.0
    ranked = (n_pred > 0) & (n_gt > 0)
    rr, cc = np.nonzero(gt & pred & ranked[:, None])  # relevant entries, row by row
    if rr.size == 0:
        return aps, ranked
    k = np.empty(rr.size, dtype=np.int64)
    mixed = np.zeros(R, dtype=bool)
    cols = np.arange(C)
    for lo in range(0, rr.size, _ENTRY_CHUNK):
        r, c = rr[lo : lo + _ENTRY_CHUNK], cc[lo : lo + _ENTRY_CHUNK]
        row_s, row_p = scores[r], pred[r]
        s = row_s[np.arange(len(r)), c][:, None]
        tie = row_p & (row_s == s)
        k[lo : lo + len(r)] = (row_p & (row_s > s)).sum(axis=1) + (tie & (cols[None, :] < c[:, None])).sum(axis=1) + 1
        if tie_order is TieOrder.KIT:
            mixed[r[(tie & ~gt[r]).any(axis=1)]] = True
    if tie_order is TieOrder.KIT:
        mixed &= n_pred > KIT_INSERTION_SORT_MAX  # up to that, numpy's sort is an insertion sort: stable
        if mixed.any():
            _kit_ranks(k, rr, cc, np.flatnonzero(mixed), scores, pred)
    # i-th relevant entry of its row, in rank order.
    order = np.lexsort((k, rr))
    rs, ks = rr[order], k[order]
    first = np.concatenate(([True], rs[1:] != rs[:-1]))
    starts = np.flatnonzero(first)
    i = np.arange(rs.size) - np.repeat(starts, np.diff(np.append(starts, rs.size))) + 1
    prec = i.astype(np.float32) / ks.astype(np.float32)
    num = _kit_dot_sums(prec, ks - 1, n_pred[rs], starts)
    rows = rs[starts]
    aps[rows] = num.astype(np.float64) / n_gt[rows]
    return aps, ranked


#: Elements per iteration of the BLAS float32 dot kernel (4 accumulators of 8 lanes).
_SDOT_BLOCK = 32


def _sequential_sums(values: np.ndarray, seg: np.ndarray, n_seg: int, dtype) -> np.ndarray:
    """Sum of each segment, accumulated one value after the other in ``dtype``.

    ``seg`` holds each value's segment (values of a segment contiguous, in order).
    """
    out = np.zeros(n_seg, dtype=dtype)
    if not len(values):
        return out
    values = values.astype(dtype, copy=False)
    starts = np.flatnonzero(np.concatenate(([True], seg[1:] != seg[:-1])))
    lengths = np.diff(np.append(starts, len(values)))
    acc = np.zeros(len(starts), dtype=dtype)
    for j in range(int(lengths.max())):
        m = lengths > j
        acc[m] += values[starts[m] + j]
    out[seg[starts]] = acc
    return out


def _kit_dot_sums(prec: np.ndarray, pos: np.ndarray, n_pred: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """``numpy.dot(precisions, rel)`` of every row as the kit's pinned environment computes it.

    The kit's per-vertex AP is a float32 dot product, which numpy 1.2x hands
    to OpenBLAS's ``sdot``; on the x86-64 machines the official numbers come
    from (Haswell and Zen kernels) that kernel sums whole blocks of 32 in 32
    float32 lanes (4 accumulators of 8), reduces the lanes pairwise, adds the
    remaining entries in float64 and rounds the total to float32. Entries
    with ``rel = 0`` add exact zeros, so only the relevant ones are summed.

    Parameters
    ----------
    prec : numpy.ndarray of float32, shape (E,)
        Precision at each relevant entry, rows contiguous, in rank order.
    pos : numpy.ndarray of int, shape (E,)
        The entry's 0-based rank among its row's predicted entries.
    n_pred : numpy.ndarray of int, shape (E,)
        Predicted entries of the entry's row (the dot product's length).
    starts : numpy.ndarray of int, shape (R,)
        First entry of each row.

    Returns
    -------
    numpy.ndarray of float32, shape (R,)
    """
    n_rows = len(starts)
    row = np.repeat(np.arange(n_rows), np.diff(np.append(starts, len(prec))))
    blocked = pos < (n_pred // _SDOT_BLOCK) * _SDOT_BLOCK
    # The float64 tail adds at most 31 float32 precisions, each at least 1/k for
    # a rank k: fewer than 53 bits apart, so the sum is exact in any order.
    tail = np.bincount(row[~blocked], weights=prec[~blocked].astype(np.float64), minlength=n_rows)
    kernel = np.zeros(n_rows, dtype=np.float32)
    if blocked.any():
        # Only the rows with entries in whole blocks go through the kernel's lanes.
        kernel_rows, local = np.unique(row[blocked], return_inverse=True)
        lane_key = local.reshape(-1) * _SDOT_BLOCK + pos[blocked] % _SDOT_BLOCK
        by_lane = np.argsort(lane_key, kind="stable")  # rank order within each lane
        lanes = _sequential_sums(prec[blocked][by_lane], lane_key[by_lane], len(kernel_rows) * _SDOT_BLOCK,
                                 np.float32)
        acc = lanes.reshape(len(kernel_rows), 4, 8)
        half = acc[:, :, :4] + acc[:, :, 4:]
        quad = (half[:, 0] + half[:, 1]) + (half[:, 2] + half[:, 3])
        kernel[kernel_rows] = (quad[:, 0] + quad[:, 1]) + (quad[:, 2] + quad[:, 3])
    return (tail + kernel.astype(np.float64)).astype(np.float32)


def _kit_ranks(k: np.ndarray, rr: np.ndarray, cc: np.ndarray, which: np.ndarray, scores, pred) -> None:
    """Overwrite the ranks of the relevant entries of rows ``which`` with kit-order ranks."""
    vals, offs, colsets = [], [0], []
    for r in which:
        c = np.flatnonzero(pred[r])
        colsets.append(c)
        vals.append(-scores[r, c])
        offs.append(offs[-1] + len(c))
    perm = kitsort.segmented_argsort(np.concatenate(vals), np.asarray(offs))
    for n, r in enumerate(which):
        lo, hi = offs[n], offs[n + 1]
        ranked_cols = colsets[n][perm[lo:hi] - lo]
        position = np.empty(scores.shape[1], dtype=np.int64)
        position[ranked_cols] = np.arange(1, hi - lo + 1)
        mine = np.flatnonzero(rr == r)
        k[mine] = position[cc[mine]]


@functools.lru_cache(maxsize=1024)
def _closest_observation_index(n: int) -> np.ndarray:
    """numpy 1.2x ``percentile(method='closest_observation')`` positions."""
    q = np.true_divide(np.arange(10, 101, 10), 100)
    index = (n * q) - 1 - 0.5
    prev = np.floor(index)
    gamma = index - prev
    res = np.where((gamma == 0) & (prev % 2 == 0), prev, prev + 1).astype(np.int64)
    res[res < 0] = 0
    res.setflags(write=False)  # cached: shared by every call with the same n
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
    recall = tps / np.float32(max(n_gt, FLOAT32_EPS))
    taken = recall[_closest_observation_index(len(recall))]
    # Recall never decreases: the last position holding a value is found by bisection.
    last = np.searchsorted(recall, taken, side="right") - 1
    return sorted_conf[last]


def _gt_side(n_gt: int, tp: np.ndarray, match: np.ndarray, conf: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """For each GT item: the prediction matched to it (or -1) and that prediction's confidence."""
    pred_of = np.full(n_gt, -1, dtype=np.int64)
    hit = np.flatnonzero(tp)
    pred_of[match[hit]] = hit
    conf_of = np.where(pred_of >= 0, conf[np.maximum(pred_of, 0)] if len(conf) else 0.0, -np.inf)
    return pred_of, conf_of


@dataclasses.dataclass(frozen=True, eq=False)
class FrameSides:
    """The protocol-independent part of one frame's TOP evidence.

    Attributes
    ----------
    lane_side : list of (numpy.ndarray, numpy.ndarray), one per lane threshold
        For each GT lane: the prediction matched to it (or -1), and its confidence.
    te_side : (numpy.ndarray, numpy.ndarray)
        The same for the GT traffic elements.
    remapped_ll, remapped_lt : list of numpy.ndarray, one per lane threshold
        The predicted topology in GT index space (empty where the term is off).
    """

    lane_side: List[Tuple[np.ndarray, np.ndarray]]
    te_side: Tuple[np.ndarray, np.ndarray]
    remapped_ll: List[np.ndarray]
    remapped_lt: List[np.ndarray]


def frame_sides(
    pred_lclc: np.ndarray,
    pred_lcte: np.ndarray,
    lane_conf: np.ndarray,
    lane_tp: np.ndarray,
    lane_match: np.ndarray,
    n_gt_lanes: int,
    te_conf: np.ndarray,
    te_tp: np.ndarray,
    te_match: np.ndarray,
    n_gt_te: int,
    ll_on: bool = True,
    lt_on: bool = True,
) -> FrameSides:
    """What :func:`top_evidence` needs of a frame whatever the protocol (computed once for all protocols)."""
    n_t = len(lane_tp)
    lane_side = [_gt_side(n_gt_lanes, lane_tp[t], lane_match[t], lane_conf) for t in range(n_t)]
    te_side = _gt_side(n_gt_te, te_tp, te_match, te_conf)
    ll = [_remap(pred_lclc, lane_side[t][0], lane_side[t][0]) for t in range(n_t)] if ll_on else []
    lt = [_remap(pred_lcte, lane_side[t][0], te_side[0]) for t in range(n_t)] if lt_on else []
    return FrameSides(lane_side, te_side, ll, lt)


def _remap(pred_matrix: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The predicted matrix in GT index space (entries of unmatched GT are meaningless)."""
    if pred_matrix.size == 0:
        return np.zeros((len(rows), len(cols)))
    return pred_matrix[np.maximum(rows, 0)][:, np.maximum(cols, 0)].astype(np.float64)


def _kept_masks(item: "TopInputs", side: FrameSides, rules: ProtocolRules) -> Tuple[np.ndarray, np.ndarray]:
    """Which GT lanes and GT elements keep their matched prediction in each matrix the kit scores.

    Returns
    -------
    lanes : numpy.ndarray of bool, shape (n_thresholds, n_cuts, R)
    elements : numpy.ndarray of bool, shape (n_cuts, C)
        ``n_cuts`` is 1 under v1.1 (kept = matched) and the ten confidence
        cuts under v1.0 (kept = matched with confidence at or above the cut;
        nothing is kept where nothing is predicted).
    """
    n_t = len(item.lane_tp)
    te_pred, te_confs = side.te_side
    if not rules.confidence_cuts:
        lanes = np.stack([side.lane_side[t][0] >= 0 for t in range(n_t)])[:, None, :]
        return lanes, (te_pred >= 0)[None, :]
    lanes = np.zeros((n_t, NUM_CONFIDENCE_CUTS, item.n_gt_lanes), dtype=bool)
    if len(item.lane_conf):
        for t in range(n_t):
            cuts = confidence_cuts(item.lane_conf, item.lane_order, item.lane_tp[t], item.n_gt_lanes)
            lanes[t] = side.lane_side[t][1][None, :] >= cuts[:, None]
    elements = np.zeros((NUM_CONFIDENCE_CUTS, item.n_gt_te), dtype=bool)
    if len(item.te_conf):
        elements = te_confs[None, :] >= confidence_cuts(item.te_conf, item.te_order, item.te_tp, item.n_gt_te)[:, None]
    return lanes, elements


@dataclasses.dataclass(frozen=True, eq=False)
class _TermBatch:
    """One TOP term of a batch of frames, padded to the batch's largest frame.

    Matrix ``(t, r)`` of frame ``f`` (lane threshold ``t``, confidence cut
    ``r``) is ``S[i, j] = X[f, t, i, j]`` where row ``i`` and column ``j`` are
    both kept (``K[f, t, r, i]`` and ``L[f, t, r, j]``), else the fill
    ``Fm[f, i, j]``. Padding is neither GT nor predicted (score -inf, never kept).

    Attributes
    ----------
    gt : numpy.ndarray of bool, shape (F, R, C)
    x : numpy.ndarray of float64, shape (F, T, R, C)
    fill : numpy.ndarray of float64, shape (F, R, C)
    rows_kept : numpy.ndarray of bool, shape (F, T, NC, R)
    cols_kept : numpy.ndarray of bool, shape (F, T, NC, C)
    rows_valid : numpy.ndarray of bool, shape (F, R)
    cols_valid : numpy.ndarray of bool, shape (F, C)
    """

    gt: np.ndarray
    x: np.ndarray
    fill: np.ndarray
    rows_kept: np.ndarray
    cols_kept: np.ndarray
    rows_valid: np.ndarray
    cols_valid: np.ndarray

    def transposed(self) -> "_TermBatch":
        """The same matrices with rows and columns exchanged (columns become rows)."""
        return _TermBatch(self.gt.transpose(0, 2, 1), self.x.transpose(0, 1, 3, 2), self.fill.transpose(0, 2, 1),
                          self.cols_kept, self.rows_kept, self.cols_valid, self.rows_valid)


def _term_batch(terms: Sequence[Tuple[np.ndarray, Sequence[np.ndarray], np.ndarray, np.ndarray]],
                scale: float) -> _TermBatch:
    """Pad the frames' ``(gt (R, C), x per threshold (R, C), rows kept (T, NC, R), cols kept (T, NC, C))``."""
    F = len(terms)
    T, NC = terms[0][2].shape[:2]
    R = max(g.shape[0] for g, _, _, _ in terms)
    C = max(g.shape[1] for g, _, _, _ in terms)
    gt = np.zeros((F, R, C), dtype=bool)
    x = np.full((F, T, R, C), -np.inf)
    fill = np.full((F, R, C), -np.inf)
    rows_kept = np.zeros((F, T, NC, R), dtype=bool)
    cols_kept = np.zeros((F, T, NC, C), dtype=bool)
    rows_valid = np.zeros((F, R), dtype=bool)
    cols_valid = np.zeros((F, C), dtype=bool)
    for f, (g, xs, k, ell) in enumerate(terms):
        r, c = g.shape
        gt[f, :r, :c] = g.astype(bool)
        x[f, :, :r, :c] = xs
        # Entries between vertices that are not both kept: the protocol's fill, (1 - A) * scale.
        fill[f, :r, :c] = (1.0 - g) * scale
        rows_kept[f, :, :, :r] = k
        cols_kept[f, :, :, :c] = ell
        rows_valid[f, :r] = True
        cols_valid[f, :c] = True
    return _TermBatch(gt, x, fill, rows_kept, cols_kept, rows_valid, cols_valid)


def _row_values(b: _TermBatch, threshold: float, tie_order: TieOrder) -> Tuple[List[np.ndarray], np.ndarray, np.ndarray]:
    """The per-vertex APs of every row of every matrix of a term batch.

    Rows whose AP is a constant (no GT neighbour that is also predicted) are
    counted without building them: their AP is 1 where the row has neither GT
    nor predicted entries, else 0. The others are ranked by
    :func:`_entry_aps` (or, where the threshold is negative, built and
    ranked by :func:`vertex_aps`).

    Returns
    -------
    ranked_aps : list of numpy.ndarray of float64, one per frame
        The ranked APs, each repeated as often as the kit counts it.
    ones : numpy.ndarray of int, shape (F,)
        How many constant APs of 1.
    nontrivial : numpy.ndarray of bool, shape (F,)
        Whether any AP came from the ranking formula.
    """
    F, T, NC, R = b.rows_kept.shape
    kept = b.rows_kept
    xp = b.x > threshold  # (F, T, R, C)
    fp = b.fill > threshold  # (F, R, C)
    # Predicted entries of every row of every matrix, counted with one product:
    # a kept row takes x where its column is kept and the fill elsewhere.
    d_pred = xp.astype(np.float32) - fp[:, None].astype(np.float32)  # (F, T, R, C)
    cols = np.ascontiguousarray(b.cols_kept.transpose(0, 1, 3, 2), dtype=np.float32)  # (F, T, C, NC)
    changed = np.matmul(d_pred, cols).transpose(0, 1, 3, 2)  # (F, T, NC, R)
    n_pred = (fp.sum(axis=2)[:, None, None, :] + np.where(kept, changed, 0)).astype(np.int64)
    n_gt = b.gt.sum(axis=2)
    valid = np.broadcast_to(b.rows_valid[:, None, None, :], kept.shape)
    has_gt = (n_gt > 0)[:, None, None, :]
    nontrivial = (valid & has_gt & (n_pred > 0)).any(axis=(1, 2, 3))
    ones = (valid & ~has_gt & (n_pred == 0)).sum(axis=(1, 2, 3))
    if threshold >= 0:
        where, aps = _entry_aps(b, xp, n_pred, n_gt, cols, threshold, tie_order)
        f = where[0]
        values = aps
    else:
        f, values = _rank_changed_rows(b, n_pred, threshold, tie_order)
    bounds = np.cumsum(np.bincount(f, minlength=F))[:-1]
    return np.split(values, bounds), ones, nontrivial


def _entry_aps(b: _TermBatch, xp: np.ndarray, n_pred: np.ndarray, n_gt: np.ndarray, cols: np.ndarray,
               threshold: float, tie_order: TieOrder) -> Tuple[Tuple[np.ndarray, ...], np.ndarray]:
    """APs of the rows with a relevant entry, ranked from the GT entries (a non-negative threshold).

    A GT entry's fill is 0, never predicted: the relevant entries of row
    ``i`` of matrix ``(t, r)`` are its GT entries ``(i, c)`` with both
    vertices kept and ``x > threshold``, scored ``s = x``. Its rank is 1 plus
    the predicted entries before it (higher scores; equal scores at lower
    columns, the input order of :func:`vertex_aps`): for each other column,
    whether it comes first as a kept entry (``x``) and as a fill entry does not
    depend on the cut, so the counts of all cuts come from one product with
    the kept columns. Rows where the kit's order could differ from the input
    order (a tie with a non-GT entry, more than 16 predicted entries) are
    built and ranked by :func:`vertex_aps`.

    Returns
    -------
    where : tuple of numpy.ndarray of int, each shape (n,)
        ``(f, t, r, i)`` of the rows, in frame order.
    aps : numpy.ndarray of float64, shape (n,)
    """
    F, T, NC, R = b.rows_kept.shape
    C = b.x.shape[3]
    gf, gi, gc = np.nonzero(b.gt)  # GT entries, frame by frame
    if not len(gf):
        return (np.zeros(0, dtype=np.int64),) * 4, np.zeros(0)  # no relevant entry anywhere
    per_frame = np.bincount(gf, minlength=F)
    slot = np.arange(len(gf)) - np.repeat(np.cumsum(per_frame) - per_frame, per_frame)
    row_x = b.x[gf, :, gi]  # (E, T, C)
    row_fill = b.fill[gf, gi][:, None, :]  # (E, 1, C)
    s = row_x[np.arange(len(gf)), :, gc][:, :, None]  # (E, T, 1): the entry's own score
    before = np.arange(C)[None, None, :] < gc[:, None, None]
    first_x = xp[gf, :, gi] & ((row_x > s) | ((row_x == s) & before))
    first_fill = (row_fill > threshold) & ((row_fill > s) | ((row_fill == s) & before))
    counts = [(first_x, first_fill)]
    if tie_order is TieOrder.KIT:
        other = ~b.gt[gf, gi][:, None, :]
        counts.append((xp[gf, :, gi] & (row_x == s) & other, (row_fill > threshold) & (row_fill == s) & other))
    per_cut = []
    for kept_x, kept_fill in counts:
        # Entries before the relevant one: the fill's where the column is not kept, x's where it is.
        diff = np.zeros((F, T, int(per_frame.max()), C), dtype=np.float32)
        diff[gf, :, slot] = kept_x.astype(np.float32) - kept_fill.astype(np.float32)
        by_cut = np.matmul(diff, cols)[gf, :, slot]  # (E, T, NC)
        per_cut.append(kept_fill.sum(axis=2)[:, :, None] + by_cut.astype(np.int64))
    relevant = b.rows_kept[gf, :, :, gi] & b.cols_kept[gf, :, :, gc] & xp[gf, :, gi, gc][:, :, None]  # (E, T, NC)
    e, t, r = np.nonzero(relevant)
    if not len(e):
        return (np.zeros(0, dtype=np.int64),) * 4, np.zeros(0)
    f, i = gf[e], gi[e]
    k = per_cut[0][e, t, r] + 1
    row = ((f * T + t) * NC + r) * R + i
    order = np.lexsort((k, row))
    row, k, e, t, r = row[order], k[order], e[order], t[order], r[order]
    first = np.concatenate(([True], row[1:] != row[:-1]))
    starts = np.flatnonzero(first)
    nth = np.arange(len(row)) - np.repeat(starts, np.diff(np.append(starts, len(row)))) + 1
    f_r, t_r, r_r, i_r = gf[e[starts]], t[starts], r[starts], gi[e[starts]]
    rows_pred = n_pred[f_r, t_r, r_r, i_r]
    prec = nth.astype(np.float32) / k.astype(np.float32)
    num = _kit_dot_sums(prec, k - 1, np.repeat(rows_pred, np.diff(np.append(starts, len(row)))), starts)
    aps = num.astype(np.float64) / n_gt[f_r, i_r]
    if tie_order is TieOrder.KIT:
        ties = per_cut[1][e, t, r] > 0
        mixed = np.logical_or.reduceat(ties, starts) & (rows_pred > KIT_INSERTION_SORT_MAX)
        if mixed.any():
            m = np.flatnonzero(mixed)
            scores = np.where(b.rows_kept[f_r[m], t_r[m], r_r[m], i_r[m]][:, None] & b.cols_kept[f_r[m], t_r[m], r_r[m]],
                              b.x[f_r[m], t_r[m], i_r[m]], b.fill[f_r[m], i_r[m]])
            aps[m] = vertex_aps(b.gt[f_r[m], i_r[m]], scores, threshold, tie_order)[0]
    return (f_r, t_r, r_r, i_r), aps


def _rank_changed_rows(b: _TermBatch, n_pred: np.ndarray, threshold: float,
                       tie_order: TieOrder) -> Tuple[np.ndarray, np.ndarray]:
    """APs of the rows with a relevant entry, each built once per run of cuts in which it does not change.

    The general path (any threshold): GT entries of vertices that are not
    both kept score 0, predicted where the threshold is negative.

    Returns
    -------
    f : numpy.ndarray of int, shape (n,)
        The frame of each AP, in frame order.
    values : numpy.ndarray of float64, shape (n,)
        The APs, each repeated as often as the kit counts it.
    """
    F, T, NC, R = b.rows_kept.shape
    kept = b.rows_kept
    pred = np.where(kept[..., None] & b.cols_kept[:, :, :, None, :], b.x[:, :, None], b.fill[:, None, None]) > threshold
    n_rel = (pred & b.gt[:, None, None]).any(axis=4)  # (F, T, NC, R)
    # A row changes from one cut to the next where its own state or (if kept) the kept columns change.
    new = np.ones(kept.shape, dtype=bool)
    if NC > 1:
        cols_changed = (b.cols_kept[:, :, 1:] != b.cols_kept[:, :, :-1]).any(axis=3)  # (F, T, NC - 1)
        new[:, :, 1:] = (kept[:, :, 1:] != kept[:, :, :-1]) | (kept[:, :, 1:] & cols_changed[..., None])
    nxt = np.full(kept.shape, NC, dtype=np.int64)
    for cut in range(NC - 2, -1, -1):
        nxt[:, :, cut] = np.where(new[:, :, cut + 1], cut + 1, nxt[:, :, cut + 1])
    runs = nxt - np.arange(NC)[None, None, :, None]
    f, t, r, i = np.nonzero(b.rows_valid[:, None, None, :] & new & n_rel)
    aps = np.empty(len(f))
    step = max(1, _PAD_ENTRIES // max(1, b.x.shape[3]))
    for lo in range(0, len(f), step):  # rows built a bounded chunk at a time
        f_, t_, r_, i_ = f[lo : lo + step], t[lo : lo + step], r[lo : lo + step], i[lo : lo + step]
        keep_cols = kept[f_, t_, r_, i_][:, None] & b.cols_kept[f_, t_, r_]
        scores = np.where(keep_cols, b.x[f_, t_, i_], b.fill[f_, i_])
        aps[lo : lo + step] = vertex_aps(b.gt[f_, i_], scores, threshold, tie_order)[0]
    w = runs[f, t, r, i]
    return np.repeat(f, w), np.repeat(aps, w)


def _term_tops(terms, scale: float, threshold: float, tie_order: TieOrder) -> List[TopTerm]:
    """One :class:`TopTerm` per frame of ``terms`` (see :func:`_term_batch`): rows and columns of every matrix."""
    out: List[TopTerm] = [VertexAPs().as_tuple()] * len(terms)
    for group in _padding_groups([g.shape for g, _, _, _ in terms], len(terms[0][1]) if terms else 0):
        members = [terms[f] for f in group]
        batch = _term_batch(members, scale)
        rows = _row_values(batch, threshold, tie_order)
        cols = _row_values(batch.transposed(), threshold, tie_order)
        for n, (f, (g, _, k, _)) in enumerate(zip(group, members)):
            n_matrices = k.shape[0] * k.shape[1]
            total = math.fsum(rows[0][n].tolist() + cols[0][n].tolist() + [float(rows[1][n] + cols[1][n])])
            out[f] = TopTerm(total, n_matrices * (g.shape[0] + g.shape[1]), bool(rows[2][n] or cols[2][n]))
    return out


def _padding_groups(shapes: Sequence[Tuple[int, int]], n_thresholds: int) -> List[List[int]]:
    """Frames grouped by size so that no padded batch exceeds :data:`_PAD_ENTRIES` entries (one frame may)."""
    order = sorted(range(len(shapes)), key=lambda f: shapes[f][0] * shapes[f][1])
    groups: List[List[int]] = []
    rows = cols = 0
    for f in order:
        r, c = max(rows, shapes[f][0]), max(cols, shapes[f][1])
        if groups and (len(groups[-1]) + 1) * max(1, n_thresholds) * r * c <= _PAD_ENTRIES:
            groups[-1].append(f)
            rows, cols = r, c
        else:
            groups.append([f])
            rows, cols = shapes[f]
    return groups


@dataclasses.dataclass(frozen=True, eq=False)
class TopInputs:
    """What the topology terms of one frame read (any task).

    ``gt_ll (L, L)`` / ``gt_lt (L, T)`` are the GT adjacencies, ``pred_ll`` /
    ``pred_lt`` the predicted edge confidences; the lane and element fields
    are the matching's (confidences ``(P,)`` / ``(Q,)``, visiting order, tp
    and matched GT per lane threshold ``(n_thresholds, P)``, GT counts).
    """

    gt_ll: np.ndarray
    gt_lt: np.ndarray
    pred_ll: np.ndarray
    pred_lt: np.ndarray
    lane_conf: np.ndarray
    lane_order: np.ndarray
    lane_tp: np.ndarray
    lane_match: np.ndarray
    n_gt_lanes: int
    te_conf: np.ndarray
    te_order: np.ndarray
    te_tp: np.ndarray
    te_match: np.ndarray
    n_gt_te: int


def top_evidence(items: Sequence[TopInputs], config: "EvalConfig",
                 protocols: Sequence[Protocol]) -> List[Dict[Protocol, FrameTop]]:
    """Per-frame TOP evidence of many frames (any task), scored in one pass per protocol and term.

    Every matrix the kit scores for a frame (one per lane threshold, times
    the ten confidence cuts under v1.0) is described by which GT vertices
    keep their match in it (:func:`_kept_masks`); the per-vertex APs of all
    of them, over all frames, are counted in a few vectorised passes
    (:func:`_term_tops`).

    Returns
    -------
    list of dict of Protocol to FrameTop
        One per item.
    """
    tops: List[Dict[Protocol, FrameTop]] = [dict() for _ in items]
    empty = VertexAPs().as_tuple()
    ll_on = [0 not in it.gt_ll.shape for it in items]
    lt_on = [0 not in it.gt_lt.shape for it in items]
    # The matched sides of each frame, once for all protocols.
    sides = [frame_sides(it.pred_ll, it.pred_lt, it.lane_conf, it.lane_tp, it.lane_match, it.n_gt_lanes,
                         it.te_conf, it.te_tp, it.te_match, it.n_gt_te, a, b) if (a or b) else None
             for it, a, b in zip(items, ll_on, lt_on)]
    for proto in [Protocol(p) for p in protocols]:
        rules = RULES[proto]
        ll_terms, lt_terms, ll_of, lt_of = [], [], [], []
        for f, (it, side) in enumerate(zip(items, sides)):
            if side is None:
                continue
            lanes, elements = _kept_masks(it, side, rules)
            if ll_on[f]:
                ll_terms.append((it.gt_ll, side.remapped_ll, lanes, lanes))
                ll_of.append(f)
            if lt_on[f]:
                lt_terms.append((it.gt_lt, side.remapped_lt, lanes, np.broadcast_to(elements, lanes.shape[:2] + elements.shape[1:])))
                lt_of.append(f)
        ll = dict(zip(ll_of, _term_tops(ll_terms, rules.unmatched_scale, config.edge_confidence_threshold, config.tie_order)))
        lt = dict(zip(lt_of, _term_tops(lt_terms, rules.unmatched_scale, config.edge_confidence_threshold, config.tie_order)))
        for f in range(len(items)):
            tops[f][proto] = FrameTop(ll.get(f, empty), lt.get(f, empty))
    return tops


def frames_top(
    pairs: Sequence[Tuple["Frame", "Frame"]],
    matches: Sequence["FrameMatches"],
    protocols: Sequence[Protocol],
    config: "EvalConfig",
) -> List[Dict[Protocol, FrameTop]]:
    """The TOP evidence of a batch of centerline frames under each protocol.

    Only this step depends on the protocol: the matches (and everything DET
    needs) are computed once for all protocols.

    Parameters
    ----------
    pairs : sequence of (Frame, Frame)
        Validated GT and predicted frames.
    matches : sequence of FrameMatches
        Their matches (same order).
    protocols : sequence of Protocol
    config : EvalConfig

    Returns
    -------
    list of dict of Protocol to FrameTop
        One per frame.
    """
    items = []
    for (g, p), m in zip(pairs, matches):
        lane_conf, te_conf = p.confidences
        items.append(TopInputs(g.topology_lclc, g.topology_lcte, p.topology_lclc, p.topology_lcte,
                               lane_conf, m.lane_order, m.lane_tp, m.lane_match, g.num_lanes,
                               te_conf, m.te_order, m.te_tp, m.te_match, g.num_elements))
    return top_evidence(items, config, protocols)


def combine_top(evidence: Sequence["FrameEvidence"], protocol: Protocol) -> Tuple[VertexAPs, VertexAPs]:
    """Sum the topology APs of many frames (order-independent)."""
    ll, lt = VertexAPs(), VertexAPs()
    for ev in evidence:
        a, b = ev.top[protocol]
        ll.add(VertexAPs(*a))
        lt.add(VertexAPs(*b))
    return ll, lt


def top_mean(total: float, count: int, nontrivial: bool) -> float:
    """The kit's mean of per-vertex APs (0 where there is none).

    Where every AP was one of the kit's float32 constants (0 or 1), its mean
    is a float32 too; otherwise a float64.
    """
    if count == 0:
        return 0.0
    if nontrivial:
        return total / count
    return float(np.float32(total / count))


@dataclasses.dataclass(frozen=True)
class TopScores:
    """TOP_ll and TOP_lt of a set of frames under one protocol.

    Attributes
    ----------
    top_ll, top_lt : float
    ll_vertices, lt_vertices : int
        How many per-vertex APs each mean averages.
    warning : str or None
        Set where a term has no GT topology at all (it scores 0).
    float32 : bool
        Both terms are float32 in the kit (every per-vertex AP one of its
        float32 constants, or no vertex at all): its OLS is then float32 too.
    """

    top_ll: float
    top_lt: float
    ll_vertices: int
    lt_vertices: int
    warning: Optional[str] = None
    float32: bool = False


def top_scores(evidence: Sequence["FrameEvidence"], protocol: Protocol) -> TopScores:
    """TOP_ll and TOP_lt over per-frame evidence (any order)."""
    protocol = Protocol(protocol)
    ll, lt = combine_top(evidence, protocol)
    warning = None
    if ll.count == 0 or lt.count == 0:
        missing = " and ".join(name for name, v in (("TOP_ll", ll), ("TOP_lt", lt)) if v.count == 0)
        if RULES[protocol].crashes_without_gt_topology:
            warning = (
                f"{missing}: no frame has GT topology of that kind; the official {protocol.value} kit "
                "crashes here ('need at least one array to concatenate'); scored 0 as v1.1 does"
            )
        else:
            warning = f"{missing}: no frame has GT topology of that kind; scored 0"
    return TopScores(top_mean(*ll.as_tuple()), top_mean(*lt.as_tuple()), ll.count, lt.count, warning,
                     float32=not (ll.nontrivial or lt.nontrivial))

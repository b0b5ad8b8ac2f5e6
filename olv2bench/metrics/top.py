"""TOP_ll and TOP_lt: topology scores, and where the protocols' TOP rules differ.

TOP_ll scores the lane-lane adjacency, TOP_lt the lane-traffic-element
adjacency. For a GT adjacency ``A (R, C)`` and a scored matrix ``S (R, C)``
built from the matched predictions (``matching.py``: the matches DET uses),
every row and every column of ``S`` gets an average precision over its entries
strictly above the edge-confidence threshold, ranked by descending score.
TOP is the mean of all these per-vertex APs over every frame, lane threshold
and (v1.0) confidence cut (``docs/metrics.md``).

The pipeline in this module:

* :func:`_term_frames` pads one term of a group of frames into a
  :class:`_TermFrames`: the prediction matched to each GT vertex, the
  predicted topology in GT index space and what the ranking of each GT
  entry needs, whatever the protocol;
* :func:`_kept` says which GT vertices keep their match in each matrix ``S``
  the kit scores, and :meth:`_TermFrames.fill` what the others score (the
  protocol's own step);
* :func:`_row_values` counts the per-vertex APs of every row of every ``S``
  in a few vectorised passes; only rows whose AP is not a constant are
  ranked (:func:`_entry_aps`, from the GT entries);
* :func:`top_evidence` runs these on a batch of frames (any task);
* :func:`frames_top` runs it on a batch of centerline frames for each
  protocol asked (the per-frame evidence keeps the sums);
* :func:`top_scores` turns the sums of all frames into TOP_ll and TOP_lt.

How the protocols differ (:data:`RULES`, used by :func:`_kept` and :meth:`_TermFrames.fill`, and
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
from typing import TYPE_CHECKING, Dict, List, NamedTuple, Optional, Sequence, Tuple, Union
from typing import Protocol as _Structural

import numpy as np

from ..constants import FLOAT32_EPS, KIT_INSERTION_SORT_MAX, NUM_CONFIDENCE_CUTS, WEAK_FALSE_EDGE, Protocol, TieOrder
from ..frames.frame import Edges
from . import kitsort

if TYPE_CHECKING:  # pragma: no cover
    from ..config import EvalConfig
    from ..frames.frame import Frame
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


#: The TOP rules of each protocol (the lane-segment distances differ too: lanesegment_eval.drops_closing_point).
RULES: Dict[Protocol, ProtocolRules] = {
    Protocol.V1_0: ProtocolRules(confidence_cuts=True, unmatched_scale=1.0, crashes_without_gt_topology=True),
    Protocol.V1_1: ProtocolRules(confidence_cuts=False, unmatched_scale=WEAK_FALSE_EDGE,
                                 crashes_without_gt_topology=False),
}


class _HasTop(_Structural):
    """Per-frame evidence of any task: its TOP evidence under each protocol kept."""

    @property
    def top(self) -> Dict[Protocol, "FrameTop"]: ...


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
    return _confidence_cuts_batch([conf], [order], [tp], [n_gt])[0]


def _confidence_cuts_batch(confs: Sequence[np.ndarray], orders: Sequence[np.ndarray], tps: Sequence[np.ndarray],
                           n_gts: Sequence[int]) -> np.ndarray:
    """:func:`confidence_cuts` of many frames at once.

    Returns
    -------
    numpy.ndarray of float64, shape (F, NUM_CONFIDENCE_CUTS)
        +inf for a frame without predictions: nothing is kept there.
    """
    F = len(confs)
    out = np.full((F, NUM_CONFIDENCE_CUTS), np.inf)
    sizes = np.array([len(c) for c in confs], dtype=np.int64)
    has = np.flatnonzero(sizes)
    if not len(has):
        return out
    P = int(sizes.max())
    # Every frame's predictions in its order, all frames at once: row n of the padded arrays is frame has[n].
    n_has = sizes[has]
    starts = np.cumsum(sizes) - sizes
    ranked = np.concatenate([orders[f] for f in has.tolist()]).astype(np.int64) + np.repeat(starts[has], n_has)
    # Where each ranked prediction goes in the padded (frames, P) arrays, flattened.
    slot = np.arange(len(ranked)) + np.repeat(np.arange(len(has)) * P - (np.cumsum(n_has) - n_has), n_has)
    sorted_conf = np.zeros((len(has), P))
    hits = np.zeros((len(has), P), dtype=np.float32)
    sorted_conf.reshape(-1)[slot] = np.concatenate([np.asarray(c) for c in confs])[ranked]
    hits.reshape(-1)[slot] = np.concatenate([np.asarray(t, dtype=bool) for t in tps])[ranked]
    n_gt = np.asarray(n_gts, dtype=np.int64)[has]
    denom = np.where(n_gt > 0, n_gt.astype(np.float32), np.float32(FLOAT32_EPS))  # max(n_gt, eps) in float32
    recall = np.cumsum(hits, axis=1, dtype=np.float32) / denom[:, None]
    recall[np.arange(P)[None, :] >= n_has[:, None]] = np.inf
    rows = np.arange(len(has))[:, None]
    lengths, which = np.unique(n_has, return_inverse=True)
    taken_at = np.stack([_closest_observation_index(int(n)) for n in lengths.tolist()])[which.reshape(-1)]
    taken = recall[rows, taken_at]
    # Recall never decreases: the last position holding a value is how many are at most it, less one.
    last = (recall[:, None, :] <= taken[:, :, None]).sum(axis=2) - 1
    out[has] = sorted_conf[rows, last]
    return out


class _TermFrames:
    """One TOP term of a group of frames, padded to the group's largest frame: what no protocol changes.

    Matrix ``(t, r)`` of frame ``f`` (lane threshold ``t``, confidence cut
    ``r``) is ``S[i, j] = x[f, t, i, j]`` where row ``i`` and column ``j`` are
    both kept, else the protocol's fill ``(1 - A[i, j]) * scale``. Padding is
    neither GT nor predicted (score -inf, never kept).

    Attributes
    ----------
    frames : list of int
        The frames (indices into the batch) of the group.
    gt : numpy.ndarray of bool, shape (F, R, C)
    gt_values : numpy.ndarray of float64, shape (F, R, C)
        The GT matrices as given (0 in the padding).
    x : numpy.ndarray of float64, shape (F, T, R, C)
    valid : numpy.ndarray of bool, shape (F, R, C)
    rows_valid, cols_valid : numpy.ndarray of bool, shape (F, R) / (F, C)
    row_conf, col_conf : numpy.ndarray of float64, shape (F, T, R) / (F, T, C)
        Confidence of the prediction matched to each GT vertex (-inf: none).
    row_matched, col_matched : numpy.ndarray of bool, shape (F, T, R) / (F, T, C)
    cols_are_lanes : bool
        The columns are the rows' lanes (TOP_ll) rather than elements (TOP_lt).
    pred, pred32 : numpy.ndarray of bool / float32, shape (F, T, R, C)
        ``x > threshold``: the entries predicted where both vertices are kept.
    n_gt : numpy.ndarray of int, shape (F, R)
        GT entries of each row.
    gf, gi, gc : numpy.ndarray of int, shape (E,)
        The GT entries (frame, row, column), frame by frame.
    entry_chunks : list of (int, int)
        Ranges of GT entries whose :meth:`entries` stay within the memory budget.
    """

    def __init__(self, frames, gt, gt_values, x, rows_valid, cols_valid, row_conf, col_conf, row_matched,
                 col_matched, cols_are_lanes: bool, threshold: float) -> None:
        self.frames, self.gt, self.gt_values, self.x = frames, gt, gt_values, x
        self.rows_valid, self.cols_valid = rows_valid, cols_valid
        self.row_conf, self.col_conf, self.row_matched, self.col_matched = row_conf, col_conf, row_matched, col_matched
        self.cols_are_lanes = cols_are_lanes
        self.valid = rows_valid[:, :, None] & cols_valid[:, None, :]
        # What the ranking reads of the predicted scores, the same under every protocol.
        self.pred = x > threshold
        self.pred32 = self.pred.astype(np.float32)
        self.n_gt = gt.sum(axis=2)
        self.gf, self.gi, self.gc = np.nonzero(gt)  # GT entries, frame by frame
        step = max(1, _PAD_ENTRIES // max(1, x.shape[1] * x.shape[3]))
        #: GT entries taken together (``[lo, hi)``), so that no per-entry array exceeds the budget.
        self.entry_chunks = [(lo, min(len(self.gf), lo + step)) for lo in range(0, len(self.gf), step)]
        self._entries: Dict[Tuple[int, int], _Entries] = {}
        self._transposed: Optional["_TermFrames"] = None
        self.threshold = threshold

    def transposed(self) -> "_TermFrames":
        """The same matrices with rows and columns exchanged (columns become rows)."""
        if self._transposed is None:
            t = _TermFrames(self.frames, self.gt.transpose(0, 2, 1), self.gt_values.transpose(0, 2, 1),
                            self.x.transpose(0, 1, 3, 2), self.cols_valid, self.rows_valid, self.col_conf,
                            self.row_conf, self.col_matched, self.row_matched, self.cols_are_lanes, self.threshold)
            t._transposed = self
            self._transposed = t
        return self._transposed

    def fill(self, scale: float) -> np.ndarray:
        """The protocol's score of entries between vertices that are not both kept, shape (F, R, C)."""
        return np.where(self.valid, (1.0 - self.gt_values) * scale, -np.inf)

    def entries(self, lo: int, hi: int) -> "_Entries":
        """What the ranking reads of GT entries ``lo`` to ``hi`` (kept for every protocol when there is one chunk)."""
        got = self._entries.get((lo, hi))
        if got is None:
            got = _Entries.of(self, lo, hi)
            if len(self.entry_chunks) == 1:
                self._entries[lo, hi] = got
        return got


@dataclasses.dataclass(frozen=True, eq=False)
class _Entries:
    """GT entries ``(f, i, c)`` of a :class:`_TermFrames` and the rows they lie in, whatever the protocol.

    Attributes
    ----------
    gf, gi, gc : numpy.ndarray of int, shape (E,)
        Frame, row and column of each entry.
    entry_x : numpy.ndarray of float64, shape (E, T, 1)
        The entry's own predicted score at each lane threshold.
    before : numpy.ndarray of bool, shape (E, 1, C)
        Columns before the entry's (they come first on equal scores).
    first_x : numpy.ndarray of bool, shape (E, T, C)
        Columns whose predicted score, where kept, ranks before the entry.
    other : numpy.ndarray of bool, shape (E, 1, C)
        The non-GT columns of the entry's row.
    tie_x : numpy.ndarray of bool, shape (E, T, C)
        Non-GT columns whose predicted score, where kept, equals the entry's.
    entry_pred : numpy.ndarray of bool, shape (E, T)
        The entry is predicted (where both its vertices are kept).
    """

    gf: np.ndarray
    gi: np.ndarray
    gc: np.ndarray
    entry_x: np.ndarray
    before: np.ndarray
    first_x: np.ndarray
    other: np.ndarray
    tie_x: np.ndarray
    entry_pred: np.ndarray

    @classmethod
    def of(cls, b: "_TermFrames", lo: int, hi: int) -> "_Entries":
        gf, gi, gc = b.gf[lo:hi], b.gi[lo:hi], b.gc[lo:hi]
        row_x = b.x[gf, :, gi]  # (E, T, C)
        entry_x = row_x[np.arange(len(gf)), :, gc][:, :, None]
        before = np.arange(b.x.shape[3])[None, None, :] < gc[:, None, None]
        row_pred = b.pred[gf, :, gi]
        first_x = row_pred & ((row_x > entry_x) | ((row_x == entry_x) & before))
        other = ~b.gt[gf, gi][:, None, :]
        tie_x = row_pred & (row_x == entry_x) & other
        return cls(gf, gi, gc, entry_x, before, first_x, other, tie_x, b.pred[gf, :, gi, gc])


def _matched(tps: Sequence[np.ndarray], matches: Sequence[np.ndarray], confs: Sequence[np.ndarray],
             width: int) -> Tuple[np.ndarray, np.ndarray]:
    """The prediction matched to each GT item of each frame, and its confidence, all frames at once.

    Parameters
    ----------
    tps, matches : sequence of numpy.ndarray, shape (T, P_f) each
        Each frame's matches at each threshold (true positive, matched GT).
    confs : sequence of numpy.ndarray, shape (P_f,) each
    width : int
        The padded number of GT items.

    Returns
    -------
    pred : numpy.ndarray of int, shape (F, T, width)
        The matched prediction (its index in the frame), -1 for none.
    conf : numpy.ndarray of float64, shape (F, T, width)
        Its confidence, -inf for none.
    """
    F, T = len(tps), tps[0].shape[0]
    pred = np.full((F, T, width), -1, dtype=np.int64)
    conf = np.full((F, T, width), -np.inf)
    sizes = [tp.shape[1] for tp in tps]
    if not sum(sizes):
        return pred, conf
    frame = np.repeat(np.arange(F), sizes)
    local = np.arange(len(frame)) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    t, k = np.nonzero(np.concatenate(tps, axis=1))
    gt = np.concatenate(matches, axis=1)[t, k]
    pred[frame[k], t, gt] = local[k]
    conf[frame[k], t, gt] = np.concatenate([np.asarray(c, dtype=np.float64) for c in confs])[k]
    return pred, conf


def _term_frames(kind: str, members: Sequence[int], batch: Sequence["TopInputs"], threshold: float) -> _TermFrames:
    """Pad the ``kind`` (``"ll"`` or ``"lt"``) term of frames ``members`` of ``batch`` into a :class:`_TermFrames`.

    The predicted topology is moved into GT index space: entry ``(i, j)`` of
    threshold ``t`` is the predicted edge between the predictions matched to
    GT ``i`` and GT ``j`` there; 0 where either is unmatched (an unmatched
    vertex is never kept, so no matrix reads it).
    """
    lanes_cols = kind == "ll"
    items = [batch[f] for f in members]
    gts = [it.gt_ll if lanes_cols else it.gt_lt for it in items]
    F, T = len(items), len(items[0].lane_tp)
    R = max(g.shape[0] for g in gts)
    C = max(g.shape[1] for g in gts)
    gt_values = np.zeros((F, R, C))
    rows_valid = np.zeros((F, R), dtype=bool)
    cols_valid = np.zeros((F, C), dtype=bool)
    for n, g in enumerate(gts):
        gt_values[n, : g.shape[0], : g.shape[1]] = g
        rows_valid[n, : g.shape[0]] = True
        cols_valid[n, : g.shape[1]] = True
    row_pred, row_conf = _matched([it.lane_tp for it in items], [it.lane_match for it in items],
                                  [it.lane_conf for it in items], R)
    if lanes_cols:
        col_pred, col_conf = row_pred, row_conf
    else:
        te_pred, te_conf = _matched([it.te_tp[None] for it in items], [it.te_match[None] for it in items],
                                    [it.te_conf for it in items], C)
        col_pred, col_conf = np.broadcast_to(te_pred, (F, T, C)), np.broadcast_to(te_conf, (F, T, C))
    x = np.where(rows_valid[:, None, :, None] & cols_valid[:, None, None, :], 0.0, -np.inf)
    x = np.ascontiguousarray(np.broadcast_to(x, (F, T, R, C)))
    mats = [it.pred_ll if lanes_cols else it.pred_lt for it in items]
    sparse: List[Tuple[int, Edges]] = [(n, m) for n, m in enumerate(mats) if isinstance(m, Edges)]
    width = int(max(row_pred.max(initial=-1), col_pred.max(initial=-1))) + 1  # 0: nothing matched
    if sparse and width:
        # Every frame's predicted edges at once: each end to the GT item its prediction is matched to.
        to_row = np.full((F, T, width), -1, dtype=np.int64)
        to_col = np.full((F, T, width), -1, dtype=np.int64)
        for to, pred in ((to_row, row_pred), (to_col, col_pred)):
            f_, t_, g_ = np.nonzero(pred >= 0)
            to[f_, t_, pred[f_, t_, g_]] = g_
        en = np.concatenate([np.full(len(m.rows), n) for n, m in sparse])
        er = np.concatenate([m.rows for _, m in sparse])
        ec = np.concatenate([m.cols for _, m in sparse])
        ev = np.concatenate([np.asarray(m.values, dtype=np.float64) for _, m in sparse])
        # An edge whose prediction is matched nowhere (index past the matched ones) lands on no GT item.
        gi = np.where(er[:, None] < width, to_row[en, :, np.minimum(er, width - 1)], -1)  # (E, T)
        gj = np.where(ec[:, None] < width, to_col[en, :, np.minimum(ec, width - 1)], -1)
        e_, t_ = np.nonzero((gi >= 0) & (gj >= 0))
        x[en[e_], t_, gi[e_, t_], gj[e_, t_]] = ev[e_]
    for n, m in enumerate(mats):
        if isinstance(m, Edges) or not m.size:
            continue
        for t in range(T):
            rows, cols = np.flatnonzero(row_pred[n, t] >= 0), np.flatnonzero(col_pred[n, t] >= 0)
            x[n, t, rows[:, None], cols[None, :]] = m[row_pred[n, t, rows][:, None], col_pred[n, t, cols][None, :]]
    return _TermFrames(list(members), gt_values != 0, gt_values, x, rows_valid, cols_valid, row_conf, col_conf,
                       row_pred >= 0, col_pred >= 0, lanes_cols, threshold)


def _kept(base: _TermFrames, rules: ProtocolRules, lane_cuts: Optional[np.ndarray],
          te_cuts: Optional[np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
    """Which GT vertices keep their matched prediction in each matrix the kit scores.

    Under v1.1 one matrix per lane threshold (kept = matched); under v1.0 ten
    per threshold, one per confidence cut (kept = matched with confidence at
    or above the cut).

    Returns
    -------
    rows_kept, cols_kept : numpy.ndarray of bool, shape (F, T, NC, R) / (F, T, NC, C)
    """
    if not rules.confidence_cuts:
        return base.row_matched[:, :, None, :], base.col_matched[:, :, None, :]
    assert lane_cuts is not None and te_cuts is not None
    rows = base.row_conf[:, :, None, :] >= lane_cuts[base.frames][:, :, :, None]
    col_cuts = lane_cuts[base.frames] if base.cols_are_lanes else te_cuts[base.frames][:, None, :]
    cols = base.col_conf[:, :, None, :] >= col_cuts[..., None]
    return rows, cols


def _row_values(b: _TermFrames, fill: np.ndarray, rows_kept: np.ndarray, cols_kept: np.ndarray, threshold: float,
                tie_order: TieOrder, distinct: Optional[Tuple[np.ndarray, np.ndarray]] = None,
                ) -> Tuple[List[List[float]], np.ndarray, np.ndarray]:
    """The per-vertex APs of every row of every matrix of a term.

    Rows whose AP is a constant (no GT neighbour that is also predicted) are
    counted without building them: their AP is 1 where the row has neither GT
    nor predicted entries, else 0. The others are ranked by
    :func:`_entry_aps` (or, where the threshold is negative, built and
    ranked by :func:`vertex_aps`).

    Parameters
    ----------
    b : _TermFrames
    fill : numpy.ndarray of float64, shape (F, R, C)
    rows_kept, cols_kept : numpy.ndarray of bool, shape (F, T, NC, R) / (F, T, NC, C)
    threshold : float
    tie_order : TieOrder
    distinct : (numpy.ndarray, numpy.ndarray), optional
        :func:`_distinct_cuts` of these kept vertices, if already known (it
        is the same for a term and its transpose).

    Returns
    -------
    ranked_aps : list of list of float, one per frame
        The ranked APs, each repeated as often as the kit counts it.
    ones : numpy.ndarray of int, shape (F,)
        How many constant APs of 1.
    nontrivial : numpy.ndarray of bool, shape (F,)
        Whether any AP came from the ranking formula.
    """
    F = b.gt.shape[0]
    T, NC = rows_kept.shape[1:3]
    fill_pred = fill > threshold  # (F, R, C)
    # Predicted entries of every row of every matrix, counted with products:
    # a kept row takes x where its column is kept and the fill elsewhere.
    cols = np.ascontiguousarray(np.broadcast_to(cols_kept, (F, T, NC, b.x.shape[3])).transpose(0, 1, 3, 2),
                                dtype=np.float32)  # (F, T, C, NC)
    swap = np.matmul(b.pred32, cols)
    swap -= np.matmul(fill_pred.astype(np.float32)[:, None], cols)  # (F, T, R, NC), exact small integers
    n_pred = swap.transpose(0, 1, 3, 2) * rows_kept
    n_pred += fill_pred.sum(axis=2, dtype=np.float32)[:, None, None, :]  # (F, T, NC, R)
    valid = b.rows_valid[:, None, None, :]
    has_gt = (b.n_gt > 0)[:, None, None, :]
    nontrivial = (valid & has_gt & (n_pred > 0)).any(axis=(1, 2, 3))
    ones = (valid & ~has_gt & (n_pred == 0)).sum(axis=(1, 2, 3))
    if threshold >= 0:
        f, values = _entry_aps(b, fill, rows_kept, cols_kept, cols, n_pred, threshold, tie_order, distinct)
    else:
        f, values = _rank_changed_rows(b, fill, rows_kept, cols_kept, threshold, tie_order)
    bounds = np.concatenate(([0], np.cumsum(np.bincount(f, minlength=F)))).tolist()
    flat = values.tolist()
    return [flat[lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:])], ones, nontrivial


def _entry_aps(b: _TermFrames, fill: np.ndarray, rows_kept: np.ndarray, cols_kept: np.ndarray, cols: np.ndarray,
               n_pred: np.ndarray, threshold: float, tie_order: TieOrder,
               distinct: Optional[Tuple[np.ndarray, np.ndarray]] = None) -> Tuple[np.ndarray, np.ndarray]:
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

    Parameters
    ----------
    b, fill, rows_kept, cols_kept, threshold, tie_order
        As in :func:`_row_values`.
    cols : numpy.ndarray of float32, shape (F, T, C, NC)
        The kept columns of every matrix.
    n_pred : numpy.ndarray of float32, shape (F, T, NC, R)
        The predicted entries of every row of every matrix.
    distinct : (numpy.ndarray, numpy.ndarray), optional
        :func:`_distinct_cuts` of ``rows_kept`` and ``cols_kept``, if already known.

    Returns
    -------
    f : numpy.ndarray of int, shape (n,)
        The frame of each AP, in frame order.
    aps : numpy.ndarray of float64, shape (n,)
        The APs, each repeated as often as the kit counts it (once a cut of
        the run of equal matrices it belongs to, :func:`_distinct_cuts`).
    """
    F, T, NC, R = n_pred.shape
    C = b.x.shape[3]
    rows_kept = np.broadcast_to(rows_kept, (F, T, NC, R))
    cols_kept = np.broadcast_to(cols_kept, (F, T, NC, C))
    first, repeats = distinct if distinct is not None else _distinct_cuts(rows_kept, cols_kept)
    found: List[Tuple[np.ndarray, ...]] = []  # per chunk: entry, threshold, cut, entries ranked before, ties
    for lo, hi in b.entry_chunks:
        en = b.entries(lo, hi)
        relevant = rows_kept[en.gf, :, :, en.gi] & cols_kept[en.gf, :, :, en.gc] & en.entry_pred[:, :, None]
        relevant &= first[en.gf]
        e, t, r = np.nonzero(relevant)  # (E, T, NC) -> the relevant entries of every matrix
        if not len(e):
            continue
        row_fill = fill[en.gf, en.gi][:, None, :]  # (E, 1, C)
        fill_pred = row_fill > threshold
        first_fill = fill_pred & ((row_fill > en.entry_x) | ((row_fill == en.entry_x) & en.before))
        # Entries before the relevant one: the fill's where the column is not kept, x's where it is.
        per_cut = [_ranked_before(en.first_x, first_fill, en.gf, e, t, r, cols)]
        if tie_order is TieOrder.KIT:
            # Ties with a non-GT entry only matter in rows long enough for the kit's sort to reorder
            # them, and are counted only for entries that have one (kept or not) at all.
            tie_fill = np.broadcast_to(fill_pred & (row_fill == en.entry_x) & en.other, en.tie_x.shape)
            some = np.any(en.tie_x, axis=2) | np.any(tie_fill, axis=2)  # (E, T)
            long = np.flatnonzero(some[e, t] & (n_pred[en.gf[e], t, r, en.gi[e]] > KIT_INSERTION_SORT_MAX))
            tied = np.zeros(len(e), dtype=np.int64)
            if long.size:
                tied[long] = _ranked_before(en.tie_x, tie_fill, en.gf, e[long], t[long], r[long], cols)
            per_cut.append(tied)
        found.append((e + lo, t, r) + tuple(per_cut))
    if not found:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    e, t, r = (np.concatenate([c[j] for c in found]) for j in range(3))
    per_cut = [np.concatenate([c[j] for c in found]) for j in range(3, len(found[0]))]
    gf, gi = b.gf, b.gi
    f, i = gf[e], gi[e]
    k = per_cut[0] + 1
    row = ((f * T + t) * NC + r) * R + i
    order = np.argsort(row * (C + 1) + k, kind="stable")  # by row, then rank (1 <= k <= C): lexsort's order
    row, k, e, t, r = row[order], k[order], e[order], t[order], r[order]
    starts = np.flatnonzero(np.concatenate(([True], row[1:] != row[:-1])))
    lengths = np.diff(np.append(starts, len(row)))
    nth = np.arange(len(row)) - np.repeat(starts, lengths) + 1
    f_r, t_r, r_r, i_r = gf[e[starts]], t[starts], r[starts], gi[e[starts]]
    rows_pred = n_pred[f_r, t_r, r_r, i_r].astype(np.int64)
    prec = nth.astype(np.float32) / k.astype(np.float32)
    num = _kit_dot_sums(prec, k - 1, np.repeat(rows_pred, lengths), starts)
    aps = num.astype(np.float64) / b.n_gt[f_r, i_r]
    if tie_order is TieOrder.KIT:
        ties = per_cut[1][order] > 0
        mixed = np.logical_or.reduceat(ties, starts) & (rows_pred > KIT_INSERTION_SORT_MAX)
        if mixed.any():
            step = max(1, _PAD_ENTRIES // max(1, C))
            for m in np.array_split(np.flatnonzero(mixed), max(1, -(-int(mixed.sum()) // step))):
                scores = _built_rows(b, fill, rows_kept, cols_kept, f_r[m], t_r[m], r_r[m], i_r[m])
                aps[m] = vertex_aps(b.gt[f_r[m], i_r[m]], scores, threshold, tie_order)[0]
    times = repeats[f_r, t_r, r_r]
    return np.repeat(f_r, times), np.repeat(aps, times)


def _distinct_cuts(rows_kept: np.ndarray, cols_kept: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Which matrices differ from the previous cut's, and how many cuts in a row share each.

    Consecutive confidence cuts often keep the same vertices: their matrices
    are then the same, and so are all their APs, which are computed once and
    counted once per cut.

    Parameters
    ----------
    rows_kept, cols_kept : numpy.ndarray of bool, shape (F, T, NC, R) / (F, T, NC, C)

    Returns
    -------
    first : numpy.ndarray of bool, shape (F, T, NC)
        The matrix is the first of its run of equal ones.
    repeats : numpy.ndarray of int64, shape (F, T, NC)
        The number of cuts from this one to the end of its run: for a first
        matrix, its run's length, the count its APs are given (the other
        matrices' values are not used). :func:`_rank_changed_rows` finds
        the same runs row by row, a finer split that its own rows need.
    """
    F, T, NC = rows_kept.shape[:3]
    first = np.ones((F, T, NC), dtype=bool)
    repeats = np.ones((F, T, NC), dtype=np.int64)
    if NC > 1:
        same = (rows_kept[:, :, 1:] == rows_kept[:, :, :-1]).all(axis=3)
        same &= (cols_kept[:, :, 1:] == cols_kept[:, :, :-1]).all(axis=3)  # (F, T, NC - 1): cut r + 1 equals r
        first[:, :, 1:] = ~same
        for r in range(NC - 2, -1, -1):
            repeats[:, :, r] += np.where(same[:, :, r], repeats[:, :, r + 1], 0)
    return first, repeats


def _ranked_before(kept_x: np.ndarray, kept_fill: np.ndarray, gf: np.ndarray, e: np.ndarray, t: np.ndarray,
                   r: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Entries of the row of entry ``e`` in matrix ``(t, r)`` that count, for each ``(e, t, r)`` asked.

    An entry counts as its predicted score where its column is kept
    (``kept_x``) and as its fill where it is not (``kept_fill``), both of
    shape (E, T, C) or broadcastable to it.

    Returns
    -------
    numpy.ndarray of int64, shape (n,)
    """
    diff = kept_x.astype(np.float32) - kept_fill.astype(np.float32)
    return kept_fill.sum(axis=2)[e, t] + _kept_column_sums(diff, gf, e, t, r, cols)


def _kept_column_sums(diff: np.ndarray, gf: np.ndarray, e: np.ndarray, t: np.ndarray, r: np.ndarray,
                      cols: np.ndarray) -> np.ndarray:
    """``sum_c diff[e, t, c] * cols[gf[e], t, c, r]`` for each ``(e, t, r)`` asked.

    Parameters
    ----------
    diff : numpy.ndarray of float32, shape (E, T, C)
    gf : numpy.ndarray of int, shape (E,)
        Each entry's frame (entries frame by frame).
    e, t, r : numpy.ndarray of int, shape (n,)
    cols : numpy.ndarray of float32, shape (F, T, C, NC)
        The kept columns of every matrix.

    Returns
    -------
    numpy.ndarray of int64, shape (n,)
    """
    f0 = int(gf[0])
    per = np.bincount(gf - f0)
    slot = np.arange(len(gf)) - np.repeat(np.cumsum(per) - per, per)
    T, C = diff.shape[1], diff.shape[2]
    if len(per) * T * int(per.max()) * C <= _PAD_ENTRIES:
        # One product for all frames, their entries padded to the most of any frame.
        pad = np.zeros((len(per), T, int(per.max()), C), dtype=np.float32)
        pad[gf - f0, :, slot] = diff
        return np.matmul(pad, cols[f0 : f0 + len(per)])[gf[e] - f0, t, slot[e], r].astype(np.int64)
    out = np.empty(len(e), dtype=np.int64)
    frame_of = gf[e]
    for f in np.unique(gf).tolist():  # a frame at a time: a frame with many GT entries
        mine = np.flatnonzero(gf == f)
        sums = np.matmul(diff[mine].transpose(1, 0, 2), cols[f])  # (T, E_f, NC)
        ask = np.flatnonzero(frame_of == f)
        out[ask] = sums[t[ask], slot[e[ask]], r[ask]].astype(np.int64)
    return out


def _built_rows(b: _TermFrames, fill: np.ndarray, rows_kept: np.ndarray, cols_kept: np.ndarray, f, t, r, i) -> np.ndarray:
    """Row ``i`` of matrix ``(t, r)`` of frame ``f``, for each index given: shape (n, C)."""
    F, T, NC = rows_kept.shape[0], b.x.shape[1], max(rows_kept.shape[2], cols_kept.shape[2])
    rk = np.broadcast_to(rows_kept, (F, T, NC, b.x.shape[2]))
    ck = np.broadcast_to(cols_kept, (F, T, NC, b.x.shape[3]))
    return np.where(rk[f, t, r, i][:, None] & ck[f, t, r], b.x[f, t, i], fill[f, i])


def _rank_changed_rows(b: _TermFrames, fill: np.ndarray, rows_kept: np.ndarray, cols_kept: np.ndarray,
                       threshold: float, tie_order: TieOrder) -> Tuple[np.ndarray, np.ndarray]:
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
    F, T, R, C = b.x.shape
    NC = max(rows_kept.shape[2], cols_kept.shape[2])
    kept = np.broadcast_to(rows_kept, (F, T, NC, R))
    cols_kept = np.broadcast_to(cols_kept, (F, T, NC, C))
    pred = np.where(kept[..., None] & cols_kept[:, :, :, None, :], b.x[:, :, None], fill[:, None, None]) > threshold
    n_rel = (pred & b.gt[:, None, None]).any(axis=4)  # (F, T, NC, R)
    # A row changes from one cut to the next where its own state or (if kept) the kept columns change.
    new = np.ones(kept.shape, dtype=bool)
    if NC > 1:
        cols_changed = (cols_kept[:, :, 1:] != cols_kept[:, :, :-1]).any(axis=3)  # (F, T, NC - 1)
        new[:, :, 1:] = (kept[:, :, 1:] != kept[:, :, :-1]) | (kept[:, :, 1:] & cols_changed[..., None])
    nxt = np.full(kept.shape, NC, dtype=np.int64)
    for cut in range(NC - 2, -1, -1):
        nxt[:, :, cut] = np.where(new[:, :, cut + 1], cut + 1, nxt[:, :, cut + 1])
    runs = nxt - np.arange(NC)[None, None, :, None]
    f, t, r, i = np.nonzero(b.rows_valid[:, None, None, :] & new & n_rel)
    aps = np.empty(len(f))
    step = max(1, _PAD_ENTRIES // max(1, C))
    for lo in range(0, len(f), step):  # rows built a bounded chunk at a time
        sl = slice(lo, lo + step)
        scores = _built_rows(b, fill, kept, cols_kept, f[sl], t[sl], r[sl], i[sl])
        aps[sl] = vertex_aps(b.gt[f[sl], i[sl]], scores, threshold, tie_order)[0]
    w = runs[f, t, r, i]
    return np.repeat(f, w), np.repeat(aps, w)


def _padding_groups(shapes: Sequence[Tuple[int, int]], n_thresholds: int) -> List[List[int]]:
    """Frames grouped by size so that no padded group exceeds :data:`_PAD_ENTRIES` entries (one frame may)."""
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
    ``pred_lt`` the predicted edge confidences (dense, or :class:`~olv2bench.frames.frame.Edges`); the lane and element fields
    are the matching's (confidences ``(P,)`` / ``(Q,)``, visiting order, tp
    and matched GT per lane threshold ``(n_thresholds, P)``, GT counts).
    """

    gt_ll: np.ndarray
    gt_lt: np.ndarray
    pred_ll: Union[np.ndarray, Edges]
    pred_lt: Union[np.ndarray, Edges]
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
    """Per-frame TOP evidence of many frames (any task), every protocol from one padding of each term.

    Every matrix the kit scores for a frame (one per lane threshold, times
    the ten confidence cuts under v1.0) is described by which GT vertices
    keep their match in it (:func:`_kept`). What the protocols share (the
    matched sides, the predicted topology in GT index space, which entries
    rank before each GT entry) is computed once per group of frames
    (:class:`_TermFrames`); each protocol then adds its cuts and its fill,
    and the per-vertex APs of all its matrices are counted in a few
    vectorised passes (:func:`_row_values`).

    Returns
    -------
    list of dict of Protocol to FrameTop
        One per item.
    """
    if not items:
        return []
    threshold, tie_order = config.edge_confidence_threshold, config.tie_order
    protocols = [Protocol(p) for p in protocols]
    n_t = len(items[0].lane_tp)
    on = {"ll": [0 not in it.gt_ll.shape for it in items], "lt": [0 not in it.gt_lt.shape for it in items]}
    lane_cuts = te_cuts = None
    if any(RULES[p].confidence_cuts for p in protocols):
        confs, orders = [it.lane_conf for it in items], [it.lane_order for it in items]
        lane_cuts = np.stack([_confidence_cuts_batch(confs, orders, [it.lane_tp[t] for it in items],
                                                     [it.n_gt_lanes for it in items]) for t in range(n_t)], axis=1)
        te_cuts = _confidence_cuts_batch([it.te_conf for it in items], [it.te_order for it in items],
                                         [it.te_tp for it in items], [it.n_gt_te for it in items])
    empty = VertexAPs().as_tuple()
    terms: Dict[Tuple[Protocol, str], Dict[int, TopTerm]] = {(p, k): {} for p in protocols for k in on}
    for kind in on:
        frames = [f for f, is_on in enumerate(on[kind]) if is_on]
        shapes = [(items[f].gt_ll if kind == "ll" else items[f].gt_lt).shape for f in frames]
        for group in _padding_groups(shapes, n_t):
            base = _term_frames(kind, [frames[g] for g in group], items, threshold)
            for proto in protocols:
                rules = RULES[proto]
                rows_kept, cols_kept = _kept(base, rules, lane_cuts, te_cuts)
                fill = base.fill(rules.unmatched_scale)
                n_cuts = max(rows_kept.shape[2], cols_kept.shape[2])
                F, R, C = fill.shape
                # The runs of equal matrices are those of the term and of its transpose alike (only
                # the ranking from GT entries reads them, for a non-negative threshold).
                distinct = _distinct_cuts(np.broadcast_to(rows_kept, (F, n_t, n_cuts, R)),
                                          np.broadcast_to(cols_kept, (F, n_t, n_cuts, C))) if threshold >= 0 else None
                rows = _row_values(base, fill, rows_kept, cols_kept, threshold, tie_order, distinct)
                cols = _row_values(base.transposed(), fill.transpose(0, 2, 1), cols_kept, rows_kept, threshold,
                                   tie_order, distinct)
                n_matrices = n_t * n_cuts
                for n, g in enumerate(group):
                    total = math.fsum(rows[0][n] + cols[0][n] + [float(rows[1][n] + cols[1][n])])
                    terms[proto, kind][frames[g]] = TopTerm(total, n_matrices * sum(shapes[g]),
                                                            bool(rows[2][n] or cols[2][n]))
    return [{p: FrameTop(terms[p, "ll"].get(f, empty), terms[p, "lt"].get(f, empty)) for p in protocols}
            for f in range(len(items))]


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
        items.append(TopInputs(g.topology_ll, g.topology_lt, p.ll, p.lt,
                               lane_conf, m.lane_order, m.lane_tp, m.lane_match, g.num_lanes,
                               te_conf, m.te_order, m.te_tp, m.te_match, g.num_elements))
    return top_evidence(items, config, protocols)


def combine_top(evidence: Sequence[_HasTop], protocol: Protocol) -> Tuple[VertexAPs, VertexAPs]:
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


def top_scores(evidence: Sequence[_HasTop], protocol: Protocol) -> TopScores:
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

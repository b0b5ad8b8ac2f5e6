"""TOP_ll and TOP_lt: topology scores, and the one place where the protocols differ.

TOP_ll scores the lane-lane adjacency, TOP_lt the lane-traffic-element
adjacency. For a GT adjacency ``A (R, C)`` and a scored matrix ``S (R, C)``
built from the matched predictions (``matching.py``: the matches DET uses),
every row and every column of ``S`` gets an average precision over its entries
strictly above the edge-confidence threshold, ranked by descending score.
TOP is the mean of all these per-vertex APs over every frame, lane threshold
and (v1.0) confidence cut (``docs/metrics.md``).

The pipeline in this module:

* :func:`frame_blocks` builds, for one frame, every distinct ``S`` the kit
  scores (one :class:`Block` per term);
* :func:`score_blocks` / :func:`vertex_aps` score the blocks of many frames in
  one vectorised pass;
* :func:`frames_top` runs both on a batch of frames for each protocol asked
  (the per-frame evidence keeps the sums);
* :func:`top_scores` turns the sums of all frames into TOP_ll and TOP_lt.

How the protocols differ (:data:`RULES`, used by :func:`frame_blocks`, and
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
    "Block",
    "vertex_aps",
    "confidence_cuts",
    "frame_blocks",
    "score_blocks",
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
        lane_key = row[blocked] * _SDOT_BLOCK + pos[blocked] % _SDOT_BLOCK
        by_lane = np.argsort(lane_key, kind="stable")  # rank order within each lane
        lanes = _sequential_sums(prec[blocked][by_lane], lane_key[by_lane], n_rows * _SDOT_BLOCK, np.float32)
        acc = lanes.reshape(n_rows, 4, 8)
        half = acc[:, :, :4] + acc[:, :, 4:]
        quad = (half[:, 0] + half[:, 1]) + (half[:, 2] + half[:, 3])
        kernel = (quad[:, 0] + quad[:, 1]) + (quad[:, 2] + quad[:, 3])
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


def frame_blocks(
    protocol: Protocol,
    gt_lclc: np.ndarray,
    gt_lcte: np.ndarray,
    pred_lclc: np.ndarray,
    pred_lcte: np.ndarray,
    lane_conf: np.ndarray,
    lane_order: np.ndarray,
    lane_tp: np.ndarray,
    lane_match: np.ndarray,
    n_gt_lanes: int,
    te_conf: np.ndarray,
    te_order: np.ndarray,
    te_tp: np.ndarray,
    te_match: np.ndarray,
    n_gt_te: int,
    threshold: float,
    tie_order: TieOrder,
    shared: Optional["FrameSides"] = None,
) -> List["Block"]:
    """The matrices whose per-vertex APs make one frame's TOP_ll and TOP_lt.

    The kit collects per-vertex APs for every lane threshold (and, in v1.0,
    for every one of the ten confidence cuts). Each combination is a pair of
    masks over the GT items ("matched, and above the cut"); many coincide, so
    each distinct one is scored once and its APs counted as often as the kit
    counts them.

    ``shared`` is what :func:`frame_sides` computed for the frame (the part
    that does not depend on the protocol), when scoring several protocols.

    Returns
    -------
    list of Block
        One for TOP_ll and one for TOP_lt (none for a term whose GT matrix
        has a zero dimension); score them with :func:`score_blocks`.
    """
    blocks: List[Block] = []
    lclc_on = 0 not in gt_lclc.shape
    lcte_on = 0 not in gt_lcte.shape
    if not (lclc_on or lcte_on):
        return blocks
    rules = RULES[Protocol(protocol)]
    n_t = len(lane_tp)
    if shared is None:
        shared = frame_sides(pred_lclc, pred_lcte, lane_conf, lane_tp, lane_match, n_gt_lanes, te_conf, te_tp, te_match,
                             n_gt_te, lclc_on, lcte_on)
    lane_side = shared.lane_side
    te_pred, te_confs = shared.te_side
    if not rules.confidence_cuts:
        lane_masks = [[lane_side[t][0] >= 0] for t in range(n_t)]
        te_masks = [te_pred >= 0]
    else:
        # Cut r keeps matched predictions with confidence >= cut_r (no prediction: no cut, no match).
        lane_masks = []
        for t in range(n_t):
            if len(lane_conf):
                cuts = confidence_cuts(lane_conf, lane_order, lane_tp[t], n_gt_lanes)
                lane_masks.append(list(lane_side[t][1][None, :] >= cuts[:, None]))
            else:
                lane_masks.append([np.zeros(n_gt_lanes, bool)] * NUM_CONFIDENCE_CUTS)
        if len(te_conf):
            te_masks = list(te_confs[None, :] >= confidence_cuts(te_conf, te_order, te_tp, n_gt_te)[:, None])
        else:
            te_masks = [np.zeros(n_gt_te, bool)] * NUM_CONFIDENCE_CUTS
    # The combinations the kit visits: (threshold, lane mask, element mask).
    combos = [(t, lane_masks[t][r], te_masks[r]) for r in range(len(te_masks)) for t in range(n_t)]
    if lclc_on:
        blocks.append(_block("ll", gt_lclc, shared.remapped_ll, [(t, m, m) for t, m, _ in combos], rules, threshold))
    if lcte_on:
        blocks.append(_block("lt", gt_lcte, shared.remapped_lt, combos, rules, threshold))
    return blocks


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
    """What :func:`frame_blocks` needs of a frame whatever the protocol (computed once for all protocols)."""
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


class Block:
    """Rows to score for one term of one frame: every distinct S, rows then columns.

    Attributes
    ----------
    kind : str
        ``"ll"`` or ``"lt"``.
    gt, scores : numpy.ndarray, shape (rows, width)
        The rows (and columns, as rows) of vertices that are matched in their
        S, padded with entries that are neither GT nor predicted (no AP changes).
    counts : numpy.ndarray of int, shape (rows,)
        How many times the kit counts each row's AP.
    fixed_aps, fixed_counts : numpy.ndarray, shape (k,)
        APs known without ranking, of the rows and columns of vertices that
        are not matched in their S (their entries are all the protocol's
        fill), and how many times each is counted.
    fixed_ranked : bool
        Whether any of those came from the ranking formula in the kit.
    """

    __slots__ = ("kind", "gt", "scores", "counts", "fixed_aps", "fixed_counts", "fixed_ranked")

    def __init__(self, kind: str, gt: np.ndarray, scores: np.ndarray, counts: np.ndarray,
                 fixed_aps: Optional[np.ndarray] = None, fixed_counts: Optional[np.ndarray] = None,
                 fixed_ranked: bool = False) -> None:
        self.kind, self.gt, self.scores, self.counts = kind, gt, scores, counts
        self.fixed_aps = np.zeros(0) if fixed_aps is None else fixed_aps
        self.fixed_counts = np.zeros(0, dtype=np.int64) if fixed_counts is None else fixed_counts
        self.fixed_ranked = fixed_ranked


def _fixed_vertex_aps(n_gt: np.ndarray, width: int, fill_predicted: bool) -> Tuple[np.ndarray, np.ndarray]:
    """APs (and ranked flags) of vertices whose entries are all fill: GT entries 0, the others the fill score.

    No entry is then both GT and predicted, so the AP is 1 only where the
    vertex has no GT neighbour and nothing is predicted, else 0.
    """
    n_pred = width - n_gt if fill_predicted else np.zeros_like(n_gt)
    aps = ((n_gt == 0) & (n_pred == 0)).astype(np.float64)
    return aps, (n_gt > 0) & (n_pred > 0)


def _distinct(combos) -> Tuple[List[Tuple[int, np.ndarray, np.ndarray]], List[int]]:
    """The distinct (threshold, row mask, column mask) combinations, and how often each occurs."""
    distinct: Dict[Tuple[int, bytes, bytes], int] = {}
    mult: List[int] = []
    picks: List[Tuple[int, np.ndarray, np.ndarray]] = []
    for t, rmask, cmask in combos:
        key = (t, rmask.tobytes(), cmask.tobytes())
        k = distinct.get(key)
        if k is None:
            distinct[key] = len(picks)
            picks.append((t, rmask, cmask))
            mult.append(1)
        else:
            mult[k] += 1
    return picks, mult


def _block(kind: str, gt: np.ndarray, remapped, combos, rules: ProtocolRules, threshold: float = 0.5) -> Block:
    """The block of one term: every S in full (cheapest with few distinct S, as under v1.1)."""
    if rules.confidence_cuts:
        return _block_matched(kind, gt, remapped, combos, rules, threshold)
    picks, mult = _distinct(combos)
    R, C = gt.shape
    n = len(picks)
    # Entries between vertices that are not both matched: the protocol's rule.
    fill = (1.0 - gt) * rules.unmatched_scale
    rows = np.stack([p[1] for p in picks])  # (n, R)
    cols = np.stack([p[2] for p in picks])  # (n, C)
    source = np.stack([remapped[p[0]] for p in picks])  # (n, R, C)
    stack = np.where(rows[:, :, None] & cols[:, None, :], source, fill[None])
    width = max(R, C)
    gt_b = gt.astype(bool)
    all_gt = np.zeros((n * (R + C), width), dtype=bool)
    all_s = np.zeros((n * (R + C), width), dtype=np.float64)
    all_gt[: n * R, :C] = np.tile(gt_b, (n, 1))
    all_gt[n * R :, :R] = np.tile(gt_b.T, (n, 1))
    all_s[: n * R, :C] = stack.reshape(n * R, C)
    all_s[n * R :, :R] = stack.transpose(0, 2, 1).reshape(n * C, R)
    counts = np.concatenate([np.repeat(mult, R), np.repeat(mult, C)])
    return Block(kind, all_gt, all_s, counts)


def _block_matched(kind: str, gt: np.ndarray, remapped, combos, rules: ProtocolRules, threshold: float) -> Block:
    """The block of one term, ranking only the vertices that need it (cheapest with many distinct S, as under v1.0).

    A vertex that is not matched in its S has only fill entries, and a
    matched one none of whose GT neighbours is predicted has no relevant
    entry: the AP of both is known without ranking (0 or 1).
    """
    picks, mult = _distinct(combos)
    R, C = gt.shape
    gt_b = gt.astype(bool)
    # Entries between vertices that are not both matched: the protocol's rule.
    fill = (1.0 - gt) * rules.unmatched_scale
    rows = np.stack([p[1] for p in picks])  # (n, R)
    cols = np.stack([p[2] for p in picks])  # (n, C)
    t_of = np.array([p[0] for p in picks], dtype=np.int64)
    weights = np.asarray(mult, dtype=np.int64)
    source = np.stack(remapped)  # (n_thresholds, R, C)
    if threshold < 0:  # GT entries (fill 0) would count as predicted: rank every vertex
        rows = np.ones_like(rows)
        cols = np.ones_like(cols)
    # Matched vertices: their row (column) of S mixes predicted scores and fill.
    kr, ki = np.nonzero(rows)
    kc, kj = np.nonzero(cols)
    row_s = np.where(cols[kr], source[t_of[kr], ki], fill[ki])  # (m, C)
    col_s = np.where(rows[kc], source[t_of[kc], :, kj], fill[:, kj].T)  # (m', R)
    row_g, col_g = gt_b[ki], gt_b[:, kj].T
    fixed = []  # (aps, counts, ranked) known without ranking
    if threshold >= 0:
        # A matched vertex none of whose GT neighbours is predicted has no relevant entry: no ranking needed.
        row_p, col_p = row_s > threshold, col_s > threshold
        row_rel, col_rel = (row_g & row_p).any(axis=1), (col_g & col_p).any(axis=1)
        for g_, p_, rel, w in ((row_g, row_p, row_rel, weights[kr]), (col_g, col_p, col_rel, weights[kc])):
            n_gt, n_pred = g_[~rel].sum(axis=1), p_[~rel].sum(axis=1)
            fixed.append((((n_gt == 0) & (n_pred == 0)).astype(np.float64), w[~rel], bool(((n_gt > 0) & (n_pred > 0)).any())))
        row_s, row_g, kr = row_s[row_rel], row_g[row_rel], kr[row_rel]
        col_s, col_g, kc = col_s[col_rel], col_g[col_rel], kc[col_rel]
    width = max(R, C)
    m, m2 = len(kr), len(kc)
    all_gt = np.zeros((m + m2, width), dtype=bool)
    all_s = np.zeros((m + m2, width), dtype=np.float64)
    all_gt[:m, :C] = row_g
    all_gt[m:, :R] = col_g
    all_s[:m, :C] = row_s
    all_s[m:, :R] = col_s
    counts = np.concatenate([weights[kr], weights[kc]])
    # Unmatched vertices: every entry is fill, so their AP is known.
    fill_predicted = rules.unmatched_scale > threshold
    row_aps, row_ranked = _fixed_vertex_aps(gt_b.sum(axis=1), C, fill_predicted)
    col_aps, col_ranked = _fixed_vertex_aps(gt_b.sum(axis=0), R, fill_predicted)
    row_w = weights @ ~rows  # (R,): how often each row is unmatched in a counted S
    col_w = weights @ ~cols
    fixed_ranked = bool((row_ranked & (row_w > 0)).any() or (col_ranked & (col_w > 0)).any())
    fixed_ranked = fixed_ranked or any(r for _, w, r in fixed if len(w))
    return Block(kind, all_gt, all_s, counts, np.concatenate([row_aps, col_aps] + [a for a, _, _ in fixed]),
                 np.concatenate([row_w, col_w] + [w for _, w, _ in fixed]), fixed_ranked)


def score_blocks(blocks: Sequence[Block], threshold: float, tie_order: TieOrder) -> List[VertexAPs]:
    """Per-vertex APs of many blocks in one vectorised pass (one result a block)."""
    if not blocks:
        return []
    width = max(b.gt.shape[1] for b in blocks)
    sizes = [len(b.counts) for b in blocks]
    gt = np.zeros((sum(sizes), width), dtype=bool)
    sc = np.zeros((sum(sizes), width), dtype=np.float64)
    lo = 0
    for b, n in zip(blocks, sizes):
        gt[lo : lo + n, : b.gt.shape[1]] = b.gt
        sc[lo : lo + n, : b.gt.shape[1]] = b.scores
        lo += n
    aps, ranked = vertex_aps(gt, sc, threshold, tie_order)
    out, lo = [], 0
    for b, n in zip(blocks, sizes):
        v = VertexAPs()
        values = np.concatenate([np.repeat(aps[lo : lo + n], b.counts), np.repeat(b.fixed_aps, b.fixed_counts)])
        v.add_values(values, bool(ranked[lo : lo + n].any()) or b.fixed_ranked)
        out.append(v)
        lo += n
    return out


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
    """Per-frame TOP evidence of many frames (any task), scored in one pass per protocol.

    Returns
    -------
    list of dict of Protocol to FrameTop
        One per item.
    """
    tops: List[Dict[Protocol, FrameTop]] = [dict() for _ in items]
    empty = VertexAPs().as_tuple()
    # The matched sides of each frame, once for all protocols.
    sides: List[Optional["FrameSides"]] = []
    for it in items:
        ll_on, lt_on = 0 not in it.gt_ll.shape, 0 not in it.gt_lt.shape
        sides.append(frame_sides(it.pred_ll, it.pred_lt, it.lane_conf, it.lane_tp, it.lane_match, it.n_gt_lanes,
                                 it.te_conf, it.te_tp, it.te_match, it.n_gt_te, ll_on, lt_on)
                     if (ll_on or lt_on) else None)
    for proto in [Protocol(p) for p in protocols]:
        blocks, owners = [], []
        for f, (it, side) in enumerate(zip(items, sides)):
            if side is None:
                continue
            for b in frame_blocks(
                proto, it.gt_ll, it.gt_lt, it.pred_ll, it.pred_lt,
                it.lane_conf, it.lane_order, it.lane_tp, it.lane_match, it.n_gt_lanes,
                it.te_conf, it.te_order, it.te_tp, it.te_match, it.n_gt_te,
                config.edge_confidence_threshold, config.tie_order, shared=side,
            ):
                blocks.append(b)
                owners.append(f)
        scored = score_blocks(blocks, config.edge_confidence_threshold, config.tie_order)
        terms: List[Dict[str, TopTerm]] = [{"ll": empty, "lt": empty} for _ in items]
        for f, b, v in zip(owners, blocks, scored):
            terms[f][b.kind] = v.as_tuple()
        for f, t in enumerate(terms):
            tops[f][proto] = FrameTop(t["ll"], t["lt"])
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

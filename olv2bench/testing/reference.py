"""A deliberately slow, obviously correct implementation: the test oracle.

Every step of ``docs/metrics.md`` is written out as plain loops over
frames, pairs, points and vertices, with the official kit's numeric types made
explicit (numpy < 2 promoted a Python int with a numpy float scalar to
float64; here such ints are written as ``np.float64``). It shares nothing with
the fast engine but the validated frames and :func:`kitsort.reference_argsort`.
It is far too slow for real use: tests compare the engine against it.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..config import EvalConfig
from ..constants import (
    EGO_RELAXATION_FLOOR,
    EGO_RELAXATION_PER_M,
    FLOAT32_EPS,
    NUM_ATTRIBUTES,
    NUM_CONFIDENCE_CUTS,
    NUM_RECALL_LEVELS,
    RECALL_LEVELS,
    WEAK_FALSE_EDGE,
    Metric,
    Protocol,
    TieOrder,
)
from ..frames.frame import Frame
from ..metrics.kitsort import reference_argsort
from ..metrics.ols import ols

__all__ = ["reference_scores", "frechet", "chamfer", "iou_distance"]

EPS32 = np.float32(FLOAT32_EPS)


def _argsort_desc(values: Sequence[float], tie_order: TieOrder) -> List[int]:
    neg = [-float(v) for v in values]
    if tie_order is TieOrder.STABLE:
        return sorted(range(len(neg)), key=lambda i: neg[i])
    return [int(i) for i in reference_argsort(neg)]


def _dist(a: Sequence[float], b: Sequence[float]) -> float:
    return math.sqrt(sum((float(x) - float(y)) ** 2 for x, y in zip(a, b)))


def _floats(points: np.ndarray) -> List[List[float]]:
    """The points as Python floats (each exactly its array value)."""
    return np.asarray(points).tolist()


def frechet(gt: np.ndarray, pred: np.ndarray) -> float:
    """Discrete Fréchet distance (Eiter and Mannila), plain dynamic programme."""
    g, p = _floats(gt), _floats(pred)
    n, m = len(p), len(g)
    ca = [[0.0] * m for _ in range(n)]
    for i in range(n):
        for j in range(m):
            c = _dist(p[i], g[j])
            if i == 0 and j == 0:
                ca[i][j] = c
            elif i == 0:
                ca[i][j] = max(ca[i][j - 1], c)
            elif j == 0:
                ca[i][j] = max(ca[i - 1][j], c)
            else:
                ca[i][j] = max(min(ca[i - 1][j], ca[i][j - 1], ca[i - 1][j - 1]), c)
    return ca[n - 1][m - 1]


def chamfer(gt: np.ndarray, pred: np.ndarray) -> float:
    """Symmetric mean nearest-point distance, dropping a closed GT's repeated last point."""
    g, p = _floats(gt), _floats(pred)
    if g[0] == g[-1]:
        g = g[:-1]
    d = [[_dist(a, b) for b in g] for a in p]
    to_gt = sum(min(row) for row in d) / len(p)
    to_pred = sum(min(d[i][j] for i in range(len(p))) for j in range(len(g))) / len(g)
    return (to_pred + to_gt) / 2


def iou_distance(gt: np.ndarray, pred: np.ndarray) -> float:
    """``1 - IoU`` with numpy scalars in the boxes' own dtypes."""
    bxmin = max(pred[0][0], gt[0][0])
    bymin = max(pred[0][1], gt[0][1])
    bxmax = min(pred[1][0], gt[1][0])
    bymax = min(pred[1][1], gt[1][1])
    zero = np.float64(0)  # a Python 0 promoted numpy < 2 scalars to float64
    with np.errstate(all="ignore"):
        w = bxmax - bxmin
        h = bymax - bymin
        inter = (w if not zero > w else zero) * (h if not zero > h else zero)
        p_area = (pred[1][0] - pred[0][0]) * (pred[1][1] - pred[0][1])
        g_area = (gt[1][0] - gt[0][0]) * (gt[1][1] - gt[0][1])
        union = p_area + g_area - inter
        return float(np.float64(1) - np.float64(inter / union))


def _relaxation(points: np.ndarray) -> float:
    """``max(0.5, 1 - 0.005 e)``, ``e`` the smallest point norm in the lane's dtype.

    The kit's norm goes through BLAS, whose float32 summation order (and use
    of FMA) depends on the build; the squares are summed here in float32, in
    order, which agrees with it to the last bit or one ulp (1e-9 in ``r``).
    """
    if points.dtype == np.float64:
        ego = min(math.sqrt(sum(float(x) ** 2 for x in p)) for p in points)
    else:
        norms = []
        for p in points:
            x, y, z = (np.float32(v) for v in p)
            sq = np.float32(np.float32(np.float32(x * x) + np.float32(y * y)) + np.float32(z * z))
            norms.append(float(np.sqrt(sq.astype(points.dtype))))
        ego = min(norms)
    return max(EGO_RELAXATION_FLOOR, 1.0 - EGO_RELAXATION_PER_M * ego)


def _tpfp(dist: List[List[float]], conf: List[float], threshold: float, tie: TieOrder):
    n_gt, n_pred = len(dist), len(conf)
    tp = [0] * n_pred
    match: List[object] = [None] * n_pred
    if n_gt == 0 or n_pred == 0:
        return tp, match
    taken = [False] * n_gt
    for p in _argsort_desc(conf, tie):
        col = [dist[g][p] for g in range(n_gt)]
        if any(math.isnan(x) for x in col):
            continue  # numpy's min is NaN: no match
        best = min(range(n_gt), key=lambda g: (col[g], g))
        if col[best] < threshold and not taken[best]:
            taken[best] = True
            tp[p] = 1
            match[p] = best
    return tp, match


def _ap(conf: List[float], tp: List[int], n_gt: int, tie: TieOrder) -> np.float32:
    if not conf and n_gt == 0:
        return np.float32(1)
    order = _argsort_desc(conf, tie)
    tps = fps = np.float32(0)
    recalls, precisions = [], []
    for i in order:
        tps = np.float32(tps + np.float32(tp[i]))
        fps = np.float32(fps + np.float32(1 - tp[i]))
        recalls.append(np.float32(tps / np.float32(max(n_gt, float(EPS32)))))
        precisions.append(np.float32(tps / max(np.float32(tps + fps), EPS32)))
    ap = np.float32(0)
    for s in RECALL_LEVELS:
        level = np.float32(s)  # numpy < 2 compared the float32 recalls in float32
        ok = [p for r, p in zip(recalls, precisions) if r >= level]
        if ok:
            ap = np.float32(ap + max(ok))
    return np.float32(ap / np.float32(NUM_RECALL_LEVELS))


def _vertex_ap(gt_nb: List[int], scores: List[float], threshold: float, tie: TieOrder) -> Tuple[float, bool]:
    pred = [j for j, s in enumerate(scores) if s > threshold]
    if not gt_nb and not pred:
        return 1.0, False
    if not gt_nb or not pred:
        return 0.0, False
    order = _argsort_desc([scores[j] for j in pred], tie)
    hits = np.float32(0)
    total = np.float32(0)
    for k, idx in enumerate(order, start=1):
        if pred[idx] in gt_nb:
            hits = np.float32(hits + 1)
            total = np.float32(total + np.float32(hits / np.float32(k)))
    return float(total) / len(gt_nb), True


def _graph_aps(gt: np.ndarray, S: np.ndarray, threshold: float, tie: TieOrder) -> Tuple[List[float], bool]:
    out, nontrivial = [], False
    for mat_gt, mat_s in ((gt, S), (gt.T, S.T)):
        for r in range(mat_gt.shape[0]):
            nb = [j for j in range(mat_gt.shape[1]) if mat_gt[r, j]]
            v, nt = _vertex_ap(nb, [float(x) for x in mat_s[r]], threshold, tie)
            out.append(v)
            nontrivial |= nt
    return out, nontrivial


def _cuts(conf: List[float], tp: List[int], n_gt: int, tie: TieOrder) -> List[float]:
    order = _argsort_desc(conf, tie)
    recalls, acc = [], np.float32(0)
    for i in order:
        acc = np.float32(acc + np.float32(tp[i]))
        recalls.append(np.float32(acc / np.float32(max(n_gt, float(EPS32)))))
    n = len(recalls)
    cuts = []
    for pct in range(10, 101, 10):
        index = (n * (pct / 100)) - 1 - 0.5
        prev = math.floor(index)
        pos = prev if (index - prev == 0 and prev % 2 == 0) else prev + 1
        value = recalls[max(pos, 0)]
        last = max(i for i, r in enumerate(recalls) if r == value)
        cuts.append(conf[order[last]])
    return cuts


def reference_scores(
    gts: Sequence[Frame], preds: Sequence[Frame], config: Optional[EvalConfig] = None
) -> Dict[str, float]:
    """The five numbers, computed the slow way.

    Parameters
    ----------
    gts, preds : sequence of Frame
        Ground truth and predictions, paired by position, in evaluation order.
    config : EvalConfig, optional
        Default: ``EvalConfig()``.

    Returns
    -------
    dict of str to float
    """
    if config is None:
        config = EvalConfig()
    tie = config.tie_order
    lane_d, te_d = [], []
    for g, p in zip(gts, preds):
        rows = []
        for gl in g.lane_points:
            r = _relaxation(gl)
            row = []
            for pl in p.lane_points:
                if chamfer(gl, pl) * r < config.chamfer_prefilter_m:
                    row.append(frechet(gl, pl) * r)
                else:
                    row.append(config.sentinel_distance_m)
            rows.append(row)
        lane_d.append(rows)
        gboxes = [b.astype(_DTYPES[k]) for b, k in zip(g.elements.boxes, g.elements.box_rank)]
        pboxes = [b.astype(_DTYPES[k]) for b, k in zip(p.elements.boxes, p.elements.box_rank)]
        te_d.append([[iou_distance(gb, pb) for pb in pboxes] for gb in gboxes])

    lane_aps, lane_match = [], {}
    for t in config.lane_thresholds_m:
        confs, tps, n_gt = [], [], 0
        for f, (g, p) in enumerate(zip(gts, preds)):
            tp, m = _tpfp(lane_d[f], list(p.confidences[0]), t, tie)
            lane_match[(f, t)] = (tp, m)
            confs += list(p.confidences[0])
            tps += tp
            n_gt += g.num_lanes
        lane_aps.append(_ap(confs, tps, n_gt, tie))
    det_l = float(np.asarray(lane_aps, dtype=np.float32).mean())

    attr_aps = []
    for a in range(NUM_ATTRIBUTES):
        confs, tps, n_gt = [], [], 0
        for f, (g, p) in enumerate(zip(gts, preds)):
            gi = [i for i in range(g.num_elements) if g.elements.attr[i] == a]
            pi = [i for i in range(p.num_elements) if p.elements.attr[i] == a]
            sub = [[te_d[f][i][j] for j in pi] for i in gi]
            tp, _ = _tpfp(sub, [p.confidences[1][j] for j in pi], config.te_iou_distance_threshold, tie)
            confs += [p.confidences[1][j] for j in pi]
            tps += tp
            n_gt += len(gi)
        attr_aps.append(_ap(confs, tps, n_gt, tie))
    det_t = float(np.asarray(attr_aps, dtype=np.float32).mean())

    te_match = {f: _tpfp(te_d[f], list(p.confidences[1]), config.te_iou_distance_threshold, tie)
                for f, p in enumerate(preds)}

    v10 = config.protocol is Protocol.V1_0
    cuts = range(NUM_CONFIDENCE_CUTS) if v10 else range(1)  # v1.1: no cut
    ll_vals: List[float] = []
    lt_vals: List[float] = []
    flags = {"ll": False, "lt": False}
    for r in cuts:
        for t in config.lane_thresholds_m:
            for f, (g, p) in enumerate(zip(gts, preds)):
                ltp, lm = lane_match[(f, t)]
                ttp, tm = te_match[f]
                lanes = {lm[i]: i for i in range(p.num_lanes) if ltp[i]}
                elems = {tm[i]: i for i in range(p.num_elements) if ttp[i]}
                if v10:
                    if p.num_lanes:
                        lc = _cuts(list(p.confidences[0]), ltp, g.num_lanes, tie)[r]
                        lanes = {k: i for k, i in lanes.items() if p.confidences[0][i] >= lc}
                    if p.num_elements:
                        tc = _cuts(list(p.confidences[1]), ttp, g.num_elements, tie)[r]
                        elems = {k: i for k, i in elems.items() if p.confidences[1][i] >= tc}
                for kind, gmat, pmat, cols, vals in (
                    ("ll", g.topology_ll, p.topology_ll, lanes, ll_vals),
                    ("lt", g.topology_lt, p.topology_lt, elems, lt_vals),
                ):
                    if 0 in gmat.shape:
                        continue
                    S = np.empty(gmat.shape)
                    for i in range(gmat.shape[0]):
                        for j in range(gmat.shape[1]):
                            if i in lanes and j in cols:
                                S[i, j] = pmat[lanes[i], cols[j]]
                            elif v10:
                                S[i, j] = 1 - gmat[i, j]
                            else:
                                S[i, j] = (1 - gmat[i, j]) * WEAK_FALSE_EDGE
                    got, nt = _graph_aps(gmat.astype(bool), S, config.edge_confidence_threshold, tie)
                    vals += got
                    flags[kind] |= nt

    def mean(vals: List[float], nontrivial: bool) -> float:
        if not vals:
            return 0.0
        m = math.fsum(vals) / len(vals)
        return m if nontrivial else float(np.float32(m))

    top_ll, top_lt = mean(ll_vals, flags["ll"]), mean(lt_vals, flags["lt"])
    return {
        Metric.DET_L.value: det_l,
        Metric.DET_T.value: det_t,
        Metric.TOP_LL.value: top_ll,
        Metric.TOP_LT.value: top_lt,
        Metric.OLS.value: ols(det_l, det_t, top_ll, top_lt, float32=not (flags["ll"] or flags["lt"])),
    }


_DTYPES = {0: np.float16, 1: np.float32, 2: np.float64}

"""Greedy matching of predictions to ground truth at one threshold, one frame."""

from __future__ import annotations

import dataclasses
from typing import List, Sequence, Tuple

import numpy as np

__all__ = ["ElementMatches", "FrameMatches", "greedy_match", "greedy_match_thresholds", "greedy_match_frames"]


@dataclasses.dataclass(frozen=True, eq=False)
class ElementMatches:
    """The traffic-element matching of one frame (the same in every task).

    Attributes
    ----------
    te_order : numpy.ndarray of int64, shape (Q,)
        Visiting order of the predicted elements (descending confidence).
    te_tp : numpy.ndarray of bool, shape (Q,)
        Matches at the traffic threshold without attribute filter.
    te_match : numpy.ndarray of int64, shape (Q,)
    te_tp_attr : numpy.ndarray of bool, shape (Q,)
        Matches when only GT elements of the prediction's own attribute count.
    te_overflow : int
        Predicted float16 boxes whose area overflows (they match nothing).
    """

    te_order: np.ndarray
    te_tp: np.ndarray
    te_match: np.ndarray
    te_tp_attr: np.ndarray
    te_overflow: int


@dataclasses.dataclass(frozen=True, eq=False)
class FrameMatches(ElementMatches):
    """The matching of one frame at every threshold, with the orders it used: the traffic elements'
    (:class:`ElementMatches`) and the lanes'.

    Attributes
    ----------
    lane_order : numpy.ndarray of int64, shape (P,)
        Visiting order of the predicted lanes (descending confidence).
    lane_tp : numpy.ndarray of bool, shape (n_thresholds, P)
    lane_match : numpy.ndarray of int64, shape (n_thresholds, P)
        Matched GT lane where ``lane_tp``.
    """

    lane_order: np.ndarray
    lane_tp: np.ndarray
    lane_match: np.ndarray

    @classmethod
    def joining(cls, elements: ElementMatches, lane_order: np.ndarray, lane_tp: np.ndarray,
                lane_match: np.ndarray) -> "FrameMatches":
        """The matching of a frame from its elements' matching and its lanes'."""
        fields = {f.name: getattr(elements, f.name) for f in dataclasses.fields(ElementMatches)}
        return cls(lane_order=lane_order, lane_tp=lane_tp, lane_match=lane_match, **fields)


def greedy_match(dist: np.ndarray, order: np.ndarray, threshold: float) -> Tuple[np.ndarray, np.ndarray]:
    """Match predictions to their nearest GT in confidence order.

    Each prediction ``p`` may only take its nearest GT ``argmin_g dist[g, p]``
    (first index on ties; a NaN column matches nothing). Visiting predictions
    in ``order``, ``p`` is a true positive when its distance is strictly below
    ``threshold`` and that GT is not yet taken. Vectorised: among the
    predictions that pass the threshold, the first in ``order`` of each
    nearest-GT group wins.

    Parameters
    ----------
    dist : numpy.ndarray, shape (G, P)
    order : numpy.ndarray of int, shape (P,)
        Visiting order (descending confidence, in the chosen tie order).
    threshold : float

    Returns
    -------
    tp : numpy.ndarray of bool, shape (P,)
    match : numpy.ndarray of int64, shape (P,)
        The matched GT index where ``tp``; meaningless elsewhere.
    """
    tp, match = greedy_match_frames([dist], [order], [threshold])[0]
    return tp[0], match[0]


def greedy_match_thresholds(
    dist: np.ndarray, order: np.ndarray, thresholds: Sequence[float]
) -> Tuple[np.ndarray, np.ndarray]:
    """:func:`greedy_match` at several thresholds, sharing the nearest-GT search.

    Returns
    -------
    tp : numpy.ndarray of bool, shape (len(thresholds), P)
    match : numpy.ndarray of int64, shape (len(thresholds), P)
    """
    return greedy_match_frames([dist], [order], thresholds)[0]


def greedy_match_frames(
    dists: Sequence[np.ndarray], orders: Sequence[np.ndarray], thresholds: Sequence[float]
) -> List[Tuple[np.ndarray, np.ndarray]]:
    """:func:`greedy_match_thresholds` of many frames, their matchings run together.

    Frames never compete for a GT item, so the predictions of all frames are
    visited in one pass a threshold: each frame's in its own order, each
    taking only a GT item of its own frame.

    Parameters
    ----------
    dists : sequence of numpy.ndarray, shape (G_f, P_f) each
    orders : sequence of numpy.ndarray of int, shape (P_f,) each
    thresholds : sequence of float

    Returns
    -------
    list of (tp, match), shapes (len(thresholds), P_f) each
    """
    if not len(dists):
        return []
    T = len(thresholds)
    sizes = [d.shape[1] for d in dists]
    best_of, dmin_of, group_of, order_of = [], [], [], []
    g_base = p_base = 0
    for d, o, P in zip(dists, orders, sizes):
        G = d.shape[0]
        if G and P:
            best = d.argmin(axis=0)
            dmin = d.min(axis=0)
        else:  # nothing to take: no prediction passes
            best, dmin = np.zeros(P, dtype=np.int64), np.full(P, np.inf)
        best_of.append(best)
        dmin_of.append(dmin)
        group_of.append(best + g_base)
        order_of.append(np.asarray(o, dtype=np.int64) + p_base)
        g_base += G
        p_base += P
    tp = np.zeros((T, p_base), dtype=bool)
    match = np.zeros((T, p_base), dtype=np.int64)
    if p_base:
        best, dmin = np.concatenate(best_of), np.concatenate(dmin_of)
        group, order = np.concatenate(group_of), np.concatenate(order_of)
        for k, t in enumerate(thresholds):
            with np.errstate(invalid="ignore"):
                ok = dmin < t
            _winners(group, order, ok, tp[k], match[k], best)
    bounds = np.cumsum(sizes, dtype=np.int64)[:-1]
    return [(a.copy(), b.copy()) for a, b in zip(np.split(tp, bounds, axis=1), np.split(match, bounds, axis=1))]


def _winners(group: np.ndarray, order: np.ndarray, ok: np.ndarray, tp: np.ndarray, match: np.ndarray,
             best: np.ndarray) -> None:
    """Mark, in place, the first passing prediction (in ``order``) of each nearest-GT group; it matches ``best``."""
    cand = order[ok[order]]
    if cand.size:
        by_gt = np.argsort(group[cand], kind="stable")
        b = group[cand][by_gt]
        winners = cand[by_gt[np.concatenate(([True], b[1:] != b[:-1]))]]
        tp[winners] = True
        match[winners] = best[winners]

"""Greedy matching of predictions to ground truth at one threshold, one frame."""

from __future__ import annotations

import dataclasses
from typing import Sequence, Tuple

import numpy as np

__all__ = ["ElementMatches", "FrameMatches", "greedy_match", "greedy_match_thresholds"]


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
    G, P = dist.shape
    tp = np.zeros(P, dtype=bool)
    match = np.zeros(P, dtype=np.int64)
    if G == 0 or P == 0:
        return tp, match
    best = dist.argmin(axis=0)
    with np.errstate(invalid="ignore"):
        ok = dist.min(axis=0) < threshold
    _winners(best, order, ok, tp, match)
    return tp, match


def greedy_match_thresholds(
    dist: np.ndarray, order: np.ndarray, thresholds: Sequence[float]
) -> Tuple[np.ndarray, np.ndarray]:
    """:func:`greedy_match` at several thresholds, sharing the nearest-GT search.

    Returns
    -------
    tp : numpy.ndarray of bool, shape (len(thresholds), P)
    match : numpy.ndarray of int64, shape (len(thresholds), P)
    """
    G, P = dist.shape
    tp = np.zeros((len(thresholds), P), dtype=bool)
    match = np.zeros((len(thresholds), P), dtype=np.int64)
    if G == 0 or P == 0:
        return tp, match
    best = dist.argmin(axis=0)
    dmin = dist.min(axis=0)
    for k, t in enumerate(thresholds):
        with np.errstate(invalid="ignore"):
            ok = dmin < t
        _winners(best, order, ok, tp[k], match[k])
    return tp, match


def _winners(best: np.ndarray, order: np.ndarray, ok: np.ndarray, tp: np.ndarray, match: np.ndarray) -> None:
    """Mark, in place, the first passing prediction (in ``order``) of each nearest-GT group."""
    cand = order[ok[order]]
    if cand.size:
        by_gt = np.argsort(best[cand], kind="stable")
        b = best[cand][by_gt]
        winners = cand[by_gt[np.concatenate(([True], b[1:] != b[:-1]))]]
        tp[winners] = True
        match[winners] = best[winners]

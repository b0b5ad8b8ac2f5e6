"""Greedy matching of predictions to ground truth at one threshold, one frame."""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np

__all__ = ["greedy_match", "greedy_match_thresholds"]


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

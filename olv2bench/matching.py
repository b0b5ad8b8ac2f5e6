"""Greedy matching of predictions to ground truth at one threshold, one frame."""

from __future__ import annotations

from typing import Tuple

import numpy as np

__all__ = ["greedy_match"]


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
    cand = order[ok[order]]  # passing predictions, in visiting order
    if cand.size:
        _, first = np.unique(best[cand], return_index=True)
        winners = cand[first]
        tp[winners] = True
        match[winners] = best[winners]
    return tp, match

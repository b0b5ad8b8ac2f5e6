"""OLS, the OpenLane-V2 Score: the one formula every caller uses.

``OLS = (DET_l + DET_t + sqrt(TOP_ll) + sqrt(TOP_lt)) / 4`` (``docs/metrics.md``),
summed left to right in float64 — the order of numpy's ``mean`` over the four
values, so a scalar and an array of resamples give the same bits.
"""

from __future__ import annotations

from typing import Any, TypeVar, Union, overload

import numpy as np

__all__ = ["ols", "olus"]

_A = TypeVar("_A", bound=np.ndarray)


@overload
def ols(det_l: float, det_t: float, top_ll: float, top_lt: float, float32: bool = False) -> float: ...


@overload
def ols(det_l: _A, det_t: _A, top_ll: _A, top_lt: _A, float32: bool = False) -> _A: ...


def ols(det_l: Any, det_t: Any, top_ll: Any, top_lt: Any, float32: bool = False) -> Any:
    """The OpenLane-V2 Score from its four parts.

    Parameters
    ----------
    det_l, det_t, top_ll, top_lt : float or numpy.ndarray of float64, shape (B,)
        The four metrics (scalars, or one value per bootstrap resample).
    float32 : bool
        Scalars only: compute in float32, as the kit does when all four terms
        are float32 scalars (both TOP terms made of its float32 constant
        per-vertex APs, or empty; see :attr:`~olv2bench.metrics.top.TopScores.float32`).

    Returns
    -------
    float or numpy.ndarray of float64, shape (B,)
        A Python float when every part is a scalar.
    """
    if float32:
        four = np.asarray([det_l, det_t, top_ll, top_lt], dtype=np.float32)
        four[2:] = np.sqrt(four[2:])
        return float(four.mean())  # numpy's float32 mean of the four, as the kit's
    def f64(x: Any) -> np.ndarray:  # np.float64(x) would turn a one-element array into a scalar on numpy 1.x
        return np.asarray(x, dtype=np.float64)

    value: Union[float, np.ndarray] = (f64(det_l) + f64(det_t) + np.sqrt(f64(top_ll)) + np.sqrt(f64(top_lt))) / 4.0
    if np.ndim(value) == 0:
        return float(value)
    return value


def olus(det_l: Any, det_a: Any, det_t: Any, top_ll: Any, top_lt: Any) -> Any:
    """The OpenLane-V2 UniScore (lane-segment task): the one formula every caller uses.

    ``OLUS = mean(DET_l, DET_a, DET_t, sqrt(TOP_ll), sqrt(TOP_lt))``. For
    numpy scalars, in the kit's precision: the square roots are taken in each
    term's own precision and the mean in the widest of them, as numpy does
    for the kit's list of numpy scalars.

    Parameters
    ----------
    det_l, det_a, det_t : numpy.float32, or numpy.ndarray of float64, shape (B,)
    top_ll, top_lt : numpy.float32 or numpy.float64 (float64 where any
        per-vertex AP came from the ranking formula), or numpy.ndarray of
        float64, shape (B,) (one value per bootstrap resample)

    Returns
    -------
    float or numpy.ndarray of float64, shape (B,)
        A Python float when every part is a scalar.
    """
    if np.ndim(det_l) or np.ndim(top_ll):
        return (np.asarray(det_l, np.float64) + det_a + det_t + np.sqrt(top_ll) + np.sqrt(top_lt)) / 5
    values = [np.asarray(v) for v in (det_l, det_a, det_t, np.sqrt(top_ll), np.sqrt(top_lt))]
    dtype = np.result_type(*[v.dtype for v in values])
    return float(np.asarray(values, dtype=dtype).mean())

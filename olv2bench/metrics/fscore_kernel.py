"""The F-score's per-frame arithmetic as one loop kernel: plain Python, or compiled by numba from the same source.

:mod:`olv2bench.metrics.fscore` computes a frame's resampled lanes, its cost lower bounds and its exact pair
values with numpy calls over whole arrays. The functions here compute the same values element by element, in
the same floating-point operations and order (segment slopes in the lane's own float type, numpy's pairwise sum
of the 100 distances, the kit's integer cost), with loops, indexing and scalar arithmetic only. Plain Python
runs them on numpy arrays (slowly: they are the reference the tests hold both ways of running against); where
numba is installed (``olv2bench[fast]``) the same source is compiled (``error_model="numpy"``: a division by
zero gives inf or NaN as numpy's does; no fast-math, so no operation is fused or reordered). The tests check the
plain run, the compiled run and the numpy code against each other bit for bit.

The resampling kernel takes only frames whose kept lanes are float32 or float64 with finite points (numba has
no float16 arithmetic, and the insertion sort below is the stable sort only without NaN); every other frame is
resampled by numpy.
"""

from __future__ import annotations

import warnings
from typing import Any, Optional

import numpy as np

from .compiled import compiler

__all__ = ["compiled_kernels", "PLAIN"]

_STEPS = 100
_DIST = 1.5
_MARGIN = 1e-6
_SHRINK = 1.0 - _MARGIN
_TWO63 = 2.0**63
_INT64_MIN = -(2**63)


def _key(p64: Any, p32: Any, single: bool, i: int) -> float:
    """The x of point ``i`` in its lane's float type, as a float64 (exact)."""
    if single:
        return np.float64(p32[i, 0])
    return p64[i, 0]


def _resample(p64: Any, p32: Any, rank: Any, offsets: Any, grid: Any, idx: Any, y: Any, z: Any, vis: Any) -> None:
    """Lanes resampled on the grid, as ``fscore.resample_lanes`` does it (ranks 1 and 2 only, finite points).

    ``p64`` holds the points as float64, ``p32`` the same as float32; lane ``l`` is rows
    ``offsets[l]:offsets[l + 1]``; ``idx`` is scratch of at least the longest lane's size. Writes ``y``, ``z``
    (float64) and ``vis`` (bool), each (L, 100).
    """
    for lane in range(len(offsets) - 1):
        s = offsets[lane]
        n = offsets[lane + 1] - s
        single = rank[lane] == 1
        # A stable sort of the points by x (insertion: equal keys keep their order).
        for i in range(n):
            idx[i] = s + i
        for i in range(1, n):
            v = idx[i]
            kv = _key(p64, p32, single, v)
            j = i
            while j > 0 and _key(p64, p32, single, idx[j - 1]) > kv:
                idx[j] = idx[j - 1]
                j -= 1
            idx[j] = v
        lo = _key(p64, p32, single, idx[0])
        hi = _key(p64, p32, single, idx[n - 1])
        below = 0
        last = -1
        sy = sz = x0 = y0 = z0 = 0.0
        for k in range(_STEPS):
            step = grid[k]
            while below < n and _key(p64, p32, single, idx[below]) < step:
                below += 1
            seg = min(max(below, 1), n - 1) - 1
            if seg != last:  # the segment's slopes, once
                last = seg
                a = idx[seg]
                b = idx[seg + 1]
                sy, sz, x0, y0, z0 = _slopes(p64, p32, single, a, b)
            off = step - x0
            y[lane, k] = sy * off + y0
            z[lane, k] = sz * off + z0
            vis[lane, k] = step >= lo and step <= hi


def _slopes(p64: Any, p32: Any, single: bool, a: int, b: int) -> Any:
    """The y and z slopes of the segment from point a to point b in the lane's float type, and a's x, y, z, all
    as float64."""
    if single:
        dx32 = p32[b, 0] - p32[a, 0]
        return (np.float64((p32[b, 1] - p32[a, 1]) / dx32), np.float64((p32[b, 2] - p32[a, 2]) / dx32),
                np.float64(p32[a, 0]), np.float64(p32[a, 1]), np.float64(p32[a, 2]))
    dx = p64[b, 0] - p64[a, 0]
    return (p64[b, 1] - p64[a, 1]) / dx, (p64[b, 2] - p64[a, 2]) / dx, p64[a, 0], p64[a, 1], p64[a, 2]


def _int_cost(total: float) -> int:
    """The kit's integer cost of a summed distance: C int64 truncation (NaN, inf, overflow: INT64_MIN), as int32."""
    if total > 0.0 and total < 1.0:
        c = 1
    elif total == total and abs(total) < _TWO63:
        c = int(total)
    else:
        c = _INT64_MIN
    c = c & 0xFFFFFFFF
    if c >= 0x80000000:
        c -= 0x100000000
    return c


def _pair(gy: Any, gz: Any, gvis: Any, py: Any, pz: Any, pvis: Any, i: int, j: int, d: Any) -> Any:
    """(cost, matched) of GT lane i and prediction j; ``d`` is scratch of 100 float64."""
    matched = 0
    for t in range(_STEPS):  # without branches (selects), so that the compiled loop runs on vectors
        dy = gy[i, t] - py[j, t]
        dz = gz[i, t] - pz[j, t]
        dist = np.sqrt(dy * dy + dz * dz)
        g = gvis[i, t]
        p = pvis[j, t]
        both = g & p
        d[t] = dist if both else (_DIST if g != p else 0.0)
        matched += both & (dist < _DIST)
    # numpy's pairwise sum of a contiguous run of 100: eight running sums, combined pairwise, then the last four.
    a0, a1, a2, a3, a4, a5, a6, a7 = d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7]
    for t in range(8, 96, 8):
        a0 += d[t]
        a1 += d[t + 1]
        a2 += d[t + 2]
        a3 += d[t + 3]
        a4 += d[t + 4]
        a5 += d[t + 5]
        a6 += d[t + 6]
        a7 += d[t + 7]
    total = ((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7))
    for t in range(96, _STEPS):
        total += d[t]
    return _int_cost(total), matched


def _fill(gy: Any, gz: Any, gvis: Any, py: Any, pz: Any, pvis: Any, ii: Any, jj: Any, cost: Any, matched: Any,
          known: Any) -> None:
    """The exact cost and matched count of the pairs ``(ii[k], jj[k])``, into ``cost`` and ``matched``."""
    d = np.empty(_STEPS)
    for k in range(len(ii)):
        i = ii[k]
        j = jj[k]
        c, m = _pair(gy, gz, gvis, py, pz, pvis, i, j, d)
        cost[i, j] = c
        matched[i, j] = m
        known[i, j] = True


def _matrices(gy: Any, gz: Any, gvis: Any, py: Any, pz: Any, pvis: Any, cost: Any, matched: Any) -> None:
    """Every pair's exact cost and matched count, into (G, P) ``cost`` and ``matched``."""
    d = np.empty(_STEPS)
    for i in range(gy.shape[0]):
        for j in range(py.shape[0]):
            c, m = _pair(gy, gz, gvis, py, pz, pvis, i, j, d)
            cost[i, j] = c
            matched[i, j] = m


def _prefix(y: Any, z: Any, vis: Any, out: Any, first: Any, end: Any, limit: float) -> bool:
    """Running sums along the grid of the visible y, z and |y| + |z| (``out``: (3, L, 101), numpy's cumsum
    order) and each lane's visible run ``[first, end)`` (``first`` 0 for a lane with none); whether every
    visible value is at most ``limit`` in size (NaN is not)."""
    tame = True
    for lane in range(y.shape[0]):
        out[0, lane, 0] = 0.0
        out[1, lane, 0] = 0.0
        out[2, lane, 0] = 0.0
        count = 0
        start = -1
        for t in range(_STEPS):
            if vis[lane, t]:
                vy = y[lane, t]
                vz = z[lane, t]
                tame = tame and abs(vy) <= limit and abs(vz) <= limit
                count += 1
                if start < 0:
                    start = t
            else:
                vy = 0.0
                vz = 0.0
            mag = abs(vy) + abs(vz)
            if t == 0:
                out[0, lane, 1] = vy
                out[1, lane, 1] = vz
                out[2, lane, 1] = mag
            else:
                out[0, lane, t + 1] = out[0, lane, t] + vy
                out[1, lane, t + 1] = out[1, lane, t] + vz
                out[2, lane, t + 1] = out[2, lane, t] + mag
        first[lane] = max(start, 0)
        end[lane] = max(start, 0) + count
    return tame


def _bounds(gy: Any, gz: Any, gvis: Any, py: Any, pz: Any, pvis: Any, limit: float, bound: Any, both: Any) -> bool:
    """``fscore.cost_lower_bounds`` into ``bound`` (G, P) and the points both lanes see into ``both``, if every
    visible value is at most ``limit`` in size (True; else False, and nothing written)."""
    G = gy.shape[0]
    P = py.shape[0]
    gs = np.empty((3, G, _STEPS + 1))
    ps = np.empty((3, P, _STEPS + 1))
    ga = np.empty(G, np.int64)
    gb = np.empty(G, np.int64)
    pa = np.empty(P, np.int64)
    pb = np.empty(P, np.int64)
    if not _prefix(gy, gz, gvis, gs, ga, gb, limit) or not _prefix(py, pz, pvis, ps, pa, pb, limit):
        return False
    for i in range(G):
        for j in range(P):
            lo = max(ga[i], pa[j])
            hi = max(min(gb[i], pb[j]), lo)
            only_one = (gb[i] - ga[i]) + (pb[j] - pa[j]) - 2 * (hi - lo)
            d0 = (gs[0, i, hi] - gs[0, i, lo]) - (ps[0, j, hi] - ps[0, j, lo])
            d1 = (gs[1, i, hi] - gs[1, i, lo]) - (ps[1, j, hi] - ps[1, j, lo])
            mag = (1.0 + (gs[2, i, hi] - gs[2, i, lo])) + (ps[2, j, hi] - ps[2, j, lo])
            dist = np.sqrt(d0 * d0 + d1 * d1) - _MARGIN * mag
            bound[i, j] = max(dist, 0.0) * _SHRINK + _DIST * only_one
            both[i, j] = hi - lo
    return True


class Kernels:
    """The kernel's entry points, run as they are (plain Python) or compiled."""

    def __init__(self, resample: Any, fill: Any, matrices: Any, bounds: Any, compiled: bool) -> None:
        self.resample = resample
        self.fill = fill
        self.matrices = matrices
        self.bounds = bounds
        self.compiled = compiled


#: The kernel as plain Python (for the tests; numpy's code is the plain path in use).
PLAIN = Kernels(_resample, _fill, _matrices, _bounds, False)

_compiled: Any = None  # None: not tried yet; False: unavailable; else the compiled Kernels


def _sample() -> Any:
    """A small frame for the compiled kernel's check: rising, falling and tied x, a zero-length segment, float32
    and float64 lanes, lanes that share some grid points and lanes that share none."""
    p64 = np.array([[-60.0, 1.0, 0.5], [-10.25, 1.5, 0.25], [3.0, -2.0, 0.0], [55.5, 0.125, 1.0],
                    [20.0, 1.0, 0.0], [20.0, 3.0, 1.0], [-30.3, 0.7, 0.2], [-40.0, 0.9, 0.1],
                    [-45.0, 1.1, 0.4], [-20.0, 1.3, 0.3], [-20.0, 1.2, 0.3], [10.7, 0.3, 0.1],
                    [40.0, 5.0, 2.0], [48.5, 5.5, 2.5]])
    offsets = np.array([0, 4, 8, 12, 14])
    rank = np.array([2, 1, 1, 2])
    return p64, p64.astype(np.float32), rank, offsets


def _run(k: Kernels, grid: Any) -> Any:
    p64, p32, rank, offsets = _sample()
    n = len(offsets) - 1
    y, z, vis = np.empty((n, _STEPS)), np.empty((n, _STEPS)), np.empty((n, _STEPS), dtype=bool)
    k.resample(p64, p32, rank, offsets, grid, np.empty(8, np.int64), y, z, vis)
    g, p = slice(0, 2), slice(1, 4)
    args = (y[g].copy(), z[g].copy(), vis[g].copy(), y[p].copy(), z[p].copy(), vis[p].copy())
    bound, both = np.empty((2, 3)), np.empty((2, 3), np.int64)
    tame = np.array([k.bounds(*args, 1e6, bound, both)])
    cost, matched = np.empty((2, 3), np.int64), np.empty((2, 3), np.int64)
    k.matrices(*args, cost, matched)
    cost2, matched2, known = np.zeros((2, 3), np.int64), np.zeros((2, 3), np.int64), np.zeros((2, 3), dtype=bool)
    k.fill(*args, np.array([1, 0]), np.array([2, 1]), cost2, matched2, known)
    return [a.view(np.uint8) if a.dtype.kind == "f" else a for a in (y, z, vis, tame, bound, both, cost, matched,
                                                                       cost2, matched2, known)]


def compiled_kernels() -> Optional[Kernels]:
    """The kernel compiled by numba (cached on disk), or None without numba, where it cannot compile, or where
    its results on a small frame differ from the plain run's in any bit."""
    global _compiled
    if _compiled is None:
        _compiled = False
        try:
            from ..constants import FSCORE_GRID_X

            jit = compiler((_key, _slopes, _int_cost, _pair, _prefix), cache=True, nogil=True, error_model="numpy")
            if jit is not None:
                kernels = Kernels(jit(_resample), jit(_fill), jit(_matrices), jit(_bounds), True)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    with np.errstate(all="ignore"):
                        want = _run(PLAIN, FSCORE_GRID_X)
                    got = _run(kernels, FSCORE_GRID_X)
                if len(got) == len(want) and all(np.array_equal(a, b) for a, b in zip(got, want)):
                    _compiled = kernels
        except Exception:  # noqa: BLE001 - any failure of an optional accelerator means numpy's code
            _compiled = False
    return _compiled or None

"""Sorting in "kit order": the tie order of numpy 1.2x ``argsort``.

The official kit ranks predictions with ``numpy.argsort(-x)`` under a pinned
numpy (< 1.24), whose default kind is an introsort that is not stable. Where
values tie, the order of tied entries moves matches and AP, so this module
reproduces that order exactly, whatever numpy is installed.

Three implementations live here:

* :func:`reference_argsort` is a literal, slow, obviously correct transcription
  of the introsort (it is the oracle in the tests);
* :func:`segmented_argsort` runs the same introsort on many independent arrays
  at once, one partition level at a time, vectorised with numpy;
* :func:`argsort` picks the cheapest exact route (no ties: any sort; pinned
  numpy: numpy's own; otherwise the vectorised introsort).
"""

from __future__ import annotations

from typing import List, Sequence, Tuple

import numpy as np

from ..constants import KIT_INSERTION_SORT_MAX, TieOrder

__all__ = ["TieOrder", "argsort", "segmented_argsort", "reference_argsort", "count_tied"]

#: numpy stops partitioning a range of at most this many entries + 1.
_SMALL = KIT_INSERTION_SORT_MAX - 1


def _numpy_is_kit() -> bool:
    major, minor = (int(x) for x in np.__version__.split(".")[:2])
    return major == 1 and minor < 24


_NUMPY_IS_KIT = _numpy_is_kit()


def _less(a: float, b: float) -> bool:
    return a < b or (b != b and a == a)


def reference_argsort(values: Sequence[float]) -> np.ndarray:
    """Kit-order argsort, transcribed loop by loop (slow; the test oracle).

    Parameters
    ----------
    values : sequence of float, shape (n,)

    Returns
    -------
    numpy.ndarray of int64, shape (n,)
        The permutation numpy 1.2x ``argsort(values)`` returns.
    """
    v = [float(x) for x in values]
    n = len(v)
    t = list(range(n))
    if n < 2:
        return np.asarray(t, dtype=np.int64)
    depth = 2 * (n.bit_length() - 1)
    stack: List[Tuple[int, int, int]] = []
    pl, pr = 0, n - 1
    while True:
        if depth < 0:
            _reference_heapsort(v, t, pl, pr)
        else:
            while pr - pl > _SMALL:
                pm = pl + (pr - pl) // 2
                if _less(v[t[pm]], v[t[pl]]):
                    t[pm], t[pl] = t[pl], t[pm]
                if _less(v[t[pr]], v[t[pm]]):
                    t[pr], t[pm] = t[pm], t[pr]
                if _less(v[t[pm]], v[t[pl]]):
                    t[pm], t[pl] = t[pl], t[pm]
                p = v[t[pm]]
                i, j = pl, pr - 1
                t[pm], t[j] = t[j], t[pm]
                while True:
                    i += 1
                    while _less(v[t[i]], p):
                        i += 1
                    j -= 1
                    while _less(p, v[t[j]]):
                        j -= 1
                    if i >= j:
                        break
                    t[i], t[j] = t[j], t[i]
                t[i], t[pr - 1] = t[pr - 1], t[i]
                depth -= 1
                if i - pl < pr - i:
                    stack.append((i + 1, pr, depth))
                    pr = i - 1
                else:
                    stack.append((pl, i - 1, depth))
                    pl = i + 1
            for pi in range(pl + 1, pr + 1):
                vi = t[pi]
                pj = pi
                while pj > pl and _less(v[vi], v[t[pj - 1]]):
                    t[pj] = t[pj - 1]
                    pj -= 1
                t[pj] = vi
        if not stack:
            break
        pl, pr, depth = stack.pop()
    return np.asarray(t, dtype=np.int64)


def _reference_heapsort(v: Sequence[float], t: List[int], pl: int, pr: int) -> None:
    """Heapsort ``t[pl..pr]`` in place, numpy's 1-based sift-down."""
    a = [0] + t[pl : pr + 1]
    m = pr - pl + 1

    def sift(tmp: int, i: int, size: int) -> None:
        j = 2 * i
        while j <= size:
            if j < size and _less(v[a[j]], v[a[j + 1]]):
                j += 1
            if _less(v[tmp], v[a[j]]):
                a[i] = a[j]
                i = j
                j += j
            else:
                break
        a[i] = tmp

    for start in range(m // 2, 0, -1):
        sift(a[start], start, m)
    while m > 1:
        tmp = a[m]
        a[m] = a[1]
        m -= 1
        sift(tmp, 1, m)
    t[pl : pr + 1] = a[1:]


def _dense_keys(values: np.ndarray) -> np.ndarray:
    """Float keys whose ``<`` matches numpy's NaN-last ``less``."""
    keys = np.asarray(values, dtype=np.float64)
    nan = np.isnan(keys)
    if not nan.any():
        return keys
    # Every NaN ties with every other NaN and sorts after everything else.
    ranks = np.unique(keys[~nan], return_inverse=True)[1].reshape(-1)
    out = np.empty(len(keys), dtype=np.float64)
    out[~nan] = ranks
    out[nan] = len(ranks) + 1
    return out


def _duplicated(keys: np.ndarray, seg_of: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Whether each entry's key occurs twice or more in its own segment, and the stable order by segment and key."""
    order = np.lexsort((keys, seg_of))
    ks, ss = keys[order], seg_of[order]
    same = (ks[1:] == ks[:-1]) & (ss[1:] == ss[:-1])
    dup_sorted = np.zeros(len(keys), dtype=bool)
    dup_sorted[1:] |= same
    dup_sorted[:-1] |= same
    out = np.empty(len(keys), dtype=bool)
    out[order] = dup_sorted
    return out, order


def segmented_argsort(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Kit-order argsort of many arrays at once.

    Parameters
    ----------
    values : numpy.ndarray, shape (n,)
        The concatenated arrays.
    offsets : numpy.ndarray of int, shape (s + 1,)
        Segment ``k`` is ``values[offsets[k]:offsets[k + 1]]``.

    Returns
    -------
    numpy.ndarray of int64, shape (n,)
        For each segment, the *global* indices of its entries in kit order,
        at the segment's own positions.
    """
    keys = _dense_keys(values)
    n = len(keys)
    offsets = np.asarray(offsets, dtype=np.int64)
    t = np.arange(n, dtype=np.int64)
    if n < 2:
        return t
    sizes = np.diff(offsets)
    seg_of = np.repeat(np.arange(len(sizes)), sizes)
    dup, by_key = _duplicated(keys, seg_of)
    if not dup.any():
        return by_key  # no ties: every sort gives the one sorted order of each segment
    k = keys.copy()  # k[pos] == keys[t[pos]] throughout

    lo = offsets[:-1][sizes >= 2].copy()
    hi = offsets[1:][sizes >= 2] - 1
    sz0 = hi - lo + 1
    depth = np.array([2 * (int(s).bit_length() - 1) for s in sz0], dtype=np.int64)
    check = np.ones(len(lo), dtype=bool)

    final_lo: List[np.ndarray] = []
    final_hi: List[np.ndarray] = []

    while len(lo):
        size = hi - lo + 1
        heap = check & (depth < 0)
        for a, b in zip(lo[heap], hi[heap]):
            _heapsort_inplace(k, t, int(a), int(b))
        small = ~heap & (size <= _SMALL + 1)
        rest = ~heap & ~small
        if rest.any():
            dpos = np.concatenate(([0], np.cumsum(dup[t])))
            tie_free = rest & (dpos[hi + 1] - dpos[lo] == 0)
            rest &= ~tie_free
        else:
            tie_free = rest
        done = heap | small | tie_free
        final_lo.append(lo[done])
        final_hi.append(hi[done])
        lo, hi, depth, check = _partition_level(k, t, lo[rest], hi[rest], depth[rest])

    # Every range marked final is sorted by a stable sort of its current
    # arrangement: insertion sort is stable, a tie-free range has one sorted
    # order, and a heapsorted range is already sorted (so stays as it is).
    flo = np.concatenate(final_lo) if final_lo else np.zeros(0, np.int64)
    fhi = np.concatenate(final_hi) if final_hi else np.zeros(0, np.int64)
    if len(flo):
        fsz = fhi - flo + 1
        rid = np.repeat(np.arange(len(flo)), fsz)
        pos = np.repeat(flo - np.concatenate(([0], np.cumsum(fsz)[:-1])), fsz) + np.arange(fsz.sum())
        order = np.lexsort((k[pos], rid))
        t[pos] = t[pos[order]]
    return t


def _heapsort_inplace(k: np.ndarray, t: np.ndarray, pl: int, pr: int) -> None:
    vals = k[pl : pr + 1].tolist()
    local = list(range(pr - pl + 1))
    _reference_heapsort(vals, local, 0, pr - pl)
    idx = np.asarray(local, dtype=np.int64) + pl
    t[pl : pr + 1] = t[idx]
    k[pl : pr + 1] = k[idx]


def _swap(k: np.ndarray, t: np.ndarray, a: np.ndarray, b: np.ndarray) -> None:
    ta, ka = t[a], k[a]
    t[a], k[a] = t[b], k[b]
    t[b], k[b] = ta, ka


def _cond_swap(k: np.ndarray, t: np.ndarray, a: np.ndarray, b: np.ndarray) -> None:
    """Swap ``a`` and ``b`` where ``less(k[b], k[a])``."""
    m = k[b] < k[a]
    _swap(k, t, a[m], b[m])


def _partition_level(k, t, lo, hi, depth):
    """One Hoare partition of every range ``[lo, hi]`` (all larger than ``KIT_INSERTION_SORT_MAX``)."""
    empty = np.zeros(0, np.int64)
    if len(lo) == 0:
        return empty, empty, empty, np.zeros(0, bool)
    pm = lo + (hi - lo) // 2
    _cond_swap(k, t, lo, pm)
    _cond_swap(k, t, pm, hi)
    _cond_swap(k, t, lo, pm)
    piv = k[pm].copy()
    _swap(k, t, pm, hi - 1)

    size = hi - lo + 1
    nseg = len(lo)
    seg = np.repeat(np.arange(nseg), size)
    base = np.concatenate(([0], np.cumsum(size)[:-1]))
    pos = np.repeat(lo - base, size) + np.arange(size.sum())
    kk, pp = k[pos], piv[seg]
    lmask = (pos > lo[seg]) & (pos < hi[seg]) & ~(kk < pp)
    rmask = (pos < hi[seg] - 1) & ~(pp < kk)
    lpos, lseg = pos[lmask], seg[lmask]
    rpos, rseg = pos[rmask], seg[rmask]  # increasing; the scan takes them from the right
    nl = np.bincount(lseg, minlength=nseg)
    nr = np.bincount(rseg, minlength=nseg)
    lstart = np.concatenate(([0], np.cumsum(nl)[:-1]))
    rstart = np.concatenate(([0], np.cumsum(nr)[:-1]))
    npair = np.minimum(nl, nr)
    qseg = np.repeat(np.arange(nseg), npair)
    qk = np.arange(npair.sum()) - np.repeat(np.concatenate(([0], np.cumsum(npair)[:-1])), npair)
    qa = lpos[lstart[qseg] + qk]
    qb = rpos[rstart[qseg] + nr[qseg] - 1 - qk]
    swap = qa < qb
    nswap = np.bincount(qseg[swap], minlength=nseg)
    _swap(k, t, qa[swap], qb[swap])
    # Where the left scan stops after the last swap.
    first_l = lpos[lstart]
    has_next = nswap < nl
    next_l = lpos[np.minimum(lstart + nswap, len(lpos) - 1)]
    last_r = rpos[np.minimum(rstart + nr - nswap, len(rpos) - 1)]
    i = np.where(nswap == 0, first_l, np.where(has_next & (next_l < last_r), next_l, last_r))
    _swap(k, t, i, hi - 1)

    depth = depth - 1
    left_smaller = (i - lo) < (hi - i)
    nlo = np.concatenate((lo, i + 1))
    nhi = np.concatenate((i - 1, hi))
    ndepth = np.concatenate((depth, depth))
    # The smaller side goes on in the loop (no depth test); the other is pushed.
    ncheck = np.concatenate((~left_smaller, left_smaller))
    keep = nhi > nlo
    return nlo[keep], nhi[keep], ndepth[keep], ncheck[keep]


def argsort(values, tie_order: TieOrder = TieOrder.KIT) -> np.ndarray:
    """Ascending argsort of ``values`` in the chosen tie order.

    Parameters
    ----------
    values : array_like, shape (n,)
    tie_order : TieOrder

    Returns
    -------
    numpy.ndarray of int64, shape (n,)
    """
    keys = np.asarray(values, dtype=np.float64)
    if TieOrder(tie_order) is TieOrder.STABLE or len(keys) <= _SMALL + 1:
        return np.argsort(keys, kind="stable").astype(np.int64, copy=False)
    if _NUMPY_IS_KIT:
        return np.argsort(keys).astype(np.int64, copy=False)
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    if not (ks[1:] == ks[:-1]).any() and not np.isnan(ks).any():
        return order.astype(np.int64, copy=False)
    return segmented_argsort(keys, np.array([0, len(keys)]))


def count_tied(values) -> int:
    """Number of entries whose value equals at least one other entry's."""
    v = np.asarray(values, dtype=np.float64)
    return int(_duplicated(v, np.zeros(len(v), dtype=np.int64))[0].sum())

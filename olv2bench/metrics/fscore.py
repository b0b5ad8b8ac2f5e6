"""The kit's "F-Score for 3D Lane", computed per frame and summed.

What the official kit (v1.0.0 to v2.1.0, the same code) does, restated:

* Lanes are resampled on the fixed grid ``x = -50, -49, ..., 49`` m (ego x
  forward): ``y`` and ``z`` by linear interpolation in x, extrapolated beyond
  the lane's ends, after a stable sort of the points by x, with the segment
  arithmetic in the lane's own float type (as SciPy's ``interp1d`` does it).
  A grid point is *visible* where ``min x <= step <= max x``.
* A lane is kept if its first point has ``x < 49``, its last point has
  ``x > -50``, it has 2+ points and 2+ visible grid points. Every predicted
  lane counts: there is no confidence cut.
* For a GT lane g and a prediction p, per grid point: distance
  ``sqrt(dy^2 + dz^2)`` where both are visible, 0 where neither is, 1.5 where
  only one is. ``matched(g, p)`` counts the points visible in both with a
  distance below 1.5 m. The cost is the (numpy pairwise) sum of the 100
  distances truncated to an integer (1 when strictly between 0 and 1), as a
  C ``int64`` and then wrapped to ``int32``.
* The min-cost assignment of ``min(G, P)`` pairs is found. A matched pair
  with cost below 150 recalls g when ``matched / visible(g) >= 0.75`` and
  is precise when ``matched / visible(p) >= 0.75``.
* Over all frames: ``R = recalled / GT``, ``P = precise / predicted``,
  ``F = 2 R P / (R + P)`` (0 where a denominator is 0).

Equal-cost optima: the kit's min-cost-flow solver picks one optimum in its own
way, and different optima can recall a different number of lanes. Each frame
is therefore solved exactly (SciPy's ``linear_sum_assignment``) together with
the lowest and highest counts over all optima; where these differ, the frame's
counts come from :mod:`olv2bench.metrics.kitflow`, which follows the kit
solver's own steps. SciPy is an optional dependency (``olv2bench[fscore]``):
without it no F-score is given.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from ..constants import FSCORE_DISTANCE_M, FSCORE_GRID_X, FSCORE_RATIO
from ..frames.fields import RANK_DTYPE
from ..frames.frame import Frame
from . import fscore_kernel

__all__ = ["FScoreCounts", "frame_fscore", "frames_counts", "f_score", "scipy_available", "resample_lanes", "pair_matrices"]

_NUM_STEPS = len(FSCORE_GRID_X)
#: A matched pair counts only below this cost (the kit's 1.5 m times 100 points).
_MAX_COST = FSCORE_DISTANCE_M * _NUM_STEPS
_INT64_MIN = np.iinfo(np.int64).min
#: Largest number of (GT, prediction, grid point) distances held at once (at least one GT lane's). Small blocks keep
#: the temporaries in the caches and in the allocator's heap (glibc maps blocks of 128 KB and more afresh, page
#: faults and all, unless bigger ones were freed before): in fresh processes 2**14 measured 0.52-0.55 s on perf-100
#: and 0.72 s on 150 validation frames, 2**16 0.74-0.80 s and 0.76-0.81 s, 2**18 0.59-0.65 s and 1.07-1.12 s.
_BLOCK = 1 << 14


def _load_lsap() -> Optional[Callable[..., Tuple[np.ndarray, np.ndarray]]]:
    """SciPy's ``linear_sum_assignment`` from its own extension module, without importing ``scipy.optimize``.

    Importing ``scipy.optimize`` takes about 0.4 s (all its solvers); in recent SciPy (1.10 and 1.17 checked) its
    ``linear_sum_assignment`` is the function of the compiled module ``scipy/optimize/_lsap``, which needs only
    numpy, and loading that file alone takes a millisecond. Where the file is laid out otherwise (older SciPy, 1.8 for one:
    a Python ``_lsap.py`` around ``_lsap_module``) or anything fails, None: the caller imports
    ``scipy.optimize``.
    """
    import importlib.machinery
    import importlib.util
    import os

    try:
        import scipy

        folder = os.path.join(os.path.dirname(scipy.__file__), "optimize")
        if os.path.exists(os.path.join(folder, "_lsap.py")):
            return None
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = os.path.join(folder, "_lsap" + suffix)
            if os.path.isfile(path):
                spec = importlib.util.spec_from_file_location("scipy.optimize._lsap", path)
                if spec is None or spec.loader is None:
                    return None
                module = importlib.util.module_from_spec(spec)
                spec.loader.exec_module(module)
                solve = getattr(module, "linear_sum_assignment", None)
                if callable(solve) and [a.tolist() for a in solve(np.array([[1.0, 0.0], [0.0, 1.0]]))] == [[0, 1], [1, 0]]:
                    return solve
                return None
    except Exception:  # noqa: BLE001 - any surprise in another package's layout: the ordinary import
        return None
    return None


_lsa: Optional[Callable[..., Tuple[np.ndarray, np.ndarray]]] = None


def _linear_sum_assignment() -> Optional[Callable[..., Tuple[np.ndarray, np.ndarray]]]:
    """SciPy's ``linear_sum_assignment`` (None without SciPy), found once: ``scipy.optimize``'s where it is
    already imported, else its compiled module's alone (:func:`_load_lsap`), else by importing it."""
    global _lsa
    if _lsa is None:
        imported = getattr(sys.modules.get("scipy.optimize"), "linear_sum_assignment", None)
        _lsa = imported if callable(imported) else _load_lsap()
        if _lsa is None:
            try:
                from scipy.optimize import linear_sum_assignment
            except ImportError:
                return None
            _lsa = linear_sum_assignment
    return _lsa


def scipy_available() -> bool:
    """Whether SciPy (needed for the F-score) can be imported."""
    return _linear_sum_assignment() is not None


@dataclasses.dataclass(frozen=True)
class FScoreCounts:
    """What frames contribute to the F-score (a sum over frames is again one).

    Attributes
    ----------
    recalled : int
        GT lanes in a counted match covering 75 % of their visible points.
    precise : int
        Predicted lanes in a counted match covering 75 % of theirs.
    gt : int
        GT lanes kept (in the grid's range, 2+ visible points).
    predicted : int
        Predicted lanes kept.
    tied_frames : int
        Frames whose equal-cost optima give different counts (their counts
        follow the kit solver's own choice).
    """

    recalled: int = 0
    precise: int = 0
    gt: int = 0
    predicted: int = 0
    tied_frames: int = 0

    def __add__(self, other: "FScoreCounts") -> "FScoreCounts":
        # Field by field (``dataclasses.astuple`` deep-copies: a tenth of a millisecond a frame when summing).
        return FScoreCounts(self.recalled + other.recalled, self.precise + other.precise, self.gt + other.gt,
                            self.predicted + other.predicted, self.tied_frames + other.tied_frames)


def f_score(counts: FScoreCounts) -> float:
    """The kit's F-score from summed counts, in its float64 operation order."""
    recall = counts.recalled / counts.gt if counts.gt else 0.0
    precision = counts.precise / counts.predicted if counts.predicted else 0.0
    if recall + precision == 0.0:
        return 0.0
    return 2 * recall * precision / (recall + precision)


def _count_below(x: np.ndarray, owner: np.ndarray, n_lanes: int) -> np.ndarray:
    """``below[l, k]``: how many of lane ``l``'s x are below grid step ``k`` (steps are whole metres).

    ``x < s`` for a whole ``s`` exactly when ``s >= floor(x) + 1``, so each point is counted from one step on
    (NaN never, -inf from the first, +inf never): a histogram and a running sum, not a comparison per step.
    """
    first = np.floor(x.astype(np.float64)) + (1.0 - FSCORE_GRID_X[0])
    first = np.where(np.isnan(first), _NUM_STEPS, np.clip(first, 0, _NUM_STEPS)).astype(np.int64)
    hist = np.bincount(owner * (_NUM_STEPS + 1) + first, minlength=n_lanes * (_NUM_STEPS + 1))
    return np.cumsum(hist.reshape(n_lanes, _NUM_STEPS + 1)[:, :_NUM_STEPS], axis=1)


def _sorted_order(x: np.ndarray, sizes: np.ndarray, sub_off: np.ndarray) -> Optional[np.ndarray]:
    """The order of a stable sort by x within each lane (interp1d sorts with mergesort); None: as they are.

    Lanes whose x rise (ties included) stay; lanes whose x strictly fall are reversed (the stable sort of
    distinct keys); a frame with any other lane (ties in a falling lane, NaN, both ways) takes the stable sort.
    """
    rise = x[1:] >= x[:-1]
    fall = x[1:] < x[:-1]
    rise[sub_off[1:-1] - 1] = True  # from one lane's last point to the next lane's first
    fall[sub_off[1:-1] - 1] = True
    lane_rise = np.logical_and.reduceat(rise, sub_off[:-1])
    if lane_rise.all():
        return None
    lane_fall = np.logical_and.reduceat(fall, sub_off[:-1])
    if not (lane_rise | lane_fall).all():
        return np.lexsort((x, np.repeat(np.arange(len(sizes)), sizes)))
    pos = np.arange(len(x))
    return np.where(np.repeat(lane_fall, sizes), np.repeat(sub_off[:-1] + sub_off[1:] - 1, sizes) - pos, pos)


def _segments(xs: np.ndarray, owner: np.ndarray, sub_off: np.ndarray) -> np.ndarray:
    """``lo[l, k]``: the index in ``xs`` of the first point of lane ``l``'s segment that grid step ``k`` uses.

    That is ``clip(below, 1, size - 1) - 1`` past the lane's start, ``below`` as :func:`_count_below` counts
    it. The lanes' x are sorted, so a point's first counting step rises along its lane: counting each lane's
    first point from step 0 and its last never gives the clipped count directly.
    """
    n_lanes = len(sub_off) - 1
    first = np.floor(xs.astype(np.float64)) + (1.0 - FSCORE_GRID_X[0])
    first = np.where(np.isnan(first), _NUM_STEPS, np.clip(first, 0, _NUM_STEPS)).astype(np.int64)
    first[sub_off[:-1]] = 0
    first[sub_off[1:] - 1] = _NUM_STEPS
    hist = np.bincount(owner * (_NUM_STEPS + 1) + first, minlength=n_lanes * (_NUM_STEPS + 1))
    lo = np.cumsum(hist.reshape(n_lanes, _NUM_STEPS + 1)[:, :_NUM_STEPS], axis=1)
    lo += (sub_off[:-1] - 1)[:, None]
    return lo


def resample_lanes(xyz: np.ndarray, offsets: np.ndarray, ranks: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lanes resampled on the F-score grid, as the kit's interpolation does it.

    Parameters
    ----------
    xyz : numpy.ndarray of float, shape (N, 3)
        The points of all lanes, concatenated.
    offsets : numpy.ndarray of int, shape (L + 1,)
        Lane ``i`` is ``xyz[offsets[i]:offsets[i + 1]]``; every lane has 2+ points.
    ranks : numpy.ndarray of int, shape (L,)
        Float type of each lane (0 float16, 1 float32, 2 float64): the
        segment slopes are computed in it.

    Returns
    -------
    y, z : numpy.ndarray of float64, shape (L, 100)
    visible : numpy.ndarray of bool, shape (L, 100)
    """
    n_lanes = len(offsets) - 1
    y = np.empty((n_lanes, _NUM_STEPS))
    z = np.empty((n_lanes, _NUM_STEPS))
    visible = np.empty((n_lanes, _NUM_STEPS), dtype=bool)
    if n_lanes == 0:
        return y, z, visible
    counts = np.diff(offsets)
    for rank in np.unique(ranks).tolist():
        lanes = np.flatnonzero(ranks == rank)
        starts, sizes = offsets[lanes], counts[lanes]
        local = np.repeat(np.cumsum(sizes) - sizes, sizes)
        rows = np.repeat(starts, sizes) + np.arange(int(sizes.sum())) - local
        pts = xyz[rows].astype(RANK_DTYPE[rank])
        owner = np.repeat(np.arange(len(lanes)), sizes)
        sub_off = np.concatenate(([0], np.cumsum(sizes)))
        x = pts[:, 0]
        xs, ys, zs = x, pts[:, 1], pts[:, 2]
        order = _sorted_order(x, sizes, sub_off)
        if order is not None:
            xs, ys, zs = x[order], ys[order], zs[order]
        # lo[l, k]: lane l's segment (its first point) for grid step k: searchsorted(left) of the step in the lane,
        # less 1, clipped to the lane's segments.
        lo = _segments(xs, owner, sub_off)
        whole = len(lanes) == n_lanes
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # Each segment's slopes once, in the lane's float type (the same operations on the same values as
            # per grid step); the rest is float64, where numpy would convert them (exactly) anyway.
            dx = xs[1:] - xs[:-1]
            off = FSCORE_GRID_X[None, :] - xs.astype(np.float64)[lo]
            for out, v in ((y, ys), (z, zs)):
                slope = ((v[1:] - v[:-1]) / dx).astype(np.float64)
                part = np.multiply(slope[lo], off, out=out if whole else None)
                part += v.astype(np.float64)[lo]
                if not whole:
                    out[lanes] = part
        xmin = np.minimum.reduceat(x, sub_off[:-1])
        xmax = np.maximum.reduceat(x, sub_off[:-1])
        visible[lanes] = (FSCORE_GRID_X[None, :] >= xmin[:, None]) & (FSCORE_GRID_X[None, :] <= xmax[:, None])
    return y, z, visible


def _kept(frame: Frame) -> np.ndarray:
    """Lanes the kit keeps before resampling: 2+ points, ends inside the grid's range."""
    o = frame.lanes.offsets
    if frame.num_lanes == 0:
        return np.zeros(0, dtype=bool)
    first_x = frame.lanes.xyz[o[:-1], 0]
    last_x = frame.lanes.xyz[o[1:] - 1, 0]
    return (np.diff(o) > 1) & (first_x < FSCORE_GRID_X[-1]) & (last_x > FSCORE_GRID_X[0])


def _grid_lanes(*frames: Frame, kernels: Optional[fscore_kernel.Kernels] = None
                ) -> List[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Each frame's resampled kept lanes with 2+ visible grid points: y, z, visible (each (K, 100)).

    The frames' lanes are resampled in one call (each lane's values do not depend on the others), by the compiled
    kernel where ``kernels`` is given and it takes the lanes (float32 or float64, finite), else by numpy.
    """
    xyz, subs, ranks, owners = [], [], [], []
    for f, frame in enumerate(frames):
        keep = np.flatnonzero(_kept(frame))
        o = frame.lanes.offsets
        starts, ends = o[keep], o[keep + 1]
        sizes = ends - starts
        sub = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
        rows = np.repeat(starts - sub[:-1], sizes) + np.arange(int(sub[-1]))
        xyz.append(frame.lanes.xyz[rows])
        subs.append(sizes)
        ranks.append(frame.lanes.rank[keep])
        owners.append(np.full(len(keep), f))
    sizes = np.concatenate(subs).astype(np.int64)
    offsets = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
    points, rank = np.concatenate(xyz), np.concatenate(ranks)
    done = kernels is not None and _kernel_resample(kernels, points, offsets, rank)
    y, z, vis = done if done else resample_lanes(points, offsets, rank)
    ok = vis.sum(axis=1) > 1
    y, z, vis = y[ok], z[ok], vis[ok]
    ends = np.cumsum(np.bincount(np.concatenate(owners)[ok], minlength=len(frames))).tolist()
    return [(y[a:b], z[a:b], vis[a:b]) for a, b in zip([0] + ends[:-1], ends)]


def _kernel_resample(kernels: fscore_kernel.Kernels, xyz: np.ndarray, offsets: np.ndarray, ranks: np.ndarray
                     ) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """:func:`resample_lanes` by the kernel, or None where it does not take the lanes (float16, not finite)."""
    n_lanes = len(offsets) - 1
    if n_lanes == 0 or int(ranks.min()) < 1:
        return None
    p64 = np.ascontiguousarray(xyz, dtype=np.float64)
    with np.errstate(over="ignore"):
        p32 = p64.astype(np.float32)
    if not np.isfinite(p32).all():  # also every float64 point finite
        return None
    y = np.empty((n_lanes, _NUM_STEPS))
    z = np.empty((n_lanes, _NUM_STEPS))
    visible = np.empty((n_lanes, _NUM_STEPS), dtype=bool)
    scratch = np.empty(int(np.diff(offsets).max()), dtype=np.int64)
    kernels.resample(p64, p32, np.ascontiguousarray(ranks, dtype=np.int64), offsets, FSCORE_GRID_X, scratch,
                     y, z, visible)
    return y, z, visible


def _pairwise_sum_100(d: np.ndarray) -> np.ndarray:
    """``numpy.sum`` of 100 values along the first axis of ``d`` (shape ``(100, ...)``), in numpy's pairwise
    order for a contiguous run of 100 (eight running sums, combined pairwise, then the last four), whatever the
    numpy. The grid axis comes first so that every step adds whole contiguous planes."""
    acc = d[0:8].copy()
    for i in range(8, 96, 8):
        acc += d[i : i + 8]
    out = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]))
    for i in range(96, 100):
        out += d[i]
    return out


def _int_cost(total: np.ndarray) -> np.ndarray:
    """The kit's integer cost: truncation as a C int64 (NaN, inf and overflow give INT64_MIN), wrapped to int32."""
    finite = np.isfinite(total) & (np.abs(total) < 2.0**63)
    c = np.full(total.shape, _INT64_MIN, dtype=np.int64)
    c[finite] = np.trunc(total[finite]).astype(np.int64)
    c[(total > 0) & (total < 1)] = 1
    return c.astype(np.int32).astype(np.int64)


def _pair_values(
    gy: np.ndarray, gz: np.ndarray, gvis: np.ndarray, py: np.ndarray, pz: np.ndarray, pvis: np.ndarray
) -> Tuple[np.ndarray, np.ndarray]:
    """Integer costs and matched counts of aligned pairs, the grid axis first: shape ``(100, ...)``.

    The arrays broadcast against each other; every value is computed element by element in the same
    operations whatever the shapes, so a pair gets the same numbers alone or in a matrix.
    """
    both = gvis & pvis
    with np.errstate(over="ignore", invalid="ignore"):
        dist = np.sqrt(np.square(gy - py) + np.square(gz - pz))
        matched = (both & (dist < FSCORE_DISTANCE_M)).sum(axis=0)
    # All 100 points in order, for the pairwise sum: the distance where both lanes are visible, 1.5 m where
    # one is, 0 where neither is (sums of multiples of 1.5 are exact in any order).
    full = np.where(both, dist, (gvis ^ pvis) * FSCORE_DISTANCE_M)
    return _int_cost(_pairwise_sum_100(full)), matched.astype(np.int64)


def _grid_first(*arrays: np.ndarray) -> List[np.ndarray]:
    """Each (L, 100) array as a contiguous (100, L) one."""
    return [np.ascontiguousarray(a.T) for a in arrays]


def pair_matrices(
    gy: np.ndarray, gz: np.ndarray, gvis: np.ndarray, py: np.ndarray, pz: np.ndarray, pvis: np.ndarray
) -> Tuple[np.ndarray, np.ndarray]:
    """Integer costs and matched-point counts of every (GT, prediction) pair.

    Parameters
    ----------
    gy, gz, gvis : numpy.ndarray, shape (G, 100)
    py, pz, pvis : numpy.ndarray, shape (P, 100)
        Resampled lanes; each lane's visible points form one run (as
        :func:`resample_lanes` gives them).

    Returns
    -------
    cost : numpy.ndarray of int64, shape (G, P)
        The kit's costs (int32 values).
    matched : numpy.ndarray of int64, shape (G, P)
        Points visible in both lanes that are closer than 1.5 m.
    """
    G, P = len(gy), len(py)
    cost = np.empty((G, P), dtype=np.int64)
    matched = np.empty((G, P), dtype=np.int64)
    rows = max(1, _BLOCK // max(1, P * _NUM_STEPS))  # GT lanes a block: bounds the (100, rows, P) arrays
    gy, gz, gvis, py, pz, pvis = _grid_first(gy, gz, gvis, py, pz, pvis)
    for s in range(0, G, rows):
        g = slice(s, s + rows)
        cost[g], matched[g] = _pair_values(gy[:, g, None], gz[:, g, None], gvis[:, g, None],
                                           py[:, None, :], pz[:, None, :], pvis[:, None, :])
    return cost, matched


def _assign(cost: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    solve = _linear_sum_assignment()
    if solve is None:
        raise ImportError("the F-score needs SciPy")
    return solve(cost)


def _count(rows: np.ndarray, cols: np.ndarray, good_r: np.ndarray, good_p: np.ndarray) -> Tuple[int, int]:
    return int(good_r[rows, cols].sum()), int(good_p[rows, cols].sum())


def _full(
    gy: np.ndarray, gz: np.ndarray, gvis: np.ndarray, py: np.ndarray, pz: np.ndarray, pvis: np.ndarray,
    kernels: Optional[fscore_kernel.Kernels] = None,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The full cost matrix and the pairs that recall and that are precise (if matched), by the compiled kernel
    where ``kernels`` is given (the same numbers)."""
    if kernels is None:
        cost, matched = pair_matrices(gy, gz, gvis, py, pz, pvis)
    else:
        cost = np.empty((len(gy), len(py)), dtype=np.int64)
        matched = np.empty((len(gy), len(py)), dtype=np.int64)
        kernels.matrices(gy, gz, gvis, py, pz, pvis, cost, matched)
    counted = cost < _MAX_COST
    good_r = counted & (matched / gvis.sum(axis=1).astype(np.float64)[:, None] >= FSCORE_RATIO)
    good_p = counted & (matched / pvis.sum(axis=1).astype(np.float64)[None, :] >= FSCORE_RATIO)
    return cost, good_r, good_p


def _counts_kit(
    gy: np.ndarray, gz: np.ndarray, gvis: np.ndarray, py: np.ndarray, pz: np.ndarray, pvis: np.ndarray,
    kernels: Optional[fscore_kernel.Kernels] = None,
) -> Tuple[int, int]:
    """(recalled, precise) of the kit solver's assignment (for frames known to be tied)."""
    from .kitflow import kit_assignment

    cost, good_r, good_p = _full(gy, gz, gvis, py, pz, pvis, kernels)
    return _count(*kit_assignment(cost), good_r, good_p)


def _counts_exact(
    gy: np.ndarray, gz: np.ndarray, gvis: np.ndarray, py: np.ndarray, pz: np.ndarray, pvis: np.ndarray
) -> Tuple[int, int, bool]:
    """(recalled, precise, tied) from the full matrices: the plain, always-applicable way."""
    G, P = len(gy), len(py)
    cost, good_r, good_p = _full(gy, gz, gvis, py, pz, pvis)
    base = cost.astype(np.float64)
    rows, cols = _assign(base)
    recalled, precise = _count(rows, cols, good_r, good_p)
    tied = False
    # Lexicographic objectives: least cost first, then fewest/most good pairs.
    weight = float(2 * (min(G, P) + 1))
    for good, which in ((good_r, 0), (good_p, 1)):
        lo = _count(*_assign(base * weight + good), good_r, good_p)[which]
        hi = _count(*_assign(base * weight - good), good_r, good_p)[which]
        tied = tied or lo != hi
    if tied:
        from .kitflow import kit_assignment

        recalled, precise = _count(*kit_assignment(cost), good_r, good_p)
    return recalled, precise, tied


#: The pruned path runs only where every visible resampled value is at most this in size: the costs then stay
#: far below 2**31 (no int32 wrap), and the float error of the lower bounds far below their margin.
_TAME = 1e6
#: More than any tame pair's cost (100 distances of at most 2 sqrt(2) 1e6 m, plus 150).
_TAME_COST = 3e8
#: Relative margin of the cost lower bounds (the float error they guard against is about 1e-13 of the sums).
_LB_MARGIN = 1e-6
#: Assignment rounds of the pruned path before it gives way to the full matrices.
_ROUNDS = 20
#: Frames with more pairs take the full matrices (which hold fewer (G, P) arrays at once).
_PRUNE_PAIRS = 1 << 19
#: The pairs of least bound each GT lane gets exactly from the start.
_NEAR = 3


def _runs(vis: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """First and one-past-last visible grid index of each lane (its visible points are one run)."""
    first = vis.argmax(axis=1)
    return first, first + vis.sum(axis=1)


def _prefix(y: np.ndarray, z: np.ndarray, vis: np.ndarray) -> np.ndarray:
    """Prefix sums along the grid of the visible y, z and |y| + |z|, flattened: shape (3, L * 101)."""
    vy, vz = np.where(vis, y, 0.0), np.where(vis, z, 0.0)
    out = np.zeros((3, len(y), _NUM_STEPS + 1))
    np.cumsum(vy, axis=1, out=out[0, :, 1:])
    np.cumsum(vz, axis=1, out=out[1, :, 1:])
    np.cumsum(np.abs(vy) + np.abs(vz), axis=1, out=out[2, :, 1:])
    return out.reshape(3, -1)


def cost_lower_bounds(
    gy: np.ndarray, gz: np.ndarray, gvis: np.ndarray, py: np.ndarray, pz: np.ndarray, pvis: np.ndarray
) -> np.ndarray:
    """A lower bound of every pair's summed distance (before truncation), from O(G P) sums.

    Over the points both lanes see, ``sum_t sqrt(dy_t^2 + dz_t^2) >= sqrt((sum_t dy_t)^2 + (sum_t dz_t)^2)``
    (the triangle inequality), and the sums come from per-lane prefix sums; the points only one lane sees add
    exactly 1.5 m each. A margin of :data:`_LB_MARGIN` times the summed magnitudes covers every rounding. Only
    meaningful where every visible value is finite and at most :data:`_TAME` in size.

    Returns
    -------
    numpy.ndarray of float64, shape (G, P)
    """
    ga, gb = _runs(gvis)
    pa, pb = _runs(pvis)
    lo = np.maximum(ga[:, None], pa[None, :])
    hi = np.maximum(np.minimum(gb[:, None], pb[None, :]), lo)  # an empty overlap sums nothing
    only_one = (gb - ga)[:, None] + (pb - pa)[None, :] - 2 * (hi - lo)
    g_row = (np.arange(len(gy)) * (_NUM_STEPS + 1))[:, None]
    p_row = (np.arange(len(py)) * (_NUM_STEPS + 1))[None, :]
    gs, ps = _prefix(gy, gz, gvis), _prefix(py, pz, pvis)
    g_sum = gs[:, g_row + hi] - gs[:, g_row + lo]
    p_sum = ps[:, p_row + hi] - ps[:, p_row + lo]
    d = g_sum - p_sum
    dist = np.sqrt(np.square(d[0]) + np.square(d[1])) - _LB_MARGIN * (1.0 + g_sum[2] + p_sum[2])
    return np.maximum(dist, 0.0) * (1.0 - _LB_MARGIN) + FSCORE_DISTANCE_M * only_one


def _tame(y: np.ndarray, z: np.ndarray, vis: np.ndarray) -> bool:
    return bool(np.all(np.abs(np.where(vis, y, 0.0)) <= _TAME) and np.all(np.abs(np.where(vis, z, 0.0)) <= _TAME))


def _counts_pruned(
    gy: np.ndarray, gz: np.ndarray, gvis: np.ndarray, py: np.ndarray, pz: np.ndarray, pvis: np.ndarray,
    kernels: Optional[fscore_kernel.Kernels] = None,
) -> Optional[Tuple[int, int, bool]]:
    """(recalled, precise, tied) computing only the pairs that can matter, or None for a frame it cannot settle.

    Pairs whose cost lower bound (:func:`cost_lower_bounds`) is at least 151, or whose lanes share fewer
    than 75% of either lane's points, can never count; they enter the assignments at their bound (exact for
    lanes that share no point), and where an assignment uses one known only by its bound, its exact cost is
    computed and the assignment solved again. An optimum of these costs that uses only exact pairs is a true optimum, and every
    true optimum is an optimum of these costs; so lexicographic solves (least cost, then fewest or most good
    pairs), once made of exact pairs, give the true fewest and most counts. Two solves do it where the
    weights stay exact in float64: least cost, then fewest (most) recalled, then fewest (most) precise; when
    the recalled counts agree, every optimum recalls as many, and the precise counts are then the fewest and
    most over all optima. Where the two differ the frame has a real tie (``tied`` True, the counts then are
    not the kit's: its solver's choice decides). None: a frame that is not tame, has more than
    :data:`_PRUNE_PAIRS` pairs, or needs more than :data:`_ROUNDS` corrections (the full matrices settle it).
    With ``kernels`` the bounds and pair values come from the compiled kernel (the same numbers).
    """
    G, P = len(gy), len(py)
    if G * P > _PRUNE_PAIRS:
        return None
    if kernels is None:
        if not (_tame(gy, gz, gvis) and _tame(py, pz, pvis)):
            return None
    else:
        bound = np.empty((G, P))
        both = np.empty((G, P), dtype=np.int64)
        if not kernels.bounds(gy, gz, gvis, py, pz, pvis, _TAME, bound, both):
            return None
    m = min(G, P)
    # Lexicographic weights: good-pair totals are at most m, so (m + 1) separates recalled from precise and
    # (m + 2) (m + 1) separates a unit of cost from both; exact while every objective stays below 2**52.
    tiers = _TAME_COST * (m + 2) * (m + 1) * (m + 1) < 2.0**52
    if not tiers and _TAME_COST * 2 * (m + 1) * (m + 1) >= 2.0**52:
        return None
    if kernels is None:
        bound = cost_lower_bounds(gy, gz, gvis, py, pz, pvis)  # finite: the lanes are tame
        ga, gb = _runs(gvis)
        pa, pb = _runs(pvis)
        both = np.maximum(np.minimum(gb[:, None], pb[None, :]) - np.maximum(ga[:, None], pa[None, :]), 0)
    # A pair counts only below cost 150 and with 75% of a lane's points matched, so of them seen by both.
    can_count = ~(bound >= _MAX_COST + 1) & ((both / gvis.sum(axis=1).astype(np.float64)[:, None] >= FSCORE_RATIO)
                                             | (both / pvis.sum(axis=1).astype(np.float64)[None, :] >= FSCORE_RATIO))
    # Lanes that share no grid point: 1.5 m for each point either sees, exactly the bound (the kit's sum of
    # multiples of 1.5 is exact, and at least 4 points are seen), nothing matched.
    known = both == 0
    cost = np.floor(bound).astype(np.int64)
    matched = np.zeros((G, P), dtype=np.int64)
    budget = [_ROUNDS]

    grid = _grid_first(gy, gz, gvis, py, pz, pvis) if kernels is None else []

    def fill(ii: np.ndarray, jj: np.ndarray) -> None:
        if kernels is not None:
            kernels.fill(gy, gz, gvis, py, pz, pvis, ii, jj, cost, matched, known)
            return
        step = max(1, _BLOCK // _NUM_STEPS)
        for s in range(0, len(ii), step):
            i, j = ii[s : s + step], jj[s : s + step]
            cost[i, j], matched[i, j] = _pair_values(*(a[:, i] for a in grid[:3]), *(a[:, j] for a in grid[3:]))
        known[ii, jj] = True

    def solve(weight: int, tilt: np.ndarray) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """An optimum made of exact pairs of ``weight`` times the costs plus ``tilt``, computing the pairs it
        needs (None: over budget)."""
        while True:
            rows, cols = _assign(cost.astype(np.float64) * weight + tilt)
            new = ~known[rows, cols]
            if not new.any():
                return rows, cols
            if budget[0] == 0:
                return None
            budget[0] -= 1
            ii, jj = rows[new], cols[new]
            fill(ii, jj)
            # The same GT lanes' other pairs that might now be cheaper than the ones just computed.
            sub, cc = np.nonzero(~known[ii] & (bound[ii] <= cost[ii, jj][:, None]))
            fill(ii[sub], cc)

    # Each GT lane's few pairs of least bound: the assignments often use them.
    near = np.zeros((G, P), dtype=bool)
    k = min(_NEAR, P)
    near[np.arange(G)[:, None], np.argpartition(np.where(known, np.inf, bound), k - 1, axis=1)[:, :k]] = True
    fill(*np.nonzero(can_count | near & ~known))
    # Pairs filled later cannot count (a bound of 151 or more, or too few points seen by both): these are final.
    counted = cost < _MAX_COST
    good_r = counted & (matched / gvis.sum(axis=1).astype(np.float64)[:, None] >= FSCORE_RATIO)
    good_p = counted & (matched / pvis.sum(axis=1).astype(np.float64)[None, :] >= FSCORE_RATIO)
    if tiers:
        tilt = good_r * float(m + 1) + good_p
        ends = [solve((m + 2) * (m + 1), sign * tilt) for sign in (1.0, -1.0)]
        if ends[0] is None or ends[1] is None:
            return None
        fewest, most = _count(*ends[0], good_r, good_p), _count(*ends[1], good_r, good_p)
        return fewest[0], fewest[1], fewest != most
    first = solve(1, np.zeros((G, P)))
    if first is None:
        return None
    counts = _count(*first, good_r, good_p)
    tied = False
    for good, which in ((good_r, 0), (good_p, 1)):
        for sign in (1.0, -1.0):
            extreme = solve(2 * (m + 1), sign * good)
            if extreme is None:
                return None
            tied = tied or _count(*extreme, good_r, good_p)[which] != counts[which]
    return counts[0], counts[1], tied


#: (GT x predicted lanes) pairs a process scores with numpy before it loads the compiled kernel: about 1 s of
#: numpy's work on validation-scale frames, what importing numba and loading the kernels from its cache cost.
_PLAIN_WORK = 1_000_000
_plain_work = 0


def _kernels(pairs: int) -> Optional[fscore_kernel.Kernels]:
    """The compiled kernel for a frame of ``pairs`` pairs: None (numpy) for the process's first
    :data:`_PLAIN_WORK` pairs, without numba, or once the kernel failed its check."""
    global _plain_work
    if _plain_work < _PLAIN_WORK:
        _plain_work += pairs
        return None
    return fscore_kernel.compiled_kernels()


def prepare(pairs: int) -> None:
    """Load the compiled kernels (this one and the tie solver's, where numba is installed) now if the process is
    about to score at least :data:`_PLAIN_WORK` pairs (GT x predicted lanes) of frames, instead of after its first
    :data:`_PLAIN_WORK` pairs in numpy: for a process that forks F-score workers, which then inherit them."""
    global _plain_work
    if pairs < _PLAIN_WORK or _plain_work >= _PLAIN_WORK or fscore_kernel.compiled_kernels() is None:
        return
    _plain_work = _PLAIN_WORK
    from . import kitflow

    kitflow.warm()


def frame_fscore(gt: Frame, pred: Frame) -> FScoreCounts:
    """The F-score counts of one frame (needs SciPy; see :func:`scipy_available`).

    Parameters
    ----------
    gt, pred : Frame
        Ground truth and predictions of the same token.
    """
    return frames_counts([(gt, pred)])[0]


def _grid_counts(gy: np.ndarray, gz: np.ndarray, gvis: np.ndarray, py: np.ndarray, pz: np.ndarray,
                 pvis: np.ndarray, kernels: Optional[fscore_kernel.Kernels] = None) -> FScoreCounts:
    G, P = len(gy), len(py)
    if G == 0 or P == 0:
        return FScoreCounts(gt=G, predicted=P)
    pruned = _counts_pruned(gy, gz, gvis, py, pz, pvis, kernels)
    if pruned is None:
        recalled, precise, tied = _counts_exact(gy, gz, gvis, py, pz, pvis)
    elif pruned[2]:
        (recalled, precise), tied = _counts_kit(gy, gz, gvis, py, pz, pvis, kernels), True
    else:
        recalled, precise, tied = pruned
    return FScoreCounts(recalled=recalled, precise=precise, gt=G, predicted=P, tied_frames=int(tied))


def frames_counts(pairs: Sequence[Tuple[Frame, Frame]]) -> List[FScoreCounts]:
    """The F-score counts of each ``(gt, pred)`` pair (needs SciPy).

    Each frame's GT and predicted lanes are resampled in one call; resampling many frames at once measured
    slower (larger arrays than the caches hold), so frames go one by one.
    """
    out = []
    for gt, pred in pairs:
        kernels = _kernels(gt.num_lanes * pred.num_lanes)
        g, p = _grid_lanes(gt, pred, kernels=kernels)
        out.append(_grid_counts(*g, *p, kernels))
    return out


def frames_fscore(pairs: Sequence[Tuple[Frame, Frame]]) -> Optional[FScoreCounts]:
    """Summed counts of many frames, or None without SciPy."""
    if not scipy_available():
        return None
    total = FScoreCounts()
    for counts in frames_counts(pairs):
        total = total + counts
    return total

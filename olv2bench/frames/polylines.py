"""Many polylines in one array: the lanes of both frame kinds, and the areas.

:class:`Polylines` is the one representation of a frame's lines: a
centerline frame's lanes (``Frame.lanes``), a lane segment's centerline and
lanelines and the areas (``LaneSegmentFrame.centerline``, ``left``,
``right``, ``area``). Every point is in one ``(N, 3)`` array, with the
offsets of each line and the precision each line was given in.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from .fields import DTYPE_RANK, RANK_DTYPE

__all__ = ["Polylines"]


@dataclasses.dataclass(frozen=True, eq=False)
class Polylines:
    """Many polylines, concatenated.

    Attributes
    ----------
    xyz : numpy.ndarray of float, shape (N, 3)
        Every point (metres, ego frame), in the widest dtype given (upcasts are exact).
    offsets : numpy.ndarray of int64, shape (K + 1,)
        Line ``i`` is ``xyz[offsets[i]:offsets[i + 1]]``.
    rank : numpy.ndarray of int8, shape (K,)
        Precision each line was given in: 0 float16, 1 float32, 2 float64.
    """

    xyz: np.ndarray
    offsets: np.ndarray
    rank: np.ndarray

    @property
    def count(self) -> int:
        return len(self.rank)

    @property
    def lengths(self) -> np.ndarray:
        """Points of each line, shape (K,)."""
        return np.diff(self.offsets)

    @property
    def closed(self) -> np.ndarray:
        """Lines whose last point equals the first in every coordinate, shape (K,)."""
        if self.count == 0:
            return np.zeros(0, dtype=bool)
        return np.all(self.xyz[self.offsets[:-1]] == self.xyz[self.offsets[1:] - 1], axis=1)

    def line(self, i: int) -> np.ndarray:
        """Line ``i`` in the dtype it was given in."""
        return self.xyz[self.offsets[i] : self.offsets[i + 1]].astype(RANK_DTYPE[int(self.rank[i])])

    def subset(self, idx: np.ndarray) -> "Polylines":
        """The lines ``idx`` (int array, shape (k,)), in that order."""
        idx = np.asarray(idx, dtype=np.int64)
        lengths = np.diff(self.offsets)[idx]
        offsets = np.zeros(len(idx) + 1, dtype=np.int64)
        offsets[1:] = np.cumsum(lengths)
        # Point rows of the kept lines: each line's start, shifted to its new place.
        rows = np.repeat(self.offsets[idx] - offsets[:-1], lengths) + np.arange(offsets[-1])
        return Polylines(self.xyz[rows], offsets, self.rank[idx])

    @staticmethod
    def empty() -> "Polylines":
        return Polylines(np.zeros((0, 3)), np.zeros(1, np.int64), np.zeros(0, np.int8))

    @staticmethod
    def build(lines: Sequence[np.ndarray]) -> "Polylines":
        """Concatenate validated ``(n, 3)`` arrays (see :func:`olv2bench.frames.fields.valid_lane_points`)."""
        if not lines:
            return Polylines.empty()
        offsets = np.zeros(len(lines) + 1, dtype=np.int64)
        offsets[1:] = np.cumsum([len(p) for p in lines])
        return Polylines(
            xyz=np.concatenate(lines),
            offsets=offsets,
            rank=np.asarray([DTYPE_RANK[p.dtype] for p in lines], dtype=np.int8),
        )

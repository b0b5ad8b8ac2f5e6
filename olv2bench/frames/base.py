"""What both frame kinds share: :class:`FrameBase`, the topology as given (:class:`Edges`, :func:`dense`).

A centerline :class:`~olv2bench.frames.frame.Frame` and a
:class:`~olv2bench.frames.lanesegment.LaneSegmentFrame` both hold their
traffic elements as one :class:`~olv2bench.frames.fields.TrafficElements`
(``elements``), their lines as :class:`~olv2bench.frames.polylines.Polylines`,
and their topology under the names of the metrics both tasks report, TOP_ll
and TOP_lt: ``ll`` and ``lt`` as given (a dense array, or :class:`Edges`
for a centerline prediction read from Parquet), ``topology_ll`` and
``topology_lt`` dense.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, Tuple

import numpy as np

from .fields import TrafficElements
from .polylines import Polylines
from .renamed import Group, TrafficElementNames

__all__ = ["Edges", "FrameBase", "TE_NAMES", "dense"]


@dataclasses.dataclass(frozen=True, eq=False)
class Edges:
    """A sparse topology matrix: ``values`` at ``(rows, cols)``, 0 elsewhere."""

    shape: Tuple[int, int]
    rows: np.ndarray
    cols: np.ndarray
    values: np.ndarray

    def dense(self) -> np.ndarray:
        out = np.zeros(self.shape, dtype=np.float64)
        out[self.rows, self.cols] = self.values
        return out


#: The traffic-element keywords before this release (both frame kinds).
TE_NAMES = Group("elements", {"te_boxes": "boxes", "te_box_rank": "box_rank", "te_attr": "attr", "te_conf": "conf",
                              "te_ids": "ids", "te_category": "category"}, TrafficElements)  # deprecated: remove


def dense(matrix: Any) -> np.ndarray:
    """A topology matrix as given (a dense array or :class:`Edges`) as a dense array."""
    return matrix.dense() if isinstance(matrix, Edges) else matrix


class FrameBase(TrafficElementNames):  # deprecated: the base TrafficElementNames goes
    """What both frame kinds read alike: the topology (``ll``, ``lt``), dense, and the traffic elements.

    ``ll`` and ``lt`` are the topology as given: a centerline prediction read
    from Parquet holds :class:`Edges` there, every other frame a dense array.
    Read :attr:`topology_ll` / :attr:`topology_lt` unless you handle
    :class:`Edges`.

    Construction checks that ``elements`` is a :class:`TrafficElements` and
    each field that ``_LINE_FIELDS`` names a :class:`Polylines`, so that a call
    in the field order of the previous release (which bound other arrays to
    these fields) is a TypeError naming the fields.
    """

    if TYPE_CHECKING:
        ll: Any
        lt: Any
        elements: TrafficElements

    #: The fields that hold :class:`Polylines`.
    _LINE_FIELDS: Tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.elements, TrafficElements):
            raise _misbuilt(self, "elements", TrafficElements)
        for name in self._LINE_FIELDS:
            if not isinstance(getattr(self, name), Polylines):
                raise _misbuilt(self, name, Polylines)

    @property
    def topology_ll(self) -> np.ndarray:
        """Lane-lane topology as a dense ``(L, L)`` array."""
        return dense(self.ll)

    @property
    def topology_lt(self) -> np.ndarray:
        """Lane-element topology as a dense ``(L, T)`` array."""
        return dense(self.lt)

    @property
    def num_elements(self) -> int:
        return self.elements.count


def _misbuilt(frame: Any, field: str, want: type) -> TypeError:
    name = type(frame).__name__
    fields = ", ".join(f.name for f in dataclasses.fields(frame))
    return TypeError(f"{name}(): {field}= must be a {want.__name__}, not {type(getattr(frame, field)).__name__}; "
                     f"the fields are {name}({fields}), in an order that changed in this release: give them by keyword")

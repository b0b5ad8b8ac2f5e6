"""The frame attributes renamed in this release, still accepted for one release.

Both frame kinds hold their traffic elements as one
:class:`~olv2bench.frames.fields.TrafficElements` (``elements``, was
``te_boxes``, ``te_box_rank``, ``te_attr``, ``te_conf``, ``te_ids``,
``te_category``); a centerline :class:`~olv2bench.frames.frame.Frame` holds
its lanes as one :class:`~olv2bench.frames.polylines.Polylines` (``lanes``,
was ``lane_xyz``, ``lane_offsets``, ``lane_rank``), as a lane segment holds
its lines; and both name their topology after the metrics both tasks report,
TOP_ll and TOP_lt: ``ll`` and ``lt`` as given, ``topology_ll`` and
``topology_lt`` dense (were ``lclc`` / ``lcte`` / ``topology_lclc`` /
``topology_lcte`` and ``topology_lsls`` / ``topology_lste``). The old
attribute names are read-only properties and the old constructor keywords
are converted, each with one DeprecationWarning naming the replacement; this
module goes with them in the next release.
"""

from __future__ import annotations

import functools
import sys
import warnings
from typing import TYPE_CHECKING, Any, Callable, Dict, Mapping, NamedTuple, Optional, Sequence, Tuple, Type, TypeVar

import numpy as np

if TYPE_CHECKING:
    from .fields import TrafficElements

__all__ = ["Group", "TrafficElementNames", "renamed_keywords", "warn_renamed"]

_C = TypeVar("_C")

_SUFFIX = " (the old name is removed in the next release)"


def warn_renamed(old: str, new: str) -> None:
    """The DeprecationWarning of an old attribute name, at the line of the code that read it."""
    warnings.warn(f"{old} is deprecated; use {new}" + _SUFFIX, DeprecationWarning, stacklevel=3)


class Group(NamedTuple):
    """Old constructor keywords that together make one new field.

    Attributes
    ----------
    field : str
        The new field (``lanes``).
    parts : mapping of str to str
        Each old keyword to its keyword of ``make`` (``lane_xyz`` to ``xyz``, ...).
    make : callable
        Builds the field from the parts.
    """

    field: str
    parts: Mapping[str, str]
    make: Callable[..., Any]


def renamed_keywords(renames: Mapping[str, str], groups: Sequence[Group] = ()) -> Callable[[Type[_C]], Type[_C]]:
    """A class decorator: the dataclass's constructor also takes the old keywords, with a DeprecationWarning.

    Parameters
    ----------
    renames : mapping of str to str
        Old keyword to the field that replaces it.
    groups : sequence of Group
        Old keywords that together make one field. A part not given is
        taken from that field's value where the field is given too (as
        :func:`dataclasses.replace` gives it), else left to ``make``'s
        default; an old keyword's value wins over the new field's.
    """
    old = frozenset(renames).union(*(g.parts for g in groups))

    def decorate(cls: Type[_C]) -> Type[_C]:
        init = cls.__init__

        @functools.wraps(init)
        def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
            if not old.isdisjoint(kwargs):
                # The warning names the user's line, also through dataclasses.replace.
                level = 4 if sys._getframe(1).f_globals.get("__name__") == "dataclasses" else 3
                kwargs = _converted(cls.__name__, kwargs, renames, groups, level)
            init(self, *args, **kwargs)

        setattr(cls, "__init__", __init__)  # noqa: B010 (mypy refuses assigning a method)
        return cls

    return decorate


def _converted(name: str, kwargs: Dict[str, Any], renames: Mapping[str, str], groups: Sequence[Group],
               stacklevel: int) -> Dict[str, Any]:
    given = [k for k in kwargs if k in renames or any(k in g.parts for g in groups)]
    used = [g for g in groups if any(k in g.parts for k in given)]
    news = [f"{g.field}=" for g in used] + [f"{renames[k]}=" for k in given if k in renames]
    warnings.warn(f"{name}({', '.join(k + '=' for k in given)}) is deprecated; use {name}({', '.join(news)})" + _SUFFIX,
                  DeprecationWarning, stacklevel=stacklevel)
    out = {k: v for k, v in kwargs.items() if k not in given}
    for k in given:
        if k in renames:
            out[renames[k]] = kwargs[k]
    for g in used:
        base = kwargs.get(g.field)
        values: Dict[str, Any] = {}
        for k, part in g.parts.items():
            if k in kwargs:
                values[part] = kwargs[k]
            elif base is not None:
                values[part] = getattr(base, part)
        out[g.field] = g.make(**values)
    return out


class TrafficElementNames:
    """The traffic-element attribute names before this release, read from ``elements``, for one release."""

    if TYPE_CHECKING:
        elements: TrafficElements

    def _te(self, old: str, new: str) -> Any:
        warnings.warn(f"{type(self).__name__}.{old} is deprecated; use {type(self).__name__}.elements.{new}" + _SUFFIX,
                      DeprecationWarning, stacklevel=3)
        return getattr(self.elements, new)

    @property
    def te_boxes(self) -> np.ndarray:
        """Deprecated: ``elements.boxes``."""
        out: np.ndarray = self._te("te_boxes", "boxes")
        return out

    @property
    def te_box_rank(self) -> np.ndarray:
        """Deprecated: ``elements.box_rank``."""
        out: np.ndarray = self._te("te_box_rank", "box_rank")
        return out

    @property
    def te_attr(self) -> np.ndarray:
        """Deprecated: ``elements.attr``."""
        out: np.ndarray = self._te("te_attr", "attr")
        return out

    @property
    def te_conf(self) -> Optional[np.ndarray]:
        """Deprecated: ``elements.conf``."""
        out: Optional[np.ndarray] = self._te("te_conf", "conf")
        return out

    @property
    def te_ids(self) -> Tuple[Any, ...]:
        """Deprecated: ``elements.ids``."""
        out: Tuple[Any, ...] = self._te("te_ids", "ids")
        return out

    @property
    def te_category(self) -> Tuple[Any, ...]:
        """Deprecated: ``elements.category``."""
        out: Tuple[Any, ...] = self._te("te_category", "category")
        return out

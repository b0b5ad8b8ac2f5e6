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
are converted, each with one DeprecationWarning naming the replacement.

Removing them in the next release (each line carries ``# deprecated: remove``):
this module; the deprecated properties of
:class:`~olv2bench.frames.frame.Frame` and
:class:`~olv2bench.frames.lanesegment.LaneSegmentFrame`; their two
``@renamed_keywords`` decorators and the imports of ``Group``,
``renamed_keywords`` and ``warn_renamed``; in :mod:`olv2bench.frames.base`,
``TE_NAMES`` and ``FrameBase``'s base :class:`TrafficElementNames`; and
``TrafficElements.frame_fields`` (:mod:`olv2bench.frames.fields`).
:class:`~olv2bench.frames.base.FrameBase`'s type check of the fields stays.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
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
        Old keywords that together make one field; those that ``make``
        requires must all be given, else the field itself.

    An old keyword given with its new field (or, for a group, with the
    field it is a part of) is a TypeError, as Python's own "multiple values"
    is, except in a call from :func:`dataclasses.replace` (or
    :func:`copy.replace`), which passes every field: there the old keyword's
    value wins, and a group's parts not given are taken from the field's
    value (``replace(frame, lane_xyz=x)`` moves only the points).
    """
    old = frozenset(renames).union(*(g.parts for g in groups))

    def decorate(cls: Type[_C]) -> Type[_C]:
        init = cls.__init__
        spec = _Spec(cls.__name__, tuple(f.name for f in dataclasses.fields(cls)), renames, groups,  # type: ignore[arg-type]
                     {g.field: _required(g) for g in groups})

        @functools.wraps(init)
        def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
            if len(args) > len(spec.fields):  # the previous release's order had more fields
                raise TypeError(f"{spec.name}() takes at most {len(spec.fields)} fields by position, "
                                f"{spec.name}({', '.join(spec.fields)}), got {len(args)}: the fields changed in "
                                "this release, give them by keyword")
            if not old.isdisjoint(kwargs):
                # The warning names the user's line, past dataclasses.replace and copy.replace (3.13 has
                # dataclasses._replace between them and this constructor).
                level, caller = 3, sys._getframe(1)
                while caller.f_globals.get("__name__") in _LIBRARY and caller.f_back is not None:
                    level, caller = level + 1, caller.f_back
                kwargs = _converted(spec, args, kwargs, level, replacing=level > 3)
            init(self, *args, **kwargs)

        setattr(cls, "__init__", __init__)  # noqa: B010 (mypy refuses assigning a method)
        return cls

    return decorate


#: The modules whose calls of a frame's constructor (``replace``) pass every field, and are not the user's line.
_LIBRARY = frozenset({"dataclasses", "copy"})


class _Spec(NamedTuple):
    name: str
    fields: Tuple[str, ...]
    renames: Mapping[str, str]
    groups: Sequence[Group]
    required: Mapping[str, Tuple[str, ...]]  # each group's field: the old keywords its ``make`` requires

    def new_of(self, old: str) -> str:
        return self.renames[old] if old in self.renames else next(g.field for g in self.groups if old in g.parts)


def _required(group: Group) -> Tuple[str, ...]:
    """The old keywords of ``group`` whose part ``make`` requires."""
    params = inspect.signature(group.make).parameters
    return tuple(k for k, part in group.parts.items() if params[part].default is inspect.Parameter.empty)


def _converted(spec: _Spec, args: Tuple[Any, ...], kwargs: Dict[str, Any], stacklevel: int, *,
               replacing: bool) -> Dict[str, Any]:
    name, renames, groups = spec.name, spec.renames, spec.groups
    given = [k for k in kwargs if k in renames or any(k in g.parts for g in groups)]
    used = [g for g in groups if any(k in g.parts for k in given)]
    if not replacing:
        named = set(spec.fields[:len(args)]).union(kwargs)
        for k in given:
            new = spec.new_of(k)
            if new in named:
                was = "its name" if k in renames else "a part of it"
                raise TypeError(f"{name}() got both {new}= and {k}= ({was} before this release): give {new}= only")
    for g in used:
        missing = [k for k in spec.required[g.field] if k not in kwargs]
        if missing and g.field not in kwargs:
            mine = ", ".join(k + "=" for k in g.parts if k in kwargs)
            raise TypeError(f"{name}({mine}) needs {_listed(missing)} too (or {g.field}= alone)")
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


def _listed(keywords: Sequence[str]) -> str:
    names = [k + "=" for k in keywords]
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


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

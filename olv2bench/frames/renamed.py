"""The frame attributes renamed in this release, still accepted for one release.

A centerline :class:`~olv2bench.frames.frame.Frame` holds its lanes as one
:class:`~olv2bench.frames.polylines.Polylines` (``lanes``, was ``lane_xyz``,
``lane_offsets``, ``lane_rank``), and both frame kinds name their topology
after the metrics both tasks report, TOP_ll and TOP_lt: ``ll`` and ``lt`` as
given, ``topology_ll`` and ``topology_lt`` dense (were ``lclc`` / ``lcte`` /
``topology_lclc`` / ``topology_lcte`` and ``topology_lsls`` /
``topology_lste``). The old attribute names are read-only properties and the
old constructor keywords are converted, each with one DeprecationWarning
naming the replacement; this module goes with them in the next release.
"""

from __future__ import annotations

import functools
import sys
import warnings
from typing import Any, Callable, Dict, Mapping, Optional, Type, TypeVar

__all__ = ["renamed_keywords", "warn_renamed"]

_C = TypeVar("_C")

_SUFFIX = " (the old name is removed in the next release)"


def warn_renamed(old: str, new: str) -> None:
    """The DeprecationWarning of an old attribute name, at the line of the code that read it."""
    warnings.warn(f"{old} is deprecated; use {new}" + _SUFFIX, DeprecationWarning, stacklevel=3)


def renamed_keywords(renames: Mapping[str, str], parts: Optional[Mapping[str, str]] = None, whole: str = "",
                     make: Optional[Callable[..., Any]] = None) -> Callable[[Type[_C]], Type[_C]]:
    """A class decorator: the dataclass's constructor also takes the old keywords, with a DeprecationWarning.

    Parameters
    ----------
    renames : mapping of str to str
        Old keyword to the field that replaces it.
    parts : mapping of str to str, optional
        Old keywords that together make the field ``whole``, each to its
        keyword of ``make`` (``lane_xyz`` to ``xyz``, ...). A part not
        given is taken from ``whole``'s value where that is given (as
        :func:`dataclasses.replace` gives it); an old keyword's value wins over
        the new field's.
    whole : str, optional
    make : callable, optional
        Builds ``whole`` from the parts' keywords.
    """
    parts = parts or {}
    old = frozenset(renames) | frozenset(parts)

    def decorate(cls: Type[_C]) -> Type[_C]:
        init = cls.__init__

        @functools.wraps(init)
        def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
            if not old.isdisjoint(kwargs):
                # The warning names the user's line, also through dataclasses.replace.
                level = 4 if sys._getframe(1).f_globals.get("__name__") == "dataclasses" else 3
                kwargs = _converted(cls.__name__, kwargs, renames, parts or {}, whole, make, level)
            init(self, *args, **kwargs)

        setattr(cls, "__init__", __init__)  # noqa: B010 (mypy refuses assigning a method)
        return cls

    return decorate


def _converted(name: str, kwargs: Dict[str, Any], renames: Mapping[str, str], parts: Mapping[str, str], whole: str,
               make: Optional[Callable[..., Any]], stacklevel: int) -> Dict[str, Any]:
    given = [k for k in kwargs if k in renames or k in parts]
    news = [f"{renames[k]}=" for k in given if k in renames]
    if any(k in parts for k in given):
        news.insert(0, f"{whole}=")
    warnings.warn(f"{name}({', '.join(k + '=' for k in given)}) is deprecated; use {name}({', '.join(news)})" + _SUFFIX,
                  DeprecationWarning, stacklevel=stacklevel)
    out = {k: v for k, v in kwargs.items() if k not in renames and k not in parts}
    for k in given:
        if k in renames:
            out[renames[k]] = kwargs[k]
    if make is not None and any(k in parts for k in given):
        base = kwargs.get(whole)
        values = {}
        for k, part in parts.items():
            if k in kwargs:
                values[part] = kwargs[k]
            elif base is not None:
                values[part] = getattr(base, part)
            else:
                raise TypeError(f"{name}() got {', '.join(k for k in given if k in parts)} without {k}= "
                                f"(give {whole}= instead)")
        out[whole] = make(**values)
    return out

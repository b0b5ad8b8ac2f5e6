"""numba, where installed (``olv2bench[fast]``): the one way the metrics' optional kernels are compiled.

The kernels (:mod:`.kitflow`'s solver, :mod:`.fscore_kernel`'s per-frame arithmetic) are plain Python that
numba can compile; without numba they run as they are, or numpy's code runs instead.
"""

from __future__ import annotations

import warnings
from typing import Any, Callable, Iterable, Optional

__all__ = ["compiler"]


def compiler(helpers: Iterable[Callable[..., Any]], **options: Any) -> Optional[Callable[[Callable[..., Any]], Any]]:
    """numba's ``njit(**options)``, after making ``helpers`` callable from compiled code; None without numba.

    Parameters
    ----------
    helpers : iterable of callable
        The plain functions the kernels call (``numba.extending.register_jitable``).
    **options
        ``njit``'s options (``cache=True``, ``nogil=True``, ...).

    Raises
    ------
    Exception
        Whatever numba raises while registering: the callers treat any failure as "not compiled".
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            import numba
            from numba.extending import register_jitable
        except ImportError:
            return None
        for helper in helpers:
            register_jitable(helper)
        jit: Callable[[Callable[..., Any]], Any] = numba.njit(**options)
        return jit

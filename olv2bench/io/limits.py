"""Budgets for reading files from strangers, and the checks that enforce them.

A small file must not be able to claim a large amount of memory or time.
Every reader therefore bounds what it decodes *relative to the file's size*,
with an absolute floor so that small legitimate files never hit the bound:

* **decoded size** (:func:`decoded_budget`): at most
  ``max(DECODED_FLOOR_BYTES, DECODED_BYTES_PER_FILE_BYTE * file size)``.
  Decoded size counts every number as 8 bytes (the widest form a scorer
  holds it in, whatever its stored width), every character or byte of a
  string as 1, and 8 per slot of a list, tuple, set or dict (16 per dict
  item). Shared references count once per place they are referenced, so a
  structure that expands through sharing ("billion laughs") is measured by
  what it expands to. A file without shared references decodes to at most
  8 bytes per file byte, so the factor 16 leaves room for any legitimate
  file; the floor (64 MiB, eight million numbers) covers small files that
  share a few arrays.
* **nesting** (:data:`MAX_NESTING`): containers nest at most 32 deep. The
  official formats nest 6 deep (submission, results, frame, predictions,
  lane list, lane).
* **integers**: at most :data:`MAX_INT_BITS` bits (ids and counts; a bigger
  integer only serves to make printing it slow).
* **JSON frame files** (:data:`JSON_MAX_FILE_BYTES`): 16 MiB each, an order
  of magnitude above a busy frame of the released dataset (a few hundred
  lanes of 201 points). Python objects parsed from JSON take up to ~20 bytes
  per byte of text, so the cap also bounds the memory of one frame.

The numbers are defined in :mod:`olv2bench.constants`.

The readers' own bookkeeping (the unpickler's stack and memo, Python object
headers) is proportional to the file size as well, but not part of the
decoded size.
"""

from __future__ import annotations

import os
import stat
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from ..constants import (
    DECODED_BYTES_PER_FILE_BYTE,
    DECODED_FLOOR_BYTES,
    JSON_MAX_FILE_BYTES,
    MAX_INT_BITS,
    MAX_NESTING,
)
from ..errors import InputError

__all__ = [
    "DECODED_FLOOR_BYTES",
    "DECODED_BYTES_PER_FILE_BYTE",
    "MAX_NESTING",
    "MAX_INT_BITS",
    "JSON_MAX_FILE_BYTES",
    "decoded_budget",
    "LEAF_SIZE",
    "Budget",
    "open_regular",
    "read_regular_file",
    "read_regular_head",
    "check_decoded",
]


def decoded_budget(file_size: int) -> int:
    """The decoded-size budget of a file of ``file_size`` bytes."""
    return max(DECODED_FLOOR_BYTES, DECODED_BYTES_PER_FILE_BYTE * int(file_size))


def _mib(n: int) -> str:
    """A size for a message: whole MiB when exact, else bytes."""
    return f"{n >> 20} MiB" if n >= 1 << 20 and n % (1 << 20) == 0 else f"{n:,} bytes"


class Budget:
    """A running total of decoded bytes that refuses to go past its limit.

    Parameters
    ----------
    file_size : int
        Size of the file being decoded; the limit is :func:`decoded_budget`.
    """

    def __init__(self, file_size: int) -> None:
        self.file_size = int(file_size)
        self.limit = decoded_budget(file_size)
        self.used = 0

    def charge(self, nbytes: int, what: str = "data") -> None:
        """Count ``nbytes`` more; raise :class:`InputError` past the limit."""
        self.used += int(nbytes)
        if self.used > self.limit:
            raise InputError(self.exceeded(what))

    def exceeded(self, what: str) -> str:
        return (
            f"decodes to more {what} than a file of {_mib(self.file_size)} can hold legitimately "
            f"(limit {_mib(self.limit)}: max({_mib(DECODED_FLOOR_BYTES)}, "
            f"{DECODED_BYTES_PER_FILE_BYTE} x the file size))"
        )


def open_regular(path: str, what: str, max_bytes: Optional[int] = None) -> Tuple[int, int]:
    """Open a regular file for blocking reads: its descriptor and its size (see :func:`read_regular_file`)."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise InputError("no such file", source=path) from None
    except IsADirectoryError:
        raise InputError(f"is a folder, expected a {what}", source=path) from None
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror or exc})", source=path) from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise InputError(f"is a folder, expected a {what}", source=path)
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"is not a regular file (a FIFO, socket or device), expected a {what}", source=path)
        if max_bytes is not None and st.st_size > max_bytes:
            raise InputError(f"is {_mib(st.st_size)}; a {what} may be at most {_mib(max_bytes)}", source=path)
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
    except OSError as exc:
        os.close(fd)
        raise InputError(f"cannot be read ({exc.strerror or exc})", source=path) from None
    except BaseException:
        os.close(fd)
        raise
    return fd, int(st.st_size)


def read_regular_file(path: str, max_bytes: Optional[int] = None, what: str = "file") -> bytes:
    """The bytes of a regular file, refusing FIFOs, devices, sockets and folders.

    Symbolic links are followed, but what they lead to must be a regular
    file: the file is opened without blocking and checked with ``fstat`` on
    the open descriptor, so a FIFO cannot hang the reader and a link to
    ``/dev/zero`` cannot feed it without end.

    Parameters
    ----------
    path : str
    max_bytes : int, optional
        Refuse files larger than this.
    what : str
        What the file should be, for messages ("pickle file", ...).

    Raises
    ------
    InputError
        Missing, unreadable, not a regular file, or too large.
    """
    fd, _ = open_regular(path, what, max_bytes)
    try:
        with os.fdopen(fd, "rb", closefd=True) as fh:
            fd = -1
            data = fh.read(-1 if max_bytes is None else max_bytes + 1)
        if max_bytes is not None and len(data) > max_bytes:
            raise InputError(f"grew past the {_mib(max_bytes)} a {what} may be while being read", source=path)
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror or exc})", source=path) from None
    finally:
        if fd >= 0:
            os.close(fd)
    return data


def read_regular_head(path: str, n: int, what: str = "file") -> Tuple[bytes, int]:
    """The first ``n`` bytes (at most) of a regular file and the file's size, with the checks of :func:`read_regular_file`.

    Raises
    ------
    InputError
        Missing, unreadable or not a regular file.
    """
    fd, size = open_regular(path, what)
    try:
        with os.fdopen(fd, "rb", closefd=True) as fh:
            fd = -1
            data = fh.read(n)
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror or exc})", source=path) from None
    finally:
        if fd >= 0:
            os.close(fd)
    return data, size


# --- the decoded-tree check -------------------------------------------------

_CONTAINERS = (list, tuple, dict, set, frozenset)
_STR_ONLY = frozenset([str])
_INT_LIMIT = 1 << MAX_INT_BITS


def _int_size(x: Any) -> int:
    if -_INT_LIMIT < x < _INT_LIMIT:
        return 8
    raise InputError(f"holds an integer of {x.bit_length()} bits; at most {MAX_INT_BITS} are allowed")


def _fixed(n: int) -> Callable[[Any], int]:
    return lambda _x: n


#: Bytes a decoded leaf (string, bytes, number, numpy scalar or array) is charged, by its type (shared with the
#: pickle decoder, which measures the leaves as it builds them).
LEAF_SIZE: Dict[type, Callable[[Any], int]] = {
    str: len,
    bytes: len,
    bytearray: len,
    int: _int_size,
    float: _fixed(8),
    bool: _fixed(8),
    type(None): _fixed(8),
    complex: _fixed(16),
    np.ndarray: lambda a: int(a.size) * max(8, a.dtype.itemsize),
    np.str_: lambda s: max(8, len(s)),
    np.bytes_: lambda s: max(8, len(s)),
}
for _t in (np.bool_, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64,
           np.float16, np.float32, np.float64, np.complex64, np.complex128, np.longlong, np.ulonglong,
           np.intc, np.uintc):
    LEAF_SIZE.setdefault(_t, _fixed(16 if issubclass(_t, np.complexfloating) else 8))


def check_decoded(  # noqa: C901 -- split with the pickle rewrite (issue 19)
    root: Any,
    budget: Budget,
    *,
    resolve: Optional[Callable[[Any], Tuple[Any, int]]] = None,
    skip_keys: frozenset = frozenset(),
    placeholders: Tuple[type, ...] = (),
) -> Any:
    """Measure a decoded tree, refuse what breaks the budgets, resolve placeholders.

    Walks ``root`` without recursion, visiting each container once however
    often it is referenced, and computes for every container its expanded
    decoded size and its nesting depth.

    Parameters
    ----------
    root : object
        Plain data: dicts, lists, tuples, sets, strings, numbers, numpy
        arrays and scalars.
    budget : Budget
        The expanded decoded size of ``root`` must stay within ``budget.limit``.
    resolve : callable, optional
        For any other object ``x``: ``resolve(x)`` returns ``(replacement,
        decoded size)`` or raises :class:`InputError`. Replacements are put
        in place of ``x`` (lists and dicts are updated, tuples rebuilt); a
        placeholder in a dict key or a set is refused.
    skip_keys : frozenset of str
        Dict values under these keys are neither walked nor measured (their
        consumer bounds them itself).
    placeholders : tuple of type
        Types (none of them plain data) whose instances go to ``resolve``
        straight away: the same outcome, without looking them up first.

    Returns
    -------
    object
        ``root``, or its replacement.

    Raises
    ------
    InputError
        Too large once expanded, nested deeper than :data:`MAX_NESTING`,
        referring to itself, or holding something that is not plain data.
    """
    limit = budget.limit
    memo: Dict[int, Tuple[Any, int, int]] = {}  # id -> (replacement, size, depth)
    keep: List[Any] = []  # originals stay alive while their ids are in memo
    on_path = set()

    def leaf(x: Any) -> Tuple[Any, int]:
        size_of = LEAF_SIZE.get(type(x))
        if size_of is not None:
            return x, size_of(x)
        if isinstance(x, np.dtype):
            return x, 8
        if resolve is not None:
            return resolve(x)
        raise InputError(f"holds a {type(x).__name__}, which the format does not have")

    if not isinstance(root, _CONTAINERS):
        return leaf(root)[0]
    if placeholders and resolve is None:
        raise ValueError("placeholders need resolve")
    if any(t in LEAF_SIZE or issubclass(t, (np.dtype,) + _CONTAINERS) for t in placeholders):
        raise ValueError("a placeholder type must not be plain data")

    skipping = bool(skip_keys)
    # A frame: [container, children, next index, size, depth, changes, string keys of a dict walked by values]
    stack: List[list] = []

    def push(c: Any) -> None:
        if id(c) in on_path:
            raise InputError("refers to itself (a cyclic structure)")
        if len(stack) >= MAX_NESTING:
            raise InputError(f"nests containers more than {MAX_NESTING} deep")
        on_path.add(id(c))
        if type(c) is dict:
            keys = list(c)
            if set(map(type, keys)) <= _STR_ONLY:
                # String keys (the usual case) are measured at once and the
                # walk visits the values only.
                stack.append([c, list(c.values()), 0, 16 * len(keys) + sum(map(len, keys)), 0, None, keys])
                return
            kids: Any = [z for kv in c.items() for z in kv]
            per = 8
        elif type(c) is list or type(c) is tuple:
            kids, per = c, 8
        elif type(c) in (set, frozenset):
            kids, per = list(c), 8
        else:  # a subclass of a container type
            raise InputError(f"holds a {type(c).__name__}, which the format does not have")
        stack.append([c, kids, 0, per * len(kids), 0, None, None])

    push(root)
    result = root
    while stack:
        f = stack[-1]
        c, kids, i, size, depth, keys = f[0], f[1], f[2], f[3], f[4], f[6]
        is_dict = type(c) is dict and keys is None  # a dict walked as interleaved keys and values
        n = len(kids)
        descended = False
        while i < n:
            k = kids[i]
            t = type(k)
            if t is str:
                size += len(k)
                i += 1
                continue
            if t is int:
                if not -_INT_LIMIT < k < _INT_LIMIT:
                    _int_size(k)
                size += 8
                i += 1
                continue
            if t is float or t is bool or k is None:
                size += 8
                i += 1
                continue
            if skipping and (keys[i] in skip_keys if keys is not None else
                             is_dict and i % 2 == 1 and type(kids[i - 1]) is str and kids[i - 1] in skip_keys):
                i += 1
                continue
            if t is list or t is dict or t is tuple or t is set or t is frozenset:
                m = memo.get(id(k))
                if m is None:
                    f[2], f[3], f[4] = i, size, depth
                    push(k)
                    descended = True
                    break
                new, s, d = m
                if len(stack) + d > MAX_NESTING:
                    raise InputError(f"nests containers more than {MAX_NESTING} deep")
                if d > depth:
                    depth = d
            elif t in placeholders:
                new, s = resolve(k)  # type: ignore[misc]
            else:
                new, s = leaf(k)
            size += s
            if size > limit:
                raise InputError(budget.exceeded("data"))
            if new is not k:
                if f[5] is None:
                    f[5] = []
                f[5].append((i, new))
            i += 1
        if size > limit:
            raise InputError(budget.exceeded("data"))
        if descended:
            continue
        stack.pop()
        on_path.discard(id(c))
        depth += 1
        new_c = c
        if f[5]:
            t = type(c)
            if t is list:
                for j, v in f[5]:
                    c[j] = v
            elif keys is not None:
                for j, v in f[5]:
                    c[keys[j]] = v
            elif t is dict:
                for j, v in f[5]:
                    if j % 2 == 0:
                        raise InputError("uses an array or a placeholder as a dict key")
                    c[kids[j - 1]] = v
            elif t is tuple:
                items = list(c)
                for j, v in f[5]:
                    items[j] = v
                new_c = tuple(items)
            else:
                raise InputError("holds an array inside a set")
        memo[id(c)] = (new_c, size, depth)
        keep.append(c)
        if stack:
            continue
        result = new_c
    return result

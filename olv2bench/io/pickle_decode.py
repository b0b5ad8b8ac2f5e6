"""Official pickles decoded by CPython's own unpickler, with olv2bench's builders as its only globals.

:class:`RestrictedUnpickler` subclasses the C :class:`pickle.Unpickler`: the
opcodes are CPython's, so what a stream means is what ``pickle.load`` (and
so the official kit) makes of it. :meth:`~RestrictedUnpickler.find_class`
resolves no global at all: the handful of names that numpy arrays, dtypes
and scalars and the protocol 0-2 encodings of bytes and sets need (under
the ``numpy.core`` names numpy 1.x writes and the ``numpy._core`` names
numpy 2 writes, and ``_codecs.encode``, which protocols 0-2 use for
``bytes``) are mapped to olv2bench's own builders, which validate their
arguments and build the objects themselves:

* dtypes: only plain numeric, bool and (non-empty) string dtypes; the dtype
  state in the file must be exactly the one numpy writes for that dtype
  (no fields, subarrays, flags, object or void types);
* arrays: from a validated shape, dtype and a buffer of exactly
  ``size * itemsize`` bytes (no strides from the file, no zero-size items,
  no object arrays, nothing allocated before the buffer is there);
  ``numpy.ndarray`` itself is not callable;
* ``bytes``, ``bytearray``, ``set``, ``frozenset``, ``complex``: only from
  data (never ``bytearray(10**9)``);
* ``_codecs.encode``: only ``(str, "latin1")``, what pickle writes.

Persistent ids are refused and out-of-band buffers are not given (protocol
5's ``NEXT_BUFFER`` fails). The builders are bound methods of an object
without attributes of its own, so ``BUILD`` cannot change them, and arrays
and dtypes exist only as placeholders until the whole stream is decoded
(``BUILD`` reaches nothing of numpy's). The decoded tree is then measured
with :func:`~olv2bench.io.limits.check_decoded` (expanded size through
shared references, nesting depth, integer width) and the placeholders are
put in place.

What the C unpickler itself allocates (a memo index near 2**32, millions of
empty sets) and what hashing a dict key costs (a tuple nested millions deep
crashes CPython) cannot be bounded from inside: this module is run only in
the worker process of :mod:`olv2bench.io.pickle_worker`, under its limits.
"""

from __future__ import annotations

import collections
import itertools
import operator
import pickle
import re
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np

from ..errors import InputError
from .limits import LEAF_SIZE, MAX_INT_BITS, MAX_NESTING, Budget, check_decoded

__all__ = ["RestrictedUnpickler", "decode", "plain_dtype", "Refused"]


class Refused(pickle.UnpicklingError):
    """A pickle that names or builds something the formats do not hold."""


# --- dtypes ------------------------------------------------------------------

_PLAIN_CODES = frozenset(
    ["b1", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8", "c8", "c16"]
)
_STRING_CODE = re.compile(r"[US][1-9][0-9]{0,5}")
_BYTE_ORDERS = ("<", ">", "|", "=")


def _plain_dtype(code: Any) -> np.dtype:
    if type(code) is bytes:
        code = code.decode("latin-1")
    if type(code) is str and (code in _PLAIN_CODES or _STRING_CODE.fullmatch(code)):
        return np.dtype(code)
    text = repr(code)[:40]
    raise Refused(f"refused dtype {text}: only plain numeric, bool and string arrays are allowed")


class _DtypeStub:
    """A dtype being reconstructed: ``numpy.dtype(code, align, copy)``, then its state."""

    __slots__ = ("dtype", "built")

    def __init__(self, dtype: np.dtype) -> None:
        self.dtype = dtype
        self.built = False

    def __setstate__(self, state: Any) -> None:
        if self.built:  # numpy would change, after the fact, the arrays that already use it: refused
            raise Refused("refused: a dtype is given its state twice, or after an array or scalar used it")
        if type(state) is not tuple or len(state) != 8 or state[0] != 3 or state[1] not in _BYTE_ORDERS:
            raise Refused(f"refused dtype state of {self.dtype}: not the state numpy writes for it")
        dt = self.dtype
        order = state[1]
        if order == "=":
            order = "<" if np.little_endian else ">"
        if order in "<>" and dt.byteorder != "|":
            dt = dt.newbyteorder(order)
        expected = dt.__reduce__()[2]
        # The dtype is built from the allowed code alone; the state is only
        # checked. Flags may be numpy's own or NPY_NEEDS_INIT (8), which
        # numpy versions set differently for string types; anything else
        # (object, pointer, Python-API flags) is refused.
        flags_ok = type(state[7]) is int and state[7] in (expected[7], 0, 8)
        order_ok = expected[1] == order or expected[1] == "|"  # byte order is moot for one-byte items
        if not flags_ok or not order_ok or not all(
            type(a) is type(b) and a == b for a, b in zip(state[2:7], expected[2:7])
        ):
            raise Refused(f"refused dtype state of {self.dtype}: fields, subarrays or flags are not allowed")
        self.dtype = dt
        self.built = True


def _dtype(code: Any = None, align: Any = False, copy: Any = True) -> _DtypeStub:
    if align not in (False, True) or copy not in (False, True):  # 0 and 1 compare equal
        raise Refused("refused dtype arguments")
    return _DtypeStub(_plain_dtype(code))


def _as_dtype(obj: Any) -> np.dtype:
    if type(obj) is _DtypeStub:
        obj.built = True  # used: a state given later is refused (numpy's BUILD would retype its arrays)
        return obj.dtype
    raise Refused(f"expected a dtype, got {type(obj).__name__}")


# --- arrays and scalars ------------------------------------------------------

class _NdarrayMarker:
    """Stands for ``numpy.ndarray`` as the first argument of ``_reconstruct``; not callable."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "numpy.ndarray"

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        raise Refused("refused to call a numpy.ndarray: arrays are rebuilt from their data only")


_NDARRAY = _NdarrayMarker()
_MAX_DIMS = 32


def _shape(shape: Any, limit: int) -> Tuple[int, ...]:
    if type(shape) is list:
        shape = tuple(shape)
    if type(shape) is not tuple or len(shape) > _MAX_DIMS:
        raise Refused("refused array shape: expected a tuple of at most 32 sizes")
    out = []
    for n in shape:
        if type(n) is not int and not isinstance(n, np.integer):
            raise Refused("refused array shape: sizes must be integers")
        n = int(n)
        if not 0 <= n <= limit:
            raise Refused(f"refused array shape: size {n} out of range")
        out.append(n)
    return tuple(out)


def _count(shape: Tuple[int, ...]) -> int:
    total = 1
    for n in shape:
        total *= n
    return total


def _unpickled_native(protocol: int) -> bool:
    """Whether numpy's own unpickling gives a big-endian array back in native order (numpy 2 does, from the
    state of protocols 0-4, not from protocol 5's ``_frombuffer``): the decoder does as numpy does."""
    return bool(pickle.loads(pickle.dumps(np.zeros(1, ">f4"), protocol=protocol)).dtype.isnative)  # our own bytes


_STATE_NATIVE = _unpickled_native(2)
_FROMBUFFER_NATIVE = _unpickled_native(5)
#: Array kinds whose data needs no check beyond its length (bool and unicode have their own).
_PLAIN_KINDS = frozenset("fiucS")
_frombuffer = np.frombuffer
_ndarray = np.ndarray
_new_stub = object.__new__


class _ArrayStub:
    """An array being reconstructed: ``_reconstruct(ndarray, ...)``, then its state."""

    __slots__ = ("array", "budget")

    def __init__(self, budget: Budget) -> None:
        self.array: Optional[np.ndarray] = None
        self.budget = budget

    def __setstate__(self, state: Any) -> None:
        if self.array is not None:
            raise Refused("refused: an array is given its state twice")
        # The usual state (numpy's, C order, a plain kind, non-empty): the checks of _make_array, inline.
        if type(state) is tuple and len(state) == 5 and state[0] == 1 and state[3] is False:
            shape, dt, raw = state[1], state[2], state[4]
            if type(dt) is _DtypeStub and dt.built and type(raw) is bytes and type(shape) is tuple and raw:
                dtype = dt.dtype
                n = dtype.itemsize
                for d in shape:
                    if type(d) is not int or d < 0:
                        break
                    n *= d
                else:
                    if n == len(raw) and dtype.kind in _PLAIN_KINDS and dtype.isnative and len(shape) <= _MAX_DIMS:
                        budget = self.budget
                        budget.used += n
                        if budget.used > budget.limit:
                            budget.charge(0, "array data")
                        self.array = _ndarray(shape, dtype, raw)
                        return
        if type(state) is not tuple or len(state) not in (4, 5):
            raise Refused("refused array state: not the state numpy writes")
        if len(state) == 5:
            if state[0] != 1:
                raise Refused("refused array state: unknown version")
            state = state[1:]
        shape, dtype, fortran, raw = state
        if fortran not in (False, True):
            raise Refused("refused array state: bad memory order")
        if type(raw) is bytearray:  # numpy's __setstate__ takes bytes only ("pickle not returning string")
            raise Refused("refused array state: its data is a bytearray, which numpy does not read")
        self.array = _make_array(raw, _as_dtype(dtype), shape, bool(fortran), self.budget, _STATE_NATIVE)


def _buffer(raw: Any) -> Union[bytes, bytearray]:
    if type(raw) is bytes or type(raw) is bytearray:
        return raw
    raise Refused(f"refused array data of type {type(raw).__name__}: expected bytes (object arrays are not allowed)")


def _make_array(raw: Any, dt: np.dtype, shape: Any, fortran: bool, budget: Budget, native: bool) -> np.ndarray:
    """An array of ``shape`` and ``dt`` over exactly the bytes ``raw`` (read-only: the bytes are not copied)."""
    buf = _buffer(raw)
    shp = _shape(shape, len(buf) + 1 if len(buf) else budget.limit)
    count = _count(shp)
    nbytes = count * dt.itemsize
    if nbytes != len(buf):
        raise Refused(f"refused array: shape {shp} of {dt} needs {nbytes} bytes, the file gives {len(buf)}")
    budget.charge(nbytes, "array data")
    if count == 0:  # older numpy refuses frombuffer on an empty buffer
        return np.empty(shp, dtype=dt if dt.isnative or not native else dt.newbyteorder("="),
                        order="F" if fortran else "C")
    if dt.kind == "b":
        flat = np.frombuffer(buf, dtype=np.uint8, count=count)
        if int(flat.max()) <= 1:  # a view, as numpy's (a bytearray changed later by SETITEM changes both alike)
            flat = flat.view(np.bool_)
        elif type(buf) is bytearray:  # a copy of 0/1 would not follow later changes of the bytearray, as numpy's does
            raise Refused("refused bool array: its data is a bytearray with bytes other than 0 and 1")
        else:
            flat = flat != 0
    else:
        flat = np.frombuffer(buf, dtype=dt, count=count)
        if dt.kind == "U" and count:
            codes = flat.view(dt.byteorder.replace("|", "=") + "u4" if dt.byteorder != "=" else "=u4")
            if int(codes.max()) > 0x10FFFF:
                raise Refused("refused string array: not valid unicode")
    out = flat.reshape(shp, order="F" if fortran else "C")
    return out if dt.isnative or not native else out.astype(dt.newbyteorder("="))


def _scalar_value(dtype: Any, raw: Any = None) -> Any:
    if type(dtype) is _DtypeStub and dtype.built and type(raw) is bytes:
        dt = dtype.dtype
        if dt.kind in _PLAIN_KINDS and len(raw) == dt.itemsize:
            return _frombuffer(raw, dt, 1)[0]
    dt = _as_dtype(dtype)
    if type(raw) is bytearray:  # numpy's scalar() takes bytes only
        raise Refused("refused numpy scalar: its data is a bytearray, which numpy does not read")
    buf = _buffer(raw)
    if len(buf) != dt.itemsize:
        raise Refused(f"refused numpy scalar: {dt} needs {dt.itemsize} bytes, the file gives {len(buf)}")
    if dt.kind == "b":
        return np.bool_(buf != b"\x00")
    arr = np.frombuffer(buf, dtype=dt, count=1)
    if dt.kind == "U" and int(arr.view(dt.byteorder.replace("|", "=") + "u4" if dt.byteorder != "=" else "=u4").max()) > 0x10FFFF:
        raise Refused("refused string scalar: not valid unicode")
    return arr[0]


# --- what gets hashed ----------------------------------------------------------

#: Most elements a dict key or set element may expand to (a frame token has 3).
_MAX_KEY_ELEMENTS = 4096


def _check_hashable(key: Any) -> None:
    """Refuse a dict key or set element that hashing could not survive.

    CPython hashes nested tuples recursively in C, without a depth guard,
    and without caching: a tuple nested a million deep crashes the process,
    and one that shares its parts ("billion laughs") never finishes. Keys
    are therefore bounded in depth and expanded size before anything hashes
    them.
    """
    t = type(key)
    if t is not tuple and t is not frozenset:
        return
    todo = [(key, 1)]
    seen = 0
    while todo:
        obj, depth = todo.pop()
        if depth > MAX_NESTING:
            raise Refused(f"refused a dict key or set element nested more than {MAX_NESTING} deep")
        for item in obj:
            seen += 1
            if seen > _MAX_KEY_ELEMENTS:
                raise Refused(f"refused a dict key or set element of more than {_MAX_KEY_ELEMENTS} parts")
            ti = type(item)
            if ti is tuple or ti is frozenset:
                todo.append((item, depth + 1))


def _check_items(items: Any) -> Any:
    for item in items:
        _check_hashable(item)
    return items


# --- builtins that protocols 0-2 reach through REDUCE ------------------------

def _bytes_of(*args: Any) -> bytes:
    if not args:
        return b""
    if len(args) == 1 and type(args[0]) in (bytes, bytearray):
        return bytes(args[0])
    raise Refused("refused bytes(): only from bytes")


def _bytearray_of(*args: Any) -> bytearray:
    if not args:
        return bytearray()
    if len(args) == 1 and type(args[0]) in (bytes, bytearray):
        return bytearray(args[0])
    raise Refused("refused bytearray(): only from bytes")


def _items_of(args: Tuple[Any, ...], what: str) -> Any:
    if not args:
        return ()
    if len(args) == 1 and type(args[0]) in (list, tuple):
        return _check_items(args[0])
    raise Refused(f"refused {what}(): only from a list")


def _complex_of(real: Any = 0.0, imag: Any = 0.0) -> complex:
    if type(real) in (int, float) and type(imag) in (int, float):
        return complex(real, imag)
    raise Refused("refused complex(): only from two numbers")


def _encode(obj: Any = None, encoding: Any = "utf-8", errors: Any = "strict") -> bytes:
    if type(obj) is str and encoding in ("latin1", "latin-1") and errors == "strict":
        return obj.encode("latin-1")
    raise Refused("refused _codecs.encode: only (str, 'latin1'), as pickle writes bytes")




class _Builders:
    """The globals a stream may name; each is a bound method (``BUILD`` on it cannot set its attributes)."""

    __slots__ = ("budget",)

    def __init__(self, budget: Budget) -> None:
        self.budget = budget

    def reconstruct(self, cls: Any = None, shape: Any = None, typecode: Any = None) -> _ArrayStub:
        # Once per array of the file: the stub made here rather than by _ArrayStub(budget) (one Python call from
        # the unpickler instead of two).
        if cls is not _NDARRAY:
            raise Refused("refused to reconstruct anything but a plain numpy.ndarray")
        stub = _new_stub(_ArrayStub)
        stub.array = None
        stub.budget = self.budget
        return stub

    def frombuffer(self, buf: Any = None, dtype: Any = None, shape: Any = None, order: Any = "C") -> _ArrayStub:
        if order not in ("C", "F"):
            raise Refused("refused array: bad memory order")
        stub = _ArrayStub(self.budget)
        stub.array = _make_array(buf, _as_dtype(dtype), shape, order == "F", self.budget, _FROMBUFFER_NATIVE)
        return stub

    def dtype(self, code: Any = None, align: Any = False, copy: Any = True) -> _DtypeStub:
        return _dtype(code, align, copy)

    def scalar(self, dtype: Any, raw: Any = None) -> Any:
        return _scalar_value(dtype, raw)

    def make_bytes(self, *args: Any) -> bytes:
        out = _bytes_of(*args)
        self.budget.charge(len(out), "bytes")
        return out

    def make_bytearray(self, *args: Any) -> bytearray:
        out = _bytearray_of(*args)
        self.budget.charge(len(out), "bytes")
        return out

    def make_set(self, *args: Any) -> set:
        out = set(_items_of(args, "set"))
        self.budget.charge(8 * len(out), "set")
        return out

    def make_frozenset(self, *args: Any) -> frozenset:
        out = frozenset(_items_of(args, "frozenset"))
        self.budget.charge(8 * len(out), "frozenset")
        return out

    def make_complex(self, *args: Any) -> complex:
        return _complex_of(*args)

    def encode(self, *args: Any) -> bytes:
        out = _encode(*args)
        self.budget.charge(len(out), "bytes")
        return out


_CORE = ("numpy.core", "numpy._core")


def _globals(b: _Builders) -> Dict[Tuple[str, str], Any]:
    found: Dict[Tuple[str, str], Any] = {("numpy", "ndarray"): _NDARRAY, ("numpy", "dtype"): b.dtype}
    for base in _CORE:
        found[(base + ".multiarray", "_reconstruct")] = b.reconstruct
        found[(base + ".multiarray", "scalar")] = b.scalar
        found[(base + ".numeric", "_frombuffer")] = b.frombuffer
    for mod in ("builtins", "__builtin__"):
        for name in ("bytes", "bytearray", "set", "frozenset", "complex"):
            found[(mod, name)] = getattr(b, "make_" + name)
    found[("_codecs", "encode")] = b.encode
    return found


class RestrictedUnpickler(pickle.Unpickler):
    """CPython's unpickler, resolving only olv2bench's builders.

    Parameters
    ----------
    file : binary file
        The pickle stream.
    budget : Budget, optional
        Where the builders charge what they allocate; by default a budget for
        a file of the stream's remaining length (or the floor when it is unknown).

    Notes
    -----
    Only for a process that may crash: CPython's unpickler cannot be bounded
    from inside (see the module docstring). olv2bench runs it in the worker of
    :mod:`olv2bench.io.pickle_worker`.
    """

    def __init__(self, file: Any, budget: Optional[Budget] = None) -> None:
        if budget is None:
            import io

            budget = Budget(len(file.getbuffer()) - file.tell() if isinstance(file, io.BytesIO) else 0)
        super().__init__(file, fix_imports=False, buffers=None)
        self.budget = budget
        self._found = _globals(_Builders(budget))

    def find_class(self, module: str, name: str) -> Any:
        found = self._found.get((module, name))
        if found is None:
            raise Refused(
                f"refused to load {str(module)[:60]}.{str(name)[:60]}: the format holds only dicts, lists, "
                "numbers, strings and numpy arrays"
            )
        return found

    def persistent_load(self, pid: Any) -> Any:
        raise Refused("refused a persistent id")


_INT_LIMIT = 1 << MAX_INT_BITS


def _value(c: Any, k: Any, v: Any) -> int:
    """The decoded size of the plain leaf ``v`` held at ``c[k]`` (an array is put in place), as
    :func:`~olv2bench.io.limits.check_decoded` measures it; -1 for anything else."""
    tv = type(v)
    if tv is str:
        return len(v)
    if tv is float or tv is bool or v is None:
        return 8
    if tv is int:
        return 8 if -_INT_LIMIT < v < _INT_LIMIT else -1
    if tv is _ArrayStub:
        a = v.array
        if a is None:
            return -1
        c[k] = a
        return int(a.size) * max(8, a.dtype.itemsize)
    measure = LEAF_SIZE.get(tv)
    return -1 if measure is None else int(measure(v))


def _plain(c: Any, seen: Dict[int, int]) -> int:
    """The decoded size of a dict with string keys, or a list, of plain leaves; -1 for anything else."""
    known = seen.get(id(c))
    if known is not None:
        return known
    size = 0
    if type(c) is dict:
        size = 16 * len(c)
        for k, v in c.items():
            if type(k) is not str:
                return -1
            tv = type(v)  # the usual leaves inline, the others through _value
            if tv is float:
                got = 8
            elif tv is _ArrayStub and v.array is not None:
                a = v.array
                c[k] = a
                got = int(a.size) * max(8, a.dtype.itemsize)
            elif tv is str:
                got = len(v)
            elif tv is int and -_INT_LIMIT < v < _INT_LIMIT:
                got = 8
            else:
                got = _value(c, k, v)
                if got < 0:
                    return -1
            size += len(k) + got
    elif type(c) is list:
        size = 8 * len(c)
        for i, v in enumerate(c):
            got = _value(c, i, v)
            if got < 0:
                return -1
            size += got
    else:
        return -1
    seen[id(c)] = size
    return size


def _alike(items: List[Any]) -> int:
    """What :func:`_plain` gives summed over ``items``, measured a key at a time, where they are
    dicts with the same string keys and each key holds one kind of leaf (floats, bools or None;
    ints; strings; arrays of items of at most 8 bytes), as a frame's lanes and elements do; -1
    for anything else (then measured an item at a time; arrays put in place here are leaves there)."""
    if _types(items) != {dict}:
        return -1
    layouts = set(map(tuple, items))
    if len(layouts) != 1:
        return -1
    (keys,) = layouts
    n = len(items)
    size = 16 * n * len(keys)
    for k in keys:
        if type(k) is not str:
            return -1
        size += n * len(k)
        values = list(map(operator.itemgetter(k), items))
        kinds = _types(values)
        if kinds <= _EIGHT_BYTES:
            size += 8 * n
        elif kinds <= _EIGHT_BYTES_OR_INT:  # ints in the plain range among them (an official id, a mixed confidence)
            ints = values if kinds == {int} else [v for v in values if type(v) is int]
            if not -_INT_LIMIT < min(ints) <= max(ints) < _INT_LIMIT:
                return -1
            size += 8 * n
        elif kinds == {str}:
            size += sum(map(len, values))
        elif kinds == {_ArrayStub}:
            arrays = list(map(operator.attrgetter("array"), values))
            if _types(arrays) != {np.ndarray} or max(map(operator.attrgetter("itemsize"), arrays)) > 8:
                return -1
            size += 8 * sum(map(operator.attrgetter("size"), arrays))
            collections.deque(map(dict.__setitem__, items, itertools.repeat(k), arrays), maxlen=0)
        else:
            return -1
    return size


def _types(values: List[Any]) -> set:
    return set(map(type, values))


#: Leaves charged 8 bytes whatever their value: Python floats, bools and None, and numpy's real and integer
#: scalars (a confidence written as ``np.float32``), as LEAF_SIZE charges them.
_EIGHT_BYTES = {float, bool, type(None)} | {t for t in LEAF_SIZE if issubclass(t, (np.bool_, np.integer, np.floating))
                                           and LEAF_SIZE[t](t()) == 8}
_EIGHT_BYTES_OR_INT = _EIGHT_BYTES | {int}


def _member(c: Any, k: Any, v: Any, seen: Dict[int, int]) -> int:
    """A plain leaf, or a plain container of them."""
    return _plain(v, seen) if type(v) is dict or type(v) is list else _value(c, k, v)


def _official(root: Any, budget: Budget) -> bool:
    """Whether :func:`_official_size` measured the tree within the budget."""
    return 0 <= _official_size(root, budget.limit) <= budget.limit


def _official_size(root: Any, limit: int) -> int:
    """Measure a tree of the official layout quickly, with its arrays put in place.

    A submission ``{str: plain, "results": {token: entry}}`` or a GT
    collection ``{token: entry}``, an entry ``{str: plain or frame}``, a frame
    ``{str: plain or list of plain}``, where "plain" is a leaf or a dict with
    string keys or list of leaves.

    Returns
    -------
    int
        The decoded size as :func:`~olv2bench.io.limits.check_decoded`
        measures it (shared parts once per reference): it accepts the tree
        as it is where that is within its limit. -1 for anything else
        (another layout, or more than ``limit``), which it then measures
        itself (the arrays put in place here are leaves to it).
    """
    if type(root) is not dict:
        return -1
    seen: Dict[int, int] = {}
    total = 16 * len(root)
    if "results" in root:
        frames = root["results"]
        if type(frames) is not dict:
            return -1
        for k, v in root.items():
            if type(k) is not str:
                return -1
            total += len(k)
            if v is not frames:
                got = _member(root, k, v, seen)
                if got < 0:
                    return -1
                total += got
        total += 16 * len(frames)
    else:
        frames = root
    for token, entry in frames.items():
        if type(token) is not tuple or len(token) != 3 or type(entry) is not dict or id(entry) in seen:
            return -1
        total += 24 + 16 * len(entry)
        for part in token:
            if type(part) is not str:
                return -1
            total += len(part)
        seen[id(entry)] = 0
        for k, frame in entry.items():
            if type(k) is not str:
                return -1
            total += len(k)
            if type(frame) is not dict:
                got = _member(entry, k, frame, seen)
                if got < 0:
                    return -1
                total += got
                continue
            if id(frame) in seen:
                return -1
            seen[id(frame)] = 0
            total += 16 * len(frame)
            for fk, fv in frame.items():
                if type(fk) is not str:
                    return -1
                total += len(fk)
                if type(fv) is list:
                    total += 8 * len(fv)
                    got = _alike(fv)
                    if got >= 0:
                        total += got
                        continue
                    for item in fv:
                        got = _plain(item, seen)
                        if got < 0:
                            return -1
                        total += got
                else:
                    got = _member(frame, fk, fv, seen)
                    if got < 0:
                        return -1
                    total += got
        if total > limit:
            return -1
    return total if total <= limit else -1


def _finish(obj: Any, budget: Budget) -> Any:
    """Measure the decoded tree and put the reconstructed arrays and dtypes in place."""
    if _official(obj, budget):
        return obj

    def resolve(x: Any) -> Tuple[Any, int]:
        if type(x) is _ArrayStub:
            if x.array is None:
                raise InputError("holds an array without its data")
            return x.array, int(x.array.size) * max(8, x.array.dtype.itemsize)
        if type(x) is _DtypeStub:
            return x.dtype, 8
        raise InputError(f"holds a {type(x).__name__}, which the format does not have")

    return check_decoded(obj, budget, resolve=resolve, placeholders=(_ArrayStub, _DtypeStub))


def _short(exc: BaseException) -> str:
    text = str(exc)
    return text if len(text) <= 160 else text[:157] + "..."


def decode(file: Any, size: int) -> Any:
    """Decode one pickle from ``file`` (``size`` bytes) and check the result.

    Returns
    -------
    object
        The decoded tree: dicts, lists, tuples, sets, strings, numbers,
        numpy arrays (read-only views of the file's bytes) and scalars.

    Raises
    ------
    InputError
        Empty, truncated, not a pickle, naming anything beyond what the
        official formats need, or decoding to more than its budget allows
        (without a source: the caller names the file).
    MemoryError
        The decoder needed more memory than the process may have.
    """
    if size == 0:
        raise InputError("the file is empty")
    budget = Budget(size)
    try:
        obj = RestrictedUnpickler(file, budget).load()
        return _finish(obj, budget)
    except InputError as err:
        raise InputError(f"not a loadable pickle: {err.message}") from None
    except Refused as exc:
        raise InputError(f"not a loadable pickle: {_short(exc)}") from None
    except EOFError:
        raise InputError("the file is truncated") from None
    except MemoryError:
        raise
    except RecursionError:
        raise InputError("not a loadable pickle: nested too deeply") from None
    except pickle.UnpicklingError as exc:
        if "truncated" in str(exc):
            raise InputError("the file is truncated") from None
        raise InputError(f"not a valid pickle ({_short(exc)})") from None
    except Exception as exc:  # any failure of a stranger's bytes is bad input
        raise InputError(f"not a valid pickle ({type(exc).__name__}: {_short(exc)})") from None


def plain_dtype(code: Any) -> np.dtype:
    """The dtype of ``code`` where the decoder admits it (plain numeric, bool, string), else :class:`Refused`."""
    return _plain_dtype(code)

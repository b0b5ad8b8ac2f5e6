"""The decoder's one-step array path (numpy's usual array state) builds exactly what its general path does.

Every input, well-formed or mutated byte by byte inside an array's opcodes,
must give the same tree (or the same refusal) with the fast path as with it
switched off, and the same values as numpy's own unpickling. Mutated bytes
are decoded in one subprocess under an address-space limit (CPython's
unpickler allocates what a mutated memo index says).
"""

import json
import pickle
import subprocess
import sys

import numpy as np
import pytest

from olv2bench.errors import InputError
from olv2bench.io import pickle_decode
from olv2bench.io.limits import Budget
from olv2bench.io.pickle_io import restricted_loads

DTYPES = ["<f4", "<f8", "<f2", "<i8", "<i4", "u1", "|b1", ">f4", "<U3", "|S2", "<c8"]


def _decode(data: bytes, fast: bool, monkeypatch):
    with monkeypatch.context() as m:
        if not fast:
            m.setattr(pickle_decode, "_PLAIN_KINDS", frozenset())  # every array takes the general path
        try:
            return ("ok", pickle_decode.decode(__import__("io").BytesIO(data), len(data)))
        except InputError as err:
            return ("refused", str(err))


def _same(a, b, writeable=False) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k], writeable) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y, writeable) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return (a.dtype == b.dtype and a.shape == b.shape and a.tobytes("A") == b.tobytes("A")
                and a.flags.c_contiguous == b.flags.c_contiguous and a.flags.f_contiguous == b.flags.f_contiguous
                and (not writeable or b.flags.writeable))
    if isinstance(a, float) and a != a:
        return b != b
    return a == b


def _array(rng, dtype: str, shape, fortran: bool) -> np.ndarray:
    raw = rng.integers(0, 256, int(np.prod(shape)) * np.dtype(dtype).itemsize, dtype=np.uint8).tobytes()
    if dtype.endswith("U3"):
        arr = np.array(["ab", "x", ""] * int(np.prod(shape)))[: int(np.prod(shape))].astype(dtype).reshape(shape)
    elif dtype == "|b1":
        arr = (np.frombuffer(raw, np.uint8) > 127).reshape(shape)
    else:
        arr = np.frombuffer(raw, dtype=dtype).reshape(shape).copy()
    return np.asfortranarray(arr) if fortran else arr


def _tree(rng, n: int):
    out = []
    for i in range(n):
        dtype = DTYPES[int(rng.integers(len(DTYPES)))]
        ndim = int(rng.integers(0, 5))
        shape = tuple(int(rng.choice([0, 1, 2, 3, 10, 300])) for _ in range(ndim))
        if int(np.prod(shape)) > 4000:
            shape = shape[:1]
        fortran = ndim > 1 and bool(rng.integers(2))
        out.append({"id": i, "points": _array(rng, dtype, shape, fortran), "confidence": float(rng.random())})
    return {"lanes": out, "shared": out[:3]}


@pytest.mark.parametrize("protocol", [2, 4, 5])
@pytest.mark.parametrize("seed", range(6))
def test_fast_path_decodes_as_the_general_path(protocol, seed, monkeypatch):
    tree = _tree(np.random.default_rng(seed), 60)
    data = pickle.dumps(tree, protocol=protocol)
    fast, slow = _decode(data, True, monkeypatch), _decode(data, False, monkeypatch)
    assert fast[0] == slow[0] == "ok"
    assert _same(fast[1], slow[1])
    # What the worker hands back is the same, in writeable arrays of the caller's own.
    assert _same(fast[1], restricted_loads(data), writeable=True)
    # numpy's own unpickling gives the same values (in native byte order).
    for ours, theirs in zip(fast[1]["lanes"], pickle.loads(data)["lanes"]):
        a, b = ours["points"], theirs["points"]
        assert a.shape == b.shape and a.dtype.newbyteorder("<") == b.dtype.newbyteorder("<")
        assert a.astype(b.dtype).tobytes() == b.tobytes()


def test_fast_path_is_taken_for_numpy_arrays(monkeypatch):
    general = []
    original = pickle_decode._make_array
    monkeypatch.setattr(pickle_decode, "_make_array", lambda *a: general.append(1) or original(*a))
    arrays = [np.arange(30, dtype=np.float32).reshape(10, 3) + i for i in range(50)]
    data = pickle.dumps(arrays, protocol=4)
    out = pickle_decode.decode(__import__("io").BytesIO(data), len(data))
    assert all(np.array_equal(a, b) for a, b in zip(arrays, out))
    assert not general  # every one of them took the fast path


def _mutations():
    """A pickle of a few arrays (its byte positions inside their opcodes are mutated)."""
    arrays = [np.arange(6, dtype="<f4").reshape(2, 3), np.arange(6, dtype="<f4").reshape(3, 2),
              np.ones((2, 2), dtype="<f8"), np.arange(4, dtype="<i8")]
    return pickle.dumps({"a": arrays, "b": [np.zeros((1, 3), "<f4")] * 2}, protocol=4)


_CONFINED = r"""
import io, json, resource, sys
resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))
import numpy as np
from olv2bench.errors import InputError
from olv2bench.io import pickle_decode

def outcome(data):
    try:
        tree = pickle_decode.decode(io.BytesIO(data), len(data))
    except InputError as err:
        return ["refused", str(err)]
    except MemoryError:
        return ["memory", ""]
    return ["ok", repr(tree) + repr([(a.dtype.str, a.flags.f_contiguous) for v in tree.values() for a in v
                                     if isinstance(a, np.ndarray)] if isinstance(tree, dict) else [])]

for line in sys.stdin:
    data = bytes.fromhex(line.strip())
    fast = outcome(data)
    pickle_decode._PLAIN_KINDS = frozenset()
    slow = outcome(data)
    pickle_decode._PLAIN_KINDS = frozenset("fiucS")
    print(json.dumps([fast, slow]), flush=True)
"""


@pytest.mark.fuzz
def test_mutated_array_opcodes_refused_or_accepted_alike():
    base = _mutations()
    rng = np.random.default_rng(7)
    inputs = []
    for _ in range(400):
        pos, value = int(rng.integers(len(base))), int(rng.integers(256))
        inputs.append(base[:pos] + bytes([value]) + base[pos + 1:])
    proc = subprocess.run([sys.executable, "-c", _CONFINED], input="\n".join(d.hex() for d in inputs),
                          capture_output=True, text=True, timeout=300)
    results = [json.loads(line) for line in proc.stdout.splitlines()]
    assert proc.returncode == 0 and len(results) == len(inputs), proc.stderr[-2000:]
    for (fast, slow), data in zip(results, inputs):
        assert fast == slow, data.hex()
    assert {r[0][0] for r in results} >= {"ok", "refused"}


def test_budget_is_charged_on_the_fast_path():
    data = pickle.dumps([np.zeros((100, 3), np.float32)] * 1 + [np.ones((100, 3), np.float32) for _ in range(5)],
                        protocol=4)
    budget = Budget(len(data))
    pickle_decode.RestrictedUnpickler(__import__("io").BytesIO(data), budget).load()
    assert budget.used == 6 * 1200


def test_official_layout_is_measured_as_check_decoded_measures_it():
    """The quick measure of the official layout is check_decoded's, to the byte: accepted at that size, refused
    one byte below (every fixture pickle of the official layout; the others take check_decoded itself)."""
    import glob
    import os

    from conftest import ROOT

    from olv2bench.io.limits import check_decoded

    checked = 0
    for path in sorted(glob.glob(str(ROOT / "fixtures" / "*" / "*" / "*.pkl"))):
        budget = Budget(os.path.getsize(path))
        with open(path, "rb") as fh:  # fixtures of this repository
            tree = pickle_decode.RestrictedUnpickler(fh, budget).load()
        size = pickle_decode._official_size(tree, 1 << 60)
        if size < 0:
            continue
        budget.limit = size
        check_decoded(tree, budget)
        budget.limit = size - 1
        with pytest.raises(InputError, match="decodes to more"):
            check_decoded(tree, budget)
        checked += 1
    assert checked >= 100


def _lists_of_items():
    """Frame lists whose items the measure reads a key at a time, or (unlike items) one at a time."""
    a = np.zeros((3, 3), np.float32)
    shared = {"id": 1, "points": a, "confidence": 0.5}
    yield [{"id": i, "points": a + i, "confidence": 0.5} for i in range(4)]
    yield [shared, shared, {"id": 2, "points": a, "confidence": 0.5}]
    yield [{"id": "x" * i, "points": a, "flag": None, "ok": True} for i in range(3)]
    yield [{"id": 2 ** 70, "points": a}, {"id": 1, "points": a}]  # a 71-bit int
    yield [{"id": 1, "points": a}, {"points": a, "id": 2}]  # another key order
    yield [{"id": 1, "points": a}, {"id": 1.5, "points": a}]  # mixed kinds under one key (ints and floats)
    # numpy's scalars among Python's (confidences of np.float32, ids of np.int64), and those charged otherwise
    yield [{"id": i, "points": a, "confidence": np.float32(0.5) if i % 2 else 0.25} for i in range(4)]
    yield [{"id": np.int64(i), "points": a, "confidence": np.float16(i), "flag": np.bool_(i)} for i in range(3)]
    yield [{"id": 2 ** 70, "points": a}, {"id": 1.5, "points": a}]  # a 71-bit int among floats
    yield [{"id": 1, "points": a, "confidence": np.complex64(1)}, {"id": 2, "points": a, "confidence": 0.5}]
    yield [{"id": np.str_("abcdefghijk"), "points": a}, {"id": 2, "points": a}]
    yield [{"id": 1, "points": np.zeros(2, "<U9")}, {"id": 2, "points": np.zeros(2, "<U9")}]  # 36-byte items
    yield [{"id": 1, "points": np.zeros(2, np.complex128)}]
    yield [{"id": 1, "points": a}, [1, 2]]


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_frame_lists_are_measured_as_check_decoded_measures_them(protocol):
    """The measure of a frame's list, a key at a time (where it takes the list) or an item at a time, equals
    check_decoded's, to the byte."""
    from olv2bench.io.limits import check_decoded

    for items in _lists_of_items():
        data = pickle.dumps({"results": {("a", "b", "c"): {"predictions": {"lane_centerline": items}}}}, protocol)
        budget = Budget(len(data))
        tree = pickle_decode.RestrictedUnpickler(__import__("io").BytesIO(data), budget).load()
        size = pickle_decode._official_size(tree, 1 << 60)
        assert size > 0
        budget.limit = size
        check_decoded(tree, budget)
        budget.limit = size - 1
        with pytest.raises(InputError, match="decodes to more"):
            check_decoded(tree, budget)

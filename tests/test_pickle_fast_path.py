"""The restricted unpickler's one-step array path decodes exactly what the opcode-by-opcode path does.

Every input, well-formed or mutated byte by byte inside an array's opcodes,
must give the same tree (or the same refusal) with the fast path as with it
switched off.
"""

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from olv2bench.errors import InputError
from olv2bench.io import pickle_io
from olv2bench.io.pickle_io import RestrictedUnpickler, restricted_loads

DTYPES = ["<f4", "<f8", "<f2", "<i8", "<i4", "u1", "|b1", ">f4", "<U3", "|S2", "<c8"]


def _outcome(data: bytes, fast: bool, monkeypatch):
    with monkeypatch.context() as m:
        if not fast:
            m.setattr(RestrictedUnpickler, "_fast_array", lambda self, data, pos: 0)
        try:
            return ("ok", restricted_loads(data))
        except InputError as err:
            return ("refused", str(err))


def _same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return (a.dtype == b.dtype and a.shape == b.shape and a.tobytes("A") == b.tobytes("A")
                and a.flags.c_contiguous == b.flags.c_contiguous and a.flags.f_contiguous == b.flags.f_contiguous
                and a.flags.writeable and b.flags.writeable)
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
def test_fast_path_decodes_as_opcode_by_opcode(protocol, seed, monkeypatch):
    tree = _tree(np.random.default_rng(seed), 60)
    data = pickle.dumps(tree, protocol=protocol)
    fast, slow = _outcome(data, True, monkeypatch), _outcome(data, False, monkeypatch)
    assert fast[0] == slow[0] == "ok"
    assert _same(fast[1], slow[1])
    # numpy's own unpickling gives the same values (in native byte order).
    for ours, theirs in zip(fast[1]["lanes"], pickle.loads(data)["lanes"]):
        a, b = ours["points"], theirs["points"]
        assert a.shape == b.shape and a.dtype.newbyteorder("<") == b.dtype.newbyteorder("<")
        assert a.astype(b.dtype).tobytes() == b.tobytes()


def test_fast_path_is_taken_for_numpy_arrays(monkeypatch):
    taken = []
    original = RestrictedUnpickler._fast_array

    def counting(self, data, pos):
        after = original(self, data, pos)
        taken.append(bool(after))
        return after

    monkeypatch.setattr(RestrictedUnpickler, "_fast_array", counting)
    arrays = [np.arange(30, dtype=np.float32).reshape(10, 3) + i for i in range(50)]
    out = restricted_loads(pickle.dumps(arrays, protocol=4))
    assert all(np.array_equal(a, b) for a, b in zip(arrays, out))
    assert sum(taken) >= 48  # all but the first of a dtype


def _mutations():
    """A pickle of a few arrays and byte positions inside their opcodes."""
    arrays = [np.arange(6, dtype="<f4").reshape(2, 3), np.arange(6, dtype="<f4").reshape(3, 2),
              np.ones((2, 2), dtype="<f8"), np.arange(4, dtype="<i8")]
    data = pickle.dumps({"a": arrays, "b": [np.zeros((1, 3), "<f4")] * 2}, protocol=4)
    return data


@settings(max_examples=400, deadline=None)
@given(st.data())
def test_mutated_array_opcodes_refused_or_accepted_alike(data):
    base = _mutations()
    pos = data.draw(st.integers(0, len(base) - 1))
    value = data.draw(st.integers(0, 255))
    mutated = base[:pos] + bytes([value]) + base[pos + 1:]
    with pytest.MonkeyPatch.context() as mp:
        fast = _outcome(mutated, True, mp)
        slow = _outcome(mutated, False, mp)
    assert fast[0] == slow[0]
    if fast[0] == "ok":
        assert _same(fast[1], slow[1])
    else:
        assert fast[1] == slow[1]


def test_budget_is_charged_on_the_fast_path(monkeypatch):
    data = pickle.dumps([np.zeros((100, 3), np.float32)] * 1 + [np.ones((100, 3), np.float32) for _ in range(5)],
                        protocol=4)
    charged = []
    original = pickle_io.Budget.charge

    def charge(self, nbytes, what="data"):
        charged.append((nbytes, what))
        return original(self, nbytes, what)

    monkeypatch.setattr(pickle_io.Budget, "charge", charge)
    restricted_loads(data)
    assert sum(n for n, what in charged if what == "array data") == 6 * 1200

"""Kit order: the vectorised introsort against the transcription and numpy 1.2x."""

import numpy as np
import pytest
from conftest import examples
from hypothesis import given, settings
from hypothesis import strategies as st

from olv2bench.metrics import kitsort

NUMPY_IS_KIT = kitsort._NUMPY_IS_KIT


def _killer(n):
    """Musser's median-of-3 killer: drives the introsort into its heapsort."""
    k = n // 2
    a = np.zeros(n)
    for i in range(1, k + 1):
        if i % 2:
            a[i - 1] = i
            a[i] = k + i
        a[k + i - 1] = 2 * i
    return a


ARRAYS = [
    np.zeros(40),
    np.arange(100.0),
    np.arange(100.0)[::-1].copy(),
    np.round(np.random.default_rng(1).random(3000), 1),
    np.random.default_rng(2).integers(0, 3, 500).astype(np.float16),
    np.floor(_killer(4096) / 3),
    np.concatenate([np.arange(60.0), np.arange(60.0)[::-1]]),
]


@pytest.mark.parametrize("values", ARRAYS, ids=range(len(ARRAYS)))
def test_segmented_equals_reference(values):
    ref = kitsort.reference_argsort(values)
    seg = kitsort.segmented_argsort(values, np.array([0, len(values)]))
    assert np.array_equal(ref, seg)
    assert np.array_equal(kitsort.argsort(values), ref)


@pytest.mark.skipif(not NUMPY_IS_KIT, reason="needs numpy < 1.24, whose argsort is the kit order")
@pytest.mark.parametrize("values", ARRAYS, ids=range(len(ARRAYS)))
def test_reference_equals_numpy_1_2x(values):
    assert np.array_equal(kitsort.reference_argsort(values), np.argsort(values))


def test_the_killer_reaches_the_heapsort(monkeypatch):
    calls = []
    real = kitsort._heapsort_inplace
    monkeypatch.setattr(kitsort, "_heapsort_inplace", lambda *a: calls.append(a) or real(*a))
    v = np.floor(_killer(4096) / 3)  # ties keep the vectorised sort on the introsort path
    assert np.array_equal(kitsort.segmented_argsort(v, np.array([0, len(v)])), kitsort.reference_argsort(v))
    assert calls


@settings(max_examples=examples(150), deadline=None)
@given(st.lists(st.lists(st.sampled_from([0.0, 0.1, 0.5, 0.5, 1.0, -1.0, float("nan")]), min_size=0, max_size=90),
                min_size=1, max_size=6))
def test_segmented_many_arrays(parts):
    vals = np.concatenate([np.asarray(p, dtype=np.float64) for p in parts]) if parts else np.zeros(0)
    offs = np.concatenate([[0], np.cumsum([len(p) for p in parts])])
    got = kitsort.segmented_argsort(vals, offs)
    for i, p in enumerate(parts):
        exp = kitsort.reference_argsort(np.asarray(p, dtype=np.float64)) + offs[i]
        assert np.array_equal(got[offs[i]:offs[i + 1]], exp)


def test_stable_keeps_input_order_of_ties():
    v = np.array([1.0, 0.0, 1.0, 0.0] * 10)
    order = kitsort.argsort(v, kitsort.TieOrder.STABLE)
    assert list(order[:20]) == list(range(1, 40, 2))


def test_count_tied():
    assert kitsort.count_tied([0.1, 0.2, 0.2, 0.3, 0.3, 0.3]) == 5
    assert kitsort.count_tied([0.1]) == 0

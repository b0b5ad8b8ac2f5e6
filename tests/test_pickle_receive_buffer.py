"""The buffer a large payload is read into from the worker's pipe: an anonymous mapping, the same frames."""

import mmap
import os
import pickle
import warnings

import numpy as np
import pytest
from conftest import case_paths

from olv2bench.io import pickle_io, pickle_worker

CL_PRED, _ = case_paths("public-edge-f0")


def _read(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return pickle_io.load_predictions(path)


def _base(a):
    while isinstance(a, np.ndarray) and a.base is not None:
        a = a.base
    return a.obj if isinstance(a, memoryview) else a


def test_a_payload_read_into_an_anonymous_mapping_gives_the_same_frames(tmp_path, monkeypatch):
    path = str(tmp_path / "pred.pkl")
    with open(CL_PRED, "rb") as fh:
        data = pickle.load(fh)
    with open(path, "wb") as fh:
        pickle.dump(data, fh, protocol=4)
    monkeypatch.setattr(pickle_worker, "MEMFD_MAX_BYTES", 0)  # the payload on the pipe
    monkeypatch.setattr(pickle_worker, "ANONYMOUS_MIN_BYTES", 1 << 40)
    heap = _read(path)
    monkeypatch.setattr(pickle_worker, "ANONYMOUS_MIN_BYTES", 0)
    mapped = _read(path)
    first = next(iter(mapped.frames.values()))
    assert isinstance(_base(first.lanes.xyz), mmap.mmap) and not isinstance(
        _base(next(iter(heap.frames.values())).lanes.xyz), mmap.mmap)
    assert first.lanes.xyz.flags.writeable
    first.lanes.xyz[0, 0] += 0.0
    assert list(mapped.frames) == list(heap.frames)
    for token, f in heap.frames.items():
        assert repr(mapped.frames[token]) == repr(f)


def test_the_receiving_buffer_is_zeroed_writable_and_falls_back_to_numpy(monkeypatch):
    got = pickle_worker._receiving_buffer(pickle_worker.ANONYMOUS_MIN_BYTES)
    assert got.dtype == np.uint8 and len(got) == pickle_worker.ANONYMOUS_MIN_BYTES and got.flags.writeable
    assert isinstance(_base(got), mmap.mmap) and not got.any()
    small = pickle_worker._receiving_buffer(10)
    assert len(small) == 10 and not isinstance(_base(small), mmap.mmap)

    def refuse(*args, **kwargs):
        raise OSError(12, os.strerror(12))

    monkeypatch.setattr(mmap, "mmap", refuse)
    fallback = pickle_worker._receiving_buffer(pickle_worker.ANONYMOUS_MIN_BYTES)
    assert len(fallback) == pickle_worker.ANONYMOUS_MIN_BYTES and fallback.flags.writeable


@pytest.mark.parametrize("n", [0, 1, 4 << 20])
def test_the_receiving_buffer_has_the_length_asked(n):
    assert len(pickle_worker._receiving_buffer(n)) == n

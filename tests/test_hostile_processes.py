"""The process machinery around the pickle decoder and the F-score worker in a hostile environment: no shared
memory for the worker's claim, a worker stopped from outside, a parent killed while its early decodings run.

Each was a defect (a traceback or exit 2 where a number was there to compute, a parent waiting forever, a process
left behind).
"""

import multiprocessing
import multiprocessing.heap
import multiprocessing.synchronize  # noqa: F401  (reads SemLock's constants at import)
import os
import warnings

import pytest
from conftest import METRICS, case_paths

import olv2bench
from olv2bench import parallel

needs_fork = pytest.mark.skipif(parallel.usable_cpus() < 2 or not hasattr(os, "fork"),
                                reason="one CPU or no fork: the F-score is never computed aside")


def _scored(gt, pred):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)
        r = olv2bench.evaluate(gt, pred)
    return {m: r[m] for m in (*METRICS, "F_score")}, r.fscore_counts


def _in_process(monkeypatch, gt, pred):
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", None)
    return _scored(gt, pred)


@needs_fork
@pytest.mark.parametrize("how", ["no /dev/shm", "no semaphores"])
def test_fscore_aside_without_shared_memory_gives_the_number(monkeypatch, how):
    """Where multiprocessing has no shared memory (a missing, full or read-only /dev/shm) or no semaphores (AWS
    Lambda: ENOSYS) for the worker's chunk claim, the F-score is computed in process: the same numbers (it was
    an OSError out of ``evaluate``, exit 2 "/dev/shm/pym-...: Read-only file system" on the command line)."""
    pred, gt = case_paths("public-ties")
    want = _in_process(monkeypatch, gt, pred)
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", 1)
    monkeypatch.setattr(parallel, "_ASIDE_CHUNK", 2)
    if how == "no /dev/shm":
        monkeypatch.setattr(multiprocessing.heap.BufferWrapper, "_heap", multiprocessing.heap.Heap())
        monkeypatch.setattr(multiprocessing.heap.Arena, "_dir_candidates", ["/nonexistent/dev/shm"])
    else:
        import _multiprocessing

        def refused(*args, **kwargs):
            raise OSError(38, "Function not implemented")

        monkeypatch.setattr(_multiprocessing, "SemLock", refused)
    assert _scored(gt, pred) == want
    assert multiprocessing.active_children() == []


def _alarm(seconds, why):
    import signal

    def fail(*args):
        raise AssertionError(why)

    signal.signal(signal.SIGALRM, fail)
    signal.alarm(seconds)


def _no_alarm():
    import signal

    signal.alarm(0)
    signal.signal(signal.SIGALRM, signal.SIG_DFL)


@needs_fork
@pytest.mark.parametrize("holding", [False, True], ids=["idle", "holding the claim's lock"])
def test_fscore_aside_worker_stopped_from_outside_changes_nothing(monkeypatch, holding):
    """A worker stopped (SIGSTOP, a debugger's stop) never sends its counts nor releases the claim's lock: the parent,
    done with its own metrics, kills it and computes the rest itself, the same numbers (it waited forever: in
    ``recv`` for the counts, or for the lock)."""
    import signal

    pred, gt = case_paths("public-ties")
    want = _in_process(monkeypatch, gt, pred)
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", 1)
    monkeypatch.setattr(parallel, "_ASIDE_CHUNK", 2)

    def stopped(chunks, claim, out):
        if holding:
            claim.get_lock().acquire()
        os.kill(os.getpid(), signal.SIGSTOP)
        os._exit(3)  # (never reached: the parent kills it)

    monkeypatch.setattr(parallel, "_aside_loop", stopped)
    _alarm(60, "the parent waited forever for a stopped F-score worker")
    try:
        got = _scored(gt, pred)
    finally:
        _no_alarm()
    assert got == want
    assert multiprocessing.active_children() == []

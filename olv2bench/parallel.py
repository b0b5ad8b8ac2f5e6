"""Frame evidence for many frames, in one process or spread over several."""

from __future__ import annotations

import os
from typing import Any, Callable, List, Optional, Sequence, Tuple

from .config import Breakdowns, EvalConfig, Protocol
from .constants import JOBS_PER_CPU
from .errors import InputError
from .frames.tasks import DEFAULT_TASK
from .tasks import task_spec

__all__ = ["evidence_for_pairs", "check_jobs", "usable_cpus", "JOBS_PER_CPU"]


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity where the OS tells it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def check_jobs(jobs: object) -> int:
    """``jobs`` if it is a usable number of processes.

    Raises
    ------
    InputError
        Not a positive integer, or more than :data:`JOBS_PER_CPU` per usable CPU.
    """
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise InputError(f"{{option}} must be a positive integer, got {jobs!r:.40}", option="jobs")
    cpus = usable_cpus()
    if jobs > JOBS_PER_CPU * cpus:
        raise InputError(
            f"{{option}} is more than {JOBS_PER_CPU} processes per CPU (this machine lets olv2bench use {cpus}, "
            f"so at most {JOBS_PER_CPU * cpus}): scoring is CPU-bound, and more processes only add start-up time "
            "and memory",
            option=f"jobs={jobs}",
        )
    return jobs


#: Frames whose lane pairs are batched together in the geometry.
_BATCH = 64


#: The frames a forked worker reads (inherited from the parent, never pickled).
_FORKED: Optional[Sequence[Tuple[Any, Any]]] = None


_Args = Tuple[Sequence[Tuple[Any, Any]], EvalConfig, Tuple[Protocol, ...], Optional[Breakdowns], str]


def _forked_chunk(args: Tuple[int, int, EvalConfig, Tuple[Protocol, ...], Optional[Breakdowns], str]) -> List[Any]:
    lo, hi, config, protocols, breakdowns, task = args
    if _FORKED is None:  # the parent sets it before forking
        raise RuntimeError("worker started without the parent's frames")
    return _chunk_evidence((_FORKED[lo:hi], config, protocols, breakdowns, task))


def _chunk_evidence(args: _Args) -> List[Any]:
    pairs, config, protocols, breakdowns, task = args
    return _batched(pairs, config, protocols, None, breakdowns, task)


def _batched(
    pairs: Sequence[Tuple[Any, Any]],
    config: EvalConfig,
    protocols: Tuple[Protocol, ...],
    progress: Optional[Callable[[int, int], None]],
    breakdowns: Optional[Breakdowns] = None,
    task: str = DEFAULT_TASK,
) -> List[Any]:
    spec = task_spec(task)
    out: List[Any] = []
    for lo in range(0, len(pairs), _BATCH):
        out.extend(spec.evidence(pairs[lo : lo + _BATCH], config, protocols, breakdowns=breakdowns))
        if progress is not None:
            progress(len(out), len(pairs))
    return out


def evidence_for_pairs(
    pairs: Sequence[Tuple[Any, Any]],
    config: EvalConfig,
    protocols: Tuple[Protocol, ...],
    jobs: int = 1,
    progress: Optional[Callable[[int, int], None]] = None,
    breakdowns: Optional[Breakdowns] = None,
    task: str = DEFAULT_TASK,
) -> List[Any]:
    """Evidence of every ``(gt, pred)`` pair (frames of ``task``), in the order given.

    With ``jobs > 1`` the frames are cut into contiguous chunks scored by
    worker processes; the evidence of a frame does not depend on any other
    frame, so the result is identical to ``jobs=1``. ``progress(done, total)``
    is called as frames are done (by batch, or by chunk with several jobs).
    """
    check_jobs(jobs)
    if jobs == 1 or len(pairs) < 2:
        return _batched(pairs, config, protocols, progress, breakdowns, task)
    n_chunks = min(len(pairs), jobs * 4)
    size = -(-len(pairs) // n_chunks)
    bounds = [(i, min(i + size, len(pairs))) for i in range(0, len(pairs), size)]
    import concurrent.futures  # only with jobs > 1: keeps start-up short
    import multiprocessing

    global _FORKED
    if "fork" in multiprocessing.get_all_start_methods():
        # Workers inherit the frames; only their ranges and the evidence cross processes.
        _FORKED = pairs
        try:
            ctx = multiprocessing.get_context("fork")
            with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
                parts = _collect(pool.map(_forked_chunk, [(lo, hi, config, protocols, breakdowns, task)
                                                          for lo, hi in bounds]),
                                 len(pairs), progress)
        finally:
            _FORKED = None
    else:
        spawn = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=spawn) as pool:
            parts = _collect(pool.map(_chunk_evidence, [(pairs[lo:hi], config, protocols, breakdowns, task)
                                                        for lo, hi in bounds]),
                             len(pairs), progress)
    return [ev for part in parts for ev in part]


def _collect(parts, total: int, progress: Optional[Callable[[int, int], None]]) -> List[List[Any]]:
    """The workers' results in order, reporting progress as each arrives."""
    out: List[List[Any]] = []
    done = 0
    for part in parts:
        out.append(part)
        done += len(part)
        if progress is not None:
            progress(done, total)
    return out

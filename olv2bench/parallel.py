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
        if _fscore_aside(pairs, config, task):
            return _with_fscore_aside(pairs, config, protocols, progress, breakdowns, task)
        return _batched(pairs, config, protocols, progress, breakdowns, task)
    n_chunks = min(len(pairs), jobs * 4)
    size = -(-len(pairs) // n_chunks)
    bounds = [(i, min(i + size, len(pairs))) for i in range(0, len(pairs), size)]
    import concurrent.futures  # only with jobs > 1: keeps start-up short
    import multiprocessing

    from .orphans import die_with_parent  # each worker's first call: none outlives this process, however killed

    global _FORKED
    if "fork" in multiprocessing.get_all_start_methods():
        # Workers inherit the frames; only their ranges and the evidence cross processes.
        _FORKED = pairs
        try:
            ctx = multiprocessing.get_context("fork")
            with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=die_with_parent,
                                                        initargs=(os.getpid(),)) as pool:
                parts = _collect(pool.map(_forked_chunk, [(lo, hi, config, protocols, breakdowns, task)
                                                          for lo, hi in bounds]),
                                 len(pairs), progress)
        finally:
            _FORKED = None
    else:
        spawn = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=spawn, initializer=die_with_parent,
                                                    initargs=(os.getpid(),)) as pool:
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


# -- one process: the F-score beside the rest ------------------------------------------------------------------

#: Least F-score work (GT x predicted lanes, summed over the frames) for which one process (``jobs=1``) computes
#: the F-score in a second, forked process while it computes the other metrics; None: never. Below it, in process:
#: the fork and the worker's start would take a good part of what a small run's F-score costs (not tuned finer
#: than this). perf-100 is 0.66 million pairs (its default score 1.59 s -> 1.38 s, medians of 5
#: whole processes on an idle 2-core machine), the validation set about 31 million (where numba is installed, the
#: compiled kernels are loaded before the fork from 1 million pairs on: see :func:`olv2bench.metrics.fscore.prepare`).
FSCORE_ASIDE_PAIRS: Optional[int] = 200_000
#: Frames an F-score chunk holds (the parent takes chunks from the end once its own metrics are done; on an
#: error or interrupt it kills the worker at once).
_ASIDE_CHUNK = 64
#: Runs of fewer than ``_ASIDE_CHUNKS`` full chunks are cut into ``_ASIDE_CHUNKS`` chunks (of at least
#: ``_ASIDE_MIN_CHUNK`` frames), so that both processes end at about the same time.
_ASIDE_MIN_CHUNK = 4
_ASIDE_CHUNKS = 16


def _fscore_aside(pairs: Sequence[Tuple[Any, Any]], config: EvalConfig, task: str) -> bool:
    """Whether to compute the F-score of ``pairs`` beside the other metrics (in a forked process)."""
    if not (config.f_score and task_spec(task).f_score and FSCORE_ASIDE_PAIRS is not None):
        return False
    import multiprocessing

    if usable_cpus() < 2 or "fork" not in multiprocessing.get_all_start_methods() or not _one_thread():
        return False
    if multiprocessing.current_process().daemon:  # a Pool's or a DataLoader's worker may have no children
        return False
    import signal

    if signal.getsignal(signal.SIGCHLD) == signal.SIG_IGN:  # the kernel reaps children unseen: multiprocessing
        return False  # would count the worker as running for ever (and signal its pid, by then another's, at exit)
    from .frames.frame import Frame

    if not all(isinstance(gt, Frame) and isinstance(pred, Frame) for gt, pred in pairs):  # what metrics.fscore reads
        return False
    if _pair_work(pairs) < FSCORE_ASIDE_PAIRS:
        return False
    from .metrics import fscore

    return fscore.scipy_available()


def _pair_work(pairs: Sequence[Tuple[Any, Any]]) -> int:
    """The F-score's work: GT x predicted lanes, summed over the frames."""
    return sum(gt.num_lanes * pred.num_lanes for gt, pred in pairs)


def _one_thread() -> bool:
    """Whether this process runs no Python thread but its main one: a process with others (a training loop's
    loader or logging threads) is not forked unasked, since a lock such a thread holds at the fork stays held in
    the child. Native pools (pyarrow's, BLAS's) wait idle and mend themselves after a fork, as for ``jobs``."""
    import threading

    return threading.active_count() == 1


def _aside_worker(parent: int) -> None:
    """A forked F-score worker leaves Ctrl-C to its parent (which stops it) and dies with it (where the parent is
    killed: :func:`~olv2bench.orphans.die_with_parent`)."""
    import signal

    from .orphans import die_with_parent

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent)


def _aside_loop(chunks: Sequence[Tuple[int, int]], claim: Any, out: Any) -> None:
    """The forked worker's loop: claim the next chunk from the front until the chunks meet the parent's from the
    back, then send all its counts at once (sent as they came, they would fill the pipe while the parent is busy);
    any failure ends it quietly (the parent computes what it did not send)."""
    from .metrics import fscore

    done = []
    try:
        while True:
            with claim.get_lock():
                k = claim[0]
                if k >= claim[1]:
                    break
                claim[0] = k + 1
            lo, hi = chunks[k]
            done.append((k, fscore.frames_counts(_FORKED[lo:hi])))  # type: ignore[index]  # set before the fork
        out.send(done)
    except BaseException:  # noqa: BLE001 - the parent redoes the chunks, and meets any real error itself
        pass
    finally:
        out.close()


def _with_fscore_aside(
    pairs: Sequence[Tuple[Any, Any]],
    config: EvalConfig,
    protocols: Tuple[Protocol, ...],
    progress: Optional[Callable[[int, int], None]],
    breakdowns: Optional[Breakdowns],
    task: str,
) -> List[Any]:
    """:func:`_batched`'s evidence, its F-score counts computed by a forked worker from the first frames on while
    this process computes the other metrics, then by this process from the last frames back to where the worker
    is. Every frame's counts are computed alone, so they are those of :func:`_batched`. The worker only helps:
    what it does not send (it failed, or could not start) is computed here; it is killed on any error or
    interrupt here and dies with this process."""
    import dataclasses
    import multiprocessing

    from .metrics import fscore
    from .orphans import stopped

    global _FORKED
    fscore.prepare(_pair_work(pairs))  # loaded once, for both processes
    size = min(_ASIDE_CHUNK, max(_ASIDE_MIN_CHUNK, len(pairs) // _ASIDE_CHUNKS))
    chunks = [(lo, min(lo + size, len(pairs))) for lo in range(0, len(pairs), size)]
    counts: List[Optional[List[Any]]] = [None] * len(chunks)
    ctx = multiprocessing.get_context("fork")
    try:
        claim = ctx.Array("q", [0, len(chunks)])  # [next chunk from the front, first chunk taken from the back]
        receive, send = ctx.Pipe(duplex=False)
    except (OSError, ImportError):  # no shared memory or semaphores (a missing, full or read-only /dev/shm): here
        return _batched(pairs, config, protocols, progress, breakdowns, task)
    worker = None
    _FORKED = pairs
    try:
        started = ctx.Process(target=_aside_main, args=(os.getpid(), chunks, claim, send), daemon=True)
        if _started(started):  # else no process or descriptor left (limits): everything here
            worker = started
        send.close()
        evidence = _batched(pairs, dataclasses.replace(config, f_score=False), protocols, progress, breakdowns,
                            task)
        while True:
            k = _claim_from_back(claim, worker)
            if k is None:
                break
            counts[k] = fscore.frames_counts(pairs[chunks[k][0] : chunks[k][1]])
        if worker is not None:
            try:
                while not receive.poll(0.5):  # (its counts, or the end of its pipe)
                    if stopped(worker.pid):  # SIGSTOP, a debugger: it would never send them; the rest here
                        worker.kill()
                for k, got in receive.recv():
                    counts[k] = got
            except (EOFError, OSError):  # the worker ended without sending them
                pass
        for k, c in enumerate(counts):
            if c is None:
                counts[k] = fscore.frames_counts(pairs[chunks[k][0] : chunks[k][1]])
    finally:
        _FORKED = None
        receive.close()
        if worker is not None:
            if worker.is_alive():
                worker.kill()
            worker.join()
    flat = [c for part in counts for c in (part or ())]
    return [dataclasses.replace(ev, fscore=c) for ev, c in zip(evidence, flat)]


def _started(process: Any) -> bool:
    """Start ``process`` (multiprocessing's fork); False where it could not start (no process or descriptor left),
    with the pipes multiprocessing made for it closed (it leaves them open where the second pipe or the fork
    fails: 2 or 4 descriptors lost at each try). (``os.pipe`` is wrapped meanwhile, which no other thread sees:
    :func:`_fscore_aside` forks only a process that runs no Python thread but this one, :func:`_one_thread`; the
    forked child keeps the wrapper, which only records.)"""
    made: List[int] = []
    pipe = os.pipe

    def recorded() -> Tuple[int, int]:
        fds = pipe()
        made.extend(fds)
        return fds

    os.pipe = recorded
    try:
        process.start()
        return True
    except OSError:
        for fd in made:
            try:
                os.close(fd)
            except OSError:
                pass
        return False
    finally:
        os.pipe = pipe


def _claim_from_back(claim: Any, worker: Any) -> Optional[int]:
    """The next chunk this process takes from the back (None: the two have met). A worker that died holding the
    claim's lock (killed from outside), or is stopped (then killed here), never releases it: once it is dead nobody
    else writes the claim, so it is read without the lock."""
    from .orphans import stopped

    lock = claim.get_lock()
    held = lock.acquire(False)
    while not held and worker is not None and worker.is_alive():
        if stopped(worker.pid):  # it would never release it: killed, then as dead
            worker.kill()
            worker.join()
            break
        held = lock.acquire(timeout=0.5)
    raw = claim.get_obj()  # (indexing the synchronized array itself takes the lock)
    try:
        k = int(raw[1]) - 1
        if k < raw[0]:
            return None
        raw[1] = k
        return k
    finally:
        if held:
            lock.release()


def _aside_main(parent: int, chunks: Sequence[Tuple[int, int]], claim: Any, out: Any) -> None:
    _aside_worker(parent)
    _aside_loop(chunks, claim, out)

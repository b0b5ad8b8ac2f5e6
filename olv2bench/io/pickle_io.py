"""The official pickle formats, read by reconstructing, not trusting.

A submission pickle comes from someone else. It is decoded by CPython's own
unpickler with olv2bench's validating builders as its only globals
(:mod:`olv2bench.io.pickle_decode`: plain numeric, bool and string arrays
rebuilt from exact buffers, nothing else), in a worker process under an
address-space, a CPU and a wall-time limit
(:mod:`olv2bench.io.pickle_worker`), which validates the frames and hands
back arrays, never a pickle. A file the worker cannot decode within its
limits (a crash, a limit, a timeout) is an :class:`~olv2bench.errors.InputError`
naming it, like any other bad input.

The writers of the official formats are in :mod:`olv2bench.io.pickle_write`
(re-exported here).
"""

from __future__ import annotations

import errno
import os
import threading
from typing import Any, Dict, List, Optional, Tuple, Union

from ..constants import Task
from ..errors import InputError
from ..frames.dataset import GroundTruth, Predictions, submission_metadata
from ..frames.rules import warn_out_of_range
from .limits import open_regular
from .pickle_decode import RestrictedUnpickler
from .pickle_worker import Outcome, forget_submitted, run, run_submitted
from .pickle_write import dump_ground_truth, dump_predictions, frame_to_official, ls_frame_to_official

__all__ = ["RestrictedUnpickler", "restricted_load", "restricted_loads", "pickle_task", "load_ground_truth",
           "load_predictions", "prefetch", "forget_prefetched", "frame_to_official", "ls_frame_to_official",
           "dump_predictions", "dump_ground_truth"]

PathLike = Union[str, "os.PathLike[str]"]

_Key = Tuple[Any, ...]


def _identity(fd: int, kind: str, task: Optional[str]) -> _Key:
    st = os.fstat(fd)
    return (kind, task, st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


#: What :func:`pickle_task` decoded (the whole file, validated), for the reader of the same file that usually
#: follows: ``(identity of the open file, outcome)``, oldest first, each handed out once.
_KEPT: List[Tuple[_Key, Outcome]] = []
_KEPT_MAX = 4
#: A file larger than this is kept only until the next such file is decoded: a run over several validation-scale
#: checkpoints holds one of them, not four (those before the last are decoded again when read).
_KEPT_LARGE_BYTES = 64 << 20
_KEPT_LOCK = threading.Lock()




class _Pending:
    """A decoding :func:`prefetch` started in a thread of its own: its outcome, or what it raised, once done."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.done = threading.Event()
        self.outcome: Optional[Outcome] = None
        self.error: Optional[BaseException] = None

    def result(self) -> Outcome:
        while not self.done.wait(0.1):  # short waits: a Ctrl-C another thread took is handled here soon
            pass
        if self.error is not None:
            raise self.error
        assert self.outcome is not None
        return self.outcome


#: What :func:`prefetch` is decoding, by the identity of the open file (as :data:`_KEPT`), each handed out once.
_PENDING: Dict[_Key, _Pending] = {}


def _new_lock_in_child() -> None:  # a fork taken while another thread held the lock: the child's is free
    global _KEPT_LOCK
    _KEPT_LOCK = threading.Lock()
    _PENDING.clear()  # their threads are the parent's: the child decodes what it reads itself


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_new_lock_in_child)


def _decoded(source: str, mode: str, kind: str = "predictions", task: Optional[str] = None,
             keep: bool = False) -> Outcome:
    """The worker's outcome for the file ``source`` (taken from what :func:`pickle_task` kept, where it is that file)."""
    fd, size = open_regular(source, "pickle file")
    try:
        key = _identity(fd, kind, task) if mode == "frames" else None
        if key is not None:
            with _KEPT_LOCK:
                for i, (held, outcome) in enumerate(_KEPT):
                    if held == key:
                        del _KEPT[i]
                        return outcome
        if size == 0:
            return Outcome(error=InputError("the file is empty", source=source))
        pending = None
        if key is not None:
            with _KEPT_LOCK:
                if key in _PENDING and _PENDING[key].source == source:
                    pending = _PENDING.pop(key)
        outcome = run(source, fd, size, mode, kind=kind, task=task) if pending is None else pending.result()
        if keep and key is not None:
            with _KEPT_LOCK:
                if size > _KEPT_LARGE_BYTES:
                    _KEPT[:] = [(k, o) for k, o in _KEPT if k[4] <= _KEPT_LARGE_BYTES]
                _KEPT.append((key, outcome))
                del _KEPT[:-_KEPT_MAX]
        return outcome
    finally:
        os.close(fd)


def prefetch(path: PathLike, kind: str, task: Optional[str] = None) -> bool:
    """Start decoding an official pickle in the background, for the reader of the same file that follows.

    The file is decoded in the worker as :func:`pickle_task`,
    :func:`load_predictions` or :func:`load_ground_truth` (of ``kind`` and
    ``task``, with the same ``path``) would decode it, in a thread of its
    own, so that several files are decoded at once and while the caller does
    other work. That reader then takes the outcome (waiting for it) instead
    of decoding the file again: the same frames, the same errors, raised
    where they would have been. A file that is then not read (or is read
    as another kind or task) is decoded for nothing; :func:`forget_prefetched`
    drops what no reader took. A path that cannot be opened as a regular
    file is left to its reader, which says what is wrong.

    Parameters
    ----------
    path : str or os.PathLike
    kind : {"predictions", "ground_truth"}
    task : str, optional
        The ``task`` the reader will be given.

    Returns
    -------
    bool
        Whether a decoding was started (False: not a regular non-empty file, already under way, or no thread left).
    """
    if kind not in ("predictions", "ground_truth"):
        raise ValueError(f"kind must be 'predictions' or 'ground_truth', got {kind!r}")
    source = os.fspath(path)
    try:
        fd, size = open_regular(source, "pickle file")
    except InputError:
        return False
    try:
        key = _identity(fd, kind, task)
        pending = _Pending(source)
        with _KEPT_LOCK:
            start = size > 0 and key not in _PENDING and not any(held == key for held, _ in _KEPT)
            if start:
                _PENDING[key] = pending
    except BaseException:
        os.close(fd)
        raise
    if not start:
        os.close(fd)
        return False

    def decode() -> None:
        try:
            # The console script's early request for this very file, where it made one; else a worker of its own.
            early = run_submitted(source, kind, task, key[2:])
            pending.outcome = early if early is not None else run(source, fd, size, "frames", kind=kind, task=task)
        except BaseException as exc:  # handed to the reader, raised there
            pending.error = exc
        finally:
            os.close(fd)
            pending.done.set()

    try:
        threading.Thread(target=decode, name="olv2bench-pickle-prefetch", daemon=True).start()
    except BaseException as exc:
        with _KEPT_LOCK:
            _PENDING.pop(key, None)
        os.close(fd)
        if isinstance(exc, RuntimeError):  # no thread left (RLIMIT_NPROC, a container's pids limit): left to its reader
            return False
        raise
    return True


def forget_prefetched() -> None:
    """Drop what :func:`prefetch` started and no reader took (their workers end on their own, within their limits),
    and end the workers of the console script's early requests that no prefetch took."""
    with _KEPT_LOCK:
        _PENDING.clear()
    forget_submitted()


def _tree(outcome: Outcome, source: str) -> Any:
    if outcome.error is not None:
        raise outcome.error.located(source=source)
    return outcome.tree


def restricted_loads(data: bytes, source: str = "<bytes>") -> Any:
    """Decode pickle bytes as :func:`restricted_load` decodes a file (in the worker, from an in-memory file).

    Raises
    ------
    InputError
        Empty, truncated, not a pickle, naming anything beyond what the
        official formats need, decoding to more than its budget allows, or
        beyond the worker's limits.
    """
    if not data:
        raise InputError("the file is empty", source=source)
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("olv2bench-pickle", getattr(os, "MFD_CLOEXEC", 1))
    else:  # pragma: no cover - not Linux
        import tempfile

        fh = tempfile.TemporaryFile()
        fd = os.dup(fh.fileno())
        fh.close()
    try:
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(fd, view):]
        except OSError as exc:
            if exc.errno != errno.EFBIG:
                raise
            raise InputError(f"could not be decoded: its {len(data):,} bytes are over this process's file-size limit "
                             "(RLIMIT_FSIZE, ulimit -f), which the decoder's copy of them counts against",
                             source=source) from None
        os.lseek(fd, 0, os.SEEK_SET)
        return _tree(run(source, fd, len(data), "tree"), source)
    finally:
        os.close(fd)


def restricted_load(path: PathLike) -> Any:
    """Read a pickle file into its plain tree (dicts, lists, numbers, strings, numpy arrays), decoded in the worker.

    The file must be a regular file (a symbolic link to one is followed).

    Raises
    ------
    InputError
        The file is missing, not a regular file, empty, truncated, not a
        pickle, names anything beyond what the official formats need,
        decodes to more than :func:`~olv2bench.io.limits.decoded_budget`
        allows for its size, or cannot be decoded within the worker's limits.
    """
    source = os.fspath(path)
    return _tree(_decoded(source, "tree"), source)


def pickle_task(path: PathLike, kind: str) -> Task:
    """The task of an official pickle, read off its first frame.

    The file is decoded and validated whole in the worker; what it gave is
    kept for the :func:`load_predictions` / :func:`load_ground_truth` of the
    same file (the same open file: device, inode, size, modification and
    change times) that usually follows, and handed out once.

    Parameters
    ----------
    path : str or os.PathLike
    kind : {"predictions", "ground_truth"}
        A submission (frames under ``results``, entries ``predictions``) or a GT collection (``annotation``).

    Returns
    -------
    Task
        What the readers read off the first frame. A file that is not a
        submission or collection is centerline, which its reader then refuses.

    Raises
    ------
    InputError
        Missing, not a regular file, or not a loadable pickle.
    """
    if kind not in ("predictions", "ground_truth"):
        raise ValueError(f"kind must be 'predictions' or 'ground_truth', got {kind!r}")
    source = os.fspath(path)
    outcome = _decoded(source, "frames", kind=kind, keep=True)
    if outcome.task is None:
        assert outcome.error is not None
        raise outcome.error.located(source=source)
    return outcome.task


def _frames(outcome: Outcome, source: str) -> Outcome:
    if outcome.error is not None:
        raise outcome.error.located(source=source)
    return outcome


def load_ground_truth(path: PathLike, task: Optional[str] = None) -> GroundTruth:
    """Load and validate an official GT collection pickle (of ``task``, else of the task its frames are)."""
    source = os.fspath(path)
    got = _frames(_decoded(source, "frames", kind="ground_truth", task=task), source)
    frames = {f.token: f for f in got.frames}
    warn_out_of_range(frames.values(), "ground truth", source)
    meta = {t: m for t, m in got.frame_meta.items() if t in frames}
    return GroundTruth(frames=frames, source=source, task=got.frames_task, meta=meta)


def load_predictions(path: PathLike, task: Optional[str] = None) -> Predictions:
    """Load and validate an official submission pickle (of ``task``, else of the task its frames are)."""
    source = os.fspath(path)
    got = _frames(_decoded(source, "frames", kind="predictions", task=task), source)
    metadata = submission_metadata(got.metadata, source)
    frames = {f.token: f for f in got.frames}
    warn_out_of_range(frames.values(), "predictions", source)
    return Predictions(frames=frames, metadata=metadata, source=source, task=got.frames_task)

"""Pickles decoded in a worker process under limits, handed back as arrays in a checked framing.

CPython's unpickler (:mod:`olv2bench.io.pickle_decode`) has failure modes
that no check inside the process can bound: hashing a tuple key nested
millions deep overflows the C stack, and a memo index near 2**32 makes it
allocate tens of GB. Every pickle is therefore decoded by :func:`run` in a
worker process. The workers are forked by a zygote (:class:`_Zygote`): a
fresh interpreter (``sys.executable -I -S``, started with ``subprocess``, so the
caller is never forked, whatever threads it runs), started once per process,
single-threaded, which imports numpy and the frame rules once and forks one
worker per file (as multiprocessing's forkserver does: about 20 ms a file,
where a fresh interpreter costs 0.3 s of CPU). Each worker sets its own
limits first:

* address space: its baseline plus the decoded-size budget of the file
  (:func:`~olv2bench.io.limits.decoded_budget`: max(64 MiB, 16 x the file
  size));
* CPU time: :data:`CPU_SECONDS` plus one second per
  :data:`CPU_BYTES_PER_SECOND` bytes of the file;
* wall time (enforced by the caller, which kills it): :data:`WALL_FACTOR`
  times the CPU limit plus :data:`WALL_SECONDS`.

A worker dies with the zygote (``PR_SET_PDEATHSIG`` where Linux has it, and
a thread that watches its parent), the zygote kills its workers and exits
when its caller is gone (the end of its socket) and is ended and reaped at
the caller's exit; nothing uses a temporary file or named shared memory (the
payload's anonymous memory file, below, goes with its last descriptor and
mapping): nothing is left behind when either side is interrupted.

The worker validates what it decoded into frames (or, for
:func:`~olv2bench.io.pickle_io.restricted_load`, keeps the plain tree) and
writes back, on a pipe of its own, never a pickle but a raw framing::

    b"OLV2PKW1" | header length (u64 LE) | payload length (u64 LE) | header (JSON) | payload

A payload of at most :data:`MEMFD_MAX_BYTES` goes instead, before the
header, into an anonymous memory file the caller created and passed along
(``os.memfd_create``, where the system has it), which the caller maps: the
worker then ends without waiting for the caller to read it.

The header describes every value; arrays are ``[dtype, offset, shape,
order]`` references into the payload, each at a 16-byte aligned offset after
the previous one. The caller checks every reference (a dtype the decoder
admits, the bytes inside the payload and in order, sizes that multiply to
the bytes, bool and unicode values valid) and the structure of every frame
(lengths, offsets, shapes) before anything uses them, as it checks a
stranger's Parquet file. An error comes back as its one-line message with
its file, frame and field.
"""

from __future__ import annotations

import dataclasses
import json
import os
import select
import signal
import struct
import sys
import threading
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np

from ..constants import MAX_NESTING, Task
from ..errors import InputError
from ..frames.tasks import DEFAULT_TASK, frame_spec
from ..orphans import die_with_parent, stopped
from .limits import decoded_budget

__all__ = ["Outcome", "run", "CPU_SECONDS", "CPU_BYTES_PER_SECOND", "WALL_FACTOR", "WALL_SECONDS", "MEMFD_MAX_BYTES"]

#: CPU seconds any file may take in the worker (start-up included) ...
CPU_SECONDS = 3.0
#: ... plus one second per this many bytes of the file: a validation-scale submission (1.2 GB, 1.2 million arrays)
#: takes about 15 s of CPU here, a quarter of its limit; a file of lanes of two float16 points, a few times more.
CPU_BYTES_PER_SECOND = 4 << 20
#: The wall-time limit: this many times the CPU limit (the machine may be busy) ...
WALL_FACTOR = 3.0
#: ... plus this many seconds.
WALL_SECONDS = 10.0

_MAGIC = b"OLV2PKW1"
_LENGTHS = struct.Struct("<QQ")
_ALIGN = 16
_MODES = ("tree", "frames")


# --- values to JSON and arrays (both sides share the tags) ------------------------------------

class _Encoder:
    """Values as JSON-able data; arrays become references into the payload (kept in :attr:`arrays`)."""

    def __init__(self) -> None:
        self.arrays: List[np.ndarray] = []
        self.end = 0

    def array(self, a: np.ndarray) -> list:
        order = "C"
        if not a.flags.c_contiguous:
            if a.flags.f_contiguous:
                a, order = a.T, "F"
            else:
                a = np.ascontiguousarray(a)
        offset = -(-self.end // _ALIGN) * _ALIGN
        self.arrays.append(a)
        self.end = offset + a.nbytes
        return [a.dtype.str, offset, list(a.shape), order]

    def value(self, x: Any) -> Any:
        t = type(x)
        if t is str or t is int or t is float or t is bool or x is None:
            return x
        if t is list:
            return [self.value(v) for v in x]
        if t is dict:
            if all(type(k) is str for k in x):
                return {"D": {k: self.value(v) for k, v in x.items()}}
            return {"d": [[self.value(k), self.value(v)] for k, v in x.items()]}
        if t is tuple:
            if all(type(v) is int or type(v) is str for v in x):
                return {"T": list(x)}
            return {"t": [self.value(v) for v in x]}
        if t is set or t is frozenset:
            return {"s" if t is set else "S": [self.value(v) for v in x]}
        if t is bytes or t is bytearray:
            return {"y" if t is bytes else "Y": x.decode("latin-1")}
        if t is complex:
            return {"c": [x.real, x.imag]}
        if t is np.ndarray:
            return {"a": self.array(x)}
        if isinstance(x, np.generic):
            return {"n": self.array(np.asarray(x).reshape(1))}
        if isinstance(x, np.dtype):
            return {"dt": x.str}
        # Frames: polylines and sparse edges (the worker builds them; nothing else reaches here).
        name = type(x).__name__
        if name == "Polylines":
            return {"P": [self.value(x.xyz), self.value(x.offsets), self.value(x.rank)]}
        if name == "Edges":
            return {"E": [list(x.shape), self.value(x.rows), self.value(x.cols), self.value(x.values)]}
        if name == "TrafficElements":
            return {"TE": [self.value(x.boxes), self.value(x.box_rank), self.value(x.attr), self.value(x.conf),
                           self.value(x.ids), self.value(x.category)]}
        raise TypeError(f"cannot hand back a {name}")


class Malformed(Exception):
    """The worker's result breaks the framing (a bug, or a worker not ours)."""


_DTYPES: Dict[str, np.dtype] = {}


def _dtype_of(code: Any) -> np.dtype:
    found = _DTYPES.get(code) if type(code) is str else None
    if found is not None:
        return found
    from .pickle_decode import Refused, plain_dtype

    if type(code) is not str or len(code) < 2 or code[0] not in "<>|=":
        raise Malformed(f"dtype {code!r}")
    try:
        dt = plain_dtype(code[1:])
    except Refused:
        raise Malformed(f"dtype {code!r}") from None
    if code[0] in "<>" and dt.byteorder != "|":
        dt = dt.newbyteorder(code[0])  # type: ignore[arg-type]
    if dt.str != code:
        raise Malformed(f"dtype {code!r}")
    _DTYPES[code] = dt
    return dt


class _Decoder:
    """The values of a header, arrays as views of the payload, each reference checked."""

    def __init__(self, payload: np.ndarray) -> None:
        self.payload = payload
        self.total = len(payload)
        self.end = 0

    def array(self, ref: Any) -> np.ndarray:
        if type(ref) is not list or len(ref) != 4:
            raise Malformed("array reference")
        code, offset, shape, order = ref
        dt = _dtype_of(code)
        if type(offset) is not int or offset % _ALIGN or offset < self.end or type(shape) is not list \
                or len(shape) > 32 or order not in ("C", "F"):
            raise Malformed("array reference")
        n = 1
        for d in shape:
            if type(d) is not int or d < 0:
                raise Malformed("array shape")
            n *= d
        nbytes = n * dt.itemsize
        if offset + nbytes > self.total:
            raise Malformed("array outside the payload")
        self.end = offset + nbytes
        raw = self.payload[offset:offset + nbytes]
        if dt.kind == "b" and nbytes and int(raw.max()) > 1:
            raise Malformed("bool values")
        if dt.kind == "U" and nbytes and int(raw.view(dt.byteorder.replace("|", "=") + "u4").max()) > 0x10FFFF:
            raise Malformed("unicode values")
        a = raw.view(dt).reshape(shape)
        return a.T if order == "F" else a

    def value(self, j: Any, depth: int = 0) -> Any:
        t = type(j)
        if t is str or t is int or t is float or t is bool or j is None:
            return j
        if depth > MAX_NESTING + 2:
            raise Malformed("nesting")
        if t is list:
            return [self.value(v, depth + 1) for v in j]
        if t is not dict or len(j) != 1:
            raise Malformed("value")
        (tag, v), = j.items()
        if tag == "T":
            if type(v) is not list or not set(map(type, v)) <= _INT_STR:
                raise Malformed("tuple")
            return tuple(v)
        if tag == "a":
            return self.array(v)
        if tag == "D":
            if type(v) is not dict:
                raise Malformed("dict")
            return {k: self.value(x, depth + 1) for k, x in v.items()}
        if tag == "n":
            a = self.array(v)
            if a.shape != (1,):
                raise Malformed("scalar")
            return a.copy()[0]
        if tag in ("y", "Y"):
            if type(v) is not str:
                raise Malformed("bytes")
            b = v.encode("latin-1")
            return b if tag == "y" else bytearray(b)
        if tag == "dt":
            return _dtype_of(v)
        if tag == "c":
            if type(v) is not list or len(v) != 2 or not all(type(x) in (int, float) for x in v):
                raise Malformed("complex")
            return complex(v[0], v[1])
        if type(v) is not list:
            raise Malformed("value")
        items = [self.value(x, depth + 1) for x in v]
        if tag == "t":
            return tuple(items)
        if tag == "s":
            return set(items)
        if tag == "S":
            return frozenset(items)
        if tag == "d":
            if not all(type(kv) is list and len(kv) == 2 for kv in items):
                raise Malformed("dict")
            return {k: x for k, x in items}
        return _frame_part(tag, items)


_INT_STR = frozenset([int, str])


def _frame_part(tag: str, items: List[Any]) -> Any:
    """A frame's polylines, traffic elements or sparse edges, from their tag and items."""
    if tag == "P" and len(items) == 3:
        from ..frames.polylines import Polylines

        return Polylines(*items)
    if tag == "TE" and len(items) == 6:
        from ..frames.fields import TrafficElements

        return TrafficElements(*items)
    if tag == "E" and len(items) == 4 and type(items[0]) is list:
        from ..frames.frame import Edges

        return Edges(tuple(items[0]), *items[1:])
    raise Malformed(f"tag {tag!r}")


# --- frames: what the caller checks before using them --------------------------------------

def _frame_classes() -> Dict[str, Any]:
    from ..frames.frame import Frame
    from ..frames.lanesegment import LaneSegmentFrame

    return {"Frame": Frame, "LaneSegmentFrame": LaneSegmentFrame}


_FLOATS = frozenset(["f"])


def _arr(x: Any, what: str, kinds: str, shape: Tuple[Optional[int], ...], dtype: Any = None) -> np.ndarray:
    if type(x) is not np.ndarray or x.dtype.kind not in kinds or x.ndim != len(shape) or any(
            want is not None and got != want for got, want in zip(x.shape, shape)):
        raise Malformed(what)
    if dtype is not None and x.dtype != dtype:
        raise Malformed(what)
    if x.dtype.kind == "f" and x.size and not np.isfinite(x).all():  # every builder refuses NaN and inf
        raise Malformed(what)
    return x


def _ranks(x: Any, what: str, n: int) -> None:
    _arr(x, what, "i", (n,), np.int8)
    if n and (int(x.min()) < 0 or int(x.max()) > 2):
        raise Malformed(what)


def _offsets(x: Any, what: str, k: Optional[int], n: int) -> None:
    _arr(x, what, "i", (k,), np.int64)
    if len(x) < 1 or x[0] != 0 or x[-1] != n or (len(x) > 1 and bool((np.diff(x) < 0).any())):
        raise Malformed(what)


def _lines(p: Any, what: str) -> int:
    if type(p).__name__ != "Polylines":
        raise Malformed(what)
    _arr(p.xyz, what, "f", (None, 3))
    _offsets(p.offsets, what, None, len(p.xyz))
    _ranks(p.rank, what, len(p.offsets) - 1)
    return len(p.rank)


def _ids(x: Any, what: str, n: int) -> None:
    if type(x) is not tuple or len(x) != n:
        raise Malformed(what)


def _optional(x: Any, what: str, kinds: str, shape: Tuple[Optional[int], ...], dtype: Any = None) -> None:
    if x is not None:
        _arr(x, what, kinds, shape, dtype)


def _matrix(x: Any, what: str, shape: Tuple[int, int]) -> None:
    if type(x).__name__ == "Edges":
        if tuple(x.shape) != shape:
            raise Malformed(what)
        k = len(_arr(x.rows, what, "i", (None,)))
        _arr(x.cols, what, "i", (k,))
        _arr(x.values, what, "f", (k,))
        if k and (int(x.rows.min()) < 0 or int(x.rows.max()) >= shape[0] or int(x.cols.min()) < 0
                  or int(x.cols.max()) >= shape[1]):
            raise Malformed(what)
    else:
        _arr(x, what, "f", shape)


def _check_frame(name: str, f: Dict[str, Any]) -> None:
    """The structure of a handed-back frame: every length, offset, shape and dtype the frame's class promises, and
    finite floats (as every builder gives them)."""
    tok = f["token"]
    if type(tok) is not tuple or len(tok) != 3 or not all(type(t) is str for t in tok):
        raise Malformed("token")
    te = f["elements"]
    if type(te).__name__ != "TrafficElements":
        raise Malformed("elements")
    T = len(_arr(te.attr, "te_attr", "i", (None,), np.int64))
    _arr(te.boxes, "te_boxes", "f", (T, 2, 2), np.float64)
    _ranks(te.box_rank, "te_box_rank", T)
    _optional(te.conf, "te_conf", "f", (T,), np.float64)
    _ids(te.ids, "te_ids", T)
    _ids(te.category, "te_category", T)
    if name == "Frame":
        L = _lines(f["lanes"], "lanes")
        _matrix(f["ll"], "ll", (L, L))
        _matrix(f["lt"], "lt", (L, T))
    else:
        L, left, right = (_lines(f[side], side) for side in ("centerline", "left", "right"))
        if left != L or right != L:
            raise Malformed("lane lines")
        A = _lines(f["area"], "area")
        _arr(f["area_category"], "area_category", "i", (A,), np.int64)
        _optional(f["area_conf"], "area_conf", "f", (A,), np.float64)
        _ids(f["area_ids"], "area_ids", A)
        _arr(f["ll"], "ll", "f", (L, L))
        _arr(f["lt"], "lt", "f", (L, T))
    _optional(f["lane_conf"], "lane_conf", "f", (L,), np.float64)
    _ids(f["lane_ids"], "lane_ids", L)
    _optional(f["lane_intersection"], "lane_intersection", "b", (L,))


# --- the caller's side ------------------------------------------------------------------------

@dataclasses.dataclass
class Outcome:
    """What a worker handed back.

    Attributes
    ----------
    task : Task or None
        The task read off the first frame as :func:`~olv2bench.io.pickle_io.pickle_task` reads it (None in tree
        mode or where the file could not be decoded).
    tree : object
        The decoded tree (tree mode).
    frames : list of Frame or LaneSegmentFrame
        The validated frames, in file order (frames mode).
    metadata : dict
        The submission's metadata (frames mode, predictions).
    frames_task : str
        The task of the frames (frames mode).
    frame_meta : dict of token to FrameMeta
        The GT frames' ``meta_data.source`` and ``source_id`` (frames mode, ground truth).
    error : InputError or None
        Why the file was refused.
    """

    task: Optional[Task] = None
    tree: Any = None
    frames: List[Any] = dataclasses.field(default_factory=list)
    metadata: Dict[Any, Any] = dataclasses.field(default_factory=dict)
    frames_task: str = DEFAULT_TASK
    frame_meta: Dict[Any, Any] = dataclasses.field(default_factory=dict)
    error: Optional[InputError] = None


def limits_of(size: int) -> Tuple[int, float, float]:
    """``(address-space bytes beyond the baseline, CPU seconds, wall seconds)`` of the worker for a file of ``size``."""
    cpu = CPU_SECONDS + size / CPU_BYTES_PER_SECOND
    return decoded_budget(size), cpu, WALL_FACTOR * cpu + WALL_SECONDS


def _limits_error(source: str, reason: str) -> InputError:
    return InputError(f"could not be decoded within its limits: {reason}", source=source)


class _Zygote:
    """The process that forks the workers: a fresh interpreter, started once per process, single-threaded.

    It imports what a worker needs, then for each request forks a worker
    (a fork of a process without threads, as multiprocessing's forkserver
    does), and reaps it when asked. Requests come over a Unix socket with the
    file's and the result pipe's descriptors attached; when the socket ends
    (its parent is gone) it kills its workers and exits.
    """

    def __init__(self) -> None:
        from .. import zygote

        early = zygote.take_early()
        #: What the console script asked the early zygote to decode (:func:`olv2bench.zygote.submit_early`), each
        #: with its worker's pid once the answers are read: the decoding of a reader of the same file
        #: (:func:`run_submitted`).
        self.submitted = zygote.take_submitted() if early is not None else []
        self.proc, self.sock = early or zygote.spawn()
        self.owner = os.getpid()
        self.seq = max([sub.seq for sub in self.submitted], default=0)
        self.orphans: List[int] = []  # workers whose start an interrupted caller never heard of
        try:  # their answers come first, in the order asked (the zygote's first requests)
            for sub in self.submitted:
                answer = self._answer(sub.seq)
                sub.pid = answer["pid"] if type(answer.get("pid")) is int else None
        except (OSError, EOFError, ValueError):  # it ended before answering: the readers decode themselves
            for sub in self.submitted:
                sub.close()
            self.submitted = []
            self.sock.close()
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait()
            self.proc, self.sock = zygote.spawn()

    def ask(self, request: Dict[str, Any], fds: Tuple[int, ...] = ()) -> Dict[str, Any]:
        while self.orphans:  # (their pipes are closed: they end) killed and reaped, so no zombie stays
            pid = self.orphans.pop()
            try:
                os.kill(pid, signal.SIGKILL)  # the zygote's unreaped child: the pid is not reused
            except OSError:
                pass
            self._ask({"op": "wait", "pid": pid})
        return self._ask(request, fds)

    def _ask(self, request: Dict[str, Any], fds: Tuple[int, ...] = ()) -> Dict[str, Any]:
        import array
        import socket

        self.seq += 1
        request = dict(request, seq=self.seq)
        ancillary = [(socket.SOL_SOCKET, socket.SCM_RIGHTS, array.array("i", fds))] if fds else []
        self.sock.sendmsg([json.dumps(request).encode()], ancillary)
        return self._answer(self.seq)

    def _answer(self, seq: int) -> Dict[str, Any]:
        while True:
            while not _readable(self.sock.fileno(), 0.5):
                if stopped(self.proc.pid):  # (SIGSTOP): it would never answer; killed, its socket then ends
                    self.proc.kill()
            reply = self.sock.recv(1 << 16)
            if not reply:
                raise EOFError("the decoder's zygote ended")
            answer = json.loads(reply)
            if answer.get("seq") == seq:  # an answer an interrupted caller did not read is skipped
                return answer
            if type(answer.get("pid")) is int:
                self.orphans.append(answer["pid"])

    def close(self) -> None:
        self.sock.close()
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


_ZYGOTE: List[_Zygote] = []
_ZYGOTE_LOCK = threading.Lock()
_AT_EXIT: List[bool] = []  # the exit handler is registered (once; a fork inherits it)


def _after_fork_in_child() -> None:
    """A fork of the caller (a data-loader worker): a lock another thread held is free, the parent's zygote is not
    its own (its socket closed here, so the parent's zygote still ends with the parent)."""
    global _ZYGOTE_LOCK
    _ZYGOTE_LOCK = threading.Lock()
    for z in _ZYGOTE:
        try:
            z.sock.close()
        except OSError:
            pass
    del _ZYGOTE[:]


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def _close_zygote() -> None:
    """At exit: end this process's zygote and reap it (it ends its workers); none is started after it."""
    import subprocess  # (here: the zygote, which imports this module, never needs it)

    _AT_EXIT.append(False)  # (a thread still decoding, e.g. a prefetch, then fails instead of starting one)
    for z in _ZYGOTE:
        if z.owner == os.getpid():
            z.sock.close()
            try:
                z.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                z.close()
    del _ZYGOTE[:]


def _current() -> _Zygote:
    """This process's zygote, started where there is none yet (or only a parent's, through a fork); the caller holds
    :data:`_ZYGOTE_LOCK`."""
    if not _ZYGOTE or _ZYGOTE[0].owner != os.getpid():
        if _AT_EXIT[1:]:
            raise OSError("the process is exiting")
        if not _AT_EXIT:
            import atexit

            atexit.register(_close_zygote)
            _AT_EXIT.append(True)
        _ZYGOTE[:] = [_Zygote()]
    return _ZYGOTE[0]


def _ask(request: Dict[str, Any], fds: Tuple[int, ...] = ()) -> Dict[str, Any]:
    """Ask this process's zygote (started, or restarted once where it died)."""
    with _ZYGOTE_LOCK:
        for attempt in (0, 1):
            z = _current()
            try:
                return z.ask(request, fds)
            except (OSError, EOFError, ValueError):
                if request["op"] != "spawn" or attempt:
                    raise
                z.close()
                del _ZYGOTE[:]
    raise AssertionError("unreachable")  # pragma: no cover


def run(source: str, fd: int, size: int, mode: str, kind: str = "predictions", task: Optional[str] = None) -> Outcome:
    """Decode the pickle open at ``fd`` (``size`` bytes, named ``source``) in a worker; see the module docstring.

    Parameters
    ----------
    source : str
        The file's name, for messages.
    fd : int
        An open descriptor of the (regular) file, read from its start; the caller closes it.
    size : int
    mode : {"tree", "frames"}
        Hand back the decoded tree, or the validated frames.
    kind : {"predictions", "ground_truth"}
        Frames mode: a submission or a GT collection.
    task : str, optional
        Frames mode: insist on a task.

    Returns
    -------
    Outcome
        Its :attr:`~Outcome.error` says why a file was refused (on decoding or on validation).

    Raises
    ------
    InputError
        The worker ran out of a limit, was killed by a signal, or handed back a malformed result.
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    memory, cpu, wall = limits_of(size)
    request = {"op": "spawn", "size": size, "source": source, "mode": mode, "kind": kind, "task": task,
               "memory": memory, "cpu": cpu, "memfd_max": MEMFD_MAX_BYTES}
    # The payload comes back in an anonymous memory file where the system has them (mapped here: no copy through
    # the pipe; gone with its last descriptor, whoever is killed), else on the pipe after the header.
    payload = os.memfd_create("olv2bench-payload", getattr(os, "MFD_CLOEXEC", 1)) if hasattr(
        os, "memfd_create") else -1
    try:
        r, w = os.pipe()
    except BaseException:
        if payload >= 0:
            os.close(payload)
        raise
    try:
        import fcntl

        fcntl.fcntl(w, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)  # Linux: 1 MiB a read, not 64 KiB
    except (ImportError, OSError):
        pass
    try:
        try:
            try:
                answer = _ask(request, (fd, w) if payload < 0 else (fd, w, payload))
            except (OSError, EOFError, ValueError) as exc:  # the zygote could not start, or ended
                answer = {"error": str(exc) or type(exc).__name__}
            if "pid" not in answer:  # an environment problem (no process, no descriptor left): exit 2, named
                reason = str(answer.get("error"))[:120]
                raise InputError(f"could not be decoded: the pickle decoder could not start a worker ({reason})",
                                 source=source)
            pid = int(answer["pid"])
        finally:
            os.close(w)
    except BaseException:
        os.close(r)
        if payload >= 0:
            os.close(payload)
        raise
    return _collect(source, size, cpu, wall, memory, r, payload, pid)


def run_submitted(source: str, kind: str, task: Optional[str], identity: Tuple[int, ...]) -> Optional[Outcome]:
    """What :func:`run` would give for the file ``source`` (frames mode), from the worker the console script's
    early request started (:func:`olv2bench.zygote.submit_early`) for that file: the same name, kind, no task, and
    the same ``identity`` (device, inode, size, modification and change times) as the file the caller opened.

    Returns
    -------
    Outcome or None
        None where no such request was made or its worker did not start: the caller then decodes the file itself.
    """
    from .. import zygote

    if task is not None or os.getpid() not in zygote.ASKED:  # (the submissions move to the zygote's object under
        return None  # the lock, where they are looked up)
    with _ZYGOTE_LOCK:
        try:
            z = _current()
        except (OSError, EOFError, ValueError):
            return None
        sub = next((s for s in z.submitted if (s.source, s.kind, s.identity) == (source, kind, tuple(identity))), None)
        if sub is None:
            return None
        z.submitted.remove(sub)
    if sub.pid is None:
        sub.close()
        return None
    memory, cpu, wall = limits_of(sub.identity[2])
    r, payload = sub.out, sub.payload
    sub.out = sub.payload = -1  # closed by _collect
    return _collect(source, sub.identity[2], cpu, wall, memory, r, payload, sub.pid, started=sub.started)


def forget_submitted() -> None:
    """End the workers of the console script's early requests that no reader took (killed and reaped)."""
    from .. import zygote

    for sub in zygote.take_submitted():  # the zygote was never asked for anything else: it ends with this process
        sub.close()
    with _ZYGOTE_LOCK:
        left = [sub for z in _ZYGOTE if z.owner == os.getpid() for sub in z.submitted]
        for z in _ZYGOTE:
            z.submitted = []
    for sub in left:
        sub.close()
        if sub.pid is not None:
            _reap(sub.pid, kill=True)


def _collect(source: str, size: int, cpu: float, wall: float, memory: int, r: int, payload: int, pid: int,
             started: Optional[float] = None) -> Outcome:
    """The outcome of worker ``pid`` from its result pipe ``r`` (and memory file ``payload``), both closed here, the
    worker reaped (killed first where it is still running); its wall time counted from ``started`` (a
    ``time.monotonic()``; by default now)."""
    try:
        with os.fdopen(r, "rb", buffering=0) as out:
            r = -1
            try:
                return _receive(out, source, size, wall, memory, payload, started)
            except _Ended:  # the worker is gone without its result: how it ended says why
                ended, pid = pid, 0  # asked once: once reaped, its pid may be another process's (never killed)
                status = _reap(ended)
                if status is None:  # the zygote itself is gone (killed with its process group)
                    raise _limits_error(source, "the decoder was stopped") from None
                rc = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
                raise _limits_error(source, _ended(rc, cpu)) from None
    finally:
        if r >= 0:
            os.close(r)
        if payload >= 0:
            os.close(payload)  # (a mapping of it keeps its pages; nothing else does)
        if pid:
            _reap(pid, kill=True)


def _reap(pid: int, kill: bool = False) -> Optional[int]:
    """Kill (where asked) and reap worker ``pid``; its wait status (None where the zygote is gone: then so is it)."""
    if kill:
        try:
            os.kill(pid, signal.SIGKILL)  # still the zygote's child until it is reaped: the pid is not reused
        except OSError:
            pass
    try:
        answer = _ask({"op": "wait", "pid": pid})
    except (OSError, EOFError, ValueError):  # a dead zygote's workers die with it (PR_SET_PDEATHSIG, the watch)
        return None
    return int(answer["status"]) if "status" in answer else None


def _readable(fd: int, timeout: float) -> bool:
    """Whether ``fd`` has something to read (data, or its end) within ``timeout`` seconds: ``poll``, which takes any
    descriptor (``select`` refuses those from 1024 on, as a caller holding many files gets). A closed one (-1) is
    readable: its read then says so."""
    if fd < 0:
        return True
    if not hasattr(select, "poll"):  # pragma: no cover - not Linux or macOS
        return bool(select.select([fd], [], [], timeout)[0])
    waiting = select.poll()
    waiting.register(fd, select.POLLIN)
    return bool(waiting.poll(max(0, int(timeout * 1000))))


class _Ended(Exception):
    """The worker's output ended early."""


def _mapped(fd: int, n: int) -> Optional[np.ndarray]:
    """The ``n`` bytes the worker wrote into the memory file ``fd``, mapped (copy-on-write: the arrays are writable);
    None where it wrote none there (the payload follows the header on the pipe)."""
    import mmap

    written = os.fstat(fd).st_size
    if written == 0:
        return None
    if written != n:
        raise Malformed("payload length")
    populate = getattr(mmap, "MAP_POPULATE", 0x8000 if sys.platform.startswith("linux") else 0)
    try:  # mapped at once: its pages are the process's from the start, as a payload read into memory would be
        mm = mmap.mmap(fd, n, flags=mmap.MAP_PRIVATE | populate, prot=mmap.PROT_READ | mmap.PROT_WRITE)
    except OSError:
        mm = mmap.mmap(fd, n, flags=mmap.MAP_PRIVATE, prot=mmap.PROT_READ | mmap.PROT_WRITE)
    return np.frombuffer(mm, dtype=np.uint8)


#: Payloads of at least this many bytes are read from the pipe into an anonymous mapping of their own.
ANONYMOUS_MIN_BYTES = 4 << 20


def _receiving_buffer(n: int) -> np.ndarray:
    """``n`` writable bytes for a payload read from the pipe: from ``ANONYMOUS_MIN_BYTES`` on, an anonymous private
    mapping, without huge pages, its pages faulted in one at a time as the reads fill them. (numpy's own buffer of
    that size asks for huge pages, and filling those from a pipe cost 2.8-3.0 s of CPU here for 1.1 GB, against
    0.9 s for small pages. Mapped whole at once, the pages would all be resident before the worker has freed what
    it sends.) numpy's buffer where the system has no such mapping."""
    if n >= ANONYMOUS_MIN_BYTES:
        import mmap

        try:
            mm = mmap.mmap(-1, n, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
        except (AttributeError, OSError, ValueError, TypeError):
            return np.empty(n, dtype=np.uint8)
        if hasattr(mmap, "MADV_NOHUGEPAGE"):  # (where transparent huge pages are "always" on)
            try:
                mm.madvise(mmap.MADV_NOHUGEPAGE)
            except OSError:
                pass
        return np.frombuffer(mm, dtype=np.uint8)
    return np.empty(n, dtype=np.uint8)


def _receive(out: Any, source: str, size: int, wall: float, memory: int, memfd: int = -1,
             started: Optional[float] = None) -> Outcome:
    import time

    fd = out.fileno()
    deadline = (time.monotonic() if started is None else started) + wall

    def fill(view: memoryview) -> None:
        got, n = 0, len(view)
        while got < n:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError
            # Short waits: a signal that another thread took (Ctrl-C in a caller with threads) is handled by
            # the main thread only when it is back in Python, so it never waits out the worker's limits.
            if not _readable(fd, min(left, 0.1)):
                continue
            k = out.readinto(view[got:])
            if not k:
                raise _Ended
            got += k

    try:
        head = bytearray(len(_MAGIC) + _LENGTHS.size)
        fill(memoryview(head))
        if bytes(head[:len(_MAGIC)]) != _MAGIC:
            raise Malformed("magic")
        n_header, n_payload = _LENGTHS.unpack_from(head, len(_MAGIC))
        if n_header > max(16 << 20, 8 * size) or n_payload > 2 * decoded_budget(size):
            raise Malformed("lengths")
        header = bytearray(n_header)
        fill(memoryview(header))
        mapped = _mapped(memfd, n_payload) if memfd >= 0 else None
        if mapped is not None:
            payload = mapped
        else:
            payload = _receiving_buffer(n_payload)
            if n_payload:
                fill(memoryview(payload))  # type: ignore[arg-type]
    except TimeoutError:
        raise _limits_error(source, f"it took more than its {wall:.0f} s") from None

    except Malformed as bad:
        raise InputError(f"could not be decoded: its decoder handed back a malformed result ({bad})",
                         source=source) from None
    try:
        return _outcome(json.loads(header.decode("utf-8")), payload, source, memory)
    except InputError:
        raise
    except (Malformed, ValueError, KeyError, TypeError, UnicodeError, RecursionError) as bad:
        raise InputError(f"could not be decoded: its decoder handed back a malformed result ({str(bad)[:80]})",
                         source=source) from None


def _ended(rc: int, cpu: float) -> str:
    if rc is not None and rc < 0:
        sig = -rc
        try:
            name = signal.Signals(sig).name
        except ValueError:
            name = f"signal {sig}"
        if sig in (getattr(signal, "SIGXCPU", -1), signal.SIGKILL):
            return f"it needed more than its {cpu:.0f} s of CPU time ({name})"
        if sig in (signal.SIGSEGV, getattr(signal, "SIGBUS", -1), signal.SIGABRT):
            return f"it crashed the decoder ({name})"
        return f"the decoder was stopped by {name}"
    return f"the decoder ended with exit status {rc}"


def _memory_text(memory: int) -> str:
    return f"it needed more than its {memory >> 20} MiB of memory"


def _outcome(h: Any, payload: np.ndarray, source: str, memory: int) -> Outcome:
    if type(h) is not dict:
        raise Malformed("header")
    out = Outcome()
    if h.get("task") is not None:
        out.task = Task(h["task"])
    status = h.get("status")
    if status == "memory":
        raise _limits_error(source, _memory_text(memory))
    if status == "error":
        tok = h.get("token")
        if tok is not None and (type(tok) is not list or not all(type(t) is str for t in tok)):
            raise Malformed("token")
        msg, field, option = h.get("message"), h.get("field"), h.get("option")
        if type(msg) is not str or not all(x is None or type(x) is str for x in (field, option)):
            raise Malformed("error")
        out.error = InputError(msg, source=source, token=tok, field=field, option=option)
        return out
    if status != "ok":
        raise Malformed("status")
    dec = _Decoder(payload)
    if "tree" in h:
        out.tree = dec.value(h["tree"])
        return out
    classes = _frame_classes()
    out.frames_task = Task(h["frames_task"]).value
    kinds = frame_spec(out.frames_task).frame_types
    meta = dec.value(h["metadata"])
    if type(meta) is not dict:
        raise Malformed("metadata")
    out.metadata = meta
    out.frame_meta = _frame_meta(h.get("frame_meta", []))
    fields = {name: [f.name for f in dataclasses.fields(cls)] for name, cls in classes.items()}
    frames = []
    for rec in h["frames"]:
        if type(rec) is not list or len(rec) != 2 or rec[0] not in classes or type(rec[1]) is not list \
                or len(rec[1]) != len(fields[rec[0]]):
            raise Malformed("frame")
        if classes[rec[0]] not in kinds:  # a frame of another task than the one handed back
            raise Malformed("frame of another task")
        values = dict(zip(fields[rec[0]], [dec.value(v) for v in rec[1]]))
        _check_frame(rec[0], values)
        frames.append(classes[rec[0]](**values))
    if len({f.token for f in frames}) != len(frames):
        raise Malformed("a frame twice")
    out.frames = frames
    return out


def _frame_meta(raw: Any) -> Dict[Any, Any]:
    """The GT frames' sources and logs of a header, checked: ``[[split, segment, timestamp], source, source_id]``."""
    from ..frames.dataset import make_frame_meta

    if type(raw) is not list:
        raise Malformed("frame_meta")
    out: Dict[Any, Any] = {}
    for rec in raw:
        if (type(rec) is not list or len(rec) != 3 or type(rec[0]) is not list or len(rec[0]) != 3
                or not all(type(x) is str for x in rec[0]) or not all(v is None or type(v) is str for v in rec[1:])):
            raise Malformed("frame_meta")
        found = make_frame_meta(rec[1], rec[2])
        if found is not None:
            out[tuple(rec[0])] = found
    return out


# --- the worker's side ------------------------------------------------------------------------

def _set_limits(memory: int, cpu: float) -> None:
    import resource

    def lower(which: int, soft: int) -> None:
        cur_soft, hard = resource.getrlimit(which)
        if hard != resource.RLIM_INFINITY:
            soft = min(soft, hard)
        if cur_soft != resource.RLIM_INFINITY:
            soft = min(soft, cur_soft)
        resource.setrlimit(which, (soft, hard))

    try:
        with open("/proc/self/statm") as fh:
            baseline = int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):
        baseline = 512 << 20
    lower(resource.RLIMIT_AS, baseline + memory)
    lower(resource.RLIMIT_CORE, 0)  # a crash on a hostile stream (SIGSEGV) leaves no core file behind
    used = resource.getrusage(resource.RUSAGE_SELF)
    lower(resource.RLIMIT_CPU, int(used.ru_utime + used.ru_stime + cpu) + 1)


def _error_header(err: InputError, task: Optional[Task]) -> Dict[str, Any]:
    return {"status": "error", "message": str(err.message), "token": list(err.token) if err.token else None,
            "field": err.field, "option": err.option, "task": task.value if task else None}


def _work(req: Mapping[str, Any]) -> Tuple[Dict[str, Any], _Encoder]:
    import warnings

    from ..frames.dataset import ground_truth_from_dict, predictions_from_dict
    from ..frames.tasks import detect_task, frame_spec
    from .pickle_decode import decode

    enc = _Encoder()
    source = req["source"]
    with os.fdopen(req["fd"], "rb", buffering=1 << 16) as fh:
        try:
            data = decode(fh, req["size"])
        except InputError as err:
            return _error_header(err, None), enc
    if req["mode"] == "tree":
        return {"status": "ok", "tree": enc.value(data)}, enc
    pred = req["kind"] == "predictions"
    key = "predictions" if pred else "annotation"
    frames = data.get("results") if pred and isinstance(data, Mapping) else data
    found = detect_task(frames, key) if isinstance(frames, Mapping) else frame_spec(DEFAULT_TASK).task
    if not isinstance(found, Task):  # a registered task's frames have no checked framing: its own reader reads them
        return _error_header(InputError(f"holds frames of the {found} task, which olv2bench reads from that task's "
                                        "own format, not from a pickle"), None), enc
    quick = found
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the caller warns, on the frames it rebuilt
            if pred:  # warn=False: the caller counts (and warns) on the frames it rebuilt
                got: Any = predictions_from_dict(data, source=source, task=req["task"], warn=False)
            else:
                got = ground_truth_from_dict(data, source=source, task=req["task"], warn=False)
    except InputError as err:
        return _error_header(err, quick), enc
    except (MemoryError, RecursionError):
        raise
    except Exception as exc:  # numpy refusing the content where the rules did not look first
        text = str(exc)
        text = text if len(text) <= 100 else text[:97] + "..."
        return _error_header(InputError(f"cannot be read ({type(exc).__name__}: {text})"), quick), enc
    del data, frames
    header: Dict[str, Any] = {"status": "ok", "task": quick.value, "frames_task": got.task,
                              "metadata": enc.value(dict(got.metadata) if pred else {}),
                              "frame_meta": [] if pred else [[list(t), m.source, m.source_id] for t, m in got.meta.items()]}
    records = []
    for f in got.frames.values():
        records.append([type(f).__name__, [enc.value(getattr(f, name)) for name in _field_names(f)]])
    header["frames"] = records
    return header, enc


_FIELDS: Dict[type, List[str]] = {}


def _field_names(f: Any) -> List[str]:
    t = type(f)
    if t not in _FIELDS:
        _FIELDS[t] = [x.name for x in dataclasses.fields(f)]
    return _FIELDS[t]


def _write_all(fd: int, data: Any) -> None:
    view = memoryview(data).cast("B")
    while view:
        n = os.write(fd, view)
        view = view[n:]


#: The largest payload handed back in the caller's memory file (smaller ones, as most submissions' are): the worker
#: then ends without waiting for the caller to read it (whose threads share one GIL), while a larger one goes through
#: the pipe into :func:`_receiving_buffer`. (At 111 MB the memory file, whose shared pages are 4 KiB here, cost more
#: CPU than the pipe; at validation scale, 1.1 GB, the two read in the same time within this machine's noise.)
MEMFD_MAX_BYTES = 256 << 20


def _write_arrays(fd: int, arrays: List[Any]) -> None:
    """Write the arrays of a payload at their aligned offsets, each freed once written."""
    pending = bytearray()
    pos = 0
    for i in range(len(arrays)):
        a = arrays[i]
        arrays[i] = None  # written, then freed
        pad = -pos % _ALIGN
        if pad:
            pending += b"\0" * pad
            pos += pad
        if a.nbytes < 1 << 16:
            pending += a.tobytes()
        else:
            if pending:
                _write_all(fd, pending)
                pending = bytearray()
            _write_all(fd, a.reshape(-1).view(np.uint8))
        pos += a.nbytes
        if len(pending) >= 1 << 20:
            _write_all(fd, pending)
            pending = bytearray()
    if pending:
        _write_all(fd, pending)


def _send(fd: int, header: Dict[str, Any], enc: _Encoder, payload: int = -1) -> None:
    """Hand back: the framing's lengths and header on ``fd``, the payload after them there, or first (before the
    header) into the caller's memory file ``payload`` where one is given."""
    text = json.dumps(header, ensure_ascii=True, separators=(",", ":")).encode("ascii")
    head = _MAGIC + _LENGTHS.pack(len(text), enc.end) + text
    if payload >= 0 and enc.end:
        _write_arrays(payload, enc.arrays)
        _write_all(fd, head)
        return
    _write_all(fd, head)
    _write_arrays(fd, enc.arrays)


def _file_size_limit() -> int:
    """The most bytes this process may write into a file: its RLIMIT_FSIZE (a caller's ``ulimit -f``, inherited),
    which a memory file counts against too (the pipe does not)."""
    import resource

    soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    return sys.maxsize if soft == resource.RLIM_INFINITY else soft


def _worker(req: Mapping[str, Any], fd: int, out: int, payload: int, zygote: int) -> None:
    """A forked worker: set the limits, decode, validate, hand back (see the module docstring); never returns.
    ``payload``: the caller's memfd, where the payload goes (-1: after the header, on ``out``); ``zygote``: the
    zygote's pid, taken before the fork (a zygote gone by the time the worker runs is then noticed at once)."""
    try:
        die_with_parent(zygote)
        _set_limits(int(req["memory"]), float(req["cpu"]))
        try:
            header, enc = _work(dict(req, fd=fd))
        except MemoryError:
            header, enc = {"status": "memory"}, _Encoder()
        except RecursionError:
            header, enc = _error_header(InputError("not a loadable pickle: nested too deeply"), None), _Encoder()
        memfd_max = min(int(req.get("memfd_max", 0)), _file_size_limit())
        _send(out, header, enc, payload if enc.end <= memfd_max else -1)
    except MemoryError:
        os._exit(3)
    except BaseException:
        os._exit(4)
    os._exit(0)


def zygote_main() -> None:
    """The zygote (see :class:`_Zygote`): its socket is its standard input; never returns."""
    import array
    import gc
    import socket
    import threading  # noqa: F401  (imported before any fork, as the workers use it)

    from ..frames import dataset, tasks  # noqa: F401  (what the workers use, imported once)
    from . import pickle_decode  # noqa: F401

    if sys.platform.startswith("linux"):
        import ctypes  # noqa: F401  (for PR_SET_PDEATHSIG in the workers)
    gc.disable()  # a decoded tree holds millions of containers and no cycle worth collecting
    # Its caller decides: a Ctrl-C (SIGINT to the terminal's process group) or a SIGTERM to the group must not end
    # it under the caller (it ends with its socket); SIGCHLD ignored by the caller (inherited) would make waitpid
    # lose its workers' exit statuses; SIGXCPU ignored or blocked (inherited) would void the CPU limit.
    for sig, how in ((signal.SIGINT, signal.SIG_IGN), (signal.SIGTERM, signal.SIG_IGN),
                     (signal.SIGCHLD, signal.SIG_DFL), (signal.SIGXCPU, signal.SIG_DFL)):
        signal.signal(sig, how)
    signal.pthread_sigmask(signal.SIG_SETMASK, [])
    sock = socket.socket(fileno=0)
    children: Dict[int, int] = {}
    space = socket.CMSG_SPACE(3 * array.array("i").itemsize)
    while True:
        try:
            msg, ancillary, _flags, _addr = sock.recvmsg(1 << 16, space)
        except OSError:
            break
        if not msg:
            break
        fds: List[int] = []
        req: Any = None
        for level, kind, data in ancillary:
            if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
                got = array.array("i")
                got.frombytes(data[: len(data) - len(data) % got.itemsize])
                fds.extend(got)
        try:
            req = json.loads(msg)
            if req["op"] == "spawn" and "memory" not in req:  # the console script's (olv2bench.zygote.submit_early)
                memory, cpu, _wall = limits_of(int(req["size"]))
                req = dict(req, memory=memory, cpu=cpu, memfd_max=MEMFD_MAX_BYTES)
            if req["op"] == "spawn" and len(fds) in (2, 3):
                zygote = os.getpid()
                pid = os.fork()
                if pid == 0:
                    sock.close()
                    _worker(req, fds[0], fds[1], fds[2] if len(fds) == 3 else -1, zygote)
                children[pid] = 1
                answer: Dict[str, Any] = {"pid": pid}
            elif req["op"] == "wait" and req.get("pid") in children:
                del children[req["pid"]]
                answer = {"status": os.waitpid(req["pid"], 0)[1]}
            else:
                answer = {"error": "bad request"}
        except Exception as exc:  # a request that cannot be served is answered, never fatal
            answer = {"error": str(exc)[:200]}
        finally:
            for fd in fds:
                os.close(fd)
        answer["seq"] = req.get("seq") if isinstance(req, dict) else None
        try:
            sock.send(json.dumps(answer).encode())
        except OSError:
            break
    for pid in children:
        try:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        except OSError:
            pass
    os._exit(0)

"""The start of the pickle decoder's zygote, importable before numpy is.

:mod:`olv2bench.io.pickle_worker` decodes every pickle in workers forked by a
zygote: a fresh interpreter that imports numpy and the frame rules once. Its
start (about a tenth of a second) is on the critical path of every run that
reads a pickle. This module holds only what starting it needs (the standard
library), outside ``olv2bench.io`` (whose package imports the readers), so
that the command line can start it while its own imports are still under way
(:func:`start_early`); the decoder (:mod:`olv2bench.io.pickle_worker`) then
takes that process (:func:`take_early`) instead of starting one. The command line
may also ask it at once to decode the pickles it names (:func:`submit_early`): the
request waits on the zygote's socket until it has loaded numpy, and the decoder's
reader of the same file takes the worker's answer (:func:`take_submitted`), with the
same checks and messages as if it had asked itself. Nothing here starts a
process at import.
"""

from __future__ import annotations

import array
import json
import os
import socket
import stat
import subprocess
import sys
import time
from typing import List, Optional, Tuple

from .orphans import parent_death_source

__all__ = ["spawn", "start_early", "take_early", "Submitted", "submit_early", "take_submitted"]

#: Environment of the zygote and its workers: one thread for numpy's BLAS, few malloc arenas (address space is
#: limited), large arrays in their own mappings (freed, they leave at once).
ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MALLOC_ARENA_MAX": "2",
       "MALLOC_MMAP_THRESHOLD_": "65536"}
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: The zygote's start: the caller's import path, then the worker module without olv2bench's own package
#: ``__init__`` files (the readers and metrics: time the worker does not need).
BOOT = (
    "import json, os, sys, types\n"
    "r = json.loads(sys.argv[1])\n"
    "if r.get('parent'):\n"  # killed (SIGKILL) when its caller's thread that started it ends, its imports or not
    + parent_death_source("    ")
    + "    if os.getppid() != r['parent']:\n"
    "        os._exit(0)\n"
    "sys.path[:0] = r['path']\n"
    "for n, p in (('olv2bench', ''), ('olv2bench.io', 'io')):\n"
    "    m = types.ModuleType(n)\n"
    "    m.__path__ = [os.path.join(r['root'], 'olv2bench', p)]\n"
    "    sys.modules[n] = m\n"
    "from olv2bench.io.pickle_worker import zygote_main\n"
    "zygote_main()\n"
)

_EARLY: List[Tuple[int, "subprocess.Popen[bytes]", socket.socket]] = []


class Submitted:
    """A decoding :func:`submit_early` asked the early zygote for: what the decoder's reader needs to take it.

    Attributes
    ----------
    source, kind : str
        The file's name as given, and ``"predictions"`` or ``"ground_truth"`` (frames mode, no task insisted on).
    identity : tuple
        ``(st_dev, st_ino, st_size, st_mtime_ns, st_ctime_ns)`` of the file as opened and handed to the worker.
    out : int
        The read end of the worker's result pipe (-1 once taken or closed).
    payload : int
        The memory file the payload may come back in (-1: none).
    seq : int
        The request's number on the zygote's socket (its answer carries it).
    started : float
        ``time.monotonic()`` when it was asked: the wall-time limit runs from then.
    pid : int or None
        The worker, once the zygote's answer is read (None: not yet, or no worker was started).
    """

    __slots__ = ("source", "kind", "identity", "out", "payload", "seq", "started", "pid")

    def __init__(self, source: str, kind: str, identity: Tuple[int, ...], out: int, payload: int, seq: int) -> None:
        self.source, self.kind, self.identity = source, kind, identity
        self.out, self.payload, self.seq = out, payload, seq
        self.started = time.monotonic()
        self.pid: Optional[int] = None

    def close(self) -> None:
        """Close this side's descriptors (a worker still writing then ends on its closed pipe)."""
        for fd in (self.out, self.payload):
            if fd >= 0:
                os.close(fd)
        self.out = self.payload = -1


#: What :func:`submit_early` asked for in this process, in the order asked (their answers come in that order).
_SUBMITTED: List[Tuple[int, Submitted]] = []
#: The processes that ever asked (never cleared: the decoder's quick "was anything asked?" without its lock).
ASKED: List[int] = []


def import_path() -> List[str]:
    """The caller's import path as the zygote gets it (absolute entries, this package's root first)."""
    return [ROOT] + [p for p in sys.path if p and os.path.isabs(p) and p != ROOT]


def spawn(with_caller: bool = False) -> Tuple["subprocess.Popen[bytes]", socket.socket]:
    """Start a zygote: its process and the caller's end of its socket (its standard input).

    With ``with_caller`` (Linux), the zygote is killed when the thread calling this ends (``PR_SET_PDEATHSIG``):
    for a caller whose thread lasts as long as its process (the console script's main thread), so that the
    zygote goes with it even while it still imports numpy (it otherwise ends once it reads its socket's end).

    Raises
    ------
    OSError
        No interpreter to start, or no process or descriptor left.
    """
    if not sys.executable:  # an embedding application that names no interpreter (None or "")
        raise OSError("no Python interpreter to start: sys.executable is empty")
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    boot = {"path": import_path(), "root": ROOT, "parent": os.getpid() if with_caller else 0}
    try:
        # -S: no site module (its .pth files cost tens of ms here); the caller's import path is passed instead
        proc = subprocess.Popen([sys.executable, "-I", "-S", "-c", BOOT, json.dumps(boot)], stdin=theirs.fileno(),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env=dict(os.environ, **ENV), close_fds=True)
    except BaseException:
        ours.close()
        raise
    finally:
        theirs.close()
    return proc, ours


def start_early() -> bool:
    """Start this process's zygote now, for :func:`take_early` (at most one waits); whether one was started.

    A failure is silent: the decoder starts its zygote when it needs one and says then what went wrong. One never
    taken ends with this process (the end of its socket).
    """
    if _EARLY or not sys.platform.startswith("linux"):
        return False
    import threading

    try:  # (the console script's main thread: it lasts as long as the process)
        proc, sock = spawn(with_caller=threading.current_thread() is threading.main_thread())
    except OSError:
        return False
    _EARLY.append((os.getpid(), proc, sock))
    return True


def submit_early(source: str, kind: str) -> bool:
    """Ask the zygote :func:`start_early` started to decode the pickle ``source`` as ``kind``'s frames, now.

    The request (the decoder's, with the file and the result pipe attached)
    waits on the zygote's socket: nothing here waits for the zygote. The
    decoder computes the worker's limits from the file's size as for its own
    requests. A file that is not a regular non-empty one, or any failure, is
    left to its reader (False).
    """
    if not _EARLY or _EARLY[-1][0] != os.getpid() or kind not in ("predictions", "ground_truth"):
        return False
    try:
        fd = os.open(source, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except (OSError, ValueError):
        return False
    fds: List[int] = []
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size == 0:
            return False
        os.set_blocking(fd, True)
        payload = os.memfd_create("olv2bench-payload", getattr(os, "MFD_CLOEXEC", 1)) if hasattr(
            os, "memfd_create") else -1
        if payload >= 0:
            fds.append(payload)
        r, w = os.pipe()
        fds += [r, w]
        try:
            import fcntl

            fcntl.fcntl(w, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)  # as the decoder's own pipes
        except (ImportError, OSError):
            pass
        seq = len([1 for pid, _ in _SUBMITTED if pid == os.getpid()]) + 1
        request = {"op": "spawn", "size": st.st_size, "source": source, "mode": "frames", "kind": kind, "task": None,
                   "seq": seq}
        passed = (fd, w) if payload < 0 else (fd, w, payload)
        sock = _EARLY[-1][2]
        sock.sendmsg([json.dumps(request).encode()], [(socket.SOL_SOCKET, socket.SCM_RIGHTS, array.array("i", passed))])
    except (OSError, ValueError, TypeError):
        for other in fds:
            os.close(other)
        return False
    finally:
        os.close(fd)
    os.close(w)  # the worker holds its end
    identity = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    _SUBMITTED.append((os.getpid(), Submitted(source, kind, identity, r, payload, seq)))
    ASKED.append(os.getpid())
    return True


def take_submitted() -> List[Submitted]:
    """What :func:`submit_early` asked for in this process (none from a parent through a fork), handed out once."""
    mine = [sub for pid, sub in _SUBMITTED if pid == os.getpid()]
    del _SUBMITTED[:]
    return mine


def take_early() -> Optional[Tuple["subprocess.Popen[bytes]", socket.socket]]:
    """The zygote :func:`start_early` started in this process (None: none, or it was another process's)."""
    while _EARLY:
        pid, proc, sock = _EARLY.pop()
        if pid == os.getpid() and proc.poll() is None:
            return proc, sock
        if pid == os.getpid():  # it ended already: reaped here, the decoder starts another
            sock.close()
            proc.wait()
        # else inherited through a fork: the parent's, not ours to use or to reap
    return None

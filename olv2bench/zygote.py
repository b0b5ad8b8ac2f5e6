"""The start of the pickle decoder's zygote, importable before numpy is.

:mod:`olv2bench.io.pickle_worker` decodes every pickle in workers forked by a
zygote: a fresh interpreter that imports numpy and the frame rules once. Its
start (about a tenth of a second) is on the critical path of every run that
reads a pickle. This module holds only what starting it needs (the standard
library), outside ``olv2bench.io`` (whose package imports the readers), so
that the command line can start it while its own imports are still under way
(:func:`start_early`); the decoder (:mod:`olv2bench.io.pickle_worker`) then
takes that process (:func:`take_early`) instead of starting one. Nothing here starts a
process at import.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from typing import List, Optional, Tuple

__all__ = ["spawn", "start_early", "take_early"]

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
    "sys.path[:0] = r['path']\n"
    "for n, p in (('olv2bench', ''), ('olv2bench.io', 'io')):\n"
    "    m = types.ModuleType(n)\n"
    "    m.__path__ = [os.path.join(r['root'], 'olv2bench', p)]\n"
    "    sys.modules[n] = m\n"
    "from olv2bench.io.pickle_worker import zygote_main\n"
    "zygote_main()\n"
)

_EARLY: List[Tuple[int, "subprocess.Popen[bytes]", socket.socket]] = []


def import_path() -> List[str]:
    """The caller's import path as the zygote gets it (absolute entries, this package's root first)."""
    return [ROOT] + [p for p in sys.path if p and os.path.isabs(p) and p != ROOT]


def spawn() -> Tuple["subprocess.Popen[bytes]", socket.socket]:
    """Start a zygote: its process and the caller's end of its socket (its standard input).

    Raises
    ------
    OSError
        No interpreter to start, or no process or descriptor left.
    """
    if not sys.executable:  # an embedding application that names no interpreter (None or "")
        raise OSError("no Python interpreter to start: sys.executable is empty")
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    boot = {"path": import_path(), "root": ROOT}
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
    try:
        proc, sock = spawn()
    except OSError:
        return False
    _EARLY.append((os.getpid(), proc, sock))
    return True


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

"""A child process that never outlives its parent (standard library only).

olv2bench's own children, the pickle decoder's workers (forked by the zygote), the F-score worker beside
the other metrics and ``jobs``' pool workers (forked or spawned by the scoring process), call
:func:`die_with_parent` first, so that a parent killed by any signal, SIGKILL included, leaves no process behind.
(The console script's early zygote and ``trend --x``'s matcher, started as interpreters, set the same
parent-death signal in their first lines; another zygote ends at the end of its socket.)
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from typing import Optional

__all__ = ["die_with_parent", "parent_death_source", "stopped", "ORPHAN_EXIT"]

#: The status a child exits with on finding its parent gone.
ORPHAN_EXIT = 70
#: prctl's option that has the kernel signal a process when its parent (the thread that started it) ends.
_PR_SET_PDEATHSIG = 1
_PRCTL_REFUSED = (ImportError, OSError, AttributeError)  # (ImportError: a Python built without _ctypes)


def parent_death_source(indent: str = "") -> str:
    """Python source (lines prefixed by ``indent``) that asks for SIGKILL at the parent's end as
    :func:`die_with_parent` does, for a child started as a fresh interpreter (``python -c``), which imports
    nothing of olv2bench before these lines; it needs ``sys`` imported."""
    lines = (
        "if sys.platform.startswith('linux'):",
        "    try:",
        "        import ctypes",
        f"        ctypes.CDLL(None).prctl({_PR_SET_PDEATHSIG}, {int(signal.SIGKILL)})",
        f"    except ({', '.join(e.__name__ for e in _PRCTL_REFUSED)}):",
        "        pass",
    )
    return "".join(indent + line + "\n" for line in lines)


def die_with_parent(parent: int) -> None:
    """Make this process exit when the process ``parent`` (its parent at the fork) ends.

    ``PR_SET_PDEATHSIG`` (SIGKILL) where Linux has it, and a daemon thread that checks every half second that
    the parent is still the one it was (elsewhere, or if the prctl call is refused); a parent already gone is an
    exit at once.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        except _PRCTL_REFUSED:
            pass

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(ORPHAN_EXIT)

    if os.getppid() != parent:
        os._exit(ORPHAN_EXIT)
    try:
        threading.Thread(target=watch, daemon=True).start()
    except RuntimeError:  # no thread left (RLIMIT_NPROC, a container's pids limit): the prctl alone, where it took
        pass


def stopped(pid: Optional[int]) -> bool:
    """Whether the process ``pid`` is stopped by a signal (SIGSTOP, SIGTSTP: state ``T`` in ``/proc``), a child that
    would never answer. False where it runs, is gone, or nothing says; False too for a tracing stop (``t``: a
    debugger's breakpoint, or each system call under ``strace -f``), which its tracer ends: a process being debugged
    is waited for, not killed."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            state = fh.read().rpartition(b")")[2].split()[:1]
    except OSError:
        return False
    return state == [b"T"]

"""Helpers shared by the test modules (import as ``from helpers import ...``)."""

from __future__ import annotations

import contextlib
import dataclasses
import dis
import io
import os
import subprocess
import sys
import warnings
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

import pytest

import olv2bench.cli


@dataclasses.dataclass(frozen=True)
class CliRun:
    """What one command-line run returned and printed (the fields of ``subprocess.CompletedProcess``)."""

    returncode: int
    stdout: str
    stderr: str


def _checked(run: CliRun, args: tuple, check: bool) -> CliRun:
    if check and run.returncode != 0:
        raise AssertionError(f"olv2bench {' '.join(map(str, args))} exited {run.returncode}: {run.stderr[-2000:]}")
    return run


def run_cli(*args: str, cwd: Optional[str] = None, check: bool = False) -> CliRun:
    """``olv2bench ARGS...`` in this process, through :func:`olv2bench.cli.main`, with its output captured.

    With ``check``, a non-zero exit fails the test (as ``subprocess.run(..., check=True)`` would).
    """
    out, err = io.StringIO(), io.StringIO()
    old = os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = olv2bench.cli.main([str(a) for a in args])
            except SystemExit as exc:  # argparse's usage errors
                code = exc.code if isinstance(exc.code, int) else 2
    finally:
        os.chdir(old)
    return _checked(CliRun(code, out.getvalue(), err.getvalue()), args, check)


def run_cli_process(*args: str, cwd: Optional[str] = None, check: bool = False) -> CliRun:
    """``python -m olv2bench ARGS...`` as a child process (the smoke tests of the real entry point)."""
    res = subprocess.run([sys.executable, "-m", "olv2bench", *map(str, args)], capture_output=True, text=True, cwd=cwd)
    return _checked(CliRun(res.returncode, res.stdout, res.stderr), args, check)


def _processes() -> Iterator[Tuple[int, List[str]]]:
    """Every process's pid and the fields of ``/proc/PID/stat`` after its name (state, parent, group, session...)."""
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
            except OSError:  # ended meanwhile
                continue
            yield int(name), fields


def children_of(pid: int) -> List[int]:
    """Pids whose parent is ``pid``, zombies included."""
    return [p for p, fields in _processes() if int(fields[1]) == pid]


def session_of(sid: int) -> Dict[int, str]:
    """Pids and states of the processes of session ``sid``."""
    return {p: fields[0] for p, fields in _processes() if int(fields[3]) == sid}


def quiet(call: Callable[[], Any]) -> Any:
    """``call()``, refusing any DeprecationWarning (the documented ways)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        return call()


def deprecated(call: Callable[[], Any], replacement: str) -> Any:
    """``call()``, which must warn once, at a line of ``call`` (the test's lambda), naming ``replacement``."""
    code = call.__code__  # type: ignore[attr-defined]
    with pytest.warns(DeprecationWarning) as seen:
        out = call()
    mine = [w for w in seen if issubclass(w.category, DeprecationWarning)]
    assert len(mine) == 1 and replacement in str(mine[0].message), [str(w.message) for w in mine]
    # Attributed to the user's call, not to olv2bench nor to another line of the test.
    assert (mine[0].filename, mine[0].lineno) in {(code.co_filename, line) for _, line in dis.findlinestarts(code)}, \
        (mine[0].filename, mine[0].lineno, code.co_filename, code.co_firstlineno)
    return out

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


def _aside(monkeypatch):
    """The F-score beside the other metrics from the smallest run on, 2 frames a chunk; the calls of
    ``_with_fscore_aside``, so that a test of its path fails where the path was not taken (a thread left by another
    test rules it out: :func:`olv2bench.parallel._one_thread`)."""
    monkeypatch.setattr(parallel, "FSCORE_ASIDE_PAIRS", 1)
    monkeypatch.setattr(parallel, "_ASIDE_CHUNK", 2)
    calls = []
    real = parallel._with_fscore_aside

    def counted(*args, **kwargs):
        calls.append(len(args[0]))
        return real(*args, **kwargs)

    monkeypatch.setattr(parallel, "_with_fscore_aside", counted)
    return calls


@needs_fork
@pytest.mark.parametrize("how", ["no /dev/shm", "no semaphores"])
def test_fscore_aside_without_shared_memory_gives_the_number(monkeypatch, how):
    """Where multiprocessing has no shared memory (a missing, full or read-only /dev/shm) or no semaphores (AWS
    Lambda: ENOSYS) for the worker's chunk claim, the F-score is computed in process: the same numbers (it was
    an OSError out of ``evaluate``, exit 2 "/dev/shm/pym-...: Read-only file system" on the command line)."""
    pred, gt = case_paths("public-ties")
    want = _in_process(monkeypatch, gt, pred)
    calls = _aside(monkeypatch)
    if how == "no /dev/shm":
        monkeypatch.setattr(multiprocessing.heap.BufferWrapper, "_heap", multiprocessing.heap.Heap())
        monkeypatch.setattr(multiprocessing.heap.Arena, "_dir_candidates", ["/nonexistent/dev/shm"])
    else:
        import _multiprocessing

        def refused(*args, **kwargs):
            raise OSError(38, "Function not implemented")

        monkeypatch.setattr(_multiprocessing, "SemLock", refused)
    assert _scored(gt, pred) == want and calls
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
    calls = _aside(monkeypatch)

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
    assert got == want and calls
    assert multiprocessing.active_children() == []


#: A ``numpy`` found first on the import path, for the console script's imports: the decoder's zygote (an isolated
#: interpreter) hangs in it; the command line's own import waits a second, then takes the real numpy.
_SLOW_NUMPY = '''
import os, sys, time
if sys.flags.isolated:
    time.sleep(60)
else:
    time.sleep(1.0)
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != here]
    del sys.modules["numpy"]
    import numpy
    sys.modules["numpy"] = numpy
'''


def _session(sid):
    """``(pid, state, cmdline)`` of the processes of session ``sid`` (zombies included)."""
    found = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat", "rb") as fh:
                    fields = fh.read().rpartition(b")")[2].split()
                with open(f"/proc/{d}/cmdline", "rb") as fh:
                    cmd = fh.read()
            except OSError:
                continue
            if int(fields[3]) == sid:
                found.append((int(d), fields[0].decode(), cmd))
    return found


def _session_empties(sid, seconds=5.0):
    """Wait until session ``sid`` has no process left but zombies (an orphan's zombie is init's to reap)."""
    import time

    deadline = time.monotonic() + seconds
    while True:
        left = [p for p in _session(sid) if p[1] != "Z"]
        if not left:
            return
        assert time.monotonic() < deadline, f"left behind: {left}"
        time.sleep(0.05)


def _end_session(proc):
    """Kill whatever is left of ``proc``'s session, and ``proc`` (a test's cleanup, whatever it found)."""
    import signal

    for pid, _, _ in _session(proc.pid):
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    proc.kill()
    proc.wait()


@pytest.mark.skipif(not os.path.isdir("/proc/self") or not hasattr(os, "memfd_create"), reason="Linux only")
@pytest.mark.parametrize("sig", ["SIGKILL", "SIGTERM", "SIGINT"])
def test_a_parent_killed_during_the_console_imports_leaves_no_zygote(tmp_path, sig):
    """The console script starts the decoder's zygote (and its first decodings) before importing the command line;
    the parent killed there (SIGKILL, SIGTERM; SIGINT: exit 130) takes the zygote with it. (It lived on until
    it had imported numpy and read its socket's end: here a minute, usually a tenth of a second.)"""
    import signal
    import subprocess
    import sys
    import time

    pred, gt = case_paths("public-ties")
    (tmp_path / "numpy.py").write_text(_SLOW_NUMPY)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-m", "olv2bench", "score", pred, gt], env=env,
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 20
        while not any(b"-I" in cmd for pid, state, cmd in _session(proc.pid) if pid != proc.pid):
            assert proc.poll() is None and time.monotonic() < deadline, "no zygote started"
            time.sleep(0.02)
        os.kill(proc.pid, getattr(signal, sig))
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == (130 if sig == "SIGINT" else -getattr(signal, sig)), err
        _session_empties(proc.pid)
    finally:
        _end_session(proc)


def _fds():
    return len(os.listdir("/proc/self/fd"))


@needs_fork
@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="counts descriptors through /proc")
@pytest.mark.parametrize("how", ["no process", "no descriptor"])
def test_fscore_aside_worker_that_cannot_start_leaves_no_descriptor(monkeypatch, how):
    """A worker that cannot start (fork refused: RLIMIT_NPROC, EAGAIN; or RLIMIT_NOFILE reached) costs no descriptor
    (multiprocessing's fork start leaves its pipes open there: 4 descriptors lost at each ``evaluate``, until the
    caller's own ``open`` fails), and the numbers are the same."""
    import resource

    pred, gt = case_paths("public-ties")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)
        g, p = olv2bench.open_ground_truth(gt), olv2bench.open_predictions(pred)
    want = _in_process(monkeypatch, g, p)
    calls = _aside(monkeypatch)
    # The first run beside the rest opens multiprocessing's shared-memory arena (two descriptors of a deleted
    # /dev/shm file, kept and reused for the process's life): counted from the second on, as a test run alone sees.
    assert _scored(g, p) == want and calls
    del calls[:]
    if how == "no process":
        def refused():
            raise BlockingIOError(11, "Resource temporarily unavailable")

        monkeypatch.setattr(os, "fork", refused)
        before = _fds()
        for _ in range(3):
            assert _scored(g, p) == want
        assert _fds() == before and len(calls) == 3
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    for extra in range(8):  # where the claim, the result pipe, one or both of the start's pipes fail
        before = _fds()
        resource.setrlimit(resource.RLIMIT_NOFILE, (before + extra, hard))
        try:
            got = _scored(g, p)
        finally:
            resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
        assert got == want and _fds() == before and len(calls) == extra + 1, extra


@needs_fork
def test_fscore_aside_not_where_sigchld_is_ignored(monkeypatch):
    """A caller ignoring SIGCHLD (a training loop's choice; inherited) has its children reaped by the kernel unseen:
    the F-score is computed in process (multiprocessing counted the worker as running for ever, one more at each
    ``evaluate``, and would SIGTERM those pids, by then maybe other processes', at exit)."""
    import signal

    pred, gt = case_paths("public-ties")
    want = _in_process(monkeypatch, gt, pred)
    calls = _aside(monkeypatch)
    assert _scored(gt, pred) == want and calls  # (beside the rest, where SIGCHLD is not ignored)
    del calls[:]
    old = signal.signal(signal.SIGCHLD, signal.SIG_IGN)
    children = set(multiprocessing.process._children)
    try:
        got = _scored(gt, pred)
        stale = multiprocessing.active_children()
    finally:
        signal.signal(signal.SIGCHLD, old)
        multiprocessing.process._children.intersection_update(children)  # (none signalled at this test's exit)
    assert got == want and stale == [] and calls == []


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads a process's state through /proc")
def test_a_stopped_decoder_zygote_is_replaced():
    """The decoder's zygote stopped (SIGSTOP) never answers: the caller kills it and starts another, the same
    frames (it waited forever for the answer)."""
    import signal

    from olv2bench.io import pickle_worker

    pred, gt = case_paths("public-ties")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)
        want = olv2bench.open_predictions(pred)
        z = pickle_worker._ZYGOTE[0]
        os.kill(z.proc.pid, signal.SIGSTOP)
        _alarm(60, "the caller waited forever for a stopped zygote")
        try:
            got = olv2bench.open_predictions(pred)
        finally:
            _no_alarm()
            if z.proc.poll() is None:
                z.proc.kill()
                z.proc.wait()
    assert z.proc.returncode == -signal.SIGKILL and pickle_worker._ZYGOTE[0] is not z
    assert list(got.frames) == list(want.frames)
    assert all(got.frames[t].lanes.xyz.tobytes() == want.frames[t].lanes.xyz.tobytes() for t in want.frames)


_FSIZE_RUN = '''
import json, resource, sys, warnings
resource.setrlimit(resource.RLIMIT_FSIZE, (16384, 16384))  # a caller's ulimit -f, inherited by the decoder
warnings.simplefilter("ignore")
from olv2bench.cli.main import main
from olv2bench.errors import InputError
from olv2bench.io.pickle_io import restricted_loads
rc = main(["score", sys.argv[1], sys.argv[2], "--json"])
try:
    restricted_loads(open(sys.argv[2], "rb").read(), "gt.pkl")
except InputError as err:
    sys.stderr.write("refused: %s\\n" % err)
sys.exit(rc)
'''


@pytest.mark.skipif(not hasattr(os, "memfd_create"), reason="the payload comes back in a memory file on Linux")
def test_a_small_file_size_limit_still_gives_the_numbers():
    """A caller's RLIMIT_FSIZE (``ulimit -f``) smaller than a decoded payload: the worker hands it back on its pipe,
    which the limit does not count, the same numbers (a memory file counts against it: every valid pickle was
    "could not be decoded within its limits: the decoder ended with exit status 4"); ``restricted_loads``, whose
    bytes go into a memory file here, is one line naming the limit (it was OSError: File too large)."""
    import subprocess
    import sys

    from helpers import run_cli

    pred, gt = case_paths("public-ties")
    assert os.path.getsize(gt) > 16384
    # (-B: no .pyc written under the limit, which CPython would leave truncated)
    res = subprocess.run([sys.executable, "-B", "-c", _FSIZE_RUN, pred, gt], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout == run_cli("score", pred, gt, "--json", check=True).stdout
    refused = [line for line in res.stderr.splitlines() if line.startswith("refused: ")]
    assert refused == ["refused: gt.pkl: could not be decoded: its 63,284 bytes are over this process's file-size "
                       "limit (RLIMIT_FSIZE, ulimit -f), which the decoder's copy of them counts against"], res.stderr


_MANY_FILES = '''
import os, resource, sys, warnings
hard = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
resource.setrlimit(resource.RLIMIT_NOFILE, (min(4096, hard), hard))  # (the test needs a hard limit of 2048 or more)
held = [os.open(os.devnull, os.O_RDONLY) for _ in range(1100)]  # a training loop's open files
warnings.simplefilter("ignore")
import olv2bench
r = olv2bench.evaluate(sys.argv[2], sys.argv[1])
print(repr(r["OLS"]), repr(r["F_score"]))
'''


@pytest.mark.skipif(not hasattr(os, "memfd_create"), reason="Linux")
def test_a_caller_holding_many_files_reads_pickles():
    """A caller with more than 1024 descriptors open (a training loop's files and sockets, under a raised
    RLIMIT_NOFILE): the decoder's waits take descriptors from 1024 on, the same numbers (``select`` refused them:
    ValueError "filedescriptor out of range in select()" out of every pickle read)."""
    import resource
    import subprocess
    import sys

    if resource.getrlimit(resource.RLIMIT_NOFILE)[1] < 2048:
        pytest.skip("the hard descriptor limit is below 2048")
    pred, gt = case_paths("public-ties")
    res = subprocess.run([sys.executable, "-c", _MANY_FILES, pred, gt], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)
        want = olv2bench.evaluate(gt, pred)
    assert res.stdout.split() == [repr(want["OLS"]), repr(want["F_score"])]


def _threads_refused(monkeypatch, which):
    """``threading.Thread.start`` fails as where no thread is left (RLIMIT_NPROC, a container's pids limit), for the
    threads ``which(thread)`` picks."""
    import threading

    real = threading.Thread.start

    def start(self):
        if which(self):
            raise RuntimeError("can't start new thread")
        return real(self)

    monkeypatch.setattr(threading.Thread, "start", start)


def test_no_thread_left_for_a_prefetch_reads_the_pickles_anyway(monkeypatch):
    """The command line's prefetch of the GT and first PRED (a hint) cannot start its thread: the readers decode
    the files themselves, the same output (it was exit 3, "internal error: RuntimeError: can't start new
    thread")."""
    from helpers import run_cli

    pred, gt = case_paths("public-ties")
    want = run_cli("score", pred, gt, check=True)
    _threads_refused(monkeypatch, lambda t: t.name == "olv2bench-pickle-prefetch")
    got = run_cli("score", pred, gt)
    assert (got.returncode, got.stdout, got.stderr) == (0, want.stdout, want.stderr)


@needs_fork
def test_no_thread_left_in_the_fscore_worker_prints_nothing(monkeypatch, capfd):
    """The F-score worker cannot start its parent-watching thread: it works on (the parent-death signal watches),
    and nothing reaches stderr (it printed multiprocessing's traceback of the RuntimeError), the same numbers."""
    pred, gt = case_paths("public-ties")
    want = _in_process(monkeypatch, gt, pred)
    calls = _aside(monkeypatch)
    parent = os.getpid()
    _threads_refused(monkeypatch, lambda t: os.getpid() != parent)
    capfd.readouterr()
    assert _scored(gt, pred) == want and calls
    assert capfd.readouterr().err == ""


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="Linux: the matcher dies with its caller by prctl")
def test_the_trend_pattern_matcher_dies_with_its_caller():
    """``trend --x`` matches in a child interpreter, killed by its caller after 2 s. A caller killed before that
    (``timeout``'s SIGTERM) takes the child with it (it ran on, for minutes on a backtracking pattern)."""
    import signal
    import subprocess
    import sys
    import time

    code = "from olv2bench.plots.trend import _pattern_groups; _pattern_groups('(a|aa)+(\\\\d)', ['a' * 40 + 'b'])"
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    try:
        deadline = time.monotonic() + 20
        while not any(b"-I" in cmd for pid, state, cmd in _session(proc.pid) if pid != proc.pid):
            assert proc.poll() is None and time.monotonic() < deadline, "no matcher started"
            time.sleep(0.02)
        time.sleep(0.3)  # (the matcher is matching)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        _session_empties(proc.pid)
    finally:
        _end_session(proc)


_JOBS_RUN = '''
import sys, time, warnings
warnings.simplefilter("ignore")
import olv2bench
from olv2bench import parallel
from olv2bench.frames.pairing import pair_frames
gt, pred = olv2bench.open_ground_truth(sys.argv[2]), olv2bench.open_predictions(sys.argv[1])
parallel._chunk_evidence = lambda args: time.sleep(60)  # (inherited by the forked workers: still busy when killed)
parallel.evidence_for_pairs(list(pair_frames(gt, pred)), olv2bench.EvalConfig(), ("v1.0",), jobs=2)
'''


@needs_fork
@pytest.mark.parametrize("sig", ["SIGKILL", "SIGTERM"])
def test_jobs_workers_die_with_their_parent(sig):
    """``--jobs N``'s worker processes die with a parent killed while they score (they were left behind for good:
    a pool's worker waits on its call queue, whose write end it holds itself)."""
    import signal
    import subprocess
    import sys
    import time

    pred, gt = case_paths("public-ties")
    proc = subprocess.Popen([sys.executable, "-c", _JOBS_RUN, pred, gt], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 30
        while len([p for p in _session(proc.pid) if p[1] != "Z" and b"-I" not in p[2]]) < 3:
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.05)
        os.kill(proc.pid, getattr(signal, sig))
        proc.wait(timeout=30)
        _session_empties(proc.pid)
    finally:
        _end_session(proc)


_NO_CTYPES = '''
import os, sys
sys.modules["ctypes"] = None  # a Python built without _ctypes: "import ctypes" is an ImportError
from olv2bench.orphans import die_with_parent
die_with_parent(os.getppid())
print("watched")
'''


def test_die_with_parent_without_ctypes_falls_back_to_its_thread():
    """Where ``ctypes`` cannot be imported, :func:`~olv2bench.orphans.die_with_parent` (the first call of every
    decoder worker, F-score worker and ``jobs`` pool worker) is left to its watching thread (an ImportError out of
    it failed each of those workers: every pickle "could not be decoded", a broken ``jobs`` pool)."""
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", _NO_CTYPES], capture_output=True, text=True, timeout=60)
    assert (res.returncode, res.stdout, res.stderr) == (0, "watched\n", "")


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="Linux only")
def test_stopped_is_a_signal_stop_only():
    """``orphans.stopped``: True for a child stopped by SIGSTOP (state T), False while it runs and once it is gone (a
    tracing stop, state t, is a debugger's, and is waited for: not testable without a tracer here)."""
    import signal
    import subprocess
    import sys
    import time

    from olv2bench.orphans import stopped

    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert not stopped(proc.pid)
        os.kill(proc.pid, signal.SIGSTOP)
        deadline = time.monotonic() + 10
        while not stopped(proc.pid):
            assert time.monotonic() < deadline, "never seen stopped"
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGCONT)
        deadline = time.monotonic() + 10
        while stopped(proc.pid):
            assert time.monotonic() < deadline, "still stopped after SIGCONT"
            time.sleep(0.01)
    finally:
        proc.kill()
        proc.wait()
    assert not stopped(proc.pid) and not stopped(None)

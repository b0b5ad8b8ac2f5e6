"""Hostile pickles and unlucky callers of the pickle worker: streams whose meaning ``pickle.loads`` changes after the
fact, and a caller that ignores SIGCHLD, is interrupted with its process group, forks, or cannot start the decoder.

Each was a defect: a silently different array, a wrong reason, an interrupt turned into an internal error, a
deadlocked fork, exit 3.
"""

import os
import pickle
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest
from conftest import examples
from helpers import children_of
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from olv2bench.errors import InputError
from olv2bench.io.pickle_io import restricted_loads

#: ``numpy.dtype(code, False, True)`` and numpy's state for it, with byte order ``order``.
_DT = b"cnumpy\ndtype\nX\x02\x00\x00\x00%s\x89\x88\x87R"
_STATE = b"(K\x03X\x01\x00\x00\x00%sNNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb"


def _reference(data):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy 2 warns about numpy.core
        try:
            return pickle.loads(data)
        except Exception as exc:
            return exc


def _same_or_refused(data):
    """olv2bench's tree equals pickle.loads' (values and dtypes) or the stream is refused with one line."""
    want = _reference(data)
    try:
        got = restricted_loads(data, "x.pkl")
    except InputError as err:
        assert str(err).startswith("x.pkl: ") and "\n" not in str(err), str(err)
        return None
    assert not isinstance(want, Exception), f"pickle.loads fails ({want!r}), olv2bench read {got!r}"
    assert type(got) is type(want) and len(got) == len(want)
    for g, w in zip(got, want) if isinstance(want, list) else [(got, want)]:
        assert g.dtype == w.dtype and g.shape == w.shape, (g, w)
        if w.dtype.kind == "b":  # a byte 2 is numpy's True (olv2bench stores 1)
            assert g.tolist() == w.tolist(), (g, w)
        else:
            assert g.tobytes() == w.tobytes(), (g, w)
    return got


def _reconstruct_f4(order, raw, keep_dtype=b""):
    """An array by ``_reconstruct`` + numpy's state, its dtype memoised in slot 14 (no state: numpy's default)."""
    return (b"cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R"
            + b"(K\x01K%c\x85" % (len(raw) // 4) + _DT % b"f4" + keep_dtype + b"\x89C%c" % len(raw) + raw + b"tb")


def test_dtype_given_its_state_after_an_array_used_it():
    """numpy's BUILD changes a dtype in place, so an array that already uses it is retyped after the fact
    (pickle.loads: 4.6e-41, big-endian); olv2bench read 1.0 (float32) from the same bytes. Now refused."""
    raw = np.array([1.0, 2.0], "<f4").tobytes()
    data = b"\x80\x03" + _reconstruct_f4(b"<", raw, b"q\x0e") + b"h\x0e" + _STATE % b">" + b"0."
    assert _reference(data).dtype.str == ">f4"
    assert _same_or_refused(data) is None
    # The same dtype given its state first, as numpy writes it: read as pickle.loads reads it
    data = b"\x80\x03" + (b"cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R"
                          b"(K\x01K\x02\x85" + _DT % b"f4" + _STATE % b">" + b"\x89C\x08" + raw + b"tb.")
    assert _same_or_refused(data) is not None


def _frombuffer_list(code, order, raw, setitem=b""):
    """``[_frombuffer(bytearray(raw), dtype, (n,), "C")]``, then ``SETITEM`` on the bytearray (memo slot 1)."""
    return (b"\x80\x04]cnumpy.core.numeric\n_frombuffer\n(cbuiltins\nbytearray\nC%c" % len(raw) + raw + b"\x85Rq\x01"
            + _DT % code + _STATE % order + b"K%c\x85X\x01\x00\x00\x00CtRa" % (len(raw) // np.dtype(code).itemsize)
            + setitem + b".")


@pytest.mark.parametrize("code,order,raw,setitem", [
    (b"b1", b"|", b"\x01\x00", b"h\x01K\x01K\x01s0"),  # bool made True after the fact: the kit sees True
    (b"b1", b"|", b"\x01\x00", b"h\x01K\x01K\x02s0"),  # ... a byte 2: numpy's True, refused (never False)
    (b"b1", b"|", b"\x01\x00\x01", b""),
    (b"f4", b">", b"\x00\x00\x80?", b"h\x01K\x00K\x40s0"),
    (b"f4", b"<", b"\x00\x00\x80?", b"h\x01K\x03K\x40s0"),
])
def test_array_over_a_bytearray_changed_later(code, order, raw, setitem):
    """Protocol 5 writes arrays over a bytearray; SETITEM on it later changes numpy's array. olv2bench's bool arrays
    were a copy made before it (True, False where pickle.loads has True, True)."""
    _same_or_refused(_frombuffer_list(code, order, raw, setitem))


def test_array_state_with_bytearray_data_is_refused_as_numpy_does():
    """numpy's __setstate__ and scalar() take bytes only ("pickle not returning string"); olv2bench read them."""
    data = (b"\x80\x04cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R(K\x01K\x01\x85"
            + _DT % b"f4" + _STATE % b"<" + b"\x89cbuiltins\nbytearray\nC\x04\x00\x00\x80?\x85Rtb.")
    assert isinstance(_reference(data), TypeError)
    assert _same_or_refused(data) is None
    data = (b"\x80\x04cnumpy.core.multiarray\nscalar\n" + _DT % b"f4" + _STATE % b"<"
            + b"cbuiltins\nbytearray\nC\x04\x00\x00\x80?\x85R\x86R.")  # a scalar: numpy wants bytes too
    assert isinstance(_reference(data), TypeError)
    with pytest.raises(InputError, match="x.pkl: not a loadable pickle: refused numpy scalar"):
        restricted_loads(data, "x.pkl")


def _python(code, *args):
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code), *args], capture_output=True, text=True,
                          timeout=120, env=dict(os.environ, PYTHONPATH=os.environ.get("PYTHONPATH", "")))
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.split("\n")


def _sub(tmp_path):
    from conftest import ROOT

    return str(ROOT / "fixtures" / "conformance" / "public-edge" / "pred.pkl")


_TRAINING_LOOP = """
import os, signal, sys, warnings
warnings.simplefilter("ignore")
signal.signal(signal.SIGINT, signal.default_int_handler)  # a test runner's worker may ignore SIGINT: not this caller
signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # as some training loops do: waitpid then loses exit statuses
signal.signal(signal.SIGXCPU, signal.SIG_IGN)  # ... and ignored or blocked signals pass exec: the CPU limit lost
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGXCPU, signal.SIGTERM})
os.setpgid(0, 0)  # a process group of its own (the zygote joins it), as a terminal's foreground job
from olv2bench.errors import InputError
from olv2bench.io import pickle_worker as pw
from olv2bench.io.pickle_io import load_predictions
bomb, sub = sys.argv[1:]
try:
    load_predictions(bomb)
except InputError as err:
    print(err)
z = pw._ZYGOTE[0].proc.pid
with open(f"/proc/{z}/status") as fh:
    masks = dict(line.split(":\\t") for line in fh.read().splitlines() if line.startswith("Sig"))
ignored = int(masks["SigIgn"], 16)
print(bool(ignored >> (signal.SIGINT - 1) & 1), bool(ignored >> (signal.SIGCHLD - 1) & 1),
      bool(ignored >> (signal.SIGXCPU - 1) & 1), int(masks["SigBlk"], 16))
try:
    os.killpg(0, signal.SIGINT)  # a Ctrl-C: to the whole process group, the zygote too
    signal.pause()
except KeyboardInterrupt:
    pass
print(len(load_predictions(sub).frames) > 0, pw._ZYGOTE[0].proc.pid == z)
"""


def test_a_training_loop_ignoring_sigchld_and_interrupted_with_its_group(tmp_path):
    """SIGCHLD ignored by the caller (inherited by the zygote): a crashed worker was "ended with exit status 0"; a
    Ctrl-C (SIGINT to the process group) killed the zygote, and the interrupted read raised EOFError (exit 3) or
    ConnectionResetError instead of KeyboardInterrupt. SIGXCPU ignored or blocked: a CPU-bound stream ran to the
    wall limit (20 s, "took more than its 20 s") instead of its 3 s of CPU."""
    bomb = tmp_path / "deep.pkl"
    bomb.write_bytes(b"\x80\x02}" + b"(" * 1_000_000 + b"t" * 1_000_000 + b"Ns.")  # a tuple key that crashes hashing
    out = _python(_TRAINING_LOOP, str(bomb), _sub(tmp_path))
    assert out[0] == f"{bomb}: could not be decoded within its limits: it crashed the decoder (SIGSEGV)", out
    assert out[1] == "True False False 0", out  # the zygote ignores SIGINT, not SIGCHLD nor SIGXCPU; blocks none
    assert out[2] == "True True", out  # the same zygote still serves


def test_a_crashed_worker_leaves_no_core_file(tmp_path):
    """A stream that crashes the decoder (SIGSEGV while hashing a deep tuple key) under ``ulimit -c unlimited`` (dev
    containers, clusters) left a core file of ~100 MB in the caller's folder."""
    import resource

    try:
        with open("/proc/sys/kernel/core_pattern") as fh:
            pattern = fh.read().strip()
    except OSError:
        pattern = ""
    hard = resource.getrlimit(resource.RLIMIT_CORE)[1]
    if not pattern or pattern.startswith("|") or "/" in pattern or 0 <= hard < 1 << 30:
        pytest.skip("core files are not written to the working folder here")
    bomb = tmp_path / "deep.pkl"
    bomb.write_bytes(b"\x80\x02}" + b"(" * 1_000_000 + b"t" * 1_000_000 + b"Ns.")
    out = _python("""
        import os, resource, sys
        resource.setrlimit(resource.RLIMIT_CORE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
        os.chdir(sys.argv[2])
        from olv2bench.errors import InputError
        from olv2bench.io.pickle_io import load_predictions
        try:
            load_predictions(sys.argv[1])
        except InputError as err:
            print(err)
        """, str(bomb), str(tmp_path))
    assert out[0].endswith("it crashed the decoder (SIGSEGV)"), out
    assert os.listdir(tmp_path) == ["deep.pkl"]


_FORK = """
import os, signal, sys, warnings
warnings.simplefilter("ignore")
from olv2bench.io import pickle_worker as pw
from olv2bench.io.pickle_io import load_predictions
sub = sys.argv[1]
load_predictions(sub)
z = pw._ZYGOTE[0]
pw._ZYGOTE_LOCK.acquire()  # as another thread holds it while it asks the zygote
pid = os.fork()
if pid == 0:
    signal.alarm(30)
    ok = len(load_predictions(sub).frames) > 0 and pw._ZYGOTE[0].proc.pid != z.proc.pid
    try:
        os.fstat(z.sock.fileno())
        ok = False  # the parent's zygote socket still open here: that zygote outlives the parent
    except (OSError, ValueError):
        pass
    os._exit(0 if ok else 5)
pw._ZYGOTE_LOCK.release()
print(os.waitpid(pid, 0)[1], len(load_predictions(sub).frames) > 0)
"""


def test_a_fork_taken_while_another_thread_asks_the_zygote(tmp_path):
    """A data-loader worker forked while another thread held the zygote's lock deadlocked on its first pickle
    (killed by its alarm, status 14); it also kept the parent's zygote socket open (the parent's exit waited 5 s)."""
    assert _python(_FORK, _sub(tmp_path))[0] == "0 True"


@pytest.mark.parametrize("executable", ["/bin/true", "None", ""])
def test_a_decoder_that_cannot_start_is_exit_2_naming_the_file(tmp_path, executable):
    """An interpreter that is no Python, or none (an embedding application's sys.executable): the caller raised
    EOFError, BrokenPipeError, ConnectionResetError or TypeError (exit 3, or a line without the reason)."""
    out = _python("""
        import sys
        from olv2bench.errors import InputError
        from olv2bench.io.pickle_io import load_predictions
        sys.executable = None if sys.argv[2] == "None" else sys.argv[2]
        try:
            load_predictions(sys.argv[1])
        except InputError as err:
            print(err)
        """, _sub(tmp_path), executable)
    assert out[0].startswith(f"{_sub(tmp_path)}: could not be decoded: the pickle decoder could not start a worker"), out


def test_a_worker_started_for_an_interrupted_caller_is_reaped(tmp_path):
    """A KeyboardInterrupt between the spawn request and its reply: the caller never learnt the worker's pid, which
    stayed a zombie of the zygote until the caller's exit (one a Ctrl-C, in a notebook or training loop that goes on).
    Its late reply now names it, and the next request kills and reaps it."""
    import array
    import json
    import socket

    from olv2bench.io import pickle_worker as pw
    from olv2bench.io.pickle_io import load_predictions

    sub = _sub(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        load_predictions(sub)
        z = pw._ZYGOTE[0]
        fd, (r, w) = os.open(sub, os.O_RDONLY), os.pipe()
        z.seq += 1  # what ask() sends, then interrupted before it reads the reply
        z.sock.sendmsg([json.dumps({"op": "spawn", "size": os.fstat(fd).st_size, "source": sub, "mode": "tree",
                                    "kind": "predictions", "task": None, "memory": 64 << 20, "cpu": 3.0,
                                    "seq": z.seq}).encode()],
                       [(socket.SOL_SOCKET, socket.SCM_RIGHTS, array.array("i", (fd, w)))])
        for x in (fd, r, w):
            os.close(x)
        load_predictions(sub)

    assert children_of(z.proc.pid) == []


_CODES = [b"f2", b"f4", b"f8", b"i2", b"i8", b"u1", b"b1"]


@st.composite
def _array_games(draw):
    """A list of arrays whose dtypes and buffers a stream shares (memo), states late or never, and bytearrays it
    changes after the arrays over them are built (SETITEM): what pickle.loads makes of such games."""
    memo = iter(range(1, 250))
    out = b"\x80\x04]"
    dtypes, buffers, late = [], [], []
    for _ in range(draw(st.integers(1, 4))):
        if dtypes and draw(st.booleans()):
            slot, code = draw(st.sampled_from(dtypes))
            dt = b"h%c" % slot
        else:
            code, slot = draw(st.sampled_from(_CODES)), next(memo)
            when = draw(st.sampled_from(["before", "after", "never"]))
            order = b"|" if code in (b"u1", b"b1") else draw(st.sampled_from([b"<", b">", b"="]))
            dt = _DT % code + (_STATE % order if when == "before" else b"") + b"q%c" % slot
            if when == "after":
                late.append(b"h%c" % slot + _STATE % order + b"0")
            dtypes.append((slot, code))
        n = draw(st.integers(1, 3))
        data = bytes(draw(st.lists(st.integers(0, 255), min_size=n * np.dtype(code).itemsize,
                                   max_size=n * np.dtype(code).itemsize)))
        shared = [b for b in buffers if len(b[1]) == len(data)]
        if shared and draw(st.booleans()):
            slot, data = draw(st.sampled_from(shared))
            buf = b"h%c" % slot
        elif draw(st.booleans()):
            slot = next(memo)
            buf = b"cbuiltins\nbytearray\nC%c" % len(data) + data + b"\x85Rq%c" % slot
            buffers.append((slot, data))
        else:
            buf = b"C%c" % len(data) + data
        if draw(st.booleans()):
            out += (b"cnumpy.core.numeric\n_frombuffer\n(" + buf + dt + b"K%c\x85X\x01\x00\x00\x00CtRa" % n)
        else:
            out += (b"cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R"
                    + b"(K\x01K%c\x85" % n + dt + b"\x89" + buf + b"tba")
    for slot, data in buffers:
        if draw(st.booleans()):
            out += b"h%cK%cK%cs0" % (slot, draw(st.integers(0, len(data) - 1)), draw(st.integers(0, 255)))
    out += b"".join(draw(st.permutations(late))) + b"."
    return out


@pytest.mark.fuzz
@settings(max_examples=examples(40), deadline=None, suppress_health_check=list(HealthCheck))
@given(_array_games())
def test_array_games_read_as_pickle_loads_reads_them_or_refused(data):
    """Every such stream: the arrays pickle.loads gives (values, dtypes, shapes), or one line naming the file."""
    _same_or_refused(data)


def test_an_interrupt_while_a_crashed_worker_is_reaped_kills_no_other_process(tmp_path, monkeypatch):
    """An interrupt (a signal handler raising) just after the zygote reaped a crashed worker: run's ``finally`` then
    SIGKILLed that pid again, which by then may be any other process's."""
    from olv2bench.io import pickle_worker as pw
    from olv2bench.io.pickle_io import load_predictions

    bomb = tmp_path / "deep.pkl"
    bomb.write_bytes(b"\x80\x02}" + b"(" * 1_000_000 + b"t" * 1_000_000 + b"Ns.")
    real_ask, killed = pw._ask, []

    def ask(request, fds=()):
        answer = real_ask(request, fds)
        if request["op"] == "wait":
            raise KeyboardInterrupt  # the zygote has reaped it
        return answer

    monkeypatch.setattr(pw, "_ask", ask)
    monkeypatch.setattr(pw.os, "kill", lambda pid, sig: killed.append(pid))
    with pytest.raises(KeyboardInterrupt):
        load_predictions(str(bomb))
    assert killed == []


def test_a_bool_array_over_a_bytearray_that_changes_later_is_not_read_as_before():
    """A bool array built over a bytearray holding 2 (numpy's True), then the bytearray set to 0 by SETITEM:
    pickle.loads' array follows it (False); a 0/1 copy made at build time kept True. Now refused in one line."""
    data = (b"\x80\x04]cnumpy.core.numeric\n_frombuffer\n(cbuiltins\nbytearray\nC\x01\x02\x85Rq\x03"
            b"cnumpy\ndtype\nX\x02\x00\x00\x00b1\x89\x88\x87R(K\x03X\x01\x00\x00\x00|NNNJ\xff\xff\xff\xffJ\xff\xff"
            b"\xff\xffK\x00tbK\x01\x85X\x01\x00\x00\x00CtRah\x03K\x00K\x00s0.")
    assert _reference(data)[0].tolist() == [False]
    assert _same_or_refused(data) is None

"""Pickles decoded ahead of their readers (``prefetch``, as ``score`` decodes its GT and first PRED at once): the
same frames and the same errors, raised by the reader; a file changed in between is decoded again; nothing is left
when the command is interrupted while both are decoded."""

import os
import signal
import subprocess
import sys
import time
import warnings

import pytest
from conftest import ROOT, case_paths
from helpers import session_of

from olv2bench.errors import InputError
from olv2bench.io import forget_prefetched, open_predictions, pickle_io, prefetch

CL_PRED, CL_GT = case_paths("public-edge-f0")
LS_PRED = str(ROOT / "fixtures" / "lanesegment" / "public-ls-edge" / "pred.pkl")
#: Wide tuple keys repeated: a stream that takes the worker its whole CPU limit (3 s).
_WIDE = b"(" + b"K\x01" * 10_000 + b"t" + b"q\x00"
SLOW = b"\x80\x02}" + _WIDE + b"0" + (b"h\x00N" + b"s") * 450_000 + b"."
#: A tuple key nested a million deep: the worker crashes hashing it.
DEEP = b"\x80\x02}" + b"(" * 1_000_000 + b"t" * 1_000_000 + b"Ns."


@pytest.fixture
def calls(monkeypatch):
    """The files the worker is asked to decode, in order (nothing kept or under way from earlier tests)."""
    got = []
    real = pickle_io.run
    monkeypatch.setattr(pickle_io, "run", lambda source, *a, **k: got.append(source) or real(source, *a, **k))
    monkeypatch.setattr(pickle_io, "_KEPT", [])
    monkeypatch.setattr(pickle_io, "_PENDING", {})
    return got


def _copy(src, dst):
    dst.write_bytes(open(src, "rb").read())
    return str(dst)


def _quiet(read, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read(*args, **kwargs)


def _error(read, *args, **kwargs):
    with pytest.raises(InputError) as err:
        _quiet(read, *args, **kwargs)
    return str(err.value)


def test_a_prefetched_file_is_decoded_once_and_read_as_without(tmp_path, calls):
    pred, gt = _copy(CL_PRED, tmp_path / "pred.pkl"), _copy(CL_GT, tmp_path / "gt.pkl")
    assert prefetch(pred, "predictions") and prefetch(gt, "ground_truth")
    assert not prefetch(pred, "predictions")  # under way already
    got = _quiet(pickle_io.load_predictions, pred)
    assert calls == [pred, gt]  # taken by its reader: not decoded again
    again = _quiet(pickle_io.load_predictions, pred)  # handed out once; this one decoded itself
    assert calls == [pred, gt, pred] and list(got.frames) == list(again.frames)
    for token, frame in got.frames.items():
        assert repr(frame) == repr(again.frames[token])
    assert got.metadata == again.metadata and got.task == again.task
    assert pickle_io.pickle_task(gt, "ground_truth").value == "centerline"  # the GT's, taken by the task check
    assert len(calls) == 3 and _quiet(pickle_io.load_ground_truth, gt).frames  # ... and kept for its reader
    assert len(calls) == 3 and pickle_io._PENDING == {}


def test_a_prefetched_file_is_taken_only_by_a_reader_of_its_kind_task_and_name(tmp_path, calls):
    pred = _copy(CL_PRED, tmp_path / "pred.pkl")
    assert prefetch(pred, "predictions", task="lanesegment")
    assert _quiet(pickle_io.load_predictions, pred).task == "centerline"  # another task: decoded itself
    assert calls == [pred, pred]
    refused = _error(pickle_io.load_predictions, pred, task="lanesegment")  # the one of that task took it
    assert calls == [pred, pred] and refused == _error(pickle_io.load_predictions, pred, task="lanesegment")
    del calls[:]
    assert prefetch(pred, "predictions")
    link = tmp_path / "link.pkl"
    link.symlink_to(pred)
    _quiet(pickle_io.load_predictions, str(link))  # the same file under another name: its messages name that
    assert calls == [pred, str(link)]
    forget_prefetched()
    assert pickle_io._PENDING == {}
    _quiet(pickle_io.load_predictions, pred)
    assert calls == [pred, str(link), pred]


def test_a_file_changed_after_its_prefetch_is_read_as_it_is_now(tmp_path, calls):
    path = tmp_path / "pred.pkl"
    pred = _copy(CL_PRED, path)
    assert prefetch(pred, "predictions")
    time.sleep(0.01)
    _copy(LS_PRED, path)  # another file under the name: another identity
    assert _quiet(pickle_io.load_predictions, pred).task == "lanesegment" and calls == [pred, pred]
    forget_prefetched()


@pytest.mark.parametrize("data,needle", [
    (open(CL_PRED, "rb").read()[:-100], "the file is truncated"),
    (b"\x80\x04\x95", "the file is truncated"),
    (b"\x80\x02cos\nsystem\nq\x00.", "not a loadable pickle: refused to load os.system"),
    (DEEP, "could not be decoded within its limits: it crashed the decoder (SIGSEGV)"),
], ids=["truncated", "header only", "a global", "a crash"])
def test_a_prefetched_bad_file_is_refused_by_its_reader_as_without(tmp_path, calls, data, needle):
    """The error, decoding or a limit of the worker alike, is raised where the reader raises it, unchanged."""
    path = tmp_path / "bad.pkl"
    path.write_bytes(data)
    assert prefetch(str(path), "predictions")
    time.sleep(0.05)
    first = _error(pickle_io.load_predictions, str(path))
    assert needle in first and str(path) in first and len(first.splitlines()) == 1
    assert first == _error(pickle_io.load_predictions, str(path)) and calls == [str(path)] * 2


def test_what_is_no_pickle_is_left_to_its_reader(tmp_path, calls):
    empty = tmp_path / "empty.pkl"
    empty.write_bytes(b"")
    parquet = str(ROOT / "fixtures" / "demo" / "preds.parquet")
    for path in (tmp_path / "missing.pkl", tmp_path, empty, parquet):
        assert not prefetch(str(path), "predictions")
    assert not pickle_io.prefetch(str(empty), "predictions") and not pickle_io.prefetch(str(tmp_path), "predictions")
    assert calls == [] and pickle_io._PENDING == {}
    assert _error(open_predictions, str(empty)).endswith("empty.pkl: is empty")
    with pytest.raises(ValueError, match="kind"):
        pickle_io.prefetch(CL_PRED, "gt")


def test_score_takes_both_prefetched_files_and_forgets_what_an_error_left(tmp_path, calls):
    from helpers import run_cli

    pred, gt = _copy(CL_PRED, tmp_path / "pred.pkl"), _copy(CL_GT, tmp_path / "gt.pkl")
    res = run_cli("score", pred, gt, "--json", "--no-f-score")
    assert res.returncode == 0 and sorted(calls) == sorted([pred, gt])
    ls = _copy(LS_PRED, tmp_path / "ls.pkl")
    del calls[:]
    res = run_cli("score", ls, pred, gt, "--no-f-score")  # the first PRED is of another task: refused
    assert res.returncode == 2 and str(ls) in res.stderr and len(res.stderr.splitlines()) == 1
    assert pickle_io._PENDING == {}


@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM", "SIGKILL"])
def test_nothing_is_left_when_score_is_interrupted_while_both_files_decode(tmp_path, how):
    """``score PRED GT`` with both pickles slow to decode: two workers at once (the caller, the zygote and both
    are seen); interrupted, the command ends and leaves no process behind."""
    pred, gt = tmp_path / "pred.pkl", tmp_path / "gt.pkl"
    pred.write_bytes(SLOW)
    gt.write_bytes(SLOW + b"\x00")  # another file, as slow
    # SIGINT at its default in the command, even where this run inherits it ignored (a background job: Python then
    # installs no handler, and the command would never see the Ctrl-C)
    proc = subprocess.Popen([sys.executable, "-m", "olv2bench", "score", str(pred), str(gt)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env=dict(os.environ, PYTHONPATH=os.environ.get("PYTHONPATH", "")),
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 20
    while len(session_of(proc.pid)) < 4 and time.monotonic() < deadline:  # caller, zygote, two workers
        time.sleep(0.02)
    assert len(session_of(proc.pid)) >= 4, "the two files were not decoded at once"
    os.kill(proc.pid, getattr(signal, how))
    _, err = proc.communicate(timeout=30)
    if how == "SIGINT":
        assert proc.returncode == 130 and err == "olv2bench: interrupted\n", err
    while session_of(proc.pid) and time.monotonic() < deadline + 10:
        time.sleep(0.05)
    assert session_of(proc.pid) == {}  # no worker, no zygote, no zombie


def test_out_of_range_values_are_counted_by_the_caller_once(tmp_path):
    """The worker leaves the count out (``warn=False``); the reader warns once, on the frames it rebuilt, as the
    in-process rules warn on the same dict."""
    import pickle

    from olv2bench import OLV2BenchWarning
    from olv2bench.frames.dataset import predictions_from_dict

    data = pickle.loads(open(CL_PRED, "rb").read())
    entry = next(iter(data["results"].values()))["predictions"]
    entry["lane_centerline"][0]["confidence"] = 1.5
    path = tmp_path / "pred.pkl"
    path.write_bytes(pickle.dumps(data, protocol=4))
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        pickle_io.load_predictions(str(path))
        predictions_from_dict(data, source=str(path))
        predictions_from_dict(data, source=str(path), warn=False)
    texts = [str(w.message) for w in got if issubclass(w.category, OLV2BenchWarning)]
    assert len(texts) == 2 and texts[0] == texts[1] and "1 lane confidence(s) outside [0, 1]" in texts[0], texts


@pytest.mark.skipif(not hasattr(os, "memfd_create"), reason="no memfd_create")
def test_the_payload_through_the_memory_file_or_the_pipe_gives_the_same_frames(tmp_path, calls, monkeypatch):
    """A payload of at most MEMFD_MAX_BYTES comes back in the caller's memory file (mapped, writable arrays), a
    larger one on the pipe: the same frames; no memory file stays open."""
    from olv2bench.io import pickle_worker

    pred = _copy(CL_PRED, tmp_path / "pred.pkl")
    created, used = [], []
    real, real_mapped = os.memfd_create, pickle_worker._mapped
    monkeypatch.setattr(os, "memfd_create", lambda *a: created.append(real(*a)) or created[-1])
    monkeypatch.setattr(pickle_worker, "_mapped", lambda *a: used.append(real_mapped(*a)) or used[-1])
    mapped = _quiet(pickle_io.load_predictions, pred)
    monkeypatch.setattr(pickle_worker, "MEMFD_MAX_BYTES", 0)  # (the request carries it to the worker)
    piped = _quiet(pickle_io.load_predictions, pred)
    assert len(created) == 2 and len(calls) == 2
    assert used[0] is not None and used[1] is None  # mapped, then read from the pipe
    for fd in created:
        with pytest.raises(OSError):
            os.fstat(fd)  # closed (a mapping holds what the arrays use)
    frame = next(iter(mapped.frames.values()))
    assert frame.lanes.xyz.flags.writeable
    frame.lanes.xyz[0, 0] += 0.0  # copy-on-write: the file's pages are not the frames'
    for token, f in mapped.frames.items():
        assert repr(f) == repr(piped.frames[token])


@pytest.mark.skipif(not hasattr(os, "memfd_create"), reason="no memfd_create")
def test_a_memory_file_of_another_length_is_a_malformed_result():
    from olv2bench.io import pickle_worker

    fd = os.memfd_create("t")
    try:
        assert pickle_worker._mapped(fd, 10) is None  # nothing written there: the payload follows on the pipe
        os.write(fd, bytes(range(10)))
        with pytest.raises(pickle_worker.Malformed, match="payload length"):
            pickle_worker._mapped(fd, 20)
        got = pickle_worker._mapped(fd, 10)
        assert got.tolist() == list(range(10)) and got.flags.writeable
    finally:
        os.close(fd)


def _early(code: str, *files: str) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter after the console script's early start: the zygote, then the early requests
    of ``files`` (pairs of path and kind); ``calls`` there lists what the readers then decoded themselves."""
    prologue = (
        "import sys, warnings\n"
        "warnings.simplefilter('ignore')\n"
        "from olv2bench import zygote\n"
        "assert zygote.start_early()\n"
        f"asked = [zygote.submit_early(p, k) for p, k in {list(zip(files[::2], files[1::2]))!r}]\n"
        "from olv2bench.io import pickle_io, pickle_worker as pw\n"
        "from olv2bench.cli.main import main\n"
        "calls = []\n"
        "real = pickle_io.run\n"
        "pickle_io.run = lambda source, *a, **k: calls.append(source) or real(source, *a, **k)\n"
    )
    return subprocess.run([sys.executable, "-c", prologue + code], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PYTHONPATH=os.environ.get("PYTHONPATH", "")))


def _plain(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", "import sys; from olv2bench.cli.main import main; "
                           "sys.exit(main(sys.argv[1:]))", *args], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PYTHONPATH=os.environ.get("PYTHONPATH", "")))


@pytest.mark.parametrize("pred", [CL_PRED, LS_PRED], ids=["centerline", "lane segments"])
def test_the_console_scripts_early_decoding_is_what_score_reads(tmp_path, pred):
    """The GT and the first PRED asked for before the command line is imported: ``score`` takes both workers'
    answers (its readers decode nothing themselves), nothing is left pending, and it prints what it prints without."""
    gt = CL_GT if pred == CL_PRED else str(ROOT / "fixtures" / "lanesegment" / "public-ls-edge" / "gt.pkl")
    # copies: another test may link a fixture meanwhile (its change time then changes: another file to the reader)
    pred, gt = _copy(pred, tmp_path / "pred.pkl"), _copy(gt, tmp_path / "gt.pkl")
    args = ["score", pred, gt, "--json", "--no-f-score"]
    out = _early(f"rc = main({args!r})\n"
                 "assert asked == [True, True] and calls == [], (asked, calls)\n"
                 "assert not zygote._SUBMITTED and not pw._ZYGOTE[0].submitted\n"
                 "sys.exit(rc)\n", gt, "ground_truth", pred, "predictions")
    plain = _plain(*args)
    assert out.returncode == plain.returncode == 0, out.stderr + plain.stderr
    assert out.stdout == plain.stdout


def test_an_early_decoding_of_another_file_or_kind_is_not_taken_and_its_worker_is_ended(tmp_path):
    """A PRED replaced after its early request (another inode) and a GT asked for as predictions are decoded by
    their readers, as they are now; the workers no reader took are killed and reaped (no zombie)."""
    pred, gt = _copy(CL_PRED, tmp_path / "pred.pkl"), _copy(CL_GT, tmp_path / "gt.pkl")
    other = _copy(str(ROOT / "fixtures" / "conformance" / "public-edge" / "pred.pkl"), tmp_path / "other.pkl")
    args = ["score", pred, gt, "--json", "--no-f-score", "--allow-missing-frames"]
    out = _early(f"os = __import__('os'); os.replace({other!r}, {pred!r})\n"
                 f"rc = main({args!r})\n"
                 f"assert asked == [True, True] and sorted(calls) == sorted([{pred!r}, {gt!r}]), (asked, calls)\n"
                 "sys.path.insert(0, %r)\n"
                 "from helpers import children_of\n"
                 "assert children_of(pw._ZYGOTE[0].proc.pid) == [], 'a worker left'\n"
                 "sys.exit(rc)\n" % str(ROOT / "tests"), gt, "predictions", pred, "predictions")
    plain = _plain(*args)
    assert out.returncode == plain.returncode, out.stderr + plain.stderr
    assert out.stdout == plain.stdout and out.stderr == plain.stderr


@pytest.mark.parametrize("data,needle", [
    (b"\x80\x02cos\nsystem\nq\x00.", "not a loadable pickle: refused to load os.system"),
    (DEEP, "could not be decoded within its limits: it crashed the decoder (SIGSEGV)"),
    (b"\x80\x04\x95", "the file is truncated"),
], ids=["a global", "a crash", "header only"])
def test_an_early_decoded_bad_file_is_refused_as_without(tmp_path, data, needle):
    """The console script's early request for a bad PRED: ``olv2bench score`` exits 2 with the line it prints
    without the early start."""
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(data)
    args = ["score", str(bad), CL_GT, "--no-f-score"]
    early = subprocess.run([sys.executable, "-m", "olv2bench", *args], capture_output=True, text=True, timeout=120,
                           env=dict(os.environ, PYTHONPATH=os.environ.get("PYTHONPATH", "")))
    plain = _plain(*args)
    assert early.returncode == plain.returncode == 2 and early.stderr == plain.stderr, early.stderr + plain.stderr
    assert needle in early.stderr and len(early.stderr.splitlines()) == 1


def test_the_early_worker_has_the_limits_of_the_decoders_own(tmp_path):
    """The zygote gives an early request the limits the decoder computes for the file's size (CPU time here)."""
    slow = tmp_path / "slow.pkl"
    slow.write_bytes(SLOW)
    out = _early("import time\n"
                 "from olv2bench.io.pickle_worker import limits_of\n"
                 "with pw._ZYGOTE_LOCK:\n"
                 "    z = pw._current()\n"
                 "sub = z.submitted[0]\n"
                 "time.sleep(0.3)\n"
                 "limit = [l for l in open(f'/proc/{sub.pid}/limits') if l.startswith('Max cpu time')][0].split()\n"
                 f"_, cpu, _ = limits_of({len(SLOW)})\n"
                 "assert int(limit[3]) <= int(cpu) + 2, (limit, cpu)\n"
                 "pw.forget_submitted()\n"
                 "print('ok')\n", str(slow), "predictions")
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr

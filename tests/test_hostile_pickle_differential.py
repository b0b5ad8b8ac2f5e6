"""olv2bench reads a pickle exactly as ``pickle.loads`` does, or refuses it (exit 2): a differential test.

Hypothesis writes valid submissions and GT collections (protocols 0-5, memo
use through shared arrays, sets and frozensets, nested containers, every
accepted dtype, C and Fortran order); their frames and metadata as olv2bench
reads them (CPython's unpickler in the limited worker) must equal those that a
trusted reference builds from ``pickle.loads`` of the same bytes. Crafted
streams (duplicate keys, MARK/POP tricks, a FROZENSET whose result is
dropped, the audit's amplification streams) are read as ``pickle.loads``
reads them, or refused with one line, within the worker's limits.
"""

from __future__ import annotations

import os
import pickle
import struct
import time
import warnings

import numpy as np
import pytest
from conftest import examples
from helpers import children_of, run_cli, session_of
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from olv2bench.errors import InputError
from olv2bench.frames.dataset import ground_truth_from_dict, predictions_from_dict
from olv2bench.io.pickle_io import load_ground_truth, load_predictions

FLOATS = ("<f2", "<f4", "<f8", ">f4")
#: Every dtype the decoder admits, for arrays carried in the metadata.
ALL_DTYPES = ("|b1", "|i1", "<i2", "<i4", "<i8", "|u1", "<u2", "<u4", "<u8", "<f2", "<f4", "<f8", "<c8", "<c16",
              "<U3", "|S2", ">i4", ">f8")


def _equal(a, b) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, dict):
        return list(a) == list(b) and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if hasattr(a, "__dataclass_fields__"):
        return all(_equal(getattr(a, k), getattr(b, k)) for k in a.__dataclass_fields__)
    if isinstance(a, float) and a != a:
        return b != b
    return a == b


def _same_collection(ours, theirs) -> None:
    assert type(ours) is type(theirs) and ours.task == theirs.task
    assert list(ours.frames) == list(theirs.frames)
    for token in theirs.frames:
        assert _equal(ours.frames[token], theirs.frames[token]), token
    if hasattr(theirs, "metadata"):
        assert _equal(ours.metadata, theirs.metadata)


def _reference(data: bytes, kind: str):
    """What a trusted reader makes of the bytes: ``pickle.loads``, then the frame rules."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tree = pickle.loads(data)
        return predictions_from_dict(tree, "ref") if kind == "predictions" else ground_truth_from_dict(tree, "ref")


def _ours(tmp_path, data: bytes, kind: str, name: str = "x.pkl"):
    path = tmp_path / name
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return (load_predictions if kind == "predictions" else load_ground_truth)(str(path))


# --- valid files, generated -------------------------------------------------------------

@st.composite
def arrays(draw, shape, dtypes=FLOATS, lo=-50.0, hi=50.0):
    dt = np.dtype(draw(st.sampled_from(dtypes)))
    n = int(np.prod(shape))
    values = draw(st.lists(st.floats(lo, hi, width=16), min_size=n, max_size=n))
    a = np.asarray(values, dtype=np.float64).astype(dt).reshape(shape)
    return np.asfortranarray(a) if len(shape) == 2 and draw(st.booleans()) else a


ids = st.one_of(st.integers(0, 10**6), st.text("abc0123", min_size=1, max_size=4),
                st.integers(0, 99).map(np.int64))
confidences = st.one_of(st.floats(0, 1), st.floats(0, 1).map(np.float32), st.floats(0, 1).map(np.float64))


@st.composite
def metadata(draw):
    meta = {"method": draw(st.text(max_size=8)), "authors": draw(st.lists(st.text(max_size=4), max_size=3))}
    extra = draw(st.sampled_from(["none", "set", "frozenset", "nested", "array", "tuple", "bytes"]))
    if extra == "set":
        meta["tags"] = set(draw(st.lists(st.integers(0, 9), max_size=4)))
    elif extra == "frozenset":
        meta["tags"] = frozenset(draw(st.lists(st.text(max_size=3), max_size=4)))
    elif extra == "nested":
        meta["x"] = {"a": [1, (2, 3.5), {"b": None}], "c": [[True], []]}
    elif extra == "array":
        dt = np.dtype(draw(st.sampled_from(ALL_DTYPES)))
        meta["arr"] = (np.arange(6) % 2).astype(dt).reshape(2, 3) if dt.kind not in "US" else np.array(
            ["ab", "c"], dtype=dt)
    elif extra == "tuple":
        meta["t"] = (1, "two", 3.0, None, 1 + 2j)
    elif extra == "bytes":
        meta["b"] = b"\x00\xffab"
    return meta


@st.composite
def frames(draw, predictions: bool):
    L, T = draw(st.integers(0, 3)), draw(st.integers(0, 2))
    shared = draw(arrays((2, 3)))  # one array referenced by several lanes: the memo
    lanes = []
    for i in range(L):
        pts = shared if draw(st.booleans()) else draw(arrays((draw(st.integers(2, 4)), 3)))
        lane = {"id": draw(ids) if predictions else i, "points": pts}
        if predictions:
            lane["confidence"] = draw(confidences)
        elif draw(st.booleans()):
            lane["is_intersection_or_connector"] = draw(st.booleans())
        lanes.append(lane)
    if predictions:  # ids are unique in a frame
        for i, lane in enumerate(lanes):
            lane["id"] = f"l{i}" if draw(st.booleans()) else i
    elements = []
    for j in range(T):
        te = {"id": f"t{j}" if predictions else 100 + j, "category": draw(st.integers(0, 13)),
              "attribute": draw(st.one_of(st.integers(0, 12), st.integers(0, 12).map(np.int64))),
              "points": np.sort(draw(arrays((2, 2), lo=0.0, hi=100.0)), axis=0)}
        if predictions:
            te["confidence"] = draw(confidences)
        elements.append(te)

    def matrix(shape):
        if predictions:
            return draw(arrays(shape, lo=0.0, hi=1.0)) if 0 not in shape else np.zeros(shape, np.float32)
        m = np.asarray(draw(st.lists(st.integers(0, 1), min_size=int(np.prod(shape)), max_size=int(np.prod(shape)))))
        return m.reshape(shape).astype(draw(st.sampled_from([np.int8, np.float32, np.float64])))

    return {"lane_centerline": lanes, "traffic_element": elements,
            "topology_lclc": matrix((L, L)), "topology_lcte": matrix((L, T))}


def _tokens(n):
    return [("val", f"{i // 2:05d}", f"{1000 + i:d}") for i in range(n)]


@pytest.mark.fuzz
@settings(max_examples=examples(6), deadline=None, suppress_health_check=list(HealthCheck))
@given(st.data(), st.integers(0, 5))
def test_valid_submissions_read_as_pickle_loads_reads_them(tmp_path_factory, data, protocol):
    n = data.draw(st.integers(1, 3))
    sub = dict(data.draw(metadata()), results={t: {"predictions": data.draw(frames(True))} for t in _tokens(n)})
    blob = pickle.dumps(sub, protocol=protocol)
    _same_collection(_ours(tmp_path_factory.mktemp("d"), blob, "predictions"), _reference(blob, "predictions"))


@pytest.mark.fuzz
@settings(max_examples=examples(6), deadline=None, suppress_health_check=list(HealthCheck))
@given(st.data(), st.integers(0, 5))
def test_valid_collections_read_as_pickle_loads_reads_them(tmp_path_factory, data, protocol):
    n = data.draw(st.integers(1, 3))
    gt = {t: {"segment_id": t[1], "timestamp": t[2], "annotation": data.draw(frames(False))} for t in _tokens(n)}
    blob = pickle.dumps(gt, protocol=protocol)
    _same_collection(_ours(tmp_path_factory.mktemp("d"), blob, "ground_truth"), _reference(blob, "ground_truth"))


def test_lanesegment_fixtures_read_as_pickle_loads_reads_them(tmp_path):
    from conftest import ROOT

    case = ROOT / "fixtures" / "lanesegment" / "public-ls-edge"
    for name, kind in (("pred.pkl", "predictions"), ("gt.pkl", "ground_truth")):
        tree = pickle.loads((case / name).read_bytes())  # a fixture of this repository
        for protocol in (2, 5):
            blob = pickle.dumps(tree, protocol=protocol)
            _same_collection(_ours(tmp_path, blob, kind), _reference(blob, kind))


# --- crafted streams ----------------------------------------------------------------------

def _text(s: str) -> bytes:
    raw = s.encode()
    return b"X" + struct.pack("<I", len(raw)) + raw


def _submission_with(results_ops: bytes) -> bytes:
    """A protocol-2 submission whose ``results`` dict is built by ``results_ops`` (pushing one dict)."""
    return b"\x80\x02}" + _text("method") + _text("m") + b"s" + _text("results") + results_ops + b"s."


def _frame_ops(frame: dict) -> bytes:
    return pickle.dumps(frame, protocol=2)[2:-1]  # without PROTO and STOP


def _good_and_bad():
    from olv2bench.testing import synthetic

    _, pred = synthetic.make_case(synthetic.SceneSpec(frames=1, lanes=3, elements=2),
                                  synthetic.PredSpec(seed=3, lanes=3, elements=2))
    token, entry = next(iter(pred["results"].items()))
    bad = {"lane_centerline": [], "traffic_element": [], "topology_lclc": np.zeros((0, 0), np.float32),
           "topology_lcte": np.zeros((0, 0), np.float32)}
    tok = b"(" + b"".join(_text(t) for t in token) + b"t"
    return tok, _frame_ops(entry["predictions"]), _frame_ops(bad)


def _crafted():
    tok, good, bad = _good_and_bad()
    pred = _text("predictions")
    entry_good = b"}" + pred + good + b"s"
    entry_bad = b"}" + pred + bad + b"s"
    return {
        # The same key twice: the last value stands (pickle.loads: a dict's setitem).
        "duplicate keys": _submission_with(b"}(" + tok + entry_bad + tok + entry_good + b"u"),
        # A MARK whose items are dropped (POP_MARK), then the real entry.
        "POP_MARK drops items": _submission_with(b"}(" + tok + entry_bad + b"1" + tok + entry_good + b"s"),
        # POP and DUP around the entry.
        "POP and DUP": _submission_with(b"}" + tok + entry_bad + b"00" + tok + entry_good + b"20s"),
        # A FROZENSET whose result is dropped: nothing of it may survive into the frame.
        "dropped FROZENSET": _submission_with(b"}" + tok + b"(K\x01K\x02\x91" + b"0" + entry_good + b"s"),
        "dropped FROZENSET of the token": _submission_with(b"}" + tok + b"(" + tok + b"\x91" + b"0" + entry_good
                                                           + b"s"),
    }


@pytest.mark.parametrize("name", list(_crafted()))
def test_crafted_streams_read_as_pickle_loads_reads_them(tmp_path, name):
    blob = _crafted()[name]
    ref = _reference(blob, "predictions")
    _same_collection(_ours(tmp_path, blob, "predictions"), ref)
    assert ref.frames and next(iter(ref.frames.values())).num_lanes == 3  # the good frame, as pickle.loads reads


def _amplification():
    deep = b"(" * 1_000_000 + b"t" * 1_000_000
    wide = b"(" + b"K\x01" * 10_000 + b"t" + b"q\x00"  # a wide tuple, memo 0
    return {
        "3 MB of EMPTY_SET": b"\x80\x04" + b"\x8f" * 3_000_000 + b".",
        "1.8 MB of repeated wide tuple keys": b"\x80\x02}" + wide + b"0" + (b"h\x00N" + b"s") * 450_000 + b".",
        "deep nested tuple key": b"\x80\x02}" + deep + b"Ns.",
        "memo index near 2**32": b"\x80\x02N" + b"r\xfe\xff\xff\xff" + b".",
    }


@pytest.mark.parametrize("name", list(_amplification()))
def test_amplification_streams_end_within_limits(tmp_path, name):
    """Exit 2 with one line naming the file, or scored as pickle.loads reads them; bounded by the worker's limits."""
    data = _amplification()[name]
    path = tmp_path / "amp.pkl"
    path.write_bytes(data)
    t = time.monotonic()
    with pytest.raises(InputError) as err:
        load_predictions(str(path))
    assert time.monotonic() - t < 30, name  # the worker's CPU limit is ~3 s; a busy machine stretches wall time
    assert str(path) in str(err.value)
    res = run_cli("score", str(path), str(path))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_refusals_name_the_file_frame_and_field_as_before(tmp_path):
    tok, good, _ = _good_and_bad()
    frame = pickle.loads(b"\x80\x02" + good + b".")
    frame["lane_centerline"][1]["points"] = np.full((2, 3), np.nan, np.float32)
    token = pickle.loads(b"\x80\x02" + tok + b".")
    blob = pickle.dumps({"results": {token: {"predictions": frame}}}, protocol=4)
    with pytest.raises(InputError) as ref:
        _reference(blob, "predictions")
    with pytest.raises(InputError) as ours:
        _ours(tmp_path, blob, "predictions")
    assert str(ours.value) == str(ref.value).replace("ref", str(tmp_path / "x.pkl"), 1)
    assert ours.value.token == tuple(token) and ours.value.field == ref.value.field


def _shm():
    """/dev/shm's entries, without multiprocessing's named semaphores (``sem.*``: other tests running beside this
    one, with jobs > 1; olv2bench's decoder makes none)."""
    return {n for n in os.listdir("/dev/shm") if not n.startswith("sem.")} if os.path.isdir("/dev/shm") else set()


def test_nothing_is_left_behind(tmp_path):
    import time

    before = _shm()
    tmp_before = set(os.listdir(tmp_path))
    path = tmp_path / "amp.pkl"
    path.write_bytes(_amplification()["memo index near 2**32"])
    for _ in range(3):
        with pytest.raises(InputError):
            load_predictions(str(path))
    assert _shm() <= before
    assert set(os.listdir(tmp_path)) == tmp_before | {"amp.pkl"}
    from olv2bench.io import pickle_worker

    # Every worker reaped. A background decoding an earlier test of this process started and left (a prefetch no
    # reader took) may still be under way on the same zygote: its worker is reaped when it ends.
    deadline = time.monotonic() + 30
    while children_of(pickle_worker._ZYGOTE[0].proc.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert children_of(pickle_worker._ZYGOTE[0].proc.pid) == []


# --- the worker's end: signals of the caller, threads ------------------------------------------

_CALLER = r"""
import signal, sys, threading, time
# A test runner's worker may run with SIGINT ignored (inherited, so Python installs no handler): install it here.
signal.signal(signal.SIGINT, signal.default_int_handler)
import olv2bench
from olv2bench.errors import InputError
threading.Thread(target=lambda: time.sleep(60), daemon=True).start()  # a caller with threads of its own
print("ready", flush=True)
try:
    olv2bench.open_predictions(sys.argv[1])
except InputError as err:
    print("refused", err, flush=True)
except KeyboardInterrupt:
    from olv2bench.io import pickle_worker
    z = pickle_worker._ZYGOTE[0].proc.pid
    import os
    kids = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as fh:
                    if int(fh.read().rsplit(")", 1)[1].split()[1]) == z:
                        kids.append(name)
            except OSError:
                pass
    print("interrupted", kids, flush=True)  # the worker killed and reaped
"""


@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM", "SIGKILL"])
def test_nothing_is_left_when_the_caller_is_interrupted(tmp_path, how):
    """A caller interrupted while its worker decodes (a stream that takes the worker its whole CPU limit): the worker
    and the zygote end with it, no zombie remains, nothing is left in /dev/shm or the temporary folder."""
    import signal
    import subprocess
    import sys

    path = tmp_path / "slow.pkl"
    path.write_bytes(_amplification()["1.8 MB of repeated wide tuple keys"])
    shm = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
    proc = subprocess.Popen([sys.executable, "-c", _CALLER, str(path)], stdout=subprocess.PIPE, text=True,
                            start_new_session=True, env=dict(os.environ, PYTHONPATH=os.environ.get("PYTHONPATH", "")))
    assert proc.stdout.readline().strip() == "ready"
    deadline = time.monotonic() + 20
    while len(session_of(proc.pid)) < 3 and time.monotonic() < deadline:  # caller, zygote, worker
        time.sleep(0.05)
    assert len(session_of(proc.pid)) >= 3
    time.sleep(0.3)
    os.kill(proc.pid, getattr(signal, how))
    out, _ = proc.communicate(timeout=30)
    if how == "SIGINT":
        assert out.strip() == "interrupted []", out
    while session_of(proc.pid) and time.monotonic() < deadline + 10:
        time.sleep(0.05)
    assert session_of(proc.pid) == {}  # no worker, no zygote, no zombie
    assert (set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()) <= shm


def test_threads_decode_at_once(tmp_path):
    """Callers in several threads share the zygote; each gets its own file's frames."""
    import threading

    from conftest import ROOT

    paths = [(ROOT / "fixtures" / "lanesegment" / "public-ls-edge" / "pred.pkl", "lanesegment")]
    paths += [(p, "centerline") for p in sorted((ROOT / "fixtures" / "conformance").glob("*/pred.pkl"))[:5]]
    got = {}

    def read(p):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            got[p] = load_predictions(str(p))

    threads = [threading.Thread(target=read, args=(p,)) for p, _ in paths * 2]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for p, task in paths:
        assert got[p].task == task and len(got[p].frames) == len(_reference(p.read_bytes(), "predictions").frames)


def _read_in_fork(path, queue):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        queue.put(len(load_predictions(path).frames))


def test_a_forked_caller_gets_its_own_zygote():
    """A training loop's fork (a data-loader worker) after the caller read a pickle: the child starts its own zygote
    (the inherited one is the parent's), and the parent's keeps working."""
    import multiprocessing

    from conftest import case_paths

    from olv2bench.io import pickle_worker

    pred, _ = case_paths("public-mixed-a")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        n = len(load_predictions(pred).frames)
        ctx = multiprocessing.get_context("fork")
        queue = ctx.Queue()
        child = ctx.Process(target=_read_in_fork, args=(pred, queue))
        child.start()
        got = queue.get(timeout=120)
        child.join(60)
        assert got == n and child.exitcode == 0
        assert pickle_worker._ZYGOTE[0].owner == os.getpid()
        assert len(load_predictions(pred).frames) == n

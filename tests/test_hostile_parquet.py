"""Hostile and damaged Parquet files, and writers that never lose a run.

One test per class of issue 8 that concerns Parquet and the writers, then a
hypothesis fuzz suite of structural mutations of valid files, scored by a
worker process that runs under a 2 GiB address-space limit.
"""

import json
import os
import pickle
import signal
import stat
import subprocess
import sys
import textwrap
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import METRICS, ROOT, examples
from helpers import CliRun
from hypothesis import HealthCheck, assume, example, given, seed, settings
from hypothesis import strategies as st

import olv2bench
from olv2bench.errors import InputError
from olv2bench.frames.dataset import ground_truth_from_dict, predictions_from_dict
from olv2bench.io import _atomic, parquet_common, parquet_io
from olv2bench.io._parquet_meta import read_declared_path
from olv2bench.io.convert import convert
from olv2bench.io.parquet_io import PredictionWriter, read_ground_truth, read_predictions, write_ground_truth, write_predictions
from olv2bench.testing import synthetic

ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def _cli_process(*args, **kw):
    """``python -m olv2bench ARGS`` as its own process: for what needs one (a file-size limit, a FIFO, a timeout)."""
    return subprocess.run([sys.executable, "-m", "olv2bench", *map(str, args)], capture_output=True, text=True,
                          env=ENV, **kw)


def _one_line_error(res):
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("olv2bench: error:"), res.stderr
    return lines[0]


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=4, lanes=6, elements=3),
                                   synthetic.PredSpec(seed=3, lanes=8, elements=4))
    with open(d / "gt.pkl", "wb") as fh:
        pickle.dump(gt, fh)
    with open(d / "pred.pkl", "wb") as fh:
        pickle.dump(pred, fh)
    write_predictions(pred, d / "pred.parquet")
    write_ground_truth(ground_truth_from_dict(gt), d / "gt.parquet")
    ref = olv2bench.evaluate(gt, pred, "v1.1")
    return _Case(dir=d, gt=gt, pred=pred, ref={m: ref[m] for m in METRICS})


class _Case(dict):
    def __repr__(self):  # hypothesis prints the fixtures of a failing example
        return f"<case in {self['dir']}>"


def _rewrite(src, dst, transform=None, metadata=None):
    table = pq.read_table(src)
    if transform is not None:
        table = transform(table)
    if metadata is not None:
        table = table.replace_schema_metadata(metadata)
    pq.write_table(table, dst, compression="zstd", write_page_checksum=True, data_page_version="1.0")
    return dst


def _set(table, name, rows, typ=None):
    typ = typ or table.schema.field(name).type
    return table.set_column(table.schema.get_field_index(name), name, pa.array(rows, type=typ))


def _scores(pred, gt):
    r = olv2bench.evaluate(gt, pred, "v1.1")
    return {m: r[m] for m in METRICS}


@pytest.fixture(scope="module")
def worker():
    """One confined process (2 GiB of address space) that runs every command line of this module in turn."""
    w = _Worker()
    yield w
    w.close()


# ------------------------------------------------------------------ one test per class


def test_decompression_bomb_is_refused_before_decoding(case, tmp_path, monkeypatch):
    """A small file that declares gigabytes is refused from its metadata alone."""
    # The real bounds: a 52 KB file may declare 256 MiB (the floor), not 1.7 GB; a huge file at most 8 GiB.
    assert parquet_common.decode_budget(52_000) == parquet_common.DECODE_FLOOR_BYTES < 1.7e9
    assert parquet_common.decode_budget(10**12) == parquet_common.MAX_DECODED_BYTES
    # The same check with a 4 MiB floor, so that the bomb is quick to build.
    monkeypatch.setattr(parquet_common, "DECODE_FLOOR_BYTES", 4 * 2**20)
    table = pq.read_table(case["dir"] / "pred.parquet")
    n_values = 1_000_000  # 8 MB declared (8 bytes a value) for a file of a few kB
    lanes = table.column("lane_points").combine_chunks()
    inner = pa.ListArray.from_arrays(pa.array([0, n_values], pa.int32()), pa.array(np.zeros(n_values, np.float16)))
    rows = [inner] + [pa.array(lanes[i].values, type=pa.list_(pa.float16())) for i in range(1, len(lanes))]
    bomb = pa.chunked_array([pa.ListArray.from_arrays(pa.array([0, 1], pa.int32()), rows[0])] +
                            [pa.ListArray.from_arrays(pa.array([0, len(r)], pa.int32()), r) for r in rows[1:]])
    table = table.set_column(table.schema.get_field_index("lane_points"), "lane_points", bomb)
    path = tmp_path / "bomb.parquet"
    pq.write_table(table, path, compression="zstd", write_page_checksum=True, data_page_version="1.0")
    assert os.path.getsize(path) < 60_000

    def no_decoding(*a, **k):
        raise AssertionError("decoded before the budget check")

    monkeypatch.setattr(pq.ParquetFile, "read_row_group", no_decoding)
    with pytest.raises(InputError, match="MiB of decoded data"):
        read_predictions(path)


def test_repeated_long_strings_are_not_expanded(case, worker, tmp_path):
    """One 8 MB token part on 400 rows: 3.2 GB as plain strings, a few kB in the file."""
    table = pq.read_table(case["dir"] / "pred.parquet")
    rows = 400
    table = table.take(np.arange(rows) % table.num_rows)
    big = pa.DictionaryArray.from_arrays(pa.array(np.zeros(rows, np.int32)), pa.array(["9" * 8_000_000]))
    table = table.set_column(0, "split", big).set_column(2, "timestamp", pa.array([str(i) for i in range(rows)]))
    path = tmp_path / "strings.parquet"
    pq.write_table(table, path, compression="zstd", write_page_checksum=True, data_page_version="1.0")
    assert os.path.getsize(path) < 500_000
    assert worker.frames_of(path) == rows  # read within 2 GiB of address space


def test_bits_must_agree_with_the_values(case, worker, tmp_path):
    src = case["dir"] / "pred.parquet"
    # A 16-bit lane holding 1e6 (float16 tops out at 65504): refused, never inf.
    def big(t):
        rows = t.column("lane_points").to_pylist()
        rows[0][0][0] = 1e6
        bits = t.column("lane_points_bits").to_pylist()
        bits[0] = [16] * len(bits[0])
        return _set(_set(t, "lane_points", rows), "lane_points_bits", bits)

    bad = _rewrite(src, tmp_path / "big.parquet", big)
    line = _one_line_error(worker.cli("score", bad, case["dir"] / "gt.pkl"))
    assert "1000000.0" in line and "16-bit" in line and "lane_centerline[0].points" in line
    # float32 values declared 16-bit
    bad = _rewrite(src, tmp_path / "bits.parquet", lambda t: _set(
        t, "te_box_bits", [[16] * len(r) for r in t.column("te_box_bits").to_pylist()]))
    with pytest.raises(InputError, match="16-bit"):
        read_predictions(bad)
    # values that do fit their declared precision are read as before (old files keep working)
    assert _scores(read_predictions(src), case["gt"]) == case["ref"]


def test_duplicated_edge_is_an_error(case, worker, tmp_path):
    src = case["dir"] / "pred.parquet"
    t = pq.read_table(src)
    row = next(i for i, r in enumerate(t.column("lclc_from").to_pylist()) if r)

    def dup(t):
        for name in ("lclc_from", "lclc_to", "lclc_confidence"):
            rows = t.column(name).to_pylist()
            rows[row] = rows[row] + rows[row][:1]
            t = _set(t, name, rows)
        return t

    bad = _rewrite(src, tmp_path / "dup.parquet", dup)
    line = _one_line_error(worker.cli("score", bad, case["dir"] / "gt.pkl"))
    assert "given twice" in line and "topology_lclc" in line
    gt = _rewrite(case["dir"] / "gt.parquet", tmp_path / "dupgt.parquet", lambda t: _set(
        _set(t, "lcte_lane", [r + r[:1] for r in t.column("lcte_lane").to_pylist()]),
        "lcte_element", [r + r[:1] for r in t.column("lcte_element").to_pylist()]))
    if any(pq.read_table(gt).column("lcte_lane").to_pylist()):
        with pytest.raises(InputError, match="given twice"):
            read_ground_truth(gt)


def test_edge_rule_finds_duplicates_in_any_order():
    from olv2bench.frames.checks import edge_problem

    rows, cols, group = np.array([2, 0, 1, 0]), np.array([1, 1, 0, 1]), np.array([0, 0, 0, 1])
    size = np.full(4, 3)
    assert edge_problem(rows, cols, size, size, group) is None  # (0, 1) twice, but in two frames
    assert edge_problem(rows, cols, size, size) == (3, "edge (0, 1) is given twice")
    assert edge_problem(np.array([0, 5]), np.array([0, 0]), size[:2], size[:2])[1] == "edge endpoints out of range"


@pytest.mark.parametrize("key,value,needle", [
    (b"olv2bench.format_version", b"\xff\xfe", "not UTF-8"),
    (b"olv2bench.kind", b"pred\xc3ictions", "not UTF-8"),
    (b"olv2bench.edges", b"\x80", "not UTF-8"),
    (b"olv2bench.edges", b"above-0.4", "olv2bench.edges"),
    (b"olv2bench.submission", b"\xff{}", "not UTF-8"),
    (b"olv2bench.submission", b"[1, 2]", "is a JSON list, expected an object"),
    (b"olv2bench.submission", b'"method"', "JSON str"),
    (b"olv2bench.submission", b"{not json", "not valid JSON"),
    (b"olv2bench.submission", b"[" * 100_000 + b"]" * 100_000, "submission metadata"),
    (b"olv2bench.submission", b'{"method": NaN}', "submission metadata 'method' is nan"),
    (b"olv2bench.submission", b'{"authors": [1, -Infinity]}', "submission metadata 'authors[1]' is -inf"),
    (b"olv2bench.submission", b'{"a": ' * 40 + b"1" + b"}" * 40, "nests containers more than"),
    (b"olv2bench.kind", b"ground_truth", "holds ground truth data"),
])
def test_malformed_metadata_is_exit_2(case, worker, tmp_path, key, value, needle):
    src = case["dir"] / "pred.parquet"
    meta = dict(pq.read_schema(src).metadata)
    meta[key] = value
    bad = _rewrite(src, tmp_path / "meta.parquet", metadata=meta)
    line = _one_line_error(worker.cli("score", bad, case["dir"] / "gt.pkl"))
    assert needle in line and len(line) < 400


@pytest.mark.fuzz
def test_pages_carry_checksums_and_a_flipped_bit_is_an_error(case, worker, tmp_path):
    src = case["dir"] / "pred.parquet"
    md = pq.ParquetFile(src).metadata
    data = bytearray(src.read_bytes())
    cc = max((md.row_group(0).column(c) for c in range(md.num_columns)), key=lambda c: c.total_compressed_size)
    # a bit in the middle of the largest column chunk's page data
    start = cc.dictionary_page_offset if cc.has_dictionary_page else cc.data_page_offset
    pos = start + cc.total_compressed_size // 2
    data[pos] ^= 0x10
    bad = tmp_path / "flip.parquet"
    bad.write_bytes(bytes(data))
    line = _one_line_error(worker.cli("score", bad, case["dir"] / "gt.pkl"))
    assert "CRC" in line or "checksum" in line.lower()
    # every single-bit flip in the column data is an error or changes nothing
    rng = np.random.default_rng(0)
    end = md.row_group(0).column(md.num_columns - 1)
    last = end.data_page_offset + end.total_compressed_size
    errors = 0
    for pos in rng.integers(4, last, size=examples(40)):
        data = bytearray(src.read_bytes())
        data[int(pos)] ^= 1 << int(rng.integers(8))
        bad.write_bytes(bytes(data))
        try:
            got = _scores(read_predictions(bad), case["gt"])
        except InputError:
            errors += 1
            continue
        assert got == case["ref"], f"flip at {pos} changed the numbers silently"
    assert errors > 0


def test_parquet_uses_the_frame_rules_of_the_pickle_path(case, tmp_path):
    """The same bad value gives the same message (and field) through both readers."""
    pred = pickle.loads(pickle.dumps(case["pred"]))
    token = next(iter(pred["results"]))
    lane = pred["results"][token]["predictions"]["lane_centerline"][2]
    lane["points"] = lane["points"].copy()
    lane["points"].reshape(-1)[4] = np.inf
    with pytest.raises(InputError) as from_pickle:
        predictions_from_dict(dict(pred, results={token: pred["results"][token]}))

    def inf(t):
        rows = t.column("lane_points").to_pylist()
        rows[0][2][4] = float("inf")
        return _set(t, "lane_points", rows)

    with pytest.raises(InputError) as from_parquet:
        read_predictions(_rewrite(case["dir"] / "pred.parquet", tmp_path / "inf.parquet", inf))
    assert from_pickle.value.field == from_parquet.value.field == "lane_centerline[2].points"
    assert from_pickle.value.message in from_parquet.value.message


def test_null_lists_and_non_regular_files_are_refused(case, tmp_path):
    def null_row(t):
        rows = t.column("lane_id").to_pylist()
        rows[1] = None
        return _set(t, "lane_id", rows)

    bad = _rewrite(case["dir"] / "pred.parquet", tmp_path / "null.parquet", null_row)
    with pytest.raises(InputError, match="null"):
        read_predictions(bad)
    fifo = tmp_path / "fifo.parquet"
    os.mkfifo(fifo)
    line = _one_line_error(_cli_process("score", fifo, case["dir"] / "gt.pkl", timeout=60))
    assert "not a regular file" in line


def test_files_without_checksums_are_read_with_a_warning(case, tmp_path):
    old = tmp_path / "old.parquet"
    # as olv2bench < 0.2 wrote
    pq.write_table(pq.read_table(case["dir"] / "pred.parquet"), old, compression="zstd", data_page_version="1.0")
    with pytest.warns(olv2bench.OLV2BenchWarning, match="carry no checksum"):
        assert _scores(read_predictions(old), case["gt"]) == case["ref"]


@pytest.mark.filterwarnings("ignore:.*inverted traffic-element box:UserWarning")  # the shipped submissions' boxes, scored as the kit does
def test_shipped_parquet_files_are_read():
    for path in [ROOT / "fixtures" / "demo" / "preds.parquet", *sorted((ROOT / "leaderboard").rglob("*.parquet"))]:
        kind = parquet_io.parquet_kind(path)
        data = read_predictions(path) if kind == "predictions" else read_ground_truth(path)
        assert len(data.frames) > 0
        declared = read_declared_path(str(path))
        assert declared.pages and not declared.pages_without_checksum  # regenerated with checksums


# ------------------------------------------------------------------ writers


def _growing_stream(pred):
    """A valid stream whose later frames need wider types: float16, then float32, then float64 and string ids."""
    out = []
    for i, (token, entry) in enumerate(pred["results"].items()):
        p = pickle.loads(pickle.dumps(entry["predictions"]))
        for lane in p["lane_centerline"]:
            lane["points"] = lane["points"].astype(np.float16)
            lane["confidence"] = float(np.float16(lane["confidence"]))
            if i >= 2:
                lane["points"] = lane["points"].astype(np.float32) + np.float32(1e-3)
            if i >= 4:
                lane["points"] = lane["points"].astype(np.float64) + 1e-9
                lane["confidence"] = lane["confidence"] / 3
                lane["id"] = f"lane-{lane['id']}"
        for te in p["traffic_element"]:
            te["points"] = te["points"].astype(np.float16)
            if i >= 5:
                te["category"] = "sign"
                te["points"] = te["points"].astype(np.float64) / 7
        out.append((token, p))
    return out


@pytest.mark.parametrize("precision", [None, {"lane_points": "float16", "te_box": "float16"}])
def test_writer_widens_late_and_keeps_every_frame(tmp_path, precision):
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=7, lanes=5, elements=3), synthetic.PredSpec(seed=5))
    stream = _growing_stream(pred)
    path = tmp_path / "stream.parquet"
    with PredictionWriter(path, metadata={"method": "late"}, row_group_frames=2, precision=precision) as w:
        for token, p in stream:
            w.add(token, p)
    assert w.widenings >= 2 and w.frames_written == len(stream)
    assert os.listdir(tmp_path) == ["stream.parquet"]
    back = read_predictions(path)
    assert list(back.frames) == [olv2bench.frames.as_token(t) for t, _ in stream]
    official = dict(pred, results={t: {"predictions": p} for t, p in stream})
    for protocol in ("v1.0", "v1.1"):
        a, b = olv2bench.evaluate(gt, official, protocol), olv2bench.evaluate(gt, back, protocol)
        assert all(a[m] == b[m] for m in METRICS)
    ref = predictions_from_dict(official)
    for token, fr in back.frames.items():
        want = ref.frames[token]
        assert np.array_equal(fr.lanes.rank, want.lanes.rank) and np.array_equal(fr.elements.box_rank, want.elements.box_rank)
        assert all(np.array_equal(x, y) and x.dtype == y.dtype for x, y in zip(fr.lane_points, want.lane_points))
        assert [str(i) for i in fr.lane_ids] == [str(i) for i in want.lane_ids]


def _leftovers(folder, keep=()):
    return sorted(set(os.listdir(folder)) - set(keep))


@pytest.mark.parametrize("unnamed", [True, False])
def test_no_temporary_file_after_an_exception(tmp_path, monkeypatch, unnamed):
    monkeypatch.setattr(_atomic, "USE_O_TMPFILE", unnamed)
    _, pred = synthetic.make_case(synthetic.SceneSpec(frames=5, lanes=4, elements=2), synthetic.PredSpec(seed=1))
    # files olv2bench did not create, with names like its own, are never touched
    strangers = ["out.parquet.part", ".out.parquet.0123456789ab.olv2bench-part", "out.pkl.part"]
    for name in strangers:
        (tmp_path / name).write_text("not ours")
    with pytest.raises(RuntimeError):
        with PredictionWriter(tmp_path / "out.parquet", row_group_frames=2) as w:
            for token, entry in pred["results"].items():
                w.add(token, entry["predictions"])
            raise RuntimeError("job died")
    assert _leftovers(tmp_path) == sorted(strangers)
    # a failing close() leaves nothing either
    w = PredictionWriter(tmp_path / "out.parquet", row_group_frames=2)
    for token, entry in pred["results"].items():
        w.add(token, entry["predictions"])
    monkeypatch.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(OSError(28, "No space left on device")))
    with pytest.raises(InputError, match="no space left"):
        w.close()
    monkeypatch.undo()
    assert _leftovers(tmp_path) == sorted(strangers)
    assert all((tmp_path / n).read_text() == "not ours" for n in strangers)
    with pytest.raises(ValueError):
        w.close()  # an aborted writer never writes a file later


_KILL_SCRIPT = textwrap.dedent("""
    import sys, time
    from olv2bench.io import _atomic
    from olv2bench.io.parquet_io import PredictionWriter
    from olv2bench.testing import synthetic
    _atomic.USE_O_TMPFILE = sys.argv[2] == "unnamed"
    _, pred = synthetic.make_case(synthetic.SceneSpec(frames=4, lanes=4, elements=2), synthetic.PredSpec(seed=1))
    items = list(pred["results"].items())
    with PredictionWriter(sys.argv[1], row_group_frames=1) as w:
        for i in range(10**6):
            token, entry = items[i % len(items)]
            w.add((token[0], token[1], str(i)), entry["predictions"])
            if i == 3:
                print("writing", flush=True)
            time.sleep(0.001)
""")


@pytest.mark.parametrize("sig,mode", [(signal.SIGKILL, "unnamed"), (signal.SIGTERM, "named"), (signal.SIGINT, "named"),
                                      (signal.SIGKILL, "named")])
def test_killed_writer_leaves_no_output(tmp_path, sig, mode):
    out = tmp_path / "out.parquet"
    (tmp_path / "keep.txt").write_text("x")
    # SIGINT at its default in the writer, even where this run inherits it ignored (a background job, an xdist
    # worker): Python then turns it into KeyboardInterrupt, as in a terminal.
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(out), mode], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=ENV, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert proc.stdout.readline().strip() == "writing", proc.stderr.read()
        time.sleep(0.2)
        proc.send_signal(sig)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:  # a writer that outlived its signal fails the test, and is not left running
            proc.kill()
            proc.wait()
    assert not out.exists()
    left = _leftovers(tmp_path, keep=["keep.txt"])
    if sig == signal.SIGKILL and mode == "named":
        # Without O_TMPFILE a kill -9 may leave the hidden temporary file, never under the output's name.
        assert all(n.startswith(".out.parquet.") and n.endswith(_atomic.TEMP_SUFFIX) for n in left)
    else:
        assert left == []


def test_write_all_atomic_replaces_all_or_nothing(tmp_path, monkeypatch):
    a, b = tmp_path / "a.txt", tmp_path / "b.bin"
    a.write_text("old a")
    os.chmod(a, 0o600)
    _atomic.write_all_atomic([(a, "new a"), (b, b"new b")])
    assert a.read_text() == "new a" and b.read_bytes() == b"new b" and stat.S_IMODE(os.stat(a).st_mode) == 0o600
    with pytest.raises(InputError, match="does not exist"):
        _atomic.write_all_atomic([(a, "newer a"), (tmp_path / "no" / "c.txt", "c")])
    assert a.read_text() == "new a" and _leftovers(tmp_path) == ["a.txt", "b.bin"]


def test_replacing_a_file_keeps_its_permissions(case, tmp_path):
    for name, write in (("p.parquet", lambda p: write_predictions(case["pred"], p)),
                        ("p.pkl", lambda p: convert(case["dir"] / "pred.parquet", p)),
                        ("g.parquet", lambda p: convert(case["dir"] / "gt.pkl", p))):
        path = tmp_path / name
        path.write_bytes(b"old")
        os.chmod(path, 0o600)
        write(path)
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600 and path.read_bytes() != b"old"
    fresh = tmp_path / "fresh.parquet"
    write_predictions(case["pred"], fresh)
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(os.stat(fresh).st_mode) == 0o666 & ~mask


def test_convert_refuses_to_overwrite_its_input(case, worker, tmp_path):
    src = tmp_path / "a.pkl"
    src.write_bytes((case["dir"] / "pred.pkl").read_bytes())
    before = src.read_bytes()
    (tmp_path / "link.pkl").symlink_to(src)
    (tmp_path / "sub").mkdir()
    for dst in (src, tmp_path / "link.pkl", tmp_path / "sub" / ".." / "a.pkl"):
        line = _one_line_error(worker.cli("convert", src, dst))
        assert "input" in line
    assert src.read_bytes() == before
    # an unrelated X.pkl.part survives a conversion to X.pkl
    (tmp_path / "b.pkl.part").write_text("mine")
    assert worker.cli("convert", case["dir"] / "pred.parquet", tmp_path / "b.pkl").returncode == 0
    assert (tmp_path / "b.pkl.part").read_text() == "mine"
    assert _scores(olv2bench.open_predictions(tmp_path / "b.pkl"), case["gt"]) == case["ref"]


def test_write_failures_are_exit_2_naming_the_file(case, worker, tmp_path):
    line = _one_line_error(worker.cli("convert", case["dir"] / "pred.pkl", tmp_path / "nowhere" / "p.parquet"))
    assert "nowhere" in line and "does not exist" in line
    # a full disk (simulated with a file-size limit): exit 2, no partial or temporary file
    for dst in ("p.parquet", "p.pkl"):
        line = _one_line_error(worker.cli("convert", case["dir"] / "pred.parquet", tmp_path / dst, fsize=4096))
        assert dst in line and "cannot write" in line
    assert _leftovers(tmp_path) == []
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        os.chmod(ro, 0o500)
        line = _one_line_error(worker.cli("convert", case["dir"] / "pred.pkl", ro / "p.parquet"))
        assert "permission denied" in line


# ------------------------------------------------------------------ fuzzing

_WORKER = textwrap.dedent("""
    import contextlib, io, json, resource, signal, sys
    resource.setrlimit(resource.RLIMIT_AS, (2 * 2**30, 2 * 2**30))
    from olv2bench.cli import main
    from olv2bench.io.parquet_io import read_predictions
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # past a file-size limit a write fails (EFBIG), as on a full disk
    for line in sys.stdin:
        job = json.loads(line)
        out, err = io.StringIO(), io.StringIO()
        if "frames_of" in job:  # the frames read_predictions finds in a file, in this confined process
            print(len(read_predictions(job["frames_of"]).frames), file=out)
            code = 0
        else:
            fsize = job.get("fsize")
            old = resource.getrlimit(resource.RLIMIT_FSIZE)
            if fsize is not None:
                resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, old[1]))
            try:
                with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                    try:
                        code = main(job["args"])
                    except SystemExit as exc:
                        code = exc.code
            finally:
                resource.setrlimit(resource.RLIMIT_FSIZE, old)
        sys.__stdout__.write(json.dumps({"code": code, "out": out.getvalue(), "err": err.getvalue()}) + "\\n")
        sys.__stdout__.flush()
""")


class _Worker:
    """One process, limited to 2 GiB of address space, that scores many files in turn."""

    def __init__(self):
        self._start()

    def _start(self):
        self.proc = subprocess.Popen([sys.executable, "-c", _WORKER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, env=ENV, text=True)

    def score(self, pred, gt):
        return self.run("score", pred, gt, "--json", "--protocol", "v1.1")

    def cli(self, *args, fsize=None):
        """``olv2bench ARGS`` in the confined worker, as a :class:`helpers.CliRun`; with ``fsize``, under a file-size
        limit of that many bytes (a full disk) for that run only."""
        res = self.run(*args, fsize=fsize)
        return CliRun(res["code"], res["out"], res["err"])

    def frames_of(self, path):
        """How many frames ``read_predictions`` finds in ``path``, read in the confined worker."""
        res = self._send({"frames_of": str(path)})
        assert res["code"] == 0, res
        return int(res["out"])

    def run(self, *args, fsize=None):
        return self._send({"args": [str(a) for a in args], "fsize": fsize})

    def _send(self, job):
        try:
            self.proc.stdin.write(json.dumps(job) + "\n")
            self.proc.stdin.flush()
            line = self.proc.stdout.readline()
        except BrokenPipeError:
            line = ""
        if not line:
            self.proc.wait(timeout=60)
            code, err = self.proc.returncode, self.proc.stderr.read()[-2000:]
            self._start()  # the next example gets a live worker (and hypothesis can shrink this one)
            raise AssertionError(f"the worker died (exit {code}): {err}")
        return json.loads(line)

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=60)




_SWAPS = {
    "lane_points": pa.list_(pa.list_(pa.int32())),
    "lane_points_bits": pa.list_(pa.int64()),
    "lane_confidence": pa.list_(pa.string()),
    "te_box": pa.list_(pa.list_(pa.float32())),
    "te_attribute": pa.list_(pa.float64()),
    "lclc_from": pa.list_(pa.float64()),
    "lcte_element": pa.list_(pa.int64()),
    "timestamp": pa.int64(),
    "te_id": pa.list_(pa.float64()),
}

_mutation = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0, 1)),
    st.tuples(st.just("flip"), st.lists(st.tuples(st.floats(0, 1), st.integers(0, 7)), min_size=1, max_size=4)),
    st.tuples(st.just("overwrite"), st.floats(0, 1), st.binary(min_size=1, max_size=16)),
    st.tuples(st.just("footer"), st.floats(0, 1), st.sampled_from([b"\xff" * 8, b"\x7f", b"\x00" * 4, b"\xfe\xff\xff\x0f"])),
    st.tuples(st.just("swap"), st.sampled_from(sorted(_SWAPS))),
    st.tuples(st.just("meta"), st.sampled_from([b"olv2bench.submission", b"olv2bench.edges", b"olv2bench.kind",
                                                b"olv2bench.format_version"]), st.binary(max_size=12)),
)


def _mutate(src, dst, mutation):
    kind = mutation[0]
    if kind in ("swap", "meta"):
        table = pq.read_table(src)
        if kind == "swap":
            name = mutation[1]
            if name not in table.schema.names:
                return False
            try:
                table = table.set_column(table.schema.get_field_index(name), name, table.column(name).cast(_SWAPS[name]))
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
                return False
        else:
            meta = dict(table.schema.metadata)
            meta[mutation[1]] = mutation[2]
            table = table.replace_schema_metadata(meta)
        pq.write_table(table, dst, compression="zstd", write_page_checksum=True, data_page_version="1.0")
        return True
    data = bytearray(src.read_bytes())
    n = len(data)
    if kind == "truncate":
        data = data[: int(mutation[1] * (n - 1))]
    elif kind == "flip":
        for where, bit in mutation[1]:
            data[min(n - 1, int(where * n))] ^= 1 << bit
    elif kind == "overwrite":
        at = min(n - 1, int(mutation[1] * n))
        data[at : at + len(mutation[2])] = mutation[2]
    else:  # footer: sizes, offsets, counts and the schema are declared there
        footer = int.from_bytes(data[-8:-4], "little")
        at = n - 8 - footer + min(footer - 1, int(mutation[1] * footer))
        data[at : at + len(mutation[2])] = mutation[2]
    dst.write_bytes(bytes(data))
    return True


@seed(20261212)
@example(mutation=("footer", 0.125, b"\x7f"), target="pred")  # pyarrow's metadata accessors abort on this one
@example(mutation=("flip", [(0.001, 5)]), target="gt")  # a page header loses its checksum field
@settings(max_examples=examples(60), deadline=None, suppress_health_check=list(HealthCheck))
@given(mutation=_mutation, target=st.sampled_from(["pred", "gt"]))
def test_fuzz_mutated_parquet_is_exit_2_or_the_same_numbers(case, worker, tmp_path_factory, mutation, target):
    d = case["dir"]
    out = tmp_path_factory.mktemp("fuzz") / f"{target}.parquet"
    assume(_mutate(d / f"{target}.parquet", out, mutation))  # a cast pyarrow cannot make is no example
    pred, gt = (out, d / "gt.parquet") if target == "pred" else (d / "pred.parquet", out)
    res = worker.score(pred, gt)
    assert res["code"] in (0, 2), (mutation, res)
    if res["code"] == 0:
        got = json.loads(res["out"])
        assert {m: got[m] for m in METRICS} == case["ref"], mutation
    else:
        lines = res["err"].strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("olv2bench: error:") and len(lines[0]) < 400, res["err"]


def test_files_of_no_rows_are_read_as_no_frames(case, worker, tmp_path):
    """A well-formed Parquet file of no rows (pyarrow writes its row group with a dictionary page alone, or no page,
    and a data page offset of 0) holds no frames: an empty GT is that error, empty predictions score as missing."""
    for name in ("pred", "gt"):
        src = case["dir"] / f"{name}.parquet"
        empty = _rewrite(src, tmp_path / f"empty-{name}.parquet", lambda t: t.slice(0, 0),
                         metadata=pq.read_schema(src).metadata)
        assert pq.ParquetFile(empty).metadata.num_rows == 0
        reader = olv2bench.open_predictions if name == "pred" else olv2bench.open_ground_truth
        assert len(reader(empty).frames) == 0
    line = _one_line_error(worker.cli("score", case["dir"] / "pred.parquet", tmp_path / "empty-gt.parquet"))
    assert "the ground truth holds no frame" in line
    line = _one_line_error(worker.cli("score", tmp_path / "empty-pred.parquet", case["dir"] / "gt.parquet"))
    assert "4 of 4 ground-truth frame(s) have no prediction" in line
    out = worker.cli("score", tmp_path / "empty-pred.parquet", case["dir"] / "gt.parquet", "--allow-missing-frames",
                     "--json")
    assert out.returncode == 0 and json.loads(out.stdout)["DET_l"] == 0.0


_ARROW_TYPES = [pa.bool_(), pa.int8(), pa.int16(), pa.int32(), pa.int64(), pa.uint8(), pa.uint16(), pa.uint32(),
                pa.uint64(), pa.float16(), pa.float32(), pa.float64()]


@settings(max_examples=examples(80), deadline=None)
@given(typ=st.sampled_from(_ARROW_TYPES), data=st.data())
def test_columns_read_off_their_buffers_equal_pyarrows_conversion(typ, data):
    """parquet_common.numpy_of (which avoids pyarrow's to_numpy and its import of pandas) gives what to_numpy gives,
    for every numeric type and bit offset, sliced and empty arrays, and arrays with nulls."""
    n = data.draw(st.integers(0, 40))
    if typ == pa.bool_():
        raw = data.draw(st.lists(st.booleans(), min_size=n, max_size=n))
    else:
        raw = data.draw(st.lists(st.integers(0, 100), min_size=n, max_size=n))
    if data.draw(st.booleans()) and n:
        raw[data.draw(st.integers(0, n - 1))] = None
    if typ == pa.float16():  # pyarrow builds float16 arrays from numpy only
        arr = pa.array(np.array([np.nan if v is None else v for v in raw], dtype=np.float16), type=typ,
                       mask=np.array([v is None for v in raw], dtype=bool))
    else:
        arr = pa.array(raw, type=typ)
    start = data.draw(st.integers(0, n))
    part = arr.slice(start, data.draw(st.integers(0, n - start)))
    got, want = parquet_common.numpy_of(part), part.to_numpy(zero_copy_only=False)
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_array_equal(got, want)  # NaN where a float is null, as pyarrow gives it
    np.testing.assert_array_equal(parquet_common.validity(part), ~part.is_null().to_numpy(zero_copy_only=False))


def test_reading_parquet_imports_neither_pandas_nor_pyarrow_compute(case, tmp_path):
    """Where pandas is installed, importing it (through pyarrow's to_numpy) cost every Parquet-reading process a
    quarter of a second, and pyarrow.compute (through flatten) another tenth; the readers need neither."""
    code = textwrap.dedent("""
        import sys
        import olv2bench
        olv2bench.evaluate(olv2bench.open_ground_truth(sys.argv[2]), olv2bench.open_predictions(sys.argv[1]))
        print(sorted(m for m in ("pandas", "pyarrow.compute") if m in sys.modules))
    """)
    ls = ROOT / "fixtures" / "lanesegment" / "public-ls-edge"
    for name in ("pred", "gt"):
        convert(ls / f"{name}.pkl", tmp_path / f"ls-{name}.parquet")
    for pred, gt in ((case["dir"] / "pred.parquet", case["dir"] / "gt.parquet"),
                     (tmp_path / "ls-pred.parquet", tmp_path / "ls-gt.parquet")):
        out = subprocess.run([sys.executable, "-c", code, str(pred), str(gt)], capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip() == "[]", (pred, out.stdout)


def test_a_file_changed_in_place_is_read_again(case, tmp_path, monkeypatch):
    """The footer's declarations are kept for a file read again unchanged; a write in place, even of the same size
    with its old modification time put back, is a change (its change time moves), and so is another file."""
    from olv2bench.io import _parquet_meta

    parsed = []
    real = _parquet_meta.read_declared
    monkeypatch.setattr(_parquet_meta, "read_declared", lambda fh, size: parsed.append(size) or real(fh, size))
    monkeypatch.setattr(_parquet_meta, "_RECENT", {})
    path = tmp_path / "f.parquet"
    data = (case["dir"] / "pred.parquet").read_bytes()
    path.write_bytes(data)
    first = read_declared_path(str(path))
    assert read_declared_path(str(path)) == first and len(parsed) == 1
    st_old = os.stat(path)
    time.sleep(0.05)
    with open(path, "r+b") as fh:  # the same inode, size and bytes
        fh.write(data)
    os.utime(path, ns=(st_old.st_atime_ns, st_old.st_mtime_ns))
    assert os.stat(path).st_mtime_ns == st_old.st_mtime_ns and os.stat(path).st_size == st_old.st_size
    assert read_declared_path(str(path)) == first and len(parsed) == 2
    other = read_declared_path(str(case["dir"] / "gt.parquet"))
    assert other != first and len(parsed) == 3

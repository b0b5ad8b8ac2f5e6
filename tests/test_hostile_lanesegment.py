"""Hostile and careless input to the lane-segment surfaces: Parquet, pickles' frame dicts, the JSON tree,
the distances' working memory, and `check`.

Every input either scores the number it means or is refused with one short line (InputError, exit 2):
never an internal error, never a silently different number.
"""

import io
import json
import pickle
import tracemalloc
import warnings

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import ROOT, examples
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import olv2bench
from olv2bench.errors import InputError
from olv2bench.frames.lanesegment import ls_gt_frame, ls_pred_frame
from olv2bench.io import parquet_lanesegment as pls
from olv2bench.io.lanesegment_tree import resample_lines
from olv2bench.metrics import lanesegment as lsm

CASE = ROOT / "fixtures" / "lanesegment" / "public-ls-edge"
LS_METRICS = ("DET_l", "DET_a", "DET_t", "TOP_ll", "TOP_lt", "OLUS")


def _quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)
        return fn(*args, **kwargs)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The case as pickles and Parquet, and its numbers."""
    d = tmp_path_factory.mktemp("lshostile")
    pred, gt = _quiet(olv2bench.open_predictions, CASE / "pred.pkl"), _quiet(olv2bench.open_ground_truth, CASE / "gt.pkl")
    pls.write_ls_predictions(pred, d / "pred.parquet")
    pls.write_ls_ground_truth(gt, d / "gt.parquet")
    ref = _quiet(olv2bench.evaluate, CASE / "gt.pkl", CASE / "pred.pkl", "v1.1")
    return {"dir": d, "pred": d / "pred.parquet", "gt": d / "gt.parquet", "ref": {m: ref[m] for m in LS_METRICS}}


def _rewrite(src, dst, transform):
    table = pq.read_table(src)
    meta = table.schema.metadata
    pq.write_table(transform(table).replace_schema_metadata(meta), dst, compression="zstd", write_page_checksum=True,
                   data_page_version="1.0")
    return dst


def _with(name, rows, typ=None):
    def transform(table):
        t = typ or table.schema.field(name).type
        return table.set_column(table.schema.get_field_index(name), name, pa.array(rows(table), type=t))
    return transform


def _rows(table, name):
    return table.column(name).to_pylist()


def _refused(path, kind, *needles):
    read = pls.read_ls_predictions if kind == "pred" else pls.read_ls_ground_truth
    with pytest.raises(InputError) as err:
        _quiet(read, path)
    text = str(err.value)
    assert "\n" not in text and len(text) < 400, text
    for n in needles:
        assert n in text, (n, text)
    return text


# ------------------------------------------------------------------ Parquet: one test per bug found


def test_a_column_that_is_not_a_list_is_refused_naming_it(files, tmp_path):
    """Was an internal error (AttributeError: no attribute 'offsets'), exit 3."""
    n = pq.read_metadata(files["pred"]).num_rows
    for name in ("area_category", "ls_centerline", "lsls_confidence"):
        bad = _rewrite(files["pred"], tmp_path / f"{name}.parquet", _with(name, lambda t: [1] * n, pa.int64()))
        _refused(bad, "pred", f"column {name!r} has type int64")


def test_a_missing_string_column_is_named(files, tmp_path):
    """Was 'not a readable Parquet file (b'ls_id.list.element')'."""
    bad = _rewrite(files["gt"], tmp_path / "noid.parquet", lambda t: t.drop(["ls_id"]))
    _refused(bad, "gt", "missing column 'ls_id'")


@pytest.mark.parametrize("name, change, what", [
    ("ls_centerline", "extra", "lane segments"),   # was: the extra line silently dropped
    ("area_points", "fewer", "areas"),              # was: the last area silently dropped
    ("area_points_bits", "fewer", "areas"),         # was: zip() dropped the area
    ("te_id", "empty", "traffic elements"),          # was: every element of the frame dropped
])
def test_per_frame_lists_of_other_lengths_are_refused(files, tmp_path, name, change, what):
    def rows(table):
        out = _rows(table, name)
        f = next(i for i, r in enumerate(out) if r)
        out[f] = out[f] + out[f][:1] if change == "extra" else (out[f][1:] if change == "fewer" else [])
        return out
    bad = _rewrite(files["gt"], tmp_path / "len.parquet", _with(name, rows))
    _refused(bad, "gt", name, what)


def test_values_the_declared_precision_cannot_hold_are_refused(files, tmp_path):
    """Was silently rounded to the declared float32 (a different number)."""
    def rows(table):
        out = _rows(table, "ls_left_laneline")
        f = next(i for i, r in enumerate(out) if r)
        out[f][0][0] = 0.1
        return out
    bad = _rewrite(files["pred"], tmp_path / "repr.parquet", _with("ls_left_laneline", rows, pa.list_(pa.list_(pa.float64()))))
    _refused(bad, "pred", "lane_segment[0].left_laneline", "cannot represent")


def test_an_edge_given_twice_is_refused(files, tmp_path):
    """Was scored with the last of the two confidences."""
    table = pq.read_table(files["pred"])
    f = next(i for i, r in enumerate(_rows(table, "lsls_from")) if r)

    def dup(t):
        for c in ("lsls_from", "lsls_to", "lsls_confidence"):
            rows = _rows(t, c)
            rows[f] = rows[f] + ([0.99] if c == "lsls_confidence" else rows[f][:1])
            t = t.set_column(t.schema.get_field_index(c), c, pa.array(rows, t.schema.field(c).type))
        return t
    _refused(_rewrite(files["pred"], tmp_path / "dup.parquet", dup), "pred", "topology_lsls", "given twice")


def test_edge_indices_of_another_type_are_refused(files, tmp_path):
    """Boolean edge indices were read as 0 and 1 (TOP_ll 0.56 instead of 0.66)."""
    bad = _rewrite(files["pred"], tmp_path / "b.parquet",
                   _with("lsls_from", lambda t: [[bool(v) for v in r] for r in _rows(t, "lsls_from")], pa.list_(pa.bool_())))
    _refused(bad, "pred", "lsls_from", "bool")


def test_null_lines_and_string_categories_are_refused_plainly(files, tmp_path):
    try:
        bad = _rewrite(files["gt"], tmp_path / "n.parquet",
                       _with("te_box", lambda t: [[None] + r[1:] if r else r for r in _rows(t, "te_box")]))
    except pa.ArrowNotImplementedError:  # pyarrow 17 (the last for Python 3.8) cannot write null list items
        bad = None
    if bad is not None:
        _refused(bad, "gt", "te_box", "null")
    bad = _rewrite(files["gt"], tmp_path / "s.parquet", _with(
        "area_category", lambda t: [[str(v) for v in r] for r in _rows(t, "area_category")], pa.list_(pa.string())))
    _refused(bad, "gt", "area_category", "has type")


def test_intersection_column_of_the_wrong_shape(files, tmp_path):
    def rows(change):
        def f(t):
            out = _rows(t, "ls_intersection")
            k = next(i for i, r in enumerate(out) if r)
            out[k] = out[k][1:] if change == "short" else out[k] + [True]
            return out
        return f
    for change in ("short", "long"):
        _refused(_rewrite(files["gt"], tmp_path / f"{change}.parquet", _with("ls_intersection", rows(change))),
                 "gt", "ls_intersection", "flags for")
    bad = _rewrite(files["gt"], tmp_path / "i.parquet", _with(
        "ls_intersection", lambda t: [[int(v) for v in r] for r in _rows(t, "ls_intersection")], pa.list_(pa.int8())))
    _refused(bad, "gt", "ls_intersection")
    # A null list (a frame without flags) and the column on predictions change no number.
    nulls = _rewrite(files["gt"], tmp_path / "nulls.parquet",
                     _with("ls_intersection", lambda t: [None] * t.num_rows))
    extra = _rewrite(files["pred"], tmp_path / "extra.parquet",
                     lambda t: t.append_column("ls_intersection", pa.array([["x"]] * t.num_rows)))
    got = _quiet(olv2bench.evaluate, nulls, extra, "v1.1")
    assert {m: got[m] for m in LS_METRICS} == files["ref"]


def test_te_categories_of_strings_and_huge_ids_are_written(tmp_path):
    """The writer raised ValueError on a string category and OverflowError on an id beyond int64."""
    with open(CASE / "pred.pkl", "rb") as fh:  # a fixture of this repository
        sub = pickle.load(fh)
    frame = next(iter(sub["results"].values()))["predictions"]
    frame["traffic_element"][0]["category"] = "light"
    frame["lane_segment"][0]["id"] = 2**64
    pred = _from_dict(sub)
    pls.write_ls_predictions(pred, tmp_path / "p.parquet")
    back = pls.read_ls_predictions(tmp_path / "p.parquet")
    token = next(iter(back.frames))
    assert back.frames[token].elements.category[0] == "light" and str(back.frames[token].lane_ids[0]) == str(2**64)
    want = _quiet(olv2bench.evaluate, CASE / "gt.pkl", pred, "v1.1")
    got = _quiet(olv2bench.evaluate, CASE / "gt.pkl", back, "v1.1")
    assert {m: got[m] for m in LS_METRICS} == {m: want[m] for m in LS_METRICS}


def _from_dict(sub):
    from olv2bench.frames.dataset import predictions_from_dict

    return predictions_from_dict(sub)


# ------------------------------------------------------------------ Parquet: fuzzed columns

_COLUMN_MUTATIONS = ("drop", "as_int", "null_row", "empty_row", "extra_entry", "nan_value", "tenth", "null_value")


def _mutate(table, name, how, row):
    typ = table.schema.field(name).type
    rows = _rows(table, name)
    row %= len(rows)
    if how == "drop":
        return table.drop([name])
    if how == "as_int":
        return table.set_column(table.schema.get_field_index(name), name, pa.array([1] * len(rows)))
    if name in ("split", "segment_id", "timestamp", "source", "source_id"):  # one text a frame, not a list
        return None
    if how == "null_row":
        rows[row] = None
    elif how == "empty_row":
        rows[row] = []
    elif how == "extra_entry":
        if not rows[row]:
            return None
        rows[row] = rows[row] + rows[row][:1]
    elif how == "null_value":
        if not rows[row]:
            return None
        rows[row] = [None] + rows[row][1:]
    else:  # a number no longer finite, or one no float16/float32 holds
        value = float("nan") if how == "nan_value" else 0.1
        if how == "tenth" and name.endswith("_confidence"):  # 0.1 is a confidence like any other
            return None
        if not pa.types.is_floating(getattr(getattr(typ.value_type, "value_type", typ.value_type), "value_type",
                                            getattr(typ.value_type, "value_type", typ.value_type))) or not rows[row]:
            return None
        if isinstance(rows[row][0], list):
            rows[row][0] = [value] + rows[row][0][1:]
            typ = pa.list_(pa.list_(pa.float64(), 4)) if name == "te_box" else pa.list_(pa.list_(pa.float64()))
        else:
            rows[row] = [value] + rows[row][1:]
            typ = pa.list_(pa.float64())
    return table.set_column(table.schema.get_field_index(name), name, pa.array(rows, type=typ))


def _fingerprint(frames):
    """Everything of the frames that a metric reads."""
    out = []
    for token, fr in frames.items():
        out.append((token, [(p.xyz.tobytes(), p.offsets.tobytes(), p.rank.tobytes()) for p in
                            (fr.centerline, fr.left, fr.right, fr.area)],
                    fr.area_category.tobytes(), fr.elements.boxes.tobytes(), fr.elements.attr.tobytes(),
                    np.asarray(fr.topology_ll, np.float64).tobytes(), np.asarray(fr.topology_lt, np.float64).tobytes(),
                    None if fr.lane_conf is None else fr.lane_conf.tobytes(),
                    None if fr.area_conf is None else fr.area_conf.tobytes()))
    return out


@pytest.fixture(scope="module")
def tables(files):
    out = {}
    for kind in ("pred", "gt"):
        read = pls.read_ls_predictions if kind == "pred" else pls.read_ls_ground_truth
        out[kind] = (pq.read_table(files[kind]), _fingerprint(_quiet(read, files[kind]).frames))
    return out


@settings(max_examples=examples(40), deadline=None, suppress_health_check=list(HealthCheck))
@given(kind=st.sampled_from(["pred", "gt"]), column=st.integers(0, 40), how=st.sampled_from(_COLUMN_MUTATIONS),
       row=st.integers(0, 100))
def test_mutated_columns_are_refused_or_read_the_same(files, tables, tmp_path_factory, kind, column, how, row):
    table, want = tables[kind]
    name = table.column_names[column % table.num_columns]
    mutated = _mutate(table, name, how, row)
    if mutated is None or mutated.equals(table):
        return
    path = tmp_path_factory.mktemp("mut") / "m.parquet"
    try:
        pq.write_table(mutated.replace_schema_metadata(table.schema.metadata), path, write_page_checksum=True, data_page_version="1.0")
    except pa.ArrowNotImplementedError:  # pyarrow 17 (the last for Python 3.8) cannot write null list items
        assume(False)
    read = pls.read_ls_predictions if kind == "pred" else pls.read_ls_ground_truth
    try:
        got = _quiet(read, path)
    except InputError as err:
        assert "\n" not in str(err) and len(str(err)) < 400, str(err)
        return
    # Accepted: only where the mutation touched nothing a metric reads (an id, a flag, an element's category).
    assert _fingerprint(got.frames) == want, (name, how)


@pytest.mark.fuzz
def test_bit_flips_and_truncations_are_refused_or_read_the_same(files, tables, tmp_path):
    """Damaged files: the same frames, bit for bit, or InputError (one line)."""
    raw = files["pred"].read_bytes()
    rng = np.random.default_rng(7)
    damaged = []
    for pos in rng.integers(4, len(raw) - 8, size=examples(30)).tolist():
        data = bytearray(raw)
        data[pos] ^= 1 << int(rng.integers(0, 8))
        damaged.append(bytes(data))
    damaged += [raw[:cut] for cut in (len(raw) // 2, len(raw) - 9, 100, 0)]
    refused = 0
    path = tmp_path / "bad.parquet"
    for data in damaged:
        path.write_bytes(data)
        try:
            got = _quiet(pls.read_ls_predictions, path)
        except InputError as err:
            assert "\n" not in str(err) and len(str(err)) < 400, str(err)
            refused += 1
            continue
        assert _fingerprint(got.frames) == tables["pred"][1]
    assert refused >= 4


# ------------------------------------------------------------------ frame dicts (pickles, JSON)


def _frame(kind):
    with open(CASE / ("gt.pkl" if kind == "gt" else "pred.pkl"), "rb") as fh:  # fixtures of this repository
        data = pickle.load(fh)
    if kind == "gt":
        token, frame = next((t, f["annotation"]) for t, f in data.items() if f["annotation"]["area"])
    else:
        token, frame = next((t, f["predictions"]) for t, f in data["results"].items() if f["predictions"]["area"])
    return token, frame


_GT_FRAME, _PRED_FRAME = _frame("gt"), _frame("pred")

_values = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=6), st.lists(st.integers(-3, 3), max_size=3), st.just(np.array([[2]])), st.just(b"x"),
    st.just({"a": 1}), st.just(np.int64(1)), st.just(np.float32(2.0)),
)


@settings(max_examples=examples(80), deadline=None)
@given(kind=st.sampled_from(["gt", "pred"]), key=st.sampled_from(["category", "flag", "confidence"]), value=_values)
def test_scalar_fields_of_any_type(kind, key, value):
    """An area category, a segment's flag, a confidence: accepted as what it means, or refused naming it."""
    token, frame = _GT_FRAME if kind == "gt" else _PRED_FRAME
    frame = dict(frame)
    if key == "category":
        frame["area"] = [dict(frame["area"][0], category=value)] + list(frame["area"][1:])
        field = "area[0].category"
    else:
        name = "is_intersection_or_connector" if key == "flag" else "confidence"
        if key == "confidence" and kind == "gt":
            return
        frame["lane_segment"] = [dict(frame["lane_segment"][0], **{name: value})] + list(frame["lane_segment"][1:])
        field = f"lane_segment[0].{name}"
    build = ls_gt_frame if kind == "gt" else ls_pred_frame
    try:
        fr = build(token, frame)
    except InputError as err:
        assert field in str(err) and "\n" not in str(err), str(err)
        return
    arr = np.asarray(value) if not isinstance(value, (dict, bytes)) else None
    if key == "category":
        assert arr is not None and arr.size == 1 and int(arr.reshape(()).item()) == int(fr.area_category[0])
    elif key == "flag" and kind == "gt":
        assert value is None or (arr is not None and arr.size == 1 and bool(arr.reshape(())) == bool(fr.lane_intersection[0])
                                 and int(arr.reshape(())) in (0, 1))
    elif key == "confidence":
        assert arr is not None and arr.size == 1 and float(arr.reshape(())) == fr.lane_conf[0]


@pytest.mark.parametrize("value", [2**70, -(2**64), 1e300, np.uint64(2**64 - 1)])
def test_area_categories_beyond_int64_are_refused_naming_the_field(value):
    """Was OverflowError from the API (exit 2 from the CLI, naming no field)."""
    token, frame = _PRED_FRAME
    frame = dict(frame, area=[dict(frame["area"][0], category=value)] + list(frame["area"][1:]))
    with pytest.raises(InputError, match=r"area\[0\]\.category"):
        ls_pred_frame(token, frame)


@settings(max_examples=examples(30), deadline=None)
@given(kind=st.sampled_from(["gt", "pred"]), line=st.sampled_from(["centerline", "left_laneline", "right_laneline", "area"]),
       n=st.integers(0, 3), bad=st.sampled_from([None, np.nan, np.inf, -np.inf, 1e300]), closed=st.booleans())
def test_lines_of_few_points_and_odd_coordinates(kind, line, n, bad, closed):
    token, frame = _GT_FRAME if kind == "gt" else _PRED_FRAME
    frame = dict(frame)
    pts = np.arange(3 * n, dtype=np.float64).reshape(n, 3)
    if n and bad is not None:
        pts[0, 1] = bad
    if closed and n > 1:
        pts[-1] = pts[0]
    if line == "area":
        frame["area"] = [dict(frame["area"][0], points=pts)] + list(frame["area"][1:])
        field = "area[0].points"
    else:
        frame["lane_segment"] = [dict(frame["lane_segment"][0], **{line: pts})] + list(frame["lane_segment"][1:])
        field = f"lane_segment[0].{line}"
    build = ls_gt_frame if kind == "gt" else ls_pred_frame
    need = 2 if kind == "gt" else 1
    if n < need or (n and bad is not None and not np.isfinite(bad)):
        with pytest.raises(InputError, match=field.replace("[", r"\[").replace("]", r"\]")):
            build(token, frame)
    else:
        fr = build(token, frame)
        got = fr.area.line(0) if line == "area" else getattr(fr, {"centerline": "centerline", "left_laneline": "left",
                                                                    "right_laneline": "right"}[line]).line(0)
        assert np.array_equal(got, pts)


# ------------------------------------------------------------------ working memory


def test_one_long_json_line_among_many_short_ones_stays_small():
    """The resampling padded every line to the longest: 2000 lines and one of 20000 points took ~1 GB."""
    lines = [np.array([[0.0, 0.0, 0.0], [1.0, float(i), 0.0]]) for i in range(2000)]
    lines.append(np.stack([np.linspace(0, 50, 20000), np.zeros(20000), np.zeros(20000)], axis=1))
    tracemalloc.start()
    try:
        out = resample_lines(lines, 10)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 64 * 2**20, peak
    assert len(out) == 2001 and all(o.shape == (10, 3) and o.dtype == np.float32 for o in out)
    # Each line resampled alone gives the same points.
    for i in (0, 1999, 2000):
        assert np.array_equal(resample_lines([lines[i]], 10)[0], out[i])


def test_long_predicted_lines_are_scored_in_batches_of_bounded_memory(monkeypatch):
    """Batches were 4096 pairs whatever the points: long areas claimed (pairs x points x points) memory at once."""
    gt, pred = _GT_FRAME[1], _PRED_FRAME[1]
    token = _GT_FRAME[0]
    g = ls_gt_frame(token, gt)
    long_areas = [dict(a, points=np.repeat(np.asarray(gt["area"][0]["points"], np.float64), 200, axis=0), id=9000 + i)
                  for i, a in enumerate(pred["area"] * 4)]
    p = ls_pred_frame(token, dict(pred, area=long_areas))
    want = lsm.area_distance_matrices([(g, p)], True, limit_m=1.5)
    from olv2bench.metrics import geometry

    monkeypatch.setattr(geometry, "POINT_DISTANCES_PER_BATCH", 1 << 16)
    tracemalloc.start()
    try:
        got = lsm.area_distance_matrices([(g, p)], True, limit_m=1.5)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert all(np.array_equal(a, b) for a, b in zip(got, want))
    assert peak < 16 * 2**20, peak


def test_batches_shrink_with_the_points_only_beyond_the_usual_sizes():
    from olv2bench.constants import GEOMETRY_BATCH_PAIRS
    from olv2bench.metrics.geometry import pair_batch

    assert pair_batch(20 * 20) == GEOMETRY_BATCH_PAIRS and pair_batch(1 << 24) == 1


def test_a_pair_of_lines_too_long_to_compare_is_refused():
    from olv2bench.errors import InputError
    from olv2bench.metrics.geometry import pair_batch

    with pytest.raises(InputError, match="lines too long to compare"):
        pair_batch(10**9)


# ------------------------------------------------------------------ check


@pytest.fixture(scope="module")
def ls_result(tmp_path_factory):
    d = tmp_path_factory.mktemp("lscheck")
    res = _quiet(olv2bench.evaluate, CASE / "gt.pkl", CASE / "pred.pkl", "v1.1")
    path = d / "base.json"
    path.write_text(res.to_json())
    return path


def _check(tmp_path, base, edit):
    from olv2bench.cli.main import main

    data = json.loads(base.read_text())
    edit(data)
    cur = tmp_path / "cur.json"
    cur.write_text(json.dumps(data))
    err = io.StringIO()
    import contextlib

    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(["check", str(cur), "--baseline", str(base)])
    return rc, err.getvalue()


@pytest.mark.parametrize("metric", ["OLUS", "DET_a"])
@pytest.mark.parametrize("value", [2.0, -0.1, 1.0000001])
def test_check_refuses_metrics_outside_the_unit_interval(tmp_path, ls_result, metric, value):
    """Was compared as if a result: -0.1 an exit-1 'dropped', 2.0 an 'improvement'."""
    rc, err = _check(tmp_path, ls_result, lambda d: d.__setitem__(metric, value))
    assert rc == 2 and metric in err and "outside [0, 1]" in err and len(err.strip().splitlines()) == 1, err


def test_check_of_a_lane_segment_result_without_its_task_says_so(tmp_path, ls_result):
    rc, err = _check(tmp_path, ls_result, lambda d: d.pop("task"))
    assert rc == 2 and "no 'task' key" in err and "lanesegment" in err, err
    rc, err = _check(tmp_path, ls_result, lambda d: d.__setitem__("OLUS", float("nan")))
    assert rc == 2 and "non-finite" in err



# ------------------------------------------------------------------ the JSON tree (-ls.json)


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    from olv2bench.io.lanesegment_tree import write_lanesegment_tree

    root = tmp_path_factory.mktemp("lstree")
    write_lanesegment_tree(_quiet(olv2bench.open_ground_truth, CASE / "gt.pkl"), root)
    first = sorted(root.rglob("*-ls.json"))[0]
    return root, first, first.read_text()


def _set_path(key, *index, value):
    def edit(a):
        target = a[key]
        for i in index[:-1]:
            target = target[i]
        target[index[-1]] = value
    return edit


_TREE_EDITS = {
    # was: OverflowError (numpy 2), or wrapped to 44 / to 1 for 257 (numpy 1.x): an internal error or a silent edge
    "topology 300": (_set_path("topology_lsls", 0, 0, value=300), "topology_lsls", "only 0 and 1"),
    "topology 257": (_set_path("topology_lsls", 0, 0, value=257), "topology_lsls", "only 0 and 1"),
    # was: truncated to 0 by the int8 conversion, a GT edge silently dropped
    "topology 0.5": (_set_path("topology_lsls", 0, 1, value=0.5), "topology_lsls", "only 0 and 1"),
    "topology '1'": (_set_path("topology_lsls", 0, 0, value="1"), "topology_lsls", "expected numbers"),
    # was: a frame without areas (or without anything) scored as such
    "no area key": (lambda a: a.pop("area"), "area", "missing"),
    "no annotation keys": (lambda a: a.clear(), "lane_segment", "missing"),
    # was: the string parsed as a number
    "coordinate '1'": (_set_path("lane_segment", 0, "centerline", 0, 0, value="1"), "lane_segment[0].centerline",
                       "expected numbers"),
    # was: 'coordinates must be finite (found NaN or inf)' for a finite number
    "coordinate 1e39": (_set_path("lane_segment", 0, "left_laneline", 0, 0, value=1e39), "lane_segment[0].left_laneline",
                        "float32 range"),
    # was: 'malformed annotation (InputError: <path>: lane_segment[0]...)', the file named twice
    "one point": (_set_path("lane_segment", 0, "centerline", value=[[0, 0, 0]]), "lane_segment[0].centerline", "at least 2"),
    "segments not a list": (lambda a: a.__setitem__("lane_segment", {"a": 1}), "lane_segment", "a list of objects"),
}


@pytest.mark.parametrize("edit", sorted(_TREE_EDITS))
def test_bad_lane_segment_json_is_refused_naming_the_field(tree, edit):
    from olv2bench.io.lanesegment_tree import load_lanesegment_tree

    root, first, text = tree
    change, field, needle = _TREE_EDITS[edit]
    data = json.loads(text)
    change(data["annotation"])
    try:
        first.write_text(json.dumps(data))
        with pytest.raises(InputError) as err:
            _quiet(load_lanesegment_tree, root)
    finally:
        first.write_text(text)
    msg = str(err.value)
    assert field in msg and needle in msg and msg.count(str(first)) == 1 and "InputError" not in msg, msg



def test_a_small_file_declaring_much_data_is_refused_before_decoding(files, tmp_path, monkeypatch):
    from olv2bench.io import parquet_common

    monkeypatch.setattr(parquet_common, "DECODE_FLOOR_BYTES", 2**20)
    n_values = 300_000  # 2.4 MB declared at 8 bytes a value, for a file of a few kB (zeros compress)

    def bomb(table):
        rows = _rows(table, "area_points")
        f = next(i for i, r in enumerate(rows) if r)
        rows[f] = [[0.0] * n_values] + rows[f][1:]
        # Built from numpy float16 arrays: older pyarrow cannot convert Python floats to float16.
        lines = [np.asarray(line, dtype=np.float16) for r in rows for line in r]
        inner = pa.ListArray.from_arrays(pa.array(np.cumsum([0] + [len(x) for x in lines]).astype(np.int32)),
                                         pa.array(np.concatenate(lines)))
        column = pa.ListArray.from_arrays(pa.array(np.cumsum([0] + [len(r) for r in rows]).astype(np.int32)), inner)
        return table.set_column(table.schema.get_field_index("area_points"), "area_points", column)
    path = _rewrite(files["pred"], tmp_path / "bomb.parquet", bomb)
    assert path.stat().st_size < 200_000

    def no_decoding(*a, **k):
        raise AssertionError("decoded before the budget check")

    monkeypatch.setattr(pq.ParquetFile, "read_row_group", no_decoding)
    _refused(path, "pred", "MiB of decoded data")


def test_pictures_of_tokens_that_share_a_file_name_are_all_kept(tmp_path, monkeypatch):
    """Segment ids 'a/b' and 'a_b' both became a_b_<timestamp>.png: the second picture overwrote the first."""
    pytest.importorskip("matplotlib")
    import contextlib

    from olv2bench.cli.main import main
    from olv2bench.plots import bev

    with open(CASE / "gt.pkl", "rb") as fh:  # fixtures of this repository
        gt = pickle.load(fh)
    with open(CASE / "pred.pkl", "rb") as fh:
        sub = pickle.load(fh)
    (t0, f0), (t1, f1) = list(gt.items())[:2]
    names = {t0: (t0[0], "a/b", "1"), t1: (t1[0], "a_b", "1")}
    gt = {names[t]: f for t, f in ((t0, f0), (t1, f1))}
    sub["results"] = {names[t]: sub["results"][t] for t in (t0, t1)}
    (tmp_path / "gt.pkl").write_bytes(pickle.dumps(gt))
    (tmp_path / "pred.pkl").write_bytes(pickle.dumps(sub))
    monkeypatch.setattr(bev, "save_frame_png", lambda view, path: open(path, "wb").write(b"png"))
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        rc = main(["plot", "--worst", "2", "--out", str(tmp_path / "out"), str(tmp_path / "pred.pkl"),
                   str(tmp_path / "gt.pkl")])
    assert rc == 0
    assert len(list((tmp_path / "out").iterdir())) == 2


def _piled_frame(k_gt, k_pred, areas=False):
    """The case's first frame with ``k_gt`` GT and ``k_pred`` predicted copies of one segment (or, with ``areas``,
    of one area and no segments), as official dicts: every pair is near enough to be compared in full."""
    from olv2bench.io.pickle_io import restricted_load

    gt, pred = restricted_load(CASE / "gt.pkl"), restricted_load(CASE / "pred.pkl")
    token = next(iter(gt))
    g_frame, p_frame = gt[token], pred["results"][token]["predictions"]
    n_te_g, n_te_p = len(g_frame["annotation"]["traffic_element"]), len(p_frame["traffic_element"])
    line = g_frame["annotation"]["lane_segment"][0]["centerline"]
    segment = {key: value for key, value in g_frame["annotation"]["lane_segment"][0].items() if key != "id"}
    area = {"category": 1, "points": line}
    if areas:
        g_items, p_items, g_areas, p_areas = [], [], [dict(area, id=i) for i in range(k_gt)], [
            dict(area, id=i, confidence=0.5) for i in range(k_pred)]
    else:
        g_items = [dict(segment, id=i) for i in range(k_gt)]
        p_items = [dict(segment, id=i, confidence=0.5) for i in range(k_pred)]
        g_areas, p_areas = [], []
    n_g, n_p = len(g_items), len(p_items)
    g_ann = dict(g_frame["annotation"], lane_segment=g_items, area=g_areas, topology_lsls=np.zeros((n_g, n_g)),
                 topology_lste=np.zeros((n_g, n_te_g)))
    p_ann = dict(p_frame, lane_segment=p_items, area=p_areas, topology_lsls=np.zeros((n_p, n_p)),
                 topology_lste=np.zeros((n_p, n_te_p)))
    return {token: dict(g_frame, annotation=g_ann)}, dict(pred, results={token: {"predictions": p_ann}})


@pytest.mark.parametrize("areas", [False, True], ids=["segments", "areas"])
def test_lines_piled_on_one_another_are_refused_past_the_frame_limit(monkeypatch, areas):
    """Identical lines by the hundred make every pair a candidate (billions of point distances from a few KB):
    a frame whose candidate pairs need more than MAX_POINT_DISTANCES_PER_FRAME is refused, naming the frame; one at
    the limit is scored."""
    from olv2bench.metrics import geometry

    k = 6
    per_pair = 10 * 10 * (1 if areas else 3)  # lines of 10 points; a segment has three
    gt, pred = _piled_frame(k, k, areas)
    unlimited = _quiet(olv2bench.evaluate, gt, pred, "v1.1").to_dict()
    monkeypatch.setattr(geometry, "MAX_POINT_DISTANCES_PER_FRAME", k * k * per_pair)
    assert _quiet(olv2bench.evaluate, gt, pred, "v1.1").to_dict() == unlimited  # at the limit: scored, the same
    gt, pred = _piled_frame(k, k + 1, areas)
    with pytest.raises(InputError) as refused:
        _quiet(olv2bench.evaluate, gt, pred, "v1.1")
    assert str(refused.value).startswith("frame val/00011000/315970000000000000: ")
    assert f"needs {k * (k + 1) * per_pair:.3g} point distances" in str(refused.value)


def test_empty_collections_are_of_no_task(tmp_path):
    """An empty GT collection or submission is of no task in particular: an empty GT beside lane-segment predictions
    is "no frame", not "of the centerline task"; an empty lane-segment submission scores as frames without a
    prediction (an error unless allowed), in every format."""
    from helpers import run_cli

    from olv2bench.io.pickle_io import restricted_load

    sub = restricted_load(CASE / "pred.pkl")
    (tmp_path / "gt.pkl").write_bytes(pickle.dumps({}))
    (tmp_path / "pred.pkl").write_bytes(pickle.dumps(dict(sub, results={})))
    res = run_cli("score", str(CASE / "pred.pkl"), str(tmp_path / "gt.pkl"))
    assert res.returncode == 2 and "the ground truth holds no frame" in res.stderr and "task" not in res.stderr
    n = len(restricted_load(CASE / "gt.pkl"))
    res = run_cli("score", str(tmp_path / "pred.pkl"), str(CASE / "gt.pkl"))
    assert res.returncode == 2 and f"{n} of {n} ground-truth frame(s) have no prediction" in res.stderr
    res = run_cli("score", str(tmp_path / "pred.pkl"), str(CASE / "gt.pkl"), "--allow-missing-frames", "--json")
    assert res.returncode == 0 and json.loads(res.stdout)["task"] == "lanesegment"
    empty = _quiet(olv2bench.evaluate, CASE / "gt.pkl", dict(sub, results={}), "v1.1", allow_missing_frames=True)
    assert empty["DET_l"] == 0.0 and empty.to_dict()["task"] == "lanesegment"
    # The same submission converted to Parquet (an empty submission is written in the centerline format: no frame
    # says otherwise), and an empty lane-segment Parquet file, read as no frames by the CLI and the library alike.
    assert run_cli("convert", str(tmp_path / "pred.pkl"), str(tmp_path / "pred.parquet")).returncode == 0
    pls.write_ls_predictions(olv2bench.frames.dataset.Predictions(frames={}, task="lanesegment"),
                             tmp_path / "ls.parquet")
    pls.write_ls_ground_truth(olv2bench.frames.dataset.GroundTruth(frames={}, task="lanesegment"),
                              tmp_path / "gt.parquet")
    for name in ("pred.parquet", "ls.parquet"):
        res = run_cli("score", str(tmp_path / name), str(CASE / "gt.pkl"), "--allow-missing-frames", "--json")
        assert res.returncode == 0 and json.loads(res.stdout)["DET_l"] == 0.0, res.stderr
        assert _quiet(olv2bench.evaluate, CASE / "gt.pkl", tmp_path / name, allow_missing_frames=True)["DET_l"] == 0
    res = run_cli("score", str(CASE / "pred.pkl"), str(tmp_path / "gt.parquet"))
    assert res.returncode == 2 and "the ground truth holds no frame" in res.stderr


def test_a_frame_without_its_segments_is_told_so():
    """A lane-segment frame that lost ``lane_segment`` (it still has areas and segment topology) is refused for
    that key, not for lacking the centerline task's ``lane_centerline``."""
    from olv2bench.io.pickle_io import restricted_load

    sub = restricted_load(CASE / "pred.pkl")
    token = next(iter(sub["results"]))
    frame = {k: v for k, v in sub["results"][token]["predictions"].items() if k != "lane_segment"}
    broken = dict(sub, results={**sub["results"], token: {"predictions": frame}})
    with pytest.raises(InputError, match="lane_segment: missing") as refused:
        olv2bench.frames.dataset.predictions_from_dict(broken)
    assert "lane_centerline" not in str(refused.value)


def test_every_writer_writes_checksummed_version_1_data_pages(files, tmp_path):
    """A version 2 data page keeps its levels' byte lengths in its header, outside every checksum (one flipped bit
    there read as other confidences, pyarrow 27's default): olv2bench writes version 1 pages, whatever pyarrow's
    default, in both tasks' files and the per-frame table."""
    from olv2bench.io.parquet_io import write_predictions

    cl = tmp_path / "cl.parquet"
    write_predictions(_quiet(olv2bench.open_predictions, ROOT / "fixtures" / "demo" / "preds.parquet"), cl)
    for path in (files["pred"], files["gt"], cl):
        raw = path.read_bytes()
        meta = pq.ParquetFile(path).metadata
        for rg in range(meta.num_row_groups):
            for c in range(meta.num_columns):
                at = meta.row_group(rg).column(c).data_page_offset
                # A page header opens with its type (thrift field 1, i32): 0 is DATA_PAGE, 3 DATA_PAGE_V2.
                assert raw[at:at + 2] == b"\x15\x00", (path.name, meta.row_group(rg).column(c).path_in_schema)


def test_version_2_data_pages_of_another_writer_are_read_with_a_warning(files, tmp_path):
    """A file of version 2 data pages (pyarrow 27's default) is read, the same frames, with one warning that damage
    to its page headers cannot be detected."""
    table = pq.read_table(files["pred"])
    path = tmp_path / "v2.parquet"
    pq.write_table(table.replace_schema_metadata(table.schema.metadata), path, compression="zstd",
                   write_page_checksum=True, data_page_version="2.0")
    with pytest.warns(olv2bench.OLV2BenchWarning, match="version 2"):
        got = pls.read_ls_predictions(path)
    want = _quiet(pls.read_ls_predictions, files["pred"])
    assert _fingerprint(got.frames) == _fingerprint(want.frames)

"""Parquet and JSON-tree adapters: every combination scores alike; bad files fail cleanly."""

import json
import os
import warnings

import numpy as np
import pytest

pytest.importorskip("pyarrow")

from conftest import METRICS, case_paths, scored_both
from helpers import run_cli

import olv2bench
from olv2bench.io import open_ground_truth, open_predictions
from olv2bench.io.json_tree import write_json_tree
from olv2bench.io.parquet_io import PredictionWriter, read_predictions, write_ground_truth, write_predictions
from olv2bench.testing import synthetic

CASES = ["public-ties", "public-f16-bigbox", "public-varpts", "public-sparse", "public-edge", "public-float16"]


_cli = run_cli  # in-process; the subprocess smoke tests use run_cli_process


def _scores(gt, pred):
    """The five numbers of both protocols; ``gt`` and ``pred`` are paths, or what was read from them."""
    if not isinstance(gt, olv2bench.GroundTruth):
        gt = open_ground_truth(gt)
    if not isinstance(pred, olv2bench.Predictions):
        pred = open_predictions(pred)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = olv2bench.evaluate_protocols(gt, pred, ("v1.0", "v1.1"))
    return {p: {k: r[k] for k in METRICS} for p, r in res.items()}


def _baseline(pred_pkl, gt_pkl):
    """:func:`_scores` of the shipped pickles, from the session's one scoring of them."""
    return {p: {k: r[k] for k in METRICS} for p, r in scored_both(pred_pkl, gt_pkl).items()}


@pytest.mark.parametrize("case", CASES)
def test_six_combinations_score_alike(case, tmp_path):
    pred_pkl, gt_pkl = case_paths(case)
    assert _cli("convert", pred_pkl, str(tmp_path / "p.parquet")).returncode == 0
    assert _cli("convert", gt_pkl, str(tmp_path / "g.parquet")).returncode == 0
    # Each file is read once; every combination but the baseline's is scored from what was read.
    gts = {gt_pkl: open_ground_truth(gt_pkl)}
    write_json_tree(gts[gt_pkl], tmp_path / "tree")
    gts.update((path, open_ground_truth(path)) for path in (str(tmp_path / "g.parquet"), str(tmp_path / "tree")))
    preds = {path: open_predictions(path) for path in (pred_pkl, str(tmp_path / "p.parquet"))}
    base = _baseline(pred_pkl, gt_pkl)
    for gt in gts:
        for pred in preds:
            if (gt, pred) == (gt_pkl, pred_pkl):
                continue  # the baseline itself
            got = _scores(gts[gt], preds[pred])
            for proto in base:
                for k in METRICS:
                    assert abs(got[proto][k] - base[proto][k]) <= 1e-9, (gt, pred, proto, k)


def test_json_tree_levels_and_point_interval(tmp_path):
    pred_pkl, gt_pkl = case_paths("public-mixed-a")
    gt = olv2bench.open_ground_truth(gt_pkl)
    write_json_tree(gt, tmp_path)
    root_gt = open_ground_truth(str(tmp_path))
    split_gt = open_ground_truth(str(tmp_path / "val"))
    seg = sorted(os.listdir(tmp_path / "val"))[0]
    seg_gt = open_ground_truth(str(tmp_path / "val" / seg))
    assert list(root_gt.frames) == list(split_gt.frames) == list(gt.frames)
    assert all(t[1] == seg for t in seg_gt.frames)
    one = next(iter(root_gt.frames.values()))
    assert all(len(p) == 11 for p in one.lane_points)
    dense = open_ground_truth(str(tmp_path), point_interval=1)
    assert all(len(p) == 201 for p in next(iter(dense.frames.values())).lane_points)
    # Map Element Bucket files are skipped.
    (tmp_path / "val" / seg / "info" / "123-ls.json").write_text("{}")
    assert len(open_ground_truth(str(tmp_path))) == len(gt)


def test_json_tree_errors(tmp_path):
    pred_pkl, gt_pkl = case_paths("public-edge")
    write_json_tree(olv2bench.open_ground_truth(gt_pkl), tmp_path)
    info = tmp_path / "val" / sorted(os.listdir(tmp_path / "val"))[0] / "info"
    victim = sorted(info.iterdir())[0]
    text = victim.read_text()
    victim.write_text(text[: len(text) // 2])
    res = _cli("score", pred_pkl, str(tmp_path))
    assert res.returncode == 2 and "not valid JSON" in res.stderr and victim.name in res.stderr
    data = json.loads(text)
    del data["annotation"]
    victim.write_text(json.dumps(data))
    res = _cli("score", pred_pkl, str(tmp_path))
    assert res.returncode == 2 and "no 'annotation'" in res.stderr and victim.name in res.stderr
    (tmp_path / "test").mkdir()
    (tmp_path / "test" / "x" / "info").mkdir(parents=True)
    res = _cli("score", pred_pkl, str(tmp_path))
    assert res.returncode == 2 and "several splits" in res.stderr
    assert "Traceback" not in res.stderr


@pytest.fixture
def parquet_pred(tmp_path):
    pred_pkl, gt_pkl = case_paths("public-mixed-a")
    path = tmp_path / "p.parquet"
    write_predictions(olv2bench.open_predictions(pred_pkl), path)
    return path, gt_pkl


def _rewrite(path, transform):
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    out = path.with_name("bad.parquet")
    pq.write_table(transform(table), out, data_page_version="1.0")
    return out


@pytest.mark.parametrize("damage,needle", [
    ("truncate", "Parquet"),
    ("garbage", "Parquet"),
    ("drop_column", "missing column 'lane_confidence'"),
    ("wrong_type", "column 'lane_confidence' has type"),
    ("version", "format version 99 is not supported"),
    ("nan", "finite"),
])
def test_broken_parquet(parquet_pred, damage, needle):
    import pyarrow as pa

    path, gt = parquet_pred
    if damage == "truncate":
        data = path.read_bytes()
        bad = path.with_name("bad.parquet")
        bad.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        bad = path.with_name("bad.parquet")
        bad.write_bytes(b"PAR1 nonsense")
    elif damage == "drop_column":
        bad = _rewrite(path, lambda t: t.drop(["lane_confidence"]))
    elif damage == "wrong_type":
        bad = _rewrite(path, lambda t: t.set_column(
            t.schema.get_field_index("lane_confidence"), "lane_confidence",
            pa.array([[str(x) for x in row] for row in t.column("lane_confidence").to_pylist()])))
    elif damage == "version":
        bad = _rewrite(path, lambda t: t.replace_schema_metadata(
            {**t.schema.metadata, b"olv2bench.format_version": b"99"}))
    else:
        def add_nan(t):
            rows = t.column("lane_confidence").to_pylist()
            rows[1][0] = float("nan")
            return t.set_column(t.schema.get_field_index("lane_confidence"), "lane_confidence",
                                pa.array(rows, type=t.schema.field("lane_confidence").type))
        bad = _rewrite(path, add_nan)
    res = _cli("score", str(bad), gt)
    assert res.returncode == 2, res.stderr
    assert needle in res.stderr and str(bad) in res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.splitlines()) <= 3


def test_parquet_readable_with_pandas(parquet_pred):
    import pandas as pd

    path, _ = parquet_pred
    df = pd.read_parquet(path)
    assert {"split", "segment_id", "timestamp", "lane_points", "lane_confidence", "lclc_from"} <= set(df.columns)


def test_prediction_writer_streams_and_is_atomic(tmp_path):
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=7, lanes=5, elements=2), synthetic.PredSpec(seed=2))
    out = tmp_path / "stream.parquet"
    with PredictionWriter(out, metadata={"method": "m"}, row_group_frames=3) as w:
        for token, entry in pred["results"].items():
            w.add(token, entry["predictions"])
            assert not out.exists()  # only moved into place on close
    import pyarrow.parquet as pq

    assert pq.ParquetFile(out).num_row_groups == 3
    back = read_predictions(out)
    assert back.metadata == {"method": "m"}
    a = olv2bench.evaluate(gt, pred, "v1.0")
    b = olv2bench.evaluate(gt, back, "v1.0")
    assert all(a[k] == b[k] for k in METRICS)

    crashed = tmp_path / "crash.parquet"
    with pytest.raises(RuntimeError):
        with PredictionWriter(crashed, row_group_frames=2) as w:
            for token, entry in pred["results"].items():
                w.add(token, entry["predictions"])
            raise RuntimeError("job died")
    assert not crashed.exists()
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".part")]


def test_writer_keeps_float16_and_float64_exact(tmp_path):
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=3, lanes=6, elements=3),
                                   synthetic.PredSpec(dtype="float16", confidence_decimals=1))
    path = tmp_path / "f16.parquet"
    write_predictions(pred, path)
    import pyarrow.parquet as pq

    schema = pq.read_schema(path)
    assert str(schema.field("lane_points").type) == "list<element: list<element: halffloat>>"
    back = read_predictions(path)
    token = next(iter(pred["results"]))
    a = pred["results"][token]["predictions"]["traffic_element"]
    b = back.frames[token]
    for j, te in enumerate(a):
        assert np.array_equal(te["points"].astype(np.float64), b.elements.boxes[j]) and b.elements.box_rank[j] == 0


def test_parquet_gt_and_wrong_kind(tmp_path):
    pred_pkl, gt_pkl = case_paths("public-edge")
    g = tmp_path / "g.parquet"
    write_ground_truth(olv2bench.open_ground_truth(gt_pkl), g)
    res = _cli("score", str(g), gt_pkl)
    assert res.returncode == 2 and "expected predictions" in res.stderr


def test_convert_back_to_pickles(tmp_path):
    pred_pkl, gt_pkl = case_paths("public-ties")
    for src, mid, back in ((pred_pkl, "p.parquet", "p.pkl"), (gt_pkl, "g.parquet", "g.pkl")):
        assert _cli("convert", src, str(tmp_path / mid)).returncode == 0
        assert _cli("convert", str(tmp_path / mid), str(tmp_path / back)).returncode == 0
    base = _baseline(pred_pkl, gt_pkl)
    assert _scores(str(tmp_path / "g.pkl"), str(tmp_path / "p.pkl")) == base


def test_evaluate_reads_paths_as_score_does(tmp_path):
    pred_pkl, gt_pkl = case_paths("public-mixed-a")
    write_json_tree(olv2bench.open_ground_truth(gt_pkl), tmp_path / "tree")
    write_predictions(olv2bench.open_predictions(pred_pkl), tmp_path / "p.parquet")
    a = olv2bench.evaluate(gt_pkl, pred_pkl, "v1.0")
    b = olv2bench.evaluate(str(tmp_path / "tree"), str(tmp_path / "p.parquet"), "v1.0")
    assert all(a[m] == b[m] for m in METRICS)

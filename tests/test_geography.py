"""Geographic evaluation: frame lists across splits (``--frames``) and results per group / city (``--groups``)."""

import importlib.util
import json
import pickle
import warnings

import numpy as np
import pytest
from conftest import ROOT
from helpers import run_cli

import olv2bench
from olv2bench.frames.dataset import ground_truth_from_dict
from olv2bench.io import open_ground_truth
from olv2bench.io.groups import read_frame_list, read_group_map
from olv2bench.io.json_tree import write_json_tree

CASES = ROOT / "fixtures" / "conformance"
LS_CASES = ROOT / "fixtures" / "lanesegment"
NUMBERS = ("DET_l", "DET_t", "TOP_ll", "TOP_lt", "OLS")
LS_NUMBERS = ("DET_l", "DET_a", "DET_t", "TOP_ll", "TOP_lt", "OLUS")

# Real Argoverse 2 log ids and their cities, as SMERF's data/ArgoverseV2/val_city.pkl gives them.
AV2_CITY = {
    "02678d04-cc9f-3148-9f95-1ba66347dff9": "PIT",
    "02a00399-3857-444e-8db3-a8f58489c394": "MIA",
    "04994d08-156c-3018-9717-ba0e29be8153": "PIT",
    "0b5142c1-420b-3fea-9e98-b87327ae22c6": "WDC",
    "0bae3b5e-417d-3b03-abaa-806b433233b8": "DTW",
    "92b900b1-ac4a-3d41-b118-e42c66382c91": "ATX",
}
#: A log of the released dataset that the city file below leaves out.
UNMAPPED_LOG = "25e5c600-36fe-3245-9cc0-40ef91620c22"


def _load(path):
    with open(path, "rb") as fh:
        return pickle.load(fh)


def _quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)
        return fn(*args, **kwargs)


def _collection(cases, logs, root=CASES, split_of=lambda i: "val"):
    """GT and submission dicts of several fixture cases, one segment each, frame ``i`` of case ``c`` in split
    ``split_of(c)``, each case's frames naming the log ``logs[c]`` in ``meta_data``."""
    gt, results = {}, {}
    for c, case in enumerate(cases):
        g, p = _load(root / case / "gt.pkl"), _load(root / case / "pred.pkl")
        for token, entry in g.items():
            new = (split_of(c), token[1], token[2])
            gt[new] = dict(entry, meta_data={"source": "argoverse2", "source_id": logs[c]})
            results[new] = p["results"][token]
    return gt, {"method": "test", "results": results}


def _numbers(result, names=NUMBERS):
    out = {m: result[m] for m in names}
    if result.f_score is not None:
        out["F_score"] = result.f_score
    return out


# ----------------------------------------------------------------------------------------------- frame lists


@pytest.fixture(scope="module")
def two_split_tree(tmp_path_factory):
    """A JSON tree with a train and a val folder (two cases, one segment each), and its GT / submission dicts."""
    gt, pred = _collection(["public-mixed-a", "public-mixed-c"], ["a", "b"],
                           split_of=lambda c: ("train", "val")[c])
    root = tmp_path_factory.mktemp("tree")
    write_json_tree(ground_truth_from_dict(gt), root)
    return root, gt, pred


def test_frame_list_across_two_splits_equals_a_collection_of_those_frames(two_split_tree, tmp_path):
    root, gt, pred = two_split_tree
    tokens = list(gt)
    chosen = tokens[1:12:2] + tokens[13:25:3]  # frames of both folders, in this order
    assert {t[0] for t in chosen} == {"train", "val"}
    listed = tmp_path / "disjoint.txt"
    listed.write_text("".join(" ".join(t) + "\n" for t in chosen))
    collection = tmp_path / "collection.pkl"
    with open(collection, "wb") as fh:  # what SMERF's process_disjoint_split.py writes: the frames in list order
        pickle.dump({t: gt[t] for t in chosen}, fh)
    sub = tmp_path / "pred.pkl"
    with open(sub, "wb") as fh:
        pickle.dump(pred, fh)
    # SMERF keeps every 20th point whatever the split: --point-interval applies to both folders.
    out = run_cli("score", sub, root, "--frames", listed, "--point-interval", "20", "--gt-frames-only",
                  "--protocol", "both", "--json", check=True)
    ref = run_cli("score", sub, collection, "--gt-frames-only", "--protocol", "both", "--json", check=True)
    got, want = json.loads(out.stdout), json.loads(ref.stdout)
    for proto in ("v1.0", "v1.1"):
        for m in NUMBERS + ("F_score",):
            assert got[proto][m] == want[proto][m], (proto, m)
        assert got[proto]["ground_truth"]["frames"] == len(chosen)
        assert got[proto]["ground_truth"]["splits"] == ["train", "val"]
        assert got[proto]["ground_truth"]["tokens_sha256"] == want[proto]["ground_truth"]["tokens_sha256"]
        assert len(got[proto]["ground_truth"]["frames_sha256"]) == 64
        assert "frames_sha256" not in want[proto]["ground_truth"]
    # The API takes the list as Python values too, and the pickle GT with a list gives the same numbers.
    gt_tree = open_ground_truth(root, point_interval=20, frames=chosen)
    assert list(gt_tree.frames) == chosen
    # With a list, every split defaults to the evaluation splits' interval (train frames too, as SMERF keeps).
    defaulted = open_ground_truth(root, frames=chosen)
    assert defaulted.point_interval == 20
    assert all(np.array_equal(defaulted.frames[t].lanes.xyz, gt_tree.frames[t].lanes.xyz) for t in chosen)
    assert gt_tree.meta[chosen[0]].source_id == "a"
    res = _quiet(olv2bench.evaluate, str(collection), pred, frames=[list(t) for t in chosen], gt_frames_only=True)
    assert _numbers(res) == {m: want["v1.1"][m] for m in NUMBERS + ("F_score",)}


def test_frame_list_layouts_agree(tmp_path):
    tokens = [("train", "00000", "315967376899927209"), ("val", "10000", "315971234567890123"),
              ("train", "00000", "315967377349927211")]
    text = tmp_path / "list.txt"
    text.write_bytes(("\ufeff" + "".join(" ".join(t) + "\r\n" for t in tokens) + "\n\n").encode())
    triples = tmp_path / "list.json"
    triples.write_text(json.dumps([list(t) for t in tokens]))
    data_dict = tmp_path / "data_dict.json"  # the kit's layout: timestamps as frame file names
    data_dict.write_text(json.dumps({"train": {"00000": [tokens[0][2] + ".json", tokens[2][2] + ".json"]},
                                     "val": {"10000": [tokens[1][2]]}}))
    for path in (text, triples):
        assert read_frame_list(path).tokens == tuple(tokens)
    assert read_frame_list(data_dict).tokens == (tokens[0], tokens[2], tokens[1])  # the dict's order
    assert read_frame_list(text).sha256 != read_frame_list(triples).sha256


def test_listed_frames_missing_from_the_ground_truth_are_an_error(two_split_tree, tmp_path):
    root, gt, _ = two_split_tree
    listed = tmp_path / "list.txt"
    absent = [("val", "nosuchsegment", "1"), ("test", "x", "2"), ("train", "y", "3"), ("val", "z", "4")]
    listed.write_text("".join(" ".join(t) + "\n" for t in [next(iter(gt))] + absent))
    with pytest.raises(olv2bench.InputError, match=r"4 of 5 listed frame\(s\) are not in the ground truth.*"
                                                    r"val/nosuchsegment/1, test/x/2, train/y/3$"):
        open_ground_truth(root, frames=listed)
    pkl = tmp_path / "gt.pkl"
    with open(pkl, "wb") as fh:
        pickle.dump(gt, fh)
    with open(tmp_path / "pred.pkl", "wb") as fh:
        pickle.dump({"results": {}}, fh)
    run = run_cli("score", tmp_path / "pred.pkl", pkl, "--frames", listed)
    assert run.returncode == 2 and run.stderr.count("\n") == 1 and "list.txt" in run.stderr


def test_predictions_outside_the_list_follow_gt_frames_only(two_split_tree):
    root, gt, pred = two_split_tree
    chosen = list(gt)[:3]
    with pytest.raises(olv2bench.InputError, match="not among the 3 frame.s. of the frame list the ground truth"):
        olv2bench.evaluate(gt, pred, frames=chosen)
    res = _quiet(olv2bench.evaluate, gt, pred, frames=chosen, gt_frames_only=True)
    assert res.counts["frames"] == 3


# ----------------------------------------------------------------------------------------------- groups


@pytest.fixture(scope="module")
def cities(tmp_path_factory):
    """GT / submission of four segments from real Argoverse 2 logs, and a city file of SMERF's layout."""
    logs = ["02678d04-cc9f-3148-9f95-1ba66347dff9", "02a00399-3857-444e-8db3-a8f58489c394",
            "04994d08-156c-3018-9717-ba0e29be8153", UNMAPPED_LOG]
    gt, pred = _collection(["public-mixed-a", "public-mixed-c", "public-varpts", "public-edge"], logs)
    folder = tmp_path_factory.mktemp("cities")
    city = folder / "val_city.pkl"
    with open(city, "wb") as fh:
        pickle.dump(AV2_CITY, fh)  # as SMERF ships it: a dict from log id to city code
    return gt, pred, city, logs


def test_per_city_numbers_equal_each_city_scored_alone(cities):
    gt, pred, city, logs = cities
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", olv2bench.OLV2BenchWarning)
        res = olv2bench.evaluate_protocols(gt, pred, ("v1.0", "v1.1"), groups=str(city))
    unlabelled = [str(w.message) for w in caught if "no group" in str(w.message)]
    assert len(unlabelled) == 1 and "9 of 54 frame(s)" in unlabelled[0]
    members = {
        "PIT": [t for t, e in gt.items() if AV2_CITY.get(e["meta_data"]["source_id"]) == "PIT"],
        "MIA": [t for t, e in gt.items() if AV2_CITY.get(e["meta_data"]["source_id"]) == "MIA"],
        "(no group)": [t for t, e in gt.items() if e["meta_data"]["source_id"] == UNMAPPED_LOG],
    }
    for proto, r in res.items():
        assert list(r.breakdowns) == ["PIT", "MIA", "(no group)"]
        assert set(r.breakdown_kinds.values()) == {"group"}
        for name, tokens in members.items():
            alone = _quiet(olv2bench.evaluate, {t: gt[t] for t in tokens},
                           dict(pred, results={t: pred["results"][t] for t in tokens}), protocol=proto)
            part = r.breakdowns[name]
            assert _numbers(part) == _numbers(alone), (proto, name)
        parts = r.to_dict()["breakdowns"]
        assert (parts["PIT"]["frames"], parts["PIT"]["segments"]) == (12 + 15, 2)
        assert (parts["MIA"]["frames"], parts["MIA"]["segments"]) == (18, 1)
        assert len(r.ground_truth.groups_sha256) == 64


def test_group_maps_by_segment_id_json_and_csv(cities, tmp_path):
    gt, pred, city, _ = cities
    by_log = read_group_map(city)
    segments = sorted({t[1] for t in gt})
    as_json = tmp_path / "groups.json"
    as_json.write_text(json.dumps({segments[0]: "A", segments[1]: "B"}))
    as_csv = tmp_path / "groups.csv"
    as_csv.write_text("segment_id,city\n" + f"{segments[0]},A\n{segments[1]}, B\n")
    assert read_group_map(as_json).labels == read_group_map(as_csv).labels == {segments[0]: "A", segments[1]: "B"}
    assert by_log.labels == AV2_CITY
    res = _quiet(olv2bench.evaluate, gt, pred, groups=str(as_csv))
    assert list(res.breakdowns) == ["A", "B", "(no group)"]


def _pickled(folder, gt, pred):
    """``gt.pkl`` and ``pred.pkl`` written into ``folder``, their paths."""
    paths = folder / "gt.pkl", folder / "pred.pkl"
    for path, data in zip(paths, (gt, pred)):
        with open(path, "wb") as fh:
            pickle.dump(data, fh)
    return paths


def test_cli_group_breakdown_and_check(cities, tmp_path):
    gt, pred, city, _ = cities
    gt_path, pred_path = _pickled(tmp_path, gt, pred)
    table = run_cli("score", pred_path, gt_path, "--breakdown", "group", "--groups", city, "--no-f-score", check=True)
    assert "PIT 27 frame(s) of 2 segment(s)" in table.stdout and "9 of 54 frame(s) have no group" in table.stderr
    with_groups = tmp_path / "groups.json"
    with_groups.write_text(run_cli("score", pred_path, gt_path, "--breakdown", "group", "--groups", city,
                                   "--json", "--no-f-score", check=True).stdout)
    plain = tmp_path / "plain.json"
    plain.write_text(run_cli("score", pred_path, gt_path, "--json", "--no-f-score", check=True).stdout)
    same = run_cli("check", with_groups, "--baseline", with_groups)
    assert same.returncode == 0, same.stderr
    other = run_cli("check", with_groups, "--baseline", plain)
    assert other.returncode == 2 and "group map" in other.stderr
    assert run_cli("score", pred_path, gt_path, "--groups", city).returncode == 2
    missing = run_cli("score", pred_path, gt_path, "--breakdown", "group")
    assert missing.returncode == 2 and "--groups FILE" in missing.stderr


def test_frame_list_digest_makes_another_experiment(two_split_tree, tmp_path):
    root, gt, pred = two_split_tree
    gt_path, pred_path = _pickled(tmp_path, gt, pred)
    everything = tmp_path / "all.txt"
    everything.write_text("".join(" ".join(t) + "\n" for t in gt))
    listed = tmp_path / "listed.json"
    listed.write_text(run_cli("score", pred_path, gt_path, "--frames", everything, "--json", "--no-f-score",
                              check=True).stdout)
    plain = tmp_path / "plain.json"
    plain.write_text(run_cli("score", pred_path, gt_path, "--json", "--no-f-score", check=True).stdout)
    run = run_cli("check", listed, "--baseline", plain)
    assert run.returncode == 2 and "frame list" in run.stderr


def test_lanesegment_groups_equal_each_group_alone():
    cases = ["public-ls-mixed-a", "public-ls-mixed-b", "public-ls-ties"]
    logs = ["0bae3b5e-417d-3b03-abaa-806b433233b8", "92b900b1-ac4a-3d41-b118-e42c66382c91",
            "0bae3b5e-417d-3b03-abaa-806b433233b8"]
    gt, pred = _collection(cases, logs, root=LS_CASES)
    res = _quiet(olv2bench.evaluate_protocols, gt, pred, ("v1.0", "v1.1"), groups=AV2_CITY)
    for proto, r in res.items():
        assert list(r.breakdowns) == ["DTW", "ATX"]
        for name in ("DTW", "ATX"):
            tokens = [t for t, e in gt.items() if AV2_CITY[e["meta_data"]["source_id"]] == name]
            alone = _quiet(olv2bench.evaluate, {t: gt[t] for t in tokens},
                           dict(pred, results={t: pred["results"][t] for t in tokens}), protocol=proto)
            assert _numbers(r.breakdowns[name], LS_NUMBERS) == _numbers(alone, LS_NUMBERS), (proto, name)


def test_leaderboard_groups_and_frames(cities, tmp_path, monkeypatch):
    from olv2bench.leaderboard import render

    monkeypatch.setattr(render, "render_png", lambda report: None)  # no chart: nothing here looks at it
    gt, pred, city, _ = cities
    board = tmp_path / "board"
    (board / "subs").mkdir(parents=True)
    with open(board / "gt.pkl", "wb") as fh:
        pickle.dump(gt, fh)
    with open(board / "subs" / "a.pkl", "wb") as fh:
        pickle.dump(pred, fh)
    (board / "val_city.pkl").write_bytes(city.read_bytes())
    chosen = [t for i, t in enumerate(gt) if i % 3]  # two frames in three, of every segment
    (board / "frames.txt").write_text("".join(" ".join(t) + "\n" for t in chosen))
    manifest = {"title": "cities", "ground_truth": "gt.pkl", "frames": "frames.txt", "groups": "val_city.pkl",
                "breakdowns": False, "bootstrap": {"resamples": 50, "seed": 0},
                "entries": [{"name": "a", "predictions": "subs/a.pkl"}]}
    (board / "manifest.json").write_text(json.dumps(manifest))
    run = run_cli("leaderboard", board, check=True)
    assert "have no group" in run.stderr
    report = json.loads((board / "leaderboard.json").read_text())
    assert report["ground_truth"]["frames"] == len(chosen)
    parts = {p["label"]: p for p in report["groups"]["parts"]}
    assert list(parts) == ["PIT", "MIA", "(no group)"]
    for label, part in parts.items():
        tokens = [t for t in chosen if AV2_CITY.get(gt[t]["meta_data"]["source_id"], "(no group)") == label]
        assert part["frames"] == len(tokens) and part["segments"] == len({t[:2] for t in tokens})
        for proto in ("v1.0", "v1.1"):
            alone = _quiet(olv2bench.evaluate, {t: gt[t] for t in tokens},
                           dict(pred, results={t: pred["results"][t] for t in tokens}), protocol=proto)
            block = part["entries"]["a"][proto]
            assert block["metrics"] == {m: alone[m] for m in NUMBERS}
            lo, hi = block["ci_segments"]["OLS"]
            assert lo <= hi
    assert "### Group PIT, protocol v1.1" in (board / "LEADERBOARD.md").read_text()
    # The group map joins the cache key: another map rescores.
    (board / "val_city.pkl").write_bytes(pickle.dumps(dict(AV2_CITY, extra="PIT")))
    again = run_cli("leaderboard", board, check=True)
    assert "1 scored now" in again.stdout


@pytest.mark.parametrize("root, case, version_key", [(CASES, "public-mixed-a", ("3", "2")),
                                                     (LS_CASES, "public-ls-mixed-a", ("2", "1"))])
def test_parquet_keeps_source_and_log_and_reads_older_formats(tmp_path, root, case, version_key):
    pq = pytest.importorskip("pyarrow.parquet")
    from olv2bench.io import write_ground_truth

    gt, _ = _collection([case], ["0b5142c1-420b-3fea-9e98-b87327ae22c6"], root=root)
    first = next(iter(gt))
    gt[first] = dict(gt[first], meta_data={"source": "argoverse2"})  # a frame without its log
    truth = ground_truth_from_dict(gt)
    write_ground_truth(truth, tmp_path / "gt.parquet")
    back = open_ground_truth(tmp_path / "gt.parquet")
    assert back.meta == truth.meta and back.meta[first].source_id is None
    assert len(back.meta) == len(gt)
    # Groups by log through Parquet, as through the pickle.
    assert group_labels_of(back) == group_labels_of(truth)
    # A file of the previous format version (no source columns) reads as before, without them.
    new, old = version_key
    table = pq.read_table(tmp_path / "gt.parquet")
    meta = dict(table.schema.metadata)
    assert meta[b"olv2bench.format_version"] == new.encode()
    meta[b"olv2bench.format_version"] = old.encode()
    pq.write_table(table.drop(["source", "source_id"]).replace_schema_metadata(meta), tmp_path / "old.parquet", data_page_version="1.0")
    with pytest.warns(olv2bench.OLV2BenchWarning, match="carry no checksum"):  # pyarrow writes no page checksums by default
        older = open_ground_truth(tmp_path / "old.parquet")
    assert older.meta == {} and list(older.frames) == list(back.frames)


def group_labels_of(gt):
    from olv2bench.frames.selection import group_labels, group_map_of

    return group_labels(gt, group_map_of(AV2_CITY))


def test_report_shows_the_groups_and_trend_takes_a_frame_list(cities, tmp_path):
    gt, pred, city, _ = cities
    gt_path, pred_path = _pickled(tmp_path, gt, pred)
    run_cli("report", pred_path, gt_path, "--out", tmp_path / "page", "--worst", "0", "--groups", city,
            "--no-f-score", check=True)
    page = (tmp_path / "page" / "index.html").read_text()
    assert "<h2>Groups</h2>" in page and "<td>PIT</td><td" in page and "(no group)" in page
    compared = run_cli("report", pred_path, pred_path, gt_path, "--out", tmp_path / "diff", "--groups", city)
    assert compared.returncode == 2 and "give PRED GT" in compared.stderr
    pytest.importorskip("matplotlib")
    listed = tmp_path / "frames.json"
    listed.write_text(json.dumps([list(t) for t in list(gt)[:10]]))
    out = run_cli("trend", pred_path, gt_path, "--frames", listed, "--out", tmp_path / "trend.png", "--json",
                  "--gt-frames-only", check=True)
    scored = json.loads(out.stdout)[str(pred_path)]["v1.1"]
    assert scored["ground_truth"]["frames"] == 10 and "frames_sha256" in scored["ground_truth"]
    assert "left out 44 of 54 predicted frame(s)" in out.stderr


def test_every_command_treats_predictions_outside_the_list_as_score_does(cities, tmp_path):
    # plot, report and trend used to drop them before --gt-frames-only applied; now, as for score, they are an
    # error without it (exit 2, one line naming it) and scored on the listed frames with it.
    gt, pred, _, _ = cities
    gt_path, pred_path = _pickled(tmp_path, gt, pred)
    listed = tmp_path / "frames.json"
    listed.write_text(json.dumps([list(t) for t in list(gt)[:4]]))
    first = "/".join(next(iter(gt)))
    commands = {"score": ("score", "--no-f-score"), "report": ("report", "--out", tmp_path / "page", "--worst", "0"),
                "trend": ("trend", "--out", tmp_path / "trend.png"),
                "plot": ("plot", "--out", tmp_path / "pics", "--frame", first)}
    if importlib.util.find_spec("matplotlib") is None:  # trend and plot need it first
        del commands["trend"], commands["plot"]
    for name, (command, *options) in commands.items():
        run = run_cli(command, pred_path, gt_path, "--frames", listed, *options)
        assert run.returncode == 2 and run.stderr.count("\n") == 1, (name, run.stderr)
        assert "50 predicted frame(s) are not among the 4 frame(s) of the frame list" in run.stderr, (name, run.stderr)
        assert "--gt-frames-only" in run.stderr
    ok = run_cli("report", pred_path, gt_path, "--frames", listed, "--out", tmp_path / "page", "--worst", "0",
                 "--no-f-score", "--gt-frames-only", check=True)
    assert ("left out 50 of 54 predicted frame(s) that are not among the listed frames; scored the 4 listed "
            "frame(s) only") in ok.stderr

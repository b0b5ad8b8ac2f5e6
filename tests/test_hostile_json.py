"""Hostile and mistaken JSON trees: one test per class, then a confined fuzz suite."""

import json
import os
import pickle
import random
import shutil
import warnings

import numpy as np
import pytest
from conftest import METRICS, examples
from hostile import assert_refused, reference_numbers, run_confined
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import olv2bench
from olv2bench.errors import InputError
from olv2bench.io.json_tree import load_json_tree, write_json_tree
from olv2bench.io.limits import JSON_MAX_FILE_BYTES, MAX_NESTING
from olv2bench.testing import synthetic


@pytest.fixture(scope="module")
def case():
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=2, lanes=3, elements=2),
                                   synthetic.PredSpec(seed=5, lanes=3, elements=2))
    return gt, pred


@pytest.fixture
def tree(tmp_path, case):
    gt, _ = case
    root = tmp_path / "tree"
    write_json_tree(olv2bench.frames.ground_truth_from_dict(gt), root)
    return root


def _files(root):
    out = []
    for dirpath, _, names in sorted(os.walk(root)):
        out += [os.path.join(dirpath, n) for n in sorted(names) if n.endswith(".json")]
    return out


def _edit(path, change):
    with open(path) as fh:
        data = json.load(fh)
    change(data)
    with open(path, "w") as fh:
        json.dump(data, fh)


def _refused(root, *needles):
    with pytest.raises(InputError) as info:
        load_json_tree(str(root))
    msg = str(info.value)
    assert "\n" not in msg and len(msg) < 400, msg
    for n in needles:
        assert n in msg, msg
    return msg


def test_tree_reads_back(tree, case):
    gt, _ = case
    got = load_json_tree(str(tree), point_interval=20)
    assert len(got) == len(gt)


# --- files that are not regular files -------------------------------------------------------

def test_fifo_and_devices_are_refused_without_hanging(tree, tmp_path, case):
    _, pred = case
    pred_path = tmp_path / "pred.pkl"
    pred_path.write_bytes(pickle.dumps(pred))
    trees = []
    for kind in ("fifo", "zero", "folder"):
        t = tmp_path / kind
        shutil.copytree(tree, t)
        victim = _files(t)[0]
        os.remove(victim)
        if kind == "fifo":
            os.mkfifo(victim)
        elif kind == "zero":
            os.symlink("/dev/zero", victim)
        else:
            os.mkdir(victim)
        trees.append(t)
    results = run_confined([["score", str(pred_path), str(t)] for t in trees], seconds=20)
    for res in results:
        assert_refused(res)
        assert res["seconds"] < 10
    assert "not a regular file" in results[0]["stderr"] and "not a regular file" in results[1]["stderr"]


def test_symlinked_frame_files_are_followed(tree, tmp_path):
    want = load_json_tree(str(tree), point_interval=20)
    store = tmp_path / "annex"
    store.mkdir()
    for i, f in enumerate(_files(tree)):
        target = store / f"obj{i}"
        shutil.move(f, target)
        os.symlink(target, f)
    got = load_json_tree(str(tree), point_interval=20)
    assert list(got.frames) == list(want.frames)
    for t in want.frames:
        assert np.array_equal(got.frames[t].lanes.xyz, want.frames[t].lanes.xyz)


def test_file_size_cap(tree):
    victim = _files(tree)[0]
    with open(victim, "r+b") as fh:
        fh.truncate(JSON_MAX_FILE_BYTES + 1)  # sparse: nothing is written
    _refused(tree, "at most 16 MiB")


# --- text that is not what JSON allows -----------------------------------------------------------

@pytest.mark.parametrize("text,needle", [
    (b"\xff\xfe{}", "not UTF-8"),
    (b'{"annotation": {"lane_centerline": [], "x": "\xe9"}}', "not UTF-8"),
    (b'{"annotation": NaN}', "not a JSON number"),
    (b'{"annotation": {"a": Infinity}}', "not a JSON number"),
    (b'{"annotation": {"a": -Infinity}}', "not a JSON number"),
    (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
    (b'{"annotation": {"lane_centerline": [{"id": ' + b"[" * 40 + b"]" * 40 + b"}]}}", f"{MAX_NESTING} deep"),
    (b'{"annotation"', "not valid JSON"),
    (b"", "not valid JSON"),
])
def test_bad_text(tree, text, needle):
    with open(_files(tree)[0], "wb") as fh:
        fh.write(text)
    _refused(tree, needle)


# --- values -------------------------------------------------------------------------------

def _first(data):
    return data["annotation"]


@pytest.mark.parametrize("change,needle", [
    (lambda a: a["lane_centerline"][0]["points"][0].__setitem__(0, 1e400), "finite"),
    (lambda a: a["lane_centerline"][0]["points"][0].__setitem__(0, 1e39), "finite"),  # overflows float32
    (lambda a: a["traffic_element"][0]["points"][0].__setitem__(0, 1e400), "finite"),
    (lambda a: a["traffic_element"][0].__setitem__("attribute", 1e400), "integer attribute code"),
    (lambda a: a["topology_lclc"][0].__setitem__(0, 257), "only 0 and 1"),
    (lambda a: a["topology_lclc"][0].__setitem__(0, -1), "only 0 and 1"),
    (lambda a: a["topology_lclc"][0].__setitem__(0, 1e400), "finite"),
    (lambda a: a["topology_lcte"][0].__setitem__(0, "1"), "expected numbers"),
    (lambda a: a["topology_lcte"][0].__setitem__(0, [1]), "malformed"),
    (lambda a: a["lane_centerline"][0].__setitem__("points", "abc"), "expected numbers"),
    (lambda a: a["lane_centerline"][0].__setitem__("points", [[1, 2]] * 3), "shape (n, 3)"),
    (lambda a: a["lane_centerline"].__setitem__(0, 7), "expected a dict"),
])
def test_bad_values_are_exit_2(tree, change, needle):
    path = _files(tree)[0]
    with open(path) as fh:
        text = fh.read()
    data = json.loads(text)
    change(_first(data))
    with open(path, "w") as fh:
        fh.write(json.dumps(data))  # 1e400 is written as Infinity, so write the number itself
    if "Infinity" in open(path).read():
        with open(path, "w") as fh:
            fh.write(json.dumps(data).replace("Infinity", "1e400"))
    _refused(tree, needle)


@pytest.mark.parametrize("key", ["lane_centerline", "traffic_element", "topology_lclc", "topology_lcte"])
def test_missing_keys_are_the_same_error_as_in_a_pickle(tree, tmp_path, key):
    path = _files(tree)[0]
    _edit(path, lambda d: d["annotation"].pop(key))
    msg_json = _refused(tree, key, "missing")
    with open(path) as fh:
        data = json.load(fh)
    ts = os.path.basename(path)[:-5]
    seg = os.path.basename(os.path.dirname(os.path.dirname(path)))
    token = ("val", seg, ts)
    ann = dict(data["annotation"])
    pkl = tmp_path / "gt.pkl"
    pkl.write_bytes(pickle.dumps({token: {"annotation": ann}}))
    with pytest.raises(InputError) as info:
        olv2bench.open_ground_truth(str(pkl))
    msg_pickle = str(info.value)
    assert msg_json.split(": ", 1)[1] == msg_pickle.split(": ", 1)[1]


# --- values the kit accepts outside the documented ranges --------------------------------------

def test_out_of_range_values_are_scored_and_warned_once(case, tmp_path):
    gt, pred = case
    import copy

    odd = copy.deepcopy(pred)
    frames = list(odd["results"].values())
    frames[0]["predictions"]["lane_centerline"][0]["confidence"] = 1.5
    frames[1]["predictions"]["lane_centerline"][1]["confidence"] = -0.25
    frames[0]["predictions"]["traffic_element"][0]["confidence"] = 2.0
    box = frames[1]["predictions"]["traffic_element"][0]["points"]
    frames[1]["predictions"]["traffic_element"][0]["points"] = box[::-1].copy()
    frames[0]["predictions"]["topology_lclc"] = frames[0]["predictions"]["topology_lclc"] * 0 + 1.7
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        p = olv2bench.frames.predictions_from_dict(odd)
    mine = [w for w in caught if issubclass(w.category, olv2bench.OLV2BenchWarning)]
    assert len(mine) == 1, [str(w.message) for w in mine]
    text = str(mine[0].message)
    for part in ("2 lane confidence", "1 traffic-element confidence", "1 inverted", "9 topology", "2 frame"):
        assert part in text, text
    from olv2bench.io.parquet_io import read_predictions, write_predictions

    path = os.path.join(str(tmp_path), "odd.parquet")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        write_predictions(odd, path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        read_predictions(path)
    assert [str(w.message).split(": ", 1)[1] for w in caught if issubclass(w.category, olv2bench.OLV2BenchWarning)] == [
        text.split(": ", 1)[1]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = olv2bench.evaluate(gt, p)
        again = olv2bench.evaluate(gt, odd)
    assert r.to_dict()["DET_l"] == again.to_dict()["DET_l"]
    for k in METRICS:
        assert np.isfinite(r[k])


def test_valid_input_is_not_warned(case):
    gt, pred = case
    with warnings.catch_warnings():
        warnings.simplefilter("error", olv2bench.OLV2BenchWarning)
        olv2bench.frames.predictions_from_dict(pred)
        olv2bench.frames.ground_truth_from_dict(gt)


# --- the fuzz suite -----------------------------------------------------------------------------

_JSON_MUTATIONS = ("truncate", "flip", "swap_type", "nest", "huge", "drop_key")
_HARMLESS = ("reformat", "extra_meta")


def _nodes(obj, path=()):
    yield path, obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _nodes(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _nodes(v, path + (i,))


def _set(obj, path, value):
    for p in path[:-1]:
        obj = obj[p]
    obj[path[-1]] = value


def _mutate_text(text: str, kind: str, seed: int) -> str:
    rng = random.Random(seed)
    if kind == "truncate":
        return text[: rng.randrange(len(text))]
    if kind == "flip":
        raw = bytearray(text.encode())
        i = rng.randrange(len(raw))
        raw[i] ^= 1 << rng.randrange(8)
        return raw.decode("latin-1") if rng.random() < 0.5 else bytes(raw).decode("utf-8", "surrogateescape")
    data = json.loads(text)
    if kind == "reformat":
        return json.dumps(data, indent=rng.choice([None, 1, 4]), sort_keys=rng.random() < 0.5)
    if kind == "extra_meta":
        data.setdefault("meta_data", {})["note"] = [rng.random() for _ in range(5)]
        return json.dumps(data)
    nodes = [p for p, _ in _nodes(data) if p]
    path = rng.choice(nodes)
    if kind == "drop_key":
        dicts = [p for p, v in _nodes(data) if isinstance(v, dict) and v]
        p = rng.choice(dicts)
        target = data
        for q in p:
            target = target[q]
        target.pop(rng.choice(list(target)))
    elif kind == "swap_type":
        _set(data, path, rng.choice([None, True, "x", 3, 2.5, [], {}, [[1, 2, 3]], {"a": 1}]))
    elif kind == "nest":
        value = data
        for q in path:
            value = value[q]
        for _ in range(rng.choice([1, 3, 40, 500])):
            value = [value]
        _set(data, path, value)
    else:  # huge
        _set(data, path, rng.choice([10**400, "x" * 100_000, 1e308, -1e308, 2**64]))
    out = json.dumps(data)
    return out.replace("Infinity", "1e400")


def _numbers(stdout):
    d = json.loads(stdout)
    return {k: d[k] for k in METRICS}


@settings(max_examples=examples(2), deadline=None, suppress_health_check=list(HealthCheck))
@given(st.lists(st.tuples(st.sampled_from(_JSON_MUTATIONS + _HARMLESS), st.integers(0, 1 << 30)),
                min_size=10, max_size=10))
def test_fuzz_mutated_json_trees(tmp_path_factory, mutations):
    """Ten mutated trees per example, scored in one confined subprocess."""
    tmp = tmp_path_factory.mktemp("jfuzz")
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=2, lanes=3, elements=2),
                                   synthetic.PredSpec(seed=5, lanes=3, elements=2))
    base = tmp / "base"
    write_json_tree(olv2bench.frames.ground_truth_from_dict(gt), base, upsample=1)
    pred_path = tmp / "pred.pkl"
    pred_path.write_bytes(pickle.dumps(pred))
    jobs = [["score", str(pred_path), str(base), "--json", "--point-interval", "1"]]
    trees = []
    for i, (kind, seed) in enumerate(mutations):
        t = tmp / f"t{i}"
        shutil.copytree(base, t)
        files = _files(t)
        victim = files[seed % len(files)]
        with open(victim) as fh:
            text = fh.read()
        with open(victim, "w", encoding="utf-8", errors="surrogateescape") as fh:
            fh.write(_mutate_text(text, kind, seed))
        jobs.append(["score", str(pred_path), str(t), "--json", "--point-interval", "1"])
        trees.append(t)
    results = run_confined(jobs, seconds=30)
    assert results[0]["rc"] == 0, results[0]
    want = _numbers(results[0]["stdout"])
    for (kind, _), tree, res in zip(mutations, trees, results[1:]):
        assert res["rc"] in (0, 2), (kind, res)
        if res["rc"] == 2:
            assert kind not in _HARMLESS, (kind, res)
            assert_refused(res)
            continue
        got = _numbers(res["stdout"])
        ref = reference_numbers(str(pred_path), str(tree), point_interval=1)["v1.1"]
        assert got == pytest.approx(ref, abs=1e-9), (kind, got, ref)
        if kind in _HARMLESS:
            assert got == want, (kind, got, want)
        assert res["rss_growth_kb"] < 400_000


def test_evaluator_warns_once_at_compute(case):
    import copy

    gt, pred = case
    odd = copy.deepcopy(pred)
    tokens = list(gt)
    odd["results"][tokens[0]]["predictions"]["lane_centerline"][0]["confidence"] = 1.5
    odd["results"][tokens[1]]["predictions"]["lane_centerline"][0]["confidence"] = 7.0
    a, b = olv2bench.Evaluator(), olv2bench.Evaluator()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a.update(tokens[0], gt[tokens[0]], odd["results"][tokens[0]])
        b.update(tokens[1], gt[tokens[1]], odd["results"][tokens[1]])
        assert not [w for w in caught if issubclass(w.category, olv2bench.OLV2BenchWarning)]
        merged = pickle.loads(pickle.dumps(a)).merge(pickle.loads(pickle.dumps(b)))
        merged.compute()
    mine = [str(w.message) for w in caught if "outside" in str(w.message)]
    assert len(mine) == 1 and "2 lane confidence(s)" in mine[0] and "2 frame(s)" in mine[0], mine


def test_string_corners_and_ragged_lists_are_refused_quietly(recwarn):
    """A traffic element's corners given as strings are refused (not parsed as numbers), and a ragged list
    is refused without numpy's deprecation warning on numpy < 1.24."""
    from olv2bench.errors import InputError
    from olv2bench.frames.frame import gt_frame
    from olv2bench.io.json_tree import _corners, as_array

    corners = _corners([["1.5", "2"], ["3", "4"]])
    assert isinstance(corners, list)
    ann = {"lane_centerline": [], "traffic_element": [{"id": 1, "attribute": 0, "points": corners}],
           "topology_lclc": np.zeros((0, 0)), "topology_lcte": np.zeros((0, 1))}
    with pytest.raises(InputError, match="traffic_element\\[0\\].points"):
        gt_frame(("val", "s", "1"), ann)
    assert as_array([[1.0, 2.0], [3.0]]).dtype == object
    assert not [w for w in recwarn if "ragged" in str(w.message).lower() or "VisibleDeprecation" in type(w.message).__name__]

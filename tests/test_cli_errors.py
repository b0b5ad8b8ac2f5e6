"""Exit codes mean what the README says: 2 with one short line for every input or environment problem, 3 for bugs.

Also: the library names API parameters and never CLI flags; user data in messages is clipped; `score` on
several prediction files; `--gt-frames-only`; zero frames; `--jobs` bounded.
"""

import ast
import errno
import json
import os
import pathlib
import pickle
import re
import shutil
import subprocess
import sys
import warnings

import pytest

import olv2bench
import olv2bench.evaluator
import olv2bench.io
from olv2bench.cli import main
from olv2bench.errors import MAX_QUOTED_CHARS, InputError, clip, quote
from olv2bench.testing import synthetic

PKG = pathlib.Path(olv2bench.__file__).resolve().parent


def _run(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def _one_line(code, err, *needles, exit_code=2):
    assert code == exit_code, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and len(lines[0]) < 500, lines[0]
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=6, lanes=6, elements=3),
                                   synthetic.PredSpec(seed=5, quality=0.6))
    other = synthetic.make_predictions(gt, synthetic.PredSpec(seed=6, quality=0.8, confidence_decimals=2))
    keep = list(gt)[:4]
    objs = {
        "gt.pkl": gt,
        "a.pkl": pred,
        "b.pkl": other,
        "sub_gt.pkl": {k: gt[k] for k in keep},
        "a_sub.pkl": dict(pred, results={k: pred["results"][k] for k in keep}),
        "empty_gt.pkl": {},
        "empty_pred.pkl": {"method": "x", "results": {}},
    }
    for name, obj in objs.items():
        with open(d / name, "wb") as fh:
            pickle.dump(obj, fh)
    return d


def _p(d, name):
    return str(d / name)


# ------------------------------------------------------------------ the library speaks in its own terms


def _non_docstring_strings(tree):
    docs = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docs.add(id(first.value))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            yield node.lineno, node.value


def test_library_messages_name_no_command_line_flag():
    flag = re.compile(r"(?<![\w-])--[a-z][a-z-]+")
    found = []
    for path in sorted(PKG.rglob("*.py")):
        if "cli" in path.relative_to(PKG).parts:
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for line, text in _non_docstring_strings(tree):
            if flag.search(text):
                found.append(f"{path.relative_to(PKG)}:{line}: {text[:60]!r}")
    assert not found, found


def test_missing_frames_message_library_terms_and_cli_flag(files, capsys):
    d = files
    with pytest.raises(InputError) as info:
        olv2bench.evaluate(_p(d, "gt.pkl"), _p(d, "a_sub.pkl"))
    assert "allow_missing_frames=True" in str(info.value) and "--" not in str(info.value)
    code, _, err = _run(capsys, "score", _p(d, "a_sub.pkl"), _p(d, "gt.pkl"))
    line = _one_line(code, err, "2 of 6 ground-truth frame(s) have no prediction", "--allow-missing-frames")
    assert "allow_missing_frames" not in line


def test_render_writes_the_option_in_the_callers_terms():
    err = InputError("{option} must be a positive integer, got 0", option="point_interval")
    assert err.render(lambda o: "--" + o.replace("_", "-")) == "--point-interval must be a positive integer, got 0"
    assert str(err) == "point_interval must be a positive integer, got 0"


# ------------------------------------------------------------------ user data is clipped, one line


def test_messages_clip_user_data_and_stay_on_one_line():
    long = "x" * 5000
    err = InputError(f"bad value {quote(long)}", source="/data/" + long + "/pred.pkl", token=("val", long, "1"),
                     field=long)
    text = str(err)
    assert len(text) < 5 * MAX_QUOTED_CHARS
    assert text.count("...") == 4 and "pred.pkl" in text  # a path keeps its tail
    evil = InputError("name \x1b[31mred\x1b[0m\nsecond line\r", source="a\nb.pkl\udcff")
    rendered = str(evil)
    assert "\n" not in rendered and "\r" not in rendered and "\x1b" not in rendered
    rendered.encode("utf-8")  # no lone surrogate left
    assert len(clip("y" * 1000)) <= MAX_QUOTED_CHARS

    class Hostile:
        def __repr__(self):
            raise RuntimeError("no")

    assert quote(Hostile()) == "<Hostile>"


def test_cli_clips_long_paths(files, capsys):
    d = files
    path = str(d / ("z" * 200)) + "/" + "q" * 200 + ".pkl"
    code, _, err = _run(capsys, "score", path, _p(d, "gt.pkl"))
    line = _one_line(code, err, "no such file", ".pkl")
    assert len(line) < 3 * MAX_QUOTED_CHARS
    code, _, err = _run(capsys, "score", str(d / "new\nline.pkl"), _p(d, "gt.pkl"))
    _one_line(code, err, "new\\nline.pkl")


# ------------------------------------------------------------------ zero frames, --jobs


def test_zero_frames(files, capsys):
    d = files
    code, _, err = _run(capsys, "score", _p(d, "empty_pred.pkl"), _p(d, "empty_gt.pkl"))
    _one_line(code, err, "empty_gt.pkl", "holds no frame")
    with pytest.raises(ValueError, match="no frame"):
        olv2bench.evaluate(_p(d, "empty_gt.pkl"), _p(d, "empty_pred.pkl"))
    with pytest.raises(ValueError, match="no frame"):
        olv2bench.Evaluator().compute()
    code, _, err = _run(capsys, "score", _p(d, "a.pkl"), _p(d, "empty_gt.pkl"))
    _one_line(code, err, "holds no frame")  # checked before the predictions are paired


@pytest.mark.parametrize("jobs, needle", [("0", "positive"), ("-3", "positive"), ("100000", "per CPU")])
def test_jobs_is_bounded(files, capsys, jobs, needle):
    d = files
    code, _, err = _run(capsys, "score", _p(d, "a.pkl"), _p(d, "gt.pkl"), f"--jobs={jobs}")
    _one_line(code, err, "--jobs", needle)


def test_library_jobs_bound():
    with pytest.raises(ValueError, match="per CPU") as info:
        olv2bench.evaluate({}, {"results": {}}, jobs=10 ** 6)
    assert "--" not in str(info.value)


# ------------------------------------------------------------------ environment problems: exit 2


def test_paths_that_are_not_files(files, tmp_path, capsys):
    d = files
    gt = _p(d, "gt.pkl")
    cases = [
        ((str(tmp_path / "missing.pkl"), gt), "no such file"),
        ((str(tmp_path / "missing.parquet"), gt), "no such file"),
        ((str(tmp_path), gt), "is a folder"),
        ((_p(d, "a.pkl"), str(tmp_path / "nothing.pkl")), "no such file"),
        ((_p(d, "a.pkl"), str(tmp_path / "nowhere")), "no such file or folder"),
    ]
    os.mkdir(tmp_path / "dir.pkl")
    cases.append(((str(tmp_path / "dir.pkl"), gt), "is a folder"))
    cases.append(((_p(d, "a.pkl"), str(tmp_path / "dir.pkl")), "no OpenLane-V2 frames"))  # a folder GT is a JSON tree
    if hasattr(os, "mkfifo"):
        for name in ("fifo.pkl", "fifo.parquet"):
            os.mkfifo(tmp_path / name)
            cases.append(((str(tmp_path / name), gt), "not a regular file"))
        cases.append(((_p(d, "a.pkl"), str(tmp_path / "fifo.pkl")), "not a regular file"))
    for args, needle in cases:
        code, _, err = _run(capsys, "score", *args)
        _one_line(code, err, needle)


@pytest.mark.parametrize("value", [257, 1.5, -1, 10 ** 30])
def test_json_tree_topology_out_of_range(tmp_path, capsys, value):
    root = pathlib.Path(__file__).resolve().parent.parent / "fixtures" / "demo"
    tree = tmp_path / "gt"
    shutil.copytree(root / "gt", tree)
    frame = sorted(tree.rglob("info/*.json"))[0]
    data = json.loads(frame.read_text())
    data["annotation"]["topology_lclc"][0][0] = value  # 257 wrapped to 1 in an int8 under numpy 1.x
    frame.write_text(json.dumps(data))
    code, _, err = _run(capsys, "score", str(root / "preds.parquet"), str(tree))
    _one_line(code, err, frame.name, "topology_lclc", "only 0 and 1")


def test_split_and_point_interval_with_a_gt_file(files, capsys):
    d = files
    code, _, err = _run(capsys, "score", _p(d, "a.pkl"), _p(d, "gt.pkl"), "--split", "test")
    _one_line(code, err, "--split 'test' does not match", "(val)")
    code, _, err = _run(capsys, "score", _p(d, "a.pkl"), _p(d, "gt.pkl"), "--split", "val")
    assert code == 0 and err == ""
    code, _, err = _run(capsys, "score", _p(d, "a.pkl"), _p(d, "gt.pkl"), "--point-interval", "5")
    assert code == 0 and "--point-interval applies to a JSON tree only" in err


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs")
def test_convert_refuses_a_fifo(tmp_path, capsys):
    os.mkfifo(tmp_path / "in.pkl")
    code, _, err = _run(capsys, "convert", str(tmp_path / "in.pkl"), str(tmp_path / "out.parquet"))
    _one_line(code, err, "in.pkl", "not a regular file")


def test_output_folder_missing(files, tmp_path, capsys):
    code, _, err = _run(capsys, "convert", _p(files, "a.pkl"), str(tmp_path / "no" / "such" / "out.parquet"))
    _one_line(code, err, str(tmp_path / "no" / "such"))


@pytest.mark.parametrize("exc, needles, exit_code", [
    (OSError(errno.ENOSPC, "No space left on device", "x.parquet"), ("x.parquet", "No space left"), 2),
    (PermissionError(errno.EACCES, "Permission denied", "secret.pkl"), ("secret.pkl", "Permission denied"), 2),
    (IsADirectoryError(errno.EISDIR, "Is a directory", "d.pkl"), ("d.pkl", "Is a directory"), 2),
    (OSError(errno.EIO, "Input/output error"), ("a.pkl", "Input/output error"), 2),
    (UnicodeDecodeError("utf-8", b"\xff", 0, 1, "invalid start byte"), ("a.pkl", "not valid UTF-8"), 2),
    (RecursionError("maximum recursion depth exceeded"), ("a.pkl", "nested too deeply"), 2),
    (MemoryError(), ("a.pkl", "more memory"), 2),
    (OverflowError("Python integer 257 out of bounds for int8"), ("a.pkl", "out of range"), 2),
    (ValueError("setting an array element with a sequence"), ("a.pkl", "ValueError"), 2),
    (KeyError("lane_centerline"), ("internal error", "KeyError"), 3),
    (ZeroDivisionError("division by zero"), ("internal error", "ZeroDivisionError"), 3),
])
def test_errors_readers_did_not_name_are_still_one_line(files, capsys, monkeypatch, exc, needles, exit_code):
    def broken(*args, **kwargs):
        raise exc

    monkeypatch.setattr(olv2bench.io, "open_predictions", broken)
    code, _, err = _run(capsys, "score", _p(files, "a.pkl"), _p(files, "gt.pkl"))
    _one_line(code, err, *needles, exit_code=exit_code)


@pytest.mark.parametrize("exc, needle", [
    (OSError(errno.ENOSPC, "No space left on device"), "No space left"),
    (UnicodeDecodeError("utf-8", b"\xff", 0, 1, "invalid start byte"), "not valid UTF-8"),
    (RecursionError("maximum recursion depth exceeded"), "nested too deeply"),
    (MemoryError(), "not enough memory"),
])
def test_last_resort_outside_readers(files, capsys, monkeypatch, exc, needle):
    def broken(*args, **kwargs):
        raise exc

    monkeypatch.setattr(olv2bench.evaluator, "evaluate_protocols", broken)
    code, _, err = _run(capsys, "score", _p(files, "a.pkl"), _p(files, "gt.pkl"))
    _one_line(code, err, needle)


# ------------------------------------------------------------------ several prediction files, one GT


def test_several_prediction_files_equal_each_alone(files, capsys, monkeypatch):
    d = files
    a, b, gt = _p(d, "a.pkl"), _p(d, "b.pkl"), _p(d, "gt.pkl")
    for proto in ("v1.1", "both"):
        alone = {}
        for path in (a, b):
            code, out, _ = _run(capsys, "score", path, gt, "--json", "--protocol", proto)
            assert code == 0
            alone[path] = json.loads(out)
        reads = []
        real = olv2bench.io.open_ground_truth

        def counting(*args, _reads=reads, _real=real, **kwargs):
            _reads.append(args)
            return _real(*args, **kwargs)

        monkeypatch.setattr(olv2bench.io, "open_ground_truth", counting)
        code, out, _ = _run(capsys, "score", a, b, gt, "--json", "--protocol", proto)
        monkeypatch.setattr(olv2bench.io, "open_ground_truth", real)
        assert code == 0 and len(reads) == 1  # GT read and validated once
        together = json.loads(out)
        assert list(together) == [a, b]
        assert together == alone
        assert together[a] != together[b]


def test_several_prediction_files_human_and_errors(files, capsys):
    d = files
    a, b, gt = _p(d, "a.pkl"), _p(d, "b.pkl"), _p(d, "gt.pkl")
    code, out, _ = _run(capsys, "score", a, b, gt)
    assert code == 0 and out.count("== ") == 2 and f"== {a}" in out
    code, _, err = _run(capsys, "score", a, a, gt)
    _one_line(code, err, "given twice")
    code, _, err = _run(capsys, "score", gt)
    _one_line(code, err, "PRED")
    code, out, err = _run(capsys, "score", a, _p(d, "missing.pkl"), gt)
    _one_line(code, err, "missing.pkl", "no such file")
    assert out == ""  # checked before anything is scored


# ------------------------------------------------------------------ --gt-frames-only


def test_gt_frames_only(files, capsys):
    d = files
    code, _, err = _run(capsys, "score", _p(d, "a.pkl"), _p(d, "sub_gt.pkl"))
    _one_line(code, err, "2 predicted frame(s) are not in the ground truth", "--gt-frames-only")
    code, out, err = _run(capsys, "score", _p(d, "a.pkl"), _p(d, "sub_gt.pkl"), "--json", "--gt-frames-only")
    assert code == 0
    assert "left out 2 of 6 predicted frame(s)" in err and len(err.strip().splitlines()) == 1
    got = json.loads(out)
    code, out, _ = _run(capsys, "score", _p(d, "a_sub.pkl"), _p(d, "sub_gt.pkl"), "--json")
    want = json.loads(out)
    assert any("left out 2" in w for w in got.pop("warnings")) and want.pop("warnings") == []
    assert got == want
    with pytest.warns(olv2bench.OLV2BenchWarning, match="left out 2"):
        r = olv2bench.evaluate(_p(d, "sub_gt.pkl"), _p(d, "a.pkl"), gt_frames_only=True)
    assert r.counts["frames"] == 4
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing left out, nothing to say
        olv2bench.evaluate(_p(d, "gt.pkl"), _p(d, "a.pkl"), gt_frames_only=True)


# ------------------------------------------------------------------ whole processes


def _cli(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "olv2bench", *args], capture_output=True, text=True, timeout=120,
                          **kwargs)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs")
def test_fifo_as_pred_does_not_hang(files, tmp_path):
    os.mkfifo(tmp_path / "p.pkl")
    res = _cli("score", str(tmp_path / "p.pkl"), _p(files, "gt.pkl"))
    assert res.returncode == 2 and "not a regular file" in res.stderr and len(res.stderr.splitlines()) == 1


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")
def test_full_disk_on_stdout(files):
    with open("/dev/full", "w") as full:
        res = subprocess.run([sys.executable, "-m", "olv2bench", "score", _p(files, "a.pkl"), _p(files, "gt.pkl"),
                              "--json"], stdout=full, stderr=subprocess.PIPE, text=True, timeout=120)
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip() == "olv2bench: error: standard output: cannot be written (No space left on device)"


def test_user_data_inside_a_message_body_is_clipped_too():
    text = str(InputError(f"has no split {'x' * 5000!r} (found: val)"))
    assert len(text) < 2 * MAX_QUOTED_CHARS and text.endswith("(found: val)")
    text = str(InputError("bad " + "/a" * 3000 + " end"))
    assert len(text) < 2 * MAX_QUOTED_CHARS and text.startswith("bad ") and text.endswith(" end")

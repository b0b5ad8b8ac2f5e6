"""The public API: configuration, several protocols from one pass, loaders, results, errors."""

import json
import pickle
import warnings

import pytest
from conftest import METRICS

import olv2bench
import olv2bench.cli
from olv2bench import EvalConfig, Evaluator, InputError
from olv2bench.evaluator import pair_frames
from olv2bench.frames.dataset import ground_truth_from_dict, predictions_from_dict
from olv2bench.testing import synthetic


@pytest.fixture(scope="module")
def scene():
    gt, pred = synthetic.make_case(
        synthetic.SceneSpec(frames=6, segments=2, lanes=6, elements=3),
        synthetic.PredSpec(quality=0.6, confidence_decimals=2, seed=3),
        seed=3,
    )
    return ground_truth_from_dict(gt), predictions_from_dict(pred)


def _numbers(result):
    return [result[m] for m in METRICS]


def test_config_and_shortcuts_agree(scene):
    gt, pred = scene
    by_config = olv2bench.evaluate(gt, pred, "v1.0", config=EvalConfig(tie_order="stable"))
    by_shortcut = olv2bench.evaluate(gt, pred, "v1.0", tie_order="stable")
    assert by_config.config == by_shortcut.config and _numbers(by_config) == _numbers(by_shortcut)
    assert by_config.config == EvalConfig(protocol="v1.0", tie_order="stable")  # the protocol recorded in the config
    # The protocol argument overrides the configuration it is given with.
    over = olv2bench.evaluate(gt, pred, protocol="v1.1", config=EvalConfig(protocol="v1.0"))
    assert over.protocol == "v1.1"
    with pytest.raises(TypeError, match="EvalConfig"):
        olv2bench.evaluate(gt, pred, config={"protocol": "v1.0"})
    with pytest.raises(ValueError, match="protocol must be one of"):
        olv2bench.evaluate(gt, pred, protocol="v2")


def test_evaluator_holds_several_protocols_from_one_pass(scene):
    gt, pred = scene
    both = Evaluator(protocols=("v1.0", "v1.1"))
    one = {p: Evaluator(protocols=p) for p in ("v1.0", "v1.1")}
    for g, p in pair_frames(gt, pred):
        both.update(g.token, g, p)
        for ev in one.values():
            ev.update(g.token, g, p)
    assert both.protocols == (olv2bench.Protocol.V1_0, olv2bench.Protocol.V1_1)
    results = both.compute_all()
    assert list(results) == ["v1.0", "v1.1"]
    for p, ev in one.items():
        assert _numbers(results[p]) == _numbers(ev.compute()) == _numbers(olv2bench.evaluate(gt, pred, p))
    assert both.compute().protocol == "v1.0"  # the first protocol is compute()'s
    with pytest.raises(ValueError, match="different protocols"):
        Evaluator(protocols=("v1.1", "v1.0")).merge(one["v1.1"])
    with pytest.raises(ValueError, match="not among protocols"):
        Evaluator(config=EvalConfig(protocol="v1.0"), protocols=("v1.1",))
    revived = pickle.loads(pickle.dumps(both))
    assert revived.protocols == both.protocols and _numbers(revived.compute_all()["v1.1"]) == _numbers(results["v1.1"])


def test_evaluate_protocols_matches_separate_runs(scene):
    gt, pred = scene
    together = olv2bench.evaluate_protocols(gt, pred, ("v1.1", "v1.0"))
    assert list(together) == ["v1.1", "v1.0"]
    for p, r in together.items():
        assert _numbers(r) == _numbers(olv2bench.evaluate(gt, pred, p))


def test_progress_is_reported_through_a_callback(scene):
    gt, pred = scene
    calls = []
    olv2bench.evaluate(gt, pred, progress=lambda done, total: calls.append((done, total)))
    assert calls and calls[-1] == (len(gt), len(gt)) and all(t == len(gt) for _, t in calls)


def test_result_is_a_table_a_dict_and_json(scene):
    gt, pred = scene
    r = olv2bench.evaluate(gt, pred)
    text = str(r)
    assert text.splitlines()[0].split() == ["protocol", *METRICS, "F_score"]
    assert text.splitlines()[2].split()[0] == "v1.1" and f"{r['OLS']:.4f}" in text
    assert dict(r) == {m: r[m] for m in METRICS}
    assert json.loads(r.to_json())["OLS"] == r.to_dict()["OLS"] == r["OLS"]
    with pytest.raises(KeyError, match="details are attributes: .*result.lane_ap.*result.counts"):
        r["lane_ap"]


def test_loaders_have_one_name_and_old_names_warn(tmp_path, scene):
    gt, pred = scene
    p_pkl, g_pkl = tmp_path / "p.pkl", tmp_path / "g.pkl"
    assert olv2bench.write_predictions(pred, p_pkl) == len(pred)
    assert olv2bench.write_ground_truth(gt, g_pkl) == len(gt)
    olv2bench.write_predictions(pred, tmp_path / "p.parquet")
    olv2bench.write_ground_truth(gt, tmp_path / "g.parquet")
    want = _numbers(olv2bench.evaluate(gt, pred))
    for p_path, g_path in ((p_pkl, g_pkl), (tmp_path / "p.parquet", tmp_path / "g.parquet")):
        got = olv2bench.evaluate(olv2bench.open_ground_truth(g_path), olv2bench.open_predictions(p_path))
        assert _numbers(got) == want
    with pytest.raises(TypeError, match="Parquet only"):
        olv2bench.write_predictions(pred, p_pkl, keep_all_edges=True)
    for old, new in (("load_ground_truth", g_pkl), ("load_predictions", p_pkl)):
        with pytest.warns(DeprecationWarning, match=f"olv2bench.{old} is deprecated; use olv2bench.open_"):
            loaded = getattr(olv2bench, old)(new)
        assert len(loaded) == len(gt)


def test_library_errors_name_arguments_and_the_cli_names_flags(scene, tmp_path, capsys):
    gt, pred = scene
    partial = olv2bench.Predictions(frames=dict(list(pred.frames.items())[:2]), source="p")
    with pytest.raises(InputError) as err:
        olv2bench.evaluate(gt, partial)
    assert "allow_missing_frames=True" in str(err.value) and "--" not in str(err.value)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        olv2bench.evaluate(gt, partial, allow_missing_frames=True)
    olv2bench.write_predictions(partial, tmp_path / "p.pkl")
    olv2bench.write_ground_truth(gt, tmp_path / "g.pkl")
    assert olv2bench.cli.main(["score", str(tmp_path / "p.pkl"), str(tmp_path / "g.pkl")]) == 2
    line = capsys.readouterr().err
    assert "--allow-missing-frames" in line and "allow_missing_frames" not in line


def test_progress_is_drawn_on_a_terminal_only(monkeypatch):
    from olv2bench.cli import progress as cli_progress

    class Tty:
        def __init__(self):
            self.text = []

        def isatty(self):
            return True

        def write(self, s):
            self.text.append(s)

        def flush(self):
            pass

    tty = Tty()
    monkeypatch.setattr(cli_progress.sys, "stderr", tty)
    show = cli_progress.progress_bar("scoring", min_total=10)
    show(5, 20)
    show(20, 20)
    assert "".join(tty.text).count("scoring [") == 2 and tty.text[-1] == "\n"
    show(1, 5)  # below min_total: nothing
    assert "".join(tty.text).count("scoring [") == 2
    monkeypatch.setattr(cli_progress.sys, "stderr", __import__("io").StringIO())
    assert cli_progress.progress_bar("scoring") is None  # a pipe or a file: no bar


def test_cli_score_prints_no_progress_on_a_pipe():
    from conftest import ROOT
    from helpers import run_cli

    demo = ROOT / "fixtures" / "demo"
    res = run_cli("score", demo / "preds.parquet", demo / "gt", "--json")
    assert res.returncode == 0 and res.stderr == "" and json.loads(res.stdout)["protocol"] == "v1.1"


@pytest.mark.parametrize("imported", ["import olv2bench as where", "from olv2bench import io as where",
                                      "import olv2bench.io as where"])
def test_the_readers_work_in_a_fresh_process(imported):
    """``import olv2bench`` loads nothing; its readers, however imported, then find the built-in tasks' Parquet
    and tree formats (they come from the task registry, which the first reader fills)."""
    import subprocess
    import sys

    from conftest import ROOT

    code = (f"import sys; {imported}; print(where.open_predictions(sys.argv[1]).task, "
            "where.open_ground_truth(sys.argv[2]).task)")
    out = subprocess.run([sys.executable, "-c", code, str(ROOT / "fixtures" / "demo" / "preds.parquet"),
                          str(ROOT / "fixtures" / "demo" / "gt")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.split() == ["centerline", "centerline"], out.stderr

"""A registered (plug-in) task that misbehaves: an aggregate that gives no finite number, metric names that tables
would show as markup. Each is refused in one line (exit 2), never printed, cached or ranked as a score.

The task is tests/plugin_points.py's, registered again with one part replaced (and restored after each test).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import numpy as np
import pytest

from olv2bench import InputError, evaluate
from olv2bench.tasks import TaskSpec, register_task

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import plugin_points  # noqa: E402  (registers the task)
from helpers import run_cli  # noqa: E402
from test_plugin_task import _gt_dict, _points_board, _pred_dict  # noqa: E402


@pytest.fixture
def points_with():
    """Register the points task with some of its spec's fields replaced; the original is registered again after."""
    def register(**fields):
        return register_task(dataclasses.replace(plugin_points.SPEC, **fields), replace=True)

    yield register
    register_task(plugin_points.SPEC, replace=True)


def _gives(**metrics):
    def aggregate(evs, config):
        return dataclasses.replace(plugin_points.aggregate(evs, config), metrics=metrics)

    return aggregate


@pytest.mark.parametrize("metrics, said", [
    ({"DET_p": float("nan"), "PS": 0.5}, "DET_p = nan"),
    ({"DET_p": 0.5, "PS": float("inf")}, "PS = inf"),
    ({"DET_p": "0.5", "PS": 0.5}, "DET_p = '0.5'"),
    ({"DET_p": None, "PS": 0.5}, "DET_p = None"),
    ({"DET_p": True, "PS": 0.5}, "DET_p = True"),
    ({"DET_p": np.array([0.5, 0.1]), "PS": 0.5}, "DET_p = array("),
    ({"PS": 0.5}, "DET_p = nothing"),
])
def test_an_aggregate_without_a_finite_number_is_refused_in_one_line(points_with, metrics, said):
    points_with(aggregate_fn=_gives(**metrics))
    with pytest.raises(InputError) as info:
        evaluate(_gt_dict(), _pred_dict())
    message = str(info.value)
    assert "the points task's aggregate gave " + said in message and "\n" not in message, message


def test_an_aggregate_of_the_right_numbers_is_scored_as_it_gives_them(points_with):
    points_with(aggregate_fn=_gives(DET_p=np.float32(0.25), PS=-3))  # any finite real: the task decides its range
    r = evaluate(_gt_dict(), _pred_dict())
    assert r["DET_p"] == 0.25 and r["PS"] == -3


def test_an_aggregate_that_gives_no_aggregate_is_refused_in_one_line(points_with):
    points_with(aggregate_fn=lambda evs, config: {"DET_p": 0.5, "PS": 0.5})
    with pytest.raises(InputError, match="aggregate gave dict, not an Aggregate"):
        evaluate(_gt_dict(), _pred_dict())


def test_a_board_whose_task_aggregate_gives_nan_exits_2_in_one_line(tmp_path, points_with):
    """Before: the board was written with NaN scores (ranked, bootstrapped, and JSON that is not JSON)."""
    board = _points_board(tmp_path)
    points_with(aggregate_fn=_gives(DET_p=float("nan"), PS=float("nan")), evidence_codec=plugin_points.CODEC)
    out = run_cli("leaderboard", board)
    assert out.returncode == 2 and "aggregate gave DET_p = nan" in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and not (board / "leaderboard.json").exists()


@pytest.mark.parametrize("names", [
    ("Q|x", "PS"),  # a Markdown table's cell separator: the header would gain a column
    ("<b>DET</b>", "PS"),
    ("DET p", "PS"),
    ("DET_p\nPS", "PS"),
    ("", "PS"),
    ("DET_p", "DET_p"),  # two columns of one name: one would hide the other in every dict
    ("x" * 33, "PS"),
])
def test_metric_names_that_tables_would_show_as_markup_are_refused(names):
    with pytest.raises(ValueError, match="metric names must be distinct"):
        dataclasses.replace(plugin_points.SPEC, metric_names=names)


def test_the_built_in_tasks_metric_names_pass_the_rule():
    from olv2bench.tasks import task_spec

    for task in ("centerline", "lanesegment"):
        spec = task_spec(task)
        assert isinstance(dataclasses.replace(spec), TaskSpec)


@pytest.mark.parametrize("wrap", ["plain", "partial"])
def test_an_edited_plugin_rescores_its_cached_entries(tmp_path, points_with, wrap):
    """The score cache's key covers the plug-in's own code: after its aggregate changes, the board is scored
    again (before: '0 scored now, 2 from cache' and the old numbers, the plug-in's version being no part of it),
    also where the aggregate is a ``functools.partial`` (whose own module is ``functools``)."""
    import functools
    import importlib.util

    def load(scale):
        (tmp_path / "points_v.py").write_text(
            "import dataclasses\nimport plugin_points\n\n\n"
            "def aggregate(evs, config):\n"
            "    a = plugin_points.aggregate(evs, config)\n"
            f"    return dataclasses.replace(a, metrics={{k: v * {scale} for k, v in a.metrics.items()}})\n")
        spec = importlib.util.spec_from_file_location("points_v", tmp_path / "points_v.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["points_v"] = module
        spec.loader.exec_module(module)
        aggregate = functools.partial(module.aggregate) if wrap == "partial" else module.aggregate
        points_with(aggregate_fn=aggregate, evidence_codec=plugin_points.CODEC)

    board = _points_board(tmp_path, bootstrap={"resamples": 2, "seed": 1})
    try:
        load(1)  # (sources of other sizes: no stale bytecode in __pycache__)
        first = run_cli("leaderboard", board)
        assert first.returncode == 0 and "2 scored now" in first.stdout, first.stderr
        again = run_cli("leaderboard", board)
        assert "0 scored now, 2 from cache" in again.stdout, again.stderr  # unchanged code: the cache serves
        load(0.5)
        out = run_cli("leaderboard", board)
        assert out.returncode == 0 and "2 scored now, 0 from cache" in out.stdout, out.stderr
        report = json.loads((board / "leaderboard.json").read_text())
        a = {e["name"]: e for e in report["entries"]}["A"]["results"]["v1.1"]["metrics"]
        assert a["PS"] == pytest.approx(0.525 / 2, abs=1e-12)
    finally:
        sys.modules.pop("points_v", None)

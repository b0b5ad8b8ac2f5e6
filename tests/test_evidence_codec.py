"""The evidence's checked arrays come from the task's spec (TaskSpec.evidence_codec, issue 23).

fixtures/evidence/ holds a saved evaluator (Evaluator.to_bytes, both protocols, close-far and intersection
parts) and a leaderboard cache entry's evidence (store.evidence_bytes) of each built-in task, written by the
code before the codecs (4 synthetic frames, seed 1): they read back, and written again they hold the same
arrays (names, dtypes, shapes, values). A task without a codec is refused in one line; one with a codec saves.
"""

from __future__ import annotations

import dataclasses
import io
import sys
from typing import Any, Dict, List

import numpy as np
import pytest
from conftest import ROOT

import olv2bench
from olv2bench.leaderboard import bootstrap, store
from olv2bench.tasks import TASKS, evidence_spec, register_task

sys.path.insert(0, str(ROOT / "tests"))
import plugin_points  # noqa: E402  (registers the toy task)

FIXTURES = ROOT / "fixtures" / "evidence"


def _arrays(data: bytes) -> Dict[str, Any]:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {name: z[name] for name in z.files}


def _same_arrays(a: bytes, b: bytes) -> None:
    x, y = _arrays(a), _arrays(b)
    assert sorted(x) == sorted(y)
    for name in x:
        assert x[name].dtype == y[name].dtype and x[name].shape == y[name].shape, name
        assert np.array_equal(x[name], y[name]), name


@pytest.mark.parametrize("task", ["centerline", "lanesegment"])
def test_files_written_before_read_and_write_the_same(task):
    saved = (FIXTURES / f"{task}-evaluator.npz").read_bytes()
    ev = olv2bench.Evaluator.from_bytes(saved)
    assert ev.task == task and len(ev) == 4
    _same_arrays(ev.to_bytes(), saved)
    cached = (FIXTURES / f"{task}-cache.npz").read_bytes()
    evidence = store.evidence_from_bytes(cached)
    assert evidence_spec(evidence) is TASKS[task] and len(evidence) == 4
    _same_arrays(store.evidence_bytes(evidence), cached)
    # the cache's evidence is the saved evaluator's, without its breakdown parts
    assert [e.token for e in evidence] == [e.token for e in ev._evidence]
    assert store.evidence_bytes([dataclasses.replace(e, parts={}) for e in ev._evidence]) == store.evidence_bytes(evidence)


def test_the_bootstrap_takes_the_task_from_the_spec():
    for task in ("centerline", "lanesegment"):
        flat = bootstrap.from_evidence(store.evidence_from_bytes((FIXTURES / f"{task}-cache.npz").read_bytes()))
        W = np.ones((1, flat.n_frames))
        samples = bootstrap.resampled_metrics(flat, W, [olv2bench.Protocol.V1_1])[olv2bench.Protocol.V1_1]
        assert list(samples) == list(TASKS[task].metrics)
        assert (flat.area_conf.size > 0) is TASKS[task].areas


def _points_evidence() -> List[Any]:
    frames = [plugin_points.gt_frame(("train", "s", "1"), {"points": [[0, 0]]}),
              plugin_points.pred_frame(("train", "s", "1"), {"points": [[0.5, 0]], "confidence": [0.9]})]
    return plugin_points.evidence([(frames[0], frames[1])], None, (), None)


def test_a_task_without_a_codec_is_refused_in_one_line():
    evidence = _points_evidence()
    for call in (lambda: store.evidence_bytes(evidence), lambda: bootstrap.from_evidence(evidence)):
        with pytest.raises(ValueError) as info:
            call()
        assert "\n" not in str(info.value) and "PointEvidence" in str(info.value) and "evidence codec" in str(info.value)


def test_a_task_with_a_codec_saves_and_loads():
    register_task(dataclasses.replace(plugin_points.SPEC, evidence_codec=plugin_points.CODEC), replace=True)
    try:
        ev = olv2bench.Evaluator(task="points")
        ev.update(("train", "s", "1"), {"points": [[0, 0], [9, 9]]}, {"points": [[0.5, 0]], "confidence": [0.9]})
        back = olv2bench.Evaluator.from_bytes(ev.to_bytes())
        assert back.task == "points" and back.compute()["PS"] == ev.compute()["PS"] == pytest.approx(0.5)
        assert store.evidence_from_bytes(store.evidence_bytes(list(ev._evidence)))[0].n_gt == 2
    finally:
        register_task(plugin_points.SPEC, replace=True)

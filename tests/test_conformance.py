"""Every shared conformance case, both protocols, against the official kit's numbers."""

import json
import warnings

import numpy as np
import pytest
from conftest import CASES, METRICS, case_paths, expected, scored_both
from helpers import run_cli, run_cli_process

import olv2bench
from olv2bench.evaluator import pair_frames

TOL = 1e-6


def _check(got, exp):
    for k in METRICS:
        assert abs(got[k] - exp[k]) <= TOL, (k, got[k], exp[k])


@pytest.mark.parametrize("case", CASES)
def test_evaluate_both_protocols(case):
    pred, gt = case_paths(case)
    exp = expected(case)
    res = scored_both(pred, gt)
    for proto in ("v1.0", "v1.1"):
        if "devkit_error" in exp[proto]:
            continue
        _check(res[proto], exp[proto])
        assert res[proto].protocol == proto


DEVKIT_ERROR_CASES = [c for c in CASES if "devkit_error" in expected(c)["v1.0"]]


def test_conformance_cases_are_present():
    assert len(CASES) >= 20 and len(DEVKIT_ERROR_CASES) >= 1


@pytest.mark.parametrize("case", DEVKIT_ERROR_CASES)
def test_devkit_error_cases_score_zero_and_warn(case):
    exp = expected(case)
    pred, gt = case_paths(case)
    with pytest.warns(olv2bench.OLV2BenchWarning, match="v1.0 kit crashes"):
        res = olv2bench.evaluate(gt, pred, protocol="v1.0")
    # DET terms are shared by both protocols; the crashing TOP terms are 0.
    for k in ("DET_l", "DET_t"):
        assert abs(res[k] - exp["v1.1"][k]) <= TOL
    assert res["TOP_ll"] == 0.0 or res["TOP_lt"] == 0.0


# One case through a real `python -m olv2bench` process (the entry point, exit status, stdout), the rest in-process.
@pytest.mark.parametrize("case,run", [("public-edge", run_cli_process), ("public-ties", run_cli),
                                      ("public-f16all", run_cli), ("public-mixed-d", run_cli)])
def test_cli_json_both(case, run):
    pred, gt = case_paths(case)
    out = run("score", pred, gt, "--protocol", "both", "--json", check=True)
    payload = json.loads(out.stdout)
    assert set(payload) == {"v1.0", "v1.1"}
    exp = expected(case)
    for proto in ("v1.0", "v1.1"):
        if "devkit_error" not in exp[proto]:
            _check(payload[proto], exp[proto])
        assert payload[proto]["protocol"] == proto


def _frames(case):
    pred, gt = case_paths(case)
    g = olv2bench.open_ground_truth(gt)
    p = olv2bench.open_predictions(pred)
    return list(pair_frames(g, p))


@pytest.mark.parametrize("case", ["public-ties", "public-f16all", "public-mixed-b", "public-sparse"])
@pytest.mark.parametrize("protocol", ["v1.0", "v1.1"])
def test_evaluator_stream_split_merge_equal_one_shot(case, protocol):
    pairs = _frames(case)
    pred, gt = case_paths(case)
    one = scored_both(pred, gt)[protocol]  # the one-shot numbers (evaluate_protocols = evaluate: test_api)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)
        stream = olv2bench.Evaluator(protocols=protocol)
        for g, p in pairs:
            stream.update(g.token, g, p)
        half = len(pairs) // 2
        a, b = olv2bench.Evaluator(protocols=protocol), olv2bench.Evaluator(protocols=protocol)
        for g, p in pairs[:half]:
            a.update(g.token, g, p)
        for g, p in pairs[half:]:
            b.update(g.token, g, p)
        merged = a.merge(b).compute().to_dict()
        streamed = stream.compute().to_dict()
    for k in METRICS:
        assert streamed[k] == one[k]
        assert merged[k] == one[k]


def test_float16_box_overflow_is_reproduced_and_warned():
    pred, gt = case_paths("public-f16-bigbox")
    with pytest.warns(olv2bench.OLV2BenchWarning, match=r"\d+ traffic-element prediction\(s\) are float16 boxes"):
        res = olv2bench.evaluate(gt, pred)
    assert abs(res["DET_t"] - expected("public-f16-bigbox")["v1.1"]["DET_t"]) <= TOL
    # The same boxes in float32 do not overflow, and score higher (0.194 in the official kit).
    sub = olv2bench.open_predictions(pred)
    import dataclasses

    frames = {t: dataclasses.replace(f, elements=dataclasses.replace(f.elements, box_rank=np.ones_like(f.elements.box_rank)))
              for t, f in sub.frames.items()}
    res32 = olv2bench.evaluate(gt, dataclasses.replace(sub, frames=frames))
    assert res32["DET_t"] > res["DET_t"] + 0.05 and not any("float16" in w for w in res32.warnings)

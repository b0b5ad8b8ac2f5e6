import json
import os
import pathlib

import pytest
from hypothesis import settings

# CI runs the same examples every time; OLV2BENCH_EXAMPLES=10 runs ten times as many.
settings.register_profile("ci", derandomize=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


def examples(n: int) -> int:
    """A test's number of hypothesis examples, scaled by OLV2BENCH_EXAMPLES."""
    return n * int(os.environ.get("OLV2BENCH_EXAMPLES", "1"))

ROOT = pathlib.Path(__file__).resolve().parent.parent
CASES_DIR = ROOT / "fixtures" / "conformance"
CASES = sorted(p.name for p in CASES_DIR.iterdir() if (p / "expected.json").exists())
METRICS = ("DET_l", "DET_t", "TOP_ll", "TOP_lt", "OLS")


def expected(case):
    with open(CASES_DIR / case / "expected.json") as fh:
        return json.load(fh)


def case_paths(case):
    d = CASES_DIR / case
    return str(d / "pred.pkl"), str(d / "gt.pkl")


@pytest.fixture(params=CASES)
def case(request):
    return request.param

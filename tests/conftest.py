import json
import pathlib

import pytest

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

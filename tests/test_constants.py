"""One source for every constant, and one OLS formula."""

import math

import numpy as np
from conftest import examples
from hypothesis import given, settings
from hypothesis import strategies as st

import olv2bench
from olv2bench import constants
from olv2bench.config import EvalConfig
from olv2bench.metrics.ols import ols
from olv2bench.metrics.top import RULES

unit = st.floats(0, 1, allow_nan=False, width=32)


def test_config_defaults_come_from_constants():
    c = EvalConfig()
    assert c.lane_thresholds_m == constants.LANE_THRESHOLDS_M
    assert c.te_iou_distance_threshold == constants.TE_IOU_DISTANCE_THRESHOLD
    assert c.edge_confidence_threshold == constants.EDGE_CONFIDENCE_THRESHOLD
    assert c.sentinel_distance_m == constants.SENTINEL_DISTANCE_M
    assert c.chamfer_prefilter_m == constants.CHAMFER_PREFILTER_M
    assert olv2bench.Metric is constants.Metric and olv2bench.TieOrder is constants.TieOrder
    assert [m.value for m in olv2bench.Metric] == ["DET_l", "DET_t", "TOP_ll", "TOP_lt", "OLS"]
    assert constants.NUM_ATTRIBUTES == 13 and constants.NUM_RECALL_LEVELS == 11
    assert constants.WEAK_FALSE_EDGE == 0.5 + float(np.finfo(np.float32).eps)
    assert not constants.RECALL_LEVELS.flags.writeable


def test_protocol_rules_cover_every_protocol():
    assert set(RULES) == set(olv2bench.Protocol)
    assert RULES[olv2bench.Protocol.V1_0].confidence_cuts and not RULES[olv2bench.Protocol.V1_1].confidence_cuts


@settings(max_examples=examples(60), deadline=None)
@given(st.lists(st.tuples(unit, unit, unit, unit), min_size=1, max_size=20))
def test_ols_scalar_and_array_agree_with_numpy_mean(parts):
    arr = np.asarray(parts, dtype=np.float64)
    vector = ols(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3])
    for row, v in zip(parts, vector):
        a, b, c, d = row
        expected = float(np.asarray([a, b, math.sqrt(c), math.sqrt(d)], dtype=np.float64).mean())
        assert ols(a, b, c, d) == expected
        assert type(ols(a, b, c, d)) is float
        assert v == expected

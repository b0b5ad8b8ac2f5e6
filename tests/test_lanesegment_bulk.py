"""A lane-segment frame's segments and areas read all at once (the usual form) give what the per-item checks give.

Every variant is built twice, with the all-at-once readers and with them
switched off: the same frame (every field, dtype and type), or the same
refusal with the same message and field.
"""

import dataclasses

import numpy as np
import pytest

from olv2bench.errors import InputError
from olv2bench.frames import lanesegment as ls

TOKEN = ("val", "seg", "1")


def _line(i, n=4, dtype=np.float32):
    return (np.arange(n * 3, dtype=np.float64).reshape(n, 3) + i).astype(dtype)


def _segment(i, n=4, dtype=np.float32, conf=0.5, **extra):
    item = {"id": i, "centerline": _line(i, n, dtype), "left_laneline": _line(i + 1, n, dtype),
            "right_laneline": _line(i + 2, n, dtype), "left_laneline_type": 1, "right_laneline_type": 2, **extra}
    if conf is not None:
        item["confidence"] = conf
    return item


_QUARTER = np.float32(0.25)


def _area(i, cat=1, n=5, dtype=np.float32, conf=_QUARTER, **extra):
    item = {"id": i, "category": cat, "points": _line(i, n, dtype), **extra}
    if conf is not None:
        item["confidence"] = conf
    return item


def _frame(segments, areas, pred=True):
    L = len(segments)
    te = [{"id": 7, "category": 1, "attribute": 2, "points": np.asarray([[1.0, 2.0], [3.0, 4.0]], np.float32)}]
    if pred:
        te[0]["confidence"] = 0.5
    return {"lane_segment": segments, "area": areas, "traffic_element": te,
            "topology_lsls": np.zeros((L, L), np.float32), "topology_lste": np.ones((L, 1)) * (0.5 if pred else 1.0)}


def _variants():
    seg = [_segment(i) for i in range(4)]
    areas = [_area(i) for i in range(3)]
    yield "usual", _frame(seg, areas), True
    yield "numpy confidences", _frame([_segment(i, conf=np.float32(0.1 * i)) for i in range(3)]
                                      + [_segment(5, conf=np.float16(0.5)), _segment(6, conf=np.longdouble(0.3))],
                                      [_area(i, conf=0.5) for i in range(2)] + [_area(4, conf=np.float64(0.1))]), True
    yield "mixed line dtypes", _frame(seg + [_segment(9, dtype=np.float16), _segment(10, dtype=np.float64)], areas), True
    yield "big-endian line", _frame(seg + [_segment(9, dtype=">f4")], areas), True
    yield "int line", _frame(seg + [_segment(9, dtype=np.int32)], areas), True
    yield "complex line", _frame(seg + [_segment(9, dtype=np.complex64)], areas), True
    yield "one line of another length", _frame(seg + [dict(_segment(9), left_laneline=_line(0, 7))], areas), True
    yield "one-point line", _frame(seg + [_segment(9, n=1)], areas), True
    yield "flat line", _frame(seg + [dict(_segment(9), centerline=np.zeros(6, np.float32))], areas), True
    yield "list line", _frame(seg + [dict(_segment(9), right_laneline=[[0.0, 0.0, 0.0]] * 3)], areas), True
    yield "inf in a line", _frame(seg + [dict(_segment(9), left_laneline=np.full((2, 3), np.inf))], areas), True
    yield "NaN confidence", _frame(seg + [_segment(9, conf=float("nan"))], areas), True
    yield "numpy inf confidence", _frame(seg + [_segment(9, conf=np.float32("inf"))], areas), True
    yield "int confidence", _frame(seg + [_segment(9, conf=1)], areas), True
    yield "numpy int confidence", _frame(seg + [_segment(9, conf=np.int64(1))], areas), True
    yield "no confidence", _frame(seg + [_segment(9, conf=None)], areas), True
    yield "no id", _frame(seg + [{k: v for k, v in _segment(9).items() if k != "id"}], areas), True
    yield "no left line", _frame(seg + [{k: v for k, v in _segment(9).items() if k != "left_laneline"}], areas), True
    yield "non-dict segment", _frame(seg + [[1, 2]], areas), True
    yield "duplicate segment id", _frame(seg + [_segment(0)], areas), True
    yield "area of float64", _frame(seg, areas + [_area(5, dtype=np.float64)]), True
    yield "int area", _frame(seg, areas + [_area(5, dtype=np.int16)]), True
    yield "bool area", _frame(seg, areas + [_area(5, dtype=np.bool_)]), True
    yield "area one point", _frame(seg, areas + [_area(5, n=1)]), True
    yield "NaN area", _frame(seg, areas + [dict(_area(5), points=np.full((3, 3), np.nan))]), True
    yield "area category 7", _frame(seg, areas + [_area(5, cat=7)]), True
    yield "area category 2**63", _frame(seg, areas + [_area(5, cat=2 ** 63)]), True
    yield "area category -2**63", _frame(seg, areas + [_area(5, cat=-2 ** 63)]), True
    yield "area category True", _frame(seg, areas + [_area(5, cat=True)]), True
    yield "area category 2.0", _frame(seg, areas + [_area(5, cat=2.0)]), True
    yield "area category 2.5", _frame(seg, areas + [_area(5, cat=2.5)]), True
    yield "area category numpy", _frame(seg, areas + [_area(5, cat=np.int8(2))]), True
    yield "area int confidence", _frame(seg, areas + [_area(5, conf=1)]), True
    yield "area inf confidence", _frame(seg, areas + [_area(5, conf=float("inf"))]), True
    yield "area without confidence", _frame(seg, areas + [_area(5, conf=None)]), True
    yield "area without category", _frame(seg, areas + [{k: v for k, v in _area(5).items() if k != "category"}]), True
    yield "non-dict area", _frame(seg, areas + [(1, 2)]), True
    yield "duplicate area id", _frame(seg, areas + [_area(0)]), True
    yield "empty", _frame([], []), True
    gt_seg = [_segment(i, conf=None, is_intersection_or_connector=bool(i % 2)) for i in range(4)]
    gt_areas = [_area(i, conf=None) for i in range(2)]
    yield "ground truth", _frame(gt_seg, gt_areas, pred=False), False
    yield "ground truth, some flags missing", _frame(gt_seg + [_segment(7, conf=None)], gt_areas, pred=False), False
    yield "ground truth, bad flag", _frame(gt_seg + [_segment(7, conf=None, is_intersection_or_connector=2)],
                                           gt_areas, pred=False), False
    yield "ground truth, one-point line", _frame(gt_seg + [_segment(7, n=1, conf=None)], gt_areas, pred=False), False
    yield "ground truth, one-point area", _frame(gt_seg, gt_areas + [_area(7, n=1, conf=None)], pred=False), False
    yield "ground truth, shared ids", _frame(gt_seg, [_area(0, conf=None), _area(1, conf=None)], pred=False), False


def _outcome(data, pred):
    build = ls.ls_pred_frame if pred else ls.ls_gt_frame
    try:
        return build(TOKEN, data)
    except InputError as err:
        return ("refused", err.message, err.field, err.token)


def _same_value(x, y, name):
    if dataclasses.is_dataclass(x):  # Polylines, and any other part a frame is made of
        assert type(x) is type(y), name
        for part in dataclasses.fields(x):
            _same_value(getattr(x, part.name), getattr(y, part.name), f"{name}.{part.name}")
    elif isinstance(x, np.ndarray):
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
    else:
        assert type(x) is type(y) and x == y, name
        if isinstance(x, tuple):
            assert [type(v) for v in x] == [type(v) for v in y], name


def _same(a, b):
    if isinstance(a, tuple):
        assert a == b
        return
    assert isinstance(b, ls.LaneSegmentFrame)
    _same_value(a, b, "frame")


@pytest.mark.parametrize("name,data,pred", list(_variants()), ids=[v[0] for v in _variants()])
def test_all_at_once_reading_equals_the_per_item_checks(name, data, pred, monkeypatch):
    together = _outcome(data, pred)
    with monkeypatch.context() as m:
        m.setattr(ls, "_usual_segments", lambda *a: None)
        m.setattr(ls, "_usual_areas", lambda *a: None)
        apart = _outcome(data, pred)
    _same(together, apart)
    if name in ("usual", "numpy confidences", "ground truth"):  # the all-at-once readers read the usual form
        assert ls._usual_segments(data["lane_segment"], 1 if pred else 2, pred) is not None
        assert ls._usual_areas(data["area"], 1 if pred else 2, pred) is not None

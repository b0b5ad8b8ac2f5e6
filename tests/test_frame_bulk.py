"""A frame's lanes and elements read all at once (the usual form) give what the per-item checks give.

Every variant is built twice, with the all-at-once readers and with them
switched off (every item through the per-item checks): the same frame, or
the same refusal with the same message and field.
"""

import numpy as np
import pytest

from olv2bench.errors import InputError
from olv2bench.frames import fields as fields_mod
from olv2bench.frames import frame as frame_mod
from olv2bench.frames.fields import TrafficElements
from olv2bench.frames.polylines import Polylines

TOKEN = ("val", "seg", "1")


def _lane(i, n=4, dtype=np.float32, conf=0.5, **extra):
    item = {"id": i, "points": np.arange(n * 3, dtype=np.float64).reshape(n, 3).astype(dtype) + i, **extra}
    if conf is not None:
        item["confidence"] = conf
    return item


def _element(i, attr=2, dtype=np.float32, conf=0.25, box=None, **extra):
    pts = np.asarray(box if box is not None else [[1.0 + i, 2.0], [30.0, 40.0 + i]], dtype=dtype)
    item = {"id": 100 + i, "category": 1, "attribute": attr, "points": pts, **extra}
    if conf is not None:
        item["confidence"] = conf
    return item


def _frame(lanes, elements, pred=True):
    L, T = len(lanes), len(elements)
    lclc = np.zeros((L, L), np.float32) if pred else np.zeros((L, L))
    return {"lane_centerline": lanes, "traffic_element": elements, "topology_lclc": lclc,
            "topology_lcte": np.ones((L, T)) * (0.5 if pred else 1.0)}


def _variants():
    usual = [_lane(i) for i in range(5)]
    boxes = [_element(i) for i in range(3)]
    yield "usual", _frame(usual, boxes), True
    yield "mixed lane dtypes", _frame([_lane(0, dtype=np.float16), _lane(1, dtype=np.float64), _lane(2)], boxes), True
    yield "big-endian lane", _frame(usual + [_lane(9, dtype=">f4")], boxes), True
    yield "int lane", _frame(usual + [_lane(9, dtype=np.int32)], boxes), True
    yield "numpy confidence", _frame(usual + [_lane(9, conf=np.float32(0.5))], boxes), True
    yield "numpy confidences", _frame([_lane(i, conf=np.float32(0.1 * i)) for i in range(3)] + [
        _lane(5, conf=np.float16(0.5)), _lane(6, conf=np.float64(0.7)), _lane(7, conf=np.longdouble(0.3))], boxes), True
    yield "numpy inf confidence", _frame(usual + [_lane(9, conf=np.float32("inf"))], boxes), True
    yield "numpy int confidence", _frame(usual + [_lane(9, conf=np.int32(1))], boxes), True
    yield "int confidence", _frame(usual + [_lane(9, conf=1)], boxes), True
    yield "NaN confidence", _frame(usual + [_lane(9, conf=float("nan"))], boxes), True
    yield "no confidence", _frame(usual + [_lane(9, conf=None)], boxes), True
    yield "one-point lane", _frame(usual + [_lane(9, n=1)], boxes), True
    yield "flat lane", _frame(usual + [{"id": 9, "points": np.zeros(6, np.float32), "confidence": 0.1}], boxes), True
    yield "non-dict lane", _frame(usual + [[1, 2]], boxes), True
    yield "no id", _frame(usual + [{"points": np.zeros((2, 3)), "confidence": 0.1}], boxes), True
    yield "list points", _frame(usual + [{"id": 9, "points": [[0, 0, 0]] * 3, "confidence": 0.1}], boxes), True
    yield "inf in lane", _frame(usual + [dict(_lane(9), points=np.full((2, 3), np.inf))], boxes), True
    yield "duplicate id", _frame(usual + [_lane(0)], boxes), True
    yield "mixed box dtypes", _frame(usual, [_element(0, dtype=np.float16), _element(1, dtype=np.float64)]), True
    yield "int box", _frame(usual, boxes + [_element(5, dtype=np.int64)]), True
    yield "NaN box", _frame(usual, boxes + [_element(5, box=[[np.nan, 1], [2, 3]])]), True
    yield "box shape", _frame(usual, boxes + [_element(5, box=[1.0, 2.0, 3.0, 4.0])]), True
    yield "attribute 40", _frame(usual, boxes + [_element(5, attr=40)]), True
    yield "negative attribute", _frame(usual, boxes + [_element(5, attr=-3)]), True
    yield "huge attribute", _frame(usual, boxes + [_element(5, attr=2 ** 70)]), True
    yield "int64 edge attributes", _frame(usual, boxes + [_element(5, attr=2 ** 63 - 1), _element(6, attr=-2 ** 63)]), True
    yield "2**53 attributes", _frame(usual, boxes + [_element(5, attr=2 ** 53), _element(6, attr=-2 ** 53)]), True
    yield "2**53 + 1 attribute", _frame(usual, boxes + [_element(5, attr=2 ** 53 + 1)]), True
    yield "bool attribute", _frame(usual, boxes + [_element(5, attr=True)]), True
    yield "float attribute", _frame(usual, boxes + [_element(5, attr=3.0)]), True
    yield "numpy attribute", _frame(usual, boxes + [_element(5, attr=np.int16(4))]), True
    yield "no category", _frame(usual, [{k: v for k, v in _element(0).items() if k != "category"}]), True
    yield "element without confidence", _frame(usual, boxes + [_element(5, conf=None)]), True
    yield "element NaN confidence", _frame(usual, boxes + [_element(5, conf=float("inf"))]), True
    yield "lane and element share an id", _frame(usual, [dict(_element(0), id=3)]), True
    yield "empty", _frame([], []), True
    gt_lanes = [_lane(i, conf=None, is_intersection_or_connector=bool(i % 2)) for i in range(4)]
    gt_boxes = [_element(i, conf=None) for i in range(2)]
    yield "ground truth", _frame(gt_lanes, gt_boxes, pred=False), False
    yield "ground truth, some flags missing", _frame(gt_lanes + [_lane(7, conf=None)], gt_boxes, pred=False), False
    yield "ground truth, int flags", _frame([_lane(i, conf=None, is_intersection_or_connector=1) for i in range(3)],
                                             gt_boxes, pred=False), False
    yield "ground truth, bad flag", _frame(gt_lanes + [_lane(7, conf=None, is_intersection_or_connector=2)],
                                           gt_boxes, pred=False), False
    yield "ground truth, one-point lane", _frame(gt_lanes + [_lane(7, n=1, conf=None)], gt_boxes, pred=False), False


def _outcome(data, pred):
    build = frame_mod.pred_frame if pred else frame_mod.gt_frame
    try:
        return build(TOKEN, data)
    except InputError as err:
        return ("refused", err.message, err.field, err.token)


def _same(a, b):
    if isinstance(a, tuple):
        assert a == b
        return
    assert type(a) is type(b)
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, (Polylines, TrafficElements)):  # the lanes and the elements: field by field too
            _same(x, y)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
        else:
            assert type(x) is type(y) and x == y, name


@pytest.mark.parametrize("name,data,pred", list(_variants()), ids=[v[0] for v in _variants()])
def test_all_at_once_reading_equals_the_per_item_checks(name, data, pred, monkeypatch):
    together = _outcome(data, pred)
    with monkeypatch.context() as m:
        m.setattr(frame_mod, "_usual_lanes", lambda *a: None)
        m.setattr(fields_mod, "_usual_elements", lambda *a: None)
        apart = _outcome(data, pred)
    _same(together, apart)
    if name in ("usual", "numpy confidence", "numpy confidences"):  # the all-at-once readers read the usual form
        assert frame_mod._usual_lanes(data["lane_centerline"], 1, True) is not None
        assert fields_mod._usual_elements(data["traffic_element"], True) is not None

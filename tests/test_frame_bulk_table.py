"""All the frames of a collection read at once (the usual form) give what reading them one at a time gives.

Every collection is read twice, with :func:`olv2bench.frames.frame.usual_frames`
and with it switched off (each frame through ``_build``): the same frames, field
by field, or the same refusal (message, source, frame and field).
"""

import numpy as np
import pytest
from test_frame_bulk import _element, _frame, _lane, _same, _variants

from olv2bench.errors import InputError
from olv2bench.frames import dataset as dataset_mod
from olv2bench.frames import frame as frame_mod


def _usual(i, pred=True, lanes=3, elements=2):
    conf = 0.5 if pred else None
    extra = {} if pred else {"is_intersection_or_connector": False}
    return _frame([_lane(10 * i + k, conf=conf, **extra) for k in range(lanes)],
                  [_element(10 * i + k, conf=0.25 if pred else None) for k in range(elements)], pred=pred)


def _collection(frames, pred):
    key = "predictions" if pred else "annotation"
    entries = {("val", "seg", str(i)) if type(tok) is int else tok: {key: f}
               for i, (tok, f) in enumerate(frames)}
    return {"method": "m", "results": entries} if pred else entries


def _collections():
    for name, data, pred in _variants():  # each frame variant between two usual frames
        yield "frame: " + name, _collection([(0, _usual(0, pred)), (1, data), (2, _usual(2, pred))], pred), pred
    yield "usual", _collection([(i, _usual(i)) for i in range(4)], True), True
    yield "usual ground truth", _collection([(i, _usual(i, False)) for i in range(4)], False), False
    f64 = _frame([_lane(0, dtype=np.float64), _lane(1, dtype=np.float64)], [_element(0)])
    yield "lane dtypes differ between frames", _collection([(0, _usual(0)), (1, f64)], True), True
    yield "lane dtypes differ between chunks of 2", _collection([(0, _usual(0)), (1, _usual(1)), (2, f64), (3, f64),
                                                                 (4, _usual(4))], True), True
    yield "a frame without lanes", _collection([(0, _usual(0)), (1, _frame([], [_element(5)])), (2, _usual(2))],
                                               True), True
    yield "a frame without elements", _collection([(0, _usual(0)), (1, _usual(1, elements=0))], True), True
    yield "no elements at all", _collection([(0, _usual(0, elements=0)), (1, _usual(1, elements=0))], True), True
    yield "no lanes at all", _collection([(0, _frame([], [_element(1)])), (1, _frame([], []))], True), True
    yield "ground truth without elements", _collection([(0, _usual(0, False, elements=0)), (1, _usual(1, False))],
                                                       False), False
    yield "ids repeat across frames", _collection([(0, _usual(0)), (1, _usual(0))], True), True
    yield "the same token twice", _collection([(("val", "seg", "1"), _usual(0)), (("val", "seg", 1), _usual(1))],
                                              True), True
    bad = _usual(1)
    bad["topology_lclc"] = np.zeros((2, 2))
    yield "a topology of the wrong shape", _collection([(0, _usual(0)), (1, bad)], True), True
    nan = _usual(1)
    nan["topology_lcte"] = np.full((3, 2), np.nan)
    yield "a NaN topology", _collection([(0, _usual(0)), (1, nan), (2, bad)], True), True
    gt_soft = _usual(1, False)
    gt_soft["topology_lclc"] = np.full((3, 3), 0.5)
    yield "ground-truth topology of 0.5", _collection([(0, _usual(0, False)), (1, gt_soft)], False), False
    yield "a frame twice, the second bad", _collection([(0, _usual(0)), (0, bad)], True), True
    tuple_lanes = _usual(1)
    tuple_lanes["lane_centerline"] = tuple(tuple_lanes["lane_centerline"])
    yield "lanes in a tuple", _collection([(0, _usual(0)), (1, tuple_lanes)], True), True
    entry_not_dict = _collection([(0, _usual(0))], True)
    entry_not_dict["results"][("val", "seg", "9")] = [1]
    yield "an entry that is not a dict", entry_not_dict, True
    missing = _usual(1)
    del missing["topology_lcte"]
    yield "a frame without its topology_lcte", _collection([(0, _usual(0)), (1, missing)], True), True
    long_token = _collection([(0, _usual(0))], True)
    long_token["results"][("val", "s" * 10_000, "1")] = {"predictions": _usual(1)}
    yield "a token too long", long_token, True


def _read(data, pred):
    try:
        if pred:
            got = dataset_mod.predictions_from_dict(data, source="x.pkl", warn=False)
        else:
            got = dataset_mod.ground_truth_from_dict(data, source="x.pkl", warn=False)
    except InputError as err:
        return ("refused", err.message, err.source, err.field, err.token)
    return got.frames


@pytest.mark.parametrize("chunk", [2, 64])
@pytest.mark.parametrize("name,data,pred", list(_collections()), ids=[c[0] for c in _collections()])
def test_all_frames_at_once_equal_one_at_a_time(name, data, pred, chunk, monkeypatch):
    monkeypatch.setattr(frame_mod, "_CHUNK_FRAMES", chunk)
    together = _read(data, pred)
    with monkeypatch.context() as m:
        m.setattr(dataset_mod, "usual_frames", lambda *a, **k: None)
        apart = _read(data, pred)
    if isinstance(apart, tuple):
        assert together == apart
        return
    assert list(together) == list(apart)
    for token in apart:
        _same(together[token], apart[token])
    if name == "lane dtypes differ between chunks of 2" and chunk == 2:  # one dtype in each chunk
        assert frame_mod.usual_frames(data["results"], "predictions", predictions=True) is not None
    if name in ("usual", "usual ground truth", "a frame without lanes", "a frame without elements",
                "no elements at all", "ground truth without elements", "ids repeat across frames"):
        frames = data["results"] if pred else data
        assert frame_mod.usual_frames(frames, "predictions" if pred else "annotation", predictions=pred) is not None

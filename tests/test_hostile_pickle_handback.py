"""The caller's check of the frames a pickle worker hands back (``pickle_worker._check_frame`` and what calls it):
a hand-back that breaks what the frame classes promise (a dtype, an offset, a part missing or of the wrong shape, a
value the metrics index with) is refused in one line, exit 2 (a worker's bug, or a worker not ours), never used.

Each test takes a real hand-back (the worker's own ``_work`` on a fixture pickle, in this process), changes one
thing in its header or payload, and gives it to the caller's ``_receive`` as the worker's pipe would.
"""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import numpy as np
import pytest

from olv2bench.errors import InputError
from olv2bench.io import pickle_worker as pw

ROOT = Path(__file__).resolve().parent.parent
CENTERLINE = ROOT / "fixtures" / "conformance" / "public-dense" / "pred.pkl"
LANESEGMENT = ROOT / "fixtures" / "lanesegment" / "public-ls-dummy" / "pred.pkl"


def _handback(path: Path):
    """The worker's header (JSON data) and payload (bytes) for ``path``'s predictions."""
    fd = os.open(path, os.O_RDONLY)
    header, enc = pw._work({"source": str(path), "fd": fd, "size": os.path.getsize(path), "mode": "frames",
                            "kind": "predictions", "task": None})
    assert header["status"] == "ok", header
    payload = bytearray(enc.end)
    pos = 0
    for a in enc.arrays:  # at their aligned offsets, as _write_arrays writes them
        pos += -pos % pw._ALIGN
        payload[pos:pos + a.nbytes] = a.tobytes()
        pos += a.nbytes
    return header, payload


_CACHE = {}


def _fresh(path: Path):
    if path not in _CACHE:
        _CACHE[path] = _handback(path)
    header, payload = _CACHE[path]
    return copy.deepcopy(header), bytearray(payload)


def _receive(tmp_path, header, payload):
    """What the caller makes of a hand-back: its frames, or the InputError."""
    text = json.dumps(header).encode("ascii")
    blob = pw._MAGIC + pw._LENGTHS.pack(len(text), len(payload)) + text + bytes(payload)
    out = tmp_path / "handback"
    out.write_bytes(blob)
    with open(out, "rb", buffering=0) as fh:
        return pw._receive(fh, "x.pkl", 1 << 20, 30.0, 1 << 30)


def _refused(tmp_path, header, payload, said="malformed result"):
    with pytest.raises(InputError) as info:
        _receive(tmp_path, header, payload)
    text = str(info.value)
    assert text.startswith("x.pkl: ") and said in text and "\n" not in text and len(text) < 200, text


def _count(value):
    """The number of items of an encoded Polylines or TrafficElements (the length of its ranks / attributes)."""
    tag = "P" if "P" in value else "TE"
    return value[tag][2]["a"][2][0]


def _first_with(header, name, cls, n):
    """The values of the first frame with at least ``n`` lanes and traffic elements (and an area, for lane
    segments), and the index of its field ``name`` (its record's list, changed in place)."""
    names = _names(cls)
    lanes = "lanes" if cls == "Frame" else "centerline"
    for rec in header["frames"]:
        v = rec[1]
        if rec[0] == cls and _count(v[names.index(lanes)]) >= n + 1 and _count(v[names.index("elements")]) >= n \
                and (cls == "Frame" or _count(v[names.index("area")]) >= 1):
            return v, names.index(name)
    raise AssertionError(f"no {cls} with {n} lanes and elements")


def test_the_untouched_hand_back_is_read(tmp_path):
    for path in (CENTERLINE, LANESEGMENT):
        header, payload = _fresh(path)
        out = _receive(tmp_path, header, payload)
        assert len(out.frames) == len(header["frames"]) > 0


def _put(payload, ref, values):
    """Overwrite the payload bytes of the array ``ref`` (``[dtype, offset, shape, order]``) with ``values``."""
    code, offset, shape, _ = ref
    a = np.broadcast_to(np.asarray(values, dtype=np.dtype(code)), shape)
    payload[offset:offset + a.nbytes] = a.tobytes()


def _names(cls):
    import dataclasses

    return [f.name for f in dataclasses.fields(pw._frame_classes()[cls])]


def _polylines(part):
    def get(header, cls):
        values, i = _first_with(header, part, cls, 2)
        return values, i, values[i]["P"]  # [xyz, offsets, rank], each {"a": ref}
    return get


def _elements(header, cls):
    values, i = _first_with(header, "elements", cls, 2)
    return values, i, values[i]["TE"]  # [boxes, box_rank, attr, conf, ids, category]


def _set_dtype(get, k, code):
    def change(header, payload, cls):
        get(header, cls)[2][k]["a"][0] = code
    return change


def _set_values(get, k, values):
    def change(header, payload, cls):
        ref = get(header, cls)[2][k]["a"]
        _put(payload, ref, values(ref[2]) if callable(values) else values)
    return change


def _set_shape(get, k, shape):
    def change(header, payload, cls):
        ref = get(header, cls)[2][k]["a"]
        ref[2] = shape(ref[2])
    return change


def _set_part(get, value):
    def change(header, payload, cls):
        values, i, items = get(header, cls)
        values[i] = copy.deepcopy(value(header, cls, items))
    return change


def _set_field(name, value):
    def change(header, payload, cls):
        values, _ = _first_with(header, "elements", cls, 2)
        values[_names(cls).index(name)] = value(values[_names(cls).index(name)], payload)
    return change


LANES = {"Frame": _polylines("lanes"), "LaneSegmentFrame": _polylines("centerline")}


def _lanes(cls):
    return LANES[cls]


def _on_lanes(make):
    """``make(get)`` with ``get`` the frame class's lane polylines (``lanes`` or ``centerline``)."""
    def change(header, payload, cls):
        make(_lanes(cls))(header, payload, cls)
    return change


def _offsets_past(shape):
    return [0] + [10 ** 6] * (shape[0] - 1)


def _offsets_back(shape):
    return [0, 4, 2] + [2] * (shape[0] - 3)


CHANGES = {
    "lane offsets of int32": _on_lanes(lambda g: _set_dtype(g, 1, "<i4")),
    "lane offsets past the points": _on_lanes(lambda g: _set_values(g, 1, _offsets_past)),
    "lane offsets going back": _on_lanes(lambda g: _set_values(g, 1, _offsets_back)),
    "lane offsets not starting at 0": _on_lanes(lambda g: _set_values(g, 1, lambda s: [1] + [1] * (s[0] - 1))),
    "lane points of int64": _on_lanes(lambda g: _set_dtype(g, 0, "<i8")),
    "lane points of 2 coordinates": _on_lanes(lambda g: _set_shape(g, 0, lambda s: [s[0] * 3 // 2, 2] if s[0] % 2 == 0
                                                                      else [s[0], 2])),
    "lane points NaN": _on_lanes(lambda g: _set_values(g, 0, np.nan)),
    "lane points inf": _on_lanes(lambda g: _set_values(g, 0, -np.inf)),
    "lane rank 7": _on_lanes(lambda g: _set_values(g, 2, 7)),
    "lanes missing": _on_lanes(lambda g: _set_part(g, lambda h, c, items: None)),
    "lanes of two items": _on_lanes(lambda g: _set_part(g, lambda h, c, items: {"P": items[:2]})),
    "lanes given traffic elements": _on_lanes(lambda g: _set_part(g, lambda h, c, items: {"TE": _elements(h, c)[2]})),
    "lanes given an array": _on_lanes(lambda g: _set_part(g, lambda h, c, items: items[0])),
    "element boxes of shape (T, 4)": _set_shape(_elements, 0, lambda s: [s[0], 4]),
    "element boxes of float32": _set_dtype(_elements, 0, "<f4"),
    "element boxes NaN": _set_values(_elements, 0, np.nan),
    "element attribute of int32": _set_dtype(_elements, 2, "<i4"),
    "element confidence NaN": _set_values(_elements, 3, np.nan),
    "element ids a list": lambda h, p, c: _elements(h, c)[2].__setitem__(4, [1]),
    "elements missing": lambda h, p, c: _first_with(h, "elements", c, 2)[0].__setitem__(
        _names(c).index("elements"), None),
    "elements of five items": lambda h, p, c: _elements(h, c)[2].pop(),
    "elements given lanes": lambda h, p, c: _first_with(h, "elements", c, 2)[0].__setitem__(
        _names(c).index("elements"), copy.deepcopy(_lanes(c)(h, c)[0][_lanes(c)(h, c)[1]])),
    "lane confidence NaN": _set_field("lane_conf", lambda v, p: (_put(p, v["a"], np.nan), v)[1]),
    "ll of shape (1, 1)": _set_field("ll", lambda v, p: {"a": ["<f8", 0, [1, 1], "C"]}
                                     if "a" in v else {"E": [[1, 1]] + v["E"][1:]}),
}

LANESEGMENT_CHANGES = {
    "area category of int32": _set_field("area_category", lambda v, p: (v["a"].__setitem__(0, "<i4"), v)[1]),
    "area points NaN": lambda h, p, c: _set_values(_polylines("area"), 0, np.nan)(h, p, c),
    "left lines missing": _set_field("left", lambda v, p: None),
    "right lines one short": lambda h, p, c: _set_shape(_polylines("right"), 2, lambda s: [s[0] - 1])(h, p, c),
}


@pytest.mark.parametrize("change", list(CHANGES), ids=list(CHANGES))
@pytest.mark.parametrize("path, cls", [(CENTERLINE, "Frame"), (LANESEGMENT, "LaneSegmentFrame")],
                         ids=["centerline", "lanesegment"])
def test_a_malformed_hand_back_is_refused_in_one_line(tmp_path, path, cls, change):
    header, payload = _fresh(path)
    CHANGES[change](header, payload, cls)
    _refused(tmp_path, header, payload)


@pytest.mark.parametrize("change", list(LANESEGMENT_CHANGES), ids=list(LANESEGMENT_CHANGES))
def test_a_malformed_lane_segment_hand_back_is_refused_in_one_line(tmp_path, change):
    header, payload = _fresh(LANESEGMENT)
    LANESEGMENT_CHANGES[change](header, payload, "LaneSegmentFrame")
    _refused(tmp_path, header, payload)


@pytest.mark.parametrize("path, task", [(CENTERLINE, "lanesegment"), (LANESEGMENT, "centerline")])
def test_frames_of_another_task_than_the_one_handed_back_are_refused(tmp_path, path, task):
    """Before: the frames were used as the other task's (an AttributeError in scoring, exit 3)."""
    header, payload = _fresh(path)
    header["frames_task"] = task
    _refused(tmp_path, header, payload, "frame of another task")


def test_an_unknown_frames_task_is_refused_in_one_line(tmp_path):
    header, payload = _fresh(CENTERLINE)
    header["frames_task"] = "points"
    _refused(tmp_path, header, payload)

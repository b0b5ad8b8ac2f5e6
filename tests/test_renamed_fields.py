"""The frame attributes renamed in this release read and construct as before, with one DeprecationWarning each."""

import copy
import dataclasses
import sys

import numpy as np
import pytest
from helpers import deprecated as _deprecated
from helpers import quiet as _quiet

from olv2bench.frames import base
from olv2bench.frames.fields import TrafficElements
from olv2bench.frames.frame import TE_NAMES, Edges, Frame, FrameBase, dense, gt_frame, pred_frame
from olv2bench.frames.lanesegment import LaneSegmentFrame, ls_gt_frame, ls_pred_frame
from olv2bench.frames.lanesegment import Polylines as OldHome
from olv2bench.frames.polylines import Polylines
from olv2bench.testing import synthetic, synthetic_lanesegment


@pytest.fixture(scope="module")
def frames():
    gt, pred = synthetic.make_case(synthetic.SceneSpec(frames=1, lanes=4, elements=2), synthetic.PredSpec(seed=3), seed=3)
    (token, frame), = gt.items()
    ls_gt = synthetic_lanesegment.make_ls_ground_truth(synthetic_lanesegment.LsSceneSpec(frames=1), seed=3)
    ls_pred = synthetic_lanesegment.make_ls_predictions(ls_gt)
    (ls_token, ls_frame), = ls_gt.items()
    return (gt_frame(token, frame["annotation"]), pred_frame(token, pred["results"][token]["predictions"]),
            ls_gt_frame(ls_token, ls_frame["annotation"]), ls_pred_frame(ls_token, ls_pred["results"][ls_token]["predictions"]))


def _same(a, b):
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if dataclasses.is_dataclass(x):
            _same(x, y)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), f.name
        else:
            assert x == y, f.name


OLD_FRAME = {"lane_xyz": ("lanes.xyz", lambda f: f.lanes.xyz), "lane_offsets": ("lanes.offsets", lambda f: f.lanes.offsets),
             "lane_rank": ("lanes.rank", lambda f: f.lanes.rank), "lclc": ("Frame.ll", lambda f: f.ll),
             "lcte": ("Frame.lt", lambda f: f.lt), "topology_lclc": ("topology_ll", lambda f: f.topology_ll),
             "topology_lcte": ("topology_lt", lambda f: f.topology_lt)}
OLD_LANESEGMENT = {"topology_lsls": ("topology_ll", lambda f: f.topology_ll),
                   "topology_lste": ("topology_lt", lambda f: f.topology_lt)}
OLD_ELEMENTS = {"te_boxes": "boxes", "te_box_rank": "box_rank", "te_attr": "attr", "te_conf": "conf", "te_ids": "ids",
                "te_category": "category"}
for _old, _new in OLD_ELEMENTS.items():
    _read = (f"elements.{_new}", lambda f, new=_new: getattr(f.elements, new))
    OLD_FRAME[_old] = OLD_LANESEGMENT[_old] = _read


def test_the_old_attribute_names_read_the_new_fields_and_warn(frames):
    for frame in frames:
        old = OLD_FRAME if isinstance(frame, Frame) else OLD_LANESEGMENT
        for name, (replacement, new) in old.items():
            got = _deprecated(lambda: getattr(frame, name), replacement)  # noqa: B023 (called at once)
            want = _quiet(lambda: new(frame))  # noqa: B023
            assert got is want or np.array_equal(got, want), name
            with pytest.raises(dataclasses.FrozenInstanceError):
                setattr(frame, name, want)
    # The new names are the same for both frame kinds, and dense where the topology is sparse.
    for frame in frames:
        _quiet(lambda: (frame.ll, frame.lt, frame.topology_ll, frame.topology_lt))  # noqa: B023
        assert frame.topology_ll.shape == (frame.num_lanes, frame.num_lanes)
        assert frame.topology_lt.shape == (frame.num_lanes, frame.num_elements)
    sparse = dataclasses.replace(frames[1], ll=Edges((frames[1].num_lanes,) * 2, np.array([0]), np.array([1]),
                                                     np.array([0.75])))
    assert sparse.topology_ll[0, 1] == 0.75 and sparse.topology_ll.sum() == 0.75
    assert OldHome is Polylines  # still importable where it was
    assert type(frames[0].lanes) is Polylines and type(frames[2].centerline) is Polylines
    assert all(type(f.elements) is TrafficElements and f.num_elements == f.elements.count > 0 for f in frames)
    assert frames[0].elements.conf is None and frames[1].elements.conf is not None


def test_the_old_constructor_keywords_build_the_same_frame_and_warn(frames):
    gt, pred, ls_gt, ls_pred = frames
    te = {old: getattr(pred.elements, new) for old, new in OLD_ELEMENTS.items()}
    kept = {f.name: getattr(pred, f.name) for f in dataclasses.fields(pred) if f.name not in ("lanes", "ll", "lt", "elements")}
    old = _deprecated(lambda: Frame(lane_xyz=pred.lanes.xyz, lane_offsets=pred.lanes.offsets, lane_rank=pred.lanes.rank,
                                    lclc=pred.ll, lcte=pred.lt, **te, **kept), "Frame(lanes=, elements=, ll=, lt=)")
    _same(old, pred)
    # The elements' ids and categories were optional keywords: they still are.
    te.pop("te_ids"), te.pop("te_category")
    bare = _deprecated(lambda: Frame(lanes=pred.lanes, ll=pred.ll, lt=pred.lt, **te, **kept), "elements=")
    assert bare.elements.ids == () and bare.elements.category == () and bare.elements.attr is pred.elements.attr
    # dataclasses.replace with an old keyword: the old keyword's value wins, the other parts come from the frame.
    moved = _deprecated(lambda: dataclasses.replace(gt, lane_xyz=gt.lanes.xyz + 1.0), "lanes=")
    assert np.array_equal(moved.lanes.xyz, gt.lanes.xyz + 1.0) and moved.lanes.offsets is gt.lanes.offsets
    cut = _deprecated(lambda: dataclasses.replace(gt, lclc=np.zeros_like(gt.topology_ll)), "ll=")
    assert not cut.ll.any() and cut.lt is gt.lt
    moved = _deprecated(lambda: dataclasses.replace(gt, te_attr=gt.elements.attr + 1), "elements=")
    assert np.array_equal(moved.elements.attr, gt.elements.attr + 1) and moved.elements.boxes is gt.elements.boxes
    kept = {f.name: getattr(ls_pred, f.name) for f in dataclasses.fields(ls_pred) if f.name not in ("ll", "lt", "elements")}
    te = {old: getattr(ls_pred.elements, new) for old, new in OLD_ELEMENTS.items()}
    old_ls = _deprecated(lambda: LaneSegmentFrame(topology_lsls=ls_pred.ll, topology_lste=ls_pred.lt, **te, **kept),
                         "LaneSegmentFrame(elements=, ll=, lt=)")
    _same(old_ls, ls_pred)
    _same(_quiet(lambda: dataclasses.replace(ls_gt)), ls_gt)


#: ``copy.replace`` as Python 3.13 has it: a library frame more between the user's line and the frame's constructor
#: (which is ``dataclasses._replace``'s caller there), on any Python.
_LIBRARY = {"__name__": "copy", "dataclasses": dataclasses}
exec(compile("def replace(obj, **changes):\n    return dataclasses.replace(obj, **changes)\n", "<copy.py of 3.13>",
             "exec"), _LIBRARY)


def test_replace_warns_at_the_users_line_past_every_library_frame(frames):
    gt, ls_gt = frames[0], frames[2]
    moved = _deprecated(lambda: _LIBRARY["replace"](gt, lane_xyz=gt.lanes.xyz + 1.0), "lanes=")
    assert np.array_equal(moved.lanes.xyz, gt.lanes.xyz + 1.0) and moved.lanes.rank is gt.lanes.rank
    cut = _deprecated(lambda: _LIBRARY["replace"](ls_gt, topology_lsls=ls_gt.ll * 0), "ll=")
    assert not cut.ll.any() and cut.lt is ls_gt.lt
    if sys.version_info >= (3, 13):  # the real one
        _deprecated(lambda: copy.replace(gt, te_attr=gt.elements.attr + 1), "elements=")  # type: ignore[attr-defined]


def test_old_and_new_keywords_together_or_an_incomplete_group_are_type_errors(frames):
    gt, ls_gt = frames[0], frames[2]
    kept = {"token": gt.token, "lane_conf": None}
    for call, both in [
        (lambda: Frame(lanes=gt.lanes, elements=gt.elements, ll=gt.ll, lclc=gt.ll, lt=gt.lt, **kept), "ll= and lclc="),
        (lambda: Frame(lanes=gt.lanes, elements=gt.elements, te_attr=gt.elements.attr, ll=gt.ll, lt=gt.lt, **kept),
         "elements= and te_attr="),
        (lambda: Frame(lanes=gt.lanes, lane_rank=gt.lanes.rank, elements=gt.elements, ll=gt.ll, lt=gt.lt, **kept),
         "lanes= and lane_rank="),
        (lambda: Frame(gt.token, gt.lanes, None, gt.elements, gt.ll, gt.lt, lcte=gt.lt), "lt= and lcte="),  # by position
        (lambda: LaneSegmentFrame(**{f.name: getattr(ls_gt, f.name) for f in dataclasses.fields(ls_gt)},
                                  topology_lste=ls_gt.lt), "lt= and topology_lste="),
    ]:
        with pytest.raises(TypeError, match=f"got both {both}"):
            _quiet(call)
    # The parts of a group the user wrote, and those missing, by their old names (not Polylines' / TrafficElements').
    with pytest.raises(TypeError, match=r"^Frame\(lane_xyz=\) needs lane_offsets= and lane_rank= too \(or lanes= alone\)"):
        _quiet(lambda: Frame(lane_xyz=gt.lanes.xyz, ll=gt.ll, lt=gt.lt, elements=gt.elements, **kept))
    with pytest.raises(TypeError, match=r"^Frame\(te_boxes=, te_attr=\) needs te_box_rank= and te_conf= too \(or elements="):
        _quiet(lambda: Frame(lanes=gt.lanes, te_boxes=gt.elements.boxes, te_attr=gt.elements.attr, ll=gt.ll, lt=gt.lt,
                             **kept))
    # dataclasses.replace passes every field: there an old keyword is merged (test above), never refused.
    _same(_deprecated(lambda: dataclasses.replace(gt, lclc=gt.ll, te_conf=None), "ll="), gt)


def test_the_previous_releases_positional_order_is_a_type_error_naming_the_fields(frames):
    gt, ls_gt = frames[0], frames[2]
    e = gt.elements
    # Frame(token, lane_xyz, lane_offsets, lane_rank, lane_conf, te_boxes, te_box_rank, te_attr, te_conf, lclc, lcte)
    for args in [(gt.token, gt.lanes.xyz, gt.lanes.offsets, gt.lanes.rank, None, e.boxes, e.box_rank, e.attr, None, gt.ll,
                  gt.lt), (gt.token, gt.lanes.xyz, gt.lanes.offsets, gt.lanes.rank, None, e.boxes)]:
        with pytest.raises(TypeError, match=r"Frame\(token, lanes, lane_conf, elements, ll, lt, .*give them by keyword"):
            Frame(*args)
    # LaneSegmentFrame's first 8 fields kept their places, and the previous release had 14 in all, as now.
    s = ls_gt
    old = (s.token, s.centerline, s.left, s.right, None, s.area, s.area_category, None, e.boxes, e.box_rank, e.attr, None,
           s.ll, s.lt)
    for n in (11, 14):
        with pytest.raises(TypeError, match=r"elements= must be a TrafficElements, not ndarray; the fields are "
                                            r"LaneSegmentFrame\(token, centerline, .*area_conf, elements, ll, lt, "):
            LaneSegmentFrame(*old[:n])
    with pytest.raises(TypeError, match="left= must be a Polylines"):
        LaneSegmentFrame(s.token, s.centerline, s.left.xyz, s.right, None, s.area, s.area_category, None, s.elements, s.ll,
                         s.lt)
    # The new order by position builds the same frame.
    _same(LaneSegmentFrame(*(getattr(s, f.name) for f in dataclasses.fields(s))), s)
    _same(Frame(*(getattr(gt, f.name) for f in dataclasses.fields(gt))), gt)


def test_both_frame_kinds_take_their_shared_base_from_the_shared_module():
    assert FrameBase is base.FrameBase and TE_NAMES is base.TE_NAMES and dense is base.dense and Edges is base.Edges
    assert Frame.__bases__ == LaneSegmentFrame.__bases__ == (base.FrameBase,)
    import olv2bench.frames.lanesegment as ls_module
    assert "FrameBase" not in vars(ls_module) or ls_module.FrameBase is base.FrameBase
    assert all(getattr(base, n).__module__ == "olv2bench.frames.base" for n in ("FrameBase", "Edges", "dense"))


def test_a_stray_old_name_in_any_test_module_is_an_error(frames):
    """pyproject's filterwarnings: the warning of a renamed frame attribute is an error in a test (here as elsewhere)."""
    with pytest.raises(DeprecationWarning, match="Frame.lane_xyz is deprecated; use Frame.lanes.xyz"):
        frames[0].lane_xyz  # noqa: B018
    with pytest.raises(DeprecationWarning, match=r"LaneSegmentFrame.te_attr is deprecated"):
        frames[2].te_attr  # noqa: B018
    with pytest.raises(DeprecationWarning, match=r"Frame\(lclc=\) is deprecated; use Frame\(ll=\)"):
        dataclasses.replace(frames[0], lclc=frames[0].ll)

"""Typed frames of the lane-segment task, validated once at the boundary.

A :class:`LaneSegmentFrame` holds one frame of lane segments (a centerline
and its left and right lanelines), areas (pedestrian crossings and road
boundaries), traffic elements and the two topology matrices. Ground truth
has no ``confidence`` fields. :func:`ls_gt_frame` and :func:`ls_pred_frame`
turn the official per-frame dicts into frames with the rules and messages of
the centerline frames (both use :mod:`olv2bench.frames.fields`), and the traffic
elements carry the same fields, so the engine's traffic-element matching
reads either kind of frame.
"""

from __future__ import annotations

import dataclasses
import itertools
import operator
from typing import Any, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..constants import INT64_MAX, INT64_MIN
from ..errors import InputError
from .base import TE_NAMES, FrameBase
from .checks import MIN_POINTS_GT, MIN_POINTS_PRED
from .fields import (
    DTYPE_RANK,
    TrafficElements,
    valid_flags,
    valid_frame_dict,
    valid_instance,
    valid_items,
    valid_lane_points,
    valid_matrix,
    valid_scalar,
    valid_traffic_elements,
)
from .frame import INTERSECTION_KEY, Token, as_token, check_unique_ids
from .polylines import Polylines
from .renamed import renamed_keywords, warn_renamed  # deprecated: remove

__all__ = ["Polylines", "LaneSegmentFrame", "ls_gt_frame", "ls_pred_frame", "ls_empty_pred_frame",
           "LANE_SEGMENT_KEYS", "is_lanesegment_dict"]

#: The keys of a lane-segment frame dict.
LANE_SEGMENT_KEYS = ("lane_segment", "area", "traffic_element", "topology_lsls", "topology_lste")
#: The three polylines of a lane segment, in the order the distance reads them.
LINE_KEYS = ("centerline", "left_laneline", "right_laneline")


#: Per-frame keys that only the lane-segment task has (the centerline task has traffic elements too).
_LANESEGMENT_ONLY_KEYS = tuple(k for k in LANE_SEGMENT_KEYS if k != "traffic_element")


def is_lanesegment_dict(data: Any) -> bool:
    """Whether a per-frame dict is of the lane-segment task.

    It has ``lane_segment``, or, without the centerline task's
    ``lane_centerline``, another key only lane segments have (so that a
    frame which lost its ``lane_segment`` is told so, not that it lacks
    ``lane_centerline``).
    """
    if not isinstance(data, Mapping):
        return False
    return "lane_segment" in data or ("lane_centerline" not in data
                                      and any(k in data for k in _LANESEGMENT_ONLY_KEYS))


@renamed_keywords({"topology_lsls": "ll", "topology_lste": "lt"}, (TE_NAMES,))  # deprecated: remove
@dataclasses.dataclass(frozen=True, eq=False)
class LaneSegmentFrame(FrameBase):
    """One frame of the lane-segment task.

    Attributes
    ----------
    token : tuple of str
    centerline, left, right : Polylines
        The three lines of every lane segment (``L`` each, in list order).
    lane_conf : numpy.ndarray of float64, shape (L,), or None
    area : Polylines
        The points of every area (``A``).
    area_category : numpy.ndarray of int64, shape (A,)
        1 pedestrian crossing, 2 road boundary (others are carried, never scored).
    area_conf : numpy.ndarray of float64, shape (A,), or None
    elements : TrafficElements
        The ``T`` traffic elements, as a :class:`~olv2bench.frames.frame.Frame` holds them.
    ll : numpy.ndarray, shape (L, L)
        Lane-lane topology (the official ``topology_lsls``; TOP_ll):
        ``[i, j]``, segment j follows segment i (GT 0/1, predictions
        confidences). :attr:`topology_ll` gives it dense, as for a
        :class:`~olv2bench.frames.frame.Frame`.
    lt : numpy.ndarray, shape (L, T)
        Lane-element topology (the official ``topology_lste``; TOP_lt):
        ``[i, j]``, element j governs segment i.
    lane_ids, area_ids : tuple
        Carried, not scored (laneline types are never read).
    lane_intersection : numpy.ndarray of bool, shape (L,), or None
        Ground truth's ``is_intersection_or_connector`` flag of each segment;
        None for predictions and for GT where a segment lacks it. Only the
        intersection breakdown reads it.

    The names before this release (``topology_lsls``, ``topology_lste``,
    ``te_boxes``, ``te_box_rank``, ``te_attr``, ``te_conf``, ``te_ids``,
    ``te_category``) still read, and still construct, with a
    DeprecationWarning (:mod:`olv2bench.frames.renamed`).
    """

    token: Token
    centerline: Polylines
    left: Polylines
    right: Polylines
    lane_conf: Optional[np.ndarray]
    area: Polylines
    area_category: np.ndarray
    area_conf: Optional[np.ndarray]
    elements: TrafficElements
    ll: np.ndarray
    lt: np.ndarray
    lane_ids: Tuple[Any, ...] = ()
    area_ids: Tuple[Any, ...] = ()
    lane_intersection: Optional[np.ndarray] = None

    _LINE_FIELDS = ("centerline", "left", "right", "area")

    @property
    def num_lanes(self) -> int:
        return self.centerline.count

    @property
    def num_areas(self) -> int:
        return self.area.count

    # deprecated: remove. The names before this release, for one release (olv2bench.frames.renamed).
    @property
    def topology_lsls(self) -> np.ndarray:
        """Deprecated: ``topology_ll``."""
        warn_renamed("LaneSegmentFrame.topology_lsls", "LaneSegmentFrame.topology_ll")
        return self.topology_ll

    @property
    def topology_lste(self) -> np.ndarray:
        """Deprecated: ``topology_lt``."""
        warn_renamed("LaneSegmentFrame.topology_lste", "LaneSegmentFrame.topology_lt")
        return self.topology_lt


_XYZ = (3,)


def _finite(lines: Polylines, kind: str, what: str, token: Token) -> None:
    if np.isfinite(lines.xyz).all():
        return
    bad = ~np.isfinite(lines.xyz).all(axis=1)
    if bad.any():
        i = int(np.searchsorted(lines.offsets, np.flatnonzero(bad)[0], side="right")) - 1
        raise InputError("coordinates must be finite (found NaN or inf)", token=token, field=f"{kind}[{i}].{what}")


#: Area categories are held as int64.
_INT64_MIN, _INT64_MAX = INT64_MIN, INT64_MAX


def _category(value: Any, field: str) -> int:
    """An area category: any integer that fits int64 (only 1 and 2 are scored)."""
    arr = np.asarray(value) if not isinstance(value, (int, np.integer)) else None
    if arr is not None:
        if arr.dtype.kind not in "fiub" or arr.size != 1:
            raise InputError(f"expected one integer, got {str(value)[:100]!r}", field=field)
        value = arr.reshape(()).item()
    if isinstance(value, float) and not float(value).is_integer():
        raise InputError(f"expected an integer, got {value!r}", field=field)
    out = int(value)
    if not _INT64_MIN <= out <= _INT64_MAX:
        raise InputError(f"expected an integer category (1 pedestrian crossing, 2 road boundary), got "
                         f"{str(out)[:40]}", field=field)
    return out


_DTYPE_OF = operator.attrgetter("dtype")


def _types(values: Sequence[Any]) -> set:
    return set(map(type, values))


def _usual_confidences(values: List[Any]) -> Optional[List[float]]:
    """Confidences that are all finite Python or numpy floats, as floats (as :func:`valid_scalar` reads them); else
    None."""
    kinds = _types(values)
    if kinds != {float}:
        if not all(t is float or issubclass(t, np.floating) for t in kinds):
            return None
        values = list(map(float, values))
    if not np.isfinite(np.asarray(values, dtype=np.float64)).all():
        return None
    return values


def _usual_segments(items: Sequence[Any], min_points: int, predictions: bool) -> Optional[Tuple[List[Any], ...]]:
    """All of a frame's lane segments at once, where every one has the usual form that :func:`_build`'s per-segment
    fast path takes (a dict holding ``id``, three arrays of shape (n, 3) with n >= ``min_points`` and, predictions, a
    finite float ``confidence``): ``(centerlines, left, right, ids, confidences, flags)``. Else None: the per-segment
    loop then reads them (the same outcome, and the messages that name the field)."""
    try:
        if not items or _types(items) != {dict}:
            return None
        lines = [list(map(operator.itemgetter(key), items)) for key in LINE_KEYS]
        for given in lines:
            if _types(given) != {np.ndarray}:
                return None
            shapes = set(map(operator.attrgetter("shape"), given))
            if any(len(s) != 2 or s[1] != 3 or s[0] < min_points for s in shapes):
                return None
        ids = list(map(operator.itemgetter("id"), items))
        if not predictions:
            return lines[0], lines[1], lines[2], ids, [0.0] * len(items), list(
                map(dict.get, items, itertools.repeat(INTERSECTION_KEY)))
        conf = _usual_confidences(list(map(operator.itemgetter("confidence"), items)))
        if conf is None:
            return None
        return lines[0], lines[1], lines[2], ids, conf, []
    except KeyError:
        return None


def _usual_areas(items: Sequence[Any], min_points: int, predictions: bool) -> Optional[Tuple[List[Any], ...]]:
    """All of a frame's areas at once, where every one is a dict holding ``id``, an ``int`` ``category`` in the
    int64 range, ``points`` of shape (n, 3) (n >= ``min_points``) in a dtype of the precision ranks and, predictions,
    a finite float ``confidence``: ``(points, categories, ids, confidences)``. Else None: the per-area loop then
    reads them."""
    try:
        if not items or _types(items) != {dict}:
            return None
        points = list(map(operator.itemgetter("points"), items))
        if _types(points) != {np.ndarray} or not set(map(_DTYPE_OF, points)) <= DTYPE_RANK.keys():
            return None
        if any(len(s) != 2 or s[1] != 3 or s[0] < min_points for s in set(map(operator.attrgetter("shape"), points))):
            return None
        cats = list(map(operator.itemgetter("category"), items))
        if _types(cats) != {int} or not _INT64_MIN <= min(cats) <= max(cats) <= _INT64_MAX:
            return None
        ids = list(map(operator.itemgetter("id"), items))
        if not predictions:
            return points, cats, ids, []
        conf = _usual_confidences(list(map(operator.itemgetter("confidence"), items)))
        if conf is None:
            return None
        return points, cats, ids, conf
    except KeyError:
        return None


def _build(data: Any, token: Token, *, predictions: bool) -> LaneSegmentFrame:
    data = valid_frame_dict(data, LANE_SEGMENT_KEYS, token, predictions=predictions)
    try:
        # A one-point GT line has no Chamfer distance (the kit crashes on it).
        min_points = MIN_POINTS_PRED if predictions else MIN_POINTS_GT
        lane_keys = ("id",) + LINE_KEYS + (("confidence",) if predictions else ())
        lines: List[List[np.ndarray]] = [[], [], []]
        cl, ll, rl = lines
        lane_ids: List[Any] = []
        lane_conf: List[float] = []
        flags: List[Any] = []  # GT only: the raw flag of each segment, None where absent
        ndarray, floating = np.ndarray, np.floating
        items = valid_items(data, "lane_segment")
        bulk = _usual_segments(items, min_points, predictions)
        if bulk is not None:  # all of them taken: the loop below has none left
            for n in range(3):
                lines[n].extend(bulk[n])
            lane_ids.extend(bulk[3])
            lane_conf.extend(bulk[4])
            flags.extend(bulk[5])
            items = ()
        for i, item in enumerate(items):
            # Fast path for the usual layout (dtypes are checked below, at once);
            # anything else takes the checks that name the field.
            if type(item) is dict:
                a, b, r = item.get("centerline"), item.get("left_laneline"), item.get("right_laneline")
                conf = item.get("confidence") if predictions else 0.0
                if (type(a) is ndarray and type(b) is ndarray and type(r) is ndarray
                        and a.shape[1:] == _XYZ and b.shape[1:] == _XYZ and r.shape[1:] == _XYZ
                        and len(a) >= min_points and len(b) >= min_points and len(r) >= min_points
                        and (type(conf) is float or isinstance(conf, floating)) and "id" in item):
                    c = float(conf)
                    if c - c == 0.0:
                        cl.append(a)
                        ll.append(b)
                        rl.append(r)
                        lane_ids.append(item["id"])
                        lane_conf.append(c)
                        if not predictions:
                            flags.append(item.get(INTERSECTION_KEY))
                        continue
            field = f"lane_segment[{i}]"
            inst = valid_instance(item, field, lane_keys)
            for n, key in enumerate(LINE_KEYS):
                lines[n].append(valid_lane_points(inst[key], f"{field}.{key}", min_points))
            lane_ids.append(inst["id"])
            if predictions:
                lane_conf.append(valid_scalar(inst["confidence"], field + ".confidence"))
            else:
                flags.append(inst.get(INTERSECTION_KEY))
        intersection = None if predictions else valid_flags(flags, "lane_segment")
        for n, line_key in enumerate(LINE_KEYS):
            given = lines[n]
            if set(map(_DTYPE_OF, given)) <= DTYPE_RANK.keys():
                continue
            for i in [i for i, pts in enumerate(given) if pts.dtype not in DTYPE_RANK]:
                given[i] = valid_lane_points(given[i], f"lane_segment[{i}].{line_key}", min_points)

        area_keys = ("id", "category", "points") + (("confidence",) if predictions else ())
        area_pts: List[np.ndarray] = []
        area_cat: List[int] = []
        area_ids: List[Any] = []
        area_conf: List[float] = []
        items = valid_items(data, "area")
        usual = _usual_areas(items, min_points, predictions)
        if usual is not None:
            area_pts.extend(usual[0])
            area_cat.extend(usual[1])
            area_ids.extend(usual[2])
            area_conf.extend(usual[3])
            items = ()
        for i, item in enumerate(items):
            field = f"area[{i}]"
            inst = valid_instance(item, field, area_keys)
            area_pts.append(valid_lane_points(inst["points"], field + ".points", min_points))
            cat = inst["category"]
            area_cat.append(cat if type(cat) is int and _INT64_MIN <= cat <= _INT64_MAX else _category(cat, field + ".category"))
            area_ids.append(inst["id"])
            if predictions:
                area_conf.append(valid_scalar(inst["confidence"], field + ".confidence"))

        elements = valid_traffic_elements(data, predictions=predictions)

        if predictions:
            # Ids are unique within each kind (the official GT itself reuses
            # lane-segment ids for areas).
            for group in (("lane_segment", lane_ids), ("area", area_ids), ("traffic_element", elements.ids)):
                check_unique_ids((group,))

        L, T = len(lane_ids), elements.count
        lsls = valid_matrix(data, "topology_lsls", (L, L), binary=not predictions)
        lste = valid_matrix(data, "topology_lste", (L, T), binary=not predictions)
    except InputError as err:
        raise err.located(token=token) from None

    center, left, right = (Polylines.build(x) for x in lines)
    area = Polylines.build(area_pts)
    for poly, key in zip((center, left, right), LINE_KEYS):
        _finite(poly, "lane_segment", key, token)
    _finite(area, "area", "points", token)
    return LaneSegmentFrame(
        token=token,
        centerline=center,
        left=left,
        right=right,
        lane_conf=np.asarray(lane_conf, dtype=np.float64) if predictions else None,
        area=area,
        area_category=np.asarray(area_cat, dtype=np.int64),
        area_conf=np.asarray(area_conf, dtype=np.float64) if predictions else None,
        ll=lsls,
        lt=lste,
        lane_ids=tuple(lane_ids),
        area_ids=tuple(area_ids),
        lane_intersection=intersection,
        elements=elements,
    )


def ls_gt_frame(token: Any, annotation: Any) -> LaneSegmentFrame:
    """Validate one lane-segment ground-truth ``annotation`` dict."""
    return _build(annotation, as_token(token), predictions=False)


def ls_pred_frame(token: Any, predictions: Any) -> LaneSegmentFrame:
    """Validate one lane-segment ``predictions`` dict."""
    return _build(predictions, as_token(token), predictions=True)


def ls_empty_pred_frame(token: Token) -> LaneSegmentFrame:
    """The frame scored for a missing prediction (with ``allow_missing_frames``)."""
    return LaneSegmentFrame(
        token=token,
        centerline=Polylines.empty(),
        left=Polylines.empty(),
        right=Polylines.empty(),
        lane_conf=np.zeros(0),
        area=Polylines.empty(),
        area_category=np.zeros(0, np.int64),
        area_conf=np.zeros(0),
        ll=np.zeros((0, 0)),
        lt=np.zeros((0, 0)),
        elements=TrafficElements.empty(),
    )

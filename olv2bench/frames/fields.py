"""The per-field checks that both kinds of frame use.

:mod:`olv2bench.frames.frame` (centerline frames) and
:mod:`olv2bench.frames.lanesegment` (lane-segment frames) validate their
fields with these functions, so the two tasks share one set of rules and
messages: each raises :class:`~olv2bench.errors.InputError` naming the field.
:func:`valid_traffic_elements` reads the ``traffic_element`` list, which both
tasks have in the same form.
"""

from __future__ import annotations

import dataclasses
import itertools
import operator
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..config import NUM_ATTRIBUTES
from ..constants import INT64_MAX, INT64_MIN
from ..errors import InputError, quote

__all__ = ["DTYPE_RANK", "INTERSECTION_KEY", "RANK_DTYPE", "TrafficElements", "valid_array", "valid_attribute",
           "valid_box", "valid_flag", "valid_flags", "valid_frame_dict", "valid_instance", "valid_items",
           "valid_lane_points", "valid_matrix", "valid_scalar", "valid_traffic_elements", "usual_elements"]

#: Precision rank of a float dtype, as used to emulate the kit's scalar maths.
DTYPE_RANK = {np.dtype(np.float16): 0, np.dtype(np.float32): 1, np.dtype(np.float64): 2}
RANK_DTYPE = {0: np.float16, 1: np.float32, 2: np.float64}
#: The GT lane flag that the intersection breakdown reads.
INTERSECTION_KEY = "is_intersection_or_connector"


def valid_frame_dict(data: Any, keys: Sequence[str], token: Any, *, predictions: bool) -> Mapping[str, Any]:
    """One frame's ``annotation`` (or ``predictions``) dict, holding every key of ``keys``.

    Raises
    ------
    InputError
        Naming the frame, and the missing key.
    """
    if type(data) is not dict and not isinstance(data, Mapping):
        what = "predictions" if predictions else "annotation"
        raise InputError(f"expected the {what} dict, got {type(data).__name__}", token=token)
    for k in keys:
        if k not in data:
            raise InputError("missing", token=token, field=k)
    return data


def valid_array(value: Any, field: str, *, numeric: bool = True) -> np.ndarray:
    """``value`` as an array (of numbers, with ``numeric``); ``field`` names it in the error."""
    try:
        arr = np.asarray(value)
    except Exception as exc:  # array-likes may raise anything
        raise InputError(f"cannot be read as an array ({quote(str(exc))})", field=field) from None
    if numeric and arr.dtype.kind not in "fiub":
        raise InputError(f"expected numbers, got an array of dtype {arr.dtype}", field=field)
    return arr


def valid_scalar(value: Any, field: str) -> float:
    """One finite number (a confidence)."""
    if type(value) is float or isinstance(value, np.floating):
        out = float(value)
        if out - out == 0.0:  # finite
            return out
    arr = valid_array(value, field)
    if arr.size != 1:
        raise InputError(f"expected one number, got shape {arr.shape}", field=field)
    out = float(arr.reshape(()))
    if not np.isfinite(out):
        raise InputError(f"must be finite, got {out}", field=field)
    return out


def valid_items(container: Mapping[str, Any], key: str) -> Sequence[Any]:
    """The list (or tuple) at ``container[key]``."""
    if key not in container:
        raise InputError("missing", field=key)
    items = container[key]
    if not isinstance(items, (list, tuple)):
        raise InputError(f"expected a list, got {type(items).__name__}", field=key)
    return items


def valid_instance(item: Any, field: str, keys: Sequence[str]) -> Mapping[str, Any]:
    """One list item: a dict holding every key of ``keys``."""
    if type(item) is not dict and not isinstance(item, Mapping):
        raise InputError(f"expected a dict, got {type(item).__name__}", field=field)
    for k in keys:
        if k not in item:
            raise InputError(f"missing key {quote(k)}", field=field)
    return item


def valid_lane_points(value: Any, field: str, min_points: int) -> np.ndarray:
    """Shape and dtype of one lane (finiteness is checked per frame, at once)."""
    pts = value if type(value) is np.ndarray else valid_array(value, field)
    shape = pts.shape
    if len(shape) != 2 or shape[1] != 3 or shape[0] < min_points:
        raise InputError(
            f"expected an array of shape (n, 3) with n >= {min_points}, got shape {pts.shape}", field=field
        )
    if pts.dtype not in DTYPE_RANK:
        if pts.dtype.kind not in "fiub":
            raise InputError(f"expected numbers, got an array of dtype {pts.dtype}", field=field)
        pts = pts.astype(np.float64)
    return pts


def valid_box(value: Any, field: str) -> Tuple[np.ndarray, int]:
    """A traffic element's finite ``(2, 2)`` corners as float64, and the precision rank they came in."""
    box = valid_array(value, field)
    if box.shape != (2, 2):
        raise InputError(f"expected an array of shape (2, 2), got shape {box.shape}", field=field)
    rank = DTYPE_RANK.get(box.dtype, 2)
    box64 = box.astype(np.float64)
    if not np.isfinite(box64).all():
        raise InputError("corners must be finite (found NaN or inf)", field=field)
    return box64, rank


def valid_flag(value: Any, field: str) -> bool:
    """A lane's ``is_intersection_or_connector``: a bool, or 0 / 1."""
    if type(value) is bool:
        return value
    arr = valid_array(value, field)
    if arr.size != 1 or arr.dtype.kind not in "biu" or int(arr.reshape(())) not in (0, 1):
        raise InputError(f"expected true or false, got {value!r}"[:120], field=field)
    return bool(arr.reshape(()))


def valid_flags(flags: Sequence[Any], kind: str) -> Optional[np.ndarray]:
    """The GT lanes' ``is_intersection_or_connector`` flags (``kind[i]``'s raw flag, None where absent).

    Returns a boolean array, shape (L,), or None when some lane lacks the flag.
    """
    if not all(f is not None for f in flags):
        return None
    return np.asarray([valid_flag(f, f"{kind}[{i}].{INTERSECTION_KEY}") for i, f in enumerate(flags)], dtype=bool)


def valid_attribute(value: Any, field: str) -> int:
    """A traffic element's attribute code: one integer that fits int64."""
    arr = valid_array(value, field)
    if arr.size != 1:
        raise InputError(f"expected one integer, got shape {arr.shape}", field=field)
    a = arr.reshape(())
    if arr.dtype.kind not in "biuf" or not np.isfinite(float(a)) or float(a) != int(a) \
            or not INT64_MIN <= int(a) <= INT64_MAX:
        raise InputError(f"expected an integer attribute code (0..{NUM_ATTRIBUTES - 1}), got {quote(a)}", field=field)
    # A code outside 0..12 matches no attribute class, as in the kit (frames.rules counts and warns).
    return int(a)


def valid_matrix(container: Mapping[str, Any], key: str, shape: Tuple[int, int], *, binary: bool) -> np.ndarray:
    """The finite topology matrix at ``container[key]``, of ``shape`` (0 / 1 only with ``binary``)."""
    if key not in container:
        raise InputError("missing", field=key)
    mat = valid_array(container[key], key)
    if mat.size == 0 and 0 in shape:
        return np.zeros(shape, dtype=np.float64)
    if mat.shape != shape:
        raise InputError(f"expected shape {shape}, got {mat.shape}", field=key)
    if mat.dtype.kind != "f":
        mat = mat.astype(np.float64)
    if not np.isfinite(mat).all():
        raise InputError("entries must be finite (found NaN or inf)", field=key)
    if binary and not ((mat == 0.0) | (mat == 1.0)).all():
        raise InputError("ground-truth topology must hold only 0 and 1", field=key)
    return mat


@dataclasses.dataclass(frozen=True, eq=False)
class TrafficElements:
    """The validated traffic elements of one frame, as both frame kinds hold them.

    Attributes
    ----------
    boxes : numpy.ndarray of float64, shape (T, 2, 2)
    box_rank : numpy.ndarray of int8, shape (T,)
    attr : numpy.ndarray of int64, shape (T,)
    conf : numpy.ndarray of float64, shape (T,), or None
        None for ground truth.
    ids, category : tuple
        Carried, not scored.
    """

    boxes: np.ndarray
    box_rank: np.ndarray
    attr: np.ndarray
    conf: Optional[np.ndarray]
    ids: Tuple[Any, ...] = ()
    category: Tuple[Any, ...] = ()

    @property
    def count(self) -> int:
        return len(self.attr)

    @staticmethod
    def empty() -> "TrafficElements":
        """No elements, with (empty) confidences: the elements of a missing prediction."""
        return TrafficElements(np.zeros((0, 2, 2)), np.zeros(0, np.int8), np.zeros(0, np.int64), np.zeros(0))

    def frame_fields(self) -> Dict[str, Any]:
        """The ``te_*`` keyword arguments the frames took before this release (deprecated: give ``elements=``)."""
        return {"te_boxes": self.boxes, "te_box_rank": self.box_rank, "te_attr": self.attr, "te_conf": self.conf,
                "te_ids": self.ids, "te_category": self.category}


#: Every int of at most this magnitude is a float64 exactly (as :func:`valid_attribute` requires).
_EXACT_INT = 1 << 53


def _usual_elements(elements: Sequence[Any], predictions: bool) -> Optional[Tuple[Any, list, list, list, list, list]]:
    """All of a frame's traffic elements at once, where every one is a dict holding ``id``, a finite
    float ``points`` array of shape (2, 2), an int ``attribute`` of at most 2**53 and (predictions) a
    finite float ``confidence``, else None: the per-element checks then read them. Gives what
    :func:`valid_box`, :func:`valid_attribute` and :func:`valid_scalar` give for these."""
    try:
        if not elements or set(map(type, elements)) != {dict}:
            return None
        points = list(map(operator.itemgetter("points"), elements))
        attrs = list(map(operator.itemgetter("attribute"), elements))
        ids = list(map(operator.itemgetter("id"), elements))
        dtypes = list(map(operator.attrgetter("dtype"), points)) if set(map(type, points)) == {np.ndarray} else None
        if dtypes is None or not set(dtypes) <= DTYPE_RANK.keys() or set(map(type, attrs)) != {int}:
            return None
        if set(map(operator.attrgetter("shape"), points)) != {(2, 2)}:
            return None
        boxes = np.stack(points).astype(np.float64)
        if not np.isfinite(boxes).all() or not -_EXACT_INT <= min(attrs) <= max(attrs) <= _EXACT_INT:
            return None
        conf: list = []
        if predictions:
            conf = list(map(operator.itemgetter("confidence"), elements))
            if set(map(type, conf)) != {float} or not np.isfinite(np.asarray(conf, dtype=np.float64)).all():
                return None
        cats = list(map(dict.get, elements, itertools.repeat("category")))
        return boxes, list(map(DTYPE_RANK.__getitem__, dtypes)), attrs, ids, conf, cats
    except KeyError:
        return None


def usual_elements(elements: Sequence[Any], predictions: bool) -> Optional[Tuple[Any, list, list, list, list, list]]:
    """Traffic elements of the usual form read all at once (see :func:`_usual_elements`), else None: for a reader of
    many frames' elements together (:func:`~olv2bench.frames.frame.usual_frames`)."""
    return _usual_elements(elements, predictions)


def valid_traffic_elements(data: Mapping[str, Any], *, predictions: bool) -> TrafficElements:
    """The ``traffic_element`` list of a frame dict, checked item by item.

    Raises
    ------
    InputError
        Naming the field (``traffic_element[i].points``, ...); the caller adds the frame.
    """
    keys = ("id", "attribute", "points") + (("confidence",) if predictions else ())
    boxes: List[np.ndarray] = []
    ranks: List[int] = []
    attrs: List[int] = []
    ids: List[Any] = []
    conf: List[float] = []
    cats: List[Any] = []
    elements: Sequence[Any] = valid_items(data, "traffic_element")
    usual = _usual_elements(elements, predictions)
    if usual is not None:  # every element of the usual form: checked at once, with the same outcome
        boxes, ranks, attrs, ids, conf, cats = usual
        elements = ()
    for i, item in enumerate(elements):
        field = f"traffic_element[{i}]"
        inst = valid_instance(item, field, keys)
        box, rank = valid_box(inst["points"], field + ".points")
        boxes.append(box)
        ranks.append(rank)
        attrs.append(valid_attribute(inst["attribute"], field + ".attribute"))
        ids.append(inst["id"])
        cats.append(inst.get("category"))
        if predictions:
            conf.append(valid_scalar(inst["confidence"], field + ".confidence"))
    return TrafficElements(
        boxes=np.asarray(boxes, dtype=np.float64).reshape(len(boxes), 2, 2),
        box_rank=np.asarray(ranks, dtype=np.int8),
        attr=np.asarray(attrs, dtype=np.int64),
        conf=np.asarray(conf, dtype=np.float64) if predictions else None,
        ids=tuple(ids),
        category=tuple(cats),
    )

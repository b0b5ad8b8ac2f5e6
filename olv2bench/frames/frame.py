"""Typed frames, validated once at the boundary.

A :class:`Frame` holds one frame of ground truth (``confidence`` fields are
``None``) or of predictions. :func:`gt_frame` and :func:`pred_frame` turn the
official per-frame dicts (``annotation`` and ``predictions``) into frames and
raise :class:`~olv2bench.errors.InputError` naming the field on bad input.
Arrays may be numpy arrays or anything ``numpy.asarray`` accepts (CPU torch
tensors included); torch is never imported.
"""

from __future__ import annotations

import dataclasses
import itertools
import operator
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..constants import MAX_TOKEN_CHARS
from ..errors import InputError, quote
from .base import TE_NAMES, Edges, FrameBase, dense
from .checks import MIN_POINTS_GT, MIN_POINTS_PRED, lane_problem
from .fields import (
    DTYPE_RANK,
    INTERSECTION_KEY,
    RANK_DTYPE,
    TrafficElements,
    usual_elements,
    valid_flags,
    valid_frame_dict,
    valid_instance,
    valid_items,
    valid_lane_points,
    valid_matrix,
    valid_scalar,
    valid_traffic_elements,
)
from .polylines import Polylines
from .renamed import Group, renamed_keywords, warn_renamed  # deprecated: remove

__all__ = ["Token", "Frame", "FrameBase", "Edges", "dense", "gt_frame", "pred_frame", "empty_pred_frame", "as_token",
           "usual_frames"]

Token = Tuple[str, str, str]


def narrowest_rank(values: Any) -> int:
    """The narrowest float rank (0 float16, 1 float32, 2 float64) holding every value exactly.

    An empty array gets float32.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return 1
    for rank in (0, 1):
        with np.errstate(over="ignore"):
            if np.array_equal(v.astype(RANK_DTYPE[rank]).astype(np.float64), v):
                return rank
    return 2

_FRAME_KEYS = ("lane_centerline", "traffic_element", "topology_lclc", "topology_lcte")


@renamed_keywords({"lclc": "ll", "lcte": "lt"}, (  # deprecated: remove
    Group("lanes", {"lane_xyz": "xyz", "lane_offsets": "offsets", "lane_rank": "rank"}, Polylines), TE_NAMES))
@dataclasses.dataclass(frozen=True, eq=False)
class Frame(FrameBase):
    """One frame of lanes, traffic elements and topology.

    Attributes
    ----------
    token : tuple of str
        ``(split, segment_id, timestamp)``.
    lanes : Polylines
        The points of every lane (``L`` lines; metres, ego frame), in the
        widest dtype the frame's lanes came in (upcasts are exact), and the
        precision each lane was given in.
    lane_conf : numpy.ndarray of float64, shape (L,), or None
        Lane confidences (None for ground truth).
    elements : TrafficElements
        The ``T`` traffic elements: corners ``[[x1, y1], [x2, y2]]`` in
        pixels (``boxes``) and the precision each came in (``box_rank``),
        attribute codes (``attr``: 0..12, or any other integer, which matches
        no attribute class, as in the kit; counted by :mod:`.rules`),
        confidences (``conf``, None for ground truth), ``ids`` and
        ``category`` (carried, not scored).
    ll : numpy.ndarray of shape (L, L), or Edges
        Lane-lane topology (the official ``topology_lclc``; TOP_ll), dense
        (any float dtype) or as sparse edges; :attr:`topology_ll` gives it dense.
    lt : numpy.ndarray of shape (L, T), or Edges
        Lane-element topology (the official ``topology_lcte``; TOP_lt);
        :attr:`topology_lt` gives it dense.
    lane_ids : tuple
        Carried, not scored.
    lane_intersection : numpy.ndarray of bool, shape (L,), or None
        Ground truth's ``is_intersection_or_connector`` flag of each lane;
        None when some lane does not carry it (and always for predictions).
        Only the intersection breakdown reads it.

    The names before this release (``lane_xyz``, ``lane_offsets``,
    ``lane_rank``, ``lclc``, ``lcte``, ``topology_lclc``, ``topology_lcte``,
    ``te_boxes``, ``te_box_rank``, ``te_attr``, ``te_conf``, ``te_ids``,
    ``te_category``) still read, and still construct, with a
    DeprecationWarning (:mod:`olv2bench.frames.renamed`).
    """

    token: Token
    lanes: Polylines
    lane_conf: Optional[np.ndarray]
    elements: TrafficElements
    ll: Any
    lt: Any
    lane_ids: Tuple[Any, ...] = ()
    lane_intersection: Optional[np.ndarray] = None

    _LINE_FIELDS = ("lanes",)

    @property
    def num_lanes(self) -> int:
        return self.lanes.count

    @property
    def lane_points(self) -> Tuple[np.ndarray, ...]:
        """Each lane's points in the dtype it was given in (exact: upcasts are exact)."""
        return tuple(map(self.lanes.line, range(self.num_lanes)))

    @property
    def confidences(self) -> Tuple[np.ndarray, np.ndarray]:
        """``(lane_conf, te_conf)`` of a prediction frame, shapes ``(L,)`` and ``(T,)``.

        Raises
        ------
        ValueError
            On a ground-truth frame (it has no confidences).
        """
        te_conf = self.elements.conf
        if self.lane_conf is None or te_conf is None:
            raise ValueError(f"frame {'/'.join(self.token)} is ground truth: it has no confidences")
        return self.lane_conf, te_conf

    # deprecated: remove. The names before this release, for one release (olv2bench.frames.renamed).
    @property
    def lane_xyz(self) -> np.ndarray:
        """Deprecated: ``lanes.xyz``."""
        warn_renamed("Frame.lane_xyz", "Frame.lanes.xyz")
        return self.lanes.xyz

    @property
    def lane_offsets(self) -> np.ndarray:
        """Deprecated: ``lanes.offsets``."""
        warn_renamed("Frame.lane_offsets", "Frame.lanes.offsets")
        return self.lanes.offsets

    @property
    def lane_rank(self) -> np.ndarray:
        """Deprecated: ``lanes.rank``."""
        warn_renamed("Frame.lane_rank", "Frame.lanes.rank")
        return self.lanes.rank

    @property
    def lclc(self) -> Any:
        """Deprecated: ``ll``."""
        warn_renamed("Frame.lclc", "Frame.ll")
        return self.ll

    @property
    def lcte(self) -> Any:
        """Deprecated: ``lt``."""
        warn_renamed("Frame.lcte", "Frame.lt")
        return self.lt

    @property
    def topology_lclc(self) -> np.ndarray:
        """Deprecated: ``topology_ll``."""
        warn_renamed("Frame.topology_lclc", "Frame.topology_ll")
        return self.topology_ll

    @property
    def topology_lcte(self) -> np.ndarray:
        """Deprecated: ``topology_lt``."""
        warn_renamed("Frame.topology_lcte", "Frame.topology_lt")
        return self.topology_lt


def as_token(token: Any, *, source: Optional[str] = None) -> Token:
    """Normalise a frame token to a tuple of three strings."""
    if isinstance(token, (tuple, list)) and len(token) == 3 and all(
        isinstance(t, (str, int, np.integer, np.str_)) for t in token
    ):
        out = tuple(str(t) for t in token)
        if max(len(t) for t in out) > MAX_TOKEN_CHARS:
            raise InputError(f"a frame token part may have at most {MAX_TOKEN_CHARS} characters", source=source)
        return out  # type: ignore[return-value]
    raise InputError(
        f"a frame token must be (split, segment_id, timestamp), got {quote(token)}", source=source
    )


def _types(values: Sequence[Any]) -> set:
    return set(map(type, values))


def _usual_lanes(lanes: Sequence[Any], min_points: int, predictions: bool) -> Optional[Tuple[list, list, list, list]]:
    """All of a frame's lanes at once, where every one has the usual form that :func:`_build`'s per-lane
    fast path takes (a dict holding ``id``, float ``points`` of shape (n, 3), n >= ``min_points``,
    and a finite float ``confidence`` for predictions), else None: the per-lane checks then read them
    (the same outcome, and the messages that name the field)."""
    try:
        if not lanes or _types(lanes) != {dict}:
            return None
        points = list(map(operator.itemgetter("points"), lanes))
        ids = list(map(operator.itemgetter("id"), lanes))
        if _types(points) != {np.ndarray} or not set(map(operator.attrgetter("dtype"), points)) <= DTYPE_RANK.keys():
            return None
        shapes = set(map(operator.attrgetter("shape"), points))
        if any(len(s) != 2 or s[1] != 3 or s[0] < min_points for s in shapes):
            return None
        if not predictions:
            return points, ids, [], list(map(dict.get, lanes, itertools.repeat(INTERSECTION_KEY)))
        conf = list(map(operator.itemgetter("confidence"), lanes))
        kinds = _types(conf)
        if kinds != {float}:  # numpy's floats among them (np.float32 confidences) are taken as the per-lane path takes them
            if not all(issubclass(t, np.floating) or t is float for t in kinds):
                return None
            conf = list(map(float, conf))
        if not np.isfinite(np.asarray(conf, dtype=np.float64)).all():
            return None
        return points, ids, conf, []
    except KeyError:
        return None


def _build(data: Any, token: Token, *, predictions: bool) -> Frame:
    data = valid_frame_dict(data, _FRAME_KEYS, token, predictions=predictions)
    try:
        lane_keys = ("id", "points", "confidence") if predictions else ("id", "points")

        lanes = valid_items(data, "lane_centerline")
        lane_points, lane_ids, lane_conf = [], [], []
        flags: List[Any] = []  # GT only: the raw flag of each lane, None where absent
        # A one-point GT lane has no Chamfer distance (the kit crashes on it).
        min_points = MIN_POINTS_PRED if predictions else MIN_POINTS_GT
        bulk = _usual_lanes(lanes, min_points, predictions)
        if bulk is not None:  # all of them taken: the loop below has none left
            lane_points.extend(bulk[0])
            lane_ids.extend(bulk[1])
            lane_conf.extend(bulk[2])
            flags.extend(bulk[3])
            lanes = ()
        for i, item in enumerate(lanes):
            # Fast path for the usual shapes; anything else takes the checks
            # below, which name the field in their message.
            pts = item.get("points") if type(item) is dict else None
            if (type(pts) is np.ndarray and pts.ndim == 2 and pts.shape[1] == 3 and pts.shape[0] >= min_points
                    and pts.dtype in DTYPE_RANK and "id" in item):
                conf = item.get("confidence") if predictions else 0.0
                if type(conf) is float or isinstance(conf, np.floating):
                    c = float(conf)
                    if c - c == 0.0:
                        lane_points.append(pts)
                        lane_ids.append(item["id"])
                        if predictions:
                            lane_conf.append(c)
                        else:
                            flags.append(item.get(INTERSECTION_KEY))
                        continue
            field = f"lane_centerline[{i}]"
            inst = valid_instance(item, field, lane_keys)
            lane_points.append(valid_lane_points(inst["points"], field + ".points", min_points))
            lane_ids.append(inst["id"])
            if predictions:
                lane_conf.append(valid_scalar(inst["confidence"], field + ".confidence"))
            else:
                flags.append(inst.get(INTERSECTION_KEY))
        intersection = None if predictions else valid_flags(flags, "lane_centerline")

        elements = valid_traffic_elements(data, predictions=predictions)

        if predictions:  # one namespace for lanes and elements, as the kit's check has it
            check_unique_ids((("lane_centerline", lane_ids), ("traffic_element", elements.ids)))

        L, T = len(lane_points), elements.count
        lclc = valid_matrix(data, "topology_lclc", (L, L), binary=not predictions)
        lcte = valid_matrix(data, "topology_lcte", (L, T), binary=not predictions)
    except InputError as err:
        raise err.located(token=token) from None

    offsets = np.zeros(len(lane_points) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(list(map(len, lane_points)))
    xyz = np.concatenate(lane_points) if lane_points else np.zeros((0, 3))
    lane_rank = np.asarray(list(map(DTYPE_RANK.__getitem__, map(operator.attrgetter("dtype"), lane_points))),
                           dtype=np.int8)
    problem = lane_problem(xyz, offsets, lane_rank, MIN_POINTS_PRED if predictions else MIN_POINTS_GT)
    if problem:
        raise InputError(problem[1], token=token, field=f"lane_centerline[{problem[0]}].points")
    return Frame(
        token=token,
        lanes=Polylines(xyz, offsets, lane_rank),
        lane_conf=np.asarray(lane_conf, dtype=np.float64) if predictions else None,
        ll=lclc,
        lt=lcte,
        lane_ids=tuple(lane_ids),
        lane_intersection=intersection,
        elements=elements,
    )


def check_unique_ids(groups: Sequence[Tuple[str, Sequence[Any]]]) -> None:
    """Refuse an id used twice among ``groups``, ``(kind, ids)`` pairs that share one namespace.

    Raises
    ------
    InputError
        Naming the second use (``kind[i].id``) and the first.
    """
    try:
        if len({ident for _, ids in groups for ident in ids}) == sum(len(ids) for _, ids in groups):
            return
    except TypeError:  # unhashable ids: checked one by one
        pass
    seen: Dict[Any, str] = {}
    for kind, ids in groups:
        for i, ident in enumerate(ids):
            key = _hashable(ident)
            if key in seen:
                raise InputError(f"id {quote(ident)} is used twice in this frame (also at {seen[key]})",
                                 field=f"{kind}[{i}].id")
            seen[key] = f"{kind}[{i}]"


def _hashable(ident: Any) -> Any:
    if type(ident) is int or type(ident) is str:
        return ident
    try:
        hash(ident)
        return ident.item() if isinstance(ident, np.generic) else ident
    except TypeError:
        return repr(ident)


def gt_frame(token: Any, annotation: Any) -> Frame:
    """Validate one ground-truth ``annotation`` dict into a :class:`Frame`."""
    return _build(annotation, as_token(token), predictions=False)


def pred_frame(token: Any, predictions: Any) -> Frame:
    """Validate one ``predictions`` dict into a :class:`Frame`."""
    return _build(predictions, as_token(token), predictions=True)


def empty_pred_frame(token: Token) -> Frame:
    """The frame scored for a missing prediction (with ``allow_missing_frames``)."""
    return Frame(
        token=token,
        lanes=Polylines.empty(),
        lane_conf=np.zeros(0),
        ll=np.zeros((0, 0)),
        lt=np.zeros((0, 0)),
        elements=TrafficElements.empty(),
    )


def usual_frames(entries: Mapping[Any, Any], key: str, *, predictions: bool) -> Optional[Dict[Token, Frame]]:
    """Every frame of ``{token: {key: frame dict}}`` at once, where all of them have the usual form, else None.

    The usual form is what :func:`_build`'s bulk readers (:func:`_usual_lanes`,
    :func:`~olv2bench.frames.fields.usual_elements`) take, in every frame, with
    one lane dtype in each chunk of :data:`_CHUNK_FRAMES` frames: dicts and
    lists of their exact types, and every lane, element, id and matrix
    accepted by the rules. Their checks run once over a chunk's lanes and
    elements together (one ``map`` over 13,000 lanes, where ``_build`` makes
    one over 200 for each frame), the per-frame rules (ids, matrices, GT
    flags) by the same functions :func:`_build` calls. The frames are equal,
    field by field (dtypes, shapes, values, types), to what ``_frames`` builds
    one at a time; their lane and element arrays are slices of arrays shared
    by the frames of a chunk. None for anything else, and on any refusal: the
    frames are then built one at a time, which names the first problem in file
    order.
    """
    try:
        return _usual_frames(entries, key, predictions)
    except InputError:
        return None


def _usual_frames(entries: Mapping[Any, Any], key: str, predictions: bool) -> Optional[Dict[Token, Frame]]:
    if type(entries) is not dict or not entries:
        return None
    tokens: List[Token] = []
    datas: List[Dict[str, Any]] = []
    for raw, entry in entries.items():
        if type(entry) is not dict or key not in entry:
            return None
        data = entry[key]
        if type(data) is not dict or not all(k in data for k in _FRAME_KEYS):
            return None
        tokens.append(as_token(raw))
        datas.append(data)
    if len(set(tokens)) != len(tokens):
        return None
    frames: Dict[Token, Frame] = {}
    for start in range(0, len(tokens), _CHUNK_FRAMES):
        chunk = _usual_chunk(tokens[start:start + _CHUNK_FRAMES], datas[start:start + _CHUNK_FRAMES], predictions)
        if chunk is None:
            return None
        frames.update(chunk)
    return frames


#: Frames read together by :func:`usual_frames`: at validation scale (200 lanes a frame) 64 took 1.7 s, 256 1.8 s,
#: all 4,800 at once 1.7-2.3 s, one at a time 3.0 s (longer lists leave the CPU's caches).
_CHUNK_FRAMES = 64


def _usual_chunk(tokens: List[Token], datas: List[Dict[str, Any]], predictions: bool) -> Optional[Dict[Token, Frame]]:
    lane_lists = list(map(operator.itemgetter("lane_centerline"), datas))
    element_lists = list(map(operator.itemgetter("traffic_element"), datas))
    if _types(lane_lists) != {list} or _types(element_lists) != {list}:
        return None
    lane_ends = list(itertools.accumulate(map(len, lane_lists), initial=0))
    lanes = list(itertools.chain.from_iterable(lane_lists))
    min_points = MIN_POINTS_PRED if predictions else MIN_POINTS_GT
    if lanes:
        bulk = _usual_lanes(lanes, min_points, predictions)
        if bulk is None:
            return None
        points, lane_ids, conf, flags = bulk
        dtypes = set(map(operator.attrgetter("dtype"), points))
        if len(dtypes) != 1:  # np.concatenate would widen each frame to its own lanes' widest dtype
            return None
        (dtype,) = dtypes
        counts = np.fromiter(map(len, points), dtype=np.int64, count=len(points))
        point_ends = np.zeros(len(points) + 1, dtype=np.int64)
        np.cumsum(counts, out=point_ends[1:])
        starts = point_ends.tolist()
        xyz_all = np.concatenate(points)
        rank_all = np.full(len(points), DTYPE_RANK[dtype], dtype=np.int8)
        if lane_problem(xyz_all, point_ends, rank_all, MIN_POINTS_PRED if predictions else MIN_POINTS_GT):
            return None
        conf_all = np.asarray(conf, dtype=np.float64)
    else:
        lane_ids, flags, point_ends, starts = [], [], np.zeros(1, dtype=np.int64), [0]
    element_ends = list(itertools.accumulate(map(len, element_lists), initial=0))
    elements = list(itertools.chain.from_iterable(element_lists))
    if elements:
        found = usual_elements(elements, predictions)
        if found is None:
            return None
        boxes, box_ranks, attrs, te_ids, te_conf, cats = found
        boxes_all = np.asarray(boxes, dtype=np.float64).reshape(len(boxes), 2, 2)
        box_rank_all = np.asarray(box_ranks, dtype=np.int8)
        attr_all = np.asarray(attrs, dtype=np.int64)
        te_conf_all = np.asarray(te_conf, dtype=np.float64)
    else:
        te_ids, cats = [], []
        empty = TrafficElements.empty()
        boxes_all, box_rank_all, attr_all, te_conf_all = empty.boxes, empty.box_rank, empty.attr, np.zeros(0)
    frames: Dict[Token, Frame] = {}
    for i, (token, data) in enumerate(zip(tokens, datas)):
        a, b = lane_ends[i], lane_ends[i + 1]
        c, d = element_ends[i], element_ends[i + 1]
        ids = tuple(lane_ids[a:b])
        element_ids = tuple(te_ids[c:d])
        if predictions:
            check_unique_ids((("lane_centerline", ids), ("traffic_element", element_ids)))
        L, T = b - a, d - c
        ll = valid_matrix(data, "topology_lclc", (L, L), binary=not predictions)
        lt = valid_matrix(data, "topology_lcte", (L, T), binary=not predictions)
        if L:
            p, q = starts[a], starts[b]
            xyz = xyz_all[p:q]
            offsets = point_ends[a:b + 1] - p
            lane_rank = rank_all[a:b]
        else:  # as _build has it for a frame without lanes
            xyz, offsets, lane_rank = np.zeros((0, 3)), np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int8)
        frames[token] = Frame(
            token=token,
            lanes=Polylines(xyz, offsets, lane_rank),
            lane_conf=(conf_all[a:b] if L else np.zeros(0)) if predictions else None,
            elements=TrafficElements(boxes_all[c:d], box_rank_all[c:d], attr_all[c:d],
                                     te_conf_all[c:d] if predictions else None, element_ids, tuple(cats[c:d])),
            ll=ll,
            lt=lt,
            lane_ids=ids,
            lane_intersection=None if predictions else valid_flags(flags[a:b], "lane_centerline"),
        )
    return frames

"""Per-frame evidence as plain arrays, and back, checked: the one format of the score cache and of shards.

:func:`evidence_arrays` lays the evidence of frames (either task, with the
evidence of their breakdown parts) out as flat arrays (every frame's values
concatenated, with per-frame counts); :func:`read_evidence` reads them back
from a :class:`~olv2bench.io.checked_npz.CheckedNpz` and checks everything that
can be checked without the frames themselves:

* dtypes and shapes (each member sized from the counts before it is decompressed);
* counts that agree (per-frame counts summing to the arrays' lengths, the
  attribute counts summing to the element count, parts of the same frames);
* indices within range: a true positive's match names a GT item of its own
  frame, no GT item matched twice at one threshold, no more attribute-filtered
  matches of an attribute (areas: of a category) than the frame's GT holds,
  attribute counts within the element counts (a code outside 0..12 is in no class);
* flags that are booleans, TOP sums within ``[0, vertices]``, F-score counts
  that do not exceed what they count.

It cannot prove the evidence true: a consistent forgery (say, lanes marked
matched to GT lanes that they do not match) passes. Evidence from a stranger is
as trustworthy as its sender.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..constants import AREA_CATEGORIES, AREA_THRESHOLDS_M, NUM_ATTRIBUTES, Protocol
from ..errors import InputError
from ..io.checked_npz import CheckedNpz
from .evidence import FrameEvidence
from .fscore import FScoreCounts
from .lanesegment_eval import LaneSegmentEvidence
from .top import FrameTop, TopTerm

__all__ = ["evidence_arrays", "read_evidence", "evidence_members", "read_header", "MAX_THRESHOLDS",
           "FRAME_EVIDENCE_MEMBERS", "LANESEGMENT_EVIDENCE_MEMBERS", "frame_evidence_arrays",
           "lanesegment_evidence_arrays", "read_frame_evidence", "read_lanesegment_evidence"]

#: Most matching thresholds an evidence file may hold (the benchmark uses three).
MAX_THRESHOLDS = 64
_ORDER = (Protocol.V1_0, Protocol.V1_1)
_COMMON = ("n_gt_lanes", "n_gt_te", "lane_n", "te_n", "lane_conf", "te_conf", "te_attr", "te_tp", "te_match",
           "te_tp_attr", "gt_attr_counts", "te_overflow", "top", "lane_tp", "lane_match")
#: The members of :class:`~olv2bench.metrics.evidence.FrameEvidence` arrays (:func:`frame_evidence_arrays`).
FRAME_EVIDENCE_MEMBERS = _COMMON + ("fscore",)
#: The members of :class:`~olv2bench.metrics.lanesegment_eval.LaneSegmentEvidence` arrays
#: (:func:`lanesegment_evidence_arrays`).
LANESEGMENT_EVIDENCE_MEMBERS = _COMMON + ("area_n", "area_conf", "area_category", "area_tp", "gt_area_counts")


def _codec(task: Any) -> Any:
    """The evidence codec of a task's spec (:attr:`~olv2bench.tasks.TaskSpec.evidence_codec`), or ValueError."""
    codec = getattr(task, "evidence_codec", None)
    if codec is None:
        raise ValueError(f"the {getattr(task, 'name', task)} task has no evidence codec: its evidence cannot be "
                         "saved as arrays")
    return codec


def evidence_members(task: Any, prefix: str = "", header: bool = True) -> Tuple[str, ...]:
    """The member names :func:`evidence_arrays` may write for ``task`` (a :class:`~olv2bench.tasks.TaskSpec`
    with an evidence codec; ``header``: with ``task``, ``tokens``, ``protocols``)."""
    own = tuple(_codec(task).members)
    return (("task", "tokens", "protocols") if header else ()) + tuple(prefix + n for n in own)


def _cat(xs: Sequence[np.ndarray], shape: Tuple[int, ...], dtype: Any) -> np.ndarray:
    return np.concatenate([np.asarray(x, dtype=dtype) for x in xs], axis=-1) if len(xs) else np.zeros(shape, dtype)


def evidence_arrays(evidence: Sequence[Any], prefix: str = "", *, header: bool = True,
                    protocols: Optional[Sequence[Protocol]] = None, task: Any = None,
                    n_thresholds: int = 3) -> Dict[str, np.ndarray]:
    """The arrays of the evidence of frames (in order) of ``task``; names carry ``prefix``.

    ``task`` is the task's :class:`~olv2bench.tasks.TaskSpec`: its
    :attr:`~olv2bench.tasks.TaskSpec.evidence_codec` lays the evidence out.
    ``header`` adds ``task`` (the task's name), ``tokens`` and ``protocols``
    (unprefixed). ``protocols`` defaults to the evidence's own (needed where
    there is none); ``n_thresholds`` is the lane thresholds' count then.

    Raises
    ------
    ValueError
        The task has no evidence codec.
    """
    codec = _codec(task)
    found = [p for p in _ORDER if evidence and p in getattr(evidence[0], "top", {})]
    protos = list(protocols) if protocols is not None else found
    out: Dict[str, np.ndarray] = {}
    if header:
        out["task"] = np.array(task.name)
        out["tokens"] = np.array([list(e.token) for e in evidence], dtype=str).reshape(-1, 3)
        out["protocols"] = np.array([p.value for p in protos], dtype=str)
    arrays = codec.encode(evidence, protos, n_thresholds)
    out.update({prefix + k: v for k, v in arrays.items()})
    return out


def frame_evidence_arrays(evidence: Sequence[FrameEvidence], protocols: Sequence[Protocol],
                          n_thresholds: int) -> Dict[str, np.ndarray]:
    """The arrays of :class:`~olv2bench.metrics.evidence.FrameEvidence` (:data:`FRAME_EVIDENCE_MEMBERS`)."""
    return _arrays(evidence, protocols, n_thresholds, per_protocol_lanes=False)


def lanesegment_evidence_arrays(evidence: Sequence[LaneSegmentEvidence], protocols: Sequence[Protocol],
                                n_thresholds: int) -> Dict[str, np.ndarray]:
    """The arrays of :class:`~olv2bench.metrics.lanesegment_eval.LaneSegmentEvidence`
    (:data:`LANESEGMENT_EVIDENCE_MEMBERS`)."""
    return _arrays(evidence, protocols, n_thresholds, per_protocol_lanes=True)


def _arrays(evidence: Sequence[Any], protos: Sequence[Protocol], n_thresholds: int, *,
            per_protocol_lanes: bool) -> Dict[str, np.ndarray]:
    """The evidence's arrays (no header, no prefix); ``per_protocol_lanes``: lane-segment evidence."""
    ls = per_protocol_lanes
    F = len(evidence)
    top = np.zeros((F, len(protos), 2, 3))
    for f, e in enumerate(evidence):
        for k, p in enumerate(protos):
            top[f, k] = np.array(e.top[p], dtype=np.float64)
    arrays: Dict[str, np.ndarray] = dict(
        n_gt_lanes=np.array([e.n_gt_lanes for e in evidence], dtype=np.int64),
        n_gt_te=np.array([e.n_gt_te for e in evidence], dtype=np.int64),
        lane_n=np.array([len(e.lane_conf) for e in evidence], dtype=np.int64),
        te_n=np.array([len(e.te_conf) for e in evidence], dtype=np.int64),
        lane_conf=_cat([e.lane_conf for e in evidence], (0,), np.float64),
        te_conf=_cat([e.te_conf for e in evidence], (0,), np.float64),
        te_attr=_cat([e.te_attr for e in evidence], (0,), np.int64),
        te_tp=_cat([e.te_tp for e in evidence], (0,), bool),
        te_match=_cat([e.te_match for e in evidence], (0,), np.int64),
        te_tp_attr=_cat([e.te_tp_attr for e in evidence], (0,), bool),
        gt_attr_counts=np.array([e.gt_attr_counts for e in evidence], dtype=np.int64).reshape(F, NUM_ATTRIBUTES),
        te_overflow=np.array([e.te_overflow for e in evidence], dtype=np.int64),
        top=top,
    )
    if not ls:
        n_t = evidence[0].lane_tp.shape[0] if evidence else n_thresholds
        arrays["lane_tp"] = _cat([e.lane_tp for e in evidence], (n_t, 0), bool)
        arrays["lane_match"] = _cat([e.lane_match for e in evidence], (n_t, 0), np.int64)
        fscores = [dataclasses.astuple(e.fscore) for e in evidence if e.fscore is not None]
        if evidence and len(fscores) == len(evidence):
            arrays["fscore"] = np.array(fscores, dtype=np.int64)
    else:
        n_t = evidence[0].lane_tp[protos[0]].shape[0] if evidence and protos else n_thresholds

        def per_proto(key: str, dt: Any, rows: int) -> np.ndarray:
            if not protos:
                return np.zeros((0, rows, sum(len(e.area_conf if key == "area_tp" else e.lane_conf)
                                              for e in evidence)), dt)
            return np.stack([_cat([getattr(e, key)[p] for e in evidence], (rows, 0), dt) for p in protos])

        arrays.update(
            lane_tp=per_proto("lane_tp", bool, n_t),
            lane_match=per_proto("lane_match", np.int64, n_t),
            area_n=np.array([len(e.area_conf) for e in evidence], dtype=np.int64),
            area_conf=_cat([e.area_conf for e in evidence], (0,), np.float64),
            area_category=_cat([e.area_category for e in evidence], (0,), np.int64),
            area_tp=per_proto("area_tp", bool, len(AREA_THRESHOLDS_M)),
            gt_area_counts=np.array([e.gt_area_counts for e in evidence], dtype=np.int64).reshape(
                F, len(AREA_CATEGORIES)),
        )
    return arrays


class _Fail:
    """Raises an InputError naming the member (``prefix + name``)."""

    def __init__(self, source: str, prefix: str) -> None:
        self.source, self.prefix = source, prefix

    def __call__(self, name: str, what: str) -> InputError:
        return InputError(f"member {self.prefix + name!r}: {what}", source=self.source)


def _offsets(n: np.ndarray) -> np.ndarray:
    return np.concatenate(([0], np.cumsum(n))).astype(np.int64)


def _check_matches(fail: _Fail, name: str, tp: np.ndarray, match: np.ndarray, n_gt: np.ndarray,
                   frame_of: np.ndarray) -> None:
    """``match`` (rows, N) within ``[0, max(n_gt, 1))`` of its frame; a true positive's GT item matched once a row."""
    bound = np.maximum(n_gt, 1)[frame_of]
    if match.size and ((match < 0) | (match >= bound[None, :])).any():
        raise fail(name, "a match names a GT item outside its frame")
    if tp.size and (tp & (n_gt[frame_of] == 0)[None, :]).any():
        raise fail(name, "a true positive in a frame without GT items")
    for row in range(tp.shape[0]):
        sel = tp[row]
        if not sel.any():
            continue
        key = frame_of[sel] * (int(match.max(initial=0)) + 1) + match[row, sel]
        if len(np.unique(key)) != len(key):
            raise fail(name, "a GT item is matched twice at one threshold")


def read_evidence(z: CheckedNpz, *, task: Any, protocols: Sequence[Protocol], tokens: Sequence[Tuple[str, str, str]],
                  prefix: str = "", n_thresholds: Optional[int] = None) -> List[Any]:
    """The evidence that :func:`evidence_arrays` wrote (with ``prefix``), checked.

    Parameters
    ----------
    z : CheckedNpz
    task : TaskSpec
        The task (its :attr:`~olv2bench.tasks.TaskSpec.evidence_codec` reads the arrays).
    protocols : sequence of Protocol
        The protocols of its TOP evidence, in the file's order.
    tokens : sequence of (str, str, str)
        The frames' tokens (their count sizes every array).
    prefix : str
    n_thresholds : int, optional
        The lane thresholds' count, where known (otherwise read, at most :data:`MAX_THRESHOLDS`).

    Raises
    ------
    InputError
        Naming the member that is missing, of another dtype or shape, or inconsistent.
    ValueError
        The task has no evidence codec.
    """
    return list(_codec(task).decode(z, protocols, tokens, prefix, n_thresholds))


def read_frame_evidence(z: CheckedNpz, protocols: Sequence[Protocol], tokens: Sequence[Tuple[str, str, str]],
                        prefix: str = "", n_thresholds: Optional[int] = None) -> List[FrameEvidence]:
    """:class:`~olv2bench.metrics.evidence.FrameEvidence` from :func:`frame_evidence_arrays`' arrays, checked."""
    return _read(z, protocols, tokens, prefix, n_thresholds, per_protocol_lanes=False)


def read_lanesegment_evidence(z: CheckedNpz, protocols: Sequence[Protocol], tokens: Sequence[Tuple[str, str, str]],
                              prefix: str = "", n_thresholds: Optional[int] = None) -> List[LaneSegmentEvidence]:
    """:class:`~olv2bench.metrics.lanesegment_eval.LaneSegmentEvidence` from
    :func:`lanesegment_evidence_arrays`' arrays, checked."""
    return _read(z, protocols, tokens, prefix, n_thresholds, per_protocol_lanes=True)


def _read(z: CheckedNpz, protocols: Sequence[Protocol], tokens: Sequence[Tuple[str, str, str]], prefix: str,
          n_thresholds: Optional[int], *, per_protocol_lanes: bool) -> List[Any]:
    """The checks and reading of :func:`read_evidence` (``per_protocol_lanes``: lane-segment evidence).

    Parameters
    ----------
    z : CheckedNpz
    protocols : sequence of Protocol
        The protocols of its TOP evidence, in the file's order.
    tokens : sequence of (str, str, str)
        The frames' tokens (their count sizes every array).
    prefix : str
    n_thresholds : int, optional
        The lane thresholds' count, where known (otherwise read, at most :data:`MAX_THRESHOLDS`).

    Raises
    ------
    InputError
        Naming the member that is missing, of another dtype or shape, or inconsistent.
    """
    fail = _Fail(z.source, prefix)
    F, K = len(tokens), len(protocols)
    ls = per_protocol_lanes

    def get(name: str, kind: str, shape: Optional[Tuple[int, ...]] = None, **kw: Any) -> np.ndarray:
        return z.array(prefix + name, kind, shape, **kw)

    def counts(name: str) -> np.ndarray:
        a = get(name, "i", (F,))
        if (a < 0).any():
            raise fail(name, "negative counts")
        return a

    n_gt_lanes, n_gt_te, lane_n, te_n = (counts(k) for k in ("n_gt_lanes", "n_gt_te", "lane_n", "te_n"))
    te_overflow = counts("te_overflow")
    if (te_overflow > te_n).any():
        raise fail("te_overflow", "more overflowing boxes than predicted elements")
    P, Q = int(lane_n.sum()), int(te_n.sum())
    gt_attr = get("gt_attr_counts", "i", (F, NUM_ATTRIBUTES))
    # Codes outside 0..12 are scored (they match no attribute class) and counted in no class: at most n_gt_te.
    if (gt_attr < 0).any() or (gt_attr.sum(axis=1) > n_gt_te).any():
        raise fail("gt_attr_counts", "the attribute counts disagree with the GT element counts")
    top = get("top", "f", (F, K, 2, 3))
    if top.size:
        total, vertices, flag = top[..., 0], top[..., 1], top[..., 2]
        if not (np.isfinite(top).all() and (vertices >= 0).all() and (vertices == np.round(vertices)).all()
                and (total >= 0).all() and (total <= vertices).all() and np.isin(flag, (0.0, 1.0)).all()):
            raise fail("top", "a TOP sum outside [0, vertices], or a count or flag that is not one")
    lane_conf = get("lane_conf", "f", (P,))
    te_conf = get("te_conf", "f", (Q,))
    te_attr = get("te_attr", "i", (Q,))
    te_tp, te_tp_attr = get("te_tp", "b", (Q,)), get("te_tp_attr", "b", (Q,))
    te_match = get("te_match", "i", (Q,))
    te_frame = np.repeat(np.arange(F), te_n)
    _check_matches(fail, "te_match", te_tp[None], te_match[None], n_gt_te, te_frame)
    if te_tp_attr.any():
        if ((te_attr[te_tp_attr] < 0) | (te_attr[te_tp_attr] >= NUM_ATTRIBUTES)).any():
            raise fail("te_tp_attr", "an attribute match of a code outside 0..12, which matches no attribute class")
        used = np.zeros((F, NUM_ATTRIBUTES), np.int64)
        np.add.at(used, (te_frame[te_tp_attr], te_attr[te_tp_attr]), 1)
        if (used > gt_attr).any():
            raise fail("te_tp_attr", "more attribute matches than GT elements of the attribute")
    lane_frame = np.repeat(np.arange(F), lane_n)
    lead: Tuple[int, ...] = (K,) if ls else ()
    if n_thresholds is None:
        tp = get("lane_tp", "b", ndim=len(lead) + 2, max_elements=max(K, 1) * MAX_THRESHOLDS * P)
        n_t = tp.shape[len(lead)]
        if tp.shape != lead + (n_t, P) or not 1 <= n_t <= MAX_THRESHOLDS:
            raise fail("lane_tp", f"shape {tp.shape} disagrees with the lane counts")
    else:
        n_t = n_thresholds
        tp = get("lane_tp", "b", lead + (n_t, P))
    lane_match = get("lane_match", "i", lead + (n_t, P))
    for k in range(K if ls else 1):
        _check_matches(fail, "lane_match", tp[k] if ls else tp, lane_match[k] if ls else lane_match, n_gt_lanes,
                       lane_frame)
    fscores = None
    if not ls and prefix + "fscore" in z:
        fscores = get("fscore", "i", (F, len(dataclasses.fields(FScoreCounts))))
        if F and ((fscores < 0).any() or (fscores[:, 0] > fscores[:, 2]).any() or (fscores[:, 1] > fscores[:, 3]).any()
                  or (fscores[:, 2] > n_gt_lanes).any() or (fscores[:, 3] > lane_n).any()
                  or (fscores[:, 4] > 1).any()):
            raise fail("fscore", "F-score counts that exceed what they count")
    area: Dict[str, Any] = {}
    if ls:
        area_n = counts("area_n")
        A = int(area_n.sum())
        area_conf = get("area_conf", "f", (A,))
        area_cat = get("area_category", "i", (A,))
        area_tp = get("area_tp", "b", (K, len(AREA_THRESHOLDS_M), A))
        gt_area = get("gt_area_counts", "i", (F, len(AREA_CATEGORIES)))
        if (gt_area < 0).any():
            raise fail("gt_area_counts", "negative counts")
        area_frame = np.repeat(np.arange(F), area_n)
        cats = np.asarray(sorted(AREA_CATEGORIES), dtype=np.int64)
        for c, cat in enumerate(cats):
            own = area_cat == cat
            for k in range(K):
                for t in range(area_tp.shape[1]):
                    sel = own & area_tp[k, t]
                    if sel.any() and (np.bincount(area_frame[sel], minlength=F) > gt_area[:, c]).any():
                        raise fail("area_tp", "more area matches of a category than GT areas of it")
        area = dict(area_n=_offsets(area_n), area_conf=area_conf, area_cat=area_cat, area_tp=area_tp,
                    gt_area=gt_area)
    lo, to = _offsets(lane_n), _offsets(te_n)
    out: List[Any] = []
    for f in range(F):
        a, b, c, e = lo[f], lo[f + 1], to[f], to[f + 1]
        top_f: Dict[Protocol, FrameTop] = {}
        for k, p in enumerate(protocols):
            t = top[f, k]
            top_f[p] = FrameTop(TopTerm(float(t[0, 0]), int(t[0, 1]), bool(t[0, 2])),
                                TopTerm(float(t[1, 0]), int(t[1, 1]), bool(t[1, 2])))
        common = dict(token=tuple(tokens[f]), n_gt_lanes=int(n_gt_lanes[f]), n_gt_te=int(n_gt_te[f]),
                      lane_conf=lane_conf[a:b], te_conf=te_conf[c:e], te_attr=te_attr[c:e], te_tp=te_tp[c:e],
                      te_match=te_match[c:e], te_tp_attr=te_tp_attr[c:e], gt_attr_counts=gt_attr[f], top=top_f,
                      te_overflow=int(te_overflow[f]))
        if ls:
            g, h = area["area_n"][f], area["area_n"][f + 1]
            out.append(LaneSegmentEvidence(
                lane_tp={p: tp[k, :, a:b] for k, p in enumerate(protocols)},
                lane_match={p: lane_match[k, :, a:b] for k, p in enumerate(protocols)},
                area_conf=area["area_conf"][g:h], area_category=area["area_cat"][g:h],
                area_tp={p: area["area_tp"][k, :, g:h] for k, p in enumerate(protocols)},
                gt_area_counts=area["gt_area"][f], **common))
        else:
            out.append(FrameEvidence(
                lane_tp=tp[:, a:b], lane_match=lane_match[:, a:b],
                fscore=None if fscores is None else FScoreCounts(*(int(v) for v in fscores[f])), **common))
    return out


def read_header(z: CheckedNpz, max_frames: int,
                tasks: Mapping[str, Any]) -> Tuple[Any, List[Protocol], List[Tuple[str, str, str]]]:
    """The ``task``, ``protocols`` and ``tokens`` members that :func:`evidence_arrays` writes with ``header``.

    ``tasks`` maps task names to their specs (:data:`olv2bench.tasks.TASKS`); the task returned is
    its spec, one with an evidence codec (another is refused as unknown).
    """
    fail = _Fail(z.source, "")
    raw = z.array("task", "U", ())
    task = tasks.get(str(raw))
    if task is None or getattr(task, "evidence_codec", None) is None:
        raise fail("task", "an unknown task")
    names = z.array("protocols", "U", ndim=1, max_elements=len(_ORDER))
    try:
        protos = [Protocol(str(p)) for p in names]
    except ValueError:
        raise fail("protocols", "an unknown protocol") from None
    if len(set(protos)) != len(protos):
        raise fail("protocols", "a protocol named twice")
    tok = z.array("tokens", "U", ndim=2, max_elements=3 * max_frames)
    if tok.shape[1:] != (3,):
        raise fail("tokens", f"shape {tok.shape}, expected (frames, 3)")
    tokens = [(str(s), str(g), str(t)) for s, g, t in tok.tolist()]
    if len(set(tokens)) != len(tokens):
        raise fail("tokens", "a frame appears twice")
    return task, protos, tokens

"""Per-frame evidence to and from ``.npz`` (no pickle: ``allow_pickle=False``)."""

from __future__ import annotations

import dataclasses
import os
from typing import List, Sequence

import numpy as np

from ..config import Protocol
from ..metrics.evidence import FrameEvidence
from ..metrics.fscore import FScoreCounts

__all__ = ["save_evidence", "load_evidence"]

_PROTOCOLS = (Protocol.V1_0, Protocol.V1_1)


def save_evidence(evidence: Sequence[FrameEvidence], path) -> None:
    """Write evidence of frames (in order) to ``path`` atomically."""
    lane_n = np.array([len(e.lane_conf) for e in evidence], dtype=np.int64)
    te_n = np.array([len(e.te_conf) for e in evidence], dtype=np.int64)
    n_t = evidence[0].lane_tp.shape[0] if evidence else 3
    protos = [p for p in _PROTOCOLS if evidence and p in evidence[0].top]
    top = np.zeros((len(evidence), len(protos), 2, 3))
    for f, e in enumerate(evidence):
        for k, p in enumerate(protos):
            top[f, k] = np.array(e.top[p], dtype=np.float64)
    cat = lambda xs, shape, dt: np.concatenate(xs, axis=-1) if len(xs) else np.zeros(shape, dt)  # noqa: E731
    arrays = dict(
        tokens=np.array([list(e.token) for e in evidence], dtype=str).reshape(-1, 3),
        n_gt_lanes=np.array([e.n_gt_lanes for e in evidence], dtype=np.int64),
        n_gt_te=np.array([e.n_gt_te for e in evidence], dtype=np.int64),
        lane_n=lane_n,
        te_n=te_n,
        lane_conf=cat([e.lane_conf for e in evidence], (0,), np.float64),
        lane_tp=cat([e.lane_tp for e in evidence], (n_t, 0), bool),
        lane_match=cat([e.lane_match for e in evidence], (n_t, 0), np.int64),
        te_conf=cat([e.te_conf for e in evidence], (0,), np.float64),
        te_attr=cat([e.te_attr for e in evidence], (0,), np.int64),
        te_tp=cat([e.te_tp for e in evidence], (0,), bool),
        te_match=cat([e.te_match for e in evidence], (0,), np.int64),
        te_tp_attr=cat([e.te_tp_attr for e in evidence], (0,), bool),
        gt_attr_counts=np.array([e.gt_attr_counts for e in evidence], dtype=np.int64).reshape(len(evidence), -1),
        te_overflow=np.array([e.te_overflow for e in evidence], dtype=np.int64),
        protocols=np.array([p.value for p in protos], dtype=str),
        top=top,
    )
    fscores = [dataclasses.astuple(e.fscore) for e in evidence if e.fscore is not None]
    if evidence and len(fscores) == len(evidence):
        arrays["fscore"] = np.array(fscores, dtype=np.int64)
    tmp = os.fspath(path) + ".part.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def load_evidence(path) -> List[FrameEvidence]:
    """Read what :func:`save_evidence` wrote."""
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    lo = np.concatenate(([0], np.cumsum(d["lane_n"])))
    to = np.concatenate(([0], np.cumsum(d["te_n"])))
    protos = [Protocol(str(p)) for p in d["protocols"]]
    fscores = d.get("fscore")
    out = []
    for f in range(len(d["n_gt_lanes"])):
        a, b, c, e = lo[f], lo[f + 1], to[f], to[f + 1]
        top = {}
        for k, p in enumerate(protos):
            t = d["top"][f, k]
            top[p] = ((float(t[0, 0]), int(t[0, 1]), bool(t[0, 2])), (float(t[1, 0]), int(t[1, 1]), bool(t[1, 2])))
        out.append(FrameEvidence(
            token=tuple(str(x) for x in d["tokens"][f]),
            n_gt_lanes=int(d["n_gt_lanes"][f]),
            n_gt_te=int(d["n_gt_te"][f]),
            lane_conf=d["lane_conf"][a:b],
            lane_tp=d["lane_tp"][:, a:b],
            lane_match=d["lane_match"][:, a:b],
            te_conf=d["te_conf"][c:e],
            te_attr=d["te_attr"][c:e],
            te_tp=d["te_tp"][c:e],
            te_match=d["te_match"][c:e],
            te_tp_attr=d["te_tp_attr"][c:e],
            gt_attr_counts=d["gt_attr_counts"][f],
            top=top,
            te_overflow=int(d["te_overflow"][f]),
            fscore=None if fscores is None else FScoreCounts(*(int(v) for v in fscores[f])),
        ))
    return out

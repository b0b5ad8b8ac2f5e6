"""The leaderboard's score cache: per-frame evidence as ``.npz`` (no pickle) and the point estimates as JSON.

A cache entry is two files named by its key, ``<key>.npz`` and ``<key>.json``.
The JSON file is written last and commits the entry: it holds the key's fields
(so a hash collision or a renamed file is caught), the SHA-256 of the ``.npz``
bytes, the payload (results and breakdowns), and a SHA-256 checksum over all of
that. :func:`read_entry` trusts nothing it has not verified: a truncated,
corrupted or edited entry raises :class:`CacheError`, and the caller rescores.

The checksum detects damage and edits; it is not a signature. Whoever can
write the leaderboard folder can also write a consistent forgery, so publish
a folder you do not control with the cache turned off (``use_cache=False``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import stat
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..config import NUM_ATTRIBUTES, Protocol
from ..constants import AREA_CATEGORIES, Task
from ..io._atomic import AtomicFile, os_error
from ..io._atomic import write_atomic as _write_atomic
from ..metrics.evidence import FrameEvidence
from ..metrics.fscore import FScoreCounts
from ..metrics.lanesegment_eval import LaneSegmentEvidence
from ..metrics.top import FrameTop, TopTerm

__all__ = ["save_evidence", "load_evidence", "evidence_bytes", "evidence_from_bytes", "CacheError",
           "CACHE_FORMAT", "cache_key", "write_entry", "read_entry", "write_atomic", "write_all_atomic"]

_PROTOCOLS = (Protocol.V1_0, Protocol.V1_1)
#: Bumped whenever what a cache entry holds (or how it is keyed) changes.
CACHE_FORMAT = 4  # 3: evidence carries the F-score counts; 4: the task (lane-segment evidence and areas)


class CacheError(Exception):
    """A cache entry that cannot be trusted (the message says why); the caller rescores."""


def write_atomic(path: str, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically (:func:`olv2bench.io._atomic.write_atomic`).

    Raises InputError naming the file when it cannot be written (disk full, permission denied,
    missing folder).
    """
    _write_atomic(path, data)


def write_all_atomic(files: Sequence[Tuple[str, bytes]]) -> None:
    """Write several files so that a failure while writing (disk full) leaves every old file as it was.

    Every file is written and synced to its temporary file first; only when all are complete are they
    moved onto their targets. Raises InputError naming the file that failed.
    """
    opened: List[AtomicFile] = []
    try:
        for path, data in files:
            f = AtomicFile(path)
            opened.append(f)
            try:
                f.file.write(data)
                f.file.flush()
                os.fsync(f.file.fileno())
            except OSError as exc:
                raise os_error(exc, f.path) from None
        for f in opened:
            f.commit()
    finally:
        for f in opened:
            f.discard()  # a no-op for those committed


def _lane_segment(evidence: Sequence[Any]) -> bool:
    """Whether ``evidence`` is of the lane-segment task (every frame of one task)."""
    lanesegment = bool(evidence) and isinstance(evidence[0], LaneSegmentEvidence)
    if any(isinstance(e, LaneSegmentEvidence) is not lanesegment for e in evidence):
        raise ValueError("evidence of both tasks in one cache entry")
    return lanesegment


def _arrays(evidence: Sequence[Any]) -> Dict[str, np.ndarray]:
    lanesegment = _lane_segment(evidence)
    lane_n = np.array([len(e.lane_conf) for e in evidence], dtype=np.int64)
    te_n = np.array([len(e.te_conf) for e in evidence], dtype=np.int64)
    protos = [p for p in _PROTOCOLS if evidence and p in evidence[0].top]
    top = np.zeros((len(evidence), len(protos), 2, 3))
    for f, e in enumerate(evidence):
        for k, p in enumerate(protos):
            top[f, k] = np.array(e.top[p], dtype=np.float64)
    cat = lambda xs, shape, dt: np.concatenate(xs, axis=-1) if len(xs) else np.zeros(shape, dt)  # noqa: E731
    arrays = dict(
        task=np.array((Task.LANESEGMENT if lanesegment else Task.CENTERLINE).value),
        tokens=np.array([list(e.token) for e in evidence], dtype=str).reshape(-1, 3),
        n_gt_lanes=np.array([e.n_gt_lanes for e in evidence], dtype=np.int64),
        n_gt_te=np.array([e.n_gt_te for e in evidence], dtype=np.int64),
        lane_n=lane_n,
        te_n=te_n,
        lane_conf=cat([e.lane_conf for e in evidence], (0,), np.float64),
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
    if not lanesegment:
        n_t = evidence[0].lane_tp.shape[0] if evidence else 3
        arrays["lane_tp"] = cat([e.lane_tp for e in evidence], (n_t, 0), bool)
        arrays["lane_match"] = cat([e.lane_match for e in evidence], (n_t, 0), np.int64)
        fscores = [dataclasses.astuple(e.fscore) for e in evidence if e.fscore is not None]
        if evidence and len(fscores) == len(evidence):
            arrays["fscore"] = np.array(fscores, dtype=np.int64)
        return arrays
    # Lane segments: matches per protocol (protocol, threshold, item), and the areas.
    per_proto = lambda key, dt: np.stack([cat([getattr(e, key)[p] for e in evidence], (0,), dt)  # noqa: E731
                                          for p in protos])
    arrays.update(
        lane_tp=per_proto("lane_tp", bool),
        lane_match=per_proto("lane_match", np.int64),
        area_n=np.array([len(e.area_conf) for e in evidence], dtype=np.int64),
        area_conf=cat([e.area_conf for e in evidence], (0,), np.float64),
        area_category=cat([e.area_category for e in evidence], (0,), np.int64),
        area_tp=per_proto("area_tp", bool),
        gt_area_counts=np.array([e.gt_area_counts for e in evidence], dtype=np.int64).reshape(len(evidence), -1),
    )
    return arrays


def evidence_bytes(evidence: Sequence[Any]) -> bytes:
    """The ``.npz`` bytes of the evidence of frames (in order), of either task (its ``task`` array says which)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **_arrays(evidence))  # type: ignore[arg-type]
    return buf.getvalue()


def save_evidence(evidence: Sequence[Any], path) -> None:
    """Write evidence of frames (in order) to ``path`` atomically."""
    write_atomic(os.fspath(path), evidence_bytes(evidence))


_KINDS = {"task": "U", "tokens": "U", "n_gt_lanes": "i", "n_gt_te": "i", "lane_n": "i", "te_n": "i",
          "lane_conf": "f", "lane_tp": "b", "lane_match": "i", "te_conf": "f", "te_attr": "i", "te_tp": "b",
          "te_match": "i", "te_tp_attr": "b", "gt_attr_counts": "i", "te_overflow": "i", "protocols": "U", "top": "f"}
_LS_KINDS = {"area_n": "i", "area_conf": "f", "area_category": "i", "area_tp": "b", "gt_area_counts": "i"}


def _check_arrays(d: Mapping[str, np.ndarray]) -> Task:
    """The task of the arrays; ValueError unless they are what :func:`_arrays` writes (kinds and shapes agree)."""
    for k, kind in _KINDS.items():
        if k not in d:
            raise ValueError(f"array {k!r} missing")
        if d[k].dtype.kind != kind:
            raise ValueError(f"array {k!r} has dtype {d[k].dtype}")
    if d["task"].shape != ():
        raise ValueError("task of the wrong shape")
    task = Task(str(d["task"]))  # ValueError for an unknown task
    F = len(d["n_gt_lanes"])
    for k in ("n_gt_te", "lane_n", "te_n", "te_overflow"):
        if d[k].shape != (F,):
            raise ValueError(f"array {k!r} has shape {d[k].shape}, expected ({F},)")
    if d["tokens"].shape != (F, 3) or d["gt_attr_counts"].shape != (F, NUM_ATTRIBUTES):
        raise ValueError("tokens or attribute counts of the wrong shape")
    if (d["lane_n"] < 0).any() or (d["te_n"] < 0).any():
        raise ValueError("negative counts")
    P, Q = int(d["lane_n"].sum()), int(d["te_n"].sum())
    protos = [Protocol(str(p)) for p in d["protocols"]]  # ValueError for an unknown protocol
    if d["protocols"].ndim != 1 or d["top"].shape != (F, len(protos), 2, 3):
        raise ValueError("topology arrays of the wrong shape")
    lead: Tuple[int, ...] = (len(protos),) if task is Task.LANESEGMENT else ()
    n_t = d["lane_tp"].shape[len(lead)] if d["lane_tp"].ndim == len(lead) + 2 else -1
    if (d["lane_conf"].shape != (P,) or d["lane_tp"].shape != lead + (n_t, P)
            or d["lane_match"].shape != lead + (n_t, P)):
        raise ValueError("lane arrays disagree with the lane counts")
    for k in ("te_conf", "te_attr", "te_tp", "te_match", "te_tp_attr"):
        if d[k].shape != (Q,):
            raise ValueError("traffic-element arrays disagree with their counts")
    if ((d["te_attr"] < 0) | (d["te_attr"] >= NUM_ATTRIBUTES)).any():
        raise ValueError("attribute codes out of range")
    if task is Task.LANESEGMENT:
        for k, kind in _LS_KINDS.items():
            if k not in d or d[k].dtype.kind != kind:
                raise ValueError(f"area array {k!r} missing or of the wrong dtype")
        if d["area_n"].shape != (F,) or (d["area_n"] < 0).any():
            raise ValueError("area counts of the wrong shape")
        A = int(d["area_n"].sum())
        n_a = d["area_tp"].shape[1] if d["area_tp"].ndim == 3 else -1
        if (d["area_conf"].shape != (A,) or d["area_category"].shape != (A,)
                or d["area_tp"].shape != (len(protos), n_a, A)
                or d["gt_area_counts"].shape != (F, len(AREA_CATEGORIES))):
            raise ValueError("area arrays disagree with the area counts")
    return task


def evidence_from_bytes(data: bytes) -> List[Any]:
    """Read what :func:`evidence_bytes` wrote; ValueError (or another exception) when it is not that.

    Returns
    -------
    list of FrameEvidence or list of LaneSegmentEvidence
        As the arrays' ``task`` says.
    """
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    task = _check_arrays(d)
    fscores = d.get("fscore")
    if fscores is not None and (task is not Task.CENTERLINE or fscores.dtype.kind != "i"
                                or fscores.shape[0] != len(d["n_gt_lanes"])
                                or fscores.ndim != 2 or fscores.shape[1] != len(dataclasses.fields(FScoreCounts))
                                or (fscores < 0).any()):
        raise ValueError("F-score counts of the wrong shape")
    lo = np.concatenate(([0], np.cumsum(d["lane_n"])))
    to = np.concatenate(([0], np.cumsum(d["te_n"])))
    ao = np.concatenate(([0], np.cumsum(d["area_n"]))) if task is Task.LANESEGMENT else lo
    protos = [Protocol(str(p)) for p in d["protocols"]]
    out: List[Any] = []
    for f in range(len(d["n_gt_lanes"])):
        a, b, c, e = lo[f], lo[f + 1], to[f], to[f + 1]
        top: Dict[Protocol, FrameTop] = {}
        for k, p in enumerate(protos):
            t = d["top"][f, k]
            top[p] = FrameTop(TopTerm(float(t[0, 0]), int(t[0, 1]), bool(t[0, 2])),
                              TopTerm(float(t[1, 0]), int(t[1, 1]), bool(t[1, 2])))
        common = dict(
            token=(str(d["tokens"][f][0]), str(d["tokens"][f][1]), str(d["tokens"][f][2])),
            n_gt_lanes=int(d["n_gt_lanes"][f]),
            n_gt_te=int(d["n_gt_te"][f]),
            lane_conf=d["lane_conf"][a:b],
            te_conf=d["te_conf"][c:e],
            te_attr=d["te_attr"][c:e],
            te_tp=d["te_tp"][c:e],
            te_match=d["te_match"][c:e],
            te_tp_attr=d["te_tp_attr"][c:e],
            gt_attr_counts=d["gt_attr_counts"][f],
            top=top,
            te_overflow=int(d["te_overflow"][f]),
        )
        if task is Task.LANESEGMENT:
            g, h = ao[f], ao[f + 1]
            out.append(LaneSegmentEvidence(
                lane_tp={p: d["lane_tp"][k, :, a:b] for k, p in enumerate(protos)},
                lane_match={p: d["lane_match"][k, :, a:b] for k, p in enumerate(protos)},
                area_conf=d["area_conf"][g:h],
                area_category=d["area_category"][g:h],
                area_tp={p: d["area_tp"][k, :, g:h] for k, p in enumerate(protos)},
                gt_area_counts=d["gt_area_counts"][f],
                **common,
            ))
        else:
            out.append(FrameEvidence(
                lane_tp=d["lane_tp"][:, a:b],
                lane_match=d["lane_match"][:, a:b],
                fscore=None if fscores is None else FScoreCounts(*(int(v) for v in fscores[f])),
                **common,
            ))
    return out


def load_evidence(path) -> List[Any]:
    """Read what :func:`save_evidence` wrote."""
    with open(path, "rb") as fh:
        return evidence_from_bytes(fh.read())


# ---------------------------------------------------------------- entries


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def cache_key(fields: Mapping[str, Any]) -> str:
    """The file stem of the entry keyed by ``fields`` (JSON-ready: every input that can change a number)."""
    return _sha256(_canonical({"format": CACHE_FORMAT, **fields}))[:40]


def _paths(cache_dir: str, key: str) -> Tuple[str, str]:
    return os.path.join(cache_dir, key + ".npz"), os.path.join(cache_dir, key + ".json")


def write_entry(cache_dir: str, fields: Mapping[str, Any], evidence: Sequence[Any],
                payload: Mapping[str, Any]) -> None:
    """Store an entry (the evidence first, then the JSON that commits it). Raises OSError."""
    os.makedirs(cache_dir, exist_ok=True)
    key = cache_key(fields)
    ev_path, js_path = _paths(cache_dir, key)
    blob = evidence_bytes(evidence)
    body = {"format": CACHE_FORMAT, "key": dict(fields), "evidence_sha256": _sha256(blob), "payload": dict(payload)}
    record = dict(body, checksum=_sha256(_canonical(body)))
    write_atomic(ev_path, blob)
    write_atomic(js_path, json.dumps(record).encode() + b"\n")  # key order kept: the report shows it


def read_entry(cache_dir: str, fields: Mapping[str, Any],
               tokens: Sequence[Tuple[str, str, str]]) -> Optional[Tuple[List[Any], Dict[str, Any]]]:
    """The verified ``(evidence, payload)`` of an entry; None when there is none.

    Raises
    ------
    CacheError
        A part is missing, truncated, corrupted or edited, or its evidence is not of the frames ``tokens``
        or not of the task ``fields["task"]`` (default centerline).
    """
    key = cache_key(fields)
    ev_path, js_path = _paths(cache_dir, key)
    have_ev, have_js = os.path.lexists(ev_path), os.path.lexists(js_path)
    if not have_ev and not have_js:
        return None
    if not (have_ev and have_js):
        raise CacheError(f"incomplete (no {os.path.basename(js_path if have_ev else ev_path)})")
    try:
        for part in (js_path, ev_path):  # no link, FIFO or device: a read could hang or leave the folder
            if not stat.S_ISREG(os.lstat(part).st_mode):
                raise CacheError(f"not made of regular files ({os.path.basename(part)})")
        with open(js_path, "rb") as fh:
            record = json.loads(fh.read().decode("utf-8"))
        with open(ev_path, "rb") as fh:
            blob = fh.read()
    except (OSError, ValueError, RecursionError) as exc:
        raise CacheError(f"unreadable ({type(exc).__name__})") from None
    if not isinstance(record, dict) or not isinstance(record.get("checksum"), str):
        raise CacheError("not a cache record")
    body = {k: v for k, v in record.items() if k != "checksum"}
    if record["checksum"] != _sha256(_canonical(body)):
        raise CacheError("altered or truncated (checksum mismatch)")
    if body.get("format") != CACHE_FORMAT or body.get("key") != json.loads(_canonical(dict(fields))):
        raise CacheError("written for other inputs")
    if body.get("evidence_sha256") != _sha256(blob):
        raise CacheError("evidence altered or truncated (checksum mismatch)")
    try:
        evidence = evidence_from_bytes(blob)
    except Exception as exc:  # any failure to decode means: do not trust, rescore
        raise CacheError(f"evidence unreadable ({type(exc).__name__})") from None
    if [e.token for e in evidence] != [tuple(t) for t in tokens]:
        raise CacheError("evidence of other frames")
    found = (Task.LANESEGMENT if _lane_segment(evidence) else Task.CENTERLINE).value
    if evidence and fields.get("task", Task.CENTERLINE.value) != found:
        raise CacheError(f"evidence of the {found} task")
    payload = body.get("payload")
    if not isinstance(payload, dict):
        raise CacheError("no payload")
    return evidence, payload

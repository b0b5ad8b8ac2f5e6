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

import hashlib
import json
import os
import stat
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from ..constants import MAX_EVIDENCE_BYTES
from ..errors import InputError
from ..frames.tasks import DEFAULT_TASK
from ..io._atomic import AtomicFile, os_error
from ..io._atomic import write_atomic as _write_atomic
from ..io.checked_npz import CheckedNpz, npz_bytes
from ..metrics.evidence_io import evidence_arrays, evidence_members, read_evidence, read_header
from ..tasks import TASKS, evidence_spec

__all__ = ["save_evidence", "load_evidence", "evidence_bytes", "evidence_from_bytes", "CacheError",
           "CACHE_FORMAT", "cache_key", "write_entry", "read_entry", "write_atomic", "write_all_atomic"]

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


def evidence_bytes(evidence: Sequence[Any]) -> bytes:
    """The ``.npz`` bytes of the evidence of frames (in order), of any task with an evidence codec (its ``task``
    array says which; :func:`~olv2bench.tasks.evidence_spec`)."""
    return npz_bytes(evidence_arrays(evidence, task=evidence_spec(evidence)))


def save_evidence(evidence: Sequence[Any], path) -> None:
    """Write evidence of frames (in order) to ``path`` atomically."""
    write_atomic(os.fspath(path), evidence_bytes(evidence))


def _members() -> Tuple[str, ...]:
    """Every member an entry's ``.npz`` may hold (any task's); any other refuses the entry before decompressing."""
    return tuple(sorted({n for spec in TASKS.values() if spec.evidence_codec is not None
                         for n in evidence_members(spec)}))


def evidence_from_bytes(data: bytes) -> List[Any]:
    """Read what :func:`evidence_bytes` wrote; InputError (a ValueError) naming the member when it is not that.

    Only the expected members are read, each after its declared size is checked against the counts
    (:class:`~olv2bench.io.checked_npz.CheckedNpz`); the evidence is checked as
    :func:`~olv2bench.metrics.evidence_io.read_evidence` checks it.

    Returns
    -------
    list of FrameEvidence or list of LaneSegmentEvidence (or a registered task's evidence)
        As the arrays' ``task`` says.
    """
    z = CheckedNpz(data, _members(), source="cache entry")
    task, protos, tokens = read_header(z, MAX_EVIDENCE_BYTES, TASKS)
    own = set(evidence_members(task))
    stray = [n for n in z.names if n not in own]
    if stray:
        raise InputError(f"member {stray[0]!r} is not of {task.name} evidence", source="cache entry")
    return read_evidence(z, task=task, protocols=protos, tokens=tokens)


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
        or not of the task ``fields["task"]`` (default :data:`~olv2bench.frames.tasks.DEFAULT_TASK`).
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
    except InputError as exc:  # what the checks found (the member named)
        raise CacheError(f"evidence refused ({exc})") from None
    except Exception as exc:  # any failure to decode means: do not trust, rescore
        raise CacheError(f"evidence unreadable ({type(exc).__name__})") from None
    if [e.token for e in evidence] != [tuple(t) for t in tokens]:
        raise CacheError("evidence of other frames")
    try:
        found = evidence_spec(evidence).name
    except ValueError as exc:
        raise CacheError(f"evidence refused ({exc})") from None
    if evidence and fields.get("task", DEFAULT_TASK) != found:
        raise CacheError(f"evidence of the {found} task")
    payload = body.get("payload")
    if not isinstance(payload, dict):
        raise CacheError("no payload")
    return evidence, payload

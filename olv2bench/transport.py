"""An :class:`~olv2bench.evaluator.Evaluator`'s state as checked arrays: shards merged across jobs and machines.

:func:`state_bytes` writes an evaluator's :class:`EvaluatorState` as an ``.npz`` archive of plain
arrays (no pickle, nothing executable): a ``meta`` member (JSON text: task,
configuration, breakdowns, protocols, range counts), the frame order where the
evaluator has one, and the per-frame evidence of every frame and of each of its
breakdown parts (:mod:`olv2bench.metrics.evidence_io`). The tokens are the
ground truth's identity (:class:`~olv2bench.result.GroundTruthIdentity` is
computed from them).

:func:`state_from_bytes` reads it back through
:class:`~olv2bench.io.checked_npz.CheckedNpz` (unexpected members refused, every
size checked before decompressing) and checks the structure, types, dtypes,
sizes and consistency of everything, raising an
:class:`~olv2bench.errors.InputError` that names the field. Passing these
checks does not make evidence true: a consistent forgery is accepted, so a
shard is as trustworthy as whoever wrote it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np

from .config import Breakdowns, EvalConfig
from .constants import MAX_EVIDENCE_BYTES, MAX_TOKEN_CHARS, Protocol, Task
from .errors import InputError
from .frames.frame import Token, as_token
from .frames.rules import RangeCounts
from .frames.tasks import frame_spec
from .io.checked_npz import CheckedNpz, npz_bytes
from .io.limits import read_regular_file
from .metrics.evidence_io import MAX_THRESHOLDS, evidence_arrays, evidence_members, read_evidence, read_header
from .tasks import TASKS, task_spec

__all__ = ["EvaluatorState", "state_bytes", "state_from_bytes", "read_state_file", "FORMAT", "VERSION"]

#: The ``format`` member of every saved evaluator.
FORMAT = "olv2bench-evaluator"
#: Its version; a file of another version is refused (not guessed at).
VERSION = 1
#: Longest ``meta`` member (JSON text), in characters.
_MAX_META_CHARS = 1 << 14
_PART = "part.{}."


@dataclasses.dataclass(frozen=True)
class EvaluatorState:
    """Everything an :class:`~olv2bench.evaluator.Evaluator` holds.

    Attributes
    ----------
    task : Task or str
        The task (one whose :class:`~olv2bench.tasks.TaskSpec` has an evidence codec).
    config : EvalConfig
    protocols : tuple of Protocol
        The protocols of the TOP evidence (the first is ``compute``'s default).
    breakdowns : Breakdowns
    order : tuple of tokens or None
        The evaluator's frame order, where it has one.
    ranges : RangeCounts
        Out-of-range values counted in frames added as dicts (warned about by ``compute``).
    evidence : tuple
        The frames' evidence (:class:`~olv2bench.metrics.evidence.FrameEvidence` or
        :class:`~olv2bench.metrics.lanesegment_eval.LaneSegmentEvidence`), in the order added, each
        with its breakdown parts.
    point_interval : int or None
        The interval the evaluator subsamples GT lanes given as dicts by (centerline task).
    raw_lanes : tuple of int
        GT lanes of the info files' 201 points seen in frames added as dicts, and their frames.
    """

    task: Union[Task, str]
    config: EvalConfig
    protocols: Tuple[Protocol, ...]
    breakdowns: Breakdowns
    order: Optional[Tuple[Token, ...]]
    ranges: RangeCounts
    evidence: Tuple[Any, ...]
    point_interval: Optional[int] = None
    raw_lanes: Tuple[int, int] = (0, 0)


def _parts_prefixes(breakdowns: Breakdowns) -> Dict[str, str]:
    return {name: _PART.format(name) for name in breakdowns.frame_parts}


def state_bytes(state: EvaluatorState, compress: bool = True) -> bytes:
    """The archive of an evaluator's state (see the module's docstring); ``compress`` deflates its members.

    Raises
    ------
    ValueError
        A token that the format cannot hold exactly (text ending in NUL characters), or evidence whose
        breakdown parts are not the state's.
    """
    evidence = list(state.evidence)
    task, protocols = task_spec(state.task), state.protocols
    frame_parts = state.breakdowns.frame_parts
    n_t = len(state.config.lane_thresholds_m)
    arrays = evidence_arrays(evidence, protocols=protocols, task=task, n_thresholds=n_t)
    if [tuple(t) for t in arrays["tokens"].tolist()] != [e.token for e in evidence]:
        raise ValueError("a frame token ends in NUL characters, which the evaluator's file format cannot hold")
    for e in evidence:
        if set(e.parts) != set(frame_parts):
            raise ValueError(f"frame {'/'.join(e.token)} holds breakdown parts {sorted(e.parts)}, "
                             f"not the evaluator's {sorted(frame_parts)}")
    for name, prefix in _parts_prefixes(state.breakdowns).items():
        arrays.update(evidence_arrays([e.parts[name] for e in evidence], prefix, header=False, protocols=protocols,
                                      task=task, n_thresholds=n_t))
    if state.order is not None:
        arrays["order"] = np.array([list(t) for t in state.order], dtype=str).reshape(-1, 3)
        if [tuple(t) for t in arrays["order"].tolist()] != list(state.order):
            raise ValueError("a token of the order ends in NUL characters, which the file format cannot hold")
    meta = {"task": task.name, "config": state.config.to_dict(), "breakdowns": state.breakdowns.to_dict(),
            "protocols": [p.value for p in protocols], "order": state.order is not None,
            "ranges": dataclasses.asdict(state.ranges), "point_interval": state.point_interval,
            "raw_lanes": list(state.raw_lanes)}
    arrays["format"] = np.array(FORMAT)
    arrays["version"] = np.array(VERSION, dtype=np.int64)
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True, allow_nan=False))
    return npz_bytes(arrays, compress=compress)


def _fail(field: str, what: str, source: str) -> InputError:
    return InputError(f"{field}: {what}", source=source)


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number")


def _meta(z: CheckedNpz) -> Dict[str, Any]:
    src = z.source
    text = str(z.array("meta", "U", (), max_chars=_MAX_META_CHARS))
    try:
        meta = json.loads(text, parse_constant=_no_constant)
    except (ValueError, RecursionError):
        raise _fail("meta", "not JSON text", src) from None
    want = {"task": str, "config": dict, "breakdowns": dict, "protocols": list, "order": bool, "ranges": dict}
    optional = {"point_interval": None, "raw_lanes": [0, 0]}  # written since the evaluator's point_interval
    if not isinstance(meta, dict) or not set(want) <= set(meta) <= set(want) | set(optional):
        raise _fail("meta", f"expected the fields {sorted(want)} (and {sorted(optional)})", src)
    meta = {**optional, **meta}
    interval = meta["point_interval"]
    if interval is not None and (isinstance(interval, bool) or not isinstance(interval, int) or not 1 <= interval <= 2**31):
        raise _fail("meta.point_interval", "expected null or a positive integer", src)
    raw = meta["raw_lanes"]
    if (not isinstance(raw, list) or len(raw) != 2
            or any(isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= 2**62 for n in raw)):
        raise _fail("meta.raw_lanes", "expected two counts (lanes, frames)", src)
    for key, typ in want.items():
        if not isinstance(meta[key], typ):
            raise _fail(f"meta.{key}", f"expected {typ.__name__}, got {type(meta[key]).__name__}", src)
    return meta


def _number(value: Any, field: str, src: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _fail(field, "expected a finite number", src)
    return float(value)


def _config(raw: Dict[str, Any], src: str) -> EvalConfig:
    fields = {f.name for f in dataclasses.fields(EvalConfig)}
    if set(raw) != fields:
        raise _fail("meta.config", f"expected the fields {sorted(fields)}", src)
    th = raw["lane_thresholds_m"]
    if not isinstance(th, list) or not 1 <= len(th) <= MAX_THRESHOLDS:
        raise _fail("meta.config.lane_thresholds_m", f"expected a list of 1 to {MAX_THRESHOLDS} numbers", src)
    for key in ("protocol", "tie_order"):
        if not isinstance(raw[key], str):
            raise _fail(f"meta.config.{key}", "expected text", src)
    if not isinstance(raw["f_score"], bool):
        raise _fail("meta.config.f_score", "expected true or false", src)
    values: Dict[str, Any] = {k: _number(raw[k], f"meta.config.{k}", src) for k in
                              ("te_iou_distance_threshold", "edge_confidence_threshold", "chamfer_prefilter_m",
                               "sentinel_distance_m")}
    values["lane_thresholds_m"] = tuple(_number(t, "meta.config.lane_thresholds_m", src) for t in th)
    try:
        return EvalConfig(protocol=raw["protocol"], tie_order=raw["tie_order"], f_score=raw["f_score"], **values)
    except ValueError as exc:
        raise _fail("meta.config", str(exc), src) from None


def _breakdowns(raw: Dict[str, Any], src: str) -> Breakdowns:
    names = {f.name for f in dataclasses.fields(Breakdowns)}
    raw = {"group": False, **raw}  # Breakdowns.to_dict names the group part only where it is asked for
    if set(raw) != names:
        raise _fail("meta.breakdowns", f"expected the fields {sorted(names)}", src)
    for key in ("close_far", "intersection", "segment", "group"):
        if not isinstance(raw[key], bool):
            raise _fail(f"meta.breakdowns.{key}", "expected true or false", src)
    if raw["group"]:  # the streamed evaluator holds no ground truth to label frames by: it never has this part
        raise _fail("meta.breakdowns.group", "expected false (an evaluator never holds the group breakdown)", src)
    try:
        return Breakdowns(close_far=raw["close_far"], intersection=raw["intersection"], segment=raw["segment"],
                          close_far_x_m=_number(raw["close_far_x_m"], "meta.breakdowns.close_far_x_m", src))
    except ValueError as exc:
        raise _fail("meta.breakdowns", str(exc), src) from None


def _ranges(raw: Dict[str, Any], src: str) -> RangeCounts:
    names = {f.name for f in dataclasses.fields(RangeCounts)}
    if set(raw) != names:
        raise _fail("meta.ranges", f"expected the fields {sorted(names)}", src)
    for key, v in raw.items():
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 2**53:
            raise _fail(f"meta.ranges.{key}", "expected a count", src)
    return RangeCounts(**raw)


def state_from_bytes(data: bytes, source: str = "evaluator bytes") -> EvaluatorState:
    """The state that :func:`state_bytes` wrote, checked throughout.

    Raises
    ------
    InputError
        Naming the member or field: not an archive of this format or version, an unexpected member, a size over
        its bound, a wrong type, dtype or shape, counts that disagree, an index out of range, a frame twice or
        outside the order.
    """
    # Every member name the format may hold: any other refuses the archive before decompressing.
    allowed = {"format", "version", "meta", "order"}
    for spec in TASKS.values():
        if spec.evidence_codec is None:
            continue
        allowed.update(evidence_members(spec))
        for name in ("close", "far", "intersection", "non_intersection"):
            allowed.update(evidence_members(spec, _PART.format(name), header=False))
    z = CheckedNpz(data, sorted(allowed), source=source)
    if "format" not in z or str(z.array("format", "U", (), max_chars=64)) != FORMAT:
        raise _fail("format", f"not a saved olv2bench Evaluator (no {FORMAT!r} format member)", source)
    version = int(z.array("version", "i", ()))
    if version != VERSION:
        raise _fail("version", f"format version {version}; this olv2bench reads version {VERSION}", source)
    meta = _meta(z)
    task = TASKS.get(meta["task"])
    if task is None or task.evidence_codec is None:
        raise _fail("meta.task", "an unknown task", source)
    config, parts, ranges = (_config(meta["config"], source), _breakdowns(meta["breakdowns"], source),
                             _ranges(meta["ranges"], source))
    try:
        protocols = [Protocol(p) for p in meta["protocols"]]
    except (ValueError, TypeError):
        raise _fail("meta.protocols", "an unknown protocol", source) from None
    head_task, head_protos, tokens = read_header(z, MAX_EVIDENCE_BYTES, TASKS)
    if head_task is not task:
        raise _fail("task", f"{head_task.name} evidence in a {task.name} evaluator", source)
    if head_protos != protocols or not protocols or config.protocol not in protocols:
        raise _fail("protocols", "the evidence's protocols disagree with the evaluator's", source)
    order: Optional[Tuple[Token, ...]] = None
    if meta["order"]:
        raw = z.array("order", "U", ndim=2, max_elements=3 * (MAX_EVIDENCE_BYTES // (4 * MAX_TOKEN_CHARS)))
        if raw.shape[1:] != (3,):
            raise _fail("order", f"shape {raw.shape}, expected (frames, 3)", source)
        order = tuple(as_token(t, source=source) for t in raw.tolist())
        placed = set(order)
        if len(placed) != len(order):
            raise _fail("order", "a frame appears twice", source)
        stray = [t for t in tokens if t not in placed]
        if stray:
            raise _fail("order", f"{len(stray)} frame(s) of the evidence are not in it", source)
    elif "order" in z:
        raise _fail("order", "present, but meta.order says there is none", source)
    expected = set(evidence_members(task)) | {"format", "version", "meta"} | ({"order"} if order is not None else set())
    prefixes = _parts_prefixes(parts)
    for prefix in prefixes.values():
        expected.update(evidence_members(task, prefix, header=False))
    extra = [n for n in z.names if n not in expected]
    if extra:
        raise _fail(f"member {extra[0]!r}", f"a member that a {task.name} evaluator with these breakdowns does not "
                    "hold", source)
    n_t = len(config.lane_thresholds_m)
    evidence = read_evidence(z, task=task, protocols=protocols, tokens=tokens, n_thresholds=n_t)
    if prefixes:
        by_part = {name: read_evidence(z, task=task, protocols=protocols, tokens=tokens, prefix=prefix,
                                       n_thresholds=n_t) for name, prefix in prefixes.items()}
        evidence = [dataclasses.replace(e, parts={name: by_part[name][f] for name in prefixes})
                    for f, e in enumerate(evidence)]
    if not frame_spec(task).point_interval and meta["point_interval"] is not None:
        raise _fail("meta.point_interval", f"a {task.name} evaluator has no point interval", source)
    return EvaluatorState(task=task.task, config=config, protocols=tuple(protocols), breakdowns=parts, order=order,
                          ranges=ranges, evidence=tuple(evidence), point_interval=meta["point_interval"],
                          raw_lanes=(meta["raw_lanes"][0], meta["raw_lanes"][1]))


def read_state_file(path: Any) -> bytes:
    """The bytes of a saved evaluator at ``path`` (a regular file of at most the evidence bound).

    Raises
    ------
    InputError
        Naming the file: unreadable, not a regular file, or too large.
    """
    return read_regular_file(os.fsdecode(os.fspath(path)), MAX_EVIDENCE_BYTES, what="saved evaluator")

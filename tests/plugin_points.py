"""A toy third task, registered as docs/architecture.md ("Adding a task") says: the one module a new task needs.

The "points" task: each frame has 2-D points; a predicted point is a true
positive where it lies within :data:`RADIUS_M` of a GT point not matched yet
(predictions in decreasing confidence, each taking its nearest free GT point).
``DET_p`` is the non-interpolated AP over all frames (the mean, over GT points,
of the precision at each true positive, predictions ranked by confidence; ties
in frame order); the overall score ``PS`` is ``DET_p``.

Its files are JSON: ``{"olv2bench_points": "ground_truth" | "predictions",
"frames": [{"token": [split, segment, timestamp], "points": [[x, y], ...],
"confidence": [...]}]}`` (``confidence`` in predictions only).

tests/test_plugin_task.py imports it (in-process registration) and names it in
an entry point (``olv2bench.tasks``) for the command line.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from olv2bench import GroundTruth, InputError, Predictions
from olv2bench.frames import ground_truth_from_dict, predictions_from_dict
from olv2bench.metrics.aggregate import Aggregate
from olv2bench.tasks import EvidenceCodec, TaskReaders, TaskSpec, register_task

NAME = "points"
RADIUS_M = 1.0
_MARK = "olv2bench_points"


# --- step 1: the frame type and its builders (validation of one per-frame dict) ---------------------------------

@dataclasses.dataclass(frozen=True)
class PointFrame:
    token: Tuple[str, str, str]
    xy: np.ndarray  # (N, 2) float64
    conf: Optional[np.ndarray] = None  # (N,) float64, predictions only


def _points(token: Any, data: Any, predicted: bool) -> PointFrame:
    if not isinstance(data, Mapping) or "points" not in data:
        raise InputError("expected a dict with 'points'", token=token)
    try:
        xy = np.asarray(data["points"], dtype=np.float64).reshape(-1, 2)
        conf = np.asarray(data["confidence"], dtype=np.float64).reshape(-1) if predicted else None
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"bad points ({type(exc).__name__})", token=token) from None
    if not np.isfinite(xy).all() or (conf is not None and (len(conf) != len(xy) or not np.isfinite(conf).all())):
        raise InputError("points and confidences must be finite, one confidence a point", token=token)
    return PointFrame(tuple(token), xy, conf)  # type: ignore[arg-type]


def gt_frame(token: Any, data: Any) -> PointFrame:
    return _points(token, data, predicted=False)


def pred_frame(token: Any, data: Any) -> PointFrame:
    return _points(token, data, predicted=True)


def empty_pred_frame(token: Any) -> PointFrame:
    return PointFrame(tuple(token), np.zeros((0, 2)), np.zeros(0))  # type: ignore[arg-type]


# --- step 2: per-frame evidence, and the metrics of evidence -----------------------------------------------------

@dataclasses.dataclass(frozen=True)
class PointEvidence:
    token: Tuple[str, str, str]
    conf: np.ndarray  # (P,)
    tp: np.ndarray  # (P,) bool
    n_gt: int
    parts: Dict[str, Any] = dataclasses.field(default_factory=dict)


def _frame_evidence(gt: PointFrame, pred: PointFrame) -> PointEvidence:
    assert pred.conf is not None
    order = np.argsort(-pred.conf, kind="stable")
    free = np.ones(len(gt.xy), dtype=bool)
    tp = np.zeros(len(pred.xy), dtype=bool)
    for i in order:
        d = np.hypot(*(gt.xy - pred.xy[i]).T) if len(gt.xy) else np.zeros(0)
        d[~free] = np.inf
        if len(d) and d.min() <= RADIUS_M:
            free[int(d.argmin())] = False
            tp[i] = True
    return PointEvidence(gt.token, pred.conf, tp, len(gt.xy))


def evidence(pairs: Sequence[Tuple[Any, Any]], config: Any, protocols: Any, breakdowns: Any) -> List[PointEvidence]:
    return [_frame_evidence(g, p) for g, p in pairs]


def aggregate(evs: Sequence[PointEvidence], config: Any) -> Aggregate:
    conf = np.concatenate([e.conf for e in evs])
    tp = np.concatenate([e.tp for e in evs])
    n_gt = sum(e.n_gt for e in evs)
    ranked = tp[np.argsort(-conf, kind="stable")]
    precision = np.cumsum(ranked) / np.arange(1, len(ranked) + 1)
    ap = float(precision[ranked].sum() / n_gt) if n_gt else 0.0
    return Aggregate(metrics={"DET_p": ap, "PS": overall({"DET_p": ap})}, lane_ap={}, attribute_ap={},
                     counts={"frames": len(evs), "gt_points": n_gt, "pred_points": len(conf)},
                     ties={}, top_vertices={}, warnings=())


def overall(parts: Mapping[str, Any]) -> Any:
    return parts["DET_p"]


# --- step 3: what the result, its table and its per-frame rows show ----------------------------------------------

def count_line(c: Mapping[str, int]) -> str:
    return f"{c['frames']} frames; points {c['gt_points']} GT / {c['pred_points']} predicted"


@dataclasses.dataclass(frozen=True)
class PointRow:
    token: Tuple[str, str, str]
    gt_points: int
    pred_points: int
    point_tp: int


def frame_rows(evs: Sequence[PointEvidence], config: Any) -> List[PointRow]:
    return [PointRow(e.token, e.n_gt, len(e.conf), int(e.tp.sum())) for e in evs]


def frame_table(results: Sequence[Any]) -> Dict[str, List[Any]]:
    rows = results[0].per_frame  # the protocol does not change a point's match: one set of columns
    cols: Dict[str, List[Any]] = {name: [r.token[i] for r in rows]
                                  for i, name in enumerate(("split", "segment_id", "timestamp"))}
    for name in ("gt_points", "pred_points", "point_tp"):
        cols[name] = [getattr(r, name) for r in rows]
    return cols


# --- step 4: its own file format (optional) ------------------------------------------------------------------------

def _accepts(path: str, kind: str) -> bool:
    with open(path, "rb") as fh:
        return _MARK.encode() in fh.read(64)


def _read(path: str, kind: str) -> Any:
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except (OSError, ValueError) as exc:
        raise InputError(f"not a points file ({type(exc).__name__})", source=path) from None
    if not isinstance(doc, dict) or doc.get(_MARK) != kind or not isinstance(doc.get("frames"), list):
        raise InputError(f"not a points {kind} file", source=path)
    key = "annotation" if kind == "ground_truth" else "predictions"
    frames = {}
    for f in doc["frames"]:
        if not isinstance(f, dict) or not isinstance(f.get("token"), list):
            raise InputError("a frame without its token", source=path)
        frames[tuple(f["token"])] = {key: {k: v for k, v in f.items() if k != "token"}}
    if kind == "ground_truth":
        return ground_truth_from_dict(frames, source=path, task=NAME)
    return predictions_from_dict({"method": doc.get("method", ""), "results": frames}, source=path, task=NAME)


def read_ground_truth(path: str) -> GroundTruth:
    return _read(path, "ground_truth")


def read_predictions(path: str) -> Predictions:
    return _read(path, "predictions")


# --- step 4b: its evidence as checked arrays (optional: Evaluator.save and the leaderboard's score cache) -----------

def encode(evs: Sequence[PointEvidence], protocols: Any, n_thresholds: int) -> Dict[str, np.ndarray]:
    return {"n": np.array([len(e.conf) for e in evs], np.int64),
            "n_gt": np.array([e.n_gt for e in evs], np.int64),
            "conf": np.concatenate([e.conf for e in evs]) if evs else np.zeros(0),
            "tp": np.concatenate([e.tp for e in evs]) if evs else np.zeros(0, bool)}


def decode(z: Any, protocols: Any, tokens: Sequence[Tuple[str, str, str]], prefix: str,
           n_thresholds: Optional[int]) -> List[PointEvidence]:
    n = z.array(prefix + "n", "i", (len(tokens),))
    n_gt = z.array(prefix + "n_gt", "i", (len(tokens),))
    conf, tp = z.array(prefix + "conf", "f", (int(n.sum()),)), z.array(prefix + "tp", "b", (int(n.sum()),))
    at = np.concatenate(([0], np.cumsum(n)))
    return [PointEvidence(tuple(t), conf[at[i]:at[i + 1]], tp[at[i]:at[i + 1]], int(n_gt[i]))  # type: ignore[arg-type]
            for i, t in enumerate(tokens)]


#: Not in SPEC (tests/test_evidence_codec.py checks that a task without one is refused): a test registers
#: ``dataclasses.replace(SPEC, evidence_codec=CODEC)`` where it needs it.
CODEC = EvidenceCodec(evidence_type=PointEvidence, members=("n", "n_gt", "conf", "tp"), encode=encode, decode=decode)


# --- step 5: the spec, registered ----------------------------------------------------------------------------------

SPEC = register_task(TaskSpec(
    task=NAME,
    frame_key="points",
    gt_frame=gt_frame,
    pred_frame=pred_frame,
    empty_pred_frame=empty_pred_frame,
    frame_types=(PointFrame,),
    metric_names=("DET_p", "PS"),
    overall_score=overall,
    evidence_fn=evidence,
    aggregate_fn=aggregate,
    count_line=count_line,
    part_columns=(("GT/pred points", "gt_points", "pred_points", 16),),
    breakdown_counts=(("gt_points", "GT points"),),
    legend="PS = DET_p",
    frame_rows=frame_rows,
    frame_table=frame_table,
    readers=TaskReaders(accepts=_accepts, ground_truth=read_ground_truth, predictions=read_predictions),
))

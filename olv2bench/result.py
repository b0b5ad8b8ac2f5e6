"""The result of an evaluation: numbers, protocol, configuration, provenance."""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import warnings
from typing import TYPE_CHECKING, Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

from ._version import __version__
from .config import FRAME_PARTS, Breakdowns, EvalConfig
from .constants import AREA_THRESHOLDS_M, FSCORE_KEY, UNGROUPED_PART, Metric
from .errors import InputError, OLV2BenchWarning, clip
from .frames.tasks import DEFAULT_TASK
from .jsonable import to_jsonable
from .tasks import task_spec

if TYPE_CHECKING:  # types only: the result module sits above the metrics without importing them
    from .frames.frame import Token
    from .metrics.aggregate import Aggregate
    from .metrics.evidence import FrameEvidence
    from .tasks import TaskSpec

__all__ = ["Result", "GroundTruthIdentity", "tokens_digest", "frame_table", "lane_frame_table", "assemble_result",
           "FSCORE_KEY"]


def tokens_digest(tokens: Iterable[Sequence[str]]) -> str:
    """SHA-256 (hex) of the sorted frame tokens: the same set of frames gives the same digest, whatever the order."""
    canonical = json.dumps(sorted([str(t) for t in tok] for tok in tokens), separators=(",", ":"))
    return hashlib.sha256(canonical.encode("utf-8", "surrogatepass")).hexdigest()


@dataclasses.dataclass(frozen=True)
class GroundTruthIdentity:
    """Which ground truth a result was scored on, so that two results can be told comparable.

    Attributes
    ----------
    frames : int
        Number of scored frames.
    tokens_sha256 : str
        :func:`tokens_digest` of the scored frames' tokens.
    splits : tuple of str
        The splits the tokens name, sorted.
    point_interval : int or None
        The lane-point subsampling applied when the GT was read from the
        dataset's JSON tree; None when the GT file stores its points as they
        are scored (pickle, Parquet) or when the evaluator was fed frames.
    frames_sha256 : str or None
        SHA-256 of the frame list (``frames=``, ``--frames``) that chose the
        frames, None without one.
    groups_sha256 : str or None
        SHA-256 of the group map (``groups=``, ``--groups``) of the group
        breakdown, None without one.
    """

    frames: int
    tokens_sha256: str
    splits: Tuple[str, ...]
    point_interval: Optional[int] = None
    frames_sha256: Optional[str] = None
    groups_sha256: Optional[str] = None

    @classmethod
    def of(cls, tokens: Sequence[Sequence[str]], point_interval: Optional[int] = None, *,
           frames_sha256: Optional[str] = None, groups_sha256: Optional[str] = None) -> "GroundTruthIdentity":
        """The identity of the frames ``tokens`` (each ``(split, segment_id, timestamp)``)."""
        return cls(
            frames=len(tokens),
            tokens_sha256=tokens_digest(tokens),
            splits=tuple(sorted({str(t[0]) for t in tokens})),
            point_interval=point_interval,
            frames_sha256=frames_sha256,
            groups_sha256=groups_sha256,
        )

    def to_dict(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {
            "frames": self.frames,
            "tokens_sha256": self.tokens_sha256,
            "splits": list(self.splits),
            "point_interval": self.point_interval,
        }
        # Only where used: results scored without a frame list or group map read as before.
        if self.frames_sha256 is not None:
            out["frames_sha256"] = self.frames_sha256
        if self.groups_sha256 is not None:
            out["groups_sha256"] = self.groups_sha256
        return out


def frame_table(results: Sequence["Result"]) -> Dict[str, List[Any]]:
    """The per-frame records of one or more protocols' results (of one task and one frame set) as columns.

    The task's :attr:`~olv2bench.tasks.TaskSpec.frame_table` makes them (the
    built-in tasks': :func:`lane_frame_table`).

    Parameters
    ----------
    results : sequence of Result

    Returns
    -------
    dict of str to list
        Column name to one value a frame, in evaluation order.
    """
    if not results:
        raise ValueError("frame_table needs at least one result")
    if any(r.task != results[0].task for r in results):
        raise ValueError("frame_table: the results are of different tasks")
    own = task_spec(results[0].task).frame_table
    return own(results) if own is not None else lane_frame_table(results)


def lane_frame_table(results: Sequence["Result"]) -> Dict[str, List[Any]]:
    """The per-frame records of one or more protocols' results as columns.

    Counts come once; centerline true positives too (they do not depend on
    the protocol). ``TOP_ll`` / ``TOP_lt`` (and their vertex counts) come per
    result, suffixed with ``_<protocol>`` when there are several, and so do
    the lane-segment task's true positives (``lane_tp_*``, ``area_tp_*``:
    closed GT rings can match differently under the two protocols). A
    lane-segment table adds ``gt_areas`` and ``pred_areas``.

    Parameters
    ----------
    results : sequence of Result
        Results of the same frames (for instance one per protocol).

    Returns
    -------
    dict of str to list
        Column name to one value a frame, in evaluation order.
    """
    if not results:
        raise ValueError("frame_table needs at least one result")
    first = results[0]
    rows = first.per_frame
    cols: Dict[str, List[Any]] = {}
    for i, name in enumerate(("split", "segment_id", "timestamp")):
        cols[name] = [r.token[i] for r in rows]
    segments = task_spec(first.task).areas
    if any(r.task != first.task for r in results):
        raise ValueError("frame_table: the results are of different tasks")
    counts = ("gt_lanes", "pred_lanes", "gt_areas", "pred_areas") if segments else ("gt_lanes", "pred_lanes")
    for name in counts + ("gt_elements", "pred_elements"):
        cols[name] = [getattr(r, name) for r in rows]

    def true_positives(rr: List[Any], suffix: str) -> None:
        for i, t in enumerate(first.config.lane_thresholds_m):
            cols[f"lane_tp_{t:g}m{suffix}"] = [r.lane_tp[i] for r in rr]
        if segments:
            for i, t in enumerate(AREA_THRESHOLDS_M):
                cols[f"area_tp_{t:g}m{suffix}"] = [r.area_tp[i] for r in rr]

    if not segments:
        true_positives(rows, "")
    cols["element_tp"] = [r.element_tp for r in rows]
    for res in results:
        suffix = f"_{res.protocol}" if len(results) > 1 else ""
        rr = res.per_frame
        if [r.token for r in rr] != [r.token for r in rows]:
            raise ValueError("frame_table: the results hold different frames")
        if segments:
            true_positives(rr, suffix)
        for name in ("TOP_ll", "TOP_lt", "TOP_ll_vertices", "TOP_lt_vertices"):
            cols[name + suffix] = [getattr(r, name.lower()) for r in rr]
    return cols


@dataclasses.dataclass(frozen=True)
class Result:
    """Scores of one evaluation under one protocol.

    ``result["OLS"]`` (or ``result[Metric.OLS]``) gives one of the five numbers
    (six for the lane-segment task: ``result["OLUS"]``);
    the details are attributes (``result.lane_ap``, ``result.counts``, ...);
    :meth:`to_dict` and :meth:`to_json` give everything, with the protocol and
    configuration that produced it; ``str(result)`` is the human table that
    ``olv2bench score`` prints.

    Attributes
    ----------
    config : EvalConfig
    metrics : dict of str to float
        ``DET_l``, ``DET_t``, ``TOP_ll``, ``TOP_lt``, ``OLS``; for the
        lane-segment task ``DET_l``, ``DET_a``, ``DET_t``, ``TOP_ll``,
        ``TOP_lt``, ``OLUS``.
    lane_ap : dict of str to float
        AP at each lane threshold (``"1m"``, ``"2m"``, ``"3m"``).
    attribute_ap : dict
        Per traffic-element attribute: AP, GT and predicted counts and whether
        it is vacuous (absent from both sides, so scored 1).
    counts : dict of str to int
        Frames, GT and predicted lanes and traffic elements.
    ties : dict of str to int
        How many confidences tie with another (tie order can move a number
        only where these are non-zero).
    top_vertices : dict of str to int
        How many per-vertex APs each TOP term averages.
    warnings : tuple of str
    f_score : float or None
        The kit's "F-Score for 3D Lane" (``result["F_score"]``), not part of
        OLS; None where SciPy is missing.
    fscore_counts : dict of str to int, or None
        Its recalled, precise, GT and predicted lane counts.
    submission : dict
        Metadata of the submission (method, authors, ...), where known.
    version : str
        olv2bench version.
    task : str
        ``"centerline"``, ``"lanesegment"`` or a registered task's name (:mod:`olv2bench.tasks`).
    area_ap : dict
        Lane-segment task: per area category, AP at each Chamfer threshold.
    ground_truth : GroundTruthIdentity or None
        The frames scored (count, token digest, splits, point interval).
    breakdowns : dict of str to Result
        Parts scored on their own, where asked for: ``close``, ``far``,
        ``intersection``, ``non_intersection``, each segment id and each
        group label.
    breakdown_kinds : dict of str to str
        Which breakdown each part belongs to (``close_far``, ``intersection``,
        ``segment`` or ``group``).
    breakdown_config : Breakdowns or None
        The breakdowns asked for (with the close/far limit).
    evidence : tuple of FrameEvidence
        The per-frame evidence behind the numbers (for :attr:`per_frame`).
    """

    config: EvalConfig
    metrics: Mapping[str, float]
    lane_ap: Mapping[str, float]
    attribute_ap: Mapping[str, Mapping[str, Any]]
    counts: Mapping[str, int]
    ties: Mapping[str, int]
    top_vertices: Mapping[str, int]
    warnings: Tuple[str, ...] = ()
    f_score: Optional[float] = None
    fscore_counts: Optional[Mapping[str, int]] = None
    submission: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    version: str = ""
    task: str = DEFAULT_TASK
    area_ap: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    ground_truth: Optional[GroundTruthIdentity] = None
    breakdowns: Mapping[str, "Result"] = dataclasses.field(default_factory=dict)
    breakdown_kinds: Mapping[str, str] = dataclasses.field(default_factory=dict)
    breakdown_config: Optional[Breakdowns] = None
    evidence: Tuple[Any, ...] = dataclasses.field(default=(), repr=False, compare=False)

    @property
    def per_frame(self) -> List[Any]:
        """One :class:`~olv2bench.metrics.per_frame.FrameRow` a frame, in evaluation order.

        Token, GT and predicted lane and element counts, true positives at
        each lane threshold and of elements, and the frame's TOP_ll / TOP_lt
        per-vertex means under this result's protocol (None without GT
        topology of that kind) with their vertex counts; for the
        lane-segment task the lanes are lane segments, and the rows add the
        areas (counts, true positives at each area threshold).
        """
        own = task_spec(self.task).frame_rows
        if own is not None:
            return own(self.evidence, self.config)
        from .metrics.per_frame import frame_rows

        return frame_rows(self.evidence, self.config)

    def per_frame_pandas(self):
        """:attr:`per_frame` as a ``pandas.DataFrame`` (needs pandas), one row a frame."""
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("per_frame_pandas() needs pandas: pip install pandas") from None
        return pd.DataFrame(frame_table([self]))

    def to_kit_dict(self) -> Dict[str, Dict[str, float]]:
        """The official kit's own result structure (``openlanev2.evaluate``'s return value).

        ``{"OpenLane-V2 Score": {"score", "DET_l", "DET_t", "TOP_ll", "TOP_lt"},
        "F-Score for 3D Lane": {"score"}}``; the F-score entry is there only
        when this result has an F-score. For the lane-segment task, the
        return value of the kit's ``openlanev2.lanesegment.evaluation.evaluate``:
        ``{"OpenLane-V2 UniScore": {"score", "DET_l", "DET_a", "DET_t", "TOP_ll", "TOP_lt"}}``.
        """
        own = task_spec(self.task).kit_dict
        if own is None:
            raise ValueError(f"the {self.task} task has no result structure of the official kit")
        return own(self)

    @property
    def protocol(self) -> str:
        return self.config.protocol.value

    def __getitem__(self, name: Union[str, Metric]) -> float:
        if name == FSCORE_KEY:
            if self.f_score is None:
                raise KeyError(f"{FSCORE_KEY}: not computed (turned off by EvalConfig(f_score=False), or SciPy is missing)")
            return self.f_score
        key = name.value if isinstance(name, enum.Enum) else name
        spec = task_spec(self.task)
        names = spec.metrics
        if key not in names:
            details = [f.name for f in dataclasses.fields(self) if f.name != "metrics"] + ["protocol"]
            valid = names + ((FSCORE_KEY,) if spec.f_score else ())
            raise KeyError(
                f"{name!r} is not a metric: expected one of {', '.join(valid)}; "
                f"the details are attributes: {', '.join('result.' + d for d in details)}"
            )
        return self.metrics[key]

    def keys(self) -> Tuple[str, ...]:
        """The task's metric names (so that ``dict(result)`` gives its five numbers, six for lane segments)."""
        return task_spec(self.task).metrics

    def __str__(self) -> str:
        from .table import format_table

        return format_table([self])

    def to_dict(self) -> Dict[str, Any]:
        """A JSON-ready dict: the five numbers at the top, then the details."""
        out: Dict[str, Any] = {"protocol": self.protocol}
        spec = task_spec(self.task)
        if spec.name != DEFAULT_TASK:
            out["task"] = self.task
        out.update({m: float(self.metrics[m]) for m in spec.metrics})
        if spec.f_score:  # the lane-segment task has no F-score
            out[FSCORE_KEY] = None if self.f_score is None else float(self.f_score)
            out["fscore_counts"] = None if self.fscore_counts is None else dict(self.fscore_counts)
        out["lane_ap"] = dict(self.lane_ap)
        if spec.areas:
            out["area_ap"] = {k: dict(v) for k, v in self.area_ap.items()}
        out.update(
            {
                "attribute_ap": {k: dict(v) for k, v in self.attribute_ap.items()},
                "counts": dict(self.counts),
                "ties": dict(self.ties),
                "top_vertices": dict(self.top_vertices),
                "config": self.config.to_dict(),
                "ground_truth": self.ground_truth.to_dict() if self.ground_truth is not None else None,
                "warnings": list(self.warnings),
                "submission": to_jsonable(self.submission),
                "olv2bench_version": self.version,
            }
        )
        if self.breakdown_config:
            out["breakdown_config"] = self.breakdown_config.to_dict()
            out["breakdowns"] = {name: r.part_dict(self.breakdown_kinds.get(name, ""))
                                 for name, r in self.breakdowns.items()}
        return out

    def part_dict(self, kind: str = "") -> Dict[str, Any]:
        """A compact dict of a breakdown part: the five numbers, counts, TOP vertices, warnings."""
        out: Dict[str, Any] = {m: float(self.metrics[m]) for m in task_spec(self.task).metrics}
        if kind:
            out["kind"] = kind
        if kind == "group":  # a group's size: how many frames and segments its numbers rest on
            out["frames"] = len(self.evidence)
            out["segments"] = self.segment_count
        out.update({"counts": dict(self.counts), "top_vertices": dict(self.top_vertices),
                    "warnings": list(self.warnings)})
        return out

    @property
    def segment_count(self) -> int:
        """How many segments the scored frames are of (by split and segment id)."""
        return len({tuple(ev.token[:2]) for ev in self.evidence})

    def to_json(self, indent: Optional[int] = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent, sort_keys=False)


def assemble_result(
    evidence: Sequence[Any],
    config: EvalConfig,
    submission: Mapping[str, Any],
    *,
    notes: Sequence[str] = (),
    point_interval: Optional[int] = None,
    breakdowns: Optional[Breakdowns] = None,
    label: str = "",
    spec: "TaskSpec",
    agg: Optional["Aggregate"] = None,
    groups: Optional[Mapping[Token, Optional[str]]] = None,
    frames_sha256: Optional[str] = None,
    groups_sha256: Optional[str] = None,
) -> Result:
    """The result of ``evidence``; ``notes`` (already warned about) join its warnings.

    ``breakdowns`` adds the parts' results; ``label`` names the part in its
    warnings; ``spec`` is the task of the evidence; ``agg``
    is the aggregate of ``evidence`` under ``config`` where already computed
    (:func:`~olv2bench.metrics.aggregate.aggregate_protocols` shares DET between protocols).
    ``groups`` labels every frame for the group breakdown (None: no label);
    ``frames_sha256`` and ``groups_sha256`` go into the ground-truth identity.
    """
    if not evidence:
        raise ValueError("no frame to score: a result needs at least one frame")
    if agg is None:
        agg = spec.aggregate(evidence, config)
    for w in agg.warnings:
        warnings.warn(f"{label}: {w}" if label else w, OLV2BenchWarning, stacklevel=3)
    parts: Dict[str, Result] = {}
    kinds: Dict[str, str] = {}

    def add(kind: str, members: Mapping[str, Sequence[Any]], what: str = "") -> None:
        # One part per member list, in order; ``what`` names the part (segment id, group label) where a name clashes,
        # and the kind then heads the part's label in its warnings.
        for name, evs in members.items():
            if name in parts:
                raise InputError(f"{what} {clip(name)!r} is also the name of another breakdown part; "
                                 f"score the {kind} breakdown on its own")
            parts[name] = assemble_result(evs, config, {}, point_interval=point_interval, spec=spec,
                                          label=f"{kind + ' ' if what else ''}{clip(name)} ({config.protocol.value})")
            kinds[name] = kind

    if breakdowns:
        for kind, names in FRAME_PARTS.items():
            if getattr(breakdowns, kind):
                for name in names:
                    if any(name not in ev.parts for ev in evidence):
                        raise ValueError(f"the evidence has no {name!r} part; compute it with breakdowns={kind!r}")
                add(kind, {name: [ev.parts[name] for ev in evidence] for name in names})
        if breakdowns.segment:
            add("segment", _segments(evidence), "segment id")
        if breakdowns.group:
            if groups is None:
                raise ValueError("the group breakdown needs every frame's group label")
            add("group", _groups(evidence, groups), "group label")
    return Result(
        config=config,
        metrics=agg.metrics,
        lane_ap=agg.lane_ap,
        attribute_ap=agg.attribute_ap,
        counts=agg.counts,
        ties=agg.ties,
        top_vertices=agg.top_vertices,
        warnings=tuple(notes) + agg.warnings,
        f_score=agg.f_score,
        fscore_counts=agg.fscore_counts,
        submission=dict(submission),
        version=__version__,
        task=spec.name,
        area_ap=agg.area_ap,
        ground_truth=GroundTruthIdentity.of([e.token for e in evidence], point_interval,
                                            frames_sha256=frames_sha256, groups_sha256=groups_sha256),
        breakdowns=parts,
        breakdown_kinds=kinds,
        breakdown_config=breakdowns if breakdowns else None,
        evidence=tuple(evidence),
    )


def _segments(evidence: Sequence[FrameEvidence]) -> Dict[str, List[FrameEvidence]]:
    """Frames by segment, in order of first appearance (keyed ``split/segment`` where ids repeat across splits)."""
    groups: Dict[Tuple[str, str], List[FrameEvidence]] = {}
    for ev in evidence:
        groups.setdefault((ev.token[0], ev.token[1]), []).append(ev)
    seen: Dict[str, int] = {}
    for _, seg in groups:
        seen[seg] = seen.get(seg, 0) + 1
    return {(f"{split}/{seg}" if seen[seg] > 1 else seg): evs for (split, seg), evs in groups.items()}


def _groups(evidence: Sequence[FrameEvidence], labels: Mapping[Token, Optional[str]]) -> Dict[str, List[FrameEvidence]]:
    """Frames by group label, in order of first appearance; the unlabelled ones last, as :data:`UNGROUPED_PART`."""
    out: Dict[str, List[FrameEvidence]] = {}
    rest: List[FrameEvidence] = []
    for ev in evidence:
        name = labels.get(ev.token)
        if name is None:
            rest.append(ev)
        else:
            out.setdefault(name, []).append(ev)
    if rest:
        if UNGROUPED_PART in out:
            raise InputError(f"the group map uses the label {UNGROUPED_PART!r}, which names the frames without a "
                             "label; rename it")
        out[UNGROUPED_PART] = rest
    return out

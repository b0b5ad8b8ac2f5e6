"""The lane-segment task: lane segments (centerline and lanelines), areas and traffic elements, scored by the
OpenLane-V2 UniScore.

Its frames are :class:`~olv2bench.frames.lanesegment.LaneSegmentFrame`, its
evidence :class:`~olv2bench.metrics.lanesegment_eval.LaneSegmentEvidence`
(lane matches can differ between protocols: one aggregate a protocol).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Mapping

from ..constants import (
    BREAKDOWN_COUNTS,
    COUNT_FRAMES,
    COUNT_GT_AREAS,
    COUNT_GT_LANE_SEGMENTS,
    COUNT_GT_TRAFFIC_ELEMENTS,
    COUNT_PRED_AREAS,
    COUNT_PRED_LANE_SEGMENTS,
    COUNT_PRED_TRAFFIC_ELEMENTS,
    LANESEGMENT_METRIC_NAMES,
    LaneSegmentMetric,
    Task,
)
from ..frames.tasks import FRAME_SPECS
from ..metrics.evidence_io import LANESEGMENT_EVIDENCE_MEMBERS, lanesegment_evidence_arrays, read_lanesegment_evidence
from ..metrics.lanesegment_eval import LaneSegmentEvidence, aggregate_lanesegment, lanesegment_evidence
from ..metrics.ols import olus
from ..metrics.per_frame import frame_rows
from . import TOP_PROTOCOL_NOTE, EvidenceCodec, TaskFormats, TaskSpec, register_task

__all__ = ["SPEC"]


def _overall(parts: Mapping[str, Any]) -> Any:
    return olus(parts["DET_l"], parts["DET_a"], parts["DET_t"], parts["TOP_ll"], parts["TOP_lt"])


def _evidence(pairs, config, protocols, breakdowns):
    return list(lanesegment_evidence(pairs, config, protocols, breakdowns=breakdowns))


def _kit_dict(result: Any) -> Dict[str, Dict[str, float]]:
    terms = {m: float(result.metrics[m]) for m in LANESEGMENT_METRIC_NAMES if m != LaneSegmentMetric.OLUS.value}
    return {"OpenLane-V2 UniScore": {"score": float(result.metrics[LaneSegmentMetric.OLUS.value]), **terms}}


def _count_line(c: Mapping[str, int]) -> str:
    return (f"{c[COUNT_FRAMES]} frames; lane segments {c[COUNT_GT_LANE_SEGMENTS]} GT / {c[COUNT_PRED_LANE_SEGMENTS]} "
            f"predicted; areas {c[COUNT_GT_AREAS]} GT / {c[COUNT_PRED_AREAS]} predicted; "
            f"traffic elements {c[COUNT_GT_TRAFFIC_ELEMENTS]} GT / {c[COUNT_PRED_TRAFFIC_ELEMENTS]} predicted")


def _tree_files(root, split):
    from ..io.json_tree import find_frame_files

    return find_frame_files(root, split, lanesegment=True)


def _read_tree(root, split, point_interval, frames):
    from ..errors import InputError
    from ..io.lanesegment_tree import load_lanesegment_tree

    if point_interval is not None:
        raise InputError("{option} applies to centerline trees; lane segments are resampled "
                         "to fixed point counts", source=root, option="point_interval")
    return load_lanesegment_tree(root, split=split, frames=frames)


def _read_parquet(path, kind):
    from ..io import parquet_lanesegment as pq

    return pq.read_ls_ground_truth(path) if kind == "ground_truth" else pq.read_ls_predictions(path)


def _write_parquet(data, path, kind, options):
    from ..io import parquet_lanesegment as pq

    options = dict(options)
    progress = options.pop("progress", None)  # the lane-segment writers write in one go: told once, at the end
    write = pq.write_ls_ground_truth if kind == "ground_truth" else pq.write_ls_predictions
    n = write(data, path, **options)
    if progress:
        progress(n, n)
    return n


def _parquet_kind(path):
    from ..io.parquet_lanesegment import ls_parquet_kind

    return ls_parquet_kind(path)


def _to_official(frame, predictions):
    from ..io.pickle_write import ls_frame_to_official

    return ls_frame_to_official(frame, predictions)


#: The lane-segment task's spec.
SPEC = register_task(TaskSpec(
    **{f.name: getattr(FRAME_SPECS[Task.LANESEGMENT.value], f.name)
       for f in dataclasses.fields(FRAME_SPECS[Task.LANESEGMENT.value])},
    metric_names=LANESEGMENT_METRIC_NAMES,
    overall_score=_overall,
    evidence_fn=_evidence,
    aggregate_fn=aggregate_lanesegment,
    breakdown_kinds=("close_far", "intersection", "segment", "group"),
    frame_rows=frame_rows,
    frame_views=True,
    areas=True,
    kit_dict=_kit_dict,
    count_line=_count_line,
    part_columns=(("GT/pred segments", COUNT_GT_LANE_SEGMENTS, COUNT_PRED_LANE_SEGMENTS, 18),
                  ("GT/pred areas", COUNT_GT_AREAS, COUNT_PRED_AREAS, 15)),
    breakdown_counts=BREAKDOWN_COUNTS[Task.LANESEGMENT],
    legend="OLUS = (DET_l + DET_a + DET_t + sqrt(TOP_ll) + sqrt(TOP_lt)) / 5",
    protocol_note=TOP_PROTOCOL_NOTE,
    evidence_codec=EvidenceCodec(evidence_type=LaneSegmentEvidence, members=LANESEGMENT_EVIDENCE_MEMBERS,
                                 encode=lanesegment_evidence_arrays, decode=read_lanesegment_evidence),
    resample=True,
    formats=TaskFormats(tree_files=_tree_files, read_tree=_read_tree, read_parquet=_read_parquet,
                        write_parquet=_write_parquet, parquet_kind=_parquet_kind, to_official=_to_official),
    breakdowns_note_md=("Close (every centerline point \\|x\\| at most {x} m) and far lane segments, areas by "
                        "their own points, GT and predictions filtered alike, topology restricted to the kept "
                        "segments; intersection / non_intersection (GT by its is_intersection_or_connector flag, "
                        "predictions by their nearest GT segment, areas all kept; only where the GT has the flag); "
                        "traffic elements all kept; then each scene segment on its own:"),
    close_far_note="close: every centerline point of a segment, and every point of an area, within |x| <= {x:g} m; "
                   "far: the others",
), replace=True)

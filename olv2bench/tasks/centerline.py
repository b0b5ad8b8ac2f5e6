"""The centerline task ("OpenLane Topology"): lane centerlines and traffic elements, scored by the OpenLane-V2 Score.

Its frames are :class:`~olv2bench.frames.frame.Frame` (validated by
:mod:`olv2bench.frames.frame`), its evidence
:class:`~olv2bench.metrics.evidence.FrameEvidence`; DET, the F-score and the
counts are shared between protocols (:func:`~olv2bench.metrics.aggregate.aggregate_protocols`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Mapping

from ..constants import (
    BREAKDOWN_COUNTS,
    COUNT_FRAMES,
    COUNT_GT_LANES,
    COUNT_GT_TRAFFIC_ELEMENTS,
    COUNT_PRED_LANES,
    COUNT_PRED_TRAFFIC_ELEMENTS,
    FSCORE_KEY,
    METRIC_NAMES,
    Task,
)
from ..frames.tasks import FRAME_SPECS
from ..metrics.aggregate import aggregate, aggregate_protocols
from ..metrics.evidence import FrameEvidence, frames_evidence
from ..metrics.evidence_io import FRAME_EVIDENCE_MEMBERS, frame_evidence_arrays, read_frame_evidence
from ..metrics.ols import ols
from ..metrics.per_frame import frame_rows
from . import TOP_PROTOCOL_NOTE, EvidenceCodec, TaskFormats, TaskSpec, register_task

__all__ = ["SPEC"]


def _overall(parts: Mapping[str, Any]) -> Any:
    return ols(parts["DET_l"], parts["DET_t"], parts["TOP_ll"], parts["TOP_lt"])


def _evidence(pairs, config, protocols, breakdowns):
    return list(frames_evidence(pairs, config, protocols, breakdowns=breakdowns))


def _kit_dict(result: Any) -> Dict[str, Dict[str, float]]:
    m = result.metrics
    out: Dict[str, Dict[str, float]] = {
        "OpenLane-V2 Score": {
            "score": float(m["OLS"]),
            "DET_l": float(m["DET_l"]),
            "DET_t": float(m["DET_t"]),
            "TOP_ll": float(m["TOP_ll"]),
            "TOP_lt": float(m["TOP_lt"]),
        }
    }
    if result.f_score is not None:
        out["F-Score for 3D Lane"] = {"score": float(result.f_score)}
    return out


def _count_line(c: Mapping[str, int]) -> str:
    return (f"{c[COUNT_FRAMES]} frames; lanes {c[COUNT_GT_LANES]} GT / {c[COUNT_PRED_LANES]} predicted; "
            f"traffic elements {c[COUNT_GT_TRAFFIC_ELEMENTS]} GT / {c[COUNT_PRED_TRAFFIC_ELEMENTS]} predicted")


def _tree_files(root, split):
    from ..io.json_tree import find_frame_files

    return find_frame_files(root, split)


def _read_tree(root, split, point_interval, frames):
    from ..io.json_tree import load_json_tree

    return load_json_tree(root, split=split, point_interval=point_interval, frames=frames)


def _read_parquet(path, kind):
    from ..io import parquet_io

    return parquet_io.read_ground_truth(path) if kind == "ground_truth" else parquet_io.read_predictions(path)


def _write_parquet(data, path, kind, options):
    from ..io import parquet_io

    write = parquet_io.write_ground_truth if kind == "ground_truth" else parquet_io.write_predictions
    return write(data, path, **options)


def _parquet_kind(path):
    from ..io.parquet_io import parquet_kind

    return parquet_kind(path)


def _to_official(frame, predictions):
    from ..io.pickle_write import frame_to_official

    return frame_to_official(frame, predictions)


#: The centerline task's spec.
SPEC = register_task(TaskSpec(
    **{f.name: getattr(FRAME_SPECS[Task.CENTERLINE.value], f.name)
       for f in dataclasses.fields(FRAME_SPECS[Task.CENTERLINE.value])},
    metric_names=METRIC_NAMES,
    overall_score=_overall,
    evidence_fn=_evidence,
    aggregate_fn=aggregate,
    aggregate_protocols=aggregate_protocols,
    breakdown_kinds=("close_far", "intersection", "segment", "group"),
    frame_rows=frame_rows,
    frame_views=True,
    f_score=True,
    board_breakdowns=True,
    kit_dict=_kit_dict,
    count_line=_count_line,
    part_columns=(("GT/pred lanes", COUNT_GT_LANES, COUNT_PRED_LANES, 18),),
    breakdown_counts=BREAKDOWN_COUNTS[Task.CENTERLINE],
    legend=f"OLS = (DET_l + DET_t + sqrt(TOP_ll) + sqrt(TOP_lt)) / 4; {FSCORE_KEY} (the kit's F-Score for 3D Lane) "
           "is not part of it",
    protocol_note=TOP_PROTOCOL_NOTE,
    evidence_codec=EvidenceCodec(evidence_type=FrameEvidence, members=FRAME_EVIDENCE_MEMBERS, encode=frame_evidence_arrays,
                                 decode=read_frame_evidence),
    resample=True,
    formats=TaskFormats(tree_files=_tree_files, read_tree=_read_tree, read_parquet=_read_parquet,
                        write_parquet=_write_parquet, parquet_kind=_parquet_kind, to_official=_to_official),
    breakdowns_note_md=("Close (every point \\|x\\| at most {x} m) and far lanes, GT and predictions "
                        "filtered alike, topology restricted to the kept lanes; intersection / non_intersection (GT "
                        "by its is_intersection_or_connector flag, predictions by their nearest GT lane; only where "
                        "the GT has the flag); then each segment on its own:"),
    close_far_note="close: every lane point within |x| <= {x:g} m; far: the other lanes",
), replace=True)

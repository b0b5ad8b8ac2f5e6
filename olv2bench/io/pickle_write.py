"""The official pickle formats, written: frames as the official per-frame dicts, collections as pickles."""

from __future__ import annotations

import os
import pickle
from typing import Any, Callable, Dict, List, Union

import numpy as np

from ..errors import InputError
from ..frames.dataset import GroundTruth, Predictions
from ..frames.tasks import frame_spec
from ._atomic import AtomicFile

__all__ = ["frame_to_official", "ls_frame_to_official", "official_writer", "dump_predictions", "dump_ground_truth"]

PathLike = Union[str, "os.PathLike[str]"]


def _lane_extras(entry: Dict[str, Any], frame: Any, i: int, predictions: bool) -> Dict[str, Any]:
    """``entry`` (lane or lane segment ``i``) with its confidence, or with its GT intersection flag where it has one."""
    from ..frames.frame import INTERSECTION_KEY

    if predictions:
        entry["confidence"] = float(frame.lane_conf[i])
    elif frame.lane_intersection is not None:
        entry[INTERSECTION_KEY] = bool(frame.lane_intersection[i])
    return entry


def _elements(frame: Any, predictions: bool, first_id: int) -> List[Dict[str, Any]]:
    """The frame's traffic elements as official dicts (ids ``first_id``, ``first_id + 1``, ... where it has none)."""
    from ..frames.fields import RANK_DTYPE

    elements = []
    for j in range(frame.num_elements):
        te = {
            "id": frame.elements.ids[j] if frame.elements.ids else first_id + j,
            "category": frame.elements.category[j] if frame.elements.category else None,
            "attribute": int(frame.elements.attr[j]),
            "points": frame.elements.boxes[j].astype(RANK_DTYPE[int(frame.elements.box_rank[j])]),
        }
        if predictions:
            te["confidence"] = float(frame.elements.conf[j])
        elements.append(te)
    return elements


def _topology(matrix: np.ndarray, predictions: bool) -> np.ndarray:
    """A topology matrix as written: predicted confidences in their narrowest float type, GT as int8."""
    from ..frames.fields import RANK_DTYPE
    from ..frames.frame import narrowest_rank

    return matrix.astype(RANK_DTYPE[narrowest_rank(matrix)]) if predictions else matrix.astype(np.int8)


def frame_to_official(frame, predictions: bool) -> Dict[str, Any]:
    """A frame as the official per-frame dict (``annotation`` or ``predictions``)."""
    lanes = [_lane_extras({"id": frame.lane_ids[i] if frame.lane_ids else i, "points": pts}, frame, i, predictions)
             for i, pts in enumerate(frame.lane_points)]
    return {"lane_centerline": lanes, "traffic_element": _elements(frame, predictions, 10_000),
            "topology_lclc": _topology(frame.topology_ll, predictions),
            "topology_lcte": _topology(frame.topology_lt, predictions)}


#: The three lines of a lane segment: official key, LaneSegmentFrame attribute.
_LS_LINES = (("centerline", "centerline"), ("left_laneline", "left"), ("right_laneline", "right"))


def ls_frame_to_official(frame: Any, predictions: bool) -> Dict[str, Any]:
    """A lane-segment frame (:class:`~olv2bench.frames.lanesegment.LaneSegmentFrame`) as the official
    per-frame dict (``annotation`` or ``predictions``)."""
    segments = []
    for i in range(frame.num_lanes):
        seg = {"id": frame.lane_ids[i] if frame.lane_ids else i}
        seg.update({key: getattr(frame, side).line(i) for key, side in _LS_LINES})
        segments.append(_lane_extras(seg, frame, i, predictions))
    areas = []
    for i in range(frame.num_areas):
        a = {"id": frame.area_ids[i] if frame.area_ids else i, "category": int(frame.area_category[i]),
             "points": frame.area.line(i)}
        if predictions:
            a["confidence"] = float(frame.area_conf[i])
        areas.append(a)
    return {"lane_segment": segments, "area": areas, "traffic_element": _elements(frame, predictions, 0),
            "topology_lsls": _topology(frame.topology_ll, predictions),
            "topology_lste": _topology(frame.topology_lt, predictions)}


def official_writer(task: str) -> Callable[[Any, bool], Dict[str, Any]]:
    """The task's frame-to-official-dict writer (:attr:`olv2bench.tasks.TaskFormats.to_official`).

    Raises
    ------
    InputError
        The task has no official per-frame dicts olv2bench writes.
    """
    formats = getattr(frame_spec(task), "formats", None)
    write = None if formats is None else formats.to_official
    if write is None:
        raise InputError(f"the {task} task has no official pickle format olv2bench writes")
    return write


def dump_predictions(predictions: Predictions, path: PathLike) -> int:
    """Write predictions (of either task) as an official submission pickle. Returns the frame count."""
    official = official_writer(predictions.task)
    data = dict(predictions.metadata)
    data["results"] = {t: {"predictions": official(f, True)} for t, f in predictions.frames.items()}
    _atomic_pickle(data, path)
    return len(predictions.frames)


def dump_ground_truth(ground_truth: GroundTruth, path: PathLike) -> int:
    """Write ground truth (of either task) as an official collection pickle. Returns the frame count."""
    official = official_writer(ground_truth.task)
    data = {
        t: {"segment_id": t[1], "timestamp": t[2], "annotation": official(f, False)}
        for t, f in ground_truth.frames.items()
    }
    for t, meta in ground_truth.meta.items():  # the frames' dataset and log, as the kit's collections keep them
        if t in data:
            data[t]["meta_data"] = {k: v for k, v in (("source", meta.source), ("source_id", meta.source_id))
                                    if v is not None}
    _atomic_pickle(data, path)
    return len(ground_truth.frames)


def _atomic_pickle(data: Any, path: PathLike) -> None:
    with AtomicFile(path) as fh:
        pickle.dump(data, fh, protocol=4)

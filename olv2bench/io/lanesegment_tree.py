"""Lane-segment ground truth from the dataset's JSON tree (``info/<timestamp>-ls.json``).

The official lane-segment preprocessing resamples every line to a fixed
number of points evenly spaced along its length in the ground plane (x, y),
z interpolated, as shapely's ``LineString.interpolate`` (GEOS) does, and
stores them as float32: 10 points a centerline and laneline, 20 an area by
default. :func:`resample_lines` reproduces that to the last bit: the
distances are ``numpy.linspace(0, length, n)`` with the length summed segment
by segment, each distance falls in the first segment whose cumulative end
lies beyond it, and the point is ``(p1 - p0) * fraction + p0`` per coordinate.
A closed ring keeps its repeated closing point (the last distance is the
whole length, which resolves to the last point). Traffic-element corners
become float32, as in the official collection; topology is kept as given (the
official int8 would wrap 257 to 1 and truncate 0.5 to 0) for the frame rules to
check, which hold 0 and 1 exactly either way.
"""

from __future__ import annotations

import json
import os
from typing import List, Mapping, Optional, Sequence, cast

import numpy as np

from ..constants import RESAMPLE_ENTRIES_PER_BATCH
from ..errors import InputError
from ..frames.dataset import GroundTruth
from ..frames.frame import INTERSECTION_KEY
from ..frames.lanesegment import LaneSegmentFrame, ls_gt_frame
from ..frames.rules import warn_out_of_range
from ..frames.selection import FrameList
from ._atomic import write_atomic
from .json_tree import (
    annotation_copy,
    as_array,
    convert_elements_and_topology,
    element_dicts,
    find_frame_files,
    frame_folders,
    json_scalar,
    listed_frame_files,
    read_tree_frames,
    tree_folder,
    written_meta,
)

__all__ = ["DEFAULT_N_POINTS", "resample_lines", "load_lanesegment_tree", "write_lanesegment_tree"]

#: Points a line keeps in the official lane-segment collection.
DEFAULT_N_POINTS: Mapping[str, int] = {"centerline": 10, "left_laneline": 10, "right_laneline": 10, "area": 20}


def resample_lines(lines: Sequence[np.ndarray], n: int) -> List[np.ndarray]:
    """Resample polylines to ``n`` points evenly spaced along their ground-plane length.

    Parameters
    ----------
    lines : sequence of numpy.ndarray of float64, shape (m_i, 3), m_i >= 2
    n : int
        Points a resampled line has (n >= 2).

    Returns
    -------
    list of numpy.ndarray of float32, shape (n, 3)
    """
    if not lines:
        return []
    # Lines of one length at a time: padding every line to the longest would let one long line
    # in a frame of many short ones claim (lines x longest) memory. The arithmetic of a line
    # does not depend on the others, so the points are the same.
    counts = np.array([len(p) for p in lines])
    out: List[np.ndarray] = [np.zeros((0, 3), np.float32)] * len(lines)
    for m in np.unique(counts).tolist():
        which = np.flatnonzero(counts == m)
        # A bounded number of comparisons (points x n) a batch: (lines, n, segments) booleans below.
        step = max(1, RESAMPLE_ENTRIES_PER_BATCH // max(1, m * n))
        for lo in range(0, len(which), step):
            part = which[lo : lo + step]
            for i, pts in zip(part.tolist(), _resample_equal([lines[i] for i in part.tolist()], n)):
                out[i] = pts
    return out


def _resample_equal(lines: Sequence[np.ndarray], n: int) -> List[np.ndarray]:
    """:func:`resample_lines` of lines with the same number of points."""
    lengths = np.array([len(p) for p in lines])
    S = int(lengths.max()) - 1  # segments of the longest line
    L = len(lines)
    pts = np.zeros((L, S + 1, 3))
    for i, p in enumerate(lines):
        pts[i, : len(p)] = p
    d = pts[:, 1:, :2] - pts[:, :-1, :2]
    seg = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])  # (L, S)
    valid = np.arange(S)[None, :] < (lengths - 1)[:, None]
    seg[~valid] = 0.0
    end = np.cumsum(seg, axis=1)  # cumulative length at each segment's end, summed in order
    total = end[np.arange(L), lengths - 2]
    # numpy.linspace(0, total, n) of each line: k * (total / (n - 1)), the last one exactly the total.
    x = np.arange(n)[None, :] * (total / (n - 1))[:, None]
    x[:, -1] = total
    # The first segment whose end lies beyond x (S where none: the end point).
    beyond = np.where(valid, end, np.inf)
    idx = (beyond[:, None, :] <= x[:, :, None]).sum(axis=2)  # (L, n)
    at_end = idx >= (lengths - 1)[:, None]
    i = np.minimum(idx, S - 1)
    rows = np.arange(L)[:, None]
    start = np.where(i == 0, 0.0, end[rows, np.maximum(i - 1, 0)])
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = (x - start) / seg[rows, i]
    p0, p1 = pts[rows, i], pts[rows, i + 1]
    out = (p1 - p0) * frac[..., None] + p0
    out = np.where((frac <= 0.0)[..., None], p0, out)
    out = np.where((frac >= 1.0)[..., None], p1, out)
    out = np.where(at_end[..., None], pts[np.arange(L), lengths - 1][:, None, :], out)
    out = np.where((x <= 0.0)[..., None], pts[:, :1], out)
    return [o.astype(np.float32) for o in out]


#: The largest float32: the official collection stores every point in float32.
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _points(value, field: str, path: str) -> np.ndarray:
    try:
        arr = as_array(value)
        if arr.dtype.kind == "O":  # integers beyond int64, or ragged lists
            arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"malformed points ({str(exc)[:100]})", source=path, field=field) from None
    if arr.dtype.kind not in "fiub":  # a string is not a coordinate
        raise InputError(f"expected numbers, got an array of dtype {arr.dtype}", source=path, field=field)
    if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) < 2:
        raise InputError(f"expected a list of at least 2 [x, y, z] points, got shape {arr.shape}", source=path, field=field)
    arr = arr.astype(np.float64)
    if not (np.abs(arr) <= _FLOAT32_MAX).all():  # the official collection's float32 would make it inf
        raise InputError(f"coordinates must be finite numbers within the float32 range (|x| <= {_FLOAT32_MAX:.4g})",
                         source=path, field=field)
    return arr


def _convert(annotation: dict, n_points: Mapping[str, int], path: str) -> dict:
    """The official lane-segment collection's conversions, without touching the parsed JSON.

    Only keys that are present are converted; a missing key is left missing for the frame
    rules to report (as in :mod:`olv2bench.io.json_tree`).
    """
    out = annotation_copy(annotation, path)
    try:
        if "lane_segment" in annotation:
            segments = annotation["lane_segment"]
            if not isinstance(segments, list) or not all(isinstance(s, dict) for s in segments):
                raise InputError("expected a list of objects", source=path, field="lane_segment")
            resampled = {}
            for key in ("centerline", "left_laneline", "right_laneline"):
                raw = [_points(s[key], f"lane_segment[{i}].{key}", path) for i, s in enumerate(segments)]
                resampled[key] = resample_lines(raw, n_points[key])
            out["lane_segment"] = [
                dict(s, **{key: resampled[key][i] for key in resampled}) for i, s in enumerate(segments)
            ]
        if "area" in annotation:
            areas = annotation["area"]
            if not isinstance(areas, list) or not all(isinstance(a, dict) for a in areas):
                raise InputError("expected a list of objects", source=path, field="area")
            area_pts = resample_lines([_points(a["points"], f"area[{i}].points", path) for i, a in enumerate(areas)],
                                      n_points["area"])
            out["area"] = [dict(a, points=p) for a, p in zip(areas, area_pts)]
        with np.errstate(over="ignore", invalid="ignore"):
            convert_elements_and_topology(annotation, out, ("topology_lsls", "topology_lste"))
    except InputError:
        raise
    except KeyError as exc:
        raise InputError(f"malformed annotation (missing key {str(exc)[:60]})", source=path) from None
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"malformed annotation ({type(exc).__name__}: {str(exc)[:100]})", source=path) from None
    return out


def load_lanesegment_tree(path, split: Optional[str] = None, n_points: Optional[Mapping[str, int]] = None,
                          frames: Optional[FrameList] = None) -> GroundTruth:
    """Read lane-segment ground truth from the dataset's JSON tree.

    Parameters
    ----------
    path, split, frames
        As in :func:`~olv2bench.io.json_tree.load_json_tree` (the dataset root, a
        split folder or a segment folder; the split to read at a root; the
        frames to read, in the list's order).
    n_points : dict, optional
        Points per resampled line, by kind (default :data:`DEFAULT_N_POINTS`).
    """
    source = tree_folder(path)
    counts = dict(DEFAULT_N_POINTS)
    counts.update(n_points or {})
    if any(int(v) < 2 for v in counts.values()):
        raise InputError(f"every line needs at least 2 points, got {counts}")
    files = (find_frame_files(source, split, lanesegment=True) if frames is None
             else listed_frame_files(source, frames, split, lanesegment=True))
    # The centerline tree's reading and limits: regular file, size, UTF-8, no NaN.
    out, meta = read_tree_frames(files, lambda token, annotation, file: ls_gt_frame(
        token, _convert(annotation, counts, file)))
    warn_out_of_range(out.values(), "ground truth", source)
    return GroundTruth(frames=out, source=source, task="lanesegment", meta=meta)  # type: ignore[arg-type]


def write_lanesegment_tree(ground_truth: GroundTruth, root) -> int:
    """Write lane-segment ground truth as ``<split>/<segment>/info/<timestamp>-ls.json`` (for tests and demos).

    The points are written as they are (reading the tree back resamples
    them). Returns the number of files.
    """
    root = os.fspath(root)
    count = 0
    if not all(isinstance(fr, LaneSegmentFrame) for fr in ground_truth.frames.values()):
        raise TypeError("write_lanesegment_tree needs lane-segment frames")
    folders = frame_folders(ground_truth.frames, root)  # every token part checked before anything is written
    for (split, seg, ts), frame_ in ground_truth.frames.items():
        fr = cast(LaneSegmentFrame, frame_)  # checked above
        folder = folders[(split, seg, ts)]
        segments = [
            {"id": json_scalar(fr.lane_ids[i]) if fr.lane_ids else i,
             "centerline": fr.centerline.line(i).astype(np.float64).tolist(),
             "left_laneline": fr.left.line(i).astype(np.float64).tolist(),
             "right_laneline": fr.right.line(i).astype(np.float64).tolist(),
             **({} if fr.lane_intersection is None else {INTERSECTION_KEY: bool(fr.lane_intersection[i])})}
            for i in range(fr.num_lanes)
        ]
        areas = [
            {"id": json_scalar(fr.area_ids[i]) if fr.area_ids else i, "category": int(fr.area_category[i]),
             "points": fr.area.line(i).astype(np.float64).tolist()}
            for i in range(fr.num_areas)
        ]
        elements = element_dicts(fr)
        frame = {
            "version": "v2.1",
            "segment_id": seg,
            "timestamp": ts,
            "meta_data": written_meta(ground_truth, (split, seg, ts), "olv2bench.write_lanesegment_tree"),
            "annotation": {
                "lane_segment": segments,
                "area": areas,
                "traffic_element": elements,
                "topology_lsls": fr.topology_ll.astype(int).tolist(),
                "topology_lste": fr.topology_lt.astype(int).tolist(),
            },
        }
        write_atomic(os.path.join(folder, ts + "-ls.json"), json.dumps(frame))
        count += 1
    return count


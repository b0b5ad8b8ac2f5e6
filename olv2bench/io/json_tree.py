"""Ground truth from the dataset's own JSON tree.

The OpenLane-V2 layout is ``<root>/<split>/<segment_id>/info/<timestamp>.json``
(plus Map Element Bucket files ``<timestamp>-ls.json``, which are skipped).
The path may be the root (then ``split`` picks the split when it holds
several), a split folder, or one segment folder. As the official
preprocessing does, lane points are subsampled ``points[::N]`` with N = 20 for
val and test (201 -> 11 points) and 1 for train, stored as float32; traffic
element corners as float32; topology as int8. Frames are ordered by segment
and timestamp, the order of the official collection pickles.
"""

from __future__ import annotations

import json
import os
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..errors import InputError
from ..frames.dataset import GroundTruth
from ..frames.frame import Frame, Token, gt_frame

__all__ = ["load_json_tree", "write_json_tree", "default_point_interval", "find_frame_files"]


def default_point_interval(split: str) -> int:
    """20 for val and test (the official collection's subsampling), 1 otherwise."""
    return 20 if split in ("val", "test") else 1


def _is_segment(path: str) -> bool:
    return os.path.isdir(os.path.join(path, "info"))


def _subdirs(path: str) -> List[str]:
    try:
        return sorted(d for d in os.listdir(path) if os.path.isdir(os.path.join(path, d)))
    except OSError as exc:
        raise InputError(f"cannot be listed ({exc.strerror})", source=path) from None


def find_frame_files(root: str, split: Optional[str] = None, lanesegment: bool = False) -> List[Tuple[Token, str]]:
    """Every frame file below ``root``, as ``(token, path)`` in evaluation order.

    With ``lanesegment``, the lane-segment files ``info/<timestamp>-ls.json`` instead.
    """
    root = os.path.normpath(root)
    if _is_segment(root):
        segments = [(os.path.basename(os.path.dirname(root)) or "val", os.path.basename(root), root)]
    else:
        children = _subdirs(root)
        if any(_is_segment(os.path.join(root, c)) for c in children):
            name = os.path.basename(root)
            segments = [(name, c, os.path.join(root, c)) for c in children if _is_segment(os.path.join(root, c))]
        else:
            splits = [c for c in children if any(_is_segment(os.path.join(root, c, s)) for s in _subdirs(os.path.join(root, c)))]
            if not splits:
                raise InputError(
                    "no OpenLane-V2 frames here: expected <root>/<split>/<segment_id>/info/<timestamp>.json",
                    source=root,
                )
            if split is None:
                if len(splits) > 1:
                    raise InputError(f"holds several splits ({', '.join(splits)}); choose one with --split", source=root)
                split = splits[0]
            elif split not in splits:
                raise InputError(f"has no split {split!r} (found: {', '.join(splits)})", source=root)
            base = os.path.join(root, split)
            segments = [(split, s, os.path.join(base, s)) for s in _subdirs(base) if _is_segment(os.path.join(base, s))]
    files: List[Tuple[Token, str]] = []
    for split_name, seg, seg_path in segments:
        info = os.path.join(seg_path, "info")
        stamps = []
        suffix = "-ls.json" if lanesegment else ".json"
        for name in os.listdir(info):
            if not name.endswith(suffix) or (not lanesegment and name.endswith("-ls.json")):
                continue
            stamps.append(name[: -len(suffix)])
        for ts in sorted(stamps, key=lambda t: (len(t), t)):
            files.append(((split_name, seg, ts), os.path.join(info, ts + suffix)))
    if not files:
        raise InputError(f"no frame files (info/<timestamp>{'-ls' if lanesegment else ''}.json) found", source=root)
    return files


def _convert(annotation: dict, interval: int, path: str) -> dict:
    """The official collection's conversions, without touching the parsed JSON."""
    if not isinstance(annotation, dict):
        raise InputError("'annotation' is not an object", source=path)
    out = dict(annotation)
    try:
        out["lane_centerline"] = [
            dict(lane, points=np.array(lane["points"][::interval], dtype=np.float32))
            for lane in annotation.get("lane_centerline", [])
        ]
        out["traffic_element"] = [
            dict(te, points=np.array(te["points"], dtype=np.float32)) for te in annotation.get("traffic_element", [])
        ]
        out["topology_lclc"] = np.array(annotation.get("topology_lclc", []), dtype=np.int8)
        out["topology_lcte"] = np.array(annotation.get("topology_lcte", []), dtype=np.int8)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"malformed annotation ({type(exc).__name__}: {exc})", source=path) from None
    return out


def load_json_tree(path, split: Optional[str] = None, point_interval: Optional[int] = None) -> GroundTruth:
    """Read ground truth from the dataset's JSON tree.

    Parameters
    ----------
    path : str or PathLike
        The dataset root, a split folder or a segment folder.
    split : str, optional
        Which split to read when ``path`` is a root holding several.
    point_interval : int, optional
        Keep every N-th lane point; default :func:`default_point_interval`.
    """
    source = os.fspath(path)
    if not os.path.isdir(source):
        raise InputError("no such folder", source=source)
    if point_interval is not None and point_interval < 1:
        raise InputError(f"--point-interval must be a positive integer, got {point_interval}")
    frames: Dict[Token, Frame] = {}
    for token, file in find_frame_files(source, split):
        try:
            with open(file, "rb") as fh:
                data = json.load(fh)
        except ValueError as exc:
            raise InputError(f"not valid JSON ({exc})", source=file) from None
        except OSError as exc:
            raise InputError(f"cannot be read ({exc.strerror})", source=file) from None
        if not isinstance(data, dict) or "annotation" not in data:
            raise InputError("this frame has no 'annotation'", source=file, token=token)
        interval = point_interval or default_point_interval(token[0])
        try:
            frames[token] = gt_frame(token, _convert(data["annotation"], interval, file))
        except InputError as err:
            raise err.located(source=file, token=token) from None
    return GroundTruth(frames=frames, source=source)


def write_json_tree(ground_truth: GroundTruth, root, upsample: int = 20) -> int:
    """Write ground truth in the dataset's layout (for demos and tests).

    Each lane gets ``upsample - 1`` points linearly interpolated between
    consecutive points, so that reading the tree back with
    ``point_interval=upsample`` gives exactly the original points (11 points
    become 201, as in the released dataset). Returns the number of files.
    """
    root = os.fspath(root)
    count = 0
    for (split, seg, ts), fr in ground_truth.frames.items():
        folder = os.path.join(root, split, seg, "info")
        os.makedirs(folder, exist_ok=True)
        lanes = []
        for i, pts in enumerate(fr.lane_points):
            p = pts.astype(np.float64)
            if upsample > 1 and len(p) > 1:
                t = np.arange(upsample) / upsample
                seg_pts = p[:-1, None, :] + (p[1:] - p[:-1])[:, None, :] * t[None, :, None]
                dense = np.concatenate([seg_pts.reshape(-1, 3), p[-1:]])
                dense[::upsample] = p  # the kept points are the originals, bit for bit
            else:
                dense = p
            lanes.append({"id": _plain(fr.lane_ids[i]), "points": dense.tolist()})
        elements = [
            {
                "id": _plain(fr.te_ids[j]),
                "category": _plain(fr.te_category[j]),
                "attribute": int(fr.te_attr[j]),
                "points": fr.te_boxes[j].tolist(),
            }
            for j in range(fr.num_elements)
        ]
        frame = {
            "version": "v2.0",
            "segment_id": seg,
            "meta_data": {"source": "olv2bench.write_json_tree"},
            "timestamp": ts,
            "annotation": {
                "lane_centerline": lanes,
                "traffic_element": elements,
                "topology_lclc": fr.topology_lclc.astype(int).tolist(),
                "topology_lcte": fr.topology_lcte.astype(int).tolist(),
            },
        }
        with open(os.path.join(folder, ts + ".json"), "w") as fh:
            json.dump(frame, fh)
        count += 1
    return count


def _plain(value):
    return value.item() if isinstance(value, np.generic) else value

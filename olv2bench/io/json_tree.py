"""Ground truth from the dataset's own JSON tree.

The OpenLane-V2 layout is ``<root>/<split>/<segment_id>/info/<timestamp>.json``
(plus Map Element Bucket files ``<timestamp>-ls.json``, which are skipped).
The path may be the root (then ``split`` picks the split when it holds
several), a split folder, or one segment folder. As the official
preprocessing does, lane points are subsampled ``points[::N]`` with N = 20 for
val and test (201 -> 11 points) and 1 for train, stored as float32; traffic
element corners as float32. Frames are ordered by segment and timestamp, the
order of the official collection pickles.

Every frame file goes through the same frame rules as a pickle's frames
(:func:`~olv2bench.frames.frame.gt_frame`): a frame without
``traffic_element`` or ``topology_lcte`` is the same error as in a pickle,
not an empty list. Topology is checked as given (0 or 1) before any cast,
so a value such as 257 is refused instead of wrapping around in int8 as it
does in the official preprocessing under numpy < 1.24.

Files are read defensively (see :mod:`olv2bench.io.limits`):

* only regular files, at most :data:`~olv2bench.io.limits.JSON_MAX_FILE_BYTES`
  each; FIFOs, devices and sockets are refused without being opened for
  blocking reads. Symbolic links are followed (datasets kept in git-annex,
  DVC or on another disk are links), but their target must be a regular
  file, so a link to ``/dev/zero`` is refused;
* UTF-8 only (as JSON requires); ``NaN``, ``Infinity`` and ``-Infinity``
  are not JSON and are refused; numbers too large for a float (``1e400``)
  become infinite and are refused where a finite value is required;
* what a frame keeps (ids, categories) nests at most
  :data:`~olv2bench.io.limits.MAX_NESTING` deep; nesting too deep for the
  parser is refused rather than crashing it.
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, TypeVar

import numpy as np

from ..constants import GT_POINT_INTERVAL, GT_SUBSAMPLED_SPLITS
from ..errors import InputError, quote
from ..frames.dataset import FrameMeta, GroundTruth, frame_meta
from ..frames.frame import INTERSECTION_KEY, Frame, Token, gt_frame
from ..frames.rules import warn_out_of_range
from ..frames.selection import FrameList, check_listed
from ._atomic import os_error, write_atomic
from .limits import JSON_MAX_FILE_BYTES, Budget, check_decoded, read_regular_file

__all__ = ["load_json_tree", "write_json_tree", "default_point_interval", "find_frame_files", "read_frame_file",
           "frame_folders", "listed_frame_files", "written_meta", "subsample_lanes", "read_tree_frames",
           "tree_folder", "annotation_copy"]

FrameT = TypeVar("FrameT")


def default_point_interval(split: str) -> int:
    """20 for val and test (the official collection's subsampling), 1 otherwise."""
    return GT_POINT_INTERVAL if split in GT_SUBSAMPLED_SPLITS else 1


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
                    raise InputError(
                        f"holds several splits ({', '.join(splits)}); choose one with {{option}}",
                        source=root,
                        option="split=NAME",
                    )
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


def _is_split_root(root: str) -> bool:
    """Whether ``root`` is a dataset root (its children are split folders), not a split or a segment folder."""
    return not _is_segment(root) and not any(_is_segment(os.path.join(root, c)) for c in _subdirs(root))


def listed_frame_files(root: str, frames: FrameList, split: Optional[str] = None,
                       lanesegment: bool = False) -> List[Tuple[Token, str]]:
    """The files of the listed frames below ``root``, as ``(token, path)`` in the list's order.

    At a dataset root (and without ``split``), the frames are looked for in
    every split folder the list names, so one list can draw frames from
    train and val (SMERF's disjoint split); below a split or segment folder,
    or with ``split``, among the frames :func:`find_frame_files` finds.

    Raises
    ------
    InputError
        Listed frames that have no file (naming the first few).
    """
    root = os.path.normpath(root)
    held: Dict[Token, str] = {}
    if split is None and _is_split_root(root):
        children = set(_subdirs(root))
        for name in frames.splits:
            if name in children and any(_is_segment(os.path.join(root, name, s)) for s in _subdirs(os.path.join(root, name))):
                held.update(find_frame_files(root, name, lanesegment=lanesegment))
    else:
        held.update(find_frame_files(root, split, lanesegment=lanesegment))
    check_listed(frames, held, root)
    return [(t, held[t]) for t in frames.tokens]


#: Values handed to numpy (which bounds their nesting itself) rather than walked.
_ARRAY_KEYS = frozenset(["points", "topology_lclc", "topology_lcte",
                         # lane-segment files (io/lanesegment_tree.py)
                         "centerline", "left_laneline", "right_laneline", "topology_lsls", "topology_lste"])


def annotation_copy(annotation: Any, path: str) -> dict:
    """A shallow copy of a frame file's ``annotation`` object, for the tree readers' conversions to fill.

    Raises
    ------
    InputError
        Where it is not an object, located at ``path``.
    """
    if not isinstance(annotation, dict):
        raise InputError("'annotation' is not an object", source=path)
    return dict(annotation)


def _convert(annotation: Any, interval: int, path: str) -> dict:
    """The official collection's conversions, without touching the parsed JSON.

    Only keys that are present are converted; a missing key is left missing
    for the frame rules to report.
    """
    out = annotation_copy(annotation, path)
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            if isinstance(annotation.get("lane_centerline"), list):
                out["lane_centerline"] = [
                    dict(lane, points=np.array(lane["points"][::interval], dtype=np.float32))
                    if isinstance(lane, dict) and isinstance(lane.get("points"), list) else lane
                    for lane in annotation["lane_centerline"]
                ]
            convert_elements_and_topology(annotation, out, ("topology_lclc", "topology_lcte"))
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"malformed annotation ({type(exc).__name__}: {str(exc)[:100]})", source=path) from None
    return out


def subsample_lanes(annotation: Any, interval: int) -> Any:
    """A centerline annotation with every ``interval``-th lane point kept, as float32 (the official preprocessing).

    For annotations built in memory (lists, numpy arrays, CPU tensors); what
    is not a lane with points is left as it is, for the frame rules to report.
    """
    if not isinstance(annotation, dict) or not isinstance(annotation.get("lane_centerline"), (list, tuple)):
        return annotation
    lanes = []
    for lane in annotation["lane_centerline"]:
        if isinstance(lane, dict) and "points" in lane:
            pts = as_array(lane["points"])
            if pts.ndim >= 1 and pts.dtype.kind in "fiub":
                with np.errstate(over="ignore", invalid="ignore"):
                    lane = dict(lane, points=pts[::interval].astype(np.float32))
        lanes.append(lane)
    return dict(annotation, lane_centerline=lanes)


def convert_elements_and_topology(annotation: dict, out: dict, topology_keys: Tuple[str, ...]) -> None:
    """Into ``out``: the traffic elements' corners as float32, and each topology list as an array (any task).

    Topology stays as given (not int8): 257 or 1.5 must reach the frame
    rules, not wrap to 1 (numpy 1.x) or overflow; strings stay strings and
    are refused there. Call under ``numpy.errstate(over="ignore", invalid="ignore")``.
    """
    if isinstance(annotation.get("traffic_element"), list):
        out["traffic_element"] = [
            dict(te, points=_corners(te["points"]))
            if isinstance(te, dict) and isinstance(te.get("points"), list) else te
            for te in annotation["traffic_element"]
        ]
    for key in topology_keys:
        if isinstance(annotation.get(key), list):
            mat = as_array(annotation[key])
            if mat.dtype.kind == "O":  # integers beyond int64 (or mixed): as numbers, for the rules
                mat = np.array(annotation[key], dtype=np.float64)
            out[key] = mat


def as_array(value: Any) -> np.ndarray:
    """``numpy.asarray(value)`` of a parsed JSON list, quietly: a ragged list is an object array on every numpy
    (numpy < 1.24 warns about it on stderr, newer ones raise; the frame rules refuse it either way)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return np.asarray(value)
        except ValueError:  # ragged, numpy >= 1.24
            return np.asarray(value, dtype=object)


def _corners(value: list) -> Any:
    """A traffic element's corners as float32, or as given where they are not numbers (the box rules refuse them)."""
    arr = as_array(value)
    return arr.astype(np.float32) if arr.dtype.kind in "fiub" else value


def _not_json(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _bounded_int(text: str) -> int:
    if len(text) > 64:
        raise ValueError("an integer of more than 64 digits")
    return int(text)


#: Pythons without a limit on int() of long strings parse them in quadratic time.
_INT_HOOK = None if hasattr(sys, "get_int_max_str_digits") else _bounded_int


def read_frame_file(path: str) -> Any:
    """Parse one JSON frame file under the limits of the module docstring.

    Raises
    ------
    InputError
        Not a regular file, too large, not UTF-8, not JSON, holds NaN or
        Infinity, or nests too deeply.
    """
    raw = read_regular_file(path, JSON_MAX_FILE_BYTES, what="JSON frame file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})",
                         source=path) from None
    try:
        data = json.loads(text, parse_constant=_not_json, parse_int=_INT_HOOK)
    except RecursionError:
        raise InputError("not valid JSON (nested too deeply)", source=path) from None
    except ValueError as exc:
        raise InputError(f"not valid JSON ({str(exc)[:100]})", source=path) from None
    if isinstance(data, dict) and "annotation" in data:
        try:
            check_decoded(data["annotation"], Budget(len(raw)), skip_keys=_ARRAY_KEYS)
        except InputError as err:
            raise InputError(err.message, source=path, field="annotation") from None
    return data


def read_tree_frames(files: Sequence[Tuple[Token, str]], build: Callable[[Token, Any, str], FrameT]
                     ) -> Tuple[Dict[Token, FrameT], Dict[Token, FrameMeta]]:
    """The frames of a tree's ``(token, file)`` list, for the readers of both tasks' trees.

    Each file is read with :func:`read_frame_file`; ``build(token, annotation, file)`` makes its frame.
    Returns the frames and the ``meta_data`` (source, log) of those that carry it.

    Raises
    ------
    InputError
        A file without ``annotation``, or ``build``'s own error, located at the file and frame.
    """
    out: Dict[Token, FrameT] = {}
    meta: Dict[Token, FrameMeta] = {}
    for token, file in files:
        data = read_frame_file(file)
        if not isinstance(data, dict) or "annotation" not in data:
            raise InputError("this frame has no 'annotation'", source=file, token=token)
        try:
            out[token] = build(token, data["annotation"], file)
        except InputError as err:
            raise err.located(source=file, token=token) from None
        found = frame_meta(data)
        if found is not None:
            meta[token] = found
    return out, meta


def tree_folder(path: Any) -> str:
    """The folder a tree reader reads (``path`` as a string).

    Raises
    ------
    InputError
        Where it is not a folder.
    """
    source = os.fspath(path)
    if not os.path.isdir(source):
        raise InputError("no such folder", source=source)
    return source


def load_json_tree(path, split: Optional[str] = None, point_interval: Optional[int] = None,
                   frames: Optional[FrameList] = None) -> GroundTruth:
    """Read ground truth from the dataset's JSON tree.

    Parameters
    ----------
    path : str or PathLike
        The dataset root, a split folder or a segment folder.
    split : str, optional
        Which split to read when ``path`` is a root holding several.
    point_interval : int, optional
        Keep every N-th lane point (of every split read); default
        :func:`default_point_interval` of each frame's split, or, with
        ``frames``, the evaluation splits' 20 for every split (a frame list
        names frames to score; SMERF keeps every 20th point of a frame from
        the train folder too).
    frames : FrameList, optional
        Read only these frames, in the list's order; at a root, from every
        split folder they name (:func:`listed_frame_files`).
    """
    source = tree_folder(path)
    if point_interval is not None and point_interval < 1:
        raise InputError(f"{{option}} must be a positive integer, got {point_interval}", option="point_interval")
    files = find_frame_files(source, split) if frames is None else listed_frame_files(source, frames, split)
    intervals = set()

    def build(token: Token, annotation: Any, file: str) -> Frame:
        interval = point_interval or default_point_interval("val" if frames is not None else token[0])
        intervals.add(interval)
        return gt_frame(token, _convert(annotation, interval, file))

    out, meta = read_tree_frames(files, build)
    warn_out_of_range(out.values(), "ground truth", source)
    return GroundTruth(frames=out, source=source, point_interval=intervals.pop() if len(intervals) == 1 else None,
                       meta=meta)


def _safe_component(part: str, token: Token, root: str) -> None:
    """Refuse a token part that is not one plain path component (it would write outside its folder)."""
    if (not part or part in (".", "..") or "\x00" in part or "/" in part or (os.altsep and os.altsep in part)
            or os.sep in part or os.path.isabs(part) or os.path.splitdrive(part)[0]):
        raise InputError(f"the token part {quote(part)} is not a plain file or folder name (no '/', '..', "
                         "absolute path, NUL or empty name); a tree cannot hold this frame", source=root, token=token)


def frame_folders(tokens, root: str) -> Dict[Token, str]:
    """The ``<root>/<split>/<segment>/info`` folder of every token, checked, created where missing.

    Every token part must be one plain path component (not empty, not ``.``
    or ``..``, no ``/`` or NUL, not absolute): all are checked before any
    folder is created, so a hostile token writes nothing. A link inside the
    tree (at a split, a segment or an ``info`` folder) is refused: the writer
    never writes through a link it did not make.

    The readers accept such tokens: a token is a key that frames are matched
    by, never a path they are read from (the JSON tree's readers take tokens
    from the folder and file names they list, single components by
    construction), and the official kit scores any string. Only the writers
    make paths of tokens, and only they refuse them.

    Raises
    ------
    InputError
        Naming the token, or the folder that could not be created.
    """
    tokens = list(tokens)
    for token in tokens:
        for part in token:
            _safe_component(str(part), token, root)
    out: Dict[Token, str] = {}
    checked: Dict[str, str] = {}
    for token in tokens:
        split, seg, _ = token
        folder = root
        for part in (split, seg, "info"):
            folder = os.path.join(folder, part)
            if folder in checked:
                continue
            if os.path.islink(folder):
                raise InputError("is a link; the tree writer writes only into folders it can see are real",
                                 source=folder)
            try:
                os.makedirs(folder, exist_ok=True)
            except OSError as exc:
                raise os_error(exc, folder, "cannot create the folder") from None
            checked[folder] = folder
        out[token] = folder
    return out


def write_json_tree(ground_truth: GroundTruth, root, upsample: int = 20) -> int:
    """Write ground truth in the dataset's layout (for demos and tests).

    Each lane gets ``upsample - 1`` points linearly interpolated between
    consecutive points, so that reading the tree back with
    ``point_interval=upsample`` gives exactly the original points (11 points
    become 201, as in the released dataset). Returns the number of files.
    """
    root = os.fspath(root)
    count = 0
    folders = frame_folders(ground_truth.frames, root)  # every token part checked before anything is written
    for (split, seg, ts), fr in ground_truth.frames.items():
        folder = folders[(split, seg, ts)]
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
            lane = {"id": json_scalar(fr.lane_ids[i]), "points": dense.tolist()}
            if fr.lane_intersection is not None:
                lane[INTERSECTION_KEY] = bool(fr.lane_intersection[i])
            lanes.append(lane)
        elements = element_dicts(fr)
        frame = {
            "version": "v2.0",
            "segment_id": seg,
            "meta_data": written_meta(ground_truth, (split, seg, ts), "olv2bench.write_json_tree"),
            "timestamp": ts,
            "annotation": {
                "lane_centerline": lanes,
                "traffic_element": elements,
                "topology_lclc": fr.topology_ll.astype(int).tolist(),
                "topology_lcte": fr.topology_lt.astype(int).tolist(),
            },
        }
        write_atomic(os.path.join(folder, ts + ".json"), json.dumps(frame))
        count += 1
    return count


def written_meta(ground_truth: GroundTruth, token: Token, writer: str) -> Dict[str, str]:
    """The ``meta_data`` a tree writer gives a frame: its own source and log where known, else the writer's name."""
    meta = ground_truth.meta.get(token)
    out = {"source": meta.source if meta is not None and meta.source is not None else writer}
    if meta is not None and meta.source_id is not None:
        out["source_id"] = meta.source_id
    return out


def element_dicts(frame: Any) -> List[Dict[str, Any]]:
    """A frame's traffic elements as the dataset's JSON objects (any task); ids and categories as given."""
    return [
        {"id": json_scalar(frame.elements.ids[j]) if frame.elements.ids else j,
         "category": json_scalar(frame.elements.category[j]) if frame.elements.category else None,
         "attribute": int(frame.elements.attr[j]), "points": frame.elements.boxes[j].tolist()}
        for j in range(frame.num_elements)
    ]


def json_scalar(value: Any) -> Any:
    """A numpy scalar as the Python number JSON writes (anything else as it is)."""
    return value.item() if isinstance(value, np.generic) else value

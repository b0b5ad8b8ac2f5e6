"""Whole collections of frames: ground truth and a prediction set."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, List, Mapping, Optional, Tuple

import numpy as np

from ..constants import MAX_NESTING
from ..errors import InputError, clip
from .frame import Frame, Token, as_token, gt_frame, pred_frame, usual_frames
from .rules import warn_out_of_range
from .tasks import DEFAULT_TASK, detect_task, frame_spec

__all__ = ["GroundTruth", "Predictions", "FrameMeta", "frame_meta", "make_frame_meta", "ground_truth_from_dict", "predictions_from_dict",
           "submission_metadata"]

#: Submission fields other than ``results`` that the official format carries.
METADATA_KEYS = ("method", "e-mail", "institution / company", "country / region", "authors")


#: Characters of a ``meta_data`` value kept (an Argoverse 2 log id has 36).
_META_CHARS = 200


@dataclasses.dataclass(frozen=True)
class FrameMeta:
    """Where a GT frame comes from: its ``meta_data.source`` (the dataset) and ``source_id`` (the log).

    Attributes
    ----------
    source : str or None
        ``"argoverse2"`` or ``"nuscenes"`` in the released dataset.
    source_id : str or None
        The dataset's own id of the frame's log (an Argoverse 2 log id).
    """

    source: Optional[str] = None
    source_id: Optional[str] = None


def frame_meta(entry: Any) -> Optional[FrameMeta]:
    """The :class:`FrameMeta` of a frame dict (a collection entry or a JSON frame file), None without one.

    Only text values are kept (at most a few hundred characters each); anything else in
    ``meta_data`` is ignored, as no number depends on it.
    """
    meta = entry.get("meta_data") if isinstance(entry, Mapping) else None
    if not isinstance(meta, Mapping):
        return None
    return make_frame_meta(meta.get("source"), meta.get("source_id"))


def make_frame_meta(source: Any, source_id: Any) -> Optional[FrameMeta]:
    """A :class:`FrameMeta` of the values as found (kept where text of at most a few hundred characters),
    None where neither is kept."""
    kept = [v if isinstance(v, str) and len(v) <= _META_CHARS else None for v in (source, source_id)]
    return FrameMeta(*kept) if any(v is not None for v in kept) else None


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """Validated GT frames in evaluation order.

    Attributes
    ----------
    frames : dict of token to Frame
        In the order of the source (the evaluation order); lane-segment
        frames (:class:`~olv2bench.frames.lanesegment.LaneSegmentFrame`) for
        that task.
    source : str
    point_interval : int or None
        Every how many lane points were kept when reading (the JSON tree);
        None when the source stores the points as they are scored.
    task : str
        ``"centerline"``, ``"lanesegment"`` or a registered task's name (:mod:`olv2bench.tasks`).
    meta : dict of token to FrameMeta
        The frames' ``meta_data.source`` and ``source_id``, where the source
        has them (the kit's collections, the JSON tree, olv2bench's Parquet
        since format 3, lane-segment Parquet since format 2); the group
        breakdown can label frames by their log.
    frames_sha256 : str or None
        SHA-256 of the frame list that chose these frames
        (:func:`~olv2bench.frames.selection.select_frames`), None without one.
    """

    frames: Dict[Token, Frame]
    source: str = "<ground truth>"
    point_interval: Optional[int] = None
    task: str = DEFAULT_TASK
    meta: Mapping[Token, FrameMeta] = dataclasses.field(default_factory=dict)
    frames_sha256: Optional[str] = None

    def __len__(self) -> int:
        return len(self.frames)

    def check_not_empty(self, source: Optional[str] = None) -> None:
        """Raise :class:`InputError` (naming ``source``, else its own) where it holds no frame.

        Such ground truth is of no task: this is checked before its task is compared with anything.
        """
        if not self.frames:
            raise InputError("the ground truth holds no frame: there is nothing to score",
                             source=self.source if source is None else source)


@dataclasses.dataclass(frozen=True)
class Predictions:
    """Validated predicted frames and the submission's metadata."""

    frames: Dict[Token, Frame]
    metadata: Dict[str, Any] = dataclasses.field(default_factory=dict)
    source: str = "<predictions>"
    task: str = DEFAULT_TASK

    def __len__(self) -> int:
        return len(self.frames)

    def is_of(self, task: str) -> bool:
        """Whether these predictions are of ``task``: theirs, or any task where they hold no frame."""
        return not self.frames or self.task == task


def _frames(entries: Mapping[Any, Any], key: str, build: Callable[[Any, Any], Frame], source: str) -> Dict[Token, Frame]:
    """Validate ``{token: {key: frame dict}}`` into frames, naming the source on error."""
    if build is pred_frame or build is gt_frame:  # centerline frames of the usual form: all at once
        found = usual_frames(entries, key, predictions=build is pred_frame)
        if found is not None:
            return found
    frames: Dict[Token, Frame] = {}
    for raw_token, entry in entries.items():
        token = as_token(raw_token, source=source)
        if not isinstance(entry, Mapping) or key not in entry:
            raise InputError(f"expected a dict with a {key!r} entry", source=source, token=token)
        if token in frames:
            raise InputError("this frame appears twice", source=source, token=token)
        try:
            frames[token] = build(token, entry[key])
        except InputError as err:
            raise err.located(source=source) from None
    return frames


def ground_truth_from_dict(data: Any, source: str = "<ground truth>", task: Optional[str] = None,
                           warn: bool = True) -> GroundTruth:
    """Validate the official GT collection ``{token: {..., "annotation": {...}}}``.

    The task (centerline or lane segment) is read from the frames unless ``task`` insists on one. ``warn=False``
    leaves out the out-of-range warning (and its count), for a caller that warns on the frames itself.
    """
    if not isinstance(data, Mapping):
        raise InputError(f"expected a dict of frames, got {type(data).__name__}", source=source)
    if "results" in data:
        raise InputError("this is a submission (it has 'results'), not a ground-truth collection; pass it as PRED",
                         source=source)
    spec = frame_spec(detect_task(data, "annotation", source=source, task=task))
    frames = _frames(data, "annotation", spec.gt_frame, source)
    if warn:
        warn_out_of_range(frames.values(), "ground truth", source)
    meta = {}
    for raw_token, entry in data.items():
        found = frame_meta(entry)
        if found is not None:
            meta[as_token(raw_token)] = found
    return GroundTruth(frames=frames, source=source, task=spec.name, meta=meta)


def submission_metadata(metadata: Mapping[Any, Any], source: str) -> Dict[Any, Any]:
    """The submission's metadata (method, authors, ...) as every reader keeps it, checked.

    Results repeat it in their JSON, so it must be data JSON can hold: no
    NaN or infinite number anywhere in it (nor in an array in it), and no
    containers nested more than :data:`~olv2bench.constants.MAX_NESTING`
    deep (the decoded-file rule of :func:`~olv2bench.io.limits.check_decoded`).

    Raises
    ------
    InputError
        Names an offending entry.
    """
    todo: List[Tuple[Any, str, int]] = [(metadata, "", 1)]  # value, where, containers down to it
    while todo:
        value, where, depth = todo.pop()
        is_container = isinstance(value, (Mapping, list, tuple))
        if is_container and depth > MAX_NESTING:
            raise InputError(f"its submission metadata nests containers more than {MAX_NESTING} deep", source=source)
        if isinstance(value, Mapping):
            todo.extend((v, f"{where}/{k}" if where else str(k), depth + 1) for k, v in value.items())
        elif is_container:
            todo.extend((v, f"{where}[{i}]", depth + 1) for i, v in enumerate(value))
        elif isinstance(value, (float, np.floating, np.ndarray)):
            numbers = np.asarray(value)
            if numbers.dtype.kind in "fc" and not np.isfinite(numbers).all():
                shown = repr(float(value)) if numbers.ndim == 0 and numbers.dtype.kind == "f" else "not finite"
                raise InputError(f"submission metadata '{clip(where, 60)}' is {shown}, a number JSON cannot hold "
                                 "(give it as text)", source=source)
    return dict(metadata)


def predictions_from_dict(data: Any, source: str = "<predictions>", task: Optional[str] = None,
                          warn: bool = True) -> Predictions:
    """Validate the official submission ``{"method": ..., "results": {token: {"predictions": {...}}}}``.

    The task (centerline or lane segment) is read from the frames unless ``task`` insists on one. ``warn=False``
    leaves out the out-of-range warning (and its count), for a caller that warns on the frames itself.
    """
    if not isinstance(data, Mapping):
        raise InputError(f"expected a submission dict, got {type(data).__name__}", source=source)
    if "results" not in data:
        hint = " (this looks like a ground-truth collection; pass it as GT)" if any(
            isinstance(v, Mapping) and "annotation" in v for v in list(data.values())[:1]) else ""
        raise InputError("missing the 'results' entry of a submission" + hint, source=source, field="results")
    results = data["results"]
    if not isinstance(results, Mapping):
        raise InputError(f"expected a dict of frames, got {type(results).__name__}", source=source, field="results")
    metadata = submission_metadata({k: v for k, v in data.items() if k != "results"}, source)
    spec = frame_spec(detect_task(results, "predictions", source=source, task=task))
    frames = _frames(results, "predictions", spec.pred_frame, source)
    if warn:
        warn_out_of_range(frames.values(), "predictions", source)
    return Predictions(frames=frames, metadata=metadata, source=source, task=spec.name)

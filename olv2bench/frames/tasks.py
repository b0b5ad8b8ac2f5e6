"""What each task's frames are: the frame-level half of :mod:`olv2bench.tasks`.

A :class:`FrameSpec` says which list identifies a task's per-frame dict and
which functions validate its GT and predicted frames; :func:`detect_task`
reads the task off a collection. The readers and :mod:`.dataset` use these;
how frames become metrics is :class:`olv2bench.tasks.TaskSpec`'s part.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Mapping, Optional, Tuple, Union

from ..constants import Task
from ..errors import InputError
from . import frame as _centerline
from . import lanesegment as _lanesegment
from .frame import Token

__all__ = ["FrameSpec", "FRAME_SPECS", "frame_spec", "detect_task"]


@dataclasses.dataclass(frozen=True)
class FrameSpec:
    """What a task's frames are.

    Attributes
    ----------
    task : Task
    frame_key : str
        The list that identifies a per-frame dict of this task (``lane_centerline`` / ``lane_segment``).
    gt_frame, pred_frame : callable ``(token, dict) -> frame``
        Validate the official ``annotation`` / ``predictions`` dict of one frame.
    empty_pred_frame : callable ``(token) -> frame``
        The frame scored for a missing prediction.
    frame_types : tuple of type
        The frame classes of the task.
    """

    task: Task
    frame_key: str
    gt_frame: Callable[[Any, Any], Any]
    pred_frame: Callable[[Any, Any], Any]
    empty_pred_frame: Callable[[Token], Any]
    frame_types: Tuple[type, ...]


FRAME_SPECS: Dict[Task, FrameSpec] = {
    Task.CENTERLINE: FrameSpec(
        task=Task.CENTERLINE,
        frame_key="lane_centerline",
        gt_frame=_centerline.gt_frame,
        pred_frame=_centerline.pred_frame,
        empty_pred_frame=_centerline.empty_pred_frame,
        frame_types=(_centerline.Frame,),
    ),
    Task.LANESEGMENT: FrameSpec(
        task=Task.LANESEGMENT,
        frame_key="lane_segment",
        gt_frame=_lanesegment.ls_gt_frame,
        pred_frame=_lanesegment.ls_pred_frame,
        empty_pred_frame=_lanesegment.ls_empty_pred_frame,
        frame_types=(_lanesegment.LaneSegmentFrame,),
    ),
}


def as_task(task: Union[str, Task]) -> Task:
    """The :class:`~olv2bench.constants.Task` of a name (``"centerline"`` or ``"lanesegment"``)."""
    try:
        return Task(task)
    except ValueError:
        raise ValueError(f"task must be one of {[t.value for t in Task]}, got {task!r}") from None


def frame_spec(task: Union[str, Task]) -> FrameSpec:
    """The :class:`FrameSpec` of a task name."""
    return FRAME_SPECS[as_task(task)]


def detect_task(frames: Mapping[Any, Any], key: str, *, source: Optional[str] = None,
                task: Union[None, str, Task] = None) -> Task:
    """The task of a collection ``{token: {key: frame dict}}``, from its first frame.

    With ``task`` given, check that the collection is of that task instead.

    Raises
    ------
    InputError
        ``task`` was given and the frames are of the other task.
    """
    found: Optional[Task] = None
    for entry in frames.values():
        inner = entry.get(key) if isinstance(entry, Mapping) else None
        if isinstance(inner, Mapping):
            found = Task.LANESEGMENT if _lanesegment.is_lanesegment_dict(inner) else Task.CENTERLINE
        break
    if task is None:
        return found or Task.CENTERLINE
    wanted = as_task(task.value if isinstance(task, Task) else task)
    if found is not None and found is not wanted:
        raise InputError(
            f"the frames are of the {found.value} task (they have {FRAME_SPECS[found].frame_key!r}), not {wanted.value}",
            source=source,
        )
    return wanted

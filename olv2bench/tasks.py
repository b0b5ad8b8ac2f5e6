"""The tasks olv2bench scores, each as the few parts that differ between them.

A :class:`TaskSpec` names how a task's per-frame dicts become frames, how
frames become per-frame evidence, and how evidence becomes a result. The rest
of the engine (kit-order sorting, greedy matching, AP, both TOP protocols,
evaluator streaming and merging, parallel workers) is shared and never asks
which task it runs.

* ``centerline`` — lane centerlines and traffic elements; the OpenLane-V2 Score.
* ``lanesegment`` — lane segments (centerline and lanelines), areas and
  traffic elements; the OpenLane-V2 UniScore.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

from .config import Breakdowns, EvalConfig
from .constants import Protocol, Task, task_metrics
from .errors import InputError
from .frames import frame as _centerline
from .frames import lanesegment as _lanesegment
from .frames.frame import Token

__all__ = ["TaskSpec", "task_spec", "detect_task", "TASKS"]


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """What is particular to one task.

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

    def evidence(self, pairs: Sequence[Tuple[Any, Any]], config: EvalConfig, protocols: Sequence[Protocol],
                 breakdowns: Optional[Breakdowns] = None) -> List[Any]:
        """Per-frame evidence of ``pairs`` (validated frames of this task) under ``protocols``.

        ``breakdowns`` adds each frame part's evidence (``evidence.parts``):
        the same splits for both tasks (:mod:`~olv2bench.metrics.breakdown`).
        """
        if self.task is Task.LANESEGMENT:
            from .metrics.lanesegment_eval import lanesegment_evidence

            return list(lanesegment_evidence(pairs, config, protocols, breakdowns=breakdowns))
        from .metrics.evidence import frames_evidence

        return list(frames_evidence(pairs, config, protocols, breakdowns=breakdowns))

    @property
    def metrics(self) -> Tuple[str, ...]:
        """The task's metric names, the overall score last (:func:`~olv2bench.constants.task_metrics`)."""
        return task_metrics(self.task)

    def overall(self, parts: Mapping[str, Any]) -> Any:
        """The task's overall score (OLS or OLUS) from its other metrics.

        Parameters
        ----------
        parts : mapping of str to float or numpy.ndarray of float64, shape (B,)
            Every name of :attr:`metrics` but the last (scalars, or one value per bootstrap resample).
        """
        from .metrics.ols import ols, olus

        if self.task is Task.LANESEGMENT:
            return olus(parts["DET_l"], parts["DET_a"], parts["DET_t"], parts["TOP_ll"], parts["TOP_lt"])
        return ols(parts["DET_l"], parts["DET_t"], parts["TOP_ll"], parts["TOP_lt"])

    def aggregate(self, evidence: Sequence[Any], config: EvalConfig):
        """The metrics of per-frame evidence (in evaluation order), as an :class:`~olv2bench.metrics.aggregate.Aggregate`."""
        if self.task is Task.LANESEGMENT:
            from .metrics.lanesegment_eval import aggregate_lanesegment

            return aggregate_lanesegment(evidence, config)
        from .metrics.aggregate import aggregate

        return aggregate(evidence, config)


TASKS: Dict[Task, TaskSpec] = {
    Task.CENTERLINE: TaskSpec(
        task=Task.CENTERLINE,
        frame_key="lane_centerline",
        gt_frame=_centerline.gt_frame,
        pred_frame=_centerline.pred_frame,
        empty_pred_frame=_centerline.empty_pred_frame,
        frame_types=(_centerline.Frame,),
    ),
    Task.LANESEGMENT: TaskSpec(
        task=Task.LANESEGMENT,
        frame_key="lane_segment",
        gt_frame=_lanesegment.ls_gt_frame,
        pred_frame=_lanesegment.ls_pred_frame,
        empty_pred_frame=_lanesegment.ls_empty_pred_frame,
        frame_types=(_lanesegment.LaneSegmentFrame,),
    ),
}


def task_spec(task: Union[str, Task, TaskSpec]) -> TaskSpec:
    """The :class:`TaskSpec` of a task name (``"centerline"`` or ``"lanesegment"``)."""
    if isinstance(task, TaskSpec):
        return task
    try:
        return TASKS[Task(task)]
    except ValueError:
        raise ValueError(f"task must be one of {[t.value for t in Task]}, got {task!r}") from None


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
    wanted = task_spec(task).task
    if found is not None and found is not wanted:
        raise InputError(
            f"the frames are of the {found.value} task (they have {TASKS[found].frame_key!r}), not {wanted.value}",
            source=source,
        )
    return wanted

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
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

from .config import Breakdowns, EvalConfig
from .constants import Protocol, Task, task_metrics
from .frames.tasks import FRAME_SPECS, FrameSpec, as_task, detect_task
from .metrics.aggregate import aggregate
from .metrics.evidence import frames_evidence
from .metrics.lanesegment_eval import aggregate_lanesegment, lanesegment_evidence
from .metrics.ols import ols, olus

__all__ = ["TaskSpec", "task_spec", "detect_task", "TASKS"]


@dataclasses.dataclass(frozen=True)
class TaskSpec(FrameSpec):
    """What is particular to one task: its frames (:class:`~olv2bench.frames.tasks.FrameSpec`'s
    attributes) and how they become per-frame evidence, metrics and the overall score."""

    def evidence(self, pairs: Sequence[Tuple[Any, Any]], config: EvalConfig, protocols: Sequence[Protocol],
                 breakdowns: Optional[Breakdowns] = None) -> List[Any]:
        """Per-frame evidence of ``pairs`` (validated frames of this task) under ``protocols``.

        ``breakdowns`` adds each frame part's evidence (``evidence.parts``):
        the same splits for both tasks (:mod:`~olv2bench.metrics.breakdown`).
        """
        if self.task is Task.LANESEGMENT:
            return list(lanesegment_evidence(pairs, config, protocols, breakdowns=breakdowns))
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
        if self.task is Task.LANESEGMENT:
            return olus(parts["DET_l"], parts["DET_a"], parts["DET_t"], parts["TOP_ll"], parts["TOP_lt"])
        return ols(parts["DET_l"], parts["DET_t"], parts["TOP_ll"], parts["TOP_lt"])

    def aggregate(self, evidence: Sequence[Any], config: EvalConfig):
        """The metrics of per-frame evidence (in evaluation order), as an :class:`~olv2bench.metrics.aggregate.Aggregate`."""
        if self.task is Task.LANESEGMENT:
            return aggregate_lanesegment(evidence, config)
        return aggregate(evidence, config)


#: Every task's spec, its frames' part from :data:`~olv2bench.frames.tasks.FRAME_SPECS`.
TASKS: Dict[Task, TaskSpec] = {
    task: TaskSpec(**{f.name: getattr(spec, f.name) for f in dataclasses.fields(FrameSpec)})
    for task, spec in FRAME_SPECS.items()
}


def task_spec(task: Union[str, Task, TaskSpec]) -> TaskSpec:
    """The :class:`TaskSpec` of a task name (``"centerline"`` or ``"lanesegment"``)."""
    if isinstance(task, TaskSpec):
        return task
    return TASKS[as_task(task)]

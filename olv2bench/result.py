"""The result of an evaluation: numbers, protocol, configuration, provenance."""

from __future__ import annotations

import dataclasses
import enum
import json
from typing import Any, Dict, Mapping, Optional, Tuple, Union

from .config import EvalConfig, Metric, Task, task_metrics

__all__ = ["Result"]


@dataclasses.dataclass(frozen=True)
class Result:
    """Scores of one evaluation under one protocol.

    ``result["OLS"]`` (or ``result[Metric.OLS]``) gives one of the five numbers
    (six for the lane-segment task: ``result["OLUS"]``);
    :meth:`to_dict` and :meth:`to_json` give everything, with the protocol and
    configuration that produced it.

    Attributes
    ----------
    config : EvalConfig
    metrics : dict of str to float
        ``DET_l``, ``DET_t``, ``TOP_ll``, ``TOP_lt``, ``OLS``; for the
        lane-segment task ``DET_l``, ``DET_a``, ``DET_t``, ``TOP_ll``,
        ``TOP_lt``, ``OLUS``.
    lane_ap : dict of str to float
        AP at each lane threshold (``"1m"``, ``"2m"``, ``"3m"``).
    attribute_ap : dict
        Per traffic-element attribute: AP, GT and predicted counts and whether
        it is vacuous (absent from both sides, so scored 1).
    counts : dict of str to int
        Frames, GT and predicted lanes and traffic elements.
    ties : dict of str to int
        How many confidences tie with another (tie order can move a number
        only where these are non-zero).
    top_vertices : dict of str to int
        How many per-vertex APs each TOP term averages.
    warnings : tuple of str
    submission : dict
        Metadata of the submission (method, authors, ...), where known.
    version : str
        olv2bench version.
    task : str
        ``"centerline"`` or ``"lanesegment"``.
    area_ap : dict
        Lane-segment task: per area category, AP at each Chamfer threshold.
    """

    config: EvalConfig
    metrics: Mapping[str, float]
    lane_ap: Mapping[str, float]
    attribute_ap: Mapping[str, Mapping[str, Any]]
    counts: Mapping[str, int]
    ties: Mapping[str, int]
    top_vertices: Mapping[str, int]
    warnings: Tuple[str, ...] = ()
    submission: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    version: str = ""
    task: str = Task.CENTERLINE.value
    area_ap: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)

    @property
    def protocol(self) -> str:
        return self.config.protocol.value

    def __getitem__(self, name: Union[str, Metric]) -> float:
        key = name.value if isinstance(name, enum.Enum) else name
        names = task_metrics(self.task)
        if key not in names:
            raise KeyError(f"{name!r}: expected one of {', '.join(names)}")
        return self.metrics[key]

    def to_dict(self) -> Dict[str, Any]:
        """A JSON-ready dict: the five numbers at the top, then the details."""
        out: Dict[str, Any] = {"protocol": self.protocol}
        if self.task != Task.CENTERLINE.value:
            out["task"] = self.task
        out.update({m: float(self.metrics[m]) for m in task_metrics(self.task)})
        out["lane_ap"] = dict(self.lane_ap)
        if self.task != Task.CENTERLINE.value:
            out["area_ap"] = {k: dict(v) for k, v in self.area_ap.items()}
        out.update(
            {
                "attribute_ap": {k: dict(v) for k, v in self.attribute_ap.items()},
                "counts": dict(self.counts),
                "ties": dict(self.ties),
                "top_vertices": dict(self.top_vertices),
                "config": self.config.to_dict(),
                "warnings": list(self.warnings),
                "submission": to_jsonable(self.submission),
                "olv2bench_version": self.version,
            }
        )
        return out

    def to_json(self, indent: Optional[int] = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent, sort_keys=False)


def to_jsonable(value: Any) -> Any:
    """``value`` with numpy scalars made Python numbers and anything else unknown made a string."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    try:
        return value.item()  # numpy scalars
    except (AttributeError, ValueError):
        return str(value)

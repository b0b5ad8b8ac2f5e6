"""Regression checks for CI: compare a result with a baseline result.

Both are what ``olv2bench score --json`` prints: one protocol's object, or
``{"v1.0": {...}, "v1.1": {...}}`` from ``--protocol both``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Dict, List, Mapping, Optional, Sequence

from ..config import Task, task_metrics
from ..errors import InputError

__all__ = ["Regression", "load_result", "parse_tolerances", "find_regressions"]

#: Every metric of every task (the centerline task's five first).
METRICS = tuple(dict.fromkeys(m for t in Task for m in task_metrics(t)))


@dataclasses.dataclass(frozen=True)
class Regression:
    """A metric that dropped by more than its tolerance."""

    protocol: str
    metric: str
    baseline: float
    current: float
    tolerance: float

    @property
    def delta(self) -> float:
        return self.current - self.baseline

    def line(self) -> str:
        return (f"{self.metric} ({self.protocol}) dropped: baseline {self.baseline:.6f}, now {self.current:.6f}, "
                f"delta {self.delta:+.6f} (tolerance {self.tolerance:g})")


def load_result(path) -> Dict[str, Dict[str, float]]:
    """``{protocol: {metric: value}}`` from a ``score --json`` file."""
    source = os.fspath(path)
    try:
        with open(source) as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise InputError("no such file", source=source) from None
    except ValueError as exc:
        raise InputError(f"not valid JSON ({exc})", source=source) from None
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror})", source=source) from None
    if not isinstance(data, dict):
        raise InputError("expected the JSON object that 'olv2bench score --json' prints", source=source)
    blocks = {data["protocol"]: data} if "protocol" in data else data
    out: Dict[str, Dict[str, float]] = {}
    for proto, block in blocks.items():
        if not isinstance(block, dict):
            raise InputError(f"entry {proto!r} is not an object", source=source)
        values = {}
        try:
            names = task_metrics(block.get("task", Task.CENTERLINE.value))
        except ValueError:
            raise InputError(f"unknown task {block.get('task')!r}", source=source, field=f"{proto}.task") from None
        for m in names:
            v = block.get(m)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InputError(f"missing or non-numeric {m!r}", source=source, field=f"{proto}.{m}")
            values[m] = float(v)
        out[str(block.get("protocol", proto))] = values
    if not out:
        raise InputError("holds no result", source=source)
    return out


def parse_tolerances(items: Optional[Sequence[str]], metrics: Sequence[str]) -> Dict[str, float]:
    """``["0.001"]`` or ``["OLS=0.001", "TOP_ll=0.005"]`` -> a tolerance per metric (default 0)."""
    tol = {m: 0.0 for m in metrics}
    for item in items or []:
        name, _, value = item.rpartition("=")
        try:
            t = float(value)
        except ValueError:
            raise InputError(f"--tolerance expects T or METRIC=T with T a number, got {item!r}") from None
        if t < 0:
            raise InputError(f"--tolerance must not be negative, got {item!r}")
        if name:
            if name not in METRICS:
                raise InputError(f"--tolerance names an unknown metric {name!r}; expected one of {', '.join(METRICS)}")
            tol[name] = t
        else:
            tol = {m: t for m in tol}
    return tol


def find_regressions(
    current: Mapping[str, Mapping[str, float]],
    baseline: Mapping[str, Mapping[str, float]],
    metrics: Sequence[str],
    tolerances: Mapping[str, float],
) -> List[Regression]:
    """Every (protocol, metric) that dropped by more than its tolerance."""
    common = [p for p in baseline if p in current]
    if not common:
        raise InputError(
            f"the result ({', '.join(current)}) and the baseline ({', '.join(baseline)}) share no protocol; "
            "numbers from different protocols are not comparable"
        )
    out = []
    for proto in common:
        for m in metrics:
            if m not in baseline[proto] or m not in current[proto]:
                raise InputError(f"{m} is not in both results (they may be of different tasks)")
            b, c = baseline[proto][m], current[proto][m]
            if b - c > tolerances.get(m, 0.0) + 1e-12:
                out.append(Regression(proto, m, b, c, tolerances.get(m, 0.0)))
    return out

"""Human-readable renderings of results (strings only; the CLI prints them)."""

from __future__ import annotations

from typing import Any, Sequence

from .constants import FSCORE_KEY
from .errors import clip, one_line
from .frames.tasks import DEFAULT_TASK
from .tasks import task_spec

# The results are :class:`~olv2bench.result.Result` objects, typed loosely here: ``result.py``
# renders itself with this module (``str(result)``), so this module does not import it back.

__all__ = ["format_table", "format_breakdowns", "legend"]


def format_table(results: Sequence[Any]) -> str:
    """A compact table of the task's numbers, one row a protocol.

    The task's numbers (:attr:`~olv2bench.tasks.TaskSpec.metrics`), and the
    F-score where the task has one (centerline: not part of OLS).

    Parameters
    ----------
    results : sequence of Result
    """
    spec = task_spec(results[0].task)
    names = list(spec.metrics)
    with_f = spec.f_score
    head = f"{'protocol':<9}" + "".join(f"{n:>9}" for n in names) + (f"{FSCORE_KEY:>9}" if with_f else "")
    lines = [head, "-" * len(head)]
    for r in results:
        f_text = "n/a" if r.f_score is None else f"{r.f_score:.4f}"
        lines.append(f"{r.protocol:<9}" + "".join(f"{r[n]:>9.4f}" for n in names) + (f"{f_text:>9}" if with_f else ""))
    first = results[0]
    c = first.counts
    method = first.submission.get("method")
    if method:
        lines.append(f"method: {clip(method)}")
    assert spec.count_line is not None  # register_task checks it
    lines.append(spec.count_line(c))
    for r in results:
        prefix = f"({r.protocol}) " if len(results) > 1 and r.area_ap else ""
        if r.lane_ap:
            lines.append(prefix + "lane AP " + ", ".join(f"{k}: {v:.4f}" for k, v in r.lane_ap.items()))
        for name, a in r.area_ap.items():
            lines.append(prefix + f"{name} AP " + ", ".join(f"{k}: {v:.4f}" for k, v in a["AP"].items()))
        if not r.area_ap:
            break
    vacuous = [name for name, a in first.attribute_ap.items() if a["vacuous"]]
    if vacuous:
        lines.append(f"DET_t counts {len(vacuous)} vacuous attribute(s) as AP 1: " + ", ".join(vacuous))
    tied = sum(first.ties.values())
    if tied:
        lines.append(f"{tied} tied confidences, ordered as the official kit orders them (tie order: {first.config.tie_order.value})")
    lines.extend(legend(spec.name))
    return "\n".join(lines)


def legend(task: str) -> Sequence[str]:
    """The two lines under the score table: what the overall score is made of, and which numbers compare."""
    spec = task_spec(task)
    return tuple(line for line in (spec.legend, spec.protocol_note) if line)


def format_breakdowns(results: Sequence[Any]) -> str:
    """The breakdown parts of each result, one row a part, protocol named.

    Parameters
    ----------
    results : sequence of Result
        With :attr:`~olv2bench.result.Result.breakdowns`.
    """
    spec = task_spec(results[0].task if results else DEFAULT_TASK)
    names = list(spec.metrics)
    shown = {p: one_line(p) for r in results for p in r.breakdowns}  # part names hold segment ids: user data
    width = max([len("part")] + [len(s) for s in shown.values()])
    head = f"{'protocol':<9}{'part':<{width + 2}}" + "".join(f"{n:>9}" for n in names)
    head += "".join(f"{heading:>{w}}" for heading, _, _, w in spec.part_columns)
    lines = [head, "-" * len(head)]
    for r in results:
        for part, sub in r.breakdowns.items():
            c = sub.counts
            row = f"{r.protocol:<9}{shown[part]:<{width + 2}}" + "".join(f"{sub[n]:>9.4f}" for n in names)
            row += "".join(f"{c[gt]}/{c[pred]}".rjust(w) for _, gt, pred, w in spec.part_columns)
            lines.append(row)
    if results:
        sizes = [f"{clip(part, 40)} {len(sub.evidence)} frame(s) of {sub.segment_count} segment(s)"
                 for part, sub in results[0].breakdowns.items() if results[0].breakdown_kinds.get(part) == "group"]
        if sizes:
            lines.append("groups: " + "; ".join(sizes))
    cfg = results[0].breakdown_config if results else None
    if cfg is not None and cfg.close_far and spec.close_far_note:
        lines.append(spec.close_far_note.format(x=cfg.close_far_x_m))
    return "\n".join(lines)

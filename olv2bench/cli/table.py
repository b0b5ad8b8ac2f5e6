"""Human-readable renderings of results (strings only; the CLI prints them)."""

from __future__ import annotations

from typing import Sequence

from ..config import task_metrics
from ..result import Result

__all__ = ["format_table"]


def format_table(results: Sequence[Result]) -> str:
    """A compact table of the five numbers (six for lane segments), one row a protocol.

    Parameters
    ----------
    results : sequence of Result
    """
    names = list(task_metrics(results[0].task))
    head = f"{'protocol':<9}" + "".join(f"{n:>9}" for n in names)
    lines = [head, "-" * len(head)]
    for r in results:
        lines.append(f"{r.protocol:<9}" + "".join(f"{r[n]:>9.4f}" for n in names))
    first = results[0]
    c = first.counts
    method = first.submission.get("method")
    if method:
        lines.append(f"method: {method}")
    if first.task == "lanesegment":
        lines.append(
            f"{c['frames']} frames; lane segments {c['gt_lane_segments']} GT / {c['pred_lane_segments']} predicted; "
            f"areas {c['gt_areas']} GT / {c['pred_areas']} predicted; "
            f"traffic elements {c['gt_traffic_elements']} GT / {c['pred_traffic_elements']} predicted"
        )
    else:
        lines.append(
            f"{c['frames']} frames; lanes {c['gt_lanes']} GT / {c['pred_lanes']} predicted; "
            f"traffic elements {c['gt_traffic_elements']} GT / {c['pred_traffic_elements']} predicted"
        )
    for r in results:
        prefix = f"({r.protocol}) " if len(results) > 1 and r.area_ap else ""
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
    return "\n".join(lines)

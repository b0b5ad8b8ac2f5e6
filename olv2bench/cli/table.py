"""Human-readable renderings of results (strings only; the CLI prints them)."""

from __future__ import annotations

from typing import Sequence

from ..config import Metric
from ..errors import clip
from ..result import Result

__all__ = ["format_table"]


def format_table(results: Sequence[Result]) -> str:
    """A compact table of the five numbers, one row a protocol.

    Parameters
    ----------
    results : sequence of Result
    """
    names = [m.value for m in Metric]
    head = f"{'protocol':<9}" + "".join(f"{n:>9}" for n in names)
    lines = [head, "-" * len(head)]
    for r in results:
        lines.append(f"{r.protocol:<9}" + "".join(f"{r[n]:>9.4f}" for n in names))
    first = results[0]
    c = first.counts
    method = first.submission.get("method")
    if method:
        lines.append(f"method: {clip(method)}")
    lines.append(
        f"{c['frames']} frames; lanes {c['gt_lanes']} GT / {c['pred_lanes']} predicted; "
        f"traffic elements {c['gt_traffic_elements']} GT / {c['pred_traffic_elements']} predicted"
    )
    lines.append("lane AP " + ", ".join(f"{k}: {v:.4f}" for k, v in first.lane_ap.items()))
    vacuous = [name for name, a in first.attribute_ap.items() if a["vacuous"]]
    if vacuous:
        lines.append(f"DET_t counts {len(vacuous)} vacuous attribute(s) as AP 1: " + ", ".join(vacuous))
    tied = first.ties["lane_confidences_tied"] + first.ties["traffic_element_confidences_tied"]
    if tied:
        lines.append(f"{tied} tied confidences, ordered as the official kit orders them (tie order: {first.config.tie_order.value})")
    return "\n".join(lines)

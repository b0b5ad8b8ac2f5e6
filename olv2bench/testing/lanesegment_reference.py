"""The lane-segment breakdowns the slow way: cut the official dicts, score each part whole.

A test oracle for :mod:`olv2bench.metrics.breakdown`'s lane-segment parts. It
decides, with plain loops over segments, areas and points, which segments
and areas of every frame belong to a part, writes the part out as official
per-frame dicts (lists filtered, topology matrices cut entry by entry), and
scores that collection with the plain evaluator, which knows nothing of
breakdowns. The fast path must give the same numbers: a part *is* the input
cut and scored whole. It is far too slow for real use.

The rules (``docs/lanesegment.md``):

* close / far: a lane segment (GT or predicted) is close when every point of
  its centerline has ``|x| <= x_limit_m``; an area when every one of its
  points has; traffic elements are all kept;
* intersection / non_intersection: a GT segment by its own
  ``is_intersection_or_connector``; a predicted segment by the flag of the GT
  segment of its frame with the least lane-segment distance (the distance the
  matching uses, v1.1's closed-ring rule, the sentinel where the relaxed
  centerline Chamfer pre-filter fails; the first on ties); without GT segments
  a prediction goes to non_intersection; areas and traffic elements are all kept;
* segment: the frames of each dataset segment alone.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..config import EvalConfig
from ..constants import CLOSE_FAR_X_M
from ..frames.frame import INTERSECTION_KEY
from . import reference

__all__ = ["reference_segment_distance", "reference_nearest", "reference_ls_parts"]

#: Keep flags of one frame: (segments, areas or None for all), GT then predictions.
Keep = Tuple[List[bool], Optional[List[bool]], List[bool], Optional[List[bool]]]


def _close(points: Any, x_limit_m: float) -> bool:
    return all(abs(float(p[0])) <= x_limit_m for p in np.asarray(points))


def reference_segment_distance(gt: Mapping[str, Any], pred: Mapping[str, Any], config: EvalConfig) -> float:
    """The lane-segment distance of one GT and one predicted segment (v1.1's closed-ring rule)."""
    gc, pc = np.asarray(gt["centerline"]), np.asarray(pred["centerline"])
    r = reference._relaxation(gc)
    if reference.chamfer(gc, pc) * r >= config.chamfer_prefilter_m:
        return config.sentinel_distance_m
    left = reference.chamfer(np.asarray(gt["left_laneline"]), np.asarray(pred["left_laneline"]))
    right = reference.chamfer(np.asarray(gt["right_laneline"]), np.asarray(pred["right_laneline"]))
    return 0.5 * (reference.frechet(gc, pc) + left + right) * r


def reference_nearest(gt_segments: Sequence[Mapping[str, Any]], pred: Mapping[str, Any],
                      config: EvalConfig) -> Optional[int]:
    """The index of the GT segment nearest ``pred`` (the first on ties), or None without GT segments."""
    best, best_d = None, float("inf")
    for i, g in enumerate(gt_segments):
        d = reference_segment_distance(g, pred, config)
        if best is None or d < best_d:
            best, best_d = i, d
    return best


def _cut(frame: Mapping[str, Any], keep_ls: List[bool], keep_area: Optional[List[bool]]) -> Dict[str, Any]:
    """An official per-frame dict with only the kept segments (and areas), topology cut alike."""
    kept = [i for i, k in enumerate(keep_ls) if k]
    out = dict(frame)
    out["lane_segment"] = [frame["lane_segment"][i] for i in kept]
    if keep_area is not None:
        out["area"] = [a for a, k in zip(frame["area"], keep_area) if k]
    lsls = np.asarray(frame["topology_lsls"])
    lste = np.asarray(frame["topology_lste"])
    n_te = len(frame["traffic_element"])
    out["topology_lsls"] = np.array([[lsls[i][j] for j in kept] for i in kept],
                                    dtype=lsls.dtype).reshape(len(kept), len(kept))
    out["topology_lste"] = np.array([[lste[i][j] for j in range(n_te)] for i in kept],
                                    dtype=lste.dtype).reshape(len(kept), n_te)
    return out


def _close_far_keeps(g: Mapping[str, Any], p: Mapping[str, Any], x: float, want: bool) -> Keep:
    return ([_close(s["centerline"], x) == want for s in g["lane_segment"]],
            [_close(a["points"], x) == want for a in g["area"]],
            [_close(s["centerline"], x) == want for s in p["lane_segment"]],
            [_close(a["points"], x) == want for a in p["area"]])


def _pred_intersection_flags(g: Mapping[str, Any], p: Mapping[str, Any], config: EvalConfig) -> List[bool]:
    """Each predicted segment's flag: its nearest GT segment's, False without GT segments."""
    flags = [bool(s[INTERSECTION_KEY]) for s in g["lane_segment"]]
    pred_flags = []
    for s in p["lane_segment"]:
        near = reference_nearest(g["lane_segment"], s, config)
        pred_flags.append(False if near is None else flags[near])
    return pred_flags


def _intersection_keeps(g: Mapping[str, Any], pred_flags: List[bool], want: bool) -> Keep:
    flags = [bool(s[INTERSECTION_KEY]) for s in g["lane_segment"]]
    return [f == want for f in flags], None, [f == want for f in pred_flags], None


def reference_ls_parts(
    gt: Mapping[Any, Mapping[str, Any]],
    submission: Mapping[str, Any],
    protocols: Sequence[str] = ("v1.0", "v1.1"),
    config: Optional[EvalConfig] = None,
    x_limit_m: float = CLOSE_FAR_X_M,
    parts: Sequence[str] = ("close", "far", "intersection", "non_intersection"),
    segments: bool = False,
) -> Dict[str, Dict[str, Dict[str, float]]]:
    """The numbers of each lane-segment part, by cutting the input and scoring it whole.

    Parameters
    ----------
    gt : dict
        The official lane-segment GT collection ``{token: {..., "annotation": {...}}}``.
    submission : dict
        The official submission ``{"results": {token: {"predictions": {...}}}, ...}``
        (every GT frame predicted).
    protocols : sequence of str
    config : EvalConfig, optional
    x_limit_m : float
        The close / far limit.
    parts : sequence of str
        Which of ``close``, ``far``, ``intersection``, ``non_intersection``.
    segments : bool
        Also each dataset segment's frames alone, keyed by segment id.

    Returns
    -------
    dict of str to dict of str to dict of str to float
        ``{protocol: {part: {metric: value}}}``.
    """
    from ..evaluator import evaluate_protocols  # the plain evaluator, without breakdowns

    config = config or EvalConfig()
    # The nearest GT segment of every prediction, found once per frame for both intersection parts.
    nearest_flags: Dict[Any, List[bool]] = {}

    def pred_flags(token: Any, g: Mapping[str, Any], p: Mapping[str, Any]) -> List[bool]:
        if token not in nearest_flags:
            nearest_flags[token] = _pred_intersection_flags(g, p, config)
        return nearest_flags[token]

    rules: Dict[str, Callable[[Any, Mapping[str, Any], Mapping[str, Any]], Keep]] = {
        "close": lambda t, g, p: _close_far_keeps(g, p, x_limit_m, True),
        "far": lambda t, g, p: _close_far_keeps(g, p, x_limit_m, False),
        "intersection": lambda t, g, p: _intersection_keeps(g, pred_flags(t, g, p), True),
        "non_intersection": lambda t, g, p: _intersection_keeps(g, pred_flags(t, g, p), False),
    }
    results = submission["results"]
    out: Dict[str, Dict[str, Dict[str, float]]] = {proto: {} for proto in protocols}

    def score(name: str, g_part: Dict[Any, Any], p_part: Dict[Any, Any]) -> None:
        res = evaluate_protocols(g_part, {"results": p_part}, protocols, config=config, task="lanesegment")
        for proto in protocols:
            out[proto][name] = dict(res[proto].metrics)

    for name in parts:
        g_part, p_part = {}, {}
        for token, entry in gt.items():
            g, p = entry["annotation"], results[token]["predictions"]
            gk, gak, pk, pak = rules[name](token, g, p)
            g_part[token] = {"annotation": _cut(g, gk, gak)}
            p_part[token] = {"predictions": _cut(p, pk, pak)}
        score(name, g_part, p_part)
    if segments:
        for seg in dict.fromkeys(token[1] for token in gt):
            score(seg, {t: e for t, e in gt.items() if t[1] == seg},
                  {t: results[t] for t in gt if t[1] == seg})
    return out

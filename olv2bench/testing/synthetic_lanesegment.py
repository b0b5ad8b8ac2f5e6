"""A synthetic lane-segment scene generator, in the official formats.

The lane-segment counterpart of :mod:`olv2bench.testing.synthetic`, for the
benchmarks and tests: ground truth of multi-lane roads cut into consecutive
lane segments (a centerline and its two lanelines, 10 points each),
pedestrian crossings (closed 20-point rings) and road boundaries (open
20-point lines), traffic elements with the segments they govern, and
model-like predictions (detections with lateral and per-point errors,
misses, false positives up to a fixed query count, edge confidences for
every pair). Its output is synthetic and never a result of any model.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Tuple

import numpy as np

from .synthetic import LANE_WIDTH_M

__all__ = ["LsSceneSpec", "LsPredSpec", "make_ls_ground_truth", "make_ls_predictions"]

#: Points of a centerline or laneline, and of an area, as the official collection resamples them.
LINE_POINTS = 10
AREA_POINTS = 20
#: The BEV range the lanes are drawn in (metres ahead and behind the ego car).
_RANGE_X_M = 50.0


@dataclasses.dataclass(frozen=True)
class LsSceneSpec:
    """Shape of a synthetic lane-segment ground truth.

    Attributes
    ----------
    frames : int
    segments : int
        Frames are spread over this many scenes.
    lanes : tuple of int
        Fewest and most lanes of a road (both directions); each lane is cut
        into ``pieces`` consecutive segments.
    pieces : tuple of int
        Fewest and most segments along a lane.
    crossings : tuple of int
        Fewest and most pedestrian crossings a frame (two road boundaries are added).
    elements : tuple of int
        Fewest and most traffic elements a frame.
    split : str
    """

    frames: int = 8
    segments: int = 2
    lanes: Tuple[int, int] = (5, 8)
    pieces: Tuple[int, int] = (6, 7)
    crossings: Tuple[int, int] = (1, 3)
    elements: Tuple[int, int] = (2, 8)
    split: str = "val"


@dataclasses.dataclass(frozen=True)
class LsPredSpec:
    """Quality and size of synthetic lane-segment predictions.

    Attributes
    ----------
    lanes, areas, elements : int
        Predicted entries a frame (detections first, false positives up to this count).
    recall : float
        Share of the GT entries detected.
    lateral_m : float
        Standard deviation of a detection's sideways offset (metres).
    seed : int
    """

    lanes: int = 200
    areas: int = 50
    elements: int = 20
    recall: float = 0.85
    lateral_m: float = 0.5
    seed: int = 0


def _line(x0: float, x1: float, lateral: float, bend: float, n: int) -> np.ndarray:
    x = np.linspace(x0, x1, n)
    return np.stack([x, lateral + bend * x * x, 0.01 * x], axis=1)


def _ring(cx: float, cy: float, length: float, width: float, n: int) -> np.ndarray:
    """A closed rectangle of ``n`` points, the last repeating the first (as the official collection keeps it)."""
    corners = np.array([[cx - width / 2, cy - length / 2], [cx + width / 2, cy - length / 2],
                        [cx + width / 2, cy + length / 2], [cx - width / 2, cy + length / 2],
                        [cx - width / 2, cy - length / 2]])
    seg = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    at = np.linspace(0.0, seg.sum(), n)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    xy = np.stack([np.interp(at, cum, corners[:, 0]), np.interp(at, cum, corners[:, 1])], axis=1)
    xy[-1] = xy[0]
    return np.concatenate([xy, np.zeros((n, 1))], axis=1)


def _gt_frame(rng: np.random.Generator, spec: LsSceneSpec) -> Dict[str, Any]:
    n_lanes = int(rng.integers(spec.lanes[0], spec.lanes[1] + 1))
    n_pieces = int(rng.integers(spec.pieces[0], spec.pieces[1] + 1))
    bend = float(rng.normal(0.0, 0.002))
    cuts = np.linspace(-_RANGE_X_M, _RANGE_X_M, n_pieces + 1) + np.r_[0.0, rng.uniform(-3, 3, n_pieces - 1), 0.0]
    half = LANE_WIDTH_M / 2
    segments: List[Dict[str, Any]] = []
    for lane in range(n_lanes):
        lateral = (lane - (n_lanes - 1) / 2) * LANE_WIDTH_M
        for p in range(n_pieces):
            a, b = (cuts[p], cuts[p + 1]) if lateral <= 0 else (cuts[n_pieces - p], cuts[n_pieces - p - 1])
            segments.append({
                "id": len(segments),
                "centerline": _line(a, b, lateral, bend, LINE_POINTS).astype(np.float32),
                "left_laneline": _line(a, b, lateral + (half if lateral <= 0 else -half), bend,
                                       LINE_POINTS).astype(np.float32),
                "right_laneline": _line(a, b, lateral - (half if lateral <= 0 else -half), bend,
                                        LINE_POINTS).astype(np.float32),
                "left_laneline_type": 2, "right_laneline_type": 1,
                "is_intersection_or_connector": False,
            })
    L = len(segments)
    lsls = np.zeros((L, L), dtype=np.int8)
    for lane in range(n_lanes):
        for p in range(n_pieces - 1):
            lsls[lane * n_pieces + p, lane * n_pieces + p + 1] = 1
    areas: List[Dict[str, Any]] = []
    edge = n_lanes * half + 1.0
    for _ in range(int(rng.integers(spec.crossings[0], spec.crossings[1] + 1))):
        ring = _ring(float(rng.uniform(-40, 40)), 0.0, 2 * edge, 4.0, AREA_POINTS)
        areas.append({"id": 1000 + len(areas), "category": 1, "points": ring.astype(np.float32)})
    for side in (-1.0, 1.0):
        boundary = _line(-_RANGE_X_M, _RANGE_X_M, side * edge, bend, AREA_POINTS)
        areas.append({"id": 1000 + len(areas), "category": 2, "points": boundary.astype(np.float32)})
    elements: List[Dict[str, Any]] = []
    T = int(rng.integers(spec.elements[0], spec.elements[1] + 1))
    for _ in range(T):
        x1, y1 = rng.uniform(200, 1600), rng.uniform(100, 700)
        w, h = rng.uniform(15, 80), rng.uniform(15, 80)
        elements.append({"id": 2000 + len(elements), "category": int(rng.integers(1, 3)),
                         "attribute": int(rng.integers(0, 13)),
                         "points": np.array([[x1, y1], [x1 + w, y1 + h]], dtype=np.float32)})
    lste = np.zeros((L, T), dtype=np.int8)
    for j in range(T):
        lane = int(rng.integers(0, n_lanes))
        lste[lane * n_pieces + n_pieces // 2, j] = 1
    return {"lane_segment": segments, "area": areas, "traffic_element": elements,
            "topology_lsls": lsls, "topology_lste": lste}


def make_ls_ground_truth(spec: LsSceneSpec = LsSceneSpec(), seed: int = 0) -> Dict[Tuple[str, str, str], Dict[str, Any]]:
    """A GT collection ``{token: {"segment_id", "timestamp", "annotation"}}`` (the official layout)."""
    rng = np.random.default_rng(seed)
    out: Dict[Tuple[str, str, str], Dict[str, Any]] = {}
    for f in range(spec.frames):
        seg = f"{f % max(1, spec.segments):08d}"
        ts = str(315970000000000000 + f * 100_000_000)
        out[(spec.split, seg, ts)] = {"segment_id": seg, "timestamp": int(ts), "annotation": _gt_frame(rng, spec)}
    return out


def _jitter(rng: np.random.Generator, line: np.ndarray, shift: np.ndarray, noise: float) -> np.ndarray:
    return (line + shift + rng.normal(0.0, noise, line.shape)).astype(np.float32)


def _pred_frame(rng: np.random.Generator, ann: Dict[str, Any], spec: LsPredSpec) -> Dict[str, Any]:
    segments: List[Dict[str, Any]] = []
    source: List[int] = []  # the GT segment each prediction detects, -1 for a false positive
    for i, seg in enumerate(ann["lane_segment"]):
        if rng.random() >= spec.recall or len(segments) >= spec.lanes:
            continue
        shift = np.array([rng.normal(0.0, 1.0), rng.normal(0.0, spec.lateral_m), 0.0])
        item: Dict[str, Any] = {"id": len(segments)}
        for key in ("centerline", "left_laneline", "right_laneline"):
            item[key] = _jitter(rng, seg[key], shift, 0.1)
        item.update(left_laneline_type=2, right_laneline_type=1, is_intersection_or_connector=False,
                    confidence=float(rng.uniform(0.3, 1.0)))
        segments.append(item)
        source.append(i)
    while len(segments) < spec.lanes:
        x0, y0 = rng.uniform(-_RANGE_X_M, _RANGE_X_M - 15), rng.uniform(-15, 15)
        c = _line(x0, x0 + rng.uniform(8, 25), y0, float(rng.normal(0, 0.003)), LINE_POINTS)
        segments.append({"id": len(segments),
                         "centerline": c.astype(np.float32),
                         "left_laneline": (c + [0, LANE_WIDTH_M / 2, 0]).astype(np.float32),
                         "right_laneline": (c - [0, LANE_WIDTH_M / 2, 0]).astype(np.float32),
                         "left_laneline_type": 1, "right_laneline_type": 1,
                         "is_intersection_or_connector": bool(rng.random() < 0.1),
                         "confidence": float(rng.uniform(0.0, 0.5))})
        source.append(-1)
    areas: List[Dict[str, Any]] = []
    for a in ann["area"]:
        if rng.random() < spec.recall and len(areas) < spec.areas:
            shift = np.array([rng.normal(0.0, 0.5), rng.normal(0.0, 0.5), 0.0])
            areas.append({"id": len(areas), "category": a["category"], "points": _jitter(rng, a["points"], shift, 0.1),
                          "confidence": float(rng.uniform(0.3, 1.0))})
    while len(areas) < spec.areas:
        if rng.random() < 0.5:
            pts = _ring(float(rng.uniform(-40, 40)), float(rng.uniform(-10, 10)), rng.uniform(8, 25), 4.0, AREA_POINTS)
            cat = 1
        else:
            x0 = rng.uniform(-_RANGE_X_M, 0)
            pts = _line(x0, x0 + rng.uniform(20, 50), rng.uniform(-15, 15), 0.0, AREA_POINTS)
            cat = 2
        areas.append({"id": len(areas), "category": cat, "points": pts.astype(np.float32),
                      "confidence": float(rng.uniform(0.0, 0.5))})
    elements: List[Dict[str, Any]] = []
    te_source: List[int] = []
    for j, te in enumerate(ann["traffic_element"]):
        if rng.random() < spec.recall and len(elements) < spec.elements:
            box = (te["points"] + rng.normal(0.0, 3.0, (2, 2))).astype(np.float32)
            attr = te["attribute"] if rng.random() < 0.8 else int(rng.integers(0, 13))
            elements.append({"id": len(elements), "category": te["category"], "attribute": attr, "points": box,
                             "confidence": float(rng.uniform(0.3, 1.0))})
            te_source.append(j)
    while len(elements) < spec.elements:
        x1, y1 = rng.uniform(0, 1800), rng.uniform(0, 900)
        elements.append({"id": len(elements), "category": 1, "attribute": int(rng.integers(0, 13)),
                         "points": np.array([[x1, y1], [x1 + 30, y1 + 30]], dtype=np.float32),
                         "confidence": float(rng.uniform(0.0, 0.5))})
        te_source.append(-1)
    P, T = len(segments), len(elements)
    gt_lsls, gt_lste = ann["topology_lsls"], ann["topology_lste"]
    src = np.asarray(source)
    det = src >= 0
    lsls = rng.uniform(0.0, 0.3, (P, P))
    if det.any():
        block = gt_lsls[np.ix_(src[det], src[det])].astype(bool)
        sub = lsls[np.ix_(det, det)]
        sub[block] = rng.uniform(0.4, 1.0, int(block.sum()))
        lsls[np.ix_(det, det)] = sub
    lste = rng.uniform(0.0, 0.3, (P, T))
    te_src = np.asarray(te_source, dtype=np.int64)
    te_det = te_src >= 0
    if det.any() and te_det.any():
        block = gt_lste[np.ix_(src[det], te_src[te_det])].astype(bool)
        sub = lste[np.ix_(det, te_det)]
        sub[block] = rng.uniform(0.4, 1.0, int(block.sum()))
        lste[np.ix_(det, te_det)] = sub
    order = rng.permutation(P)
    segments = [segments[k] for k in order]
    return {"lane_segment": segments, "area": areas, "traffic_element": elements,
            "topology_lsls": lsls[np.ix_(order, order)].astype(np.float16),
            "topology_lste": lste[order].astype(np.float16)}


def make_ls_predictions(ground_truth: Dict[Tuple[str, str, str], Dict[str, Any]],
                        spec: LsPredSpec = LsPredSpec()) -> Dict[str, Any]:
    """An official lane-segment submission dict for ``ground_truth`` (from :func:`make_ls_ground_truth`)."""
    rng = np.random.default_rng(spec.seed)
    results = {token: {"predictions": _pred_frame(rng, frame["annotation"], spec)}
               for token, frame in ground_truth.items()}
    return {"method": "synthetic", "e-mail": "", "institution / company": "", "country / region": "",
            "authors": [], "results": results}

"""A synthetic scene generator, in the official formats.

Used by the tests, the benchmarks and the demos: it makes ground truth (lane
centerlines on straight roads, merges and intersections, traffic lights and
signs, their topology) and model-like predictions of a chosen quality. Its
output is synthetic and never a result of any model.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ..frames.frame import INTERSECTION_KEY

__all__ = ["SceneSpec", "PredSpec", "make_ground_truth", "make_predictions", "make_case"]

LANE_WIDTH_M = 3.5


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """Shape of a synthetic ground truth.

    Attributes
    ----------
    frames : int
    segments : int
        Frames are spread over this many segments (scenes).
    lanes : int
        GT lanes per frame (about).
    elements : int
        GT traffic elements per frame (about).
    points : int
        Points per GT lane (11 as in the official validation pickles).
    kind : str
        ``"mixed"``, ``"intersection"`` or ``"merge"``.
    occlusion : float
        Share of the lanes beyond 25 m that are hidden (an occluded scene
        makes predictions there harder).
    split : str
    """

    frames: int = 8
    segments: int = 2
    lanes: int = 12
    elements: int = 4
    points: int = 11
    kind: str = "mixed"
    occlusion: float = 0.0
    split: str = "val"


@dataclasses.dataclass(frozen=True)
class PredSpec:
    """Quality of synthetic predictions.

    Attributes
    ----------
    quality : float
        In [0, 1]: recall of lanes and elements, and inverse of the noise.
    lanes : int, optional
        Predicted lanes a frame (padded with false positives); default: as many
        as found plus a few.
    elements : int, optional
    points : int
        Points per predicted lane.
    dtype : str
        ``"float32"``, ``"float16"`` or ``"float64"`` for points and boxes.
    confidence_decimals : int, optional
        Round confidences (makes ties).
    seed : int
    """

    quality: float = 0.7
    lanes: Optional[int] = None
    elements: Optional[int] = None
    points: int = 11
    dtype: str = "float32"
    confidence_decimals: Optional[int] = None
    seed: int = 0


def _polyline(rng: np.random.Generator, kind: str, lateral: float, n: int) -> np.ndarray:
    x = np.linspace(-50.0, 50.0, n)
    if kind == "turn":
        # A quarter turn across an intersection.
        t = np.linspace(0, np.pi / 2, n)
        radius = 15.0 + lateral
        pts = np.stack([radius * np.sin(t) - 5.0, lateral + radius * (1 - np.cos(t)) * np.sign(lateral or 1)], 1)
    elif kind == "merge":
        y = lateral - (lateral - np.round(lateral / LANE_WIDTH_M) * LANE_WIDTH_M * 0.5) / (1 + np.exp(-x / 8))
        pts = np.stack([x, y], 1)
    else:
        bend = rng.normal(0, 0.0008)
        pts = np.stack([x, lateral + bend * x**2], 1)
    z = rng.normal(0, 0.05) + 0.002 * pts[:, 0]
    return np.column_stack([pts, z])


def _frame_gt(rng: np.random.Generator, spec: SceneSpec, kind: str) -> Dict[str, Any]:
    L = max(0, int(rng.poisson(spec.lanes))) if spec.lanes else 0
    lanes = []
    for i in range(L):
        lateral = LANE_WIDTH_M * (i // 2 - L // 4) + rng.normal(0, 0.1)
        lk = kind
        if kind == "mixed":
            lk = rng.choice(["straight", "straight", "merge", "turn"])
        elif kind == "intersection":
            lk = "turn" if i % 3 == 0 else "straight"
        pts = _polyline(rng, str(lk), lateral, spec.points)
        if i % 2:  # the other half: successors, shifted ahead
            pts = pts + np.array([100.0 / (spec.points - 1) * (spec.points // 2), 0, 0])
        # The dataset's own flag: turning lanes cross an intersection.
        lanes.append({"id": 100 + i, "points": pts.astype(np.float32), INTERSECTION_KEY: bool(lk == "turn")})
    lclc = np.zeros((L, L), dtype=np.int8)
    for i in range(0, L - 1, 2):
        lclc[i, i + 1] = 1
    T = max(0, int(rng.poisson(spec.elements))) if spec.elements else 0
    elements = []
    for j in range(T):
        x1, y1 = rng.uniform(100, 1700), rng.uniform(100, 800)
        w, h = rng.uniform(20, 120), rng.uniform(20, 120)
        attr = int(rng.choice([1, 2, 3])) if j % 2 == 0 else int(rng.integers(4, 13))
        elements.append(
            {
                "id": 200 + j,
                "category": 1 if attr <= 3 else 2,
                "attribute": attr,
                "points": np.array([[x1, y1], [x1 + w, y1 + h]], dtype=np.float32),
            }
        )
    lcte = np.zeros((L, T), dtype=np.int8)
    for j in range(T):
        if L:
            lcte[rng.integers(0, L), j] = 1
    return {"lane_centerline": lanes, "traffic_element": elements, "topology_lclc": lclc, "topology_lcte": lcte}


def make_ground_truth(spec: SceneSpec = SceneSpec(), seed: int = 0) -> Dict[Tuple[str, str, str], Dict[str, Any]]:
    """A GT collection in the official pickle layout."""
    rng = np.random.default_rng(seed)
    out = {}
    per_seg = -(-spec.frames // max(spec.segments, 1))
    for f in range(spec.frames):
        seg = f"{10000 + seed * 100 + f // per_seg:08d}"
        ts = str(315970000000000000 + f * 100000)
        kind = spec.kind
        ann = _frame_gt(rng, spec, kind)
        token = (spec.split, seg, ts)
        out[token] = {
            "version": "v2.0",
            "segment_id": seg,
            "timestamp": int(ts),
            "meta_data": {"source": "olv2bench.synthetic", "kind": kind, "occlusion": spec.occlusion},
            "annotation": ann,
        }
    return out


def _resample(pts: np.ndarray, m: int) -> np.ndarray:
    if len(pts) == m:
        return pts.copy()
    d = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    s = np.linspace(0, d[-1], m)
    return np.column_stack([np.interp(s, d, pts[:, k]) for k in range(3)])


def _frame_pred(rng: np.random.Generator, ann: Dict[str, Any], spec: PredSpec, occlusion: float) -> Dict[str, Any]:
    q = float(np.clip(spec.quality, 0.0, 1.0))
    dt = np.dtype(spec.dtype)
    lanes: List[np.ndarray] = []
    src: List[Optional[int]] = []
    for g, lane in enumerate(ann["lane_centerline"]):
        pts = lane["points"].astype(np.float64)
        hidden = occlusion > 0 and np.abs(pts[:, 0]).min() > 25 and rng.random() < occlusion
        if rng.random() > 0.35 + 0.6 * q or hidden:
            continue
        noise = (1.0 - q) * 1.6 + 0.05
        p = _resample(pts, spec.points) + rng.normal(0, noise, 3) * np.array([1, 1, 0.2]) + rng.normal(0, noise * 0.3, (spec.points, 3))
        lanes.append(p)
        src.append(g)
    n_target = spec.lanes if spec.lanes is not None else len(lanes) + int(rng.integers(0, 4))
    while len(lanes) < n_target:
        base = _polyline(rng, "straight", rng.uniform(-20, 20), spec.points)
        lanes.append(base + rng.normal(0, 0.3, base.shape))
        src.append(None)
    lanes, src = lanes[:n_target], src[:n_target]
    conf = np.clip(np.array([rng.beta(2 + 6 * q, 2) if s is not None else rng.beta(2, 4) for s in src]), 0, 1)
    if spec.confidence_decimals is not None:
        conf = np.round(conf, spec.confidence_decimals)
    L = len(lanes)
    # Predicted edges: GT edges between matched lanes get a high score, the rest noise.
    src_idx = np.array([-1 if x is None else x for x in src], dtype=np.int64)
    known = src_idx >= 0
    gl = np.asarray(ann["topology_lclc"], dtype=bool)
    lclc = rng.uniform(0, 0.45, (L, L))
    if known.any() and gl.size:
        pair = known[:, None] & known[None, :]
        true_edge = np.zeros((L, L), dtype=bool)
        ks = np.flatnonzero(known)
        true_edge[np.ix_(ks, ks)] = gl[np.ix_(src_idx[ks], src_idx[ks])]
        lclc = np.where(pair & true_edge, rng.uniform(0.3 + 0.6 * q, 1.0, (L, L)), lclc)
    spurious = rng.random((L, L)) < 0.03 * (1 - q)
    lclc = np.where(spurious, rng.uniform(0.5, 0.9, (L, L)), lclc)
    elements: List[Tuple[np.ndarray, int]] = []
    tsrc: List[Optional[int]] = []
    for j, te in enumerate(ann["traffic_element"]):
        if rng.random() > 0.4 + 0.55 * q:
            continue
        box = te["points"].astype(np.float64) + rng.normal(0, (1 - q) * 15 + 1, (2, 2))
        attr = te["attribute"] if rng.random() < 0.5 + 0.5 * q else int(rng.integers(0, 13))
        elements.append((box, attr))
        tsrc.append(j)
    n_te = spec.elements if spec.elements is not None else len(elements) + int(rng.integers(0, 2))
    while len(elements) < n_te:
        x1, y1 = rng.uniform(0, 1800), rng.uniform(0, 900)
        elements.append((np.array([[x1, y1], [x1 + 50, y1 + 60]]), int(rng.integers(0, 13))))
        tsrc.append(None)
    elements, tsrc = elements[:n_te], tsrc[:n_te]
    T = len(elements)
    te_conf = np.clip(np.array([rng.beta(2 + 6 * q, 2) if s is not None else rng.beta(2, 4) for s in tsrc]), 0, 1)
    if spec.confidence_decimals is not None:
        te_conf = np.round(te_conf, spec.confidence_decimals)
    gt_lt = np.asarray(ann["topology_lcte"], dtype=bool)
    lcte = rng.uniform(0, 0.45, (L, T))
    tsrc_idx = np.array([-1 if x is None else x for x in tsrc], dtype=np.int64)
    tknown = tsrc_idx >= 0
    if known.any() and tknown.any() and gt_lt.size:
        ks, ts = np.flatnonzero(known), np.flatnonzero(tknown)
        true_edge = np.zeros((L, T), dtype=bool)
        true_edge[np.ix_(ks, ts)] = gt_lt[np.ix_(src_idx[ks], tsrc_idx[ts])]
        lcte = np.where(true_edge, rng.uniform(0.3 + 0.6 * q, 1.0, (L, T)), lcte)
    conf_cast = (lambda c: dt.type(c)) if dt == np.float16 else float
    return {
        "lane_centerline": [
            {"id": i, "points": lanes[i].astype(dt), "confidence": conf_cast(conf[i])} for i in range(L)
        ],
        "traffic_element": [
            {
                "id": 1000 + j,
                "category": 1 if elements[j][1] <= 3 else 2,
                "attribute": int(elements[j][1]),
                "points": elements[j][0].astype(dt),
                "confidence": conf_cast(te_conf[j]),
            }
            for j in range(T)
        ],
        "topology_lclc": lclc.astype(np.float32 if dt != np.float16 else np.float16),
        "topology_lcte": lcte.astype(np.float32 if dt != np.float16 else np.float16),
    }


def make_predictions(
    ground_truth: Dict[Tuple[str, str, str], Dict[str, Any]],
    spec: PredSpec = PredSpec(),
    method: str = "synthetic",
) -> Dict[str, Any]:
    """A submission in the official pickle layout, for a GT collection."""
    rng = np.random.default_rng(spec.seed)
    results = {}
    for token, entry in ground_truth.items():
        occ = float(entry.get("meta_data", {}).get("occlusion", 0.0))
        results[token] = {"predictions": _frame_pred(rng, entry["annotation"], spec, occ)}
    return {
        "method": method,
        "e-mail": "nobody@example.invalid",
        "institution / company": "synthetic",
        "country / region": "none",
        "authors": ["olv2bench.synthetic"],
        "results": results,
    }


def make_case(
    scene: SceneSpec = SceneSpec(), pred: PredSpec = PredSpec(), seed: int = 0
) -> Tuple[Dict[Tuple[str, str, str], Dict[str, Any]], Dict[str, Any]]:
    """Ground truth and predictions together."""
    gt = make_ground_truth(scene, seed)
    return gt, make_predictions(gt, pred)

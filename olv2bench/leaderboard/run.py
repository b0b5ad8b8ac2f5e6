"""``olv2bench leaderboard FOLDER``: score every entry, bootstrap, render.

Scores are cached per entry in ``FOLDER/.cache`` under a key made of the
content of its prediction file, the content of the ground truth, the
protocols, the close/far limit and the olv2bench version, so adding an entry
rescores only that entry. The cache holds per-frame evidence as ``.npz``
(read without pickle) and the point estimates as JSON.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from typing import Any, Callable, Dict, Optional

import numpy as np

from .._version import __version__
from ..io import open_ground_truth, open_predictions
from ..metrics.breakdown import close_far_split
from ..config import EvalConfig, Metric
from ..errors import InputError
from ..evaluator import OLV2BenchWarning, pair_frames, result_from_evidence
from ..metrics.ols import ols
from ..metrics.parallel import evidence_for_pairs
from . import bootstrap as bs
from .manifest import Manifest, load_manifest
from .render import write_outputs
from .store import load_evidence, save_evidence

__all__ = ["run_leaderboard", "build_report", "MIN_SEGMENTS"]

METRICS = tuple(m.value for m in Metric)
#: Fewer segments than this and segment-level intervals are flagged as unreliable.
MIN_SEGMENTS = 10


def _file_digest(path: str, h=None) -> str:
    h = h or hashlib.sha256()
    if os.path.isdir(path):
        for root, dirs, files in os.walk(path):
            dirs.sort()
            for name in sorted(files):
                full = os.path.join(root, name)
                h.update(os.path.relpath(full, path).encode() + b"\0")
                _file_digest(full, h)
        return h.hexdigest()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _score_entry(gt, entry, manifest: Manifest, cache_dir: Optional[str], gt_digest: str, log) -> Dict[str, Any]:
    protos = manifest.protocols
    key_text = "|".join([_file_digest(entry.predictions), gt_digest, ",".join(p.value for p in protos),
                         f"{manifest.close_far_x_m:g}", __version__])
    key = hashlib.sha256(key_text.encode()).hexdigest()[:32]
    ev_path = os.path.join(cache_dir, key + ".npz") if cache_dir else None
    js_path = os.path.join(cache_dir, key + ".json") if cache_dir else None
    if ev_path and os.path.exists(ev_path) and os.path.exists(js_path):
        with open(js_path) as fh:
            cached = json.load(fh)
        return {"evidence": load_evidence(ev_path), "results": cached["results"],
                "breakdown": cached["breakdown"], "cached": True}
    log(f"scoring {entry.name}")
    pred = open_predictions(entry.predictions)
    config = EvalConfig(protocol=protos[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OLV2BenchWarning)
        evidence = evidence_for_pairs(list(pair_frames(gt, pred)), config, protos)
        results = {p.value: result_from_evidence(evidence, EvalConfig(protocol=p), pred.metadata).to_dict()
                   for p in protos}
        breakdown: Dict[str, Dict[str, Any]] = {p.value: {} for p in protos}
        for part, (g_part, p_part) in close_far_split(gt, pred, manifest.close_far_x_m).items():
            part_ev = evidence_for_pairs(list(pair_frames(g_part, p_part)), config, protos)
            for p in protos:
                r = result_from_evidence(part_ev, EvalConfig(protocol=p))
                breakdown[p.value][part] = {m: r[m] for m in METRICS}
                breakdown[p.value][part]["gt_lanes"] = r.counts["gt_lanes"]
    if cache_dir:
        os.makedirs(cache_dir, exist_ok=True)
        save_evidence(evidence, ev_path)
        with open(js_path + ".part", "w") as fh:
            json.dump({"entry": entry.name, "results": results, "breakdown": breakdown}, fh)
        os.replace(js_path + ".part", js_path)
    return {"evidence": evidence, "results": results, "breakdown": breakdown, "cached": False}


def _rel(value: float, base: float) -> Optional[float]:
    return None if base == 0 else value / base - 1.0


def _ols_check(row) -> Dict[str, Any]:
    """Is the printed OLS what its four printed metrics give, within their rounding?"""
    m = row.metrics
    half = 0.5e-4  # printed to 4 decimals
    parts = [m[k.value] for k in (Metric.DET_L, Metric.DET_T, Metric.TOP_LL, Metric.TOP_LT)]
    lo = ols(*(max(v - half, 0.0) for v in parts))
    hi = ols(*(v + half for v in parts))
    computed = ols(m["DET_l"], m["DET_t"], m["TOP_ll"], m["TOP_lt"])
    return {"computed": computed, "consistent": bool(lo - half <= m["OLS"] <= hi + half)}


def build_report(manifest: Manifest, gt, scored: Dict[str, Dict[str, Any]], resamples: int, seed: int) -> Dict[str, Any]:
    """Everything the outputs show, as plain JSON-ready data."""
    protos = [p.value for p in manifest.protocols]
    tokens = list(gt.frames)
    segments = sorted({t[1] for t in tokens})
    boot_warn = []
    if len(segments) < MIN_SEGMENTS:
        boot_warn.append(
            f"only {len(segments)} segment(s): segment-level intervals rest on {len(segments)} scene(s) and mean "
            f"little; frames within a scene are not independent, so frame-level intervals are too narrow"
        )
    samples: Dict[str, Dict[str, Dict[str, np.ndarray]]] = {}
    seg_samples: Dict[str, Dict[str, Dict[str, np.ndarray]]] = {}
    if resamples:
        Wf = bs.frame_weights(len(tokens), resamples, np.random.default_rng(seed))
        Ws = bs.segment_weights([t[1] for t in tokens], resamples, np.random.default_rng(seed + 1))
        for name, data in scored.items():
            flat = bs.from_evidence(data["evidence"])
            samples[name] = {p.value: v for p, v in bs.resampled_metrics(flat, Wf, manifest.protocols).items()}
            seg_samples[name] = {p.value: v for p, v in bs.resampled_metrics(flat, Ws, manifest.protocols).items()}
    base = manifest.baseline
    entries = []
    for e in manifest.entries:
        data = scored[e.name]
        item: Dict[str, Any] = {
            "name": e.name, "base_model": e.base_model, "training": e.training, "fusion": e.fusion,
            "trainable_params": e.trainable_params, "lambda": e.lambda_, "notes": e.notes,
            "predictions": os.path.relpath(e.predictions, manifest.folder), "baseline": e.name == base,
            "results": {}, "breakdown": data["breakdown"],
        }
        for p in protos:
            r = data["results"][p]
            res = {m: r[m] for m in METRICS}
            block: Dict[str, Any] = {"metrics": res, "lane_ap": r["lane_ap"], "attribute_ap": r["attribute_ap"],
                                     "counts": r["counts"], "ties": r["ties"]}
            if resamples:
                block["ci"] = {m: bs.interval(samples[e.name][p][m]) for m in METRICS}
                block["ci_segments"] = {m: bs.interval(seg_samples[e.name][p][m]) for m in METRICS}
            if e.name != base:
                b = scored[base]["results"][p]
                delta = {}
                for m in METRICS:
                    d: Dict[str, Any] = {"abs": res[m] - b[m], "rel": _rel(res[m], b[m])}
                    if resamples:
                        diff = samples[e.name][p][m] - samples[base][p][m]
                        sdiff = seg_samples[e.name][p][m] - seg_samples[base][p][m]
                        d["ci"] = bs.interval(diff)
                        d["significant"] = bool(d["ci"][0] > 0 or d["ci"][1] < 0)
                        d["ci_segments"] = bs.interval(sdiff)
                        d["significant_segments"] = bool(d["ci_segments"][0] > 0 or d["ci_segments"][1] < 0)
                    delta[m] = d
                block["delta"] = delta
            item["results"][p] = block
        entries.append(item)
    published = []
    pub_base = next((r for r in manifest.published if r.name == manifest.published_baseline), None)
    for r in manifest.published:
        published.append({
            "name": r.name, "trainable_params": r.trainable_params, "lambda": r.lambda_, "notes": r.notes,
            "metrics": dict(r.metrics), "baseline": r.name == manifest.published_baseline,
            "ols_check": _ols_check(r),
            "relative": {m: (_rel(r.metrics[m], pub_base.metrics[m]) if pub_base and r is not pub_base else None)
                         for m in METRICS},
        })
    return {
        "title": manifest.title,
        "note": manifest.note,
        "synthetic": manifest.synthetic,
        "olv2bench_version": __version__,
        "ground_truth": {"path": os.path.relpath(manifest.ground_truth, manifest.folder), "frames": len(tokens),
                         "segments": len(segments)},
        "protocols": protos,
        "baseline": base,
        "bootstrap": {"resamples": resamples, "seed": seed, "level": 0.95, "paired": True,
                      "segments": len(segments), "min_segments": MIN_SEGMENTS,
                      "segment_marks": len(segments) >= MIN_SEGMENTS, "warnings": boot_warn},
        "close_far_x_m": manifest.close_far_x_m,
        "entries": entries,
        "published": {"source": manifest.published_source, "protocol": manifest.published_protocol,
                      "baseline": manifest.published_baseline, "rows": published},
    }


def run_leaderboard(folder, bootstrap: Optional[int] = None, seed: Optional[int] = None, use_cache: bool = True,
                    log: Callable[[str], None] = lambda line: None) -> str:
    """Score, bootstrap and render; returns a one-paragraph summary."""
    manifest = load_manifest(folder)
    resamples = manifest.resamples if bootstrap is None else bootstrap
    seed = manifest.seed if seed is None else seed
    if resamples < 0:
        raise InputError(f"{{option}} must not be negative, got {resamples}", option="bootstrap")
    gt = open_ground_truth(manifest.ground_truth, split=manifest.split, point_interval=manifest.point_interval)
    gt_digest = _file_digest(manifest.ground_truth)
    cache_dir = os.path.join(manifest.folder, ".cache") if use_cache else None
    scored = {e.name: _score_entry(gt, e, manifest, cache_dir, gt_digest, log) for e in manifest.entries}
    report = build_report(manifest, gt, scored, resamples, seed)
    written = write_outputs(report, manifest.folder)
    fresh = sum(not d["cached"] for d in scored.values())
    lines = [f"{len(manifest.entries)} scored entries ({fresh} scored now, {len(scored) - fresh} from cache), "
             f"{len(manifest.published)} published rows; protocols {', '.join(report['protocols'])}; "
             f"{resamples} paired bootstrap resamples"]
    lines += [f"warning: {w}" for w in report["bootstrap"]["warnings"]]
    lines.append("wrote " + ", ".join(os.path.relpath(p, manifest.folder) for p in written))
    if not any(p.endswith(".png") for p in written):
        lines.append("no PNG chart: it needs matplotlib (pip install 'olv2bench[plot]')")
    return "\n".join(lines)

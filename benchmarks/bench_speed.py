"""Speed of olv2bench against its own slow reference, on generated workloads.

    python benchmarks/bench_speed.py            # the small workloads (about a minute)
    python benchmarks/bench_speed.py --val      # also the validation-scale one (4,800 frames)

For each workload (made by olv2bench.synthetic, sizes printed), it prints
frames per second of the fast engine and of the slow reference (on a few
frames: the reference takes seconds a frame), their ratio, and where the fast
engine spends its time: loading (unpickling or reading Parquet, and
validation), geometry (all lane distance matrices) and the rest (matching,
topology, aggregation). Figures are from one run on this machine; the machine
is shared, so read ratios rather than absolute times.
"""

from __future__ import annotations

import argparse
import os
import pickle
import platform
import sys
import tempfile
import time
import warnings

import numpy as np

import olv2bench
from olv2bench.config import EvalConfig
from olv2bench.evaluator import pair_frames
from olv2bench.metrics import geometry
from olv2bench.metrics.aggregate import aggregate
from olv2bench.metrics.evidence import frame_evidence
from olv2bench.testing import synthetic
from olv2bench.testing.reference import reference_scores

WORKLOADS = {
    "perf-like (11-point predictions)": dict(frames=100, lanes=33, pred_lanes=200, points=11, dtype="float32"),
    "50-point predictions": dict(frames=100, lanes=33, pred_lanes=200, points=50, dtype="float32"),
    "float16 submission (ties)": dict(frames=100, lanes=33, pred_lanes=200, points=11, dtype="float16", decimals=2),
}
VAL = {"validation scale": dict(frames=4800, lanes=33, pred_lanes=200, points=11, dtype="float32")}


def make(spec, seed=0):
    scene = synthetic.SceneSpec(frames=spec["frames"], segments=max(1, spec["frames"] // 32), lanes=spec["lanes"],
                                elements=8)
    pred = synthetic.PredSpec(lanes=spec["pred_lanes"], elements=50, points=spec["points"], dtype=spec["dtype"],
                              confidence_decimals=spec.get("decimals"), quality=0.6, seed=seed)
    return synthetic.make_case(scene, pred, seed=seed)


def run(name, spec, fmt, reference_frames, protocol):
    gt, pred = make(spec)
    with tempfile.TemporaryDirectory() as tmp:
        gt_path = os.path.join(tmp, "gt.pkl")
        with open(gt_path, "wb") as fh:
            pickle.dump(gt, fh, protocol=4)
        if fmt == "parquet":
            pred_path = os.path.join(tmp, "preds.parquet")
            olv2bench.write_predictions(pred, pred_path)
        else:
            pred_path = os.path.join(tmp, "preds.pkl")
            with open(pred_path, "wb") as fh:
                pickle.dump(pred, fh, protocol=4)
        size_mb = os.path.getsize(pred_path) / 1e6
        del pred

        t0 = time.perf_counter()
        g = olv2bench.open_ground_truth(gt_path)
        p = olv2bench.open_predictions(pred_path)
        t1 = time.perf_counter()
    pairs = list(pair_frames(g, p))
    config = EvalConfig(protocol=protocol)
    t2 = time.perf_counter()
    dists = []
    for lo in range(0, len(pairs), 64):
        dists += geometry.lane_distance_matrices(pairs[lo : lo + 64])
    t3 = time.perf_counter()
    evidence = [frame_evidence(a, b, config, (config.protocol,), lane_dist=d) for (a, b), d in zip(pairs, dists)]
    agg = aggregate(evidence, config)
    t4 = time.perf_counter()
    total = (t1 - t0) + (t4 - t2)
    fast_fps = len(pairs) / total

    ref_fps = None
    if reference_frames:
        sub = pairs[:reference_frames]
        r0 = time.perf_counter()
        reference_scores([a for a, _ in sub], [b for _, b in sub], config)
        ref_fps = len(sub) / (time.perf_counter() - r0)

    print(f"\n{name}: {spec['frames']} frames, ~{spec['lanes']} GT / {spec['pred_lanes']} predicted lanes a frame, "
          f"{spec['points']}-point {spec['dtype']} predictions, {fmt} ({size_mb:.1f} MB), protocol {protocol}")
    print(f"  fast engine : {fast_fps:9.1f} frames/s  ({total:.2f} s: loading {t1 - t0:.2f} s, "
          f"geometry {t3 - t2:.2f} s, matching+topology+aggregation {t4 - t3:.2f} s)")
    if ref_fps:
        print(f"  reference   : {ref_fps:9.3f} frames/s  (on {reference_frames} frames)")
        print(f"  ratio       : {fast_fps / ref_fps:9.0f}x")
    print(f"  OLS {agg.metrics['OLS']:.4f}; tied lane confidences: {agg.ties['lane_confidences_tied']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--val", action="store_true", help="add the validation-scale workload (slow to build)")
    ap.add_argument("--reference-frames", type=int, default=2, help="frames the slow reference scores (0: skip)")
    ap.add_argument("--protocol", default="v1.1", choices=("v1.0", "v1.1"))
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"Python {platform.python_version()}, numpy {np.__version__}, olv2bench {olv2bench.__version__}")
    for name, spec in WORKLOADS.items():
        run(name, spec, "pickle", args.reference_frames, args.protocol)
    if args.val:
        for name, spec in VAL.items():
            run(name, spec, "parquet", 0, args.protocol)
    return 0


if __name__ == "__main__":
    sys.exit(main())

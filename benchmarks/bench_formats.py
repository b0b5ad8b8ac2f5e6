"""File size, scoring time and peak memory of Parquet against the official pickle.

    python benchmarks/bench_formats.py [--frames 4800] [--keep DIR]
    python benchmarks/bench_formats.py --writer [--frames 1200]


Builds a validation-scale input with olv2bench.synthetic (4,800 frames, 200
predicted lanes and 50 predicted elements a frame, 11 float32 points a lane),
writes the predictions as an official submission pickle and as olv2bench
Parquet, then scores each with ``olv2bench score`` in a child process and
reports its wall time and maximum resident set size (as ``/usr/bin/time -v``
does). Goals: Parquet at most a third of the pickle's size; scoring it under
1.5 GB peak.

``--writer`` measures what ``PredictionWriter`` pays for never refusing a
stream: file size and write time when each column starts in the narrowest
type (the default), when every float column is float64 from the start, and
when the last frame of the stream needs float64 (so that everything written
before is rewritten once).
"""

from __future__ import annotations

import argparse
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time

from olv2bench.frames.dataset import ground_truth_from_dict
from olv2bench.io.parquet_io import write_ground_truth, write_predictions
from olv2bench.testing import synthetic


def score(pred: str, gt: str, protocol: str):
    """Wall seconds and peak RSS (MB) of one ``olv2bench score`` process."""
    cmd = [sys.executable, "-m", "olv2bench", "score", pred, gt, "--protocol", protocol, "--json"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status) if hasattr(os, "waitstatus_to_exitcode") else status >> 8
    if proc.returncode != 0:
        raise SystemExit(f"scoring failed: {proc.stderr.read().decode()}")
    return wall, usage.ru_maxrss / 1024.0


def build(folder: str, frames: int) -> None:
    """Write the workload's four files (run in a child, so its memory is gone before scoring)."""
    scene = synthetic.SceneSpec(frames=frames, segments=max(1, frames // 32), lanes=33, elements=8)
    gt = synthetic.make_ground_truth(scene, seed=1)
    pred = synthetic.make_predictions(gt, synthetic.PredSpec(lanes=200, elements=50, quality=0.6, seed=1))
    with open(os.path.join(folder, "gt.pkl"), "wb") as fh:
        pickle.dump(gt, fh, protocol=4)
    write_ground_truth(ground_truth_from_dict(gt), os.path.join(folder, "gt.parquet"))
    with open(os.path.join(folder, "preds.pkl"), "wb") as fh:
        pickle.dump(pred, fh, protocol=4)
    t = time.perf_counter()
    write_predictions(pred, os.path.join(folder, "preds.parquet"))
    print(f"Parquet written in {time.perf_counter() - t:.1f} s")


def writer_costs(frames: int) -> None:
    """Size and time of the three PredictionWriter strategies (see the module docstring)."""
    import numpy as np

    from olv2bench.io.parquet_io import PredictionWriter

    scene = synthetic.SceneSpec(frames=frames, segments=max(1, frames // 32), lanes=33, elements=8)
    gt = synthetic.make_ground_truth(scene, seed=1)
    pred = synthetic.make_predictions(gt, synthetic.PredSpec(lanes=200, elements=50, quality=0.6, seed=1))
    items = list(pred["results"].items())
    last = items[-1][1]["predictions"]["lane_centerline"][0]
    late = dict(last, points=last["points"].astype(np.float64) + 1e-9)  # needs float64
    folder = tempfile.mkdtemp(prefix="olv2bench-bench-")
    f64 = {k: "float64" for k in ("lane_points", "te_box", "lane_confidence", "te_confidence",
                                  "lclc_confidence", "lcte_confidence")}
    try:
        for label, precision, widen in (("narrowest (default)", None, False), ("float64 from the start", f64, False),
                                        ("narrowest, last frame needs float64", None, True)):
            path = os.path.join(folder, "w.parquet")
            t = time.perf_counter()
            with PredictionWriter(path, precision=precision) as w:
                for i, (token, entry) in enumerate(items):
                    p = entry["predictions"]
                    if widen and i == len(items) - 1:
                        p = dict(p, lane_centerline=[late] + p["lane_centerline"][1:])
                    w.add(token, p)
            wall = time.perf_counter() - t
            print(f"writer {label:38s}: {os.path.getsize(path) / 1e6:7.1f} MB, {wall:6.2f} s, "
                  f"{w.widenings} rewrite(s)")
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4800)
    ap.add_argument("--keep", default=None, help="write the files here and keep them")
    ap.add_argument("--build-only", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--writer", action="store_true", help="measure the PredictionWriter strategies instead")
    args = ap.parse_args(argv)
    if args.writer:
        writer_costs(args.frames)
        return 0
    if args.build_only:
        build(args.build_only, args.frames)
        return 0
    folder = args.keep or tempfile.mkdtemp(prefix="olv2bench-bench-")
    os.makedirs(folder, exist_ok=True)
    try:
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, os.path.abspath(__file__), "--frames", str(args.frames),
                              "--build-only", folder], check=True, capture_output=True, text=True)
        paths = {k: os.path.join(folder, k) for k in ("gt.pkl", "gt.parquet", "preds.pkl", "preds.parquet")}
        size_pkl = os.path.getsize(paths["preds.pkl"]) / 1e6
        size_pq = os.path.getsize(paths["preds.parquet"]) / 1e6
        print(f"workload: {args.frames} frames x 200 predicted lanes (11 float32 points) and 50 elements; "
              f"built in {time.perf_counter() - t0:.0f} s; {out.stdout.strip()}")
        print(f"predictions: pickle {size_pkl:8.1f} MB | Parquet {size_pq:7.1f} MB | ratio {size_pq / size_pkl:.3f}"
              f" (goal <= 0.333)")
        for pred_file, gt_file in (("preds.parquet", "gt.parquet"), ("preds.pkl", "gt.pkl")):
            for protocol in ("v1.1", "both"):
                wall, rss = score(paths[pred_file], paths[gt_file], protocol)
                print(f"score {pred_file:13s} vs {gt_file:10s} --protocol {protocol:4s}: {wall:6.2f} s, "
                      f"peak RSS {rss:7.0f} MB")
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

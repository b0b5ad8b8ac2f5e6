"""Time and peak memory of ``olv2bench report`` on a validation-scale submission.

    python benchmarks/bench_report.py [--frames 4800] [--worst 8] [--keep DIR]

Builds the workload of ``bench_formats.py`` (4,800 frames, 200 predicted lanes
and 50 elements a frame, Parquet), then runs, each in its own process:
``olv2bench score`` (the reference), ``olv2bench report PRED GT`` (scores,
ranks the frames and pictures the worst N) and ``olv2bench report A B GT``
(two submissions, 1,000 paired bootstrap resamples), with and without the
F-score (its slowest number). Goal: a report in under a minute.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def run(args):
    """Wall seconds and peak RSS (MB) of one olv2bench process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "olv2bench", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if status != 0:
        raise SystemExit(f"{' '.join(args[:1])} failed: {proc.stderr.read().decode()}")
    return wall, usage.ru_maxrss / 1024.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4800)
    ap.add_argument("--worst", type=int, default=8)
    ap.add_argument("--keep", default=None, help="write the files here and keep them")
    args = ap.parse_args(argv)
    folder = args.keep or tempfile.mkdtemp(prefix="olv2bench-report-")
    os.makedirs(folder, exist_ok=True)
    try:
        pred, gt = os.path.join(folder, "preds.parquet"), os.path.join(folder, "gt.parquet")
        if not (os.path.exists(pred) and os.path.exists(gt)):
            subprocess.run([sys.executable, os.path.join(HERE, "bench_formats.py"), "--frames", str(args.frames),
                            "--build-only", folder], check=True, capture_output=True)
        print(f"workload: {args.frames} frames x 200 predicted lanes and 50 elements (Parquet)")
        wall, rss = run(["score", pred, gt])
        print(f"score                 : {wall:6.2f} s, peak RSS {rss:6.0f} MB")
        for extra in ([], ["--no-f-score"]):
            wall, rss = run(["report", pred, gt, "--out", os.path.join(folder, "one"), "--worst", str(args.worst),
                             *extra])
            size = os.path.getsize(os.path.join(folder, "one", "index.html")) / 1e6
            print(f"report PRED GT {' '.join(extra) or '(F-score)':13s}: {wall:6.2f} s, peak RSS {rss:6.0f} MB, "
                  f"page {size:.1f} MB (goal < 60 s)")
        wall, rss = run(["report", pred, pred, gt, "--out", os.path.join(folder, "two"), "--worst", "2", "--no-f-score"])
        print(f"report A B GT (A = B, --no-f-score): {wall:6.2f} s, peak RSS {rss:6.0f} MB")
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

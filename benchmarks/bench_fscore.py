"""olv2bench's F-score against the official kit's "F-Score for 3D Lane", in-process times.

    bash benchmarks/setup_kit.sh          # once: the kit (openlanev2 2.1.0) in its pinned environment
    python benchmarks/bench_fscore.py [CASE] [--kit-python .kit/bin/python] [--repeat 3]

CASE is a folder with ``gt.pkl`` and ``pred.pkl`` (default: the shared
``public-perf-100``). The kit's ``f_score.f1.bench_one_submit`` runs in the
kit's interpreter (Python 3.8, numpy 1.23.5, SciPy 1.8.0, OR-Tools 9.3, the
closest to its pinned 9.2 that the package index still serves) on the dicts its
``evaluate`` would pass; olv2bench's runs here on the frames it reads. Both
time only the F-score (files already loaded), best of ``--repeat`` runs, and
the script prints both numbers, both times (wall and CPU) and their ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
#: The shared perf case, beside the repository (or beside a worktree folder of it).
DEFAULT_CASE = next(
    (c for c in (os.path.join(HERE, *[".."] * up, "shared", "conformance", "perf", "public-perf-100") for up in (2, 3))
     if os.path.isdir(c)),
    os.path.join(HERE, "..", "..", "shared", "conformance", "perf", "public-perf-100"),
)

# Runs in the kit's interpreter: its F-score on the dicts its evaluate() builds.
KIT_HARNESS = r"""
import json, pickle, sys, time, types
sys.modules.setdefault("cv2", types.ModuleType("cv2"))  # imported by the kit, unused by its F-score
from openlanev2.centerline.evaluation.f_score import LaneEval
with open(sys.argv[1], "rb") as f:
    gt = pickle.load(f)
with open(sys.argv[2], "rb") as f:
    results = pickle.load(f)["results"]
gts = {t: gt[t]["annotation"] for t in gt}
preds = {t: results[t]["predictions"] for t in gt}
best, cpu, value = None, None, None
for _ in range(int(sys.argv[3])):
    t0, c0 = time.perf_counter(), time.process_time()
    value = LaneEval().bench_one_submit(gts=gts, preds=preds)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    best = dt if best is None else min(best, dt)
    cpu = dc if cpu is None else min(cpu, dc)
print(json.dumps({"F_score": float(value), "seconds": best, "cpu_seconds": cpu}))
"""


def ours(case: str, repeat: int):
    import olv2bench
    from olv2bench.metrics.fscore import f_score, frames_fscore

    gt = olv2bench.open_ground_truth(os.path.join(case, "gt.pkl"))
    pred = olv2bench.open_predictions(os.path.join(case, "pred.pkl"))
    pairs = [(g, pred.frames[t]) for t, g in gt.frames.items()]
    best, cpu, counts = None, None, None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        counts = frames_fscore(pairs)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        best = dt if best is None else min(best, dt)
        cpu = dc if cpu is None else min(cpu, dc)
    if counts is None:
        raise SystemExit("olv2bench's F-score needs SciPy")
    return f_score(counts), best, cpu, counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case", nargs="?", default=DEFAULT_CASE)
    ap.add_argument("--kit-python", default=os.path.join(HERE, "..", ".kit", "bin", "python"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    case = os.path.abspath(args.case)
    out = subprocess.run(
        [args.kit_python, "-c", KIT_HARNESS, os.path.join(case, "gt.pkl"), os.path.join(case, "pred.pkl"), str(args.repeat)],
        capture_output=True, text=True,
    )
    if out.returncode != 0:
        raise SystemExit(f"the kit failed:\n{out.stderr[-2000:]}")
    kit = json.loads(out.stdout.strip().splitlines()[-1])
    value, seconds, cpu, counts = ours(case, args.repeat)
    print(f"case: {os.path.basename(case)}  (best of {args.repeat}; wall and CPU seconds)")
    print(f"kit F_score       {kit['F_score']!r:<22} {kit['seconds']:8.3f} s wall {kit['cpu_seconds']:8.3f} s CPU")
    print(f"olv2bench F_score {value!r:<22} {seconds:8.3f} s wall {cpu:8.3f} s CPU"
          f"   ({counts.tied_frames} frame(s) with tied optima)")
    print(f"difference {abs(value - kit['F_score']):.3g}; speed-up {kit['seconds'] / seconds:.1f}x wall, "
          f"{kit['cpu_seconds'] / cpu:.1f}x CPU (CPU time is the steadier figure on a busy machine)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

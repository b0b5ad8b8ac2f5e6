"""Cost of the close/far and intersection breakdowns against a plain score.

    python benchmarks/bench_breakdowns.py [FOLDER] [--repeat N]

FOLDER holds ``pred.pkl`` and ``gt.pkl`` (default: the shared
``public-perf-100``). Its GT has no ``is_intersection_or_connector`` flag,
so the flags are made here, the way the shared breakdown cases make theirs: a
lane is flagged when its heading turns by more than 20 degrees from its first
to its last segment, plus a seeded tenth of the others.

Prints the best of N runs (default 5, CPU time of the process) of ``evaluate_protocols(..., ("v1.0",
"v1.1"))``, plain and with ``breakdowns="close-far,intersection"``, and their
ratio, both for the engine alone (frames already loaded) and with loading;
then the wall time of the command itself (``olv2bench score PRED GT
--protocol both``, with and without ``--breakdown close-far,intersection``,
on a copy of the GT carrying the flags). The machine is shared, so read the
ratios rather than the absolute times.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np

import olv2bench
from olv2bench.frames.dataset import GroundTruth
from olv2bench.io.pickle_io import dump_ground_truth

DEFAULT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "conformance", "perf", "public-perf-100")


def with_flags(gt: GroundTruth, seed: int = 0) -> GroundTruth:
    """``gt`` with an intersection flag on every lane (turning lanes, plus a random tenth)."""
    rng = np.random.default_rng(seed)
    frames = {}
    for token, fr in gt.frames.items():
        flags = []
        for pts in fr.lane_points:
            p = pts.astype(np.float64)
            a, b = p[1, :2] - p[0, :2], p[-1, :2] - p[-2, :2]
            cos = float(a @ b) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-12)
            flags.append(bool(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) > 20.0))
        flags_arr = np.asarray(flags, dtype=bool)
        flags_arr |= rng.random(len(flags_arr)) < 0.1
        frames[token] = dataclasses.replace(fr, lane_intersection=flags_arr)
    return GroundTruth(frames=frames, source=gt.source)


def best(fn, repeat: int) -> float:
    """Best of ``repeat`` runs, in CPU seconds of this process (steadier than wall time on a shared machine)."""
    times = []
    for _ in range(repeat):
        t = time.process_time()
        fn()
        times.append(time.process_time() - t)
    return min(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", nargs="?", default=DEFAULT)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    pred_path = os.path.join(args.folder, "pred.pkl")
    gt_path = os.path.join(args.folder, "gt.pkl")
    protocols = ("v1.0", "v1.1")
    warnings.simplefilter("ignore", olv2bench.OLV2BenchWarning)

    t = time.process_time()
    gt = olv2bench.open_ground_truth(gt_path)
    pred = olv2bench.open_predictions(pred_path)
    load = time.process_time() - t
    flagged = with_flags(gt)
    n_pred = sum(f.num_lanes for f in pred.frames.values())
    print(f"{os.path.normpath(args.folder)}: {len(gt)} frames, "
          f"{sum(f.num_lanes for f in gt.frames.values())} GT / {n_pred} predicted lanes; best of {args.repeat}")

    plain = best(lambda: olv2bench.evaluate_protocols(gt, pred, protocols), args.repeat)
    parts = best(lambda: olv2bench.evaluate_protocols(flagged, pred, protocols,
                                                      breakdowns="close-far,intersection"), args.repeat)
    each = {}
    for name in ("close-far", "intersection"):
        each[name] = best(lambda n=name: olv2bench.evaluate_protocols(flagged, pred, protocols, breakdowns=n),
                          args.repeat)
    print(f"loading (unpickle + validate)            {load:7.3f} s")
    print(f"plain score, both protocols              {plain:7.3f} s")
    print(f"--breakdown close-far                    {each['close-far']:7.3f} s   ({each['close-far'] / plain:.2f}x)")
    print(f"--breakdown intersection                 {each['intersection']:7.3f} s   "
          f"({each['intersection'] / plain:.2f}x)")
    print(f"--breakdown close-far,intersection       {parts:7.3f} s")
    print(f"ratio, engine only                       {parts / plain:7.2f}x")
    print(f"ratio, with loading                      {(parts + load) / (plain + load):7.2f}x   (goal <= 3x)")
    # The command itself, on a copy of the GT with the flags (wall time, best of N).
    with tempfile.TemporaryDirectory() as tmp:
        flagged_path = os.path.join(tmp, "gt.pkl")
        dump_ground_truth(flagged, flagged_path)
        cmd = [sys.executable, "-m", "olv2bench", "score", pred_path, flagged_path, "--protocol", "both"]
        walls = {}
        for label, extra in (("plain", []), ("breakdowns", ["--breakdown", "close-far,intersection"])):
            times = []
            for _ in range(args.repeat):
                t = time.perf_counter()
                subprocess.run(cmd + extra, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                times.append(time.perf_counter() - t)
            walls[label] = min(times)
    print(f"olv2bench score --protocol both          {walls['plain']:7.3f} s wall")
    print(f"  ... --breakdown close-far,intersection {walls['breakdowns']:7.3f} s wall   "
          f"({walls['breakdowns'] / walls['plain']:.2f}x, goal <= 3x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

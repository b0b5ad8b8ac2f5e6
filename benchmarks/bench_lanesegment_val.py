"""The lane-segment task at validation scale: time and peak memory of ``olv2bench score`` on Parquet.

    python benchmarks/bench_lanesegment_val.py [--frames 4800] [--dir /work/scratch/ls-val] [--rebuild]

Builds (once; kept in ``--dir``, outside the repository) a synthetic
lane-segment workload with :mod:`olv2bench.testing.synthetic_lanesegment`:
4,800 frames of 30-56 GT lane segments, 3-5 areas and 2-8 traffic elements,
and 200 predicted segments, 50 predicted areas and 20 predicted elements a
frame, written as olv2bench Parquet (``gt.parquet``, ``preds.parquet``).
The frames are built in chunks in a child process, so that its memory is
gone before anything is timed. Then each of ``olv2bench score preds.parquet
gt.parquet --protocol P --json`` for P in v1.1, v1.0 and both runs as a child
process and its wall time, CPU time and peak resident set size
(``os.wait4``'s ``ru_maxrss``) are printed. Goal: under 20 s and 2 GB.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_DIR = os.path.join(HERE, "..", "..", "scratch", "ls-val")  # beside the repository, as the shared cases
GOAL_S, GOAL_GB = 20.0, 2.0


def build(folder: str, frames: int, chunk: int = 400) -> None:
    """Write ``gt.parquet`` and ``preds.parquet`` of ``frames`` frames (runs in a child process)."""
    from olv2bench.frames.dataset import GroundTruth, Predictions, ground_truth_from_dict, predictions_from_dict
    from olv2bench.io import write_ground_truth, write_predictions
    from olv2bench.testing import synthetic_lanesegment as syn

    gt_frames, pred_frames, metadata = {}, {}, {}
    for start in range(0, frames, chunk):
        n = min(chunk, frames - start)
        spec = syn.LsSceneSpec(frames=n, segments=max(1, n // 40), split="val")
        gt = syn.make_ls_ground_truth(spec, seed=start + 1)
        # Distinct tokens across chunks.
        gt = {(t[0], f"{start // chunk:02d}{t[1][2:]}", t[2]): v for t, v in gt.items()}
        pred = syn.make_ls_predictions(gt, syn.LsPredSpec(seed=start + 1))
        gt_frames.update(ground_truth_from_dict(gt).frames)
        p = predictions_from_dict(pred)
        pred_frames.update(p.frames)
        metadata = p.metadata
        print(f"built {start + n} / {frames} frames", file=sys.stderr, flush=True)
    write_ground_truth(GroundTruth(frames=gt_frames, task="lanesegment"), os.path.join(folder, "gt.parquet"))
    write_predictions(Predictions(frames=pred_frames, metadata=metadata, task="lanesegment"),
                      os.path.join(folder, "preds.parquet"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4800)
    ap.add_argument("--dir", default=DEFAULT_DIR)
    ap.add_argument("--rebuild", action="store_true")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args(argv)
    folder = os.path.abspath(args.dir)
    os.makedirs(folder, exist_ok=True)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.path.join(HERE, "..") + os.pathsep + env.get("PYTHONPATH", "")
    gt, pred = os.path.join(folder, "gt.parquet"), os.path.join(folder, "preds.parquet")
    stamp = os.path.join(folder, "frames.txt")
    built = os.path.exists(stamp) and open(stamp).read().strip() == str(args.frames)
    if args.rebuild or not built or not (os.path.exists(gt) and os.path.exists(pred)):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", f"import sys; sys.path.insert(0, {HERE!r}); "
                        f"import bench_lanesegment_val as b; b.build({folder!r}, {args.frames})"],
                       env=env, check=True)
        with open(stamp, "w") as fh:
            fh.write(str(args.frames))
        print(f"built in {time.perf_counter() - t0:.0f} s")
    mb = lambda p: os.path.getsize(p) / 1e6  # noqa: E731
    print(f"{folder}: gt.parquet {mb(gt):.1f} MB, preds.parquet {mb(pred):.1f} MB, {args.frames} frames")
    print(f"{'protocol':<9}{'wall s':>9}{'cpu s':>9}{'peak GB':>9}  OLUS")
    for proto in ("v1.1", "v1.0", "both"):
        cmd = [sys.executable, "-m", "olv2bench", "score", pred, gt, "--protocol", proto, "--json"]
        best = None
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            with tempfile.TemporaryFile() as errfile:
                proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=errfile, env=env)
                out = proc.stdout.read() if proc.stdout else b""
                _, status, usage = os.wait4(proc.pid, 0)
                wall = time.perf_counter() - t0
                errfile.seek(0)
                err = errfile.read().decode()
            if status != 0:
                raise SystemExit(f"{' '.join(cmd)} failed:\n{err[-2000:]}")
            cpu, rss = usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024 ** 2
            if best is None or wall < best[0]:
                best = (wall, cpu, rss, out)
        wall, cpu, rss, out = best
        payload = json.loads(out)
        olus = " ".join(f"{p} {payload[p]['OLUS']:.4f}" for p in ("v1.0", "v1.1")) if proto == "both" \
            else f"{payload['OLUS']:.4f}"
        ok = "ok" if wall < GOAL_S and rss < GOAL_GB else "OVER GOAL"
        print(f"{proto:<9}{wall:>9.2f}{cpu:>9.2f}{rss:>9.2f}  {olus}  {ok}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

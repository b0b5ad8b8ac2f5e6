"""The pickle reader (CPython's unpickler in a limited worker) against plain ``pickle.load``, side by side.

    python benchmarks/bench_pickle_reader.py [--dir /tmp/olv2bench-pickle-val] [--frames 4800] [--skip-val]
                                             [--skip-perf] [--repeat N] [--against /work/main]

Every measurement runs in a fresh process (its own session), timed from
start to end, its memory the peak of the sum of the resident sets of all the
processes of that session (the reader, its zygote and its worker), polled
every 20 ms from ``/proc``, its CPU time the sum over those processes of
their own user and system time as last polled (on a shared machine wall
times move with the load; compare the CPU ratios too). Printed, in one run:

* the perf-100 official pickles (``/work/shared/conformance/perf``, and the
  lane-segment one of ``/work/shared/conformance/lanesegment/perf``, v1.1):
  ``olv2bench score`` whole process, default flags and ``--no-f-score``;
* a validation-scale submission (4,800 frames x 200 lanes, 11 float32 points
  a lane, 50 elements; built once, deterministically, with
  :mod:`olv2bench.testing.synthetic`, under ``--dir``, never in the
  repository): ``pickle.load`` of it against ``open_predictions`` (time and
  peak memory of all processes), and ``score --no-f-score`` from it against
  the same frames from Parquet (both with the Parquet ground truth).

The goals (issue 19): reading <= 2x ``pickle.load``, memory <= 1.3x,
``score --no-f-score`` <= 1.6x Parquet; the last line prints the three
ratios side by side (``--repeat N``: best of N interleaved rounds).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from typing import Dict, List, Optional, Tuple

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PERF = "/work/shared/conformance/perf/public-perf-100"
LS_PERF = "/work/shared/conformance/lanesegment/perf/public-ls-perf-100"


def _session(sid: int, cpu: Dict[int, int]) -> int:
    """Resident bytes of every process of session ``sid``; each one's own CPU ticks (user + system, not its
    children's, so that a reaped child is not counted twice) kept, the largest seen, in ``cpu`` by pid."""
    total = 0
    page = os.sysconf("SC_PAGE_SIZE")
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid:  # field 6 of stat: the session
            total += int(fields[21]) * page  # field 24: rss pages
            ticks = int(fields[11]) + int(fields[12])  # fields 14, 15: utime, stime
            cpu[int(name)] = max(cpu.get(int(name), 0), ticks)
    return total


def measure(cmd: List[str], tree: str = HERE) -> Tuple[float, float, float]:
    """Wall seconds, peak MB (all processes of its session together) and CPU seconds (all processes of its
    session, each as last seen: up to one poll, 20 ms, short a process) of one command, run with the package of
    source tree ``tree``."""
    env = dict(os.environ, PYTHONPATH=tree + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    # (run from "/": "python -c" puts its working folder first on sys.path, and a checkout's would win over ``tree``)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, start_new_session=True,
                            cwd="/")
    peak = 0
    ticks: Dict[int, int] = {}
    while proc.poll() is None:
        peak = max(peak, _session(proc.pid, ticks))
        time.sleep(0.02)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{cmd} failed: {proc.stderr.read().decode()[-2000:]}")
    return wall, peak / 1e6, sum(ticks.values()) / os.sysconf("SC_CLK_TCK")


def py(code: str) -> List[str]:
    return [sys.executable, "-c", code]


def score(*args: str) -> List[str]:
    return [sys.executable, "-m", "olv2bench", "score", *args, "--json"]


def cpu(tree: str, cmd: List[str]) -> Tuple[float, float]:
    """Wall and CPU seconds (the process and every child it reaped: the zygote and its workers) of ``cmd`` run
    with the package of source tree ``tree``."""
    env = dict(os.environ, PYTHONPATH=tree)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd="/")
    _, status, usage = os.wait4(proc.pid, 0)
    if status:
        raise SystemExit(f"{cmd} failed with the tree {tree}")
    return time.perf_counter() - t0, usage.ru_utime + usage.ru_stime


def against(other: str, repeat: int = 2) -> None:
    """perf-100 cases, this tree and ``other`` interleaved: best wall and CPU of ``repeat`` runs each."""
    cases = {"perf-100 default": (PERF, ()), "perf-100 --no-f-score": (PERF, ("--no-f-score",)),
             "lane-segment perf-100 v1.1": (LS_PERF, ("--protocol", "v1.1"))}
    for name, (folder, extra) in cases.items():
        cmd = score(os.path.join(folder, "pred.pkl"), os.path.join(folder, "gt.pkl"), *extra)
        runs = {tree: [cpu(tree, cmd) for _ in range(repeat)] for tree in (other, HERE)}
        (ow, oc), (tw, tc) = [(min(r[0] for r in runs[t]), min(r[1] for r in runs[t])) for t in (other, HERE)]
        print(f"{name:30s} CPU {oc:5.2f} s -> {tc:5.2f} s ({tc / oc:4.2f}x)   wall {ow:5.2f} s -> {tw:5.2f} s")


def build(folder: str, frames: int) -> None:
    """The validation-scale files (in a child, so that its memory is gone before measuring)."""
    code = f"""
import pickle, os
from olv2bench.frames.dataset import ground_truth_from_dict
from olv2bench.io.parquet_io import write_ground_truth, write_predictions
from olv2bench.testing import synthetic
scene = synthetic.SceneSpec(frames={frames}, segments=max(1, {frames} // 32), lanes=33, elements=8)
gt = synthetic.make_ground_truth(scene, seed=1)
pred = synthetic.make_predictions(gt, synthetic.PredSpec(lanes=200, elements=50, quality=0.6, seed=1))
write_ground_truth(ground_truth_from_dict(gt), os.path.join({folder!r}, "gt.parquet"))
with open(os.path.join({folder!r}, "preds.pkl"), "wb") as fh:
    pickle.dump(pred, fh, protocol=4)
write_predictions(pred, os.path.join({folder!r}, "preds.parquet"))
"""
    os.makedirs(folder, exist_ok=True)
    subprocess.run(py(code), check=True, env=dict(os.environ, PYTHONPATH=HERE), stderr=subprocess.DEVNULL)


def row(label: str, got: Tuple[float, float, float], ref: Optional[Tuple[float, float, float]] = None) -> None:
    text = f"{label:48s} {got[0]:7.2f} s {got[2]:7.2f} s CPU {got[1]:8.0f} MB"
    if ref is not None:
        text += f"   x{got[0] / ref[0]:5.2f} time  x{got[2] / ref[2]:5.2f} CPU  x{got[1] / ref[1]:5.2f} memory"
    print(text, flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default="/tmp/olv2bench-pickle-val")
    ap.add_argument("--frames", type=int, default=4800)
    ap.add_argument("--skip-val", action="store_true")
    ap.add_argument("--skip-perf", action="store_true", help="only the validation-scale figures")
    ap.add_argument("--repeat", type=int, default=1, help="validation-scale rounds (interleaved; best of them)")
    ap.add_argument("--against", metavar="TREE", help="also time the perf-100 cases against another source tree "
                    "(e.g. /work/main), interleaved, CPU of all processes, and its open_predictions at validation "
                    "scale")
    args = ap.parse_args(argv)
    print(f"load average at start: {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores)")
    if args.against and not args.skip_perf:
        against(args.against)
    if os.path.isdir(PERF) and not args.skip_perf:
        pred, gt = os.path.join(PERF, "pred.pkl"), os.path.join(PERF, "gt.pkl")
        row("perf-100 score, default flags", measure(score(pred, gt)))
        row("perf-100 score --no-f-score", measure(score(pred, gt, "--no-f-score")))
    if os.path.isdir(LS_PERF) and not args.skip_perf:
        pred, gt = os.path.join(LS_PERF, "pred.pkl"), os.path.join(LS_PERF, "gt.pkl")
        row("lane-segment perf-100 score --protocol v1.1", measure(score(pred, gt, "--protocol", "v1.1")))
    if args.skip_val:
        return 0
    pkl = os.path.join(args.dir, "preds.pkl")
    if not os.path.exists(pkl):
        t = time.perf_counter()
        build(args.dir, args.frames)
        print(f"built the validation-scale files in {time.perf_counter() - t:.0f} s")
    print(f"validation-scale submission: {os.path.getsize(pkl) / 1e6:.0f} MB")
    gt = os.path.join(args.dir, "gt.parquet")
    cmds = {"ref": py(f"import pickle, numpy\nwith open({pkl!r}, 'rb') as fh: pickle.load(fh)"),
            "read": py(f"import olv2bench\nolv2bench.open_predictions({pkl!r})"),
            "parquet": score(os.path.join(args.dir, "preds.parquet"), gt, "--no-f-score"),
            "pickle": score(pkl, gt, "--no-f-score")}
    trees = {k: HERE for k in cmds}
    if args.against:
        cmds["other"], trees["other"] = cmds["read"], args.against
    runs: Dict[str, List[Tuple[float, float, float]]] = {k: [] for k in cmds}
    for _ in range(args.repeat):  # interleaved: each round measures all of them under the same load
        for k, cmd in cmds.items():
            runs[k].append(measure(cmd, trees[k]))
    # best wall and CPU of the rounds, the largest memory
    best = {k: (min(r[0] for r in v), max(r[1] for r in v), min(r[2] for r in v)) for k, v in runs.items()}
    ref, read, parquet, scored = best["ref"], best["read"], best["parquet"], best["pickle"]
    if args.repeat > 1:
        print(f"best of {args.repeat} interleaved rounds (wall, CPU), largest memory")
    row("pickle.load", ref)
    if args.against:
        row(f"open_predictions with {args.against}"[:48], best["other"], ref)
    row("open_predictions (decode, validate, hand back)", read, ref)
    row("score --no-f-score, Parquet predictions", parquet)
    row("score --no-f-score, pickle predictions", scored, parquet)
    print(f"goals (issue 19): read x{read[0] / ref[0]:.2f} pickle.load wall (<= 2), x{read[2] / ref[2]:.2f} CPU; "
          f"memory x{read[1] / ref[1]:.2f} (<= 1.3); score from the pickle x{scored[0] / parquet[0]:.2f} "
          f"Parquet wall (<= 1.6), x{scored[2] / parquet[2]:.2f} CPU")
    print(f"load average at end: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

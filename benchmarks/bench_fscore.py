"""olv2bench's F-score: its cost in whole processes, and against the official kit's "F-Score for 3D Lane".

    python benchmarks/bench_fscore.py --cost [--frames 4800] [--keep DIR] [--repeat 3] [--perf CASE] [--in-process]
    bash benchmarks/setup_kit.sh          # once: the kit (openlanev2 2.1.0) in its pinned environment
    python benchmarks/bench_fscore.py [CASE] [--kit-python .kit/bin/python] [--repeat 3]

``--cost`` (no kit needed) times, interleaved in one run, whole ``olv2bench
score --json`` processes with the default flags (F-score on) and with
``--no-f-score``: on a validation-scale Parquet pair (built, or reused with
``--keep``, as ``benchmarks/bench_protocols.py`` builds it: 4,800 frames x 200
predicted lanes) and on the shared perf-100 pickles (``--perf``). It prints
the median and best wall and CPU time (user + system of the process and its
children, from ``wait4``) of each, their ratios (goal at validation scale:
default <= 1.3x ``--no-f-score``), the frames with tied optima, and the
machine's load average before and after; every run's numbers must be equal
(the F-score across default runs, the other metrics across all). The
protocol is ``--protocol`` (default v1.1). ``--in-process`` also times the
default flags with the F-score computed in the scoring process itself (no
worker beside it: ``olv2bench.parallel.FSCORE_ASIDE_PAIRS = None``), the
CPU the F-score costs without concurrency. Run it with an interpreter that
has numba (``olv2bench[fast]``) for the compiled kernel. ``--baseline DIR``
also times DIR's olv2bench (both ways), interleaved, for a before/after in
the same run.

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


def _run(cmd, env=None):
    """Wall and CPU seconds (user + system) of one child process, and its standard output."""
    import tempfile

    with tempfile.TemporaryFile() as out:
        t0 = time.perf_counter()
        # From a neutral folder: ``python -m`` puts the working folder first on sys.path, ahead of PYTHONPATH,
        # so run from a checkout every tree would import that checkout's olv2bench.
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.PIPE, env=env, cwd=tempfile.gettempdir())
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        err = proc.stderr.read().decode() if proc.stderr else ""
        if status != 0:
            raise SystemExit(f"{' '.join(cmd)} failed: {err[-2000:]}")
        out.seek(0)
        return wall, usage.ru_utime + usage.ru_stime, out.read().decode()


#: The CLI with the F-score in the scoring process (no forked worker beside it), for ``--in-process``.
IN_PROCESS = ("import sys; import olv2bench.parallel as p; p.FSCORE_ASIDE_PAIRS = None; "
              "from olv2bench.cli.main import main; sys.exit(main(sys.argv[1:]))")


def _median(values):
    v = sorted(values)
    return v[len(v) // 2] if len(v) % 2 else (v[len(v) // 2 - 1] + v[len(v) // 2]) / 2


def cost(args) -> int:
    """Default flags against --no-f-score, whole processes, validation scale and perf-100."""
    sys.path.insert(0, HERE)
    from bench_protocols import prepared

    folder = os.path.abspath(args.keep or __import__("tempfile").mkdtemp(prefix="olv2bench-fscore-"))
    pred, gt = prepared(folder, args.frames)
    cases = {"val": (pred, gt)}
    perf = os.path.abspath(args.perf)
    if args.perf == "none":
        pass
    elif os.path.isdir(perf):
        cases["perf-100"] = (os.path.join(perf, "pred.pkl"), os.path.join(perf, "gt.pkl"))
    else:
        print(f"no perf case at {perf}: validation scale only")
    score = [sys.executable, "-m", "olv2bench", "score"]
    variants = {"default": score, "--no-f-score": score}
    if args.in_process:
        variants["in-process"] = [sys.executable, "-c", IN_PROCESS, "score"]
    # This checkout's olv2bench, and another checkout's, each by PYTHONPATH (the children run from a neutral folder).
    trees = {"": dict(os.environ, PYTHONPATH=os.path.abspath(os.path.join(HERE, "..")))}
    if args.baseline:  # another checkout's olv2bench, interleaved
        trees["baseline "] = dict(os.environ, PYTHONPATH=os.path.abspath(args.baseline))
    times = {}
    tied = {}
    numbers = {}
    load0 = os.getloadavg()
    for i in range(args.repeat):
        for name, (p, g) in cases.items():
            for tree, env in trees.items():
                for flags, prog in variants.items():
                    if tree and flags == "in-process":
                        continue
                    cmd = prog + [p, g, "--json", "--protocol", args.protocol] + (
                        [flags] if flags == "--no-f-score" else [])
                    wall, cpu, out = _run(cmd, env)
                    payload = json.loads(out)
                    if flags != "--no-f-score" and not tree:
                        tied[name] = payload["fscore_counts"]["tied_frames"]
                    got = {k: payload[k] for k in ("DET_l", "DET_t", "TOP_ll", "TOP_lt", "OLS")}
                    if flags != "--no-f-score":
                        got["F_score"] = payload["F_score"]
                    for k, v in got.items():
                        if numbers.setdefault((name, k), v) != v:
                            raise SystemExit(f"{name}: {k} {v!r} ({tree + flags}) differs from {numbers[name, k]!r}")
                    times.setdefault((name, tree + flags), []).append((wall, cpu))
                    print(f"  run {i + 1}: {name:<8} {tree + flags:<17} wall {wall:7.2f} s  cpu {cpu:7.2f} s",
                          flush=True)
    best = {key: (min(w for w, _ in v), min(c for _, c in v)) for key, v in times.items()}
    med = {key: (_median([w for w, _ in v]), _median([c for _, c in v])) for key, v in times.items()}
    load1 = os.getloadavg()
    print(f"load average (1, 5, 15 min) before {load0[0]:.1f} {load0[1]:.1f} {load0[2]:.1f}, "
          f"after {load1[0]:.1f} {load1[1]:.1f} {load1[2]:.1f}; {os.cpu_count()} CPUs")
    for name in cases:
        for label, table in (("median", med), ("best", best)):
            (dw, dc), (nw, nc) = table[name, "default"], table[name, "--no-f-score"]
            print(f"{name:<8} {label} of {args.repeat}: default {dw:.2f} s (cpu {dc:.2f}) | --no-f-score {nw:.2f} s "
                  f"(cpu {nc:.2f}) | default / --no-f-score: wall {dw / nw:.2f}x, cpu {dc / nc:.2f}x "
                  f"| {tied[name]} frame(s) with tied optima")
            if (name, "in-process") in table:
                iw, ic = table[name, "in-process"]
                print(f"{'':<8} {label}: F-score in the scoring process: {iw:.2f} s (cpu {ic:.2f}) | / --no-f-score: "
                      f"wall {iw / nw:.2f}x, cpu {ic / nc:.2f}x")
            if (name, "baseline default") in table:
                (bw, bc), (bnw, bnc) = table[name, "baseline default"], table[name, "baseline --no-f-score"]
                print(f"{'':<8} {label}: baseline: default {bw:.2f} s (cpu {bc:.2f}) | --no-f-score {bnw:.2f} s "
                      f"(cpu {bnc:.2f}) | default / --no-f-score: wall {bw / bnw:.2f}x, cpu {bc / bnc:.2f}x; the "
                      f"F-score itself (default less --no-f-score) costs {(dw - nw) / (bw - bnw):.2f} (wall), "
                      f"{(dc - nc) / (bc - bnc):.2f} (cpu) of the baseline's")
        for other in ("default", "in-process", "baseline default"):
            base = ("baseline " if "baseline" in other else "") + "--no-f-score"
            runs = [(a[0] / b[0], a[1] / b[1]) for a, b in zip(times.get((name, other), []),
                                                                times.get((name, base), []))]
            if runs:
                print(f"{'':<8} {other} / --no-f-score run by run (interleaved): wall "
                      f"{' '.join(f'{w:.2f}x' for w, _ in runs)} (median {_median([w for w, _ in runs]):.2f}x), cpu "
                      f"{' '.join(f'{c:.2f}x' for _, c in runs)} (median {_median([c for _, c in runs]):.2f}x)")
        print(f"{name:<8} numbers equal in every run: "
              f"{', '.join(f'{k}={v!r}' for (n, k), v in numbers.items() if n == name)}")
    if not args.keep:
        for path in (pred, gt):
            os.remove(path)
        os.rmdir(folder)
    return 0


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
    ap.add_argument("--cost", action="store_true",
                    help="whole processes, default flags against --no-f-score (validation scale and perf-100)")
    ap.add_argument("--frames", type=int, default=4800, help="with --cost: frames of the validation-scale files")
    ap.add_argument("--keep", default=None, help="with --cost: build the files here (or reuse them) and keep them")
    ap.add_argument("--baseline", default=None,
                    help="with --cost: a checkout whose olv2bench to time too, e.g. /work/main")
    ap.add_argument("--perf", default=os.path.join(os.path.dirname(DEFAULT_CASE), "public-perf-100"),
                    help="with --cost: the perf-100 folder (gt.pkl, pred.pkl); 'none' for none")
    ap.add_argument("--protocol", default="v1.1", help="with --cost: the protocol scored")
    ap.add_argument("--in-process", action="store_true",
                    help="with --cost: also the default flags with the F-score in the scoring process (no worker)")
    args = ap.parse_args(argv)
    if args.cost:
        return cost(args)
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

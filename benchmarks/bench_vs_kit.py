"""olv2bench against the official OpenLane-V2 kit, whole processes, side by side.

    bash benchmarks/setup_kit.sh               # once: the kit in its pinned environment
    python benchmarks/bench_vs_kit.py [CASE ...] [--kit-python .kit/bin/python] [--repeat 3] [--with-f-score]

CASE is a folder with ``gt.pkl`` and ``pred.pkl`` (default: the shared
``public-perf-100``; from a checkout without it, ``python benchmarks/make_perf_case.py DIR``
writes a case of its shape, deterministically). Each run starts a fresh process: the kit's (Python 3.8,
numpy 1.23.5, the kit's own ``evaluate`` with its F-score replaced by a no-op,
as the task times it) and ``olv2bench score ... --json --no-f-score`` (like for
like: ``bench_fscore.py`` compares the two F-scores). It prints both
wall times, their ratio and the largest difference between the five numbers,
and the CPU time of all the processes of each run (olv2bench's pickle decoder
included: this process adopts its orphans, Linux), medians of ``--repeat``.
``--with-f-score`` also times, interleaved in the same run, the kit's ``evaluate``
with its real F-score (OR-Tools installed in the kit's environment) against
``olv2bench score ... --json`` with the default flags (F-score on), and prints
that ratio and the difference of the F-scores beside the first.
The kit is a benchmark-only dependency, installed from PyPI into its own
virtual environment; nothing of it is imported by olv2bench.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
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
METRICS = ("DET_l", "DET_t", "TOP_ll", "TOP_lt", "OLS")

# Runs in the kit's interpreter. The F-score needs modules (cv2, ortools) that
# the OpenLane-V2 Score does not use; they are stubbed and the F-score skipped.
KIT_HARNESS = r"""
import json, sys, types
for name in ("cv2",):
    sys.modules.setdefault(name, types.ModuleType(name))
try:
    import ortools.graph.pywrapgraph  # noqa: F401
except Exception:
    for name in ("ortools", "ortools.graph", "ortools.graph.pywrapgraph"):
        sys.modules[name] = types.ModuleType(name)
    sys.modules["ortools"].graph = sys.modules["ortools.graph"]
    sys.modules["ortools.graph"].pywrapgraph = sys.modules["ortools.graph.pywrapgraph"]
import importlib
ev = importlib.import_module("openlanev2.centerline.evaluation.evaluate")
if sys.argv[3] == "no-f-score":
    ev.f1.bench_one_submit = lambda **kw: float("nan")
out = ev.evaluate(sys.argv[2], sys.argv[1], verbose=False)
m = out["OpenLane-V2 Score"]
print(json.dumps({"DET_l": float(m["DET_l"]), "DET_t": float(m["DET_t"]), "TOP_ll": float(m["TOP_ll"]),
                  "TOP_lt": float(m["TOP_lt"]), "OLS": float(m["score"]),
                  "F_score": float(out["F-Score for 3D Lane"]["score"])}))
"""


def adopt_orphans() -> bool:
    """Make this process the reaper of its descendants' orphans (Linux ``PR_SET_CHILD_SUBREAPER``), so that the
    CPU time of a whole run is counted: ``olv2bench score`` ends without waiting for its pickle decoder's zygote
    (which ends on its own a moment later), whose CPU time, and its workers', would otherwise be nobody's."""
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def children_cpu() -> float:
    """User + system seconds of every descendant waited for, after waiting for the orphans adopted."""
    import resource

    while True:
        try:
            os.waitpid(-1, 0)
        except ChildProcessError:
            break
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed(cmd, env=None):
    """``(wall seconds, CPU seconds of all its processes, its JSON output)`` of one whole process."""
    cpu0 = children_cpu()
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    cpu = children_cpu() - cpu0
    if out.returncode != 0:
        raise SystemExit(f"{cmd[0]} failed:\n{out.stderr[-2000:]}")
    return wall, cpu, json.loads(out.stdout)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", default=[DEFAULT_CASE])
    ap.add_argument("--kit-python", default=os.path.join(HERE, "..", ".kit", "bin", "python"))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--with-f-score", action="store_true",
                    help="also time the kit's evaluate with its real F-score against olv2bench's default flags")
    args = ap.parse_args(argv)
    if not os.path.exists(args.kit_python):
        print(f"no kit interpreter at {args.kit_python}; run: bash benchmarks/setup_kit.sh", file=sys.stderr)
        return 2
    adopted = adopt_orphans()
    for case in args.cases:
        if not os.path.isdir(case):
            print(f"no case at {case}; write one of the headline case's shape with: "
                  "python benchmarks/make_perf_case.py out/perf-100", file=sys.stderr)
            return 2
        pred, gt = os.path.join(case, "pred.pkl"), os.path.join(case, "gt.pkl")
        modes = [("no-f-score", ["--no-f-score"])] + ([("f-score", [])] if args.with_f_score else [])
        times = {mode: ([], []) for mode, _ in modes}
        cpus = {mode: ([], []) for mode, _ in modes}
        last = {}
        for _ in range(args.repeat):
            # Alternate, so that both meet the same machine load.
            for mode, flags in modes:
                w, c, kit = timed([args.kit_python, "-c", KIT_HARNESS, pred, gt, mode])
                times[mode][0].append(w)
                cpus[mode][0].append(c)
                w, c, ours = timed([sys.executable, "-m", "olv2bench", "score", pred, gt, "--protocol", "v1.1",
                                    "--json", *flags])
                times[mode][1].append(w)
                cpus[mode][1].append(c)
                last[mode] = kit, ours
        name = os.path.basename(os.path.normpath(case))
        for mode, _ in modes:
            kit, ours = last[mode]
            off = max(abs(kit[k] - ours[k]) for k in METRICS)
            k_med, o_med = statistics.median(times[mode][0]), statistics.median(times[mode][1])
            k_cpu, o_cpu = statistics.median(cpus[mode][0]), statistics.median(cpus[mode][1])
            cpu_line = (f"  CPU, all processes{'' if adopted else ' (olv2bench: without its decoder)'}: kit {k_cpu:.2f} s, "
                        f"olv2bench {o_cpu:.2f} s, ratio {k_cpu / o_cpu:.1f}x; load {os.getloadavg()[0]:.1f}")
            if mode == "no-f-score":
                print(f"{name}: official kit {k_med:.2f} s, olv2bench --no-f-score {o_med:.2f} s "
                      f"(medians of {args.repeat} whole processes), ratio {k_med / o_med:.1f}x; "
                      f"largest difference of the five numbers {off:.1e}")
            else:
                f_off = abs(kit["F_score"] - ours["F_score"])
                print(f"{name}: official kit with its F-score {k_med:.2f} s, olv2bench default flags {o_med:.2f} s "
                      f"(medians of {args.repeat} whole processes), ratio {k_med / o_med:.1f}x; "
                      f"largest difference of the five numbers {off:.1e}, of the F-scores {f_off:.1e}")
            print(cpu_line)
    return 0


if __name__ == "__main__":
    sys.exit(main())

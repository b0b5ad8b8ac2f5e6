"""olv2bench on the lane-segment timing case, whole processes, against the official kit's figures.

    python benchmarks/bench_lanesegment.py [CASE] [--repeat 3] [--kit-python .kit/bin/python]
    python benchmarks/bench_lanesegment.py [CASE] --phases [--repeat 3]
    python benchmarks/bench_lanesegment.py [CASE] --format parquet [--repeat 3]

CASE is a folder with ``gt.pkl``, ``pred.pkl`` and ``expected.json`` (default:
the shared ``lanesegment/perf/public-ls-perf-100``). Each run starts a fresh
``olv2bench score PRED GT --protocol P --json`` process, for P in v1.1, v1.0
and both. It prints the best wall time and the CPU time of the run's processes (user +
system, olv2bench's pickle decoder included: on a shared machine the wall
time also counts waiting for a core),
the ratio to the kit's whole-process time on the same files (15.7 s under
v1.1, 21.0 s under the v1.0 fork, measured on an idle 2-core machine: see
the case's README; for "both" their sum, as the kit needs one process a
protocol), and the largest difference from the kit's six numbers.

With ``--kit-python`` (the kit's interpreter from ``bash
benchmarks/setup_kit.sh``) the official kit's v1.1 evaluation is also run
as a whole process before each olv2bench run, so that both meet the same
machine load, and the v1.1 ratio is printed against that measurement too
(the v1.0 fork is not on PyPI: its figure stays the README's).

``--format parquet`` converts both pickles to olv2bench's Parquet format
first (not timed) and times the same commands on those files, against the
same kit figures (the kit reads only its pickles).

``--phases`` prints instead where one process's CPU time goes: imports,
reading each pickle (restricted unpickler and decoded-tree check), building
the frames, scoring under each protocol; each repeat is a fresh process (the
first load of a file in a process pays its page faults), the best of each
phase is shown.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_CASE = os.path.join(HERE, "..", "..", "shared", "conformance", "lanesegment", "perf", "public-ls-perf-100")
METRICS = ("DET_l", "DET_a", "DET_t", "TOP_ll", "TOP_lt", "OLUS")
#: Whole-process seconds of the official kit on public-ls-perf-100 (the case's README).
KIT_WHOLE_PROCESS_S = {"v1.1": 15.7, "v1.0": 21.0}


sys.path.insert(0, HERE)
from bench_vs_kit import adopt_orphans, timed  # noqa: E402, I001  (wall and CPU of all of a run's processes)


#: Runs in the kit's interpreter: its lane-segment evaluate() on the two files (cv2 and OR-Tools,
#: which the lane-segment evaluation never calls, stubbed when absent).
KIT_HARNESS = r"""
import json, sys, types
sys.modules.setdefault("cv2", types.ModuleType("cv2"))
try:
    import ortools.graph.pywrapgraph  # noqa: F401
except Exception:
    for name in ("ortools", "ortools.graph", "ortools.graph.pywrapgraph"):
        sys.modules[name] = types.ModuleType(name)
from openlanev2.lanesegment.evaluation import evaluate
m = evaluate(sys.argv[2], sys.argv[1], verbose=False)["OpenLane-V2 UniScore"]
print(json.dumps({k: float(v) for k, v in m.items()}))
"""


#: One fresh process's phases (CPU seconds), printed as JSON.
PHASES = r"""
import json, sys, time, warnings
warnings.simplefilter("ignore")
t0 = time.process_time()
from olv2bench.evaluator import evaluate_protocols
from olv2bench.frames.dataset import ground_truth_from_dict, predictions_from_dict
from olv2bench.io.pickle_io import restricted_load
out = {"imports": time.process_time() - t0}
def step(name, fn, *args):
    t = time.process_time(); value = fn(*args); out[name] = time.process_time() - t; return value
g = step("read gt.pkl", restricted_load, sys.argv[2])
p = step("read pred.pkl", restricted_load, sys.argv[1])
g = step("gt frames", ground_truth_from_dict, g)
p = step("pred frames", predictions_from_dict, p)
for proto in ("v1.1", "v1.0"):
    step("score " + proto, evaluate_protocols, g, p, (proto,))
print(json.dumps(out))
"""


def phases(pred: str, gt: str, env, repeat: int) -> None:
    best = {}
    for _ in range(repeat):
        out = subprocess.run([sys.executable, "-c", PHASES, pred, gt], capture_output=True, text=True, env=env)
        if out.returncode != 0:
            raise SystemExit(out.stderr[-2000:])
        for k, v in json.loads(out.stdout).items():
            best[k] = min(best.get(k, v), v)
    print(f"CPU seconds of one process (best of {repeat}): " + ", ".join(f"{k} {v:.3f}" for k, v in best.items()))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("case", nargs="?", default=DEFAULT_CASE)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--kit-python", default=None, help="the kit's interpreter: measure the kit (v1.1) live")
    parser.add_argument("--phases", action="store_true", help="where one process's CPU time goes")
    parser.add_argument("--format", choices=("pickle", "parquet"), default="pickle",
                        help="score the case's pickles, or the same frames converted to Parquet")
    args = parser.parse_args(argv)
    adopt_orphans()  # the CPU column counts olv2bench's pickle decoder too
    case = os.path.abspath(args.case)
    with open(os.path.join(case, "expected.json")) as fh:
        expected = json.load(fh)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.path.join(HERE, "..") + os.pathsep + env.get("PYTHONPATH", "")
    pred, gt = os.path.join(case, "pred.pkl"), os.path.join(case, "gt.pkl")
    print(f"case: {case}")
    if args.phases:
        phases(pred, gt, env, args.repeat)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        if args.format == "parquet":
            converted = []
            for src, name in ((pred, "pred.parquet"), (gt, "gt.parquet")):
                dst = os.path.join(tmp, name)
                subprocess.run([sys.executable, "-m", "olv2bench", "convert", src, dst], check=True,
                               capture_output=True, env=env)
                converted.append(dst)
            pred, gt = converted
            print("format: Parquet (converted from the case's pickles; the kit's figures are on the pickles)")
        return _compare(pred, gt, expected, env, args)


def _compare(pred: str, gt: str, expected: dict, env, args) -> int:
    print(f"{'protocol':<9}{'wall s':>9}{'cpu s':>9}{'kit s':>8}{'x wall':>8}{'x cpu':>8}{'max |diff|':>12}")
    live = []
    for proto in ("v1.1", "v1.0", "both"):
        cmd = [sys.executable, "-m", "olv2bench", "score", pred, gt, "--protocol", proto, "--json"]
        runs = []
        for _ in range(args.repeat):
            if args.kit_python and proto == "v1.1":
                live.append(timed([args.kit_python, "-c", KIT_HARNESS, pred, gt], dict(os.environ)))
            runs.append(timed(cmd, env))
        wall = min(r[0] for r in runs)
        cpu = min(r[1] for r in runs)
        payload = runs[0][2]
        if proto == "v1.1":
            runs_v11 = runs
        results = payload if proto == "both" else {proto: payload}
        diff = max(abs(results[p][k] - expected[p][k]) for p in results for k in METRICS if k in expected[p])
        kit = sum(KIT_WHOLE_PROCESS_S[p] for p in results)
        print(f"{proto:<9}{wall:>9.2f}{cpu:>9.2f}{kit:>8.1f}{kit / wall:>8.1f}{kit / cpu:>8.1f}{diff:>12.2e}")
    if live:
        kit_wall = min(r[0] for r in live)
        ours = min(r[0] for r in runs_v11)
        off = max(abs(live[0][2]["score" if k == "OLUS" else k] - expected["v1.1"][k]) for k in METRICS)
        print(f"kit v1.1 measured now: {kit_wall:.2f} s wall (best of {len(live)}), olv2bench {ours:.2f} s: "
              f"{kit_wall / ours:.1f}x; kit against expected.json {off:.1e}")
    seconds = expected.get("devkit_seconds", {})
    if seconds:
        print("kit in-process (evaluate() on loaded dicts): "
              + ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

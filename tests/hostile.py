"""Helpers for the hostile-input tests: hand-made pickle opcodes and a confined runner.

:func:`run_confined` scores many inputs in ONE subprocess, under
``RLIMIT_AS`` (2 GiB) and a per-input time limit, calling the CLI's
``main`` in-process for each, and returns what each run did: exit code,
stderr lines, seconds and how much the peak resident memory grew.
A signal that kills the subprocess fails the test and names the input.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from typing import Dict, List, Optional, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ADDRESS_SPACE = 2 << 30
SECONDS = 60

# --- pickle opcodes ---------------------------------------------------------


def glob(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


def ustr(s: str) -> bytes:
    b = s.encode("utf-8")
    return b"X" + struct.pack("<I", len(b)) + b


def raw(b: bytes) -> bytes:
    return b"B" + struct.pack("<I", len(b)) + b


def integer(n: int) -> bytes:
    return b"J" + struct.pack("<i", n)


def tup(*items: bytes) -> bytes:
    return b"(" + b"".join(items) + b"t"


def call(func: bytes, *args: bytes) -> bytes:
    return func + tup(*args) + b"R"


PROTO3 = b"\x80\x03"
NONE, TRUE, FALSE = b"N", b"\x88", b"\x89"


def dtype(code: str, state: bytes = b"") -> bytes:
    """``numpy.dtype(code, False, True)`` and, if given, its BUILD state."""
    out = call(glob("numpy", "dtype"), ustr(code), FALSE, TRUE)
    return out + (state + b"b" if state else b"")


def dtype_state(order: str = "<", names: bytes = NONE, fields: bytes = NONE, elsize: int = -1, align: int = -1,
                flags: int = 0, subarray: bytes = NONE) -> bytes:
    return tup(integer(3), ustr(order), subarray, names, fields, integer(elsize), integer(align), integer(flags))


def reconstructed(shape: Sequence[int], dt: bytes, data: bytes, fortran: bool = False) -> bytes:
    """``_reconstruct(ndarray, (0,), b'b')`` then BUILD (1, shape, dtype, fortran, data)."""
    head = call(glob("numpy.core.multiarray", "_reconstruct"), glob("numpy", "ndarray"), tup(integer(0)), raw(b"b"))
    state = tup(integer(1), tup(*[integer(n) for n in shape]), dt, TRUE if fortran else FALSE, data)
    return head + state + b"b"


def nested_lists(depth: int, width: int, leaf: bytes = b"K\x01") -> bytes:
    """A "billion laughs" list: each level holds ``width`` references to the level below (memo 0..depth)."""
    out = b"]" + b"(" + leaf * width + b"e" + b"q\x00"  # level 0, memo 0
    for level in range(1, depth):
        out += b"0" + b"]" + b"(" + (b"h" + bytes([level - 1])) * width + b"e" + b"q" + bytes([level])
    return out


def nested_tuples(depth: int, width: int) -> bytes:
    """Like :func:`nested_lists`, with tuples (hashable: a dict key or set element)."""
    out = b"(" + b"K\x01" * width + b"t" + b"q\x00"
    for level in range(1, depth):
        out += b"0" + b"(" + (b"h" + bytes([level - 1])) * width + b"t" + b"q" + bytes([level])
    return out


def submission(lane_points: bytes = b"", lane_id: bytes = b"K\x00", metadata: bytes = b"",
               token: bytes = b"") -> bytes:
    """A one-frame submission pickle (protocol 3 opcodes) with one lane whose parts are given as opcodes."""
    tok = token or tup(ustr("val"), ustr("seg"), ustr("1"))
    lane = b"}(" + ustr("id") + lane_id + ustr("points") + lane_points + ustr("confidence") + b"G" + struct.pack(
        ">d", 0.5) + b"u"
    empty_2d = b"]" + b"]" + b"a"  # [[]]: shape (1, 0)
    pred = b"}(" + ustr("lane_centerline") + b"]" + lane + b"a" + ustr("traffic_element") + b"]" + ustr(
        "topology_lclc") + b"]" + b"]" + b"G" + struct.pack(">d", 0.0) + b"a" + b"a" + ustr("topology_lcte") + empty_2d + b"u"
    results = b"}(" + tok + b"}(" + ustr("predictions") + pred + b"u" + b"u"
    return PROTO3 + b"}(" + ustr("method") + (metadata or ustr("x")) + ustr("results") + results + b"u."


def points_f4(n: int = 2) -> bytes:
    import numpy as np

    pts = np.arange(3 * n, dtype=np.float32).reshape(n, 3)
    return reconstructed((n, 3), dtype("f4", dtype_state("<")), raw(pts.tobytes()))


# --- the confined runner -----------------------------------------------------

_RUNNER = r"""
import io, json, os, resource, signal, sys, time, contextlib, warnings
limit, seconds = int(sys.argv[1]), int(sys.argv[2])
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from olv2bench.cli.main import main
class Timeout(BaseException):
    pass
def on_alarm(*_):
    raise Timeout()
signal.signal(signal.SIGALRM, on_alarm)
jobs = json.load(sys.stdin)
for i, argv in enumerate(jobs):
    sys.__stderr__.write("START %d\n" % i); sys.__stderr__.flush()
    err, out = io.StringIO(), io.StringIO()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    signal.alarm(seconds)
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out), warnings.catch_warnings():
            rc = main(argv)
    except Timeout:
        rc = "timeout"
    except SystemExit as exc:
        rc = exc.code
    except BaseException as exc:
        rc = "raised " + type(exc).__name__
    finally:
        signal.alarm(0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"rc": rc, "stderr": err.getvalue(), "stdout": out.getvalue(),
                      "seconds": time.perf_counter() - t0, "rss_growth_kb": peak - before, "peak_kb": peak}),
          flush=True)
"""


def run_confined(jobs: List[List[str]], seconds: int = SECONDS) -> List[Dict]:
    """Run ``olv2bench`` argument lists in one confined subprocess; one result dict per job."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    proc = subprocess.run(
        [sys.executable, "-c", _RUNNER, str(ADDRESS_SPACE), str(seconds)],
        input=json.dumps(jobs), capture_output=True, text=True, env=env, timeout=seconds * (len(jobs) + 2),
    )
    results = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    if proc.returncode != 0 or len(results) != len(jobs):
        started = [line for line in proc.stderr.splitlines() if line.startswith("START")]
        last = int(started[-1].split()[1]) if started else -1
        raise AssertionError(
            f"the confined runner died (exit {proc.returncode}) on job {last}: "
            f"{jobs[last] if last >= 0 else None}\n{proc.stderr[-2000:]}"
        )
    return results


def reference_numbers(pred_path: str, gt_path: str, protocols: Sequence[str] = ("v1.1",),
                      point_interval: Optional[int] = None) -> Dict[str, Dict[str, float]]:
    """The five numbers of files that the confined runner accepted, computed by the slow reference.

    What a mutation left acceptable must be scored right, not merely land in [0, 1].
    """
    import warnings

    import olv2bench
    from olv2bench.config import EvalConfig
    from olv2bench.evaluator import pair_frames
    from olv2bench.testing.reference import reference_scores

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pairs = pair_frames(olv2bench.open_ground_truth(gt_path, point_interval=point_interval),
                            olv2bench.open_predictions(pred_path))
        return {p: reference_scores([g for g, _ in pairs], [f for _, f in pairs], EvalConfig(protocol=p))
                for p in protocols}


def assert_refused(result: Dict, *needles: str) -> None:
    """Exit 2 with one short line (containing every needle)."""
    lines = result["stderr"].strip().splitlines()
    errors = [ln for ln in lines if not ln.startswith("olv2bench: warning:")]
    assert result["rc"] == 2, result
    assert len(errors) == 1 and len(errors[0]) < 400, result["stderr"]
    for n in needles:
        assert n in errors[0], (n, errors[0])

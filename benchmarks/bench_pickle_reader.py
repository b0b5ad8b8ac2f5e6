"""Time of the restricted pickle reader against plain ``pickle.load``.

    python benchmarks/bench_pickle_reader.py [FILE.pkl ...]

By default reads the conformance perf case (``/work/shared/conformance/perf``
if present, else the repository's fixtures) and every fixture pickle. For
each file prints its size, ``pickle.loads`` (the C unpickler, which trusts
the file), :func:`olv2bench.io.pickle_io.restricted_loads` (decode, measure
and rebuild: what ``score`` does before validating frames) and the ratio,
best of three runs each.
"""

from __future__ import annotations

import glob
import os
import pickle
import sys
import time

from olv2bench.io.pickle_io import restricted_loads

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _best(fn, data, runs=3):
    best = float("inf")
    for _ in range(runs):
        t = time.perf_counter()
        fn(data)
        best = min(best, time.perf_counter() - t)
    return best


def main(paths):
    if not paths:
        paths = sorted(glob.glob("/work/shared/conformance/perf/*/*.pkl"))
        paths += sorted(glob.glob(os.path.join(HERE, "fixtures", "conformance", "public-mixed-*", "*.pkl")))
    total_c = total_r = 0.0
    print(f"{'file':60s} {'MB':>7s} {'pickle':>8s} {'olv2bench':>10s} {'ratio':>6s}")
    for path in paths:
        with open(path, "rb") as fh:
            data = fh.read()
        c = _best(pickle.loads, data)
        r = _best(restricted_loads, data)
        total_c += c
        total_r += r
        print(f"{path[-60:]:60s} {len(data) / 1e6:7.2f} {c:8.3f} {r:10.3f} {r / c:6.1f}")
    print(f"{'total':60s} {'':7s} {total_c:8.3f} {total_r:10.3f} {total_r / total_c:6.1f}")


if __name__ == "__main__":
    main(sys.argv[1:])

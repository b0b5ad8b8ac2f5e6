"""Record OR-Tools' min-cost-flow assignments, as the kit's F-score calls it, for tests.

    <python with ortools 9.3 and numpy> tools/record_kitflow_cases.py > fixtures/kitflow/ortools_assignments.json

Random small cost matrices with many equal-cost optima (few distinct values,
some negative); for each, the (GT, prediction) pairs with flow in OR-Tools'
SimpleMinCostFlow on the kit's graph (source -> GT -> predictions -> sink,
capacity 1, supply min(G, P)). tests/test_fscore.py checks that
olv2bench.metrics.kitflow returns the same pairs.
"""

import json
import sys

import numpy as np
from ortools.graph import pywrapgraph


def ortools_pairs(cost):
    G, P = cost.shape
    flow = pywrapgraph.SimpleMinCostFlow()
    sink = G + P + 1
    for i in range(G):
        flow.AddArcWithCapacityAndUnitCost(0, 1 + i, 1, 0)
    for i in range(G):
        for j in range(P):
            flow.AddArcWithCapacityAndUnitCost(1 + i, 1 + G + j, 1, int(cost[i, j]))
    for j in range(P):
        flow.AddArcWithCapacityAndUnitCost(1 + G + j, sink, 1, 0)
    k = min(G, P)
    flow.SetNodeSupply(0, k)
    for v in range(1, sink):
        flow.SetNodeSupply(v, 0)
    flow.SetNodeSupply(sink, -k)
    assert flow.Solve() == flow.OPTIMAL
    pairs = []
    for a in range(flow.NumArcs()):
        t, h = flow.Tail(a), flow.Head(a)
        if t != 0 and h != sink and flow.Flow(a) > 0:
            pairs.append([t - 1, h - G - 1])
    return sorted(pairs)


def main():
    rng = np.random.default_rng(20261213)
    cases = []
    for n in range(240):
        G, P = int(rng.integers(1, 9)), int(rng.integers(1, 13))
        hi = int(rng.choice([2, 3, 5, 40, 400]))
        cost = rng.integers(0, hi, size=(G, P))
        if n % 6 == 0:
            cost = cost - hi // 2
        cases.append({"cost": cost.tolist(), "pairs": ortools_pairs(cost)})
    json.dump({"ortools": "9.3.10497", "cases": cases}, sys.stdout, separators=(",", ":"))


if __name__ == "__main__":
    main()

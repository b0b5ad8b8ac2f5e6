"""The official kit's choice among equal-cost lane matchings.

The kit's F-score matches lanes with OR-Tools' ``SimpleMinCostFlow`` (the kit
pins OR-Tools 9.2) on a graph source -> GT lanes -> predicted lanes -> sink,
every arc of capacity 1, the (G, P) integer costs on the middle arcs, and a
supply of ``min(G, P)``. Any min-cost flow there is an optimal assignment,
but where several assignments share the least cost the solver's result
depends on its own steps, and the F-score counts only some matched pairs. This
module re-enacts those steps so that such frames get the kit's counts:

* the graph OR-Tools builds: an extra source and sink around the kit's, arcs
  ordered by tail (insertion order within a tail); a node's arcs are visited
  as its reverse arcs (in the order of their forward arcs) then its own;
* Goldberg's cost-scaling push-relabel as OR-Tools runs it: costs multiplied
  by (nodes + 1), epsilon divided by 5 from the largest scaled cost down to 1,
  each phase saturating the admissible arcs and then discharging active nodes
  from a LIFO stack, with the push look-ahead and the relabel rule that
  lowers a potential by as much as epsilon-optimality allows, and a
  "first admissible arc" cursor per node. Price updates are off, as they are
  in ``SimpleMinCostFlow``.

It is plain Python (a few thousand arcs a frame) and runs only on the frames
whose optimal assignments count differently.
"""

from __future__ import annotations

from typing import List, Tuple

import numpy as np

__all__ = ["kit_assignment"]

#: OR-Tools divides epsilon by this at each phase.
_ALPHA = 5
_MIN_COST = -(2**63)


class _Flow:
    """A residual graph with OR-Tools' arc order and the solver's state."""

    def __init__(self, cost: np.ndarray) -> None:
        G, P = cost.shape
        k = min(G, P)
        src, sink = 0, G + P + 1
        src2, sink2 = G + P + 2, G + P + 3
        n = G + P + 4
        # Forward arcs in the order of the built graph (by tail, then insertion):
        # source -> GT, GT -> predictions (row by row), predictions -> sink, sink -> sink2, source2 -> source.
        gt_nodes = np.arange(1, G + 1)
        pred_nodes = np.arange(G + 1, G + P + 1)
        tails = np.concatenate([np.full(G, src), np.repeat(gt_nodes, P), pred_nodes, [sink, src2]])
        heads = np.concatenate([gt_nodes, np.tile(pred_nodes, G), np.full(P, sink), [sink2, src]])
        caps = np.concatenate([np.ones(G + G * P + P, np.int64), [k, k]])
        scaled = np.concatenate([np.zeros(G, np.int64), cost.ravel().astype(np.int64), np.zeros(P + 2, np.int64)]) * (n + 1)
        m = len(tails)
        self.m, self.n, self.G, self.P = m, n, G, P
        # Arc a < m is forward; a + m is its reverse.
        self.head = np.concatenate([heads, tails]).tolist()
        self.cost = np.concatenate([scaled, -scaled]).tolist()
        self.resid = np.concatenate([caps, np.zeros(m, np.int64)]).tolist()
        # A node's arcs: its reverse arcs (in forward-arc order), then its own.
        by_tail = np.argsort(tails, kind="stable")
        by_head = np.argsort(heads, kind="stable") + m
        out_bounds = np.searchsorted(tails[by_tail], np.arange(n + 1))
        in_bounds = np.searchsorted(heads[by_head - m], np.arange(n + 1))
        out_l, in_l = by_tail.tolist(), by_head.tolist()
        self.adj = [in_l[in_bounds[v] : in_bounds[v + 1]] + out_l[out_bounds[v] : out_bounds[v + 1]] for v in range(n)]
        self.sizes = [len(arcs) for arcs in self.adj]
        self.excess = [0] * n
        self.excess[src2] = k
        self.excess[sink2] = -k
        self.pot = [0] * n
        self.first = [0] * n
        self.eps = max(1, int(np.abs(scaled).max()))
        self.stack: List[int] = []

    def relabel(self, v: int) -> None:
        """Lower v's potential: by epsilon if that makes an arc admissible, else as far as allowed."""
        eps = self.eps
        pot = self.pot
        guaranteed = pot[v] - eps
        best = prev = _MIN_COST
        best_pos = -1
        resid, head, cost = self.resid, self.head, self.cost
        for pos, a in enumerate(self.adj[v]):
            if resid[a] > 0:
                bound = pot[head[a]] - cost[a]
                if bound > best:
                    if bound > guaranteed:
                        pot[v] = guaranteed
                        self.first[v] = pos
                        return
                    prev, best, best_pos = best, bound, pos
        if best == _MIN_COST:
            if self.excess[v] != 0:
                raise RuntimeError("infeasible flow problem")  # cannot happen: the graph is complete
            pot[v] = guaranteed
            self.first[v] = 0
            return
        new = best - eps
        pot[v] = new
        self.first[v] = best_pos if prev <= new else 0

    def discharge(self, v: int) -> None:
        """Push v's excess along admissible arcs (looking ahead at each head), relabelling v when stuck."""
        adj_all, resid, cost, pot, head = self.adj, self.resid, self.cost, self.pot, self.head
        excess, first, stack, m, sizes = self.excess, self.first, self.stack, self.m, self.sizes
        adj = adj_all[v]
        n_adj = sizes[v]
        while True:
            tp = pot[v]
            pos = first[v]
            while pos < n_adj:
                a = adj[pos]
                if resid[a] > 0:
                    h = head[a]
                    if cost[a] + tp - pot[h] < 0:
                        ok = True
                        if excess[h] >= 0:
                            # Look ahead: can h pass the flow on at its current potential?
                            ok = False
                            hp = pot[h]
                            hadj = adj_all[h]
                            for hpos in range(first[h], sizes[h]):
                                b = hadj[hpos]
                                if resid[b] > 0 and cost[b] + hp - pot[head[b]] < 0:
                                    first[h] = hpos
                                    ok = True
                                    break
                            if not ok:
                                self.relabel(h)
                                ok = cost[a] + tp - pot[h] < 0
                        if ok:
                            was_active = excess[h] > 0
                            ra, ev = resid[a], excess[v]
                            amount = ev if ev < ra else ra
                            resid[a] = ra - amount
                            resid[a + m if a < m else a - m] += amount
                            excess[v] = ev - amount
                            excess[h] += amount
                            if excess[h] > 0 and not was_active:
                                stack.append(h)
                            if excess[v] == 0:
                                first[v] = pos
                                return
                pos += 1
            self.relabel(v)

    def saturate(self) -> None:
        """Saturate every admissible arc (from each node's cursor on); no node then has one."""
        resid, cost, pot, head, excess, m = self.resid, self.cost, self.pot, self.head, self.excess, self.m
        for v in range(self.n):
            tp = pot[v]
            adj = self.adj[v]
            for a in adj[self.first[v] :]:
                r = resid[a]
                if r > 0 and cost[a] + tp - pot[head[a]] < 0:
                    resid[a] = 0
                    resid[a + m if a < m else a - m] += r
                    excess[v] -= r
                    excess[head[a]] += r
            self.first[v] = len(adj)

    def refine(self) -> None:
        self.saturate()
        self.stack = [v for v in range(self.n) if self.excess[v] > 0]
        while self.stack:
            self.discharge(self.stack.pop())

    def solve(self) -> None:
        while True:
            self.eps = max(self.eps // _ALPHA, 1)
            self.refine()
            if self.eps == 1:
                return

    def matches(self) -> Tuple[np.ndarray, np.ndarray]:
        G, P, m = self.G, self.P, self.m
        flows = np.asarray(self.resid[m + G : m + G + G * P]).reshape(G, P)
        rows, cols = np.nonzero(flows > 0)
        return rows, cols


def kit_assignment(cost: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The (GT, prediction) pairs the kit's min-cost-flow solver returns.

    Parameters
    ----------
    cost : numpy.ndarray of int, shape (G, P)
        The kit's integer costs (int32 values), G and P at least 1.

    Returns
    -------
    rows, cols : numpy.ndarray of int64, shape (min(G, P),)
    """
    flow = _Flow(np.asarray(cost, dtype=np.int64))
    flow.solve()
    return flow.matches()

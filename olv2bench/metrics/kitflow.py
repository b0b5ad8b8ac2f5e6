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

It runs only on the frames whose optimal assignments count differently. The
solver is one kernel (``_solve``, ``_discharge``, ``_relabel``: indexing and
integer arithmetic only), run as plain Python on lists, or, where numba is
installed (``olv2bench[fast]``), compiled by it from the same source on int64
arrays (about 2 ms instead of 36-40 ms a 33 x 200 frame). Importing numba and
loading the compiled code from its cache cost about 0.6 s (compiling it the
first time about 3 s), so a process solves its first frames in plain Python
(:data:`_PLAIN_PAIRS`) and compiles only once it has more to do; both give the same result on every frame (a compiled run whose
potentials approach the int64 range stops and is redone in plain Python).
"""

from __future__ import annotations

import warnings
from typing import Any, Optional, Tuple

import numpy as np

from .compiled import compiler

__all__ = ["kit_assignment", "compiled_available"]

#: OR-Tools divides epsilon by this at each phase.
_ALPHA = 5
_MIN_COST = -(2**63)
#: A compiled run stops (and the frame is solved in plain Python) once a potential is below this: one relabel
#: lowers a potential by at most two scaled costs (each below 2**58 here), so no int64 value can wrap before.
_FLOOR = -(2**60)
#: Scaled costs of a compiled run stay below this in size (else plain Python).
_COST_LIMIT = 2**58
#: Plain Python's floor: never reached (its integers do not wrap).
_NO_FLOOR = -(2**4096)
#: (G x P) pairs a process solves in plain Python before it compiles the kernel (about 0.6 s of work, what
#: importing numba and loading the compiled kernel from its cache cost).
_PLAIN_PAIRS = 100_000

# -- the kernel: plain Python on lists, or compiled by numba on int64 arrays (the same source) ---------------


def _relabel(v, eps, head, cost, resid, rev, start, excess, pot, first):
    """Lower v's potential: by epsilon if that makes an arc admissible, else as far as allowed."""
    guaranteed = pot[v] - eps
    best = _MIN_COST
    prev = _MIN_COST
    best_pos = -1
    for pos in range(start[v], start[v + 1]):
        if resid[pos] > 0:
            bound = pot[head[pos]] - cost[pos]
            if bound > best:
                if bound > guaranteed:
                    pot[v] = guaranteed
                    first[v] = pos
                    return
                prev = best
                best = bound
                best_pos = pos
    if best == _MIN_COST:
        if excess[v] != 0:
            raise RuntimeError("infeasible flow problem")  # cannot happen: the graph is complete
        pot[v] = guaranteed
        first[v] = start[v]
        return
    new = best - eps
    pot[v] = new
    first[v] = best_pos if prev <= new else start[v]


def _discharge(v, eps, sp, floor, head, cost, resid, rev, start, excess, pot, first, stack):
    """Push v's excess along admissible arcs (looking ahead at each head), relabelling v when stuck.

    Returns the new stack size, or -1 once a potential falls below ``floor``.
    """
    end = start[v + 1]
    while True:
        tp = pot[v]
        pos = first[v]
        while pos < end:
            if resid[pos] > 0:
                h = head[pos]
                if cost[pos] + tp - pot[h] < 0:
                    ok = True
                    if excess[h] >= 0:
                        # Look ahead: can h pass the flow on at its current potential?
                        ok = False
                        hp = pot[h]
                        for hpos in range(first[h], start[h + 1]):
                            if resid[hpos] > 0 and cost[hpos] + hp - pot[head[hpos]] < 0:
                                first[h] = hpos
                                ok = True
                                break
                        if not ok:
                            _relabel(h, eps, head, cost, resid, rev, start, excess, pot, first)
                            if pot[h] < floor:
                                return -1
                            ok = cost[pos] + tp - pot[h] < 0
                    if ok:
                        was_active = excess[h] > 0
                        ra = resid[pos]
                        ev = excess[v]
                        amount = ev if ev < ra else ra
                        resid[pos] = ra - amount
                        resid[rev[pos]] += amount
                        excess[v] = ev - amount
                        excess[h] += amount
                        if excess[h] > 0 and not was_active:
                            stack[sp] = h
                            sp += 1
                        if excess[v] == 0:
                            first[v] = pos
                            return sp
            pos += 1
        _relabel(v, eps, head, cost, resid, rev, start, excess, pot, first)
        if pot[v] < floor:
            return -1


def _solve(eps, floor, n, head, cost, resid, rev, start, excess, pot, first, stack):
    """Every phase of the cost scaling, from ``eps`` (the largest scaled cost) down to 1; 0, or 1 once a
    potential falls below ``floor`` (the state is then meaningless)."""
    while True:
        eps = eps // _ALPHA
        if eps < 1:
            eps = 1
        # Saturate every admissible arc (from each node's cursor on); no node then has one.
        for v in range(n):
            tp = pot[v]
            end = start[v + 1]
            for pos in range(first[v], end):
                r = resid[pos]
                if r > 0 and cost[pos] + tp - pot[head[pos]] < 0:
                    resid[pos] = 0
                    resid[rev[pos]] += r
                    excess[v] -= r
                    excess[head[pos]] += r
            first[v] = end
        sp = 0
        for v in range(n):
            if excess[v] > 0:
                stack[sp] = v
                sp += 1
        while sp > 0:
            sp -= 1
            sp = _discharge(stack[sp], eps, sp, floor, head, cost, resid, rev, start, excess, pot, first, stack)
            if sp < 0:
                return 1
        if eps == 1:
            return 0


def _graph(cost: np.ndarray) -> Tuple[int, int, np.ndarray, Tuple[np.ndarray, ...]]:
    """OR-Tools' residual graph of the kit's flow problem: (eps, n, where the flows are, the kernel's state).

    Each node's arcs (its reverse arcs in forward-arc order, then its own) lie at positions
    ``start[v]:start[v + 1]`` of flat arrays: head, scaled cost, residual capacity and the position of the
    arc's reverse. Then excess, potential and cursor of every node, and an empty stack. The flow of the
    (g, p) arc is the residual capacity at ``where[g, p]`` (its reverse's position).
    """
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
    # Arc a < m is forward, a + m its reverse; a node's arcs in OR-Tools' order, by a stable sort.
    by_tail = np.argsort(tails, kind="stable")
    by_head = np.argsort(heads, kind="stable")
    arcs = np.concatenate([by_head + m, by_tail])
    node = np.concatenate([heads[by_head], tails[by_tail]])
    order = np.lexsort((np.arange(2 * m), np.repeat([0, 1], m), node))
    at = arcs[order]  # the arc at each position
    position = np.empty(2 * m, np.int64)
    position[at] = np.arange(2 * m)
    start = np.searchsorted(node[order], np.arange(n + 1)).astype(np.int64)
    excess = np.zeros(n, np.int64)
    excess[src2], excess[sink2] = k, -k
    head = np.concatenate([heads, tails]).astype(np.int64)[at]
    arc_cost = np.concatenate([scaled, -scaled])[at]
    resid = np.concatenate([caps, np.zeros(m, np.int64)])[at]
    rev = position[(at + m) % (2 * m)]
    where = position[m + G : m + G + G * P].reshape(G, P)
    state = (head, arc_cost, resid, rev, start, excess, np.zeros(n, np.int64), start[:-1].copy(), np.zeros(n, np.int64))
    return max(1, int(np.abs(scaled).max())), n, where, state


_compiled: Any = None  # None: not tried yet; False: unavailable; else numba's dispatcher of _solve
_plain_pairs = 0


def _compiled_solve() -> Any:
    """numba's compiled ``_solve`` (None without numba, or where it cannot compile or cache)."""
    global _compiled
    if _compiled is None:
        _compiled = False
        try:
            jit = compiler((_relabel, _discharge), cache=True)
            _compiled = False if jit is None else jit(_solve)
        except Exception:  # noqa: BLE001 - any failure of an optional accelerator means plain Python
            _compiled = False
    return _compiled or None


def compiled_available() -> bool:
    """Whether the compiled kernel can be used (numba importable)."""
    return _compiled_solve() is not None


def warm() -> None:
    """Load (or compile) the compiled kernel now and use it from the next frame on (plain Python where numba is
    missing)."""
    global _plain_pairs
    if _compiled_solve() is not None:
        kit_assignment(np.array([[0, 1], [1, 0]]), compiled=True)
        _plain_pairs = max(_plain_pairs, _PLAIN_PAIRS)


def _run(cost: np.ndarray, compiled: bool) -> Optional[np.ndarray]:
    """The flow on the GT -> prediction arcs, shape (G, P), or None where the compiled run gave up."""
    global _compiled
    G, P = cost.shape
    eps, n, where, state = _graph(cost)
    resid = state[2]
    if compiled:
        solve = _compiled_solve()
        if solve is None or eps >= _COST_LIMIT:
            return None
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                status = solve(eps, _FLOOR, n, *state)
        except Exception:  # noqa: BLE001 - a compile failure: plain Python from now on
            _compiled = False
            return None
        if status != 0:
            return None
    else:
        lists = [a.tolist() for a in state]
        _solve(eps, _NO_FLOOR, n, *lists)
        resid = np.asarray(lists[2])
    return resid[where]


def kit_assignment(cost: np.ndarray, compiled: Optional[bool] = None) -> Tuple[np.ndarray, np.ndarray]:
    """The (GT, prediction) pairs the kit's min-cost-flow solver returns.

    Parameters
    ----------
    cost : numpy.ndarray of int, shape (G, P)
        The kit's integer costs (int32 values), G and P at least 1.
    compiled : bool, optional
        True: numba's compiled kernel (plain Python where it is unavailable or gives up); False: plain
        Python; None (default): plain Python for the process's first :data:`_PLAIN_PAIRS` pairs, then
        compiled where available. The result is the same.

    Returns
    -------
    rows, cols : numpy.ndarray of int64, shape (min(G, P),)
    """
    global _plain_pairs
    cost = np.asarray(cost, dtype=np.int64)
    if compiled is None:
        compiled = _plain_pairs >= _PLAIN_PAIRS
    flows = _run(cost, True) if compiled else None
    if flows is None:
        _plain_pairs += cost.size
        flows = _run(cost, False)
    assert flows is not None  # the plain run always finishes
    rows, cols = np.nonzero(flows > 0)
    return rows, cols

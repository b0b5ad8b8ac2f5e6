"""Frame evidence for many frames, in one process or spread over several."""

from __future__ import annotations

from typing import Any, List, Optional, Sequence, Tuple

from ..config import EvalConfig, Protocol
from ..frames.frame import Frame
from .evidence import FrameEvidence

__all__ = ["evidence_for_pairs"]


#: Frames whose lane pairs are batched together in the geometry.
_BATCH = 64


#: The frames a forked worker reads (inherited from the parent, never pickled).
_FORKED: Optional[Sequence[Tuple[Frame, Frame]]] = None


def _forked_chunk(args: Tuple[int, int, EvalConfig, Tuple[Protocol, ...], str]) -> List[Any]:
    lo, hi, config, protocols, task = args
    if _FORKED is None:  # the parent sets it before forking
        raise RuntimeError("worker started without the parent's frames")
    return _chunk_evidence((_FORKED[lo:hi], config, protocols, task))


def _chunk_evidence(args: Tuple[Sequence[Tuple[Any, Any]], EvalConfig, Tuple[Protocol, ...], str]) -> List[Any]:
    pairs, config, protocols, task = args
    from ..tasks import task_spec

    spec = task_spec(task)
    out = []
    for lo in range(0, len(pairs), _BATCH):
        batch = pairs[lo : lo + _BATCH]
        out.extend(spec.evidence(batch, config, protocols))
    return out


def evidence_for_pairs(
    pairs: Sequence[Tuple[Frame, Frame]],
    config: EvalConfig,
    protocols: Tuple[Protocol, ...],
    jobs: int = 1,
    task: str = "centerline",
) -> List[FrameEvidence]:
    """Evidence of every ``(gt, pred)`` pair (frames of ``task``), in the order given.

    With ``jobs > 1`` the frames are cut into contiguous chunks scored by
    worker processes; the evidence of a frame does not depend on any other
    frame, so the result is identical to ``jobs=1``.
    """
    if not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}")
    if jobs == 1 or len(pairs) < 2:
        return _chunk_evidence((pairs, config, protocols, task))
    n_chunks = min(len(pairs), jobs * 4)
    size = -(-len(pairs) // n_chunks)
    bounds = [(i, min(i + size, len(pairs))) for i in range(0, len(pairs), size)]
    import concurrent.futures  # only with jobs > 1: keeps start-up short
    import multiprocessing

    global _FORKED
    if "fork" in multiprocessing.get_all_start_methods():
        # Workers inherit the frames; only their ranges and the evidence cross processes.
        _FORKED = pairs
        try:
            ctx = multiprocessing.get_context("fork")
            with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
                parts = list(pool.map(_forked_chunk, [(lo, hi, config, protocols, task) for lo, hi in bounds]))
        finally:
            _FORKED = None
    else:
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            parts = list(pool.map(_chunk_evidence, [(pairs[lo:hi], config, protocols, task) for lo, hi in bounds]))
    return [ev for part in parts for ev in part]

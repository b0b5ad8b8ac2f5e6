"""Metrics across checkpoints: one prediction file a checkpoint, one GT.

:func:`checkpoint_order` puts the files in training order (a number taken
from each name, or the names' natural order); the caller scores them against
one ground truth, read and validated once; :func:`save_trend_png` draws each
metric of their task (five for the centerline task, six for lane segments)
against the checkpoint with the best one marked.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import subprocess
import sys
from typing import Dict, List, Optional, Sequence, Tuple

from ..constants import X_PATTERN_SECONDS
from ..errors import InputError, one_line, quote
from ..io._atomic import AtomicFile
from ..orphans import parent_death_source
from ..result import Result
from ..tasks import task_spec

__all__ = ["Checkpoint", "checkpoint_order", "best_index", "save_trend_png"]

_NUMBER = re.compile(r"(\d+(?:\.\d+)?)")


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """One scored checkpoint.

    Attributes
    ----------
    path : str
    x : float
        Its position on the horizontal axis (a number from its name, or its rank).
    results : dict of str to Result
        Keyed by protocol.
    """

    path: str
    x: float
    results: Dict[str, Result]


def _natural_key(path: str) -> Tuple:
    name = os.path.basename(path)
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name))


def checkpoint_order(paths: Sequence[str], x_pattern: Optional[str] = None) -> List[Tuple[str, float]]:
    """Order prediction files as checkpoints and give each its x value.

    Parameters
    ----------
    paths : sequence of str
    x_pattern : str, optional
        A regular expression with one group matching a number in the file
        name (e.g. ``"epoch_(\\d+)"``); without it, the last number in every
        name when all have one, else the rank in natural order. It is matched
        in a child interpreter given :data:`~olv2bench.constants.X_PATTERN_SECONDS`
        (see :func:`_pattern_groups`).

    Returns
    -------
    list of (path, x)
        Sorted by x, then by natural order of the names.
    """
    if len(set(paths)) != len(paths):
        raise ValueError("a prediction file is given twice")
    if x_pattern is not None:
        try:
            rx = re.compile(x_pattern)
        except re.error as exc:
            raise ValueError(f"x_pattern is not a regular expression: {exc}") from None
        if rx.groups < 1:
            raise ValueError("x_pattern needs one group around the number, e.g. 'epoch_(\\d+)'")
        xs: List[float] = []
        for p, text in zip(paths, _pattern_groups(x_pattern, [os.path.basename(p) for p in paths])):
            try:
                xs.append(float(text) if text is not None else float("nan"))
            except (TypeError, ValueError):
                xs.append(float("nan"))
            if not math.isfinite(xs[-1]):  # nan: no match; inf (1e999) would be the non-JSON Infinity in --json
                raise InputError(f"no finite number matches the pattern {x_pattern!r} in the file name", source=p)
    else:
        found = [_NUMBER.findall(os.path.basename(p)) for p in paths]
        if all(found):
            xs = [float(f[-1]) for f in found]
        else:
            ranked = sorted(paths, key=_natural_key)
            xs = [float(ranked.index(p)) for p in paths]
    return sorted(zip(paths, xs), key=lambda px: (px[1], _natural_key(px[0])))


# Killed (SIGKILL) with its caller (a parent killed by timeout's SIGTERM, say).
_MATCHER = "import json, os, re, sys\n" + parent_death_source() + """job = json.loads(sys.stdin.read())
if os.getppid() != job["parent"]:
    sys.exit(1)
rx = re.compile(job["pattern"])
found = [rx.search(name) for name in job["names"]]
sys.stdout.write(json.dumps([m.group(1) if m else None for m in found]))
"""


def _pattern_groups(pattern: str, names: Sequence[str]) -> List[Optional[str]]:
    """The first group of ``re.search(pattern, name)`` for each name (None where it does not match).

    A backtracking regular expression can take exponential time on a name
    someone else chose (``(a|aa)+(\\d)`` on 40 characters runs for minutes), and
    Python's ``re`` cannot be interrupted. So the matching runs in a child
    interpreter (``python -I -S``, a few tens of milliseconds to start) that is
    killed after :data:`~olv2bench.constants.X_PATTERN_SECONDS`. This keeps the
    whole ``re`` syntax (a restricted syntax would refuse patterns people
    use, and even a syntax without nested repetition stays polynomial, not
    linear, in the name's length), needs no dependency, and bounds every
    pattern, backreferences included.

    Raises
    ------
    InputError
        The matching did not finish within the bound, or the child could not be run.
    """
    job = json.dumps({"pattern": pattern, "names": list(names), "parent": os.getpid()}).encode("ascii")
    try:
        done = subprocess.run([sys.executable, "-I", "-S", "-c", _MATCHER], input=job, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, timeout=X_PATTERN_SECONDS, check=False)
    except subprocess.TimeoutExpired:
        raise InputError(f"the pattern {quote(pattern)} did not finish matching the file names within "
                         f"{X_PATTERN_SECONDS:g} s (the bound on matching a pattern; it backtracks too much: "
                         "avoid repetition of groups that repeat or alternate, such as (a|aa)+)") from None
    except OSError as exc:
        raise InputError(f"cannot run the pattern matcher ({exc.strerror or type(exc).__name__})") from None
    try:
        if done.returncode != 0:
            raise ValueError(done.returncode)
        out = json.loads(done.stdout.decode("ascii"))
        if not isinstance(out, list) or len(out) != len(names) or not all(
                g is None or isinstance(g, str) for g in out):
            raise ValueError("unexpected output")
    except ValueError:
        raise InputError("the pattern matcher failed (its child interpreter gave no answer)") from None
    return out


def best_index(values: Sequence[float]) -> Optional[int]:
    """Index of the highest finite value (the first on ties), or None."""
    best = None
    for i, v in enumerate(values):
        if v == v and (best is None or v > values[best]):
            best = i
    return best


def save_trend_png(checkpoints: Sequence[Checkpoint], path: str, metrics: Sequence[str] = ()) -> None:
    """Each metric against the checkpoint, one panel a protocol, the best checkpoint of each metric marked.

    Parameters
    ----------
    checkpoints : sequence of Checkpoint
        All of one task (centerline or lane segment), in the order to draw.
    path : str
        The PNG to write (complete or absent).
    metrics : sequence of str, optional
        The metric lines to draw (default: the task's, five or six); the best
        of the task's overall score (OLS or OLUS) is labelled.

    Raises
    ------
    ValueError
        No checkpoint, or checkpoints of different tasks.
    """
    from .bev import require_matplotlib

    tasks = sorted({r.task for c in checkpoints for r in c.results.values()})
    if len(tasks) != 1:
        raise ValueError(f"checkpoints must be of one task, got {tasks or 'none'}")
    plt = require_matplotlib()
    overall = task_spec(tasks[0]).metrics[-1]
    names = list(metrics) or list(task_spec(tasks[0]).metrics)
    protocols = sorted({p for c in checkpoints for p in c.results})
    with plt.rc_context({"text.usetex": False, "text.parse_math": False}):
        fig, axes = plt.subplots(1, len(protocols), figsize=(6.5 * len(protocols), 4.5), dpi=100, squeeze=False)
        xs = [c.x for c in checkpoints]
        for ax, proto in zip(axes[0], protocols):
            for name in names:
                ys = [c.results[proto][name] if proto in c.results else float("nan") for c in checkpoints]
                (line,) = ax.plot(xs, ys, marker="o", ms=3, lw=1.4, label=name)
                b = best_index(ys)
                if b is not None:
                    ax.scatter([xs[b]], [ys[b]], marker="*", s=140, color=line.get_color(), edgecolors="black",
                               linewidths=0.6, zorder=5)
                    if name == overall:
                        ax.annotate(f"best {overall} {ys[b]:.4f}\n{one_line(os.path.basename(checkpoints[b].path))}",
                                    (xs[b], ys[b]), textcoords="offset points", xytext=(6, 8), fontsize=7)
            ax.set_title(f"protocol {proto}", fontsize=10)
            ax.set_xlabel("checkpoint")
            ax.set_ylabel("score")
            ax.grid(True, lw=0.3, alpha=0.5)
            ax.legend(fontsize=8, loc="best")
        fig.tight_layout()
        try:
            with AtomicFile(path) as fh:  # complete or absent; OS errors are InputError
                fig.savefig(fh, format="png", metadata={"Software": None})
        finally:
            plt.close(fig)

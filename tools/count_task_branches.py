"""Count the files of olv2bench that name a specific task outside the task registry and the tasks' own modules.

    python tools/count_task_branches.py [--all] [ROOT]

A file names a task where its code (not a docstring or comment) holds
``Task.CENTERLINE`` or ``Task.LANESEGMENT``, a string constant that is a
built-in task's name (``"centerline"``, ``"lanesegment"``: a comparison, a
default, an argument; not a subscript or a list of field names, where
``"centerline"`` is a lane segment's field), or a call of a function that asks whether something is of the
lane-segment task (``is_lanesegment*``). The registry (``tasks/``,
``frames/tasks.py``) is where tasks are named; a task's own modules (a file
whose name names the task, as ``frames/lanesegment.py``) are that task's
parts. ``--all`` counts those too. ROOT is the package folder (default: this
checkout's ``olv2bench/``). Prints one line a file with its count, then the total.
"""

from __future__ import annotations

import ast
import os
import sys
from typing import List, Optional, Sequence, Tuple

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "olv2bench")
TASK_NAMES = ("centerline", "lanesegment")
REGISTRY = ("tasks/", "frames/tasks.py")


def _docstrings(tree: ast.AST) -> set:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = getattr(node, "body", [])
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def mentions(source: str, filename: str = "<source>") -> int:
    """How many places of ``source`` name a specific task (see the module docstring)."""
    tree = ast.parse(source, filename)
    skip = _docstrings(tree)
    for node in ast.walk(tree):  # a lane segment's "centerline" field, not the task: a subscript, a list of fields
        if isinstance(node, ast.Subscript):
            skip.update(id(c) for c in ast.walk(node.slice) if isinstance(c, ast.Constant))
        elif isinstance(node, (ast.Tuple, ast.List)):
            inner = [c for c in ast.walk(node) if isinstance(c, ast.Constant) and isinstance(c.value, str)]
            if any(c.value not in TASK_NAMES for c in inner):
                skip.update(id(c) for c in inner)
    n = 0
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "Task" \
                and node.attr in ("CENTERLINE", "LANESEGMENT"):
            n += 1
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in TASK_NAMES \
                and id(node) not in skip:
            n += 1
        elif isinstance(node, ast.Call):
            f = node.func
            name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
            if name.startswith("is_lanesegment"):
                n += 1
    return n


def is_task_module(rel: str) -> bool:
    """Whether ``rel`` (relative to the package) is the registry or a task's own module."""
    if any(rel == r or (r.endswith("/") and rel.startswith(r)) for r in REGISTRY):
        return True
    return any(t in os.path.basename(rel) for t in TASK_NAMES)


def task_mentions(root: str = ROOT, include_task_modules: bool = False) -> List[Tuple[str, int]]:
    """``(file, count)`` of every file under ``root`` that names a specific task, sorted by file."""
    root = os.path.normpath(root)
    found: List[Tuple[str, int]] = []
    for base, _, files in os.walk(root):
        for fn in sorted(files):
            if not fn.endswith(".py"):
                continue
            path = os.path.join(base, fn)
            rel = os.path.relpath(path, root).replace(os.sep, "/")
            if not include_task_modules and is_task_module(rel):
                continue
            with open(path, encoding="utf-8") as fh:
                n = mentions(fh.read(), path)
            if n:
                found.append((rel, n))
    return sorted(found)


def main(argv: Sequence[str]) -> int:
    args = list(argv)
    everything = "--all" in args
    rest = [a for a in args if a != "--all"]
    root: Optional[str] = rest[0] if rest else None
    found = task_mentions(root or ROOT, include_task_modules=everything)
    for rel, n in found:
        print(f"{rel}: {n}")
    print(f"files: {len(found)}, places: {sum(n for _, n in found)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""The command line's progress bar: drawn on stderr on a terminal, never on a pipe or into output."""

from __future__ import annotations

import sys
from typing import Callable, Optional

__all__ = ["progress_bar"]


def progress_bar(label: str, unit: str = "frames", min_total: int = 0) -> Optional[Callable[[int, int], None]]:
    """A ``progress(done, total)`` callback drawing one line on stderr, or None off a terminal.

    Work of fewer than ``min_total`` items draws nothing.
    """
    if not sys.stderr.isatty():
        return None

    def show(done: int, total: int) -> None:
        if total < min_total:
            return
        width = 30
        filled = int(width * done / max(total, 1))
        sys.stderr.write(f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} {unit}")
        if done >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show

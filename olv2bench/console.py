"""The ``olv2bench`` console script (and ``python -m olv2bench``): :func:`olv2bench.cli.main.entry`, after
starting the pickle decoder's process where an argument is a pickle.

It sits outside :mod:`olv2bench.cli`, whose package imports the whole command line (numpy, the readers, the
metrics): here the decoder's zygote (:mod:`olv2bench.zygote`) is started first, so that it loads numpy while this
process imports the rest. Flags stay the command line's business: only the arguments naming regular files are
looked at.
"""

from __future__ import annotations

import os
import stat
import sys
from typing import Sequence

from .magic import PICKLE, SNIFF_BYTES, head_format

__all__ = ["entry"]


def names_a_pickle(args: Sequence[str]) -> bool:
    """Whether an argument names a regular file whose first bytes are a pickle's, by the readers' rule
    (:func:`olv2bench.magic.head_format`). A FIFO, a device or a folder is never opened; a file that cannot be read
    is passed over: the command says so when it reads it."""
    for arg in args:
        if arg.startswith("-") or len(arg) > 4096:
            continue
        try:
            if not stat.S_ISREG(os.stat(arg).st_mode):
                continue
            fd = os.open(arg, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))  # a FIFO swapped in never blocks
        except (OSError, ValueError):
            continue
        try:
            if head_format(os.read(fd, SNIFF_BYTES)) == PICKLE:
                return True
        except OSError:
            pass
        finally:
            os.close(fd)
    return False


def entry() -> None:
    """Start the pickle decoder early where an argument is a pickle, then run the command line (never returns)."""
    if names_a_pickle(sys.argv[1:]):
        from .zygote import start_early

        start_early()
    from .cli.main import entry as run

    run()

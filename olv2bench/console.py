"""The ``olv2bench`` console script (and ``python -m olv2bench``): :func:`olv2bench.cli.main.entry`, after
starting the pickle decoder's process where an argument is a pickle.

It sits outside :mod:`olv2bench.cli`, whose package imports the whole command line (numpy, the readers, the
metrics): here the decoder's zygote (:mod:`olv2bench.zygote`) is started first, so that it loads numpy while this
process imports the rest. Flags stay the command line's business: only the arguments naming regular files are
looked at, and the command's name. For the commands that read ``PRED... GT`` (:data:`PRED_GT_COMMANDS`), the
last pickle named is asked for as ground truth and the first as predictions at once
(:func:`olv2bench.zygote.submit_early`): their decoding then runs while this process imports. The readers take
what was decoded only for the very file they read as that kind (and with no ``--task``), with the checks and
messages of their own decoding; a guess that was wrong (a pickle given to an option, ``--task``) costs a decoding,
never a difference.
"""

from __future__ import annotations

import os
import stat
import sys
from typing import List, Sequence

from .magic import PICKLE, SNIFF_BYTES, head_format

__all__ = ["entry"]

#: The commands whose file arguments are ``PRED... GT`` (predictions first, the ground truth last).
PRED_GT_COMMANDS = ("score", "plot", "report", "trend")


def names_a_pickle(args: Sequence[str]) -> bool:
    """Whether an argument names a regular file whose first bytes are a pickle's, by the readers' rule
    (:func:`olv2bench.magic.head_format`). A FIFO, a device or a folder is never opened; a file that cannot be read
    is passed over: the command says so when it reads it."""
    return bool(pickles_named(args, 1))


def pickles_named(args: Sequence[str], most: int = -1) -> List[str]:
    """The arguments that name a regular file whose first bytes are a pickle's (as :func:`names_a_pickle`), in
    order; the first ``most`` of them where it is not negative."""
    found: List[str] = []
    for arg in args:
        if len(found) == most:
            break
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
                found.append(arg)
        except OSError:
            pass
        finally:
            os.close(fd)
    return found


def entry() -> None:
    """Start the pickle decoder early where an argument is a pickle (and, for a command of
    :data:`PRED_GT_COMMANDS`, the decoding of its ground truth and first predictions), then run the command line
    (never returns)."""
    import signal

    # A Ctrl-C before the command line runs (while it is imported, and its pickles already decode) is noted here and
    # answered as the command answers one, whatever an import does with a KeyboardInterrupt raised inside it.
    interrupted: List[int] = []
    catch = signal.getsignal(signal.SIGINT) is signal.default_int_handler
    if catch:
        signal.signal(signal.SIGINT, lambda signum, frame: interrupted.append(signum))
    try:
        args = sys.argv[1:]
        pickles = pickles_named(args)
        if pickles:
            from .zygote import start_early, submit_early

            if start_early() and args[0] in PRED_GT_COMMANDS and len(pickles) >= 2:
                submit_early(pickles[-1], "ground_truth")
                submit_early(pickles[0], "predictions")
        from .cli.main import entry as run
    except KeyboardInterrupt:  # (SIGINT handled elsewhere than at its default)
        interrupted.append(signal.SIGINT)
    finally:
        if catch:
            signal.signal(signal.SIGINT, signal.default_int_handler)
    if interrupted:
        sys.stderr.write("olv2bench: interrupted\n")
        sys.stderr.flush()
        os._exit(130)
    run()

"""What the commands that read PRED and GT files share: the ``--task`` option, and reading prediction files against
one ground truth.

Every PRED file's task is checked before any is scored (:func:`open_inputs`),
from as little of each file as its format allows
(:func:`olv2bench.io.predictions_task`), so that a set of checkpoints with one
of another task is refused at once, naming the first such file.
"""

from __future__ import annotations

import contextlib
import os
from typing import TYPE_CHECKING, Any, Dict, Iterator, Optional, Sequence, Tuple

from ..errors import InputError, clip, quote

if TYPE_CHECKING:
    from ..frames.dataset import GroundTruth
    from ..frames.selection import FrameList, GroupMap

__all__ = ["POINT_INTERVAL_HELP", "add_task_option", "add_pairing_options", "check_order", "add_frames_option", "add_groups_option",
           "read_selection", "reading", "open_inputs"]


#: ``--point-interval`` of the scoring commands (``convert`` has no ``--frames``).
POINT_INTERVAL_HELP = ("keep every N-th GT lane point from a JSON tree (default: 20 for val/test, 1 for train; "
                       "with --frames, 20 for every split)")


def task_name(text: str) -> str:
    """The name of a registered task (an argparse ``type``: ``--task``'s choices are the registry's)."""
    import argparse

    from ..tasks import task_names

    names = task_names()
    if text not in names:
        raise argparse.ArgumentTypeError(f"invalid choice: {quote(text, 40)} (choose from {', '.join(names)})")
    return text


def add_task_option(parser: Any) -> None:
    """Add ``--task NAME`` (a registered task: centerline, lanesegment, ...) to a sub-command's parser."""
    parser.add_argument("--task", type=task_name, default=None, metavar="TASK",
                        help="insist on a task: centerline, lanesegment or one a package registers (default: read "
                             "from the files; lane segments give DET_a and OLUS)")


def add_frames_option(parser: Any) -> None:
    """Add ``--frames FILE`` (a frame list choosing the GT frames) to a sub-command's parser; predicted frames outside
    the list then follow ``--gt-frames-only`` (:func:`add_pairing_options`), in every command alike."""
    parser.add_argument("--frames", default=None, metavar="FILE",
                        help="score only the GT frames this list names, in its order: SMERF's 'split segment_id "
                             "timestamp' lines, a JSON list of such triples, or the kit's data dict "
                             "{split: {segment_id: [timestamps]}}; a JSON tree given at its root reads them from "
                             "every split folder they name; predicted frames outside the list are an error unless "
                             "--gt-frames-only")


def add_groups_option(parser: Any, needs_breakdown: bool = True) -> None:
    """Add ``--groups MAP`` (the group map of the group breakdown) to a sub-command's parser."""
    parser.add_argument("--groups", default=None, metavar="MAP",
                        help=("with --breakdown group: " if needs_breakdown else "score each group on its own: ")
                        + "labels (cities) of segment ids or of log ids (meta_data.source_id), as SMERF's "
                          "city pickle (a dict), a JSON object or a two-column CSV")


def read_selection(args: Any) -> Tuple[Optional["FrameList"], Optional["GroupMap"]]:
    """The frame list of ``--frames`` and the group map of ``--groups`` (each None where not given), read first."""
    from ..io import as_frame_list, as_group_map

    frames = groups = None
    if getattr(args, "frames", None) is not None:
        with reading(args.frames):
            frames = as_frame_list(args.frames)
    if getattr(args, "groups", None) is not None:
        with reading(args.groups):
            groups = as_group_map(args.groups)
    return frames, groups
def add_pairing_options(parser: Any, *, missing_help: str) -> None:
    """Add ``--allow-missing-frames`` and ``--gt-frames-only`` (how PRED's frames may differ from GT's), as ``score`` has them."""
    parser.add_argument("--allow-missing-frames", action="store_true", help=missing_help)
    parser.add_argument("--gt-frames-only", action="store_true",
                        help="use only GT's frames of a prediction file that covers more frames than GT, and say how "
                             "many were left out (without it, extra frames are an error)")


@contextlib.contextmanager
def reading(path: str) -> Iterator[None]:
    """Name ``path`` in the failures its reader did not name.

    Readers raise :class:`InputError` for what they check; what escapes them
    while reading a file (an OS error without a file name, undecodable text,
    nesting, a number out of range, memory, a ValueError of numpy or pyarrow
    about the content) is still a problem of that file: exit 2, not 3.
    """
    try:
        yield
    except InputError:
        raise
    except OSError as exc:
        if exc.filename is not None:
            raise
        raise InputError(f"cannot be read ({clip(exc.strerror or exc)})", source=path) from None
    except UnicodeError as exc:
        raise InputError(f"holds text that is not valid UTF-8 ({clip(exc)})", source=path) from None
    except RecursionError:
        raise InputError("is nested too deeply to be read", source=path) from None
    except OverflowError as exc:
        raise InputError(f"holds a number out of range ({clip(exc)})", source=path) from None
    except MemoryError:
        raise InputError("needs more memory than there is to be read", source=path) from None
    except ValueError as exc:  # numpy or pyarrow refusing the content where the reader did not look first
        raise InputError(f"cannot be read ({type(exc).__name__}: {clip(exc)})", source=path) from None


def check_order(preds: Sequence[str], gt_path: str) -> None:
    """Refuse a folder given as PRED before a GT file: the arguments are most likely swapped.

    A JSON tree (a folder) can only be ground truth, and it comes last.
    """
    if os.path.isdir(gt_path):
        return
    for p in preds:
        if os.path.isdir(p):
            raise InputError(f"is a folder, given as PRED before the GT file {clip(gt_path)}: the order is PRED... GT "
                             "(prediction files first, the ground truth, which may be a JSON-tree folder, last)",
                             source=p)


def open_inputs(preds: Sequence[str], gt_path: str, *, task: Optional[str], split: Optional[str],
                point_interval: Optional[int], frames: Optional["FrameList"] = None) -> "GroundTruth":
    """Check that every prediction file is of one task with the ground truth, then read the ground truth.

    The task is ``task`` (``--task``) where given; else the ground truth's:
    a GT file's, a JSON tree's where it holds one task's frame files, the
    first PRED's where it holds both. Each PRED's task is read from as little
    of it as its format allows, and so is a GT file's; where they differ, the
    ground truth is read first, and a PRED is refused only on its task as its
    reader reads it. The first PRED of another task is exit 2, one line
    naming it and both tasks, before any is scored; where that is because the
    ground truth holds no frame, the error says so instead. ``frames`` keeps
    the listed GT frames only (:func:`olv2bench.io.open_ground_truth`).

    Returns
    -------
    GroundTruth
    """
    from ..io import forget_prefetched, prefetch

    check_order(preds, gt_path)
    # The ground truth and the first PRED, where they are pickles, decoded at once in the background, each taken by
    # its reader below (the same checks, in the same order, with the same messages).
    if not os.path.isdir(gt_path):
        prefetch(gt_path, "ground_truth", task)
    if preds:
        prefetch(preds[0], "predictions")
    try:
        return _open_inputs(preds, gt_path, task=task, split=split, point_interval=point_interval, frames=frames)
    finally:
        forget_prefetched()  # what no reader took (an error came first)


def _open_inputs(preds: Sequence[str], gt_path: str, *, task: Optional[str], split: Optional[str],
                 point_interval: Optional[int], frames: Optional["FrameList"]) -> "GroundTruth":
    from ..io import ground_truth_task, open_ground_truth, predictions_task
    from ..tasks import task_spec

    quick: Dict[str, str] = {}  # each PRED's quick answer, read once

    def task_of(path: str, expected: Optional[str] = None) -> str:
        if path not in quick:
            with reading(path):
                quick[path] = predictions_task(path)
        if expected is None or quick[path] == task_spec(expected).name:
            return quick[path]
        with reading(path):  # another task on a quick reading: the answer is the reader's
            return predictions_task(path, expected=expected)

    gt = None
    tree = os.path.isdir(gt_path)
    if task is not None:
        wanted = task_spec(task).name
        against = f"not of the {wanted} task that --task asks for"
    else:
        with reading(gt_path):
            gt_task = ground_truth_task(gt_path, split=split)
        if gt_task is None and tree:  # a JSON tree with both tasks' files (or neither's): the first PRED chooses
            wanted = task_of(preds[0])
            against = f"but {clip(preds[0])}, whose task chose the JSON tree's files, is of the {wanted} task"
        else:
            wanted = gt_task or ""
            if not tree and any(task_of(p) != wanted for p in preds):  # a PRED may be refused: the GT's own task
                with reading(gt_path):
                    gt = open_ground_truth(gt_path, split=split, point_interval=point_interval, frames=frames)
                gt.check_not_empty(gt_path)  # of no task: that is what is wrong with it
                wanted = gt.task
            against = f"but the ground truth ({clip(gt_path)}) is of the {wanted} task"
    for path in preds:
        found = task_of(path, expected=wanted)
        if found != wanted:
            raise InputError(f"the predictions are of the {found} task, {against}", source=path)
    if gt is None:
        with reading(gt_path):
            gt = open_ground_truth(gt_path, split=split, point_interval=point_interval,
                                   task=task if task is not None else (wanted if tree else None), frames=frames)
    return gt

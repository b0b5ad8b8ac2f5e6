"""Adapters: files in the formats users have, to validated frames, and back.

One name per direction: :func:`open_ground_truth` and :func:`open_predictions`
read, :func:`write_ground_truth` and :func:`write_predictions` write. The
readers choose the format by what the path is: a folder of the dataset's JSON
tree (ground truth), or a file, read in the format its first bytes show
(:func:`sniff_format`): a pickle (the official formats), Parquet (olv2bench's
columnar format), or JSON (refused with the reason). The name's suffix
(``.pkl`` / ``.pickle``, ``.parquet`` / ``.pq``) is a hint: a file whose
bytes are of another format is read in that format, with a warning that
names it. The writers write the format the suffix names and refuse any other
name. The per-format modules (``pickle_io``, ``parquet_io``, ``json_tree``)
hold the readers and writers these dispatch to.
"""

from __future__ import annotations

import os
import stat
import warnings
from typing import TYPE_CHECKING, Any, List, Optional

from ..errors import InputError, OLV2BenchWarning, clip, quote
from ..frames.dataset import GroundTruth, Predictions, predictions_from_dict
from ..frames.tasks import DEFAULT_TASK, FRAME_SPECS, frame_spec, load_plugins, whole_spec
from ..magic import JSON, PARQUET, PICKLE, SNIFF_BYTES, head_format
from .pickle_io import dump_ground_truth, dump_predictions, load_ground_truth, load_predictions, restricted_load

if TYPE_CHECKING:
    from ..frames.selection import FrameList, GroupMap

__all__ = [
    "open_ground_truth",
    "open_predictions",
    "predictions_task",
    "ground_truth_task",
    "write_ground_truth",
    "write_predictions",
    "load_ground_truth",
    "load_predictions",
    "restricted_load",
    "require_regular_file",
    "as_frame_list",
    "as_group_map",
    "sniff_format",
    "prefetch",
    "forget_prefetched",
]

_PICKLE = (".pkl", ".pickle")
_PARQUET = (".parquet", ".pq")


def require_regular_file(source: str) -> None:
    """Refuse, before opening it, a path that is not a regular file (opening a FIFO would block).

    Raises
    ------
    InputError
        Missing, a folder, a FIFO, a socket or a device.
    """
    try:
        st = os.stat(source)
    except FileNotFoundError:
        raise InputError("no such file", source=source) from None
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror})", source=source) from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError("is a folder; expected a file", source=source)
    if not stat.S_ISREG(st.st_mode):
        raise InputError("is not a regular file (a FIFO, socket or device)", source=source)


_FORMAT_NAMES = {PARQUET: "a Parquet file", PICKLE: "a pickle", JSON: "a JSON file"}


def _head(source: str) -> bytes:
    try:
        with open(source, "rb") as fh:
            return fh.read(SNIFF_BYTES)
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror or exc})", source=source) from None


def sniff_format(path) -> Optional[str]:
    """The format of a regular file by its first bytes: ``"parquet"``, ``"pickle"``, ``"json"``, or None
    (:func:`olv2bench.magic.head_format` says how)."""
    return head_format(_head(os.fspath(path)))


def _named_format(source: str) -> Optional[str]:
    low = source.lower()
    return PARQUET if low.endswith(_PARQUET) else PICKLE if low.endswith(_PICKLE) else None


def file_format(source: str, what: str, warn: bool = True) -> str:
    """The format to read the file ``source`` in: by its first bytes, its suffix a hint (warned about where wrong).

    ``what`` names what the file should hold, for the messages. Raises
    :class:`InputError` for a path that is not a regular file, and a file
    of no format olv2bench reads; JSON is returned for the caller to refuse
    with its reason.
    """
    require_regular_file(source)
    named = _named_format(source)
    found = sniff_format(source)
    if found is None:
        head = _head(source)
        if not head:
            raise InputError("is empty", source=source)
        shown = quote(head[:16].decode("ascii")) if head[:16].isascii() and head[:16].decode("ascii").isprintable() \
            else quote(head[:8])
        if named is None:
            raise InputError(f"unknown {what} format: its first bytes ({shown}) are neither a pickle's nor Parquet's "
                             "(expected a .pkl/.pickle or a .parquet file)", source=source)
        raise InputError(f"is not {_FORMAT_NAMES[named]} although its name says so, nor of another format olv2bench "
                         f"reads (it starts with {shown})", source=source)
    if warn and named is not None and found != named and found != JSON:
        warnings.warn(f"{clip(source)}: is {_FORMAT_NAMES[found]} (by its first bytes), not {_FORMAT_NAMES[named]} as "
                      f"its name says; read as {_FORMAT_NAMES[found]}", OLV2BenchWarning, stacklevel=3)
    return found


def _format_or_task(source: str, what: str) -> Any:
    """:func:`file_format`, or, for a file it refuses or finds to be JSON, the readers of the registered task whose
    own format the file is (:attr:`olv2bench.tasks.TaskSpec.readers`)."""
    try:
        fmt = file_format(source, what)
    except InputError:
        if not os.path.isfile(source):
            raise
        own = _task_readers(source, what)
        if own is None:
            raise
        return own
    if fmt == JSON:
        own = _task_readers(source, what)
        if own is not None:
            return own
    return fmt


def _task_readers(source: str, what: str) -> Any:
    """The readers of the first registered task that accepts the regular file ``source`` (None for none)."""
    kind = "predictions" if what.startswith("prediction") else "ground_truth"
    load_plugins()
    for spec in FRAME_SPECS.values():
        readers = getattr(spec, "readers", None)  # a TaskSpec's own format, where it has one
        if readers is None:
            continue
        try:
            ok = readers.accepts(source, kind)
        except Exception:  # noqa: BLE001 - a plug-in's check, on a file it never expected (or that it cannot
            ok = False     # read): not its file; the built-in reader's message says what is wrong with it
        if ok:
            return readers
    return None


def _write_format(target: str, what: str) -> str:
    """The format a writer writes to ``target``: the one its suffix names; any other name is refused."""
    named = _named_format(target)
    if named is None:
        raise InputError(f"is not a name {what} writes: name a .pkl/.pickle file (the official pickle) or a "
                         ".parquet/.pq file (olv2bench's Parquet)", source=target)
    return named


def open_ground_truth(path, split: Optional[str] = None, point_interval: Optional[int] = None,
                      task: Optional[str] = None, frames: Any = None) -> GroundTruth:
    """Read ground truth from a pickle, a Parquet file or a JSON tree.

    Parameters
    ----------
    path : str or os.PathLike
        A GT collection pickle or GT Parquet file (read in the format its
        first bytes show), or the dataset's JSON tree
        ``<root>/<split>/<segment_id>/info/<timestamp>.json``, given at the
        root, at a split folder or at a segment folder.
    split : str, optional
        JSON tree given at its root: the split to read (needed where the root
        holds several). Ignored for a file, which holds its own split.
    point_interval : int, optional
        JSON tree, centerline task: keep every N-th lane point, as the
        official preprocessing does. Default: 20 for val and test (the
        info files' 201 points become 11) and 1 for train. Lane-segment trees
        are resampled to fixed point counts instead (giving it is an error);
        a file stores its points as they are scored and ignores it.
    task : {"centerline", "lanesegment"}, optional
        Insist on a task; in a JSON tree it chooses between the centerline
        files ``<timestamp>.json`` (the default where both are present) and
        the lane-segment files ``<timestamp>-ls.json``.

    frames : path, FrameList, list of (split, segment_id, timestamp) or dict, optional
        Keep only the listed frames, in the list's order (a frame list file,
        a :class:`~olv2bench.frames.selection.FrameList`, triples, or a data
        dict ``{split: {segment_id: [timestamps]}}``); a JSON tree given at
        its root then reads them from every split folder they name (and keeps
        every 20th point of every split unless ``point_interval`` says
        otherwise). Listed frames the ground truth lacks are an error.

    Returns
    -------
    GroundTruth
        With :attr:`~olv2bench.frames.dataset.GroundTruth.point_interval` the
        interval used (None for a file).

    Raises
    ------
    InputError
        A path that is missing or not readable ground truth.
    """
    if frames is not None:
        from ..frames.selection import select_frames

        chosen = as_frame_list(frames)
        # A tree reads the listed files only; any other source is read whole and cut.
        listed = chosen if os.path.isdir(os.fspath(path)) else None
        return select_frames(_open_ground_truth(path, split, point_interval, task, listed), chosen)
    return _open_ground_truth(path, split, point_interval, task, None)


def as_frame_list(frames: Any) -> "FrameList":
    """A :class:`~olv2bench.frames.selection.FrameList` of a path to a frame list file or of Python values."""
    from ..frames.selection import frame_list_of

    if isinstance(frames, (str, os.PathLike)):
        from .groups import read_frame_list

        return read_frame_list(frames)
    return frame_list_of(frames)


def as_group_map(groups: Any) -> "GroupMap":
    """A :class:`~olv2bench.frames.selection.GroupMap` of a path to a group map file or of a dict."""
    from ..frames.selection import group_map_of

    if isinstance(groups, (str, os.PathLike)):
        from .groups import read_group_map

        return read_group_map(groups)
    return group_map_of(groups)


def _open_ground_truth(path, split: Optional[str], point_interval: Optional[int], task: Optional[str],
                       frames: Optional["FrameList"]) -> GroundTruth:
    source = os.fspath(path)
    if task is not None:
        task = frame_spec(task).name
    if os.path.isdir(source):
        if task is None:  # the first task whose files the tree has (else the default task's message names them)
            task = (_tree_tasks(source, split) or [DEFAULT_TASK])[0]
        read_tree = _formats(task).read_tree
        if read_tree is None:
            raise InputError(f"the {task} task has no JSON tree", source=source)
        return read_tree(source, split, point_interval, frames)
    if not os.path.exists(source):
        raise InputError("no such file or folder", source=source)
    fmt = _format_or_task(source, "ground-truth")
    if not isinstance(fmt, str):
        return fmt.ground_truth(source)
    if fmt == PARQUET:
        return read_parquet_file(source, "ground_truth")
    if fmt == PICKLE:
        if task is not None:
            return load_ground_truth(source, task=task)
        return load_ground_truth(source)
    raise InputError("is a JSON file: the dataset's JSON ground truth is read as its tree (give the folder: the "
                     "root, a split or a segment), or from a GT pickle or Parquet file", source=source)


def open_predictions(path) -> Predictions:
    """Read predictions from a submission pickle or a Parquet file."""
    source = os.fspath(path)
    if os.path.isdir(source):
        raise InputError("is a folder; expected a .pkl/.pickle or a .parquet prediction file", source=source)
    if not os.path.exists(source):
        raise InputError("no such file", source=source)
    fmt = _format_or_task(source, "prediction")
    if not isinstance(fmt, str):
        return fmt.predictions(source)
    if fmt == PARQUET:
        return read_parquet_file(source, "predictions")
    if fmt == PICKLE:
        return load_predictions(source)
    raise InputError("is a JSON file: predictions are read from a submission pickle (the official format) or "
                     "olv2bench's Parquet", source=source)


def predictions_task(path, expected: Optional[str] = None) -> str:
    """The task of a prediction file, read from as little of it as its format allows.

    A Parquet file's task is in its metadata (the footer); a pickle is decoded
    whole in the pickle worker, and what it gave is kept for the reader that
    follows, so the file is still decoded once
    (:func:`~olv2bench.io.pickle_io.pickle_task`). So the tasks of many files
    can be checked before any of them is scored. A file without
    frames is of every task (:meth:`~olv2bench.frames.dataset.Predictions.is_of`).

    Parameters
    ----------
    path : str or os.PathLike
    expected : str, optional
        The task the caller needs. Where the quick reading finds another, the
        file is read as :func:`open_predictions` reads it and that answer is
        returned, so that a file is never refused on a guess.

    Returns
    -------
    str
        ``"centerline"`` or ``"lanesegment"``; ``expected`` for a file
        without frames, which is of no task in particular.

    Raises
    ------
    InputError
        What :func:`open_predictions` raises for a file it cannot read (the
        quick reading raises only where it has to decode the whole file).
    """
    source = os.fspath(path)
    fmt = _quiet_format(source)
    if fmt == PARQUET:
        from .parquet_lanesegment import parquet_task

        # The reader chooses its format by the same metadata: nothing to confirm, except an unreadable
        # footer, which the reader below reports.
        task = parquet_task(source)
        if task is not None and (expected is None or task.value == frame_spec(expected).name):
            return task.value
    elif fmt == PICKLE:
        from .pickle_io import pickle_task

        found = pickle_task(source, "predictions").value
        if expected is None or found == frame_spec(expected).name:
            return found
    pred = open_predictions(source)
    if expected is not None and pred.is_of(frame_spec(expected).name):  # theirs, or no frame to be of another
        return frame_spec(expected).name
    return pred.task


def prefetch(path, kind: str, task: Optional[str] = None) -> bool:
    """Start decoding ``path`` in the background where it is a pickle, for its reader that follows.

    A hint, for a caller that knows which files it will read: the reader
    (:func:`open_predictions`, :func:`open_ground_truth`, :func:`predictions_task`,
    :func:`ground_truth_task` of the same path, ``kind`` and ``task``) takes
    what was decoded (:func:`~olv2bench.io.pickle_io.prefetch`), so that a
    submission and its ground truth are decoded at once. Anything else (a
    Parquet file, a folder, a missing file) is left to its reader.

    Parameters
    ----------
    path : str or os.PathLike
    kind : {"predictions", "ground_truth"}
    task : str, optional
        The ``task`` the reader will be given.

    Returns
    -------
    bool
        Whether a decoding was started.
    """
    source = os.fspath(path)
    if _quiet_format(source) != PICKLE:
        return False
    from .pickle_io import prefetch as start

    return start(source, kind, task=None if task is None else frame_spec(task).name)


def forget_prefetched() -> None:
    """Drop what :func:`prefetch` decoded and no reader took."""
    from .pickle_io import forget_prefetched as forget

    forget()


def _quiet_format(source: str) -> Optional[str]:
    """The format of a regular file by its first bytes, None for anything else (the readers say what is wrong)."""
    try:
        return file_format(source, "", warn=False) if os.path.isfile(source) else None
    except InputError:
        return None


def _tree_tasks(source: str, split: Optional[str]) -> List[str]:
    """The tasks whose frame files a JSON tree holds (``<timestamp>.json``, ``<timestamp>-ls.json``), centerline first."""
    found = []
    for name, spec in FRAME_SPECS.items():
        formats = getattr(spec, "formats", None)
        if formats is None or formats.tree_files is None:
            continue
        try:
            formats.tree_files(source, split)
            found.append(name)
        except InputError:
            pass
    return found


def ground_truth_task(path, split: Optional[str] = None) -> Optional[str]:
    """The task of ground truth, read from as little of it as its format allows (as :func:`predictions_task`).

    Returns
    -------
    str or None
        ``"centerline"`` or ``"lanesegment"``: of a JSON tree (read at
        ``split`` where it is the root), the task whose frame files it holds
        (found by their names). None for a tree that holds both tasks'
        files or neither's, or a path that is not ground truth of a known
        format (:func:`open_ground_truth` says what is wrong with it).
    """
    source = os.fspath(path)
    if os.path.isdir(source):
        tasks = _tree_tasks(source, split)
        return tasks[0] if len(tasks) == 1 else None
    fmt = _quiet_format(source)
    if fmt == PARQUET:
        from .parquet_lanesegment import parquet_task

        task = parquet_task(source)
        return None if task is None else task.value
    if fmt == PICKLE:
        from .pickle_io import pickle_task

        return pickle_task(source, "ground_truth").value
    return None


def write_predictions(predictions: Any, path, **options: Any) -> int:
    """Write a prediction set; returns the number of frames written.

    Parameters
    ----------
    predictions : Predictions, or an official submission dict
        (Parquet also takes a ``{token: predictions}`` dict).
    path : str or os.PathLike
        ``.pkl`` / ``.pickle``: the official submission pickle; ``.parquet`` /
        ``.pq``: olv2bench's Parquet format. Any other name is refused.
    **options
        Parquet only: ``keep_all_edges``, ``row_group_frames``, ``progress``
        (see :func:`olv2bench.io.parquet_io.write_predictions`).

    Raises
    ------
    InputError
        A name of neither format; predictions that are not valid.
    """
    target = os.fspath(path)
    if _write_format(target, "write_predictions") == PICKLE:
        if options:
            raise TypeError(f"options {sorted(options)} apply to Parquet only, not to a pickle")
        if not isinstance(predictions, Predictions):
            predictions = predictions_from_dict(predictions)
        return dump_predictions(predictions, target)
    if isinstance(predictions, dict) and "results" in predictions:  # an official submission: its task from its frames
        predictions = predictions_from_dict(predictions)
    task = predictions.task if isinstance(predictions, Predictions) else DEFAULT_TASK  # a {token: dict} dict
    return write_parquet_file(predictions, target, task, "predictions", options)


def write_ground_truth(ground_truth: GroundTruth, path, **options: Any) -> int:
    """Write ground truth; returns the number of frames written.

    Parameters
    ----------
    ground_truth : GroundTruth
    path : str or os.PathLike
        ``.pkl`` / ``.pickle``: the official collection pickle; ``.parquet`` /
        ``.pq``: olv2bench's Parquet format. Any other name is refused.
    **options
        Parquet only: ``row_group_frames``, ``progress``.

    Raises
    ------
    InputError
        A name of neither format.
    """
    target = os.fspath(path)
    if _write_format(target, "write_ground_truth") == PICKLE:
        if options:
            raise TypeError(f"options {sorted(options)} apply to Parquet only, not to a pickle")
        return dump_ground_truth(ground_truth, target)
    return write_parquet_file(ground_truth, target, ground_truth.task, "ground_truth", options)


class _NoFormats:
    tree_files = read_tree = read_parquet = write_parquet = parquet_kind = to_official = None


_NO_FORMATS = _NoFormats()


def _formats(task: str) -> Any:
    """The task's readers and writers of the tree and Parquet (:class:`olv2bench.tasks.TaskFormats`; empty for none)."""
    found = getattr(whole_spec(task), "formats", None)
    return found if found is not None else _NO_FORMATS


def read_parquet_file(source: str, kind: Optional[str] = None) -> Any:
    """Read olv2bench's Parquet in the format of the task its metadata names (a footer it cannot read: the
    default task's reader says what is wrong); ``kind`` (``"ground_truth"`` or ``"predictions"``) by default
    the one the file says it holds."""
    from .parquet_lanesegment import parquet_task

    found = parquet_task(source)
    formats = _formats(found.value if found is not None else DEFAULT_TASK)
    if kind is None:
        kind = formats.parquet_kind(source)
    return formats.read_parquet(source, kind)


def write_parquet_file(data: Any, target: str, task: str, kind: str, options: Any) -> int:
    """Write ``data`` (of ``task``) as olv2bench's Parquet of that task (``kind`` as :func:`read_parquet_file`'s)."""
    write = _formats(task).write_parquet
    if write is None:
        raise InputError(f"the {task} task has no Parquet format: write a .pkl/.pickle file", source=target)
    return write(data, target, kind, options)

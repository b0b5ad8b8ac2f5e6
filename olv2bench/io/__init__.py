"""Adapters: files in the formats users have, to validated frames.

:func:`open_ground_truth` and :func:`open_predictions` choose the reader by
what the path is: a ``.pkl`` / ``.pickle`` file (the official formats), a
``.parquet`` file (olv2bench's columnar format), or, for ground truth, a
folder of the dataset's JSON tree.
"""

from __future__ import annotations

import os
from typing import Optional

from ..errors import InputError
from ..frames.dataset import GroundTruth, Predictions
from .pickle_io import load_ground_truth, load_predictions, restricted_load

__all__ = ["load_ground_truth", "load_predictions", "restricted_load", "open_ground_truth", "open_predictions"]

_PICKLE = (".pkl", ".pickle")
_PARQUET = (".parquet", ".pq")


def open_ground_truth(path, split: Optional[str] = None, point_interval: Optional[int] = None,
                      task: Optional[str] = None) -> GroundTruth:
    """Read ground truth from a pickle, a Parquet file or a JSON tree.

    ``task`` (``"centerline"`` or ``"lanesegment"``) insists on a task; in a
    JSON tree it chooses between the centerline files ``<timestamp>.json``
    (the default where both are present) and the lane-segment files
    ``<timestamp>-ls.json``.
    """
    source = os.fspath(path)
    if task is not None and task not in ("centerline", "lanesegment"):
        raise ValueError(f"task must be 'centerline' or 'lanesegment', got {task!r}")
    if os.path.isdir(source):
        from .json_tree import find_frame_files, load_json_tree

        if task is None:
            try:
                find_frame_files(source, split)
                task = "centerline"
            except InputError:
                try:
                    find_frame_files(source, split, lanesegment=True)
                    task = "lanesegment"
                except InputError:
                    task = "centerline"  # the centerline message names what is missing
        if task == "lanesegment":
            if point_interval is not None:
                raise InputError("--point-interval applies to centerline trees; lane segments are resampled "
                                 "to fixed point counts", source=source)
            from .lanesegment_tree import load_lanesegment_tree

            return load_lanesegment_tree(source, split=split)
        return load_json_tree(source, split=split, point_interval=point_interval)
    low = source.lower()
    if low.endswith(_PARQUET):
        from .parquet_lanesegment import is_lanesegment_parquet, read_ls_ground_truth

        if os.path.isfile(source) and is_lanesegment_parquet(source):
            return read_ls_ground_truth(source)
        from .parquet_io import read_ground_truth

        return read_ground_truth(source)
    if low.endswith(_PICKLE):
        if task is not None:
            from ..frames.dataset import ground_truth_from_dict
            from .pickle_io import restricted_load

            return ground_truth_from_dict(restricted_load(source), source=source, task=task)
        return load_ground_truth(source)
    if not os.path.exists(source):
        raise InputError("no such file or folder", source=source)
    raise InputError(
        "unknown ground-truth format: expected a .pkl/.pickle file, a .parquet file or a JSON-tree folder",
        source=source,
    )


def open_predictions(path) -> Predictions:
    """Read predictions from a submission pickle or a Parquet file."""
    source = os.fspath(path)
    low = source.lower()
    if low.endswith(_PARQUET):
        from .parquet_lanesegment import is_lanesegment_parquet, read_ls_predictions

        if os.path.isfile(source) and is_lanesegment_parquet(source):
            return read_ls_predictions(source)
        from .parquet_io import read_predictions

        return read_predictions(source)
    if low.endswith(_PICKLE):
        return load_predictions(source)
    if not os.path.exists(source):
        raise InputError("no such file", source=source)
    raise InputError("unknown prediction format: expected a .pkl/.pickle or a .parquet file", source=source)

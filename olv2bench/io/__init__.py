"""Adapters: files in the formats users have, to validated frames.

:func:`open_ground_truth` and :func:`open_predictions` choose the reader by
what the path is: a ``.pkl`` / ``.pickle`` file (the official formats), a
``.parquet`` file (olv2bench's columnar format), or, for ground truth, a
folder of the dataset's JSON tree.
"""

from __future__ import annotations

import os
import stat
from typing import Optional

from ..errors import InputError
from ..frames.dataset import GroundTruth, Predictions
from .pickle_io import load_ground_truth, load_predictions, restricted_load

__all__ = ["load_ground_truth", "load_predictions", "restricted_load", "open_ground_truth", "open_predictions",
           "require_regular_file"]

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


def open_ground_truth(path, split: Optional[str] = None, point_interval: Optional[int] = None) -> GroundTruth:
    """Read ground truth from a pickle, a Parquet file or a JSON tree."""
    source = os.fspath(path)
    if os.path.isdir(source):
        from .json_tree import load_json_tree

        return load_json_tree(source, split=split, point_interval=point_interval)
    low = source.lower()
    if low.endswith(_PARQUET + _PICKLE):
        require_regular_file(source)
    if low.endswith(_PARQUET):
        from .parquet_io import read_ground_truth

        return read_ground_truth(source)
    if low.endswith(_PICKLE):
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
    if low.endswith(_PARQUET + _PICKLE):
        require_regular_file(source)
    if low.endswith(_PARQUET):
        from .parquet_io import read_predictions

        return read_predictions(source)
    if low.endswith(_PICKLE):
        return load_predictions(source)
    if os.path.isdir(source):
        raise InputError("is a folder; expected a .pkl/.pickle or a .parquet prediction file", source=source)
    if not os.path.exists(source):
        raise InputError("no such file", source=source)
    raise InputError("unknown prediction format: expected a .pkl/.pickle or a .parquet file", source=source)

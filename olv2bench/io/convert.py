"""``olv2bench convert``: between the official pickles, Parquet and the JSON tree."""

from __future__ import annotations

import os
from typing import Any, Callable, Dict, Optional, Tuple

from ..errors import InputError
from ..frames.dataset import Predictions, ground_truth_from_dict, predictions_from_dict
from . import JSON, PARQUET, file_format, open_ground_truth, read_parquet_file, write_parquet_file
from ._atomic import refuse_inputs
from .pickle_io import dump_ground_truth, dump_predictions, restricted_load

__all__ = ["convert", "load_any"]

Progress = Optional[Callable[[int, int], None]]


def load_any(path, split: Optional[str] = None, point_interval: Optional[int] = None):
    """Load a file or folder of either kind; returns GroundTruth or Predictions."""
    source = os.fspath(path)
    if os.path.isdir(source):
        return open_ground_truth(source, split=split, point_interval=point_interval)
    if not os.path.exists(source):
        raise InputError("no such file or folder", source=source)
    fmt = file_format(source, "input")  # by its first bytes; the suffix is a hint
    if fmt == JSON:
        raise InputError("is a JSON file: the dataset's JSON ground truth is converted from its tree (give the "
                         "folder: the root, a split or a segment); a registered task's own file format is not "
                         "converted", source=source)
    if fmt == PARQUET:
        return read_parquet_file(source)
    data = restricted_load(source)
    if isinstance(data, dict) and "results" in data:
        return predictions_from_dict(data, source=source)
    return ground_truth_from_dict(data, source=source)


def convert(
    src,
    dst,
    *,
    keep_all_edges: bool = False,
    split: Optional[str] = None,
    point_interval: Optional[int] = None,
    progress: Progress = None,
) -> Tuple[str, int]:
    """Convert ``src`` to the format ``dst``'s suffix names.

    Submission pickle <-> Parquet; GT pickle, GT Parquet or JSON tree ->
    Parquet or pickle. The input is validated as ``score`` validates it.

    Returns
    -------
    (kind, frames) : (str, int)
        ``"predictions"`` or ``"ground_truth"``, and the number of frames.
    """
    out = os.fspath(dst)
    low = out.lower()
    if os.path.isdir(out):
        raise InputError("is a folder; name the output file (.parquet or .pkl)", source=out)
    if not low.endswith((".parquet", ".pq", ".pkl", ".pickle")):
        raise InputError("unknown output format: name a .parquet or .pkl file", source=out)
    refuse_inputs(out, [src])  # through links, ``..`` and hard links too
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        raise InputError(f"cannot write (the folder {folder[-100:]} does not exist)", source=out)
    data = load_any(src, split=split, point_interval=point_interval)
    kind = "predictions" if isinstance(data, Predictions) else "ground_truth"
    if low.endswith((".parquet", ".pq")):
        options: Dict[str, Any] = {"keep_all_edges": keep_all_edges} if kind == "predictions" else {}
        n = write_parquet_file(data, out, data.task, kind, dict(options, progress=progress))
    elif low.endswith((".pkl", ".pickle")):
        n = dump_predictions(data, out) if isinstance(data, Predictions) else dump_ground_truth(data, out)
        if progress:
            progress(n, n)
    else:
        raise InputError("unknown output format: name a .parquet or .pkl file", source=out)
    return kind, n

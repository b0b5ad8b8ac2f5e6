"""The official pickle formats, read with a restricted unpickler.

A submission pickle comes from someone else; plain ``pickle.load`` would run
whatever it names. :class:`RestrictedUnpickler` resolves only the handful of
numpy reconstructors and types that arrays and scalars need (under both the
``numpy.core`` names numpy 1.x writes and the ``numpy._core`` names numpy 2
writes); any other global is refused before anything in the file runs.
"""

from __future__ import annotations

import builtins
import functools
import importlib
import io
import os
import pickle
from typing import Any, Callable, Dict, Tuple, Union

import numpy as np

from ..errors import InputError
from ..frames.dataset import GroundTruth, Predictions, ground_truth_from_dict, predictions_from_dict
from ._atomic import AtomicFile

__all__ = ["RestrictedUnpickler", "restricted_load", "load_ground_truth", "load_predictions"]

PathLike = Union[str, "os.PathLike[str]"]


def _numpy_attr(suffix: str, name: str) -> Callable[[], Any]:
    """Resolve ``numpy._core.<suffix>.<name>`` (numpy 2) or ``numpy.core...`` (1.x)."""

    def resolve() -> Any:
        for base in ("numpy._core", "numpy.core"):
            try:
                module = importlib.import_module(f"{base}.{suffix}")
                return getattr(module, name)
            except (ImportError, AttributeError):
                continue
        raise pickle.UnpicklingError(f"numpy has no {suffix}.{name}")

    return resolve


_ALLOWED: Dict[Tuple[str, str], Callable[[], Any]] = {}
for _base in ("numpy.core", "numpy._core"):
    _ALLOWED[(f"{_base}.multiarray", "_reconstruct")] = _numpy_attr("multiarray", "_reconstruct")
    _ALLOWED[(f"{_base}.multiarray", "scalar")] = _numpy_attr("multiarray", "scalar")
    _ALLOWED[(f"{_base}.numeric", "_frombuffer")] = _numpy_attr("numeric", "_frombuffer")
_ALLOWED[("numpy", "ndarray")] = lambda: np.ndarray
_ALLOWED[("numpy", "dtype")] = lambda: np.dtype
for _name in ("set", "frozenset", "complex", "bytearray"):
    _ALLOWED[("builtins", _name)] = functools.partial(getattr, builtins, _name)


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that admits only builtins, numpy arrays, dtypes and scalars."""

    def find_class(self, module: str, name: str) -> Any:
        resolve = _ALLOWED.get((module, name))
        if resolve is None:
            raise pickle.UnpicklingError(
                f"refused to load {module}.{name}: the format holds only dicts, lists, numbers, "
                "strings and numpy arrays"
            )
        return resolve()


def restricted_load(path: PathLike) -> Any:
    """Read a pickle file with :class:`RestrictedUnpickler`.

    Raises
    ------
    InputError
        The file is missing, empty, truncated, not a pickle, or names
        anything beyond what the official formats need.
    """
    source = os.fspath(path)
    try:
        with open(source, "rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        raise InputError("no such file", source=source) from None
    except IsADirectoryError:
        raise InputError("is a folder, expected a pickle file", source=source) from None
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror or exc})", source=source) from None
    if not data:
        raise InputError("the file is empty", source=source)
    try:
        obj = RestrictedUnpickler(io.BytesIO(data)).load()
    except pickle.UnpicklingError as exc:
        raise InputError(f"not a loadable pickle: {exc}", source=source) from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            ImportError, OverflowError, MemoryError) as exc:
        msg = "the file is truncated" if isinstance(exc, EOFError) else f"not a valid pickle ({type(exc).__name__}: {exc})"
        raise InputError(msg, source=source) from None
    return obj


def load_ground_truth(path: PathLike) -> GroundTruth:
    """Load and validate an official GT collection pickle."""
    source = os.fspath(path)
    return ground_truth_from_dict(restricted_load(source), source=source)


def load_predictions(path: PathLike) -> Predictions:
    """Load and validate an official submission pickle."""
    source = os.fspath(path)
    return predictions_from_dict(restricted_load(source), source=source)


def frame_to_official(frame, predictions: bool) -> Dict[str, Any]:
    """A frame as the official per-frame dict (``annotation`` or ``predictions``)."""
    from ..frames.frame import RANK_DTYPE, narrowest_rank

    lanes = []
    for i, pts in enumerate(frame.lane_points):
        lane = {"id": frame.lane_ids[i] if frame.lane_ids else i, "points": pts}
        if predictions:
            lane["confidence"] = float(frame.lane_conf[i])
        lanes.append(lane)
    elements = []
    for j in range(frame.num_elements):
        te = {
            "id": frame.te_ids[j] if frame.te_ids else 10_000 + j,
            "category": frame.te_category[j] if frame.te_category else None,
            "attribute": int(frame.te_attr[j]),
            "points": frame.te_boxes[j].astype(RANK_DTYPE[int(frame.te_box_rank[j])]),
        }
        if predictions:
            te["confidence"] = float(frame.te_conf[j])
        elements.append(te)
    if predictions:
        lclc = frame.topology_lclc.astype(RANK_DTYPE[narrowest_rank(frame.topology_lclc)])
        lcte = frame.topology_lcte.astype(RANK_DTYPE[narrowest_rank(frame.topology_lcte)])
    else:
        lclc = frame.topology_lclc.astype(np.int8)
        lcte = frame.topology_lcte.astype(np.int8)
    return {"lane_centerline": lanes, "traffic_element": elements, "topology_lclc": lclc, "topology_lcte": lcte}


def dump_predictions(predictions: Predictions, path: PathLike) -> int:
    """Write predictions as an official submission pickle. Returns the frame count."""
    data = dict(predictions.metadata)
    data["results"] = {t: {"predictions": frame_to_official(f, True)} for t, f in predictions.frames.items()}
    _atomic_pickle(data, path)
    return len(predictions.frames)


def dump_ground_truth(ground_truth: GroundTruth, path: PathLike) -> int:
    """Write ground truth as an official collection pickle. Returns the frame count."""
    data = {
        t: {"segment_id": t[1], "timestamp": t[2], "annotation": frame_to_official(f, False)}
        for t, f in ground_truth.frames.items()
    }
    _atomic_pickle(data, path)
    return len(ground_truth.frames)


def _atomic_pickle(data: Any, path: PathLike) -> None:
    with AtomicFile(path) as fh:
        pickle.dump(data, fh, protocol=4)

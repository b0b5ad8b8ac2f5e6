"""olv2bench: the OpenLane-V2 lane-topology metrics, exact and fast.

>>> import olv2bench
>>> gt = olv2bench.open_ground_truth("data/OpenLane-V2/val/")   # doctest: +SKIP
>>> pred = olv2bench.open_predictions("preds.parquet")          # doctest: +SKIP
>>> result = olv2bench.evaluate(gt, pred, protocol="v1.0")                     # doctest: +SKIP
>>> result["OLS"]; print(result)                                 # doctest: +SKIP

The package follows its pipeline (``docs/architecture.md``): ``io`` (files ->
frames), ``frames`` (validation), ``metrics`` (one file per metric: ``det``,
``top``, ``ols``), ``result``, then ``cli`` and ``leaderboard``.
"""

from typing import TYPE_CHECKING as _TYPE_CHECKING
from typing import Any as _Any
from typing import Callable as _Callable
from typing import List as _List

from ._version import __version__

if _TYPE_CHECKING:  # the names, for type checkers; at run time each is imported on first use (__getattr__)
    from .config import EvalConfig, LaneSegmentMetric, Metric, Protocol, Task, TieOrder
    from .errors import InputError
    from .evaluator import Evaluator, OLV2BenchWarning, evaluate, evaluate_protocols
    from .frames.dataset import GroundTruth, Predictions
    from .io import open_ground_truth, open_predictions, write_ground_truth, write_predictions
    from .io.parquet_io import PredictionWriter
    from .result import Result

#: The deprecated names still importable (with a DeprecationWarning), for one release; not in ``__all__``.
_DEPRECATED = ("load_ground_truth", "load_predictions")
#: Where each public name lives. They are imported on first use, so that ``import olv2bench`` is cheap and the
#: command line can start the pickle decoder's process before numpy is loaded (:mod:`olv2bench.zygote`).
_HOME = {
    "open_ground_truth": "io", "open_predictions": "io", "write_predictions": "io", "write_ground_truth": "io",
    "PredictionWriter": "io.parquet_io",
    "evaluate": "evaluator", "evaluate_protocols": "evaluator", "Evaluator": "evaluator",
    "OLV2BenchWarning": "evaluator",
    "Result": "result",
    "EvalConfig": "config", "Metric": "config", "LaneSegmentMetric": "config", "Task": "config",
    "Protocol": "config", "TieOrder": "config",
    "GroundTruth": "frames.dataset", "Predictions": "frames.dataset",
    "InputError": "errors",
}


def _deprecated(old: str, new: str, target: _Callable[..., _Any]) -> _Callable[..., _Any]:
    import functools
    import warnings

    @functools.wraps(target)
    def alias(*args: _Any, **kwargs: _Any) -> _Any:
        warnings.warn(f"olv2bench.{old} is deprecated; use olv2bench.{new}", DeprecationWarning, stacklevel=2)
        return target(*args, **kwargs)

    alias.__doc__ = f"Deprecated alias (removed in the next release): use :func:`olv2bench.{new}`."
    return alias


def __getattr__(name: str) -> _Any:
    home = _HOME.get(name)
    if home is not None:
        import importlib

        value = getattr(importlib.import_module(f"{__name__}.{home}"), name)
        globals()[name] = value  # imported once
        return value
    if name in _DEPRECATED:
        # The pickle-only readers of 0.1: kept (reading pickles whatever their suffix) for one release.
        from .io import pickle_io

        return _deprecated(name, name.replace("load_", "open_"), getattr(pickle_io, name))
    raise AttributeError(f"module 'olv2bench' has no attribute {name!r}")


__all__ = [
    "__version__",
    "open_ground_truth",
    "open_predictions",
    "write_predictions",
    "write_ground_truth",
    "PredictionWriter",
    "evaluate",
    "evaluate_protocols",
    "Evaluator",
    "Result",
    "EvalConfig",
    "Metric",
    "LaneSegmentMetric",
    "Task",
    "Protocol",
    "TieOrder",
    "GroundTruth",
    "Predictions",
    "InputError",
    "OLV2BenchWarning",
]


def __dir__() -> _List[str]:
    """The module's names with the public ones imported on first use (the deprecated ones left out)."""
    return sorted(set(globals()) | set(_HOME))

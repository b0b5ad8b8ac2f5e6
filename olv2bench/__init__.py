"""olv2bench: the OpenLane-V2 lane-topology metrics, exact and fast.

>>> import olv2bench
>>> gt = olv2bench.load_ground_truth("gt.pkl")          # doctest: +SKIP
>>> pred = olv2bench.load_predictions("pred.pkl")       # doctest: +SKIP
>>> olv2bench.evaluate(gt, pred, protocol="v1.0")["OLS"]  # doctest: +SKIP
"""

from ._version import __version__
from .config import EvalConfig, Metric, Protocol, TieOrder
from .errors import InputError
from .evaluator import Evaluator, OLV2BenchWarning, evaluate, evaluate_protocols
from .frames.dataset import GroundTruth, Predictions
from .io import load_ground_truth, load_predictions, open_ground_truth, open_predictions
from .result import Result


def __getattr__(name):
    # The Parquet writers need pyarrow; import them only when asked for.
    if name in ("PredictionWriter", "write_predictions", "write_ground_truth"):
        from .io import parquet_io

        return getattr(parquet_io, name)
    raise AttributeError(f"module 'olv2bench' has no attribute {name!r}")


__all__ = [
    "__version__",
    "open_ground_truth",
    "open_predictions",
    "PredictionWriter",
    "write_predictions",
    "write_ground_truth",
    "load_ground_truth",
    "load_predictions",
    "evaluate",
    "evaluate_protocols",
    "Evaluator",
    "Result",
    "EvalConfig",
    "Metric",
    "Protocol",
    "TieOrder",
    "GroundTruth",
    "Predictions",
    "InputError",
    "OLV2BenchWarning",
]

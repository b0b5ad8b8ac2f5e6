"""The result of an evaluation: numbers, protocol, configuration, provenance."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any, Dict, Iterable, Mapping, Optional, Sequence, Tuple, Union

from .config import EvalConfig
from .constants import Metric

__all__ = ["Result", "GroundTruthIdentity", "tokens_digest"]


def tokens_digest(tokens: Iterable[Sequence[str]]) -> str:
    """SHA-256 (hex) of the sorted frame tokens: the same set of frames gives the same digest, whatever the order."""
    canonical = json.dumps(sorted([str(t) for t in tok] for tok in tokens), separators=(",", ":"))
    return hashlib.sha256(canonical.encode("utf-8", "surrogatepass")).hexdigest()


@dataclasses.dataclass(frozen=True)
class GroundTruthIdentity:
    """Which ground truth a result was scored on, so that two results can be told comparable.

    Attributes
    ----------
    frames : int
        Number of scored frames.
    tokens_sha256 : str
        :func:`tokens_digest` of the scored frames' tokens.
    splits : tuple of str
        The splits the tokens name, sorted.
    point_interval : int or None
        The lane-point subsampling applied when the GT was read from the
        dataset's JSON tree; None when the GT file stores its points as they
        are scored (pickle, Parquet) or when the evaluator was fed frames.
    """

    frames: int
    tokens_sha256: str
    splits: Tuple[str, ...]
    point_interval: Optional[int] = None

    @classmethod
    def of(cls, tokens: Sequence[Sequence[str]], point_interval: Optional[int] = None) -> "GroundTruthIdentity":
        """The identity of the frames ``tokens`` (each ``(split, segment_id, timestamp)``)."""
        return cls(
            frames=len(tokens),
            tokens_sha256=tokens_digest(tokens),
            splits=tuple(sorted({str(t[0]) for t in tokens})),
            point_interval=point_interval,
        )

    def to_dict(self) -> Dict[str, Any]:
        return {
            "frames": self.frames,
            "tokens_sha256": self.tokens_sha256,
            "splits": list(self.splits),
            "point_interval": self.point_interval,
        }


@dataclasses.dataclass(frozen=True)
class Result:
    """Scores of one evaluation under one protocol.

    ``result["OLS"]`` (or ``result[Metric.OLS]``) gives one of the five numbers;
    the details are attributes (``result.lane_ap``, ``result.counts``, ...);
    :meth:`to_dict` and :meth:`to_json` give everything, with the protocol and
    configuration that produced it; ``str(result)`` is the human table that
    ``olv2bench score`` prints.

    Attributes
    ----------
    config : EvalConfig
    metrics : dict of str to float
        ``DET_l``, ``DET_t``, ``TOP_ll``, ``TOP_lt``, ``OLS``.
    lane_ap : dict of str to float
        AP at each lane threshold (``"1m"``, ``"2m"``, ``"3m"``).
    attribute_ap : dict
        Per traffic-element attribute: AP, GT and predicted counts and whether
        it is vacuous (absent from both sides, so scored 1).
    counts : dict of str to int
        Frames, GT and predicted lanes and traffic elements.
    ties : dict of str to int
        How many confidences tie with another (tie order can move a number
        only where these are non-zero).
    top_vertices : dict of str to int
        How many per-vertex APs each TOP term averages.
    warnings : tuple of str
    submission : dict
        Metadata of the submission (method, authors, ...), where known.
    version : str
        olv2bench version.
    ground_truth : GroundTruthIdentity or None
        The frames scored (count, token digest, splits, point interval).
    """

    config: EvalConfig
    metrics: Mapping[str, float]
    lane_ap: Mapping[str, float]
    attribute_ap: Mapping[str, Mapping[str, Any]]
    counts: Mapping[str, int]
    ties: Mapping[str, int]
    top_vertices: Mapping[str, int]
    warnings: Tuple[str, ...] = ()
    submission: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    version: str = ""
    ground_truth: Optional[GroundTruthIdentity] = None

    @property
    def protocol(self) -> str:
        return self.config.protocol.value

    def __getitem__(self, name: Union[str, Metric]) -> float:
        try:
            key = Metric(name).value
        except ValueError:
            details = [f.name for f in dataclasses.fields(self) if f.name != "metrics"] + ["protocol"]
            raise KeyError(
                f"{name!r} is not a metric: expected one of {', '.join(m.value for m in Metric)}; "
                f"the details are attributes: {', '.join('result.' + d for d in details)}"
            ) from None
        return self.metrics[key]

    def keys(self) -> Tuple[str, ...]:
        """The five metric names (so that ``dict(result)`` gives the five numbers)."""
        return tuple(m.value for m in Metric)

    def __str__(self) -> str:
        from .cli.table import format_table  # TODO(arch): moves below cli once the table's other edits are merged

        return format_table([self])

    def to_dict(self) -> Dict[str, Any]:
        """A JSON-ready dict: the five numbers at the top, then the details."""
        out: Dict[str, Any] = {"protocol": self.protocol}
        out.update({m.value: float(self.metrics[m.value]) for m in Metric})
        out.update(
            {
                "lane_ap": dict(self.lane_ap),
                "attribute_ap": {k: dict(v) for k, v in self.attribute_ap.items()},
                "counts": dict(self.counts),
                "ties": dict(self.ties),
                "top_vertices": dict(self.top_vertices),
                "config": self.config.to_dict(),
                "ground_truth": self.ground_truth.to_dict() if self.ground_truth is not None else None,
                "warnings": list(self.warnings),
                "submission": to_jsonable(self.submission),
                "olv2bench_version": self.version,
            }
        )
        return out

    def to_json(self, indent: Optional[int] = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent, sort_keys=False)


def to_jsonable(value: Any) -> Any:
    """``value`` with numpy scalars made Python numbers and anything else unknown made a string."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    try:
        return value.item()  # numpy scalars
    except (AttributeError, ValueError):
        return str(value)

"""Whole collections of frames: ground truth and a prediction set."""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Mapping, Optional

from .errors import InputError
from .frames import Frame, Token, as_token, gt_frame, pred_frame

__all__ = ["GroundTruth", "Predictions", "ground_truth_from_dict", "predictions_from_dict"]

#: Submission fields other than ``results`` that the official format carries.
METADATA_KEYS = ("method", "e-mail", "institution / company", "country / region", "authors")


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """Validated GT frames in evaluation order.

    Attributes
    ----------
    frames : dict of token to Frame
        In the order of the source (the evaluation order).
    source : str
    """

    frames: Dict[Token, Frame]
    source: str = "<ground truth>"

    def __len__(self) -> int:
        return len(self.frames)


@dataclasses.dataclass(frozen=True)
class Predictions:
    """Validated predicted frames and the submission's metadata."""

    frames: Dict[Token, Frame]
    metadata: Dict[str, Any] = dataclasses.field(default_factory=dict)
    source: str = "<predictions>"

    def __len__(self) -> int:
        return len(self.frames)


def ground_truth_from_dict(data: Any, source: str = "<ground truth>") -> GroundTruth:
    """Validate the official GT collection ``{token: {..., "annotation": {...}}}``."""
    if not isinstance(data, Mapping):
        raise InputError(f"expected a dict of frames, got {type(data).__name__}", source=source)
    frames: Dict[Token, Frame] = {}
    for raw_token, entry in data.items():
        token = as_token(raw_token, source=source)
        if not isinstance(entry, Mapping) or "annotation" not in entry:
            raise InputError("expected a dict with an 'annotation' entry", source=source, token=token)
        try:
            frames[token] = gt_frame(token, entry["annotation"])
        except InputError as err:
            raise err.located(source=source) from None
    return GroundTruth(frames=frames, source=source)


def predictions_from_dict(data: Any, source: str = "<predictions>") -> Predictions:
    """Validate the official submission ``{"method": ..., "results": {token: {"predictions": {...}}}}``."""
    if not isinstance(data, Mapping):
        raise InputError(f"expected a submission dict, got {type(data).__name__}", source=source)
    if "results" not in data:
        raise InputError("missing the 'results' entry of a submission", source=source, field="results")
    results = data["results"]
    if not isinstance(results, Mapping):
        raise InputError(f"expected a dict of frames, got {type(results).__name__}", source=source, field="results")
    frames: Dict[Token, Frame] = {}
    for raw_token, entry in results.items():
        token = as_token(raw_token, source=source)
        if not isinstance(entry, Mapping) or "predictions" not in entry:
            raise InputError("expected a dict with a 'predictions' entry", source=source, token=token)
        try:
            frames[token] = pred_frame(token, entry["predictions"])
        except InputError as err:
            raise err.located(source=source) from None
    metadata = {k: v for k, v in data.items() if k != "results"}
    return Predictions(frames=frames, metadata=metadata, source=source)

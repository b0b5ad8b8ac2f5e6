"""Frame pairing: the ground truth's frames side by side with their predictions, by token.

:func:`pair_frames` checks the two sets of frames (the same task; predicted
frames the ground truth lacks; ground-truth frames without a prediction) and
gives the pairs in the ground truth's order, a missing prediction replaced by
the task's empty frame. ``gt_frames_only`` and ``allow_missing_frames`` say
which differences are scored rather than refused; each one scored is warned
about (:class:`~olv2bench.errors.OLV2BenchWarning`).
"""

from __future__ import annotations

import warnings
from typing import Any, List, Sequence, Tuple

from ..errors import InputError, OLV2BenchWarning, clip
from .dataset import GroundTruth, Predictions
from .frame import Token
from .selection import MAX_SHOWN
from .tasks import frame_spec

__all__ = ["pair_frames", "frame_pairs"]


def _some(tokens: Sequence[Token]) -> str:
    """The first few of ``tokens``, as a message names them."""
    return ", ".join(clip("/".join(t), 60) for t in tokens[:MAX_SHOWN])


def frame_pairs(
    gt: GroundTruth, pred: Predictions, allow_missing_frames: bool = False, gt_frames_only: bool = False
) -> Tuple[List[Tuple[Any, Any]], List[str]]:
    """The pairs of :func:`pair_frames` and the notes to warn about (the caller warns, and records them).

    Raises
    ------
    InputError
        As :func:`pair_frames`.
    """
    if not pred.is_of(gt.task):
        raise InputError(
            f"the predictions are of the {pred.task} task but the ground truth ({clip(gt.source)}) is of the "
            f"{gt.task} task",
            source=pred.source,
        )
    notes = []
    extra = [t for t in pred.frames if t not in gt.frames]
    # Ground truth cut to a frame list (frames_sha256) may hold the frames it leaves out: the message says which.
    listed = gt.frames_sha256 is not None
    where = (f"among the {len(gt.frames)} frame(s) of the frame list the ground truth ({clip(gt.source)}) was cut to"
             if listed else f"in the ground truth ({clip(gt.source)})")
    if extra and not gt_frames_only:
        raise InputError(
            f"{len(extra)} predicted frame(s) are not {where}, e.g. {_some(extra)}"
            " (use {option} to score the ground truth's frames only)",
            source=pred.source,
            option="gt_frames_only=True",
        )
    if extra:
        notes.append(
            f"{clip(pred.source)}: left out {len(extra)} of {len(pred.frames)} predicted frame(s) that are not "
            + (f"among the listed frames; scored the {len(gt.frames)} listed frame(s) only" if listed
               else f"in the ground truth; scored its {len(gt.frames)} frame(s) only")
        )
    missing = [t for t in gt.frames if t not in pred.frames]
    if missing and not allow_missing_frames:
        raise InputError(
            f"{len(missing)} of {len(gt.frames)} ground-truth frame(s) have no prediction, e.g. {_some(missing)}"
            " (use {option} to score them as empty)",
            source=pred.source,
            option="allow_missing_frames=True",
        )
    if missing:
        notes.append(
            f"{clip(pred.source)}: {len(missing)} of {len(gt.frames)} frames have no prediction and are scored as empty"
        )
    empty = frame_spec(gt.task).empty_pred_frame
    pairs = []
    for token, g in gt.frames.items():
        p = pred.frames.get(token)
        pairs.append((g, p if p is not None else empty(token)))
    return pairs, notes


def pair_frames(
    gt: GroundTruth, pred: Predictions, allow_missing_frames: bool = False, gt_frames_only: bool = False
) -> List[Tuple[Any, Any]]:
    """GT and predicted frames side by side, in GT order, after checking the sets.

    Parameters
    ----------
    gt : GroundTruth
    pred : Predictions
    allow_missing_frames : bool
        Pair GT frames without a prediction with an empty prediction (warns).
    gt_frames_only : bool
        Leave out predicted frames the GT does not have (warns with the count).

    Raises
    ------
    InputError
        GT and predictions of different tasks; predictions for frames the GT
        does not have (unless ``gt_frames_only``); frames without a prediction
        (unless ``allow_missing_frames``).
    """
    pairs, notes = frame_pairs(gt, pred, allow_missing_frames, gt_frames_only)
    for note in notes:
        warnings.warn(note, OLV2BenchWarning, stacklevel=2)
    return pairs

"""The body shared by the kit-compatible calls of :mod:`olv2bench.compat`.

Each call reads its inputs as the kit does (the dicts, or paths), scores them
with the public engine (:func:`olv2bench.evaluate`, with its breakdowns where
asked) and returns the result in the kit's own dict: its section and key
names, its key order, and the numpy scalar type the kit returns for each
value (see :func:`kit_type_of_top`).
"""

from __future__ import annotations

import os
import sys
from typing import IO, Any, Callable, Dict, Mapping, Optional, Tuple, Union

import numpy as np

from ..config import FRAME_PARTS, Breakdowns, EvalConfig
from ..constants import Metric, Protocol, Task
from ..errors import InputError, quote
from ..evaluator import evaluate as _engine_evaluate
from ..frames.dataset import GroundTruth, ground_truth_from_dict
from ..io.pickle_write import official_writer
from ..metrics.top import combine_top
from ..result import Result
from ..tasks import task_spec

__all__ = ["kit_metrics", "kit_breakdown", "format_metric", "dummy_submission", "FSCORE_SECTION"]

#: The kit's name of the F-score section (its score sections' names come from :meth:`Result.to_kit_dict`).
FSCORE_SECTION = "F-Score for 3D Lane"
#: The kit's key of the combined score inside a section.
SCORE_KEY = "score"
#: The suffixes the breakdown calls of SMERF's fork give each part's keys, by breakdown.
_SUFFIX = {name: "_" + name for parts in FRAME_PARTS.values() for name in parts}
#: The kit's progress label (its tqdm ``desc``).
_PROGRESS_LABEL = "calculating distances:"


def _say(stream: Optional[IO[str]], text: str) -> None:
    """Write ``text`` to ``stream`` (stderr) if it can take it: a closed or missing stderr never costs a result."""
    if stream is None:  # no stderr (``2>&-``, pythonw): there is nowhere to say it
        return
    try:
        stream.write(text)
        stream.flush()
    except (OSError, ValueError):  # a broken pipe, a closed file
        pass


class _StderrProgress:
    """``progress(done, total)`` drawn on stderr: a line redrawn in place on a terminal, one line at the end elsewhere."""

    def __init__(self, stream: Optional[IO[str]] = None) -> None:
        self._stream = sys.stderr if stream is None else stream
        try:
            self._tty = bool(getattr(self._stream, "isatty", lambda: False)())
        except (OSError, ValueError):
            self._tty = False
        self._last: Optional[Tuple[int, int]] = None

    def __call__(self, done: int, total: int) -> None:
        self._last = (done, total)
        if self._tty:
            _say(self._stream, f"\r{_PROGRESS_LABEL} {done}/{total}")

    def close(self) -> None:
        if self._last is None:
            return
        done, total = self._last
        _say(self._stream, ("\r" if self._tty else "") + f"{_PROGRESS_LABEL} {done}/{total}\n")


def _ground_truth(ground_truth: Any, task: Task) -> GroundTruth:
    """The ground truth as the engine takes it: read once, so that a dummy evaluation can use its frames too."""
    if isinstance(ground_truth, GroundTruth):
        return ground_truth
    if isinstance(ground_truth, (str, os.PathLike)):
        from ..io import open_ground_truth

        return open_ground_truth(ground_truth, task=task.value)
    return ground_truth_from_dict(ground_truth, source="ground_truth", task=task.value)


def dummy_submission(gt: GroundTruth) -> Dict[str, Any]:
    """The kit's dummy evaluation input: every GT frame as its own prediction.

    As the kit builds it for ``predictions=None``: each GT lane (lane
    segment, area) and traffic element is predicted with confidence
    ``numpy.float32(1)``, and the GT topology matrices are the predicted edge
    confidences. Unlike the kit, the GT is not modified; the predictions'
    ids are numbered afresh (ids are never scored, and a submission needs
    them distinct across lanes and elements).
    """
    to_official = official_writer(gt.task)
    results: Dict[Any, Any] = {}
    for token, frame in gt.frames.items():
        annotation = to_official(frame, False)
        prediction: Dict[str, Any] = {}
        next_id = 0
        for key, value in annotation.items():
            if isinstance(value, list):
                items = []
                for item in value:
                    items.append({**item, "id": next_id, "confidence": np.float32(1)})
                    next_id += 1
                prediction[key] = items
            else:
                prediction[key] = value
        results[token] = {"predictions": prediction}
    return {"method": "dummy", "results": results}


def _score(
    ground_truth: Any,
    predictions: Any,
    protocol: Protocol,
    task: Task,
    verbose: bool,
    *,
    breakdowns: Optional[str] = None,
    close_far_x_m: Optional[float] = None,
    f_score: bool = True,
) -> Result:
    gt = _ground_truth(ground_truth, task)
    if predictions is None:
        if verbose:
            _say(sys.stderr, "Dummy evaluation on ground truth.\n")
        predictions = dummy_submission(gt)
    progress = _StderrProgress() if verbose else None
    try:
        return _engine_evaluate(
            gt,
            predictions,
            protocol,
            config=EvalConfig(f_score=f_score),
            gt_frames_only=True,  # the kit scores the GT's frames and ignores other predicted frames
            progress=progress,
            breakdowns=breakdowns,
            close_far_x_m=close_far_x_m,
            task=task.value,
        )
    except InputError as err:
        if err.option is None:
            raise
        # The kit's signature has no such argument: point to the engine's call, which has it.
        raise InputError(err.message.replace("{option}", f"olv2bench.evaluate(..., {err.option})"),
                         source=err.source, token=err.token, field=err.field) from None
    finally:
        if progress is not None:
            progress.close()


def kit_type_of_top(result: Result) -> Dict[str, Callable[[float], Any]]:
    """The numpy type the kit returns for each TOP term of ``result`` (numpy 1.2x, the kit's pin).

    A TOP term is the mean of per-vertex APs; the kit returns the constants
    0 and 1 as ``numpy.float32`` and every ranked AP as a ``numpy.float64``,
    so its mean is a float64 where any per-vertex AP was ranked, and a
    float32 otherwise (also where no frame has GT topology of the kind: the
    kit v2.1 returns ``numpy.float32(0)`` there).
    """
    ll, lt = combine_top(result.evidence, result.config.protocol)
    return {
        Metric.TOP_LL.value: np.float64 if ll.nontrivial else np.float32,
        Metric.TOP_LT.value: np.float64 if lt.nontrivial else np.float32,
    }


def _section(result: Result, suffix: str = "") -> Tuple[str, Dict[str, Any]]:
    """The kit's score section of ``result``: its name and its entries, in the kit's order and types.

    The kit's order is the terms, then ``score``. DET terms are
    ``numpy.float32`` (means of float32 APs); TOP terms as
    :func:`kit_type_of_top` says; ``score`` is a float64 unless both TOP
    terms are float32 (numpy promotes the mean of the four or five terms).
    """
    name, values = next(iter(result.to_kit_dict().items()))  # the score section comes first
    top_types = kit_type_of_top(result)
    out: Dict[str, Any] = {}
    for key, value in values.items():
        if key != SCORE_KEY:
            out[key + suffix] = top_types.get(key, np.float32)(value)
    all_float32 = all(t is np.float32 for t in top_types.values())
    out[SCORE_KEY + suffix] = (np.float32 if all_float32 else np.float64)(values[SCORE_KEY])
    return name, out


def kit_metrics(
    ground_truth: Any, predictions: Any, protocol: Union[str, Protocol], task: Union[str, Task], verbose: bool
) -> Dict[str, Dict[str, Any]]:
    """The kit's ``evaluate`` of ``task`` under ``protocol``: ``{section: {term: value, ..., "score": value}}``.

    The centerline task adds ``{"F-Score for 3D Lane": {"score": numpy.float64}}``
    (empty where SciPy is missing: the F-score is then not computed).
    """
    proto, kind = Protocol(protocol), Task(task)
    result = _score(ground_truth, predictions, proto, kind, verbose)
    name, section = _section(result)
    out: Dict[str, Dict[str, Any]] = {name: section}
    if task_spec(kind).f_score:
        out[FSCORE_SECTION] = {} if result.f_score is None else {SCORE_KEY: np.float64(result.f_score)}
    return out


def kit_breakdown(
    ground_truth: Any,
    predictions: Any,
    protocol: Union[str, Protocol],
    task: Union[str, Task],
    verbose: bool,
    breakdown: str,
    close_far_x_m: Any = None,
) -> Dict[str, Dict[str, Any]]:
    """SMERF's ``evaluate_by_distance`` (``breakdown="close_far"``) or ``evaluate_by_intersection``.

    ``{section: {"DET_l_close", ..., "score_close", "DET_l_far", ..., "score_far"}, "F-Score for 3D Lane": {}}``
    (``_intersection`` and ``_non_intersection`` for the other): each part
    scored on its own, in the fork's key order; the fork computes no F-score
    here and leaves its section empty. ``close_far_x_m`` is the fork's
    ``dist_thresh`` (close/far only; it must be given for that breakdown).

    Raises
    ------
    ValueError
        ``close_far_x_m`` is not a finite number >= 0 (the message names ``dist_thresh``).
    """
    proto, kind = Protocol(protocol), Task(task)
    if breakdown == "close_far":
        try:  # the limit's rule is the engine's (Breakdowns); the message names the kit's argument
            close_far_x_m = Breakdowns(close_far=True, close_far_x_m=close_far_x_m).close_far_x_m
        except (TypeError, ValueError):
            raise ValueError(f"dist_thresh must be a finite number >= 0 (metres), got {quote(close_far_x_m)}") from None
    result = _score(ground_truth, predictions, proto, kind, verbose, breakdowns=breakdown,
                    close_far_x_m=close_far_x_m, f_score=False)
    name = ""
    section: Dict[str, Any] = {}
    for part in FRAME_PARTS[breakdown]:
        name, entries = _section(result.breakdowns[part], _SUFFIX[part])
        section.update(entries)
    return {name: section, FSCORE_SECTION: {}}


def format_metric(metric: Mapping[str, Mapping[str, Any]], file: Optional[IO[str]] = None) -> None:
    """Print a result dict of the kit's calls as the kit's ``openlanev2.utils.format_metric`` does.

    One line ``<section> - <score>`` a section that has a ``score``, then
    ``    <key> - <value>`` for each of its other entries. This is the layout
    of SMERF's fork, which equals the kit's on every dict the kit's own
    ``evaluate`` returns and also prints the breakdown dicts (whose sections
    have no ``score`` entry, and on which the kit's version raises
    ``KeyError``).

    Parameters
    ----------
    metric : dict of str to dict
        What a call of :mod:`olv2bench.compat` (or of the kit) returned.
    file : file-like, optional
        Where to print (default: standard output, as the kit).
    """
    stream = sys.stdout if file is None else file
    for section, entries in metric.items():
        if SCORE_KEY in entries:
            print(f"{section} - {entries[SCORE_KEY]}", file=stream)
        for key, value in entries.items():
            if key != SCORE_KEY:
                print(f"    {key} - {value}", file=stream)

"""olv2bench's Parquet format for predictions and ground truth (see ``docs/format.md``).

One row a frame; lanes, traffic elements and topology edges are list
columns. Numbers are stored in the narrowest float type that holds every
value of the column exactly, with each lane's and each box's given precision
kept beside it, so a round trip changes no number that the metrics read.
Topology is stored sparsely as edges; for predictions only edges with
confidence > 0.5 by default, since no other entry can change TOP_ll or TOP_lt.
"""

from __future__ import annotations

import json
import os
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..constants import EDGE_CONFIDENCE_THRESHOLD, INT64_MAX, INT64_MIN
from ..errors import InputError
from ..frames.checks import (
    MIN_POINTS_GT,
    MIN_POINTS_PRED,
    attribute_problem,
    box_problem,
    edge_problem,
    finite_problem,
    lane_problem,
    topology_problem,
)
from ..frames.dataset import FrameMeta, GroundTruth, Predictions, submission_metadata
from ..frames.fields import RANK_DTYPE, TrafficElements
from ..frames.frame import Edges, Frame, Token, as_token, narrowest_rank, pred_frame
from ..frames.polylines import Polylines
from ..frames.rules import warn_out_of_range
from ..frames.tasks import claimant, spec_of_frame
from ..jsonable import to_jsonable
from ._atomic import AtomicFile, os_error
from .parquet_common import (
    BITS_OF_RANK,
    META_COLUMNS,
    META_EDGES,
    META_FORMAT,
    META_KIND,
    META_SUBMISSION,
    META_VERSION,
    RANK_LUT,
    WRITE_OPTIONS,
    check_source,
    checked_row_groups,
    compatible_type,
    decode_budget,
    fixed_list_values,
    meta_columns,
    meta_text,
    numpy_of,
    open_checked,
    pyarrow_modules,
    pylist,
    read_meta_columns,
    read_submission,
    short_error,
    shown_text,
    validity,
)

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "PredictionWriter",
    "write_predictions",
    "write_ground_truth",
    "read_predictions",
    "read_ground_truth",
]

FORMAT_NAME = "olv2bench-frames"
FORMAT_VERSION = "3"
#: Versions this reader accepts; version 1 files have no ``lane_intersection`` column, versions 1 and 2 no
#: ``source`` / ``source_id`` columns (the frames' ``meta_data``).
READ_VERSIONS = ("1", "2", "3")
#: Columns that a file may lack (then the frames have no intersection flags, or no source and log).
_OPTIONAL_COLUMNS = ("lane_intersection", "source", "source_id")

_EDGE_THRESHOLD = EDGE_CONFIDENCE_THRESHOLD






def _float_type(pa, rank: int):
    return {0: pa.float16(), 1: pa.float32(), 2: pa.float64()}[rank]


#: Column kinds besides the float columns: rank 0 is the narrow type, 1 the string fallback.
_ID_TYPES = ("int64", "string")
_CATEGORY_TYPES = ("int16", "string")


def _schema(pa, kind: str, ranks: Mapping[str, int]):
    """The Arrow schema for column types ``ranks`` (float columns 0..2; ids and category 0..1)."""
    f = lambda name: _float_type(pa, ranks[name])  # noqa: E731
    ident = lambda name: pa.int64() if ranks.get(name, 0) == 0 else pa.string()  # noqa: E731
    fields = [
        pa.field("split", pa.string(), nullable=False),
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("timestamp", pa.string(), nullable=False),
        pa.field("lane_id", pa.list_(ident("lane_id"))),
        pa.field("lane_points", pa.list_(pa.list_(f("lane_points")))),
        pa.field("lane_points_bits", pa.list_(pa.uint8())),
    ]
    if kind == "ground_truth":
        # A null list: some lane of the frame carried no flag.
        fields.append(pa.field("lane_intersection", pa.list_(pa.bool_())))
    if kind == "predictions":
        fields.append(pa.field("lane_confidence", pa.list_(f("lane_confidence"))))
    fields += [
        pa.field("te_id", pa.list_(ident("te_id"))),
        pa.field("te_category", pa.list_(pa.int16() if ranks.get("te_category", 0) == 0 else pa.string())),
        pa.field("te_attribute", pa.list_(pa.int8())),
        pa.field("te_box", pa.list_(pa.list_(f("te_box"), 4))),
        pa.field("te_box_bits", pa.list_(pa.uint8())),
    ]
    if kind == "predictions":
        fields.append(pa.field("te_confidence", pa.list_(f("te_confidence"))))
    fields += [
        pa.field("lclc_from", pa.list_(pa.int32())),
        pa.field("lclc_to", pa.list_(pa.int32())),
        pa.field("lcte_lane", pa.list_(pa.int32())),
        pa.field("lcte_element", pa.list_(pa.int32())),
    ]
    if kind == "predictions":
        fields += [
            pa.field("lclc_confidence", pa.list_(f("lclc_confidence"))),
            pa.field("lcte_confidence", pa.list_(f("lcte_confidence"))),
        ]
    else:
        fields += [pa.field(name, pa.string()) for name in META_COLUMNS]
    return pa.schema(fields)


_FLOAT_COLUMNS = {
    "ground_truth": ("lane_points", "te_box"),
    "predictions": ("lane_points", "te_box", "lane_confidence", "te_confidence", "lclc_confidence", "lcte_confidence"),
}
_OTHER_COLUMNS = ("lane_id", "te_id", "te_category")


def _edges(mat: np.ndarray, predictions: bool, keep_all: bool) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    if predictions and not keep_all:
        sel = mat > _EDGE_THRESHOLD
    elif predictions:
        sel = mat != 0
    else:
        sel = mat == 1
    a, b = np.nonzero(sel)
    return a.astype(np.int32), b.astype(np.int32), mat[a, b]


_INT64 = (INT64_MIN, INT64_MAX)
_INT16 = (-(2**15), 2**15 - 1)


def _int_kind(values: Iterable[Any], bounds: Tuple[int, int], none_ok: bool) -> int:
    """0 if every value is an integer within ``bounds`` (or None, where allowed), else 1 (strings)."""
    lo, hi = bounds
    for v in values:
        if v is None and none_ok:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= int(v) <= hi:
            return 1
    return 0


def _encode(frames: Sequence[Frame], kind: str, keep_all_edges: bool,
            meta: Optional[Mapping[Token, FrameMeta]] = None) -> Dict[str, list]:
    """Columns (as Python/numpy lists) of a batch of frames (ground truth: with their ``meta``, where known)."""
    pred = kind == "predictions"
    cols: Dict[str, list] = {k: [] for k in (
        "split", "segment_id", "timestamp", "lane_id", "lane_points", "lane_points_bits", "lane_confidence", "lane_intersection",
        "te_id", "te_category", "te_attribute", "te_box", "te_box_bits", "te_confidence",
        "lclc_from", "lclc_to", "lclc_confidence", "lcte_lane", "lcte_element", "lcte_confidence")}
    for fr in frames:
        cols["split"].append(fr.token[0])
        cols["segment_id"].append(fr.token[1])
        cols["timestamp"].append(fr.token[2])
        cols["lane_id"].append(list(fr.lane_ids))
        o = fr.lanes.offsets
        flat = fr.lanes.xyz.astype(np.float64).reshape(-1)
        cols["lane_points"].append([flat[3 * o[i] : 3 * o[i + 1]] for i in range(fr.num_lanes)])
        cols["lane_points_bits"].append([BITS_OF_RANK[int(r)] for r in fr.lanes.rank])
        cols["te_id"].append(list(fr.elements.ids))
        cols["te_category"].append(list(fr.elements.category))
        attrs = np.asarray(fr.elements.attr)
        if len(attrs) and (attrs.min() < -128 or attrs.max() > 127):  # the column is int8: never wrap a code
            raise InputError(f"a traffic-element attribute code ({int(attrs[(attrs < -128) | (attrs > 127)][0])}) does "
                             "not fit this format's int8 column", token=fr.token)
        cols["te_attribute"].append(attrs.astype(np.int8))
        cols["te_box"].append(list(fr.elements.boxes.reshape(-1, 4)))
        cols["te_box_bits"].append([BITS_OF_RANK[int(r)] for r in fr.elements.box_rank])
        a, b, c = _edges(fr.topology_ll, pred, keep_all_edges)
        cols["lclc_from"].append(a)
        cols["lclc_to"].append(b)
        a2, b2, c2 = _edges(fr.topology_lt, pred, keep_all_edges)
        cols["lcte_lane"].append(a2)
        cols["lcte_element"].append(b2)
        if not pred:
            flags = fr.lane_intersection
            cols["lane_intersection"].append(None if flags is None else flags.tolist())
        if pred:
            cols["lane_confidence"].append(fr.lane_conf)
            cols["te_confidence"].append(fr.elements.conf)
            cols["lclc_confidence"].append(c)
            cols["lcte_confidence"].append(c2)
    if pred:
        del cols["lane_intersection"]
    else:
        for k in ("lane_confidence", "te_confidence", "lclc_confidence", "lcte_confidence"):
            del cols[k]
        cols.update(meta_columns([fr.token for fr in frames], meta or {}))
    return cols






def _float_values(frames: Sequence[Frame], kind: str, keep_all_edges: bool) -> Dict[str, np.ndarray]:
    """Every value each float column of ``frames`` will hold (to choose its precision)."""
    cat = lambda parts: np.concatenate(parts) if parts else np.zeros(0)  # noqa: E731
    out = {
        "lane_points": cat([f.lanes.xyz.reshape(-1) for f in frames]),
        "te_box": cat([f.elements.boxes.reshape(-1) for f in frames]),
    }
    if kind == "predictions":
        out["lane_confidence"] = cat([f.lane_conf for f in frames])
        out["te_confidence"] = cat([f.elements.conf for f in frames])
        out["lclc_confidence"] = cat([_edges(f.topology_ll, True, keep_all_edges)[2] for f in frames])
        out["lcte_confidence"] = cat([_edges(f.topology_lt, True, keep_all_edges)[2] for f in frames])
    return out


def _ranks(frames: Sequence[Frame], kind: str, keep_all_edges: bool) -> Dict[str, int]:
    """The narrowest exact type of every column whose type the writer chooses."""
    out = {name: narrowest_rank(v) for name, v in _float_values(frames, kind, keep_all_edges).items()}
    out["lane_id"] = _int_kind((i for f in frames for i in f.lane_ids), _INT64, False)
    out["te_id"] = _int_kind((i for f in frames for i in f.elements.ids), _INT64, False)
    out["te_category"] = _int_kind((c for f in frames for c in f.elements.category), _INT16, True)
    return out


def _default_ranks(kind: str) -> Dict[str, int]:
    out = {name: 1 for name in _FLOAT_COLUMNS[kind]}
    out.update({name: 0 for name in _OTHER_COLUMNS})
    return out


class _Writer:
    """Shared machinery of the prediction and ground-truth writers.

    Column types start at ``ranks`` (or at what the first row group needs)
    and widen when a later row group needs a wider type: the row groups
    written so far are read back and written again in the wider type, so a
    valid stream is never refused (see ``docs/format.md``).
    """

    def __init__(self, path, kind: str, metadata: Optional[Mapping[str, Any]], keep_all_edges: bool,
                 row_group_frames: int, ranks: Optional[Mapping[str, int]] = None) -> None:
        self.path = os.fspath(path)
        self.kind = kind
        self.metadata = dict(metadata or {})
        self.keep_all_edges = keep_all_edges
        self.row_group_frames = int(row_group_frames)
        if self.row_group_frames < 1:
            raise ValueError(f"row_group_frames must be positive, got {row_group_frames}")
        self._start: Dict[str, int] = dict(ranks) if ranks else {}
        #: Ground truth: the frames' source and log, written in the META_COLUMNS.
        self.meta: Mapping[Token, FrameMeta] = {}
        self._ranks: Optional[Dict[str, int]] = None
        # The metadata as the file will hold it, checked by the readers' own rule now, at open time: a file
        # that no reader accepts is never written.
        jsonable = to_jsonable(self.metadata)
        submission_metadata(jsonable, self.path)
        self._meta_bytes = {
            META_FORMAT: FORMAT_NAME.encode(),
            META_VERSION: FORMAT_VERSION.encode(),
            META_KIND: kind.encode(),
            META_SUBMISSION: json.dumps(jsonable).encode(),
            META_EDGES: (b"all" if keep_all_edges else b"above-0.5") if kind == "predictions" else b"gt",
        }
        self._buffer: List[Frame] = []
        self._tokens: set = set()
        self._writer = None
        self._schema = None
        self._file: Optional[AtomicFile] = None
        self._state = "open"
        self.frames_written = 0
        #: How many times the written row groups were rewritten in wider types.
        self.widenings = 0

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _add_frame(self, frame: Frame) -> None:
        if self._state != "open":
            raise ValueError(f"this writer is {self._state}; open a new one")
        if frame.token in self._tokens:
            raise InputError("this frame was already written", source=self.path, token=frame.token)
        self._tokens.add(frame.token)
        self._buffer.append(frame)
        if len(self._buffer) >= self.row_group_frames:
            self._guarded(self._flush)

    def _guarded(self, step) -> None:
        """Run a writing step; on any failure drop the partial file (operating-system errors become InputError)."""
        try:
            step()
        except OSError as exc:
            self.abort()
            raise os_error(exc, self.path) from None
        except BaseException:
            self.abort()
            raise

    def _open(self, ranks: Dict[str, int]) -> None:
        pa, pq = pyarrow_modules()
        self._ranks = ranks
        self._schema = _schema(pa, self.kind, ranks).with_metadata(self._meta_bytes)
        self._file = AtomicFile(self.path)
        self._writer = pq.ParquetWriter(self._file.file, self._schema, **WRITE_OPTIONS)

    def _widen(self, ranks: Dict[str, int]) -> None:
        """Rewrite every row group written so far with the wider column types ``ranks``."""
        _, pq = pyarrow_modules()
        old_file, old_writer = self._file, self._writer
        assert old_file is not None and old_writer is not None  # only called once a file is open
        self._file = self._writer = None
        try:
            old_writer.close()
            old_file.file.flush()
            old_file.file.seek(0)
            self._open(ranks)
            pf = pq.ParquetFile(old_file.file)
            pred = self.kind == "predictions"
            for rg in range(pf.num_row_groups):
                frames = _decode(pf.read_row_group(rg), pred, self.path, 0)
                self._write(_encode(frames, self.kind, True, self.meta))
        finally:
            old_file.discard()
        self.widenings += 1

    def _write(self, cols: Dict[str, list]) -> None:
        pa, _ = pyarrow_modules()
        assert self._ranks is not None and self._writer is not None
        for k in ("lane_id", "te_id"):
            conv = int if self._ranks[k] == 0 else str
            cols[k] = [[conv(i) for i in row] for row in cols[k]]
        narrow_cat = self._ranks["te_category"] == 0
        cols["te_category"] = [[None if c is None else (int(c) if narrow_cat else str(c)) for c in row]
                               for row in cols["te_category"]]
        # pyarrow takes half floats only from numpy float16: cast every float column.
        for name in _FLOAT_COLUMNS[self.kind]:
            dt = RANK_DTYPE[self._ranks[name]]
            if name in ("lane_points", "te_box"):
                cols[name] = [[np.asarray(x, dtype=dt) for x in row] for row in cols[name]]
            else:
                cols[name] = [np.asarray(row, dtype=dt) for row in cols[name]]
        self._writer.write_table(pa.Table.from_pydict(cols, schema=self._schema))

    def _flush(self) -> None:
        if not self._buffer:
            return
        need = _ranks(self._buffer, self.kind, self.keep_all_edges)
        if self._ranks is None:
            start = _default_ranks(self.kind) if not self._start else dict(self._start)
            self._open({k: max(need[k], self._start.get(k, 0)) for k in start})
        elif any(need[k] > self._ranks[k] for k in need):
            self._widen({k: max(need[k], self._ranks[k]) for k in self._ranks})
        self._write(_encode(self._buffer, self.kind, self.keep_all_edges, self.meta))
        self.frames_written += len(self._buffer)
        self._buffer = []

    def _finish(self) -> None:
        if self._writer is None:
            self._open(dict(self._start) if self._start else _default_ranks(self.kind))
        self._flush()
        assert self._writer is not None and self._file is not None
        self._writer.close()
        self._writer = None
        self._file.commit()
        self._file = None

    def close(self) -> None:
        """Write what is buffered and move the file into place (on failure, nothing is left behind)."""
        if self._state == "closed":
            return
        if self._state == "aborted":
            raise ValueError(f"this writer was aborted after an error; {self.path} was not written")
        self._guarded(self._finish)
        self._state = "closed"

    def abort(self) -> None:
        """Drop the partial file: a failed job leaves no file behind."""
        if self._state != "closed":
            self._state = "aborted"
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # the file is discarded anyway
                pass
            self._writer = None
        if self._file is not None:
            self._file.discard()
            self._file = None
        self._buffer = []


_PRECISION_NAMES = {"float16": 0, "float32": 1, "float64": 2}


def _ranks_from(precision: Optional[Mapping[str, str]], kind: str) -> Optional[Dict[str, int]]:
    if precision is None:
        return None
    ranks = _default_ranks(kind)
    for name in _FLOAT_COLUMNS[kind]:
        ranks[name] = 0
    for name, value in precision.items():
        if name not in _FLOAT_COLUMNS[kind]:
            raise ValueError(f"precision: unknown column {name!r}; expected one of {sorted(_FLOAT_COLUMNS[kind])}")
        if value not in _PRECISION_NAMES:
            raise ValueError(f"precision[{name!r}] must be float16, float32 or float64, got {value!r}")
        ranks[name] = _PRECISION_NAMES[value]
    return ranks


def _shown_token(token: Any) -> Optional[Tuple[str, ...]]:
    try:
        return as_token(token)
    except InputError:
        return None


class PredictionWriter(_Writer):
    """Stream predictions into a Parquet file, a row group at a time.

    Use it as a context manager in an inference loop; memory stays flat. The
    file is written under a temporary name and moved into place on a clean
    exit, so a crashed job leaves either a complete file or none (and no
    temporary file: see :class:`~olv2bench.io._atomic.AtomicFile`).

    Every valid stream is accepted: each column starts in the narrowest type
    that holds the first row group exactly, and when a later frame needs a
    wider type (float16 -> float32 -> float64, integer ids -> string ids),
    the row groups written so far are rewritten in the wider type (the
    :attr:`widenings` count says how often that happened).

    Parameters
    ----------
    path : str or PathLike
    metadata : dict, optional
        Submission metadata (method, authors, ...), kept in the file.
    keep_all_edges : bool
        Keep every non-zero topology entry instead of those above 0.5.
    row_group_frames : int
        Frames a row group.
    precision : dict, optional
        The narrowest float type of a float column (``"float16"``,
        ``"float32"`` or ``"float64"``); a column starts at this type (or at
        what the first row group needs, if wider) and widens as needed.
        Giving ``"float64"`` for a column whose precision will grow avoids
        the rewrite.

    Examples
    --------
    >>> with PredictionWriter("preds.parquet", metadata={"method": "mine"}) as w:  # doctest: +SKIP
    ...     for token, pred in run_model():
    ...         w.add(token, pred)
    """

    def __init__(self, path, metadata=None, keep_all_edges: bool = False, row_group_frames: int = 256,
                 precision: Optional[Mapping[str, str]] = None) -> None:
        super().__init__(path, "predictions", metadata, keep_all_edges, row_group_frames,
                         _ranks_from(precision, "predictions"))

    def add(self, token: Any, predictions: Any) -> None:
        """Validate and buffer one frame's official ``predictions`` dict (of the centerline task).

        Raises
        ------
        InputError
            The frame is invalid, or of the lane-segment task: this writer
            writes centerline predictions (``lane_centerline``); write
            lane-segment predictions with :func:`olv2bench.io.write_predictions`.
        """
        other = claimant(predictions) if isinstance(predictions, Mapping) else spec_of_frame(predictions)
        if other is not None and Frame not in other.frame_types:
            raise InputError(f"PredictionWriter writes predictions of the centerline task (lane_centerline); this "
                             f"frame is of the {other.display} task ({other.frame_key}): write {other.display} "
                             "predictions with olv2bench.io.write_predictions", source=self.path,
                             token=_shown_token(token))
        frame = predictions if isinstance(predictions, Frame) else pred_frame(token, predictions)
        self._add_frame(frame)


def write_predictions(predictions: Any, path, keep_all_edges: bool = False, row_group_frames: int = 256,
                      progress=None) -> int:
    """Write a whole prediction set (a :class:`Predictions`, an official
    submission dict, or a ``{token: predictions}`` dict). Returns the frame count."""
    from ..frames.dataset import predictions_from_dict

    if isinstance(predictions, Predictions):
        preds = predictions
    elif isinstance(predictions, Mapping) and "results" in predictions:
        preds = predictions_from_dict(predictions)
    elif isinstance(predictions, Mapping):
        preds = Predictions(frames={as_token(t): pred_frame(t, p) for t, p in predictions.items()})
    else:
        raise TypeError("predictions must be a Predictions, a submission dict or a {token: predictions} dict")
    frames = list(preds.frames.values())
    meta = {k: v for k, v in preds.metadata.items() if k != "results"}
    w = _Writer(path, "predictions", meta, keep_all_edges, row_group_frames, _ranks(frames, "predictions", keep_all_edges))
    _write_all(w, frames, progress)
    return w.frames_written


def write_ground_truth(ground_truth: GroundTruth, path, row_group_frames: int = 256, progress=None) -> int:
    """Write validated ground truth. Returns the frame count."""
    frames = list(ground_truth.frames.values())
    w = _Writer(path, "ground_truth", {}, False, row_group_frames, _ranks(frames, "ground_truth", False))
    w.meta = ground_truth.meta
    _write_all(w, frames, progress)
    return w.frames_written


def _write_all(w: _Writer, frames: Sequence[Frame], progress) -> None:
    try:
        for i, fr in enumerate(frames, 1):
            w._add_frame(fr)
            if progress and (i % w.row_group_frames == 0 or i == len(frames)):
                progress(i, len(frames))
        w.close()
    except BaseException:
        w.abort()
        raise


# ---------------------------------------------------------------- reading














def _open_file(source: str, kind: str):
    pa, _ = pyarrow_modules()

    def check_schema(have) -> None:
        for field in _schema(pa, kind, {n: 2 for n in _FLOAT_COLUMNS[kind]}):
            if field.name not in have.names:
                if field.name in _OPTIONAL_COLUMNS:
                    continue
                raise InputError(f"missing column {field.name!r}", source=source, field=field.name)
            if not compatible_type(have.field(field.name).type, field.type, pa):
                raise InputError(
                    f"column {field.name!r} has type {shown_text(have.field(field.name).type, 100, False)}, expected {field.type}",
                    source=source, field=field.name,
                )

    pf, meta, declared, _ = open_checked(source, kind, FORMAT_NAME, READ_VERSIONS, _STRING_LEAVES, check_schema)
    return pf, meta, declared


















def _list_parts(arr, nulls_ok: bool = False) -> Tuple[np.ndarray, Any]:
    """Offsets (from 0) and values of a list column; a null list is refused unless ``nulls_ok``."""
    arr = arr.combine_chunks() if hasattr(arr, "combine_chunks") else arr
    if arr.null_count and not nulls_ok:
        raise ValueError("a list is null")
    offsets = numpy_of(arr.offsets).astype(np.int64)
    return offsets - offsets[0], arr.values.slice(int(offsets[0]), int(offsets[-1] - offsets[0]))


def _numbers(values, dtype=None) -> np.ndarray:
    if values.null_count:
        raise ValueError("null values")
    out = numpy_of(values)
    return out if dtype is None else out.astype(dtype, copy=False)




def _read_frames(source: str, kind: str,
                 frame_meta: Optional[Dict[Token, FrameMeta]] = None) -> Tuple[List[Frame], Dict[bytes, bytes]]:
    """The frames of a file and its key-value metadata; into ``frame_meta``, where given, the frames' source and log."""
    pf, meta, declared = _open_file(source, kind)
    pred = kind == "predictions"
    frames: List[Frame] = []
    row0 = 0
    for rg, table in checked_row_groups(pf, declared, decode_budget(check_source(source)), source):
        try:
            decoded = _decode(table, pred, source, row0)
            frames.extend(decoded)
            if frame_meta is not None:
                read_meta_columns(table, [fr.token for fr in decoded], frame_meta)
        except InputError:
            raise
        except MemoryError:
            raise InputError(f"row group {rg} does not fit in memory", source=source) from None
        except (ValueError, TypeError, IndexError, KeyError, OverflowError) as exc:
            raise InputError(f"rows {row0}..{row0 + table.num_rows - 1}: malformed data ({short_error(exc)})",
                             source=source) from None
        row0 += table.num_rows
    return frames, meta


def _frame_of(offsets: np.ndarray, index: int) -> int:
    """The frame whose slice of a list column holds flat position ``index``."""
    return int(np.searchsorted(offsets, index, side="right")) - 1


#: Leaf columns that may hold strings (read as dictionaries; see _open_file).
_STRING_LEAVES = ["split", "segment_id", "timestamp", "lane_id.list.element", "te_id.list.element",
                  "te_category.list.element"]




def _strings(column) -> List[str]:
    if column.null_count:
        raise ValueError("a token part is null")
    return pylist(column)


def _decode(table, pred: bool, source: str, row0: int) -> List[Frame]:  # noqa: C901 -- split with the Parquet frame-list rework (issue 23)
    """Frames of one row group; the frame rules (``olv2bench.frames.checks``) run on whole columns at once."""
    n = table.num_rows
    col = lambda name: table.column(name).combine_chunks()  # noqa: E731
    tokens = list(zip(_strings(col("split")), _strings(col("segment_id")), _strings(col("timestamp"))))

    def fail(frame: int, message: str, field: str):
        raise InputError(message, source=source, token=tokens[frame], field=field)

    def lists(name: str, dtype=None):
        offsets, values = _list_parts(col(name))
        return offsets, (_numbers(values, dtype) if dtype is not None else values)

    def objects(name: str, nulls_ok: bool = False):
        offsets, values = _list_parts(col(name))
        if values.null_count and not nulls_ok:
            raise ValueError(f"null values in {name}")
        return offsets, pylist(values)

    lane_fo, lane_pts = _list_parts(col("lane_points"))  # frame -> lanes
    pt_off, pt_vals = _list_parts(lane_pts)  # lane -> numbers
    xyz_flat = _numbers(pt_vals)
    n_lanes = np.diff(lane_fo)
    per_lane = {
        "lane_points_bits": lists("lane_points_bits", np.int64),
        "lane_id": objects("lane_id"),
    }
    te_fo, te_box = _list_parts(col("te_box"))
    n_te = np.diff(te_fo)
    if te_box.null_count:
        raise ValueError("a box is null")
    boxes_all = _numbers(fixed_list_values(te_box)).reshape(-1, 4) if len(te_box) else np.zeros((0, 4))
    per_te = {
        "te_box_bits": lists("te_box_bits", np.int64),
        "te_attribute": lists("te_attribute", np.int64),
        "te_category": objects("te_category", nulls_ok=True),
        "te_id": objects("te_id"),
    }
    if pred:
        per_lane["lane_confidence"] = lists("lane_confidence", np.float64)
        per_te["te_confidence"] = lists("te_confidence", np.float64)
    for group, counts in ((per_lane, n_lanes), (per_te, n_te)):
        for name, (offs, _) in group.items():
            got = np.diff(offs)
            if not np.array_equal(got, counts):
                f = int(np.flatnonzero(got != counts)[0])
                fail(f, f"has {got[f]} entries for {counts[f]} items", name)
    edges = {}
    for a, b, c in (("lclc_from", "lclc_to", "lclc_confidence"), ("lcte_lane", "lcte_element", "lcte_confidence")):
        oa, va = lists(a, np.int64)
        ob, vb = lists(b, np.int64)
        names: Tuple[str, ...] = (a, b)
        if pred:
            oc, vc = lists(c, np.float64)
            names += (c,)
        else:
            oc, vc = oa, np.ones(len(va))
        if not (np.array_equal(oa, ob) and np.array_equal(oa, oc)):
            f = int(np.flatnonzero((oa != ob) | (oa != oc))[0]) - 1
            fail(max(f, 0), "edge columns disagree in length", "/".join(names))
        edges[a] = (oa, va, vb, vc)

    # Structure of the lane lists (Parquet's own); then the shared frame rules.
    lens = np.diff(pt_off)
    bad = np.flatnonzero(lens % 3 != 0)
    if bad.size:
        f = _frame_of(lane_fo, bad[0])
        fail(f, f"holds {lens[bad[0]]} numbers; expected 3 per point", f"lane_centerline[{bad[0] - lane_fo[f]}].points")
    lane_rank = RANK_LUT[np.clip(per_lane["lane_points_bits"][1], 0, 64)]
    te_rank = RANK_LUT[np.clip(per_te["te_box_bits"][1], 0, 64)]
    xyz_all = xyz_flat.reshape(-1, 3)
    problem = lane_problem(xyz_all, pt_off // 3, lane_rank, MIN_POINTS_PRED if pred else MIN_POINTS_GT)
    if problem:
        f = _frame_of(lane_fo, problem[0])
        fail(f, problem[1] + " (columns lane_points, lane_points_bits)",
             f"lane_centerline[{problem[0] - lane_fo[f]}].points")
    problem = box_problem(boxes_all, te_rank)
    if problem:
        f = _frame_of(te_fo, problem[0])
        fail(f, problem[1] + " (columns te_box, te_box_bits)", f"traffic_element[{problem[0] - te_fo[f]}].points")
    attrs_all = per_te["te_attribute"][1]
    problem = attribute_problem(attrs_all)
    if problem:
        f = _frame_of(te_fo, problem[0])
        fail(f, problem[1], f"traffic_element[{problem[0] - te_fo[f]}].attribute")
    if pred:
        for name, offs, what in (("lane_confidence", lane_fo, "lane_centerline"), ("te_confidence", te_fo, "traffic_element")):
            problem = finite_problem((per_lane[name] if name in per_lane else per_te[name])[1], "confidences")
            if problem:
                f = _frame_of(offs, problem[0])
                fail(f, problem[1], f"{what}[{problem[0] - offs[f]}].confidence")
    for a, b, key, limit_rows, limit_cols in (("lclc_from", "lclc_to", "topology_lclc", n_lanes, n_lanes),
                                              ("lcte_lane", "lcte_element", "topology_lcte", n_lanes, n_te)):
        oa, va, vb, vc = edges[a]
        owner = np.repeat(np.arange(n), np.diff(oa))
        problem = edge_problem(va, vb, limit_rows[owner], limit_cols[owner], owner)
        if problem is None:
            problem = topology_problem(vc, binary=not pred)
        if problem:
            fail(int(owner[problem[0]]), problem[1] + f" (columns {a}, {b})", key)

    flags = _intersection_flags(table, n_lanes, fail) if not pred else [None] * n
    lane_ids = per_lane["lane_id"][1]
    te_ids = per_te["te_id"][1]
    te_cat = per_te["te_category"][1]
    out: List[Frame] = []
    for f in range(n):
        la, lb = int(lane_fo[f]), int(lane_fo[f + 1])
        ta, tb = int(te_fo[f]), int(te_fo[f + 1])
        L, T = lb - la, tb - ta
        lids, tids = lane_ids[la:lb], te_ids[ta:tb]
        if pred and len(set(lids) | set(tids)) != L + T:
            fail(f, "an id is used twice in this frame", "lane_id/te_id")
        ranks = lane_rank[la:lb]
        lo, hi = int(pt_off[la]), int(pt_off[lb])
        xyz = xyz_flat[lo:hi].reshape(-1, 3)
        widest = RANK_DTYPE[int(ranks.max())] if L else np.float64
        mats = []
        for key, shape in (("lclc_from", (L, L)), ("lcte_lane", (L, T))):
            oa, va, vb, vc = edges[key]
            ea, eb = int(oa[f]), int(oa[f + 1])
            e = Edges(shape, va[ea:eb], vb[ea:eb], vc[ea:eb])
            mats.append(e if pred else e.dense())
        offsets = (pt_off[la : lb + 1] - pt_off[la]) // 3
        out.append(
            Frame(
                token=tokens[f],
                lanes=Polylines(xyz.astype(widest, copy=False), offsets.astype(np.int64), ranks),
                lane_conf=per_lane["lane_confidence"][1][la:lb] if pred else None,
                elements=TrafficElements(
                    boxes=boxes_all[ta:tb].reshape(T, 2, 2).astype(np.float64),
                    box_rank=te_rank[ta:tb],
                    attr=attrs_all[ta:tb],
                    conf=per_te["te_confidence"][1][ta:tb] if pred else None,
                    ids=tuple(tids),
                    category=tuple(te_cat[ta:tb]),
                ),
                ll=mats[0],
                lt=mats[1],
                lane_ids=tuple(lids),
                lane_intersection=flags[f],
            )
        )
    return out


def _intersection_flags(table, n_lanes: np.ndarray, fail) -> List[Optional[np.ndarray]]:
    """Each frame's ``lane_intersection`` flags (None for a null entry or a file without the column)."""
    if "lane_intersection" not in table.column_names:
        return [None] * len(n_lanes)
    arr = table.column("lane_intersection").combine_chunks()
    offsets, values = _list_parts(arr, nulls_ok=True)  # a null list: the frame's lanes carry no flag
    if values.null_count:
        first = int(np.flatnonzero(~validity(values))[0])
        fail(_frame_of(offsets, first), "a null flag (give every lane's flag, or null for the frame)",
             "lane_intersection")
    valid = validity(arr)
    got = np.diff(offsets)
    bad = np.flatnonzero(valid & (got != n_lanes))
    if bad.size:
        fail(int(bad[0]), f"has {got[bad[0]]} flags for {n_lanes[bad[0]]} lanes", "lane_intersection")
    flat = numpy_of(values)
    return [flat[offsets[f] : offsets[f + 1]] if valid[f] else None for f in range(len(n_lanes))]


def _tokens_unique(frames: Iterable[Frame], source: str) -> Dict[Token, Frame]:
    out: Dict[Token, Frame] = {}
    for fr in frames:
        if fr.token in out:
            raise InputError("this frame appears twice", source=source, token=fr.token)
        out[fr.token] = fr
    return out


def parquet_kind(path) -> str:
    """``"predictions"`` or ``"ground_truth"``, from an olv2bench Parquet file's metadata."""
    source = os.fspath(path)
    _, pq = pyarrow_modules()
    check_source(source)
    try:
        meta = pq.read_schema(source).metadata or {}
    except MemoryError:
        raise InputError("not a readable Parquet file (its footer is too large)", source=source) from None
    except Exception as exc:
        raise InputError(f"not a readable Parquet file ({short_error(exc)})", source=source) from None
    kind = meta_text(meta, META_KIND, source)
    if meta.get(META_FORMAT) != FORMAT_NAME.encode() or kind not in ("predictions", "ground_truth"):
        raise InputError(f"not an olv2bench Parquet file (no '{META_FORMAT.decode()}' key in its metadata)",
                         source=source)
    return kind




def read_predictions(path) -> Predictions:
    """Read an olv2bench Parquet prediction file."""
    source = os.fspath(path)
    frames, meta = _read_frames(source, "predictions")
    metadata = read_submission(meta, source)
    unique = _tokens_unique(frames, source)
    warn_out_of_range(unique.values(), "predictions", source)
    return Predictions(frames=unique, metadata=metadata, source=source)


def read_ground_truth(path) -> GroundTruth:
    """Read an olv2bench Parquet ground-truth file."""
    source = os.fspath(path)
    frame_meta: Dict[Token, FrameMeta] = {}
    frames, _ = _read_frames(source, "ground_truth", frame_meta)
    unique = _tokens_unique(frames, source)
    warn_out_of_range(unique.values(), "ground truth", source)
    return GroundTruth(frames=unique, source=source, meta=frame_meta)

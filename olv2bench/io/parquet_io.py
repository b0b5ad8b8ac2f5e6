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
import tempfile
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..constants import EDGE_CONFIDENCE_THRESHOLD, NUM_ATTRIBUTES
from ..errors import InputError
from ..frames.dataset import GroundTruth, Predictions
from ..frames.frame import RANK_DTYPE, Edges, Frame, Token, as_token, narrowest_rank, pred_frame
from ..result import to_jsonable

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
FORMAT_VERSION = "1"
_META_FORMAT = b"olv2bench.format"
_META_VERSION = b"olv2bench.format_version"
_META_KIND = b"olv2bench.kind"
_META_SUBMISSION = b"olv2bench.submission"
_META_EDGES = b"olv2bench.edges"

_BITS = {0: 16, 1: 32, 2: 64}
_EDGE_THRESHOLD = EDGE_CONFIDENCE_THRESHOLD


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise InputError("reading and writing Parquet needs pyarrow: pip install 'olv2bench[parquet]'") from None
    return pa, pq


def _float_type(pa, rank: int):
    return {0: pa.float16(), 1: pa.float32(), 2: pa.float64()}[rank]


def _schema(pa, kind: str, ranks: Mapping[str, int], id_types: Mapping[str, Any]):
    f = lambda name: _float_type(pa, ranks[name])  # noqa: E731
    fields = [
        pa.field("split", pa.string(), nullable=False),
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("timestamp", pa.string(), nullable=False),
        pa.field("lane_id", pa.list_(id_types["lane"])),
        pa.field("lane_points", pa.list_(pa.list_(f("lane_points")))),
        pa.field("lane_points_bits", pa.list_(pa.uint8())),
    ]
    if kind == "predictions":
        fields.append(pa.field("lane_confidence", pa.list_(f("lane_confidence"))))
    fields += [
        pa.field("te_id", pa.list_(id_types["te"])),
        pa.field("te_category", pa.list_(pa.int16())),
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
    return pa.schema(fields)


_FLOAT_COLUMNS = {
    "ground_truth": ("lane_points", "te_box"),
    "predictions": ("lane_points", "te_box", "lane_confidence", "te_confidence", "lclc_confidence", "lcte_confidence"),
}


def _edges(mat: np.ndarray, predictions: bool, keep_all: bool) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    if predictions and not keep_all:
        sel = mat > _EDGE_THRESHOLD
    elif predictions:
        sel = mat != 0
    else:
        sel = mat == 1
    a, b = np.nonzero(sel)
    return a.astype(np.int32), b.astype(np.int32), mat[a, b]


def _id_kind(ids: Sequence[Any]) -> str:
    return "int" if all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) for i in ids) else "str"


def _encode(frames: Sequence[Frame], kind: str, keep_all_edges: bool) -> Dict[str, list]:
    """Columns (as Python/numpy lists) of a batch of frames."""
    pred = kind == "predictions"
    cols: Dict[str, list] = {k: [] for k in (
        "split", "segment_id", "timestamp", "lane_id", "lane_points", "lane_points_bits", "lane_confidence",
        "te_id", "te_category", "te_attribute", "te_box", "te_box_bits", "te_confidence",
        "lclc_from", "lclc_to", "lclc_confidence", "lcte_lane", "lcte_element", "lcte_confidence")}
    for fr in frames:
        cols["split"].append(fr.token[0])
        cols["segment_id"].append(fr.token[1])
        cols["timestamp"].append(fr.token[2])
        cols["lane_id"].append(list(fr.lane_ids))
        o = fr.lane_offsets
        flat = fr.lane_xyz.astype(np.float64).reshape(-1)
        cols["lane_points"].append([flat[3 * o[i] : 3 * o[i + 1]] for i in range(fr.num_lanes)])
        cols["lane_points_bits"].append([_BITS[int(r)] for r in fr.lane_rank])
        cols["te_id"].append(list(fr.te_ids))
        cols["te_category"].append([None if c is None else int(c) for c in fr.te_category])
        cols["te_attribute"].append(fr.te_attr.astype(np.int8))
        cols["te_box"].append(list(fr.te_boxes.reshape(-1, 4)))
        cols["te_box_bits"].append([_BITS[int(r)] for r in fr.te_box_rank])
        a, b, c = _edges(fr.topology_lclc, pred, keep_all_edges)
        cols["lclc_from"].append(a)
        cols["lclc_to"].append(b)
        a2, b2, c2 = _edges(fr.topology_lcte, pred, keep_all_edges)
        cols["lcte_lane"].append(a2)
        cols["lcte_element"].append(b2)
        if pred:
            cols["lane_confidence"].append(fr.lane_conf)
            cols["te_confidence"].append(fr.te_conf)
            cols["lclc_confidence"].append(c)
            cols["lcte_confidence"].append(c2)
    if not pred:
        for k in ("lane_confidence", "te_confidence", "lclc_confidence", "lcte_confidence"):
            del cols[k]
    return cols


def _float_values(frames: Sequence[Frame], kind: str, keep_all_edges: bool) -> Dict[str, np.ndarray]:
    """Every value each float column of ``frames`` will hold (to choose its precision)."""
    cat = lambda parts: np.concatenate(parts) if parts else np.zeros(0)  # noqa: E731
    out = {
        "lane_points": cat([f.lane_xyz.reshape(-1) for f in frames]),
        "te_box": cat([f.te_boxes.reshape(-1) for f in frames]),
    }
    if kind == "predictions":
        out["lane_confidence"] = cat([f.lane_conf for f in frames])
        out["te_confidence"] = cat([f.te_conf for f in frames])
        out["lclc_confidence"] = cat([_edges(f.topology_lclc, True, keep_all_edges)[2] for f in frames])
        out["lcte_confidence"] = cat([_edges(f.topology_lcte, True, keep_all_edges)[2] for f in frames])
    return out


def _ranks(frames: Sequence[Frame], kind: str, keep_all_edges: bool) -> Dict[str, int]:
    """The narrowest exact precision of each float column."""
    return {name: narrowest_rank(v) for name, v in _float_values(frames, kind, keep_all_edges).items()}


class _Writer:
    """Shared machinery of the prediction and ground-truth writers."""

    def __init__(self, path, kind: str, metadata: Optional[Mapping[str, Any]], keep_all_edges: bool,
                 row_group_frames: int, ranks: Optional[Mapping[str, int]] = None) -> None:
        self.path = os.fspath(path)
        self.kind = kind
        self.metadata = dict(metadata or {})
        self.keep_all_edges = keep_all_edges
        self.row_group_frames = int(row_group_frames)
        if self.row_group_frames < 1:
            raise ValueError(f"row_group_frames must be positive, got {row_group_frames}")
        self._ranks: Any = dict(ranks) if ranks else None
        self._buffer: List[Frame] = []
        self._tokens: set = set()
        self._writer: Any = None
        self._schema: Any = None
        self._tmp: Optional[str] = None
        self._id_types: Any = None
        self.frames_written = 0

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _add_frame(self, frame: Frame) -> None:
        if frame.token in self._tokens:
            raise InputError("this frame was already written", source=self.path, token=frame.token)
        self._tokens.add(frame.token)
        self._buffer.append(frame)
        if len(self._buffer) >= self.row_group_frames:
            self._flush()

    def _open(self, cols: Dict[str, list]) -> None:
        pa, pq = _pa()
        if self._ranks is None:
            self._ranks = _ranks(self._buffer, self.kind, self.keep_all_edges)
        lane_ids = [i for row in cols["lane_id"] for i in row]
        te_ids = [i for row in cols["te_id"] for i in row]
        self._id_types = {
            "lane": pa.int64() if _id_kind(lane_ids) == "int" else pa.string(),
            "te": pa.int64() if _id_kind(te_ids) == "int" else pa.string(),
        }
        schema = _schema(pa, self.kind, self._ranks, self._id_types)
        meta = {
            _META_FORMAT: FORMAT_NAME.encode(),
            _META_VERSION: FORMAT_VERSION.encode(),
            _META_KIND: self.kind.encode(),
            _META_SUBMISSION: json.dumps(to_jsonable(self.metadata)).encode(),
            _META_EDGES: (b"all" if self.keep_all_edges else b"above-0.5") if self.kind == "predictions" else b"gt",
        }
        self._schema = schema.with_metadata(meta)
        folder = os.path.dirname(os.path.abspath(self.path))
        fd, self._tmp = tempfile.mkstemp(prefix=".olv2bench-", suffix=".parquet.part", dir=folder)
        os.close(fd)
        self._writer = pq.ParquetWriter(self._tmp, self._schema, compression="zstd")

    def _flush(self) -> None:
        if not self._buffer:
            return
        pa, _ = _pa()
        cols = _encode(self._buffer, self.kind, self.keep_all_edges)
        if self._writer is None:
            self._open(cols)
        for name, need in _ranks(self._buffer, self.kind, self.keep_all_edges).items():
            if need > self._ranks[name]:
                raise InputError(
                    f"column {name} was opened as float{_BITS[self._ranks[name]]} but a later frame needs "
                    f"float{_BITS[need]} to keep its numbers exact; pass "
                    f"precision={{'{name}': 'float64'}} to the writer",
                    source=self.path, token=self._buffer[0].token,
                )
        for k in ("lane_id", "te_id"):
            if self._id_types[k.split("_")[0]] == pa.string():
                cols[k] = [[str(i) for i in row] for row in cols[k]]
            else:
                cols[k] = [[int(i) for i in row] for row in cols[k]]
        # pyarrow takes half floats only from numpy float16: cast every float column.
        for name in _FLOAT_COLUMNS[self.kind]:
            dt = RANK_DTYPE[self._ranks[name]]
            if name in ("lane_points", "te_box"):
                cols[name] = [[np.asarray(x, dtype=dt) for x in row] for row in cols[name]]
            else:
                cols[name] = [np.asarray(row, dtype=dt) for row in cols[name]]
        table = pa.Table.from_pydict(cols, schema=self._schema)
        self._writer.write_table(table)
        self.frames_written += len(self._buffer)
        self._buffer = []

    def close(self) -> None:
        """Write what is buffered and move the file into place."""
        if self._writer is None and not self._buffer:
            self._open(_encode([], self.kind, self.keep_all_edges))
        self._flush()
        if self._writer is not None:
            self._writer.close()
            self._writer = None
            umask = os.umask(0)
            os.umask(umask)
            tmp = str(self._tmp)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp made it private
            os.replace(tmp, self.path)
            self._tmp = None

    def abort(self) -> None:
        """Drop the partial file: a failed job leaves no file behind."""
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # the file is discarded anyway
                pass
            self._writer = None
        if self._tmp and os.path.exists(self._tmp):
            os.remove(self._tmp)
        self._tmp = None
        self._buffer = []


_PRECISION_NAMES = {"float16": 0, "float32": 1, "float64": 2}


def _ranks_from(precision: Optional[Mapping[str, str]], kind: str) -> Optional[Dict[str, int]]:
    if precision is None:
        return None
    ranks = {name: 1 for name in _FLOAT_COLUMNS[kind]}
    for name, value in precision.items():
        if name not in ranks:
            raise ValueError(f"precision: unknown column {name!r}; expected one of {sorted(ranks)}")
        if value not in _PRECISION_NAMES:
            raise ValueError(f"precision[{name!r}] must be float16, float32 or float64, got {value!r}")
        ranks[name] = _PRECISION_NAMES[value]
    return ranks


class PredictionWriter(_Writer):
    """Stream predictions into a Parquet file, a row group at a time.

    Use it as a context manager in an inference loop; memory stays flat. The
    file is written under a temporary name and moved into place on a clean
    exit, so a crashed job leaves either a complete file or none.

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
        Float type of each float column (``"float16"``, ``"float32"`` or
        ``"float64"``); by default the narrowest that holds the first row
        group exactly.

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
        """Validate and buffer one frame's official ``predictions`` dict."""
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
    pa, pq = _pa()
    if not os.path.exists(source):
        raise InputError("no such file", source=source)
    if os.path.isdir(source):
        raise InputError("is a folder, expected a .parquet file", source=source)
    try:
        pf = pq.ParquetFile(source)
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, ...
        raise InputError(f"not a readable Parquet file ({_short(exc)})", source=source) from None
    meta = pf.schema_arrow.metadata or {}
    if meta.get(_META_FORMAT) != FORMAT_NAME.encode():
        raise InputError(
            f"not an olv2bench Parquet file (no '{_META_FORMAT.decode()}' = '{FORMAT_NAME}' key in its metadata)",
            source=source,
        )
    version = meta.get(_META_VERSION, b"").decode()
    if version != FORMAT_VERSION:
        raise InputError(
            f"format version {version or '(none)'} is not supported; this olv2bench reads version {FORMAT_VERSION}",
            source=source,
        )
    got_kind = meta.get(_META_KIND, b"").decode()
    if got_kind != kind:
        raise InputError(f"holds {got_kind or 'unknown'} data, expected {kind.replace('_', ' ')}", source=source)
    expected = _schema(pa, kind, {n: 2 for n in _FLOAT_COLUMNS[kind]}, {"lane": pa.int64(), "te": pa.int64()})
    have = pf.schema_arrow
    for field in expected:
        if field.name not in have.names:
            raise InputError(f"missing column {field.name!r}", source=source, field=field.name)
        if not _compatible(have.field(field.name).type, field.type, pa):
            raise InputError(
                f"column {field.name!r} has type {have.field(field.name).type}, expected {field.type}",
                source=source, field=field.name,
            )
    return pf, meta


def _compatible(got, want, pa) -> bool:
    """Same nesting; any float width where a float is expected; int or string ids."""
    if pa.types.is_floating(want):
        return pa.types.is_floating(got)
    if pa.types.is_fixed_size_list(want):
        return pa.types.is_fixed_size_list(got) and got.list_size == want.list_size and _compatible(
            got.value_type, want.value_type, pa)
    if pa.types.is_list(want):
        return pa.types.is_list(got) and _compatible(got.value_type, want.value_type, pa)
    if pa.types.is_integer(want) and want == pa.int64():
        return pa.types.is_integer(got) or pa.types.is_string(got)
    return got == want


def _short(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]


def _list_parts(arr) -> Tuple[np.ndarray, Any]:
    arr = arr.combine_chunks() if hasattr(arr, "combine_chunks") else arr
    offsets = np.asarray(arr.offsets, dtype=np.int64)
    return offsets - offsets[0], arr.values.slice(int(offsets[0]), int(offsets[-1] - offsets[0]))


def _numbers(values, dtype=None) -> np.ndarray:
    if values.null_count:
        raise ValueError("null values")
    out = values.to_numpy(zero_copy_only=False)
    return out if dtype is None else out.astype(dtype, copy=False)


def _read_frames(source: str, kind: str) -> Tuple[List[Frame], Dict[bytes, bytes]]:
    pf, meta = _open_file(source, kind)
    pred = kind == "predictions"
    frames: List[Frame] = []
    row0 = 0
    for rg in range(pf.num_row_groups):
        try:
            table = pf.read_row_group(rg)
        except Exception as exc:
            raise InputError(f"row group {rg} cannot be read ({_short(exc)}); the file may be truncated or corrupt",
                             source=source) from None
        try:
            frames.extend(_decode(table, pred, source, row0))
        except InputError:
            raise
        except (ValueError, TypeError, IndexError) as exc:
            raise InputError(f"rows {row0}..{row0 + table.num_rows - 1}: malformed data ({_short(exc)})",
                             source=source) from None
        row0 += table.num_rows
    return frames, meta


_RANK_LUT = np.full(65, -1, dtype=np.int8)
_RANK_LUT[[16, 32, 64]] = [0, 1, 2]


def _frame_of(offsets: np.ndarray, index: int) -> int:
    """The frame whose slice of a list column holds flat position ``index``."""
    return int(np.searchsorted(offsets, index, side="right")) - 1


def _decode(table, pred: bool, source: str, row0: int) -> List[Frame]:
    """Frames of one row group; every check runs on whole columns at once."""
    n = table.num_rows
    col = lambda name: table.column(name).combine_chunks()  # noqa: E731
    splits = col("split").to_pylist()
    segs = col("segment_id").to_pylist()
    stamps = col("timestamp").to_pylist()
    tokens = [(str(a), str(b), str(c)) for a, b, c in zip(splits, segs, stamps)]

    def fail(frame: int, message: str, field: str):
        raise InputError(message, source=source, token=tokens[frame], field=field)

    def lists(name: str, dtype=None):
        offsets, values = _list_parts(col(name))
        return offsets, (_numbers(values, dtype) if dtype is not None else values)

    lane_fo, lane_pts = _list_parts(col("lane_points"))  # frame -> lanes
    pt_off, pt_vals = _list_parts(lane_pts)  # lane -> numbers
    xyz_flat = _numbers(pt_vals)
    n_lanes = np.diff(lane_fo)
    per_lane = {
        "lane_points_bits": lists("lane_points_bits", np.int64),
        "lane_id": (lambda o_v: (o_v[0], o_v[1].to_pylist()))(_list_parts(col("lane_id"))),
    }
    te_fo, te_box = _list_parts(col("te_box"))
    n_te = np.diff(te_fo)
    boxes_all = _numbers(te_box.flatten()).reshape(-1, 4) if len(te_box) else np.zeros((0, 4))
    per_te = {
        "te_box_bits": lists("te_box_bits", np.int64),
        "te_attribute": lists("te_attribute", np.int64),
        "te_category": (lambda o_v: (o_v[0], o_v[1].to_pylist()))(_list_parts(col("te_category"))),
        "te_id": (lambda o_v: (o_v[0], o_v[1].to_pylist()))(_list_parts(col("te_id"))),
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
    for col_a, col_b, col_c in (("lclc_from", "lclc_to", "lclc_confidence"),
                                ("lcte_lane", "lcte_element", "lcte_confidence")):
        oa, va = lists(col_a, np.int64)
        ob, vb = lists(col_b, np.int64)
        names: Tuple[str, ...] = (col_a, col_b)
        if pred:
            oc, vc = lists(col_c, np.float64)
            names += (col_c,)
        else:
            oc, vc = oa, np.ones(len(va))
        if not (np.array_equal(oa, ob) and np.array_equal(oa, oc)):
            f = int(np.flatnonzero((oa != ob) | (oa != oc))[0]) - 1
            fail(max(f, 0), "edge columns disagree in length", "/".join(names))
        edges[col_a] = (oa, va, vb, vc)

    # Whole-column checks; the first offending frame is named.
    lens = np.diff(pt_off)
    min_numbers = 3 if pred else 6
    bad = np.flatnonzero((lens % 3 != 0) | (lens < min_numbers))
    if bad.size:
        f = _frame_of(lane_fo, bad[0])
        fail(f, f"lane {bad[0] - lane_fo[f]} holds {lens[bad[0]]} numbers; expected 3 per point and at least "
                f"{min_numbers // 3} point(s)", "lane_points")
    bad = np.flatnonzero(~np.isfinite(xyz_flat))
    if bad.size:
        f = _frame_of(lane_fo, _frame_of(pt_off, bad[0]))
        fail(f, "coordinates must be finite (found NaN or inf)", "lane_points")
    bad = np.flatnonzero(~np.isfinite(boxes_all).all(axis=1))
    if bad.size:
        fail(_frame_of(te_fo, bad[0]), "corners must be finite (found NaN or inf)", "te_box")
    lane_rank = _RANK_LUT[np.clip(per_lane["lane_points_bits"][1], 0, 64)]
    te_rank = _RANK_LUT[np.clip(per_te["te_box_bits"][1], 0, 64)]
    for name, ranks, offs in (("lane_points_bits", lane_rank, lane_fo), ("te_box_bits", te_rank, te_fo)):
        bad = np.flatnonzero(ranks < 0)
        if bad.size:
            fail(_frame_of(offs, bad[0]), "precision must be 16, 32 or 64", name)
    attrs_all = per_te["te_attribute"][1]
    bad = np.flatnonzero((attrs_all < 0) | (attrs_all >= NUM_ATTRIBUTES))
    if bad.size:
        fail(_frame_of(te_fo, bad[0]), f"attributes must be integers 0..{NUM_ATTRIBUTES - 1}", "te_attribute")
    if pred:
        for name, offs in (("lane_confidence", lane_fo), ("te_confidence", te_fo)):
            bad = np.flatnonzero(~np.isfinite((per_lane[name] if name in per_lane else per_te[name])[1]))
            if bad.size:
                fail(_frame_of(offs, bad[0]), "confidences must be finite", name)
    for key_a, key_b, limit_rows, limit_cols in (("lclc_from", "lclc_to", n_lanes, n_lanes),
                                                 ("lcte_lane", "lcte_element", n_lanes, n_te)):
        oa, va, vb, vc = edges[key_a]
        owner = np.repeat(np.arange(n), np.diff(oa))
        bad = np.flatnonzero((va < 0) | (vb < 0) | (va >= limit_rows[owner]) | (vb >= limit_cols[owner]))
        if bad.size:
            fail(int(owner[bad[0]]), "edge endpoints out of range", f"{key_a}/{key_b}")
        if pred and not np.isfinite(vc).all():
            fail(int(owner[np.flatnonzero(~np.isfinite(vc))[0]]), "edge confidences must be finite", key_a)

    lane_ids = per_lane["lane_id"][1]
    te_ids = per_te["te_id"][1]
    te_cat = per_te["te_category"][1]
    out: List[Frame] = []
    for f in range(n):
        a, b = int(lane_fo[f]), int(lane_fo[f + 1])
        ta, tb = int(te_fo[f]), int(te_fo[f + 1])
        L, T = b - a, tb - ta
        lids, tids = lane_ids[a:b], te_ids[ta:tb]
        if pred and len(set(lids) | set(tids)) != L + T:
            fail(f, "an id is used twice in this frame", "lane_id/te_id")
        ranks = lane_rank[a:b]
        lo, hi = int(pt_off[a]), int(pt_off[b])
        xyz = xyz_flat[lo:hi].reshape(-1, 3)
        widest = RANK_DTYPE[int(ranks.max())] if L else np.float64
        mats = []
        for key, shape in (("lclc_from", (L, L)), ("lcte_lane", (L, T))):
            oa, va, vb, vc = edges[key]
            ea, eb = int(oa[f]), int(oa[f + 1])
            e = Edges(shape, va[ea:eb], vb[ea:eb], vc[ea:eb])
            mats.append(e if pred else e.dense())
        offsets = (pt_off[a : b + 1] - pt_off[a]) // 3
        out.append(
            Frame(
                token=tokens[f],
                lane_xyz=xyz.astype(widest, copy=False),
                lane_offsets=offsets.astype(np.int64),
                lane_rank=ranks,
                lane_conf=per_lane["lane_confidence"][1][a:b] if pred else None,
                te_boxes=boxes_all[ta:tb].reshape(T, 2, 2).astype(np.float64),
                te_box_rank=te_rank[ta:tb],
                te_attr=attrs_all[ta:tb],
                te_conf=per_te["te_confidence"][1][ta:tb] if pred else None,
                lclc=mats[0],
                lcte=mats[1],
                lane_ids=tuple(lids),
                te_ids=tuple(tids),
                te_category=tuple(te_cat[ta:tb]),
            )
        )
    return out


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
    _, pq = _pa()
    if not os.path.isfile(source):
        raise InputError("no such file", source=source)
    try:
        meta = pq.read_schema(source).metadata or {}
    except Exception as exc:
        raise InputError(f"not a readable Parquet file ({_short(exc)})", source=source) from None
    kind = meta.get(_META_KIND, b"").decode()
    if meta.get(_META_FORMAT) != FORMAT_NAME.encode() or kind not in ("predictions", "ground_truth"):
        raise InputError(f"not an olv2bench Parquet file (no '{_META_FORMAT.decode()}' key in its metadata)",
                         source=source)
    return kind


def read_predictions(path) -> Predictions:
    """Read an olv2bench Parquet prediction file."""
    source = os.fspath(path)
    frames, meta = _read_frames(source, "predictions")
    try:
        metadata = json.loads(meta.get(_META_SUBMISSION, b"{}").decode() or "{}")
    except ValueError:
        raise InputError("its submission metadata is not valid JSON", source=source) from None
    return Predictions(frames=_tokens_unique(frames, source), metadata=metadata, source=source)


def read_ground_truth(path) -> GroundTruth:
    """Read an olv2bench Parquet ground-truth file."""
    source = os.fspath(path)
    frames, _ = _read_frames(source, "ground_truth")
    return GroundTruth(frames=_tokens_unique(frames, source), source=source)

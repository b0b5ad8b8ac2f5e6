"""olv2bench's Parquet format for lane-segment predictions and ground truth.

The lane-segment sibling of :mod:`olv2bench.io.parquet_io` (format name
``olv2bench-lanesegment-frames``): one row a frame; lane segments, areas,
traffic elements and topology edges are list columns. Each line's points are
stored flat (``x0, y0, z0, x1, ...``) in the narrowest float type that holds
every value of the column exactly, with the line's given precision beside it
(``*_bits``), so reading gives back the arrays the metrics read, bit for bit.
Topology is stored as edges; for predictions only edges with confidence above
0.5 by default (no other entry can change TOP_ll or TOP_lt).

Columns (``[]`` a list a frame, ``[[]]`` a list of lists):

* ``split``, ``segment_id``, ``timestamp``: str
* ``ls_id`` [], ``ls_centerline`` / ``ls_left_laneline`` / ``ls_right_laneline`` [[]],
  ``ls_centerline_bits`` / ``ls_left_laneline_bits`` / ``ls_right_laneline_bits`` [] (16, 32, 64),
  ``ls_confidence`` [] (predictions), ``ls_intersection`` [] (bool, ground truth, optional: a
  frame's ``is_intersection_or_connector`` flags, null where a segment lacks the flag; files
  without the column read as frames without flags)
* ``area_id`` [], ``area_category`` [], ``area_points`` [[]], ``area_points_bits`` [],
  ``area_confidence`` [] (predictions)
* ``te_id`` [], ``te_category`` [], ``te_attribute`` [], ``te_box`` [[4]], ``te_box_bits`` [],
  ``te_confidence`` [] (predictions)
* ``lsls_from``, ``lsls_to``, ``lste_lane``, ``lste_element`` [] (int32), and
  ``lsls_confidence``, ``lste_confidence`` [] (predictions)

Files are written and read with the machinery of :mod:`olv2bench.io.parquet_io`:
written atomically (:mod:`olv2bench.io._atomic`) with page checksums; read
only after the footer's declared sizes fit the decode budget
(:mod:`olv2bench.io._parquet_meta`), with checksums verified, strings kept
dictionary-encoded and each row group checked against its declared size.
"""

from __future__ import annotations

import json
import os
from typing import Any, Dict, List, Mapping, Optional

import numpy as np

from ..constants import EDGE_CONFIDENCE_THRESHOLD, INT64_MAX, INT64_MIN, NUM_ATTRIBUTES, Task
from ..errors import InputError
from ..frames.checks import MIN_POINTS_GT, MIN_POINTS_PRED, box_problem, edge_problem, lane_problem
from ..frames.dataset import FrameMeta, GroundTruth, Predictions
from ..frames.fields import RANK_DTYPE, TrafficElements
from ..frames.frame import INTERSECTION_KEY, as_token, check_unique_ids, narrowest_rank
from ..frames.lanesegment import LaneSegmentFrame, ls_gt_frame, ls_pred_frame
from ..frames.polylines import Polylines
from ..frames.rules import warn_out_of_range
from ..jsonable import to_jsonable
from ._atomic import AtomicFile
from .parquet_common import (
    BITS_OF_RANK,
    META_COLUMNS,
    META_EDGES,
    META_FORMAT,
    META_KIND,
    META_SUBMISSION,
    META_VERSION,
    RANK_LUT,
    RANK_OF_BITS,
    WRITE_OPTIONS,
    check_declared,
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
)
from .pickle_io import ls_frame_to_official  # noqa: F401  (re-exported: it used to live here)

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "is_lanesegment_parquet", "ls_parquet_kind", "parquet_task", "write_ls_predictions",
           "write_ls_ground_truth", "read_ls_predictions", "read_ls_ground_truth"]

FORMAT_NAME = "olv2bench-lanesegment-frames"
FORMAT_VERSION = "2"
#: Versions this reader accepts; version 1 files have no ``source`` / ``source_id`` columns (the frames'
#: ``meta_data``).
READ_VERSIONS = ("1", "2")
_EDGE_THRESHOLD = EDGE_CONFIDENCE_THRESHOLD
_LINES = (("centerline", "centerline"), ("left_laneline", "left"), ("right_laneline", "right"))


def _schema_meta(source: str) -> Dict[bytes, bytes]:
    """The key-value metadata of a Parquet file, read only after its footer fits the budgets."""
    _, pq = pyarrow_modules()
    check_declared(source, check_source(source))
    try:
        return dict(pq.read_schema(source).metadata or {})
    except MemoryError:
        raise InputError("not a readable Parquet file (its footer is too large)", source=source) from None
    except Exception as exc:
        raise InputError(f"not a readable Parquet file ({short_error(exc)})", source=source) from None


def parquet_task(path) -> Optional[Task]:
    """The task of an olv2bench Parquet file, from its metadata; None where its footer cannot be read.

    A readable Parquet file that is not of this format is taken as the
    centerline format's: its own reader says if it is not that either.
    """
    try:
        meta = _schema_meta(os.fspath(path))
    except InputError:  # not readable: the caller's reader reports it
        return None
    return Task.LANESEGMENT if meta.get(META_FORMAT) == FORMAT_NAME.encode() else Task.CENTERLINE


def is_lanesegment_parquet(path) -> bool:
    """Whether ``path`` is a Parquet file of this format (by its metadata)."""
    return parquet_task(path) is Task.LANESEGMENT


def ls_parquet_kind(path) -> str:
    """``"predictions"`` or ``"ground_truth"``, from a lane-segment Parquet file's metadata."""
    source = os.fspath(path)
    kind = meta_text(_schema_meta(source), META_KIND, source)
    if kind not in ("predictions", "ground_truth"):
        raise InputError(f"metadata key '{META_KIND.decode()}' is {shown_text(kind)}", source=source)
    return kind


def _flat(points: np.ndarray) -> np.ndarray:
    return np.asarray(points, dtype=np.float64).reshape(-1)


def _columns(frames: List[LaneSegmentFrame], pred: bool, keep_all_edges: bool) -> Dict[str, list]:
    cols: Dict[str, list] = {k: [] for k in ("split", "segment_id", "timestamp")}

    def put(name: str, value: Any) -> None:
        cols.setdefault(name, []).append(value)

    for fr in frames:
        split, seg, ts = fr.token
        put("split", split)
        put("segment_id", seg)
        put("timestamp", ts)
        put("ls_id", list(fr.lane_ids) if fr.lane_ids else list(range(fr.num_lanes)))
        if not pred:
            flags = fr.lane_intersection
            put("ls_intersection", None if flags is None else [bool(v) for v in flags])
        for key, side in _LINES:
            poly = getattr(fr, side)
            put(f"ls_{key}", [_flat(poly.line(i)) for i in range(poly.count)])
            put(f"ls_{key}_bits", [BITS_OF_RANK[int(r)] for r in poly.rank])
        put("area_id", list(fr.area_ids) if fr.area_ids else list(range(fr.num_areas)))
        put("area_category", [int(c) for c in fr.area_category])
        put("area_points", [_flat(fr.area.line(i)) for i in range(fr.num_areas)])
        put("area_points_bits", [BITS_OF_RANK[int(r)] for r in fr.area.rank])
        put("te_id", list(fr.elements.ids) if fr.elements.ids else list(range(fr.num_elements)))
        put("te_category", list(fr.elements.category) if fr.elements.category else [None] * fr.num_elements)
        put("te_attribute", [int(a) for a in fr.elements.attr])
        put("te_box", [fr.elements.boxes[j].reshape(-1) for j in range(fr.num_elements)])
        put("te_box_bits", [BITS_OF_RANK[int(r)] for r in fr.elements.box_rank])
        for name, mat, a, b in (("lsls", fr.topology_ll, "from", "to"), ("lste", fr.topology_lt, "lane", "element")):
            m = np.asarray(mat, dtype=np.float64)
            sel = (m != 0) if (not pred or keep_all_edges) else (m > _EDGE_THRESHOLD)
            i, j = np.nonzero(sel)
            put(f"{name}_{a}", i.astype(np.int32))
            put(f"{name}_{b}", j.astype(np.int32))
            if pred:
                put(f"{name}_confidence", m[i, j])
        if pred:
            put("ls_confidence", np.asarray(fr.lane_conf, dtype=np.float64))
            put("area_confidence", np.asarray(fr.area_conf, dtype=np.float64))
            put("te_confidence", np.asarray(fr.elements.conf, dtype=np.float64))
    if not frames:  # no frame to name the columns: every column the reader expects, empty
        pa, _ = pyarrow_modules()
        for name, _typ in _expected_schema(pa, "predictions" if pred else "ground_truth"):
            cols.setdefault(name, [])
    return cols


_FLOATS = ("ls_centerline", "ls_left_laneline", "ls_right_laneline", "area_points", "te_box",
           "ls_confidence", "area_confidence", "te_confidence", "lsls_confidence", "lste_confidence")
_NESTED = ("ls_centerline", "ls_left_laneline", "ls_right_laneline", "area_points", "te_box")


def _ids_type(pa, rows: List[list]):
    ids = [i for row in rows for i in row]
    ints = all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) and INT64_MIN <= int(i) <= INT64_MAX for i in ids)
    return pa.int64() if ints else pa.string()


def _write(frames: List[LaneSegmentFrame], path, pred: bool, metadata: Optional[dict], keep_all_edges: bool,
           row_group_frames: int = 256, frame_meta: Optional[Mapping[Any, FrameMeta]] = None) -> int:
    pa, pq = pyarrow_modules()
    target = os.fspath(path)
    cols = _columns(frames, pred, keep_all_edges)
    if not pred and all(v is None for v in cols.get("ls_intersection", [])):
        cols.pop("ls_intersection", None)  # no frame has flags: no column
    if not pred and frame_meta:  # the frames' source and log (no columns where none is known)
        cols.update(meta_columns([fr.token for fr in frames], frame_meta))
    fields = [pa.field(k, pa.string(), nullable=False) for k in ("split", "segment_id", "timestamp")]
    arrays = {k: cols[k] for k in ("split", "segment_id", "timestamp")}
    for name, values in cols.items():
        if name in arrays:
            continue
        if name in _FLOATS:
            flat = [x for row in values for x in (row if name in _NESTED else [row])]
            rank = narrowest_rank(np.concatenate([np.asarray(x, np.float64).reshape(-1) for x in flat])) if flat else 1
            ftype = {0: pa.float16(), 1: pa.float32(), 2: pa.float64()}[rank]
            dt = RANK_DTYPE[rank]
            if name in _NESTED:
                typ = pa.list_(pa.list_(ftype, 4)) if name == "te_box" else pa.list_(pa.list_(ftype))
                arrays[name] = [[np.asarray(x, dtype=dt) for x in row] for row in values]
            else:
                typ = pa.list_(ftype)
                arrays[name] = [np.asarray(row, dtype=dt) for row in values]
        elif name in META_COLUMNS:  # before the id lists: source_id is one text a frame
            typ = pa.string()
            arrays[name] = values
        elif name.endswith("_id"):
            typ = pa.list_(_ids_type(pa, values))
            arrays[name] = [[str(i) if typ.value_type == pa.string() else int(i) for i in row] for row in values]
        elif name.endswith("_bits"):
            typ = pa.list_(pa.uint8())
            arrays[name] = values
        elif name == "ls_intersection":
            typ = pa.list_(pa.bool_())
            arrays[name] = values
        elif name == "te_category":  # integers (None where absent), or strings as the centerline format allows
            ints = all(c is None or (isinstance(c, (int, np.integer)) and not isinstance(c, bool)
                                     and INT64_MIN <= int(c) <= INT64_MAX) for row in values for c in row)
            typ = pa.list_(pa.int64() if ints else pa.string())
            arrays[name] = [[None if c is None else (int(c) if ints else str(c)) for c in row] for row in values]
        elif name in ("area_category", "te_attribute"):
            typ = pa.list_(pa.int64())
            arrays[name] = values
        else:  # edge indices
            typ = pa.list_(pa.int32())
            arrays[name] = values
        fields.append(pa.field(name, typ))
    meta = {
        META_FORMAT: FORMAT_NAME.encode(),
        META_VERSION: FORMAT_VERSION.encode(),
        META_KIND: (b"predictions" if pred else b"ground_truth"),
        META_SUBMISSION: json.dumps(to_jsonable(metadata or {})).encode(),
        META_EDGES: (b"all" if keep_all_edges else b"above-0.5") if pred else b"gt",
    }
    schema = pa.schema(fields).with_metadata(meta)
    table = pa.Table.from_pydict(arrays, schema=schema)
    with AtomicFile(target) as fh:  # complete or absent; OS errors are InputError naming the file
        pq.write_table(table, fh, row_group_size=max(1, int(row_group_frames)), **WRITE_OPTIONS)
    return len(frames)


def write_ls_predictions(predictions: Predictions, path, keep_all_edges: bool = False,
                         row_group_frames: int = 256) -> int:
    """Write lane-segment predictions. Returns the number of frames."""
    return _write(_ls_frames(predictions.frames.values()), path, True, predictions.metadata, keep_all_edges,
                  row_group_frames)


def write_ls_ground_truth(ground_truth: GroundTruth, path, row_group_frames: int = 256) -> int:
    """Write lane-segment ground truth. Returns the number of frames."""
    return _write(_ls_frames(ground_truth.frames.values()), path, False, None, False, row_group_frames,
                  ground_truth.meta)


def _ls_frames(frames) -> List[LaneSegmentFrame]:
    out = list(frames)
    if not all(isinstance(f, LaneSegmentFrame) for f in out):
        raise TypeError("the lane-segment Parquet writers need lane-segment frames")
    return out


class _Column:
    """A list column as numpy: frame ``f`` holds entries ``offsets[f]:offsets[f + 1]``.

    For a list of lists, ``inner`` gives each entry's span in ``values``.
    """

    def __init__(self, table, name: str) -> None:
        if name not in table.column_names:
            raise InputError(f"missing column {name!r}", field=name)
        arr = table.column(name).combine_chunks()
        if arr.null_count:
            raise InputError("null entries", field=name)
        self.offsets = numpy_of(arr.offsets).astype(np.int64)
        inner = arr.values
        self.inner: Optional[np.ndarray] = None
        if hasattr(inner, "offsets") or hasattr(inner.type, "list_size"):
            if inner.null_count:
                raise InputError("a null entry in a list (a line or box)", field=name)
            if hasattr(inner, "offsets"):
                self.inner = numpy_of(inner.offsets).astype(np.int64)
                inner = inner.values
            else:
                self.inner = np.arange(len(inner) + 1, dtype=np.int64) * inner.type.list_size
                inner = fixed_list_values(inner)
        if inner.null_count and name not in ("te_category",):
            raise InputError("null values", field=name)
        pa, _ = pyarrow_modules()
        if pa.types.is_floating(inner.type) or (pa.types.is_integer(inner.type) and not inner.null_count):
            self.values = numpy_of(inner)
        else:
            self.values = np.asarray(inner.to_pylist(), dtype=object)

    def frame(self, f: int) -> np.ndarray:
        return self.values[self.offsets[f] : self.offsets[f + 1]]

    def lines(self, f: int) -> List[np.ndarray]:
        assert self.inner is not None
        lo, hi = self.offsets[f], self.offsets[f + 1]
        return [self.values[self.inner[k] : self.inner[k + 1]] for k in range(lo, hi)]


def _lines(flat_rows: List[np.ndarray], bits: np.ndarray, field: str) -> List[np.ndarray]:
    out = []
    for i, (flat, b) in enumerate(zip(flat_rows, bits.tolist())):
        rank = RANK_OF_BITS.get(int(b))
        if rank is None:
            raise InputError(f"precision must be 16, 32 or 64 bits, got {b}", field=f"{field}[{i}]")
        if flat.size % 3:
            raise InputError(f"expected x, y, z triples, got {flat.size} numbers", field=f"{field}[{i}]")
        out.append(flat.reshape(-1, 3).astype(RANK_DTYPE[rank], copy=False))
    return out


def _ids(values: np.ndarray) -> list:
    return values.tolist()


def _flags(table) -> Optional[List[Optional[list]]]:
    """Each frame's ``ls_intersection`` list (None for a null entry), or None for a file without the column."""
    if "ls_intersection" not in table.column_names:
        return None
    pa, _ = pyarrow_modules()
    arr = table.column("ls_intersection").combine_chunks()
    if not (pa.types.is_list(arr.type) and pa.types.is_boolean(arr.type.value_type)):
        raise InputError(f"expected lists of booleans, got {short_error(arr.type)}", field="ls_intersection")
    return arr.to_pylist()


def _frame_dict(cols: Dict[str, _Column], f: int, pred: bool, flags: Optional[list] = None) -> dict:
    """Frame ``f`` as the official per-frame dict (``flags``: its ``ls_intersection`` entry, GT only)."""
    ls_id = _ids(cols["ls_id"].frame(f))
    te_id = _ids(cols["te_id"].frame(f))
    L, T = len(ls_id), len(te_id)
    lines = {key: _lines(cols[f"ls_{key}"].lines(f), cols[f"ls_{key}_bits"].frame(f), f"ls_{key}") for key, _ in _LINES}
    conf = cols["ls_confidence"].frame(f).tolist() if pred else None
    if flags is not None and len(flags) != L:
        raise InputError(f"has {len(flags)} flags for {L} lane segments", field="ls_intersection")
    segments = []
    for i in range(L):
        seg: Dict[str, Any] = {"id": ls_id[i]}
        seg.update({key: lines[key][i] for key, _ in _LINES})
        if conf is not None:
            seg["confidence"] = conf[i]
        if flags is not None and flags[i] is not None:
            seg[INTERSECTION_KEY] = flags[i]
        segments.append(seg)
    area_pts = _lines(cols["area_points"].lines(f), cols["area_points_bits"].frame(f), "area_points")
    area_id, area_cat = _ids(cols["area_id"].frame(f)), cols["area_category"].frame(f).tolist()
    area_conf = cols["area_confidence"].frame(f).tolist() if pred else None
    areas = []
    for i, pts in enumerate(area_pts):
        a: Dict[str, Any] = {"id": area_id[i], "category": area_cat[i], "points": pts}
        if area_conf is not None:
            a["confidence"] = area_conf[i]
        areas.append(a)
    boxes = cols["te_box"].lines(f)
    te_bits = cols["te_box_bits"].frame(f).tolist()
    te_cat, te_attr = cols["te_category"].frame(f).tolist(), cols["te_attribute"].frame(f).tolist()
    te_conf = cols["te_confidence"].frame(f).tolist() if pred else None
    elements = []
    for j in range(T):
        rank = RANK_OF_BITS.get(int(te_bits[j]))
        if rank is None:
            raise InputError("precision must be 16, 32 or 64 bits", field=f"te_box_bits[{j}]")
        te: Dict[str, Any] = {"id": te_id[j], "category": te_cat[j], "attribute": te_attr[j],
                              "points": np.asarray(boxes[j], dtype=np.float64).reshape(2, 2).astype(RANK_DTYPE[rank])}
        if te_conf is not None:
            te["confidence"] = te_conf[j]
        elements.append(te)
    out: Dict[str, Any] = {"lane_segment": segments, "area": areas, "traffic_element": elements}
    for name, shape, src, dst in (("lsls", (L, L), "from", "to"), ("lste", (L, T), "lane", "element")):
        m = np.zeros(shape, dtype=np.float64 if pred else np.int8)
        rows_i = cols[f"{name}_{src}"].frame(f).astype(np.int64)
        cols_j = cols[f"{name}_{dst}"].frame(f).astype(np.int64)
        if len(rows_i) != len(cols_j) or (len(rows_i) and (rows_i.min() < 0 or cols_j.min() < 0
                                                            or rows_i.max() >= shape[0] or cols_j.max() >= shape[1])):
            raise InputError(f"edge indices out of range for shape {shape}", field=f"{name}_{src}")
        m[rows_i, cols_j] = cols[f"{name}_confidence"].frame(f) if pred else 1
        out[f"topology_{name}"] = m
    return out


def _rank_of(bits: np.ndarray) -> Optional[int]:
    """The one precision (0, 1, 2) that every entry of ``bits`` gives, or None."""
    if len(bits) == 0:
        return 1
    first = int(bits[0])
    if first not in RANK_OF_BITS or not (bits == first).all():
        return None
    return RANK_OF_BITS[first]


def _fast_polylines(col: _Column, bits: _Column, counts: np.ndarray, min_points: int) -> Optional[list]:
    """Every frame's :class:`Polylines` of one line column at once, or None to take the per-frame path.

    Taken when the row group's lines all have one precision, hold ``x, y, z``
    triples, at least ``min_points`` each, finite: then each frame's lines,
    cast to that precision and concatenated, are exactly what the per-frame
    path builds from the same column.
    """
    inner = col.inner
    if inner is None or not np.array_equal(np.diff(col.offsets), counts) or \
            not np.array_equal(np.diff(bits.offsets), counts):
        return None
    rank = _rank_of(bits.values)
    values = col.values
    if rank is None or values.dtype.kind != "f":
        return None
    sizes = np.diff(inner)
    if len(sizes) and (sizes.min() < 3 * min_points or (sizes % 3).any()):
        return None
    xyz = values.astype(RANK_DTYPE[rank])  # a copy, in the precision the lines were given in
    if not np.isfinite(xyz).all():
        return None
    xyz = xyz.reshape(-1, 3)
    line_at = col.offsets
    out = []
    for f in range(len(counts)):
        lo, hi = int(line_at[f]), int(line_at[f + 1])
        if lo == hi:
            out.append(Polylines.empty())
            continue
        start = int(inner[lo]) // 3
        offsets = inner[lo:hi + 1] // 3 - start
        out.append(Polylines(xyz[start:start + int(offsets[-1])], offsets, np.full(hi - lo, rank, np.int8)))
    return out


def _fast_numbers(col: _Column, counts: np.ndarray, kinds: str) -> Optional[np.ndarray]:
    """A flat numeric column whose frames hold ``counts`` entries each, or None."""
    if col.inner is not None or not np.array_equal(np.diff(col.offsets), counts) or col.values.dtype.kind not in kinds:
        return None
    return col.values


def _fast_frames(cols: Dict[str, _Column], pred: bool,
                 flags: Optional[List[Optional[list]]] = None) -> Optional[List[Dict[str, Any]]]:
    """The frames of a row group built column by column (their fields but the token), or None where a frame
    needs the per-frame checks.

    Builds exactly the frames :func:`_frame_dict` and the frame builder give
    for a well-formed row group (consistent list lengths, valid precisions,
    finite numbers, attributes in range, edges inside their matrices, unique
    ids in prediction frames, as many intersection flags as segments);
    anything else returns None and the row group is read frame by frame,
    which names the first problem as before. ``flags``: each GT frame's
    ``ls_intersection`` entry (see :func:`_flags`).
    """
    counts_l, counts_a, counts_t = (np.diff(cols[k].offsets) for k in ("ls_id", "area_id", "te_id"))
    min_points = MIN_POINTS_PRED if pred else MIN_POINTS_GT
    found = [_fast_polylines(cols[f"ls_{key}"], cols[f"ls_{key}_bits"], counts_l, min_points) for key, _ in _LINES]
    areas = _fast_polylines(cols["area_points"], cols["area_points_bits"], counts_a, min_points)
    lines = [x for x in found if x is not None]
    if len(lines) != len(found) or areas is None:
        return None
    area_cat = _fast_numbers(cols["area_category"], counts_a, "i")
    te_attr = _fast_numbers(cols["te_attribute"], counts_t, "iu")
    te_bits = _fast_numbers(cols["te_box_bits"], counts_t, "iu")
    if area_cat is None or te_attr is None or te_bits is None:
        return None
    if len(te_attr) and (te_attr.min() < 0 or te_attr.max() >= NUM_ATTRIBUTES):
        return None
    te_rank = np.full(len(te_bits), -1, dtype=np.int8)
    for bits, rank in RANK_OF_BITS.items():
        te_rank[te_bits == bits] = rank
    boxes = cols["te_box"]
    if (te_rank < 0).any() or boxes.inner is None or not np.array_equal(np.diff(boxes.offsets), counts_t) \
            or (np.diff(boxes.inner) != 4).any() or boxes.values.dtype.kind != "f":
        return None
    box64 = boxes.values.astype(np.float64).reshape(-1, 2, 2)
    for rank in (0, 1):  # each box through its own precision, as _box reads it
        sel = te_rank == rank
        if sel.any():
            box64[sel] = box64[sel].astype(RANK_DTYPE[rank]).astype(np.float64)
    if not np.isfinite(box64).all():
        return None
    conf = {}
    if pred:
        for name, counts in (("ls", counts_l), ("area", counts_a), ("te", counts_t)):
            values = _fast_numbers(cols[f"{name}_confidence"], counts, "f")
            if values is None or not np.isfinite(values).all():
                return None
            conf[name] = values.astype(np.float64)
    edges = {}
    for name, src, dst in (("lsls", "from", "to"), ("lste", "lane", "element")):
        rows_c, cols_c = cols[f"{name}_{src}"], cols[f"{name}_{dst}"]
        counts = np.diff(rows_c.offsets)
        rows_v, cols_v = _fast_numbers(rows_c, counts, "iu"), _fast_numbers(cols_c, counts, "iu")
        values = _fast_numbers(cols[f"{name}_confidence"], counts, "f") if pred else None
        if rows_v is None or cols_v is None or (pred and (values is None or not np.isfinite(values).all())):
            return None
        edges[name] = (rows_c.offsets, rows_v.astype(np.int64), cols_v.astype(np.int64), values)
    at = {k: cols[k].offsets for k in ("ls_id", "area_id", "te_id")}
    ids = {k: cols[k].values for k in ("ls_id", "area_id", "te_id")}
    te_cat = cols["te_category"]
    if te_cat.inner is not None or not np.array_equal(np.diff(te_cat.offsets), counts_t):
        return None
    frames = []
    for f in range(len(counts_l)):
        l0, l1 = int(at["ls_id"][f]), int(at["ls_id"][f + 1])
        a0, a1 = int(at["area_id"][f]), int(at["area_id"][f + 1])
        t0, t1 = int(at["te_id"][f]), int(at["te_id"][f + 1])
        L, T = l1 - l0, t1 - t0
        lane_ids, area_ids, te_ids = (tuple(ids[k][lo:hi].tolist()) for k, lo, hi in
                                      (("ls_id", l0, l1), ("area_id", a0, a1), ("te_id", t0, t1)))
        if pred:
            try:
                for group in (("lane_segment", lane_ids), ("area", area_ids), ("traffic_element", te_ids)):
                    check_unique_ids((group,))
            except InputError:
                return None
        mats = []
        for name, shape in (("lsls", (L, L)), ("lste", (L, T))):
            offsets, rows_v, cols_v, values = edges[name]
            e0, e1 = int(offsets[f]), int(offsets[f + 1])
            ri, cj = rows_v[e0:e1], cols_v[e0:e1]
            if e1 > e0 and (ri.min() < 0 or cj.min() < 0 or ri.max() >= shape[0] or cj.max() >= shape[1]):
                return None
            if 0 in shape:
                mats.append(np.zeros(shape, dtype=np.float64))
                continue
            if values is None:  # ground truth
                m = np.zeros(shape, dtype=np.float64)
                m[ri, cj] = 1
            else:
                # Predicted confidences in the precision they are stored in, at least float32 (float16
                # arithmetic is slow; the values are the same): TOP reads them as float64.
                m = np.zeros(shape, dtype=np.result_type(values.dtype, np.float32))
                m[ri, cj] = values[e0:e1]
            mats.append(m)
        # The GT flags as the frame builder reads them: an array where every segment has one.
        flag_list = None if flags is None else flags[f]
        if flag_list is not None and len(flag_list) != L:
            return None
        intersection = None
        if not pred and (L == 0 or (flag_list is not None and all(v is not None for v in flag_list))):
            intersection = np.asarray(flag_list if flag_list is not None else [], dtype=bool)
        frames.append(dict(
            lane_intersection=intersection,
            centerline=lines[0][f],
            left=lines[1][f],
            right=lines[2][f],
            lane_conf=conf["ls"][l0:l1] if pred else None,
            area=areas[f],
            area_category=area_cat[a0:a1].astype(np.int64),
            area_conf=conf["area"][a0:a1] if pred else None,
            elements=TrafficElements(
                boxes=box64[t0:t1],
                box_rank=te_rank[t0:t1],
                attr=te_attr[t0:t1].astype(np.int64),
                conf=conf["te"][t0:t1] if pred else None,
                ids=te_ids,
                category=tuple(te_cat.values[t0:t1].tolist()),
            ),
            ll=mats[0],
            lt=mats[1],
            lane_ids=lane_ids,
            area_ids=area_ids,
        ))
    return frames


def _expected_schema(pa, kind: str):
    """The columns a file of ``kind`` must have and their types (floats of any width; ids and
    categories int64 or strings, as :func:`olv2bench.io.parquet_common.compatible_type` reads them)."""
    floats = pa.list_(pa.float64())
    lines = pa.list_(pa.list_(pa.float64()))
    ints = pa.list_(pa.int64())
    bits = pa.list_(pa.uint8())
    edges = pa.list_(pa.int32())
    fields = [(k, pa.string()) for k in ("split", "segment_id", "timestamp")] + [("ls_id", ints)]
    for key, _ in _LINES:
        fields += [(f"ls_{key}", lines), (f"ls_{key}_bits", bits)]
    fields += [("area_id", ints), ("area_category", ints), ("area_points", lines), ("area_points_bits", bits),
               ("te_id", ints), ("te_category", ints), ("te_attribute", ints),
               ("te_box", pa.list_(pa.list_(pa.float64(), 4))), ("te_box_bits", bits),
               ("lsls_from", edges), ("lsls_to", edges), ("lste_lane", edges), ("lste_element", edges)]
    if kind == "predictions":
        fields += [(name, floats) for name in _PRED_COLUMNS]
    else:
        fields.append(("ls_intersection", pa.list_(pa.bool_())))
        fields += [(name, pa.string()) for name in META_COLUMNS]
    return fields


#: Columns a file may lack.
_OPTIONAL = ("ls_intersection",) + META_COLUMNS
#: Per-frame lists that hold one entry per lane segment, area, traffic element or edge, by the list they follow.
_SAME_LENGTH = {
    "ls_id": ("ls_centerline", "ls_centerline_bits", "ls_left_laneline", "ls_left_laneline_bits",
              "ls_right_laneline", "ls_right_laneline_bits", "ls_confidence"),
    "area_id": ("area_category", "area_points", "area_points_bits", "area_confidence"),
    "te_id": ("te_category", "te_attribute", "te_box", "te_box_bits", "te_confidence"),
    "lsls_from": ("lsls_to", "lsls_confidence"),
    "lste_lane": ("lste_element", "lste_confidence"),
}
_WHAT = {"ls_id": "lane segments", "area_id": "areas", "te_id": "traffic elements", "lsls_from": "edges",
         "lste_lane": "edges"}


def _frame_of(offsets: np.ndarray, index: int) -> int:
    """The frame whose slice of a list column holds entry ``index``."""
    return int(np.searchsorted(offsets, index, side="right")) - 1


def _check_columns(cols: Dict[str, "_Column"], pred: bool, fail) -> None:
    """The frame rules of :mod:`olv2bench.frames.checks` on whole columns of a row group, before any frame is built.

    Every per-item list of a frame has as many entries as the item ids; every line holds x, y, z triples
    of numbers its declared precision holds exactly (finite, enough points); boxes likewise; edges in range
    and none twice. ``fail(frame, message, field)`` raises.
    """
    for lead, others in _SAME_LENGTH.items():
        want = np.diff(cols[lead].offsets)
        for name in others:
            if name not in cols:
                continue
            got = np.diff(cols[name].offsets)
            if not np.array_equal(got, want):
                f = int(np.flatnonzero(got != want)[0])
                fail(f, f"has {got[f]} entries for {want[f]} {_WHAT[lead]} (column {lead})", name)
    lines = [(f"ls_{key}", "lane_segment", key) for key, _ in _LINES] + [("area_points", "area", "points")]
    for name, kind, key in lines:
        col = cols[name]
        assert col.inner is not None
        values = col.values
        if values.dtype.kind != "f":  # the schema check admits only floats
            fail(0, f"expected numbers, got {values.dtype}", name)
        inner = col.inner - col.inner[0]
        counts = np.diff(inner)
        bad = np.flatnonzero(counts % 3)
        if bad.size:
            f = _frame_of(col.offsets, int(bad[0]))
            fail(f, f"expected x, y, z triples, got {int(counts[bad[0]])} numbers (column {name})",
                 f"{kind}[{int(bad[0]) - int(col.offsets[f])}].{key}")
        ranks = RANK_LUT[np.clip(cols[f"{name}_bits"].values.astype(np.int64), 0, 64)]
        flat = values[int(col.inner[0]) : int(col.inner[-1])]
        problem = lane_problem(flat.reshape(-1, 3), inner // 3, ranks, MIN_POINTS_PRED if pred else MIN_POINTS_GT)
        if problem:
            f = _frame_of(col.offsets, problem[0])
            fail(f, f"{problem[1]} (columns {name}, {name}_bits)", f"{kind}[{problem[0] - int(col.offsets[f])}].{key}")
    box = cols["te_box"]
    if box.values.dtype.kind != "f":
        fail(0, f"expected numbers, got {box.values.dtype}", "te_box")
    ranks = RANK_LUT[np.clip(cols["te_box_bits"].values.astype(np.int64), 0, 64)]
    problem = box_problem(box.values.reshape(-1, 2, 2), ranks)
    if problem:
        f = _frame_of(box.offsets, problem[0])
        fail(f, f"{problem[1]} (columns te_box, te_box_bits)", f"traffic_element[{problem[0] - int(box.offsets[f])}].points")
    n_lanes, n_te = np.diff(cols["ls_id"].offsets), np.diff(cols["te_id"].offsets)
    for a, b, key, limit_cols in (("lsls_from", "lsls_to", "topology_lsls", n_lanes), ("lste_lane", "lste_element",
                                                                                        "topology_lste", n_te)):
        owner = np.repeat(np.arange(len(n_lanes)), np.diff(cols[a].offsets))
        problem = edge_problem(cols[a].values, cols[b].values, n_lanes[owner], limit_cols[owner], owner)
        if problem:
            fail(int(owner[problem[0]]), f"{problem[1]} (columns {a}, {b})", key)


_LIST_COLUMNS = ("ls_id", "ls_centerline", "ls_centerline_bits", "ls_left_laneline", "ls_left_laneline_bits",
                 "ls_right_laneline", "ls_right_laneline_bits", "area_id", "area_category", "area_points",
                 "area_points_bits", "te_id", "te_category", "te_attribute", "te_box", "te_box_bits",
                 "lsls_from", "lsls_to", "lste_lane", "lste_element")
_PRED_COLUMNS = ("ls_confidence", "area_confidence", "te_confidence", "lsls_confidence", "lste_confidence")


#: Leaf columns that may hold strings (read as dictionaries, decoded once however often repeated).
_STRING_LEAVES = ["split", "segment_id", "timestamp", "ls_id.list.element", "area_id.list.element",
                  "te_id.list.element"]


#: Integer columns that may not hold strings (ids and traffic-element categories may).
_INTEGERS_ONLY = ("area_category", "te_attribute")


def _check_schema(have, kind: str, source: str) -> None:
    """Refuse a file whose columns are missing or of another type than :func:`_expected_schema` gives."""
    pa, _ = pyarrow_modules()
    names = have.names
    for name, want in _expected_schema(pa, kind):
        if name not in names:
            if name in _OPTIONAL:
                continue
            raise InputError(f"missing column {name!r}", source=source, field=name)
        got = have.field(name).type
        if not compatible_type(got, want, pa) or (name in _INTEGERS_ONLY and not pa.types.is_integer(got.value_type)):
            raise InputError(f"column {name!r} has type {shown_text(got, 100, False)}, expected {want}",
                             source=source, field=name)


def _open(source: str, kind: str):
    """The Parquet file, checked as :mod:`.parquet_io` checks its own before decoding anything."""
    return open_checked(source, kind, FORMAT_NAME, READ_VERSIONS, _STRING_LEAVES,
                        lambda schema: _check_schema(schema, kind, source), "olv2bench lane-segment",
                        schema_on_failure=True)


def _read(path, kind: str, frame_meta: Optional[Dict[Any, FrameMeta]] = None):
    source = os.fspath(path)
    pf, meta, declared, size = _open(source, kind)
    pred = kind == "predictions"
    build = ls_pred_frame if pred else ls_gt_frame
    frames: Dict[Any, LaneSegmentFrame] = {}
    for rg, table in checked_row_groups(pf, declared, decode_budget(size), source):
        try:
            cols = {name: _Column(table, name) for name in _LIST_COLUMNS + (_PRED_COLUMNS if pred else ())}
            flags = None if pred else _flags(table)
            keys = []
            for k in ("split", "segment_id", "timestamp"):
                if k not in table.column_names:
                    raise InputError(f"missing column {k!r}", field=k)
                column = table.column(k).combine_chunks()
                if column.null_count:
                    raise InputError("a token part is null", field=k)
                keys.append(pylist(column))
            tokens = [as_token(raw, source=source) for raw in zip(*keys)]

            def fail(f: int, message: str, field: str, tokens: List[Any] = tokens) -> None:
                raise InputError(message, source=source, token=tokens[f], field=field)

            _check_columns(cols, pred, fail)
            if frame_meta is not None:
                read_meta_columns(table, tokens, frame_meta)
        except InputError as err:
            raise err.located(source=source) from None
        except MemoryError:
            raise InputError(f"row group {rg} does not fit in memory", source=source) from None
        except (KeyError, TypeError, ValueError, IndexError, OverflowError, AttributeError) as exc:
            raise InputError(f"malformed columns ({type(exc).__name__}: {short_error(exc)})", source=source) from None
        try:
            built = _fast_frames(cols, pred, flags)
        except (IndexError, TypeError, ValueError):
            built = None
        for f, token in enumerate(tokens):
            if token in frames:
                raise InputError("this frame appears twice", source=source, token=token)
            if built is not None:
                frames[token] = LaneSegmentFrame(token=token, **built[f])
                continue
            try:
                frames[token] = build(token, _frame_dict(cols, f, pred, None if flags is None else flags[f]))
            except InputError as err:
                raise err.located(source=source, token=token) from None
            except (IndexError, TypeError, ValueError) as exc:
                raise InputError(f"malformed row ({type(exc).__name__}: {short_error(exc)})", source=source,
                                 token=token) from None
    return frames, meta, source


def read_ls_predictions(path) -> Predictions:
    """Read an olv2bench lane-segment Parquet prediction file."""
    frames, meta, source = _read(path, "predictions")
    metadata = read_submission(meta, source)
    warn_out_of_range(frames.values(), "predictions", source)
    return Predictions(frames=frames, metadata=metadata, source=source, task="lanesegment")


def read_ls_ground_truth(path) -> GroundTruth:
    """Read an olv2bench lane-segment Parquet ground-truth file."""
    frame_meta: Dict[Any, FrameMeta] = {}
    frames, _, source = _read(path, "ground_truth", frame_meta)
    warn_out_of_range(frames.values(), "ground truth", source)
    return GroundTruth(frames=frames, source=source, task="lanesegment", meta=frame_meta)

"""The Parquet layer both tasks' formats share.

:mod:`olv2bench.io.parquet_io` (centerline frames) and
:mod:`olv2bench.io.parquet_lanesegment` (lane-segment frames) write and read
their files with these parts: the metadata keys, pyarrow's import and version
check, the budgeted opening (:func:`check_source`, :func:`check_declared`,
:func:`decode_budget`, :func:`checked_row_groups`: nothing is decoded beyond
what the footer declares, within a budget set by the file's size), the Arrow
to numpy helpers that avoid importing pandas and pyarrow.compute, the
precision columns' codes, the ``source`` / ``source_id`` columns, and the
short messages that quote user data. The format itself is in ``docs/format.md``.
"""

from __future__ import annotations

import functools
import json
import os
import re
import stat
import warnings
from typing import Any, Callable, Dict, Iterator, Mapping, Sequence, Tuple

import numpy as np

from ..errors import InputError
from ..frames.dataset import FrameMeta, make_frame_meta, submission_metadata
from ..frames.frame import Token
from ._atomic import os_error
from ._parquet_meta import Declared, MalformedParquet, read_declared_path

__all__ = ["WRITE_OPTIONS", "BITS_OF_RANK", "DECODE_FLOOR_BYTES", "EDGE_MODES", "MAX_DECODED_BYTES", "MAX_DECODE_RATIO", "META_COLUMNS",
           "META_EDGES", "META_FORMAT", "META_KIND", "META_SUBMISSION", "META_VERSION", "MIN_PYARROW", "RANK_LUT",
           "RANK_OF_BITS", "check_declared", "check_header", "check_source", "checked_row_groups", "compatible_type", "decode_budget",
           "fixed_list_values", "meta_columns", "meta_text", "numpy_of", "open_checked", "pyarrow_modules", "pylist", "read_meta_columns",
           "read_submission", "short_error", "shown_text", "validity", "warn_unchecked"]

#: Precision columns (``*_bits``): the bits of each float rank (0 float16, 1 float32, 2 float64) and back.
BITS_OF_RANK = {0: 16, 1: 32, 2: 64}
RANK_OF_BITS = {16: 0, 32: 1, 64: 2}
#: The rank of ``bits`` (0..64) is ``RANK_LUT[bits]``; -1 for a width that is not 16, 32 or 64.
RANK_LUT = np.full(65, -1, dtype=np.int8)
RANK_LUT[list(RANK_OF_BITS)] = list(RANK_OF_BITS.values())


#: Ground-truth columns of the frames' ``meta_data.source`` and ``meta_data.source_id`` (null where unknown).
META_COLUMNS = ("source", "source_id")
#: The file-level metadata keys: format name, format version, kind (predictions or ground_truth), the
#: submission's metadata (JSON) and which edges the file keeps.
META_FORMAT = b"olv2bench.format"
META_VERSION = b"olv2bench.format_version"
META_KIND = b"olv2bench.kind"
META_SUBMISSION = b"olv2bench.submission"
META_EDGES = b"olv2bench.edges"

#: Oldest pyarrow that writes and verifies page checksums (``write_page_checksum``,
#: ``page_checksum_verification``, both added to pyarrow in 15.0: apache/arrow#38360).
MIN_PYARROW = (15, 0)
#: How olv2bench writes Parquet: zstd, a CRC on every page, and version 1 data pages. A version 2 page keeps
#: the byte lengths of its levels in its header, which no checksum covers: one flipped bit there moves the
#: boundary between levels and values and reads as other numbers (pyarrow 27 writes version 2 by default).
#: In a version 1 page the levels are part of the checksummed data.
WRITE_OPTIONS: Dict[str, Any] = {"compression": "zstd", "write_page_checksum": True, "data_page_version": "1.0"}


def pyarrow_modules():
    """``(pyarrow, pyarrow.parquet)``, imported on first use; InputError without pyarrow >= 15."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise InputError("reading and writing Parquet needs pyarrow >= 15: pip install 'pyarrow>=15'") from None
    version = tuple(int(x) for x in re.findall(r"\d+", pa.__version__)[:2])
    if version < MIN_PYARROW:  # pragma: no cover - CI has a recent pyarrow
        raise InputError(f"Parquet needs pyarrow >= 15 (page checksums); this is pyarrow {pa.__version__}")
    return pa, pq


def meta_columns(tokens: Sequence[Token], meta: Mapping[Token, FrameMeta]) -> Dict[str, list]:
    """The :data:`META_COLUMNS` of frames ``tokens``: their source and log, None where unknown (either format)."""
    found = [meta.get(t) for t in tokens]
    return {"source": [None if m is None else m.source for m in found],
            "source_id": [None if m is None else m.source_id for m in found]}


def read_meta_columns(table, tokens: Sequence[Token], out: Dict[Token, FrameMeta]) -> None:
    """Into ``out``: the frames' source and log from a row group's :data:`META_COLUMNS`, where it has them."""
    if not all(name in table.column_names for name in META_COLUMNS):
        return
    sources, logs = (pylist(table.column(name).combine_chunks()) for name in META_COLUMNS)
    for token, source, log in zip(tokens, sources, logs):
        found = make_frame_meta(source, log)
        if found is not None:
            out[token] = found


#: A file may declare at most this many times its own size in decoded bytes...
MAX_DECODE_RATIO = 64


#: ... but every file may declare this much, however small it is ...
DECODE_FLOOR_BYTES = 256 * 2**20


#: ... and no file more than this.
MAX_DECODED_BYTES = 8 * 2**30


#: Bytes a decoded value takes at most besides its page bytes (offsets, validity, levels).
_BYTES_PER_VALUE = 8


EDGE_MODES = {"predictions": ("above-0.5", "all"), "ground_truth": ("gt",)}


def decode_budget(file_size: int) -> int:
    """Decoded bytes a Parquet file of ``file_size`` bytes may declare (see ``docs/format.md``)."""
    return int(min(MAX_DECODED_BYTES, max(DECODE_FLOOR_BYTES, MAX_DECODE_RATIO * file_size)))


def check_source(source: str) -> int:
    """The size of ``source``, a regular file (no folder, FIFO or device)."""
    try:
        st = os.stat(source)
    except FileNotFoundError:
        raise InputError("no such file", source=source) from None
    except OSError as exc:
        raise os_error(exc, source, "cannot be read") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError("is a folder, expected a .parquet file", source=source)
    if not stat.S_ISREG(st.st_mode):
        raise InputError("is not a regular file (a FIFO, socket or device)", source=source)
    return int(st.st_size)


def meta_text(meta: Mapping[bytes, bytes], key: bytes, source: str) -> str:
    """The file metadata's ``key`` as text (empty when absent); InputError when it is not UTF-8."""
    raw = meta.get(key, b"")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"metadata key '{key.decode()}' is not UTF-8 text", source=source) from None


def check_declared(source: str, file_size: int) -> Declared:
    """Read what the footer and page headers declare and refuse, before decoding, more than the budget."""
    try:
        declared = read_declared_path(source)
    except MalformedParquet as exc:
        raise InputError(f"not a readable Parquet file ({exc})", source=source) from None
    except OSError as exc:
        raise os_error(exc, source, "cannot be read") from None
    budget = decode_budget(file_size)
    need = max(declared.uncompressed_bytes, _BYTES_PER_VALUE * declared.values)
    if need > budget:
        raise InputError(
            f"declares {need / 2**20:.0f} MiB of decoded data for a {file_size / 2**10:.0f} KiB file; olv2bench "
            f"decodes at most max({DECODE_FLOOR_BYTES // 2**20} MiB, {MAX_DECODE_RATIO} x the file size), "
            f"never more than {MAX_DECODED_BYTES // 2**30} GiB", source=source)
    if 0 < declared.pages_without_checksum < declared.pages:
        raise InputError(f"{declared.pages_without_checksum} of its {declared.pages} pages carry no checksum while the "
                         "others do: the file is damaged", source=source)
    return declared


def check_header(meta: Mapping[bytes, bytes], source: str, kind: str, format_name: str,
                 read_versions: Sequence[str], what: str = "olv2bench") -> None:
    """Refuse a file whose metadata is not of this format (``format_name``, ``what`` in the message), of a
    version not in ``read_versions``, of another ``kind`` (predictions, ground_truth), or with edges not of
    :data:`EDGE_MODES` of its kind."""
    if meta.get(META_FORMAT) != format_name.encode():
        raise InputError(f"not an {what} Parquet file (no '{META_FORMAT.decode()}' = '{format_name}' key in its "
                         "metadata)", source=source)
    version = meta_text(meta, META_VERSION, source)
    if version not in read_versions:
        raise InputError(f"format version {shown_text(version, 30, False) if version else '(none)'} is not supported; "
                         f"this olv2bench reads versions {', '.join(read_versions)}", source=source)
    got = meta_text(meta, META_KIND, source)
    if got != kind:
        shown = got if got in ("predictions", "ground_truth") else "unknown"
        raise InputError(f"holds {shown.replace('_', ' ')} data, expected {kind.replace('_', ' ')}", source=source)
    edges = meta_text(meta, META_EDGES, source)
    if edges not in EDGE_MODES[kind]:
        raise InputError(f"metadata key '{META_EDGES.decode()}' is {shown_text(edges)}; expected one of "
                         f"{', '.join(EDGE_MODES[kind])}", source=source)


def warn_unchecked(declared: Declared, source: str, stacklevel: int = 5) -> None:
    """Warn that pages without a checksum, or with headers no checksum covers (version 2 data pages), cannot be
    checked for damage (an older or foreign writer); ``stacklevel`` as :func:`warnings.warn`'s (5: the caller of
    the reader that calls this)."""
    if declared.pages_without_checksum:
        from ..errors import OLV2BenchWarning

        warnings.warn(f"{source}: {declared.pages_without_checksum} of its {declared.pages} pages carry no checksum "
                      "(written by an older olv2bench or another tool), so damage to them cannot be detected; "
                      "convert it again to add them", OLV2BenchWarning, stacklevel=stacklevel)
    if declared.pages_v2:
        from ..errors import OLV2BenchWarning

        warnings.warn(f"{source}: {declared.pages_v2} of its {declared.pages} pages are data pages of version 2, "
                      "whose headers keep the byte lengths of their levels outside every checksum, so damage there "
                      "cannot be detected (olv2bench writes version 1 pages); convert it again", OLV2BenchWarning,
                      stacklevel=stacklevel)


def open_checked(source: str, kind: str, format_name: str, read_versions: Sequence[str],
                 string_leaves: Sequence[str], check_schema: Callable[[Any], None], what: str = "olv2bench",
                 schema_on_failure: bool = False) -> Tuple[Any, Mapping[bytes, bytes], Declared, int]:
    """Open a Parquet file of one of olv2bench's formats, checked before anything is decoded.

    The file must be a regular file whose footer declares no more than the budget (:func:`check_source`,
    :func:`check_declared`); it is opened with page checksums verified and its string columns
    (``string_leaves``, and the ground truth's :data:`META_COLUMNS` where present) read as dictionaries;
    its metadata must be of the format (:func:`check_header`), its column names distinct and its schema
    what ``check_schema(schema)`` accepts (raising InputError); pyarrow must see the row groups the footer
    declares. Pages that no checksum covers are warned about (:func:`warn_unchecked`).

    Parameters
    ----------
    source : str
    kind : str
        ``"predictions"`` or ``"ground_truth"``.
    format_name, read_versions, what
        As :func:`check_header` takes them.
    string_leaves : sequence of str
        The format's string columns (leaf paths).
    check_schema : callable ``(pyarrow.Schema) -> None``
    schema_on_failure : bool
        Where pyarrow cannot open the file (a string leaf it lacks, say), check the schema read alone first, so
        that the message names the missing column.

    Returns
    -------
    (pyarrow.parquet.ParquetFile, dict, Declared, int)
        The file, its metadata, what its footer declares, and its size in bytes.
    """
    _, pq = pyarrow_modules()
    size = check_source(source)
    declared = check_declared(source, size)  # before pyarrow reads anything
    try:
        # Strings stay dictionary-encoded: one long string repeated on every row is
        # decoded once (a kilobyte file cannot expand into gigabytes of copies).
        pf = pq.ParquetFile(source, page_checksum_verification=True, read_dictionary=list(string_leaves))
        present = [name for name in META_COLUMNS if name in pf.schema_arrow.names] if kind == "ground_truth" else []
        if present:  # read as dictionaries too; pyarrow refuses to be told of columns a file lacks
            pf = pq.ParquetFile(source, page_checksum_verification=True, read_dictionary=list(string_leaves) + present)
        meta = pf.schema_arrow.metadata or {}
        names = pf.schema_arrow.names
    except MemoryError:
        raise InputError("not a readable Parquet file (its footer is too large)", source=source) from None
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, ... (and KeyError for a string leaf it lacks)
        if schema_on_failure:
            try:  # a file without one of the string columns: say which, from the schema alone
                schema = pq.read_schema(source)
            except Exception:
                schema = None
            if schema is not None and (schema.metadata or {}).get(META_FORMAT) == format_name.encode():
                check_schema(schema)
        raise InputError(f"not a readable Parquet file ({short_error(exc)})", source=source) from None
    check_header(meta, source, kind, format_name, read_versions, what)
    if len(set(names)) != len(names):
        raise InputError("a column name appears twice", source=source)
    check_schema(pf.schema_arrow)
    if pf.num_row_groups != len(declared.row_group_rows):
        raise InputError("pyarrow and the footer disagree on the row groups", source=source)
    warn_unchecked(declared, source, stacklevel=6)
    return pf, meta, declared, size


def compatible_type(got, want, pa) -> bool:
    """Same nesting; any float width where a float is expected; int or string ids and categories."""
    if pa.types.is_dictionary(got):  # strings are read as dictionaries
        got = got.value_type
    if pa.types.is_floating(want):
        return pa.types.is_floating(got)
    if pa.types.is_fixed_size_list(want):
        return pa.types.is_fixed_size_list(got) and got.list_size == want.list_size and compatible_type(
            got.value_type, want.value_type, pa)
    if pa.types.is_list(want):
        return pa.types.is_list(got) and compatible_type(got.value_type, want.value_type, pa)
    if want == pa.int64() or want == pa.int16():
        return got == want or pa.types.is_string(got)
    return got == want


def shown_text(value: Any, limit: int = 30, quoted: bool = True) -> str:
    """User data for a message: control characters escaped, at most ``limit`` characters."""
    text = str(value)
    cut = len(text) > limit
    text = repr(text[:limit])[1:-1]
    text = (text + "...") if cut else text
    return f"'{text}'" if quoted else text


def short_error(exc: BaseException) -> str:
    """The first line of an exception's text (which may quote the file), for a message."""
    text = str(exc).strip().splitlines()
    return shown_text(text[0] if text else type(exc).__name__, 100, False)


def numpy_of(values) -> np.ndarray:
    """A boolean or numeric Arrow array as numpy, read off its data buffer (a read-only view where it can be).

    pyarrow's own ``to_numpy`` (and ``np.asarray`` of an array) imports pandas where it is installed, a
    quarter of a second of every process that reads a Parquet file. An array with nulls, or of another
    type, is converted by pyarrow as before.

    Parameters
    ----------
    values : pyarrow.Array
        Usually of a boolean, integer or floating-point type, without nulls.

    Returns
    -------
    numpy.ndarray, shape (len(values),)
    """
    n = len(values)
    kinds = _arrow_kinds()
    dtype = kinds.get(values.type.id)
    buffers = values.buffers()
    if dtype is None or values.null_count or len(buffers) != 2 or (buffers[1] is None and n):
        return values.to_numpy(zero_copy_only=False)
    if not n:
        return np.empty(0, dtype=dtype)
    if dtype == np.bool_:
        return _bits(buffers[1], values.offset, n)
    return np.frombuffer(buffers[1], dtype=dtype, count=n, offset=values.offset * dtype.itemsize)


def _bits(buffer, offset: int, n: int) -> np.ndarray:
    """``n`` bits of an Arrow bitmap from bit ``offset``, as booleans."""
    bits = np.unpackbits(np.frombuffer(buffer, dtype=np.uint8), count=offset + n, bitorder="little")
    return bits[offset:].astype(bool)


def validity(values) -> np.ndarray:
    """Which entries of an Arrow array are not null, shape (len(values),): ``~values.is_null()`` read off its
    validity bitmap (``is_null`` imports pyarrow.compute)."""
    if not values.null_count:
        return np.ones(len(values), dtype=bool)
    bitmap = values.buffers()[0]
    if bitmap is None:  # an array of the null type: every entry is null
        return np.zeros(len(values), dtype=bool)
    return _bits(bitmap, values.offset, len(values))


@functools.lru_cache(maxsize=None)
def _arrow_kinds() -> Dict[int, np.dtype]:
    """numpy's dtype of each Arrow boolean and numeric type, by Arrow type id."""
    pa, _ = pyarrow_modules()
    pairs = ((pa.bool_(), np.bool_), (pa.int8(), np.int8), (pa.int16(), np.int16), (pa.int32(), np.int32),
             (pa.int64(), np.int64), (pa.uint8(), np.uint8), (pa.uint16(), np.uint16), (pa.uint32(), np.uint32),
             (pa.uint64(), np.uint64), (pa.float16(), np.float16), (pa.float32(), np.float32),
             (pa.float64(), np.float64))
    return {t.id: np.dtype(d) for t, d in pairs}


def fixed_list_values(arr):
    """The values of a fixed-size list array without nulls, as ``arr.flatten()`` gives them (which imports
    pyarrow.compute, a tenth of a second of a process)."""
    size = arr.type.list_size
    return arr.values.slice(arr.offset * size, len(arr) * size)


def checked_row_groups(pf: Any, declared: Any, budget: int, source: str) -> Iterator[Tuple[int, Any]]:
    """``(index, table)`` of each row group of ``pf``, read only while what it decodes stays as declared.

    Raises
    ------
    InputError
        A row group cannot be read, does not fit in memory, decodes to more
        than ``budget`` bytes in all, or holds another number of rows than
        the metadata (``declared.row_group_rows``) says.
    """
    decoded = 0
    for rg in range(pf.num_row_groups):
        try:
            table = pf.read_row_group(rg)
        except MemoryError:
            raise InputError(f"row group {rg} does not fit in memory", source=source) from None
        except Exception as exc:
            raise InputError(f"row group {rg} cannot be read ({short_error(exc)}); the file may be truncated or corrupt",
                             source=source) from None
        decoded += table.nbytes
        if decoded > budget:
            raise InputError(f"row group {rg} decodes to more data than its metadata declares", source=source)
        if table.num_rows != declared.row_group_rows[rg]:
            raise InputError(f"row group {rg} holds another number of rows than its metadata declares", source=source)
        yield rg, table


def pylist(values) -> list:
    """``values.to_pylist()``, but a dictionary array's repeated entries share one Python object."""
    if not hasattr(values, "dictionary"):
        return values.to_pylist()
    entries = values.dictionary.to_pylist()
    if values.null_count:
        return [None if i is None else entries[i] for i in values.indices.to_pylist()]
    return [entries[i] for i in numpy_of(values.indices).tolist()]


def read_submission(meta: Mapping[bytes, bytes], source: str) -> Dict[str, Any]:
    """The submission metadata (method, authors, ...) a file keeps under :data:`META_SUBMISSION`, checked."""
    text = meta_text(meta, META_SUBMISSION, source) or "{}"
    try:
        metadata = json.loads(text)
    except (ValueError, RecursionError):
        raise InputError("its submission metadata is not valid JSON", source=source) from None
    if not isinstance(metadata, dict):
        raise InputError(f"its submission metadata is a JSON {type(metadata).__name__}, expected an object",
                         source=source)
    return submission_metadata(metadata, source)

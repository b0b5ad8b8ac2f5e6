"""Per-frame tables (:func:`olv2bench.result.frame_table`) to CSV or Parquet."""

from __future__ import annotations

import csv
import os
from typing import Any, Dict, List

from ..errors import InputError

__all__ = ["write_frame_table"]

_CSV = (".csv",)
_PARQUET = (".parquet", ".pq")


def write_frame_table(columns: Dict[str, List[Any]], path) -> int:
    """Write columns of equal length, one row a frame; the format follows the extension.

    ``.csv`` (None becomes an empty cell) or ``.parquet`` (None becomes null).
    The file is written next to its final name and renamed into place.

    Returns
    -------
    int
        Rows written.

    Raises
    ------
    InputError
        Another extension, or the file cannot be written.
    """
    target = os.fspath(path)
    low = target.lower()
    if not low.endswith(_CSV + _PARQUET):
        raise InputError("unknown per-frame table format: expected a .csv or a .parquet file name", source=target)
    n = len(next(iter(columns.values()))) if columns else 0
    tmp = target + ".part"
    try:
        if low.endswith(_CSV):
            with open(tmp, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(list(columns))
                for i in range(n):
                    w.writerow(["" if v[i] is None else v[i] for v in columns.values()])
        else:
            import pyarrow as pa
            import pyarrow.parquet as pq

            pq.write_table(pa.table(columns), tmp, compression="zstd")
        os.replace(tmp, target)
    except OSError as exc:
        raise InputError(f"cannot be written ({exc.strerror or exc})", source=target) from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return n

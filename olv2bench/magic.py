"""The file formats olv2bench reads, told apart by their first bytes.

Standard library only (no numpy, nothing of the readers), so that the
console script (:mod:`olv2bench.console`) can use the same rule as the
readers (:func:`olv2bench.io.sniff_format`) before the package's heavy
imports.
"""

from __future__ import annotations

from typing import Optional

__all__ = ["PARQUET", "PICKLE", "JSON", "SNIFF_BYTES", "head_format"]

PARQUET, PICKLE, JSON = "parquet", "pickle", "json"
#: Bytes read to tell the format.
SNIFF_BYTES = 64
#: The first opcode of a protocol 0 or 1 pickle of a dict, list, tuple or object (MARK, EMPTY_DICT, EMPTY_LIST,
#: EMPTY_TUPLE, GLOBAL); protocols 2 to 5 start with PROTO (0x80) and the protocol number.
_PICKLE_OPENERS = b"(}])c"


def head_format(head: bytes) -> Optional[str]:
    """The format a file's first :data:`SNIFF_BYTES` bytes say: ``"parquet"``, ``"pickle"``, ``"json"``, or None.

    Parquet starts with the magic bytes ``PAR1``; a pickle with the PROTO
    opcode and its protocol (2 to 5), or, protocols 0 and 1, with the opcode
    that opens a dict, list, tuple or object; JSON (after white space and a
    byte-order mark) with ``{`` or ``[``, which are no pickle opcodes.
    """
    if head.startswith(b"PAR1"):
        return PARQUET
    if len(head) >= 2 and head[0] == 0x80 and 2 <= head[1] <= 5:
        return PICKLE
    text = head[3:] if head.startswith(b"\xef\xbb\xbf") else head
    if text.lstrip(b" \t\r\n")[:1] in (b"{", b"["):
        return JSON
    if head[:1] and head[:1] in _PICKLE_OPENERS:
        return PICKLE
    return None

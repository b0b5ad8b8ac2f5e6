"""The human table of the command line (it lives in :mod:`olv2bench.summary`, so that ``str(result)`` can use it)."""

from ..summary import format_table

__all__ = ["format_table"]

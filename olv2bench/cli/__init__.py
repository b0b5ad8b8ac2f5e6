"""The command line: ``olv2bench score | convert | check | leaderboard``.

Only this package parses flags, prints, and turns errors into exit codes.
"""

from .main import entry, main

__all__ = ["entry", "main"]

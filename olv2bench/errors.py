"""The one error type that bad input raises, the one warning category, and safe quoting."""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

__all__ = ["InputError", "OLV2BenchWarning", "quote", "QUOTE_CHARS"]

#: Most characters of user data that a message quotes.
QUOTE_CHARS = 100


class OLV2BenchWarning(UserWarning):
    """A condition that changes how a number should be read."""


def quote(value: Any, limit: int = QUOTE_CHARS) -> str:
    """A short, safe rendering of user data for a message.

    Never calls ``repr`` on containers or arrays (they may be huge or
    deeply nested): strings and numbers are quoted up to ``limit``
    characters, anything else is named by its type and size.
    """
    if isinstance(value, (str, bytes)):
        text = repr(value[: limit + 1])
    elif isinstance(value, bool) or value is None or isinstance(value, float):
        text = repr(value)
    elif isinstance(value, int):
        text = repr(value) if -(10 ** 30) < value < 10 ** 30 else f"an integer of {value.bit_length()} bits"
    elif hasattr(value, "shape") and hasattr(value, "dtype"):
        shape = getattr(value, "shape", ())
        text = repr(value.item()) if shape == () and hasattr(value, "item") else f"an array of shape {tuple(shape)}"
    elif isinstance(value, (list, tuple, dict, set, frozenset)):
        text = f"a {type(value).__name__} of {len(value)} items"
    else:
        text = f"a {type(value).__name__}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


class InputError(ValueError):
    """Input that cannot be scored, with where it was found.

    Parameters
    ----------
    message : str
        What is wrong and what was expected.
    source : str, optional
        The file (or the Python argument) the input came from.
    token : sequence of str, optional
        The frame token ``(split, segment_id, timestamp)``.
    field : str, optional
        The field inside the frame, e.g. ``lane_centerline[3].points``.
    option : str, optional
        The API argument the message refers to, as ``name`` or ``name=VALUE``
        (e.g. ``allow_missing_frames=True``); ``message`` names it by the
        placeholder ``{option}``. ``str(error)`` writes it in library terms;
        the command line writes the matching flag (:meth:`render`).
    """

    def __init__(
        self,
        message: str,
        *,
        source: Optional[str] = None,
        token: Optional[Sequence[str]] = None,
        field: Optional[str] = None,
        option: Optional[str] = None,
    ) -> None:
        self.message = message
        self.source = source
        self.token = tuple(token) if token is not None else None
        self.field = field
        self.option = option
        super().__init__(str(self))

    def __str__(self) -> str:
        return self.render()

    def render(self, option_style: Optional[Callable[[str], str]] = None) -> str:
        """The message, with :attr:`option` written by ``option_style`` (default: as given)."""
        message = self.message
        if self.option is not None:
            message = message.replace("{option}", option_style(self.option) if option_style else self.option)
        where = []
        if self.source:
            where.append(str(self.source))
        if self.token is not None:
            where.append("frame " + "/".join(_part(t) for t in self.token))
        if self.field:
            where.append(self.field)
        return (": ".join(where) + ": " if where else "") + message

    def located(self, *, source: Optional[str] = None, token=None) -> "InputError":
        """A copy with the source (and token) filled in where missing."""
        return InputError(
            self.message,
            source=self.source or source,
            token=self.token if self.token is not None else token,
            field=self.field,
            option=self.option,
        )


def _part(value: Any) -> str:
    text = value if isinstance(value, str) else quote(value)
    return text if len(text) <= QUOTE_CHARS else text[: QUOTE_CHARS - 3] + "..."

"""The one error type that bad input raises."""

from __future__ import annotations

from typing import Callable, Optional, Sequence

__all__ = ["InputError"]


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
            where.append("frame " + "/".join(str(t) for t in self.token))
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

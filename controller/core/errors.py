"""User-facing input errors.

Bad input (a mission file, a CLI argument, a key file, a value on the wire that the user
configured) is reported as one line that names the field, the value and what was expected, and
the process exits with :data:`EXIT_BAD_INPUT` without a traceback. Code raises
:class:`InputError`; only ``controller.__main__`` turns it into the exit.
"""

from __future__ import annotations

from typing import Any

__all__ = ["EXIT_BAD_INPUT", "InputError", "describe_value"]

#: Exit code for bad input, as argparse uses for usage errors.
EXIT_BAD_INPUT = 2


def describe_value(value: Any, limit: int = 80) -> str:
    """A short ``repr`` of a user-supplied value for an error line (never multi-line).

    A long value loses its middle, not its end: the end of a path is the file name the user
    needs to see.
    """
    try:
        text = repr(value).replace("\n", " ")
    except (ValueError, RecursionError):  # an integer past Python's digit limit, a structure nested too deep
        text = f"<{type(value).__name__} too large to show>"
    if len(text) <= limit:
        return text
    head = (limit - 3) // 3
    return text[:head] + "..." + text[len(text) - (limit - 3 - head):]


class InputError(ValueError):
    """Bad user input. ``str(err)`` is the single line shown to the user.

    Parameters
    ----------
    field:
        Where the bad value sits, e.g. ``"missions/paper.toml: radio.alpha_a2g"`` or ``"--count"``.
    value:
        The offending value as the user gave it.
    expected:
        What would have been accepted, e.g. ``"a number > 0"``.
    """

    def __init__(self, field: str, value: Any, expected: str) -> None:
        self.field = field
        self.value = value
        self.expected = expected
        super().__init__(f"{field} = {describe_value(value)}: expected {expected}")

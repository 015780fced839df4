"""Reading a user's TOML file (a mission, a WORLD.toml): one guarded parse, one-line errors.

``tomllib`` parses arrays and inline tables recursively, so a file nested thousands deep exhausts
the stack (a ``RecursionError`` traceback), and an integer of thousands of digits trips Python's
integer-to-string limit (a ``ValueError``). :func:`read_toml` reads the file as
:func:`~controller.core.files.read_user_text` does, measures the nesting before ``tomllib`` sees
the text, and turns every failure into one :class:`~controller.core.errors.InputError` naming the file.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from controller.core.errors import InputError
from controller.core.files import read_user_text

__all__ = ["MAX_INTEGER_DIGITS", "MAX_TOML_NESTING", "read_toml", "toml_nesting"]

#: Deepest nesting of arrays and inline tables accepted (the mission format needs 3).
MAX_TOML_NESTING = 32
#: Longest integer a user file may hold (digits), as the error words it; Python refuses far longer ones.
MAX_INTEGER_DIGITS = 20


def read_toml(path: str | Path, field: str, max_bytes: int) -> dict[str, Any]:
    """The TOML document of the regular file ``path`` (named ``field`` on the command line), at most
    ``max_bytes`` long and :data:`MAX_TOML_NESTING` deep; raises :class:`InputError` otherwise."""
    source = str(path)
    text = read_user_text(Path(path), field, max_bytes, "TOML file")
    if (depth := toml_nesting(text)) > MAX_TOML_NESTING:
        raise InputError(f"{source}: TOML nesting", f"{depth} levels", f"at most {MAX_TOML_NESTING} nested arrays "
                         "or inline tables")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: TOML syntax", str(exc), "valid TOML") from None
    except ValueError as exc:  # Python's integer-to-string limit: an integer of thousands of digits
        raise InputError(f"{source}: TOML value", str(exc).split(";")[0], "numbers of at most "
                         f"{MAX_INTEGER_DIGITS} digits") from None
    except RecursionError:  # belt and braces: toml_nesting should have caught it
        raise InputError(f"{source}: TOML nesting", "too deep", f"at most {MAX_TOML_NESTING} levels") from None


def toml_nesting(text: str) -> int:
    """The deepest nesting of ``[`` and ``{`` in TOML ``text``, outside strings and comments.

    A linear scan, not a parser: table headers count as one or two levels, far below
    :data:`MAX_TOML_NESTING`; an unterminated string ends the scan (tomllib then reports it).
    """
    depth = deepest = i = 0
    while i < len(text):
        c = text[i]
        if c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "]}":
            depth = max(0, depth - 1)
        elif c == "#":
            i = j if (j := text.find("\n", i)) >= 0 else len(text)
            continue
        elif c in "\"'":
            quote = c * 3 if text.startswith(c * 3, i) else c
            j = i + len(quote)
            while j < len(text) and not text.startswith(quote, j) and (len(quote) == 3 or text[j] != "\n"):
                j += 2 if c == '"' and text[j] == "\\" else 1
            i = j + len(quote)
            continue
        i += 1
    return deepest

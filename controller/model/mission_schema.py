"""The mission file's key reader: typed, range-checked reads of TOML tables, each failure naming the key.

:mod:`controller.model.mission` reads a mission TOML document through :class:`Table`, one table at a
time: every read names the dotted key it reads, checks the value's type and range, and records the key
as used, so :meth:`Table.finish` can refuse a misspelt key instead of silently falling back to a
default. A bad value raises an :class:`~controller.core.errors.InputError` naming the file, the dotted
key, the value and what was expected (``paper.toml: radio.alpha_a2g = -2.3: expected a number > 0``).

The module also holds the checks that are not one key's range: a vehicle link URL as the backends open
it (:func:`check_link_url`), a per-SI number given once or as a list (:func:`scalar_or_list`), and the
guard run on the raw text before ``tomllib`` parses it (:func:`toml_nesting`, :data:`MAX_TOML_NESTING`),
whose recursive parser would otherwise exhaust the stack on deeply nested arrays. It knows nothing of
the mission's meaning; the dataclasses and the key-by-key parse stay in :mod:`controller.model.mission`.

Positions read by :meth:`Table.vector` and :meth:`Table.points` are in the mission frame (ENU metres).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.core.errors import InputError

__all__ = ["LINK_SCHEMES", "MAX_EXTENT_M", "MAX_INTEGER_DIGITS", "MAX_TOML_NESTING", "Table", "check_link_url",
           "check_number", "check_vector", "range_text", "scalar_or_list", "toml_nesting"]

#: Largest |coordinate| of any mission position, geofence corner or SI box, metres (mission ENU).
#: 100 km keeps every derived quantity in range: the mock's GLOBAL_INT fields (int32 degE7 and
#: millimetres), path gains (no underflow to zero at 20 dBm) and the planner's rates.
MAX_EXTENT_M = 100_000.0

_MISSING = object()


class Table:
    """A TOML table being read, remembering its dotted path and which keys were consumed."""

    def __init__(self, source: str, path: str, data: Any) -> None:
        self.source = source
        self.path = path
        if not isinstance(data, dict):
            raise InputError(self._where(""), data, "a table")
        self.data: dict[str, Any] = data
        self.used: set[str] = set()

    def _where(self, key: str) -> str:
        dotted = f"{self.path}.{key}" if self.path and key else (self.path or key)
        return f"{self.source}: {dotted}"

    def fail(self, key: str, value: Any, expected: str) -> InputError:
        return InputError(self._where(key), value, expected)

    def raw(self, key: str, default: Any = _MISSING) -> Any:
        self.used.add(key)
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise InputError(self._where(key), "<missing>", "a value (the key is required)")
        return default

    def sub(self, key: str, required: bool = False) -> Table:
        value = self.raw(key, _MISSING if required else {})
        return Table(self.source, f"{self.path}.{key}" if self.path else key, value)

    def number(
        self,
        key: str,
        default: Any = _MISSING,
        *,
        low: float | None = None,
        high: float | None = None,
        low_open: bool = False,
        allow_inf: bool = False,
    ) -> float:
        value = self.raw(key, default)
        return check_number(self, key, value, low, high, low_open, allow_inf)

    def integer(self, key: str, default: Any = _MISSING, *, low: int | None = None,
                high: int | None = None) -> int:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, value, range_text("an integer", low, high, False))
        if (low is not None and value < low) or (high is not None and value > high):
            raise self.fail(key, value, range_text("an integer", low, high, False))
        return value

    def boolean(self, key: str, default: Any = _MISSING) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.fail(key, value, "true or false")
        return value

    def string(self, key: str, default: Any = _MISSING, *, choices: Sequence[str] | None = None) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str) or (choices is not None and value not in choices):
            expected = "one of " + ", ".join(f'"{c}"' for c in choices) if choices else "a string"
            raise self.fail(key, value, expected)
        return value

    def vector(self, key: str, length: int, default: Any = _MISSING) -> NDArray[np.float64]:
        value = self.raw(key, default)
        return check_vector(self, key, value, length)

    def points(self, key: str, default: Any = _MISSING) -> NDArray[np.float64]:
        value = self.raw(key, default)
        if not isinstance(value, list):
            raise self.fail(key, value, "a list of [x, y, z] points in metres")
        out = np.zeros((len(value), 3))
        for i, item in enumerate(value):
            out[i] = check_vector(self, f"{key}[{i}]", item, 3)
        return out

    def finish(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self.fail(extra[0], self.data[extra[0]], "no such key here (check the spelling)")


def _bound_text(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def range_text(kind: str, low: float | None, high: float | None, low_open: bool) -> str:
    if low is not None and high is not None:
        return f"{kind} in {'(' if low_open else '['}{_bound_text(low)}, {_bound_text(high)}]"
    if low is not None:
        return f"{kind} {'>' if low_open else '>='} {_bound_text(low)}"
    if high is not None:
        return f"{kind} <= {_bound_text(high)}"
    return kind


def check_number(t: Table, key: str, value: Any, low: float | None, high: float | None,
                  low_open: bool, allow_inf: bool) -> float:
    expected = range_text("a finite number", low, high, low_open)
    if allow_inf:
        expected += " (or inf for none)"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise t.fail(key, value, expected)
    try:
        x = float(value)
    except OverflowError:  # an integer beyond the float range: no range here admits it
        raise t.fail(key, value, expected) from None
    if math.isnan(x) or (math.isinf(x) and not (allow_inf and x > 0)):
        raise t.fail(key, value, expected)
    if math.isinf(x):
        return x
    if low is not None and (x < low or (low_open and x == low)):
        raise t.fail(key, value, expected)
    if high is not None and x > high:
        raise t.fail(key, value, expected)
    return x


def check_vector(t: Table, key: str, value: Any, length: int, limit: float = MAX_EXTENT_M
                  ) -> NDArray[np.float64]:
    expected = f"a list of {length} finite numbers in [-{limit:g}, {limit:g}] m"
    if not isinstance(value, list) or len(value) != length:
        raise t.fail(key, value, expected)
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise t.fail(key, value, expected)
        try:
            x = float(v)
        except OverflowError:
            raise t.fail(key, value, expected) from None
        if not (math.isfinite(x) and abs(x) <= limit):
            raise t.fail(key, value, expected)
    return np.asarray(value, dtype=float)


#: Network link schemes of a vehicle URL (pymavlink's spelling; the MAVSDK backend maps them).
LINK_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")
_LINK_URL_EXPECTED = ("udpin:HOST:PORT, udpout:HOST:PORT, udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT "
                      "(PORT 1..65535) or a serial device such as /dev/ttyUSB0:57600")


def check_link_url(t: Table, url: str) -> str:
    """A vehicle link URL as the backends open it: ``scheme:host:port`` or a serial device."""
    if url.startswith("/") or url.upper().startswith("COM"):
        device, sep, baud = url.replace(",", ":").rpartition(":")
        if sep and not (baud.isdigit() and 0 < int(baud) <= 10_000_000 and device):
            raise t.fail("url", url, _LINK_URL_EXPECTED)
        return url
    parts = url.split(":")
    if (len(parts) != 3 or parts[0] not in LINK_SCHEMES or not parts[1] or any(c.isspace() for c in parts[1])
            or not parts[2].isdigit() or not 1 <= int(parts[2]) <= 65535):
        raise t.fail("url", url, _LINK_URL_EXPECTED)
    return url


def scalar_or_list(t: Table, key: str, count: int, default: Any, *, allow_inf: bool,
                    low: float | None = None, high: float | None = None) -> NDArray[np.float64]:
    value = t.raw(key, default)
    if isinstance(value, list):
        if len(value) != count:
            raise t.fail(key, value, f"one number, or a list of {count} (one per SI)")
        return np.array([check_number(t, f"{key}[{i}]", v, low, high, False, allow_inf)
                         for i, v in enumerate(value)])
    return np.full(count, check_number(t, key, value, low, high, False, allow_inf))


#: Deepest nesting of arrays and inline tables accepted in a mission file (the format needs 3).
MAX_TOML_NESTING = 32
#: Longest integer accepted anywhere in a mission (digits); larger ones are refused by value.
MAX_INTEGER_DIGITS = 20


def toml_nesting(text: str) -> int:
    """The deepest nesting of ``[`` and ``{`` in TOML ``text``, outside strings and comments.

    A linear scan, not a parser: table headers count as one or two levels, which is far below
    :data:`MAX_TOML_NESTING`; an unterminated string ends the scan (tomllib then reports it).
    """
    depth = deepest = 0
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "]}":
            depth = max(0, depth - 1)
        elif c == "#":
            j = text.find("\n", i)
            i = n if j < 0 else j
            continue
        elif c in "\"'":
            triple = text.startswith(c * 3, i)
            quote = c * 3 if triple else c
            j = i + len(quote)
            while j < n:
                if c == '"' and text[j] == "\\":
                    j += 2
                    continue
                if text.startswith(quote, j):
                    break
                if not triple and text[j] == "\n":
                    break
                j += 1
            i = j + len(quote)
            continue
        i += 1
    return deepest

"""What every mission key's definition shares: section config, value types, the words of an error.

Each key is one pydantic field in :mod:`controller.model.mission`; this module holds the rest, so that
a bad value, whichever check catches it, becomes the one line a user reads: file, dotted key, value,
what was expected (``paper.toml: radio.alpha_a2g = -2.3: expected a finite number in (0, 10]``).
:func:`expected` words a field from its definition, for the error and the format's tables alike;
choices are ``Literal`` types (:class:`OneOf`) behind ``str`` attributes.
Vectors and point lists are in the mission frame (ENU metres).
"""

from __future__ import annotations

import math
import types
from typing import Annotated, Any, Union, get_args, get_origin

from pydantic import ConfigDict, Field, GetCoreSchemaHandler, Strict, ValidationError, ValidationInfo
from pydantic.fields import FieldInfo
from pydantic_core import CoreSchema, PydanticCustomError, core_schema

from controller.core.errors import InputError

__all__ = [
    "MAX_EXTENT_M",
    "MAX_UAVS",
    "SECTION",
    "SEED",
    "Bool",
    "Check",
    "Expect",
    "Int",
    "Num",
    "OneOf",
    "PerSi",
    "PointList",
    "Str",
    "Vector",
    "context",
    "expected",
    "fail",
    "input_error",
    "key",
    "listlike",
    "range_text",
    "rule",
    "unwrap",
]

#: Largest |coordinate| of any mission position, geofence corner or SI box, metres (mission ENU):
#: it keeps the mock's int32 GLOBAL_INT fields, path gains and the planner's rates in range.
MAX_EXTENT_M = 100_000.0
#: The most UAVs a mission can have: each needs its own MAVLink system id, and there are 255 (1..255).
MAX_UAVS = 255
#: The largest seed a mission key takes (numpy's generators take any non-negative integer).
SEED = 2**63 - 1

#: Every section: unknown keys refused, numbers finite (and frozen, by its decorator).
SECTION = ConfigDict(extra="forbid", allow_inf_nan=False)
Num = Annotated[float, Strict()]  # an int is a number too; a bool or a string is not
Int = Annotated[int, Strict()]
Bool = Annotated[bool, Strict()]
Str = Annotated[str, Strict()]


def context(info: ValidationInfo) -> dict[str, Any]:
    """The tables validated before this one (empty when a section is built in code)."""
    return info.context if isinstance(info.context, dict) else {}


def key(default: Any, doc: str, *, shown: str | None = None, **bounds: Any) -> Any:
    """One key: its default, description and ``Field`` bounds; ``shown`` words the default in the docs."""
    return Field(default, description=doc, json_schema_extra={"default": shown} if shown else None, **bounds)


class Expect(str):
    """``Annotated`` metadata: what a field accepts, in words, where its type does not say it."""


def fail(expected: str, **ctx: Any) -> PydanticCustomError:
    return PydanticCustomError("mission", "expected {expected}", {"expected": expected, **ctx})


def rule(key: str, value: Any, expected: str) -> PydanticCustomError:
    """A broken rule between keys, reported at ``key`` (the full dotted key) with ``value``."""
    return fail(expected, key=key, value=value)


def _bound(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def range_text(kind: str, low: float | None, high: float | None, low_open: bool = False) -> str:
    if low is not None and high is not None:
        return f"{kind} in {'(' if low_open else '['}{_bound(low)}, {_bound(high)}]"
    if low is not None:
        return f"{kind} {'>' if low_open else '>='} {_bound(low)}"
    return kind if high is None else f"{kind} <= {_bound(high)}"


def _number(v: Any, low: float, high: float, allow_inf: bool = False) -> float | None:
    """``v`` as a float if it is a number in [low, high] (or +inf with ``allow_inf``), else None."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        x = float(v)
    except OverflowError:  # an integer beyond the float range: no range here admits it
        return None
    return x if (math.isinf(x) and x > 0 and allow_inf) or (math.isfinite(x) and low <= x <= high) else None


def listlike(v: Any) -> bool:
    return isinstance(v, list | tuple) or type(v).__name__ == "ndarray"


class Check:
    """``Annotated`` metadata: a check of the value as the user gave it, before its type's, and its words."""

    expected = ""

    def check(self, v: Any) -> Any:
        return v

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> CoreSchema:
        return core_schema.no_info_before_validator_function(self.check, handler(source))


class OneOf(Check):
    """One of a ``Literal``'s choices, validated as that ``Literal`` (the attribute's type stays ``str``)."""

    def __init__(self, choices: Any) -> None:
        self.choices: tuple[str, ...] = get_args(choices)
        self.expected = "one of " + ", ".join(f'"{c}"' for c in self.choices)

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> CoreSchema:
        return core_schema.literal_schema(list(self.choices))


class Vector(Check):
    """A list of ``n`` finite coordinates within :data:`MAX_EXTENT_M` (mission ENU, m)."""

    def __init__(self, n: int) -> None:
        self.n, self.expected = n, f"a list of {n} finite numbers in [-{MAX_EXTENT_M:g}, {MAX_EXTENT_M:g}] m"

    def check(self, v: Any, sub: str = "") -> tuple[float, ...]:
        xs = [_number(x, -MAX_EXTENT_M, MAX_EXTENT_M) for x in v] if listlike(v) and len(v) == self.n else [None]
        if any(x is None for x in xs):
            raise fail(self.expected, sub=sub, value=v) if sub else fail(self.expected)
        return tuple(x for x in xs if x is not None)


class PointList(Check):
    """A list of [x, y, z] points (mission ENU, m); a bad one is named by its index."""

    expected = "a list of [x, y, z] points in metres"

    def check(self, v: Any) -> tuple[tuple[float, ...], ...]:
        if not listlike(v):
            raise fail(self.expected)
        return tuple(Vector(3).check(p, f"[{i}]") for i, p in enumerate(v))


class PerSi(Check):
    """A number in [low, high] (or +inf) for every SI, or a list of one per SI: its length and
    entries are checked by :meth:`item` once the SI count is known."""

    def __init__(self, low: float, high: float, allow_inf: bool = False) -> None:
        self.low, self.high, self.allow_inf = low, high, allow_inf
        self.one = range_text("a finite number", low, high) + (" (or inf for none)" if allow_inf else "")
        self.expected = self.one + ", or a list of one per SI"

    def item(self, v: Any, key: str = "") -> float:
        x = _number(v, self.low, self.high, self.allow_inf)
        if x is None:
            raise rule(key, v, self.one) if key else fail(self.one)
        return x

    def check(self, v: Any) -> Any:
        return v if listlike(v) else self.item(v)


def unwrap(ann: Any, meta: list[Any] | None = None) -> Any:
    """The annotation without ``| None`` and ``Annotated`` wrappers (whose metadata go to ``meta``)."""
    while get_origin(ann) in (Union, types.UnionType, Annotated):
        args = get_args(ann)
        if get_origin(ann) is Annotated and meta is not None:
            meta += args[1:]
        ann = args[0] if get_origin(ann) is Annotated else next(a for a in args if a is not type(None))
    return ann


def expected(fi: FieldInfo) -> str:
    """What field ``fi`` accepts, in words: its type, ``Field`` bounds and ``Literal`` choices."""
    meta = list(fi.metadata)
    ann = unwrap(fi.annotation, meta)
    note = next((m for m in meta if isinstance(m, Expect | Check)), None)
    if note is not None:
        return note.expected if isinstance(note, Check) else str(note)
    if ann in (bool, str):
        return "true or false" if ann is bool else "a string"
    b = {k: getattr(m, k) for m in meta for k in ("ge", "gt", "le") if getattr(m, k, None) is not None}
    return range_text("an integer" if ann is int else "a finite number", b.get("ge", b.get("gt")), b.get("le"),
                      "gt" in b)


def _field(cls: Any, loc: tuple[Any, ...]) -> FieldInfo | None:
    """The definition of the field at pydantic location ``loc`` inside section class ``cls``."""
    fi = None
    for part in loc:
        if isinstance(part, int):
            cls = get_args(unwrap(cls))[0]
        elif (fi := getattr(unwrap(cls), "__pydantic_fields__", {}).get(part)) is not None:
            cls = fi.annotation
        else:
            return None
    return fi


_EXTRA = ("extra_forbidden", "unexpected_keyword_argument")
_TABLE = ("dataclass_type", "dataclass_args_type", "dict_type", "model_type")


def input_error(err: ValidationError, cls: Any, source: str, path: str, prefix: str = "") -> InputError:
    """The first error of ``err`` (section ``cls``, read at dotted ``path``) as one InputError line.

    Values come first, in key order, then unknown keys (alphabetical); ``prefix`` starts every key of
    this section in the file (``mock_`` for the mock's keys of ``[vehicles]``).
    """
    errs = err.errors()
    e = next((x for x in errs if x["type"] not in _EXTRA), None) or min(errs, key=lambda x: str(x["loc"]))
    ctx = (e.get("ctx") or {}) if e["type"] == "mission" else {}
    if "key" in ctx:
        return InputError(f"{source}: {ctx['key']}", ctx["value"], ctx["expected"])
    dotted = "".join(f"[{p}]" if isinstance(p, int) else f".{prefix if i == 0 else ''}{p}"
                     for i, p in enumerate(e["loc"]))
    where = f"{source}: " + (path + dotted + ctx.get("sub", "")).lstrip(".")
    if e["type"] == "missing":
        return InputError(where, "<missing>", "a value (the key is required)")
    if e["type"] in _EXTRA + _TABLE:
        return InputError(where, e["input"], "a table" if e["type"] in _TABLE else "no such key here (check the "
                          "spelling)")
    fi = _field(cls, e["loc"])
    return InputError(where, ctx.get("value", e["input"]), ctx.get("expected") or (expected(fi) if fi else "?"))

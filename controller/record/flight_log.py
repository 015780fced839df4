"""The flight log: a JSON-lines record of a mission, written as it flies.

Every record is one JSON object on one line, written and flushed to the operating system at once,
so a run that is killed (even with ``kill -9``) keeps every record finished before the kill: at
worst the last line is cut short. :func:`read_flight_log` reads such a file back, dropping a
truncated final line but refusing corruption anywhere else.

Record kinds (the ``"kind"`` key): ``"start"`` (mission name, backend, system ids in chain
order), ``"event"`` (retries, clips, losses, re-plans, ...), ``"iteration"`` (measured positions,
targets, powers, metrics of one control iteration), ``"result"`` (the result JSON) and ``"end"``
(how the run ended: ``status`` completed, failed, bad_input or interrupted, the latter with
the ``signal``'s name). Positions are mission ENU metres; powers carry their unit in the key.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import IO, Any

import numpy as np

from controller.core.errors import InputError

__all__ = ["FlightLog", "read_flight_log", "to_jsonable"]


def to_jsonable(value: Any) -> Any:
    """numpy arrays and scalars to lists and floats; non-finite floats to ``None`` (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        x = float(value)
        return x if math.isfinite(x) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, Path):
        return str(value)
    return value


class FlightLog:
    """Append-only JSON-lines writer, one flushed line per record.

    Parameters
    ----------
    path:
        The file to write (truncated first).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._file: IO[str] | None = self.path.open("w", encoding="utf-8")
        except OSError as exc:
            raise InputError("--log", str(path), f"a writable file path ({exc.strerror})") from None
        self._t0 = time.monotonic()

    def write(self, kind: str, **fields: Any) -> None:
        """Write one record ``{"kind": kind, "wall_s": ..., **fields}`` and flush it."""
        if self._file is None:
            return
        record = {"kind": kind, "wall_s": round(time.monotonic() - self._t0, 6), **to_jsonable(fields)}
        self._file.write(json.dumps(record, allow_nan=False) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_flight_log(path: str | Path) -> list[dict[str, Any]]:
    """Read a flight log back; a truncated last line (a killed run) is dropped.

    Raises
    ------
    InputError
        The file is missing, or a line other than the last is not a JSON object.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError("flight log", str(p), f"a readable file ({exc.strerror})") from None
    lines = text.split("\n")
    records: list[dict[str, Any]] = []
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if k == len(lines) - 1:
                break  # the line being written when the run stopped
            raise InputError(f"flight log {p}: line {k + 1}", line[:40], "one JSON object per line") from None
        if not isinstance(record, dict):
            raise InputError(f"flight log {p}: line {k + 1}", line[:40], "one JSON object per line")
        records.append(record)
    return records

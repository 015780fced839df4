"""JSON-ready numbers: ``inf`` and ``NaN`` become ``null``, arrays nested lists of floats.

JSON has no infinities or NaNs, and Python's ``json`` writes them as the non-standard ``Infinity`` and
``NaN`` that strict readers refuse. Every result file skyrelay writes (``skyrelay sim --out``, the
flight report) goes through :func:`json_float` and :func:`json_array`, so an uncapped SI's
``i_th_dbm = inf`` or a margin without SIs reads back as ``null`` in any JSON reader. The values keep
their units (the caller's key names say which).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["json_array", "json_float"]


def json_float(x: float) -> float | None:
    """JSON has no inf or NaN: those become ``null``."""
    x = float(x)
    return x if math.isfinite(x) else None


def json_array(a: NDArray[np.float64]) -> Any:
    """Nested lists of floats with ``inf``/``NaN`` as ``null``."""
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 0:
        return json_float(float(arr))
    return [json_array(x) for x in arr]

"""Unit conversions at the edges of the model.

Everything inside skyrelay is SI (W, m, s, bit/s). Mission files, CLI output and the vehicles'
power parameter speak dBm and dB; this module is the only place those are converted, so a reader
can trust that a name ending in ``_w`` holds watts and one ending in ``_dbm`` holds dBm.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["db_to_linear", "dbm_to_w", "format_rate", "linear_to_db", "w_to_dbm"]


def dbm_to_w(p_dbm: ArrayLike) -> NDArray[np.float64] | float:
    """Power in dBm to watts: ``10**((p_dbm - 30) / 10)``."""
    out = np.power(10.0, (np.asarray(p_dbm, dtype=float) - 30.0) / 10.0)
    return float(out) if out.ndim == 0 else out


def w_to_dbm(p_w: ArrayLike) -> NDArray[np.float64] | float:
    """Power in watts to dBm: ``10*log10(p_w) + 30``. Zero watts maps to ``-inf``."""
    with np.errstate(divide="ignore"):
        out = 10.0 * np.log10(np.asarray(p_w, dtype=float)) + 30.0
    return float(out) if out.ndim == 0 else out


def db_to_linear(x_db: ArrayLike) -> NDArray[np.float64] | float:
    """A power ratio in dB to a linear ratio."""
    out = np.power(10.0, np.asarray(x_db, dtype=float) / 10.0)
    return float(out) if out.ndim == 0 else out


def linear_to_db(x: ArrayLike) -> NDArray[np.float64] | float:
    """A linear power ratio to dB. Zero maps to ``-inf``."""
    with np.errstate(divide="ignore"):
        out = 10.0 * np.log10(np.asarray(x, dtype=float))
    return float(out) if out.ndim == 0 else out


def format_rate(r_bps: float) -> str:
    """A rate in bit/s as a short human string (``bit/s``, ``kbit/s`` or ``Mbit/s``) for consoles and labels."""
    if not math.isfinite(r_bps):
        return str(r_bps)
    if abs(r_bps) >= 1e6:
        return f"{r_bps / 1e6:.3f} Mbit/s"
    if abs(r_bps) >= 1e3:
        return f"{r_bps / 1e3:.2f} kbit/s"
    return f"{r_bps:.1f} bit/s"


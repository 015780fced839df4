"""The compiled inner loops of the mock's ground truth, which run at every 20 ms physics step.

:class:`sitl_mock.monitor.CapMonitor` judges every cap at every step of every swarm; written with
numpy over (UAVs x SIs) its dozens of small-array calls were, after the flight model, the mock's
largest cost. These loops do the same arithmetic element by element
(tests/unit/test_mock_truth_kernels.py holds them to the array forms). Positions are mission ENU
metres, powers W, gains linear.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray

_f = _nt.float64
_vec = _nt.float64[::1]
_mat = _nt.float64[:, ::1]
_ivec = _nt.intp[::1]
_imat = _nt.int64[:, ::1]


@numba.njit(_mat(_mat, _mat, _f, _f), cache=True, error_model="numpy")
def a2g_gains(uav_m: NDArray[np.float64], si_m: NDArray[np.float64], alpha: float,
              eta_db: float) -> NDArray[np.float64]:  # pragma: no cover - compiled
    """``(N, M)`` gains ``10^(-(10 alpha log10 d + eta_db) / 10)`` from each UAV to each SI without
    shadowing (``World.gain`` of an A2G link; ``d = 0`` gives ``inf``)."""
    n, m = uav_m.shape[0], si_m.shape[0]
    out = np.empty((n, m))
    for i in range(n):
        for k in range(m):
            dx = uav_m[i, 0] - si_m[k, 0]
            dy = uav_m[i, 1] - si_m[k, 1]
            dz = uav_m[i, 2] - si_m[k, 2]
            loss_db = 10.0 * alpha * math.log10(math.sqrt(dx * dx + dy * dy + dz * dz)) + eta_db
            out[i, k] = 10.0 ** (-loss_db / 10.0)
    return out


@numba.njit(_nt.void(_vec, _mat, _vec, _ivec, _f, _mat, _imat, _nt.int64[::1], _vec), cache=True,
            error_model="numpy")
def judge(p_w: NDArray[np.float64], gain: NDArray[np.float64], inv_i_th_w: NDArray[np.float64],
          phase: NDArray[np.intp], dt_s: float, worst_ratio: NDArray[np.float64],
          worst_sysid: NDArray[np.int64], sysids: NDArray[np.int64],
          time_over_s: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """One tick's caps: vehicle ``i`` puts ``p_w[i] gain[i, m]`` into SI ``m``, against the cap
    ``1 / inv_i_th_w[m]`` (0: no cap). Adds ``dt_s`` to its phase's ``time_over_s`` when any cap is
    exceeded, and raises the phase's ``worst_ratio`` (with the vehicle's sysid) where it is
    exceeded, in place. A NaN ratio (``0 x inf``: a vehicle on an uncapped SI, or silent on one)
    exceeds nothing, and never hides another SI's breach by the same vehicle."""
    for i in range(p_w.shape[0]):
        k = phase[i]
        over = False
        for m in range(gain.shape[1]):
            r = p_w[i] * gain[i, m] * inv_i_th_w[m]
            if r > 1.0:  # False for NaN
                over = True
            if r > worst_ratio[k, m]:
                worst_ratio[k, m] = r
                worst_sysid[k, m] = sysids[i]
        if over:
            time_over_s[k] += dt_s

"""The channel learned in flight: path-loss parameters per link class and the shadowing field, with uncertainty.

One job: from measured gains (dB; a relay's received power less the transmitter's known power, at
positions in mission ENU metres) fit the paper's law ``-gain_dB = 10 alpha_c log10 d + eta + delta``
(``alpha_a2a``, ``alpha_a2g`` per class, one reference-loss offset ``delta``; a weak prior at the
mission's values), then the residual of every UAV-SI link as a Gaussian-process field over the
UAV's position (one field per SI, squared-exponential kernel, kriging in dB), and give for any
point the residual's mean and standard deviation. The law's parameter covariance is part of each
field's kernel (universal kriging), so a measured place pins its gain whatever the parameters and an
unmeasured one carries both uncertainties. A cap relies on
the gain at points the vehicle has not been: :meth:`ChannelEstimate.si_upper_db` is the one-sided
``1 - risk`` quantile, the chance-constraint margin. Reports that disagree with the rest (a single
bin, or all of one vehicle's bins of one SI, far outside the leave-out prediction of the others)
are rejected before the final fit, so a broken radio cannot move the estimate.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.distance import cdist
from scipy.special import ndtri  # norm.isf(r) is -ndtri(r); scipy.stats costs seconds of import

__all__ = ["ChannelEstimate", "EstimateConfig"]


@dataclass(frozen=True)
class EstimateConfig:
    """The estimator's assumptions (mission ``[radio]`` keys in brackets).

    Attributes
    ----------
    cap_risk:
        Probability a cap's gain exceeds its upper bound, per cap and point (``radio.cap_risk``).
    decorrelation_m:
        Assumed shadowing decorrelation distance ``D`` (correlation ``exp(-d^2 / D^2)``), m; shorter
        is more cautious away from the data (``radio.shadowing_decorrelation_m``).
    noise_db:
        A report's measurement noise (dB, before its 1 dB quantization).
    voxel_m:
        Reports of one link whose receiver is in the same cube of this side are averaged into one bin.
    floor_sigma_db:
        Least shadowing standard deviation assumed, dB (a perfect fit is not trusted beyond it).
    reject_z, reject_floor_db:
        A bin (or one vehicle's bins of one SI) is rejected when its leave-out residual is beyond
        ``reject_z`` standard deviations and ``reject_floor_db``.
    """

    cap_risk: float = 0.001
    decorrelation_m: float = 20.0
    noise_db: float = 1.0
    voxel_m: float = 4.0
    floor_sigma_db: float = 0.3
    reject_z: float = 4.0
    reject_floor_db: float = 10.0

    @property
    def z(self) -> float:
        return float(-ndtri(self.cap_risk)) + 0.0  # + 0.0: z = 0, not -0, at risk 0.5


_Voxel = tuple[int, int, int]


def _voxel(x: Any, size: float) -> _Voxel:
    return math.floor(x[0] / size), math.floor(x[1] / size), math.floor(x[2] / size)


@dataclass
class _SiField:
    """One SI's residual field: bins (positions, residuals) and the kriging factors."""

    x_m: NDArray[np.float64]
    alpha: NDArray[np.float64]
    k_inv: NDArray[np.float64]
    #: the law's basis at the bins (:meth:`ChannelEstimate._law_basis`), for the cross-covariance
    h_m: NDArray[np.float64]


class ChannelEstimate:
    """Online estimate of the channel of one mission (see the module docstring).

    Parameters
    ----------
    mission:
        The mission: SI positions (mission ENU m), nominal exponents and reference loss.
    config:
        The estimator's assumptions.
    """

    def __init__(self, mission: Any, config: EstimateConfig | None = None) -> None:
        self.cfg = EstimateConfig() if config is None else config
        r = mission.radio
        self.nominal = np.array([0.0, float(r.alpha_a2a), float(r.alpha_a2g)])
        self.eta0_db = float(r.eta_db)
        self.si_m = np.asarray(mission.interference.si_m, dtype=float).reshape(-1, 3)
        #: (si, sysid, voxel) -> [sum gain dB, count, sum x, sum y, sum z]
        self._si_bins: dict[tuple[int, int, tuple[int, int, int]], list[float]] = {}
        #: (a2a, pair, voxel a, voxel b) -> [sum gain dB, count, sum log-distance term]
        self._link_bins: dict[tuple[bool, tuple[int, int], _Voxel, _Voxel], list[float]] = {}
        self.theta = self.nominal.copy()
        self.theta_cov = np.zeros((3, 3))
        self.sigma_db = self.cfg.floor_sigma_db
        self.fields: list[_SiField | None] = [None] * self.si_m.shape[0]
        self.reports = 0
        self.rejected_bins = 0
        self.rejected_vehicles: set[tuple[int, int]] = set()
        self.fitted = False
        self._length_m = self.cfg.decorrelation_m / math.sqrt(2.0)
        #: the one-sided quantile of cap_risk
        self.z = self.cfg.z

    # ------------------------------------------------------------------ data
    def add_si(self, si: int, sysid: int, x_m: ArrayLike, gain_db: float) -> None:
        """A measured gain (dB) of the link UAV ``sysid`` at ``x_m`` (mission ENU m) <-> SI ``si``."""
        x = [float(v) for v in np.asarray(x_m, dtype=float).reshape(3)]
        if not (0 <= si < self.si_m.shape[0] and all(map(math.isfinite, x)) and math.isfinite(gain_db)):
            return
        b = self._si_bins.setdefault((si, sysid, _voxel(x, self.cfg.voxel_m)), [0.0, 0.0, 0.0, 0.0, 0.0])
        b[0] += gain_db
        b[1] += 1.0
        b[2] += x[0]
        b[3] += x[1]
        b[4] += x[2]
        self.reports += 1

    def add_link(self, a2a: bool, pair: tuple[int, int], a_m: ArrayLike, b_m: ArrayLike, gain_db: float) -> None:
        """A measured gain (dB) of a primary link between ends ``a_m``, ``b_m`` (mission ENU m);
        ``pair`` names its two nodes (any ids, order free), ``a2a`` its class."""
        a = [float(v) for v in np.asarray(a_m, dtype=float).reshape(3)]
        b = [float(v) for v in np.asarray(b_m, dtype=float).reshape(3)]
        d = math.dist(a, b)
        if not (d > 0 and math.isfinite(d) and math.isfinite(gain_db)):
            return
        key = (bool(a2a), (min(pair), max(pair)), _voxel(a, self.cfg.voxel_m), _voxel(b, self.cfg.voxel_m))
        bin_ = self._link_bins.setdefault(key, [0.0, 0.0, 0.0])
        bin_[0] += gain_db
        bin_[1] += 1.0
        bin_[2] += 10.0 * math.log10(d)
        self.reports += 1

    # ------------------------------------------------------------------ fit
    def _kernel(self, a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
        d2 = cdist(a, b, "sqeuclidean")
        return np.asarray(self.sigma_db ** 2 * np.exp(-0.5 * d2 / self._length_m ** 2))

    def _law_basis(self, si: int, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(P, 2)`` the UAV-SI law's sensitivity to (offset, alpha_a2g) at UAV points ``x`` (mission
        ENU m): ``-gain_dB = delta + alpha_a2g L``, ``L = 10 log10 d``."""
        d = np.maximum(np.linalg.norm(x - self.si_m[si], axis=-1), 1e-3)
        return np.column_stack([np.ones(d.size), 10.0 * np.log10(d)])

    def _total_kernel(self, a: NDArray[np.float64], h_a: NDArray[np.float64], b: NDArray[np.float64],
                      h_b: NDArray[np.float64]) -> NDArray[np.float64]:
        """An SI's gain covariance about the fitted law between points ``a`` and ``b`` (law bases
        ``h_a``, ``h_b``): the shadowing field plus the law's own uncertainty (universal kriging:
        ``k(a, b) + h(a)' C h(b)``, ``C`` the parameters' covariance), so a measured place pins the gain
        there whatever the parameters, and an unmeasured one carries both."""
        return self._kernel(a, b) + h_a @ self.theta_cov[np.ix_((0, 2), (0, 2))] @ h_b.T

    def _noise_var(self, n: NDArray[np.float64]) -> NDArray[np.float64]:
        # measurement noise and 1 dB quantization averaged over the bin, plus the field's spread inside it
        inside = 2.0 * (1.0 - math.exp(-0.25 * self.cfg.voxel_m ** 2 / self.cfg.decorrelation_m ** 2))
        return np.asarray((self.cfg.noise_db ** 2 + 1.0 / 12.0) / n + inside * self.sigma_db ** 2)

    def _si_arrays(self) -> tuple[NDArray[Any], ...]:
        keys = list(self._si_bins)
        vals = np.array([self._si_bins[k] for k in keys]).reshape(-1, 5)
        si = np.array([k[0] for k in keys], dtype=int)
        sysid = np.array([k[1] for k in keys], dtype=int)
        n = vals[:, 1]
        x = vals[:, 2:5] / n[:, None]
        y = vals[:, 0] / n
        diff = x - self.si_m[si] if si.size else np.zeros((0, 3))
        ld = 10.0 * np.log10(np.maximum(np.sqrt((diff ** 2).sum(axis=1)), 1e-3))
        return si, sysid, x, y, n, ld

    def _param_fit(self, rows: NDArray[np.float64], y: NDArray[np.float64], n_eff: float) -> None:
        """Least squares of ``-(y + eta0) = delta + alpha_c L`` with a prior at the mission's values
        (10 dB, 0.3, 0.3). Shadowing makes nearby bins' residuals alike: with ``n_eff`` independent
        places among the rows, the covariance grows by up to ``rows / n_eff`` (as much as the
        residual is field rather than noise)."""
        prior_sd = np.array([10.0, 0.3, 0.3])
        field = self.sigma_db ** 2 / (self.sigma_db ** 2 + self.cfg.noise_db ** 2)
        inflate = 1.0 + field * max(rows.shape[0] / max(n_eff, 1.0) - 1.0, 0.0)
        s2 = max(self.sigma_db, 1.0) ** 2 * inflate
        a = rows / math.sqrt(s2)
        rhs = (-(y + self.eta0_db)) / math.sqrt(s2)
        prec = a.T @ a + np.diag(1.0 / prior_sd ** 2)
        b = a.T @ rhs + self.nominal / prior_sd ** 2
        self.theta_cov = np.linalg.inv(prec)
        self.theta = self.theta_cov @ b

    def fit(self) -> None:
        """Fit the parameters and the SI fields to every bin; reject the outliers; fit again."""
        si, sysid, x, y, n, ld = self._si_arrays()
        lk = list(self._link_bins)
        lv = np.array([self._link_bins[k] for k in lk]).reshape(-1, 3)
        l_a2a = np.array([k[0] for k in lk], dtype=bool)
        l_y = lv[:, 0] / np.maximum(lv[:, 1], 1.0)
        l_ld = lv[:, 2] / np.maximum(lv[:, 1], 1.0)
        rows_si = np.column_stack([np.ones(si.size), np.zeros(si.size), ld])
        rows_l = np.column_stack([np.ones(l_a2a.size), np.where(l_a2a, l_ld, 0.0), np.where(l_a2a, 0.0, l_ld)])
        rows = np.vstack([rows_si, rows_l])
        yy = np.concatenate([y, l_y])
        if not yy.size:
            return
        keep = np.ones(yy.size, dtype=bool)
        cell = self.cfg.decorrelation_m
        places = {(int(m), *np.floor(p / cell).astype(int).tolist()) for m, p in zip(si, x, strict=True)}
        n_eff = float(len(places) + len({k[1] for k in lk}))
        for _ in range(2):  # the second pass judges against a fit without the first pass's outliers
            self._param_fit(rows[keep], yy[keep], n_eff)
            pred = -(rows @ self.theta) - self.eta0_db
            res = yy - pred
            mad = float(np.median(np.abs(res[keep] - np.median(res[keep])))) if keep.any() else 0.0
            self.sigma_db = max(1.4826 * mad, self.cfg.floor_sigma_db)
            keep_si = keep[: si.size] & self._loo_keep(si, sysid, x, res[: si.size], n)
            keep = np.concatenate([keep_si, keep[si.size:]])
        self.rejected_bins = int(np.count_nonzero(~keep))
        self._param_fit(rows[keep], yy[keep], n_eff)
        res = yy - (-(rows @ self.theta) - self.eta0_db)
        r_si = res[: si.size]
        k_si = keep[: si.size]
        noise = self._noise_var(n)
        if k_si.any():
            s2 = float(np.mean(r_si[k_si] ** 2 - noise[k_si]))
            self.sigma_db = max(math.sqrt(max(s2, 0.0)), self.cfg.floor_sigma_db)
        noise = self._noise_var(n)
        for m in range(self.si_m.shape[0]):
            sel = (si == m) & k_si
            if not sel.any():
                self.fields[m] = None
                continue
            h = self._law_basis(m, x[sel])
            k_inv = np.linalg.inv(self._total_kernel(x[sel], h, x[sel], h) + np.diag(noise[sel]))
            self.fields[m] = _SiField(x_m=x[sel], alpha=k_inv @ r_si[sel], k_inv=k_inv, h_m=h)
        self.fitted = True

    def _loo_keep(self, si: NDArray[np.intp], sysid: NDArray[np.intp], x: NDArray[np.float64],
                  res: NDArray[np.float64], n: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Which SI bins agree with the others: each bin against the leave-one-out kriging of its SI's
        other bins, and each vehicle's bins of one SI against the other vehicles' bins."""
        keep = np.ones(si.size, dtype=bool)
        noise = self._noise_var(n)
        z, floor = self.cfg.reject_z, self.cfg.reject_floor_db
        self.rejected_vehicles = set()
        for m in np.unique(si).tolist():
            idx = np.flatnonzero(si == m)
            k = self._kernel(x[idx], x[idx]) + np.diag(noise[idx])
            k_inv = np.linalg.inv(k)
            diag = np.diag(k_inv)
            loo_res = (k_inv @ res[idx]) / diag
            bad = np.abs(loo_res) > np.maximum(z / np.sqrt(diag), floor)
            keep[idx[bad]] = False
            # then whole vehicles, the worst first, each judged without the ones already rejected
            # (a broken radio's bins would otherwise drag its neighbours' predictions with them)
            live = idx[keep[idx]]
            while np.unique(sysid[live]).size >= 2:
                k_inv = np.linalg.inv(self._kernel(x[live], x[live]) + np.diag(noise[live]))
                alpha = k_inv @ res[live]
                worst, worst_s = 1.0, None
                for s in np.unique(sysid[live]).tolist():
                    b = np.flatnonzero(sysid[live] == s)
                    # block leave-out: the vehicle's bins predicted from every other bin of this SI
                    c_b = np.linalg.inv(k_inv[np.ix_(b, b)])
                    err = abs(float((c_b @ alpha[b]).mean()))
                    ratio = err / max(3.0 * math.sqrt(max(float(c_b.mean()), 0.0)), floor)
                    if ratio > worst:
                        worst, worst_s = ratio, s
                if worst_s is None:
                    break
                keep[idx[sysid[idx] == worst_s]] = False
                self.rejected_vehicles.add((int(worst_s), int(m)))
                live = idx[keep[idx]]
        return keep

    # ------------------------------------------------------------------ the estimate
    @property
    def alpha_a2a(self) -> float:
        return float(self.theta[1])

    @property
    def alpha_a2g(self) -> float:
        return float(self.theta[2])

    @property
    def eta_db(self) -> float:
        """The estimated reference loss (dB): the mission's plus the fitted offset."""
        return float(self.eta0_db + self.theta[0])

    def si_residual(self, points_m: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(P, M)`` mean and standard deviation (dB) of the UAV-SI gain above the fitted law at
        UAV positions ``points_m`` (``(P, 3)``, mission ENU m), parametric uncertainty included."""
        p = np.asarray(points_m, dtype=float).reshape(-1, 3)
        m = self.si_m.shape[0]
        mean = np.zeros((p.shape[0], m))
        var = np.zeros((p.shape[0], m))
        c = self.theta_cov[np.ix_((0, 2), (0, 2))]
        for j, f in enumerate(self.fields):
            h = self._law_basis(j, p)
            prior = self.sigma_db ** 2 + np.einsum("pi,ij,pj->p", h, c, h)  # field and law, unmeasured
            if f is None:
                var[:, j] = prior
                continue
            ks = self._total_kernel(p, h, f.x_m, f.h_m)
            mean[:, j] = ks @ f.alpha
            var[:, j] = prior - ((ks @ f.k_inv) * ks).sum(axis=1)
        return mean, np.sqrt(np.maximum(var, 0.0))

    def si_upper_db(self, points_m: ArrayLike) -> NDArray[np.float64]:
        """``(P, M)`` the ``1 - cap_risk`` upper bound (dB) of each UAV-SI gain above the fitted law."""
        mean, sd = self.si_residual(points_m)
        return mean + self.z * sd

    def path_upper_db(self, waypoints_m: ArrayLike, margin_m: float) -> NDArray[np.float64]:
        """``(M,)`` the upper bound (dB) over a polyline (mission ENU m) widened by ``margin_m``.

        Evaluated on points at most ``D / 6`` apart along the polyline, plus the field's possible
        change within half the spacing used and the margin (``z sigma sqrt(2 (1 - rho))``). A single
        waypoint (a hold) is evaluated where it is: only the margin widens it.
        """
        w = np.asarray(waypoints_m, dtype=float).reshape(-1, 3)
        step = self.cfg.decorrelation_m / 6.0
        pts = [w[0]]
        spacing_m = 0.0
        for a, b in itertools.pairwise(w):
            length_m = float(np.linalg.norm(b - a))
            k = max(int(math.ceil(length_m / step)), 1)
            spacing_m = max(spacing_m, length_m / k)
            t = np.linspace(0.0, 1.0, k + 1)[1:]
            pts.extend(a + t[:, None] * (b - a))
        ub = self.si_upper_db(np.array(pts)).max(axis=0)
        # every point of a segment lies within half a spacing of a sample point
        reach = 0.5 * spacing_m + max(float(margin_m), 0.0)
        rho = math.exp(-(reach / self.cfg.decorrelation_m) ** 2)
        return np.asarray(ub + self.z * self.sigma_db * math.sqrt(2.0 * (1.0 - rho)))

    def summary(self) -> dict[str, Any]:
        """The estimate in the result JSON."""
        return {"alpha_a2a": self.alpha_a2a, "alpha_a2g": self.alpha_a2g, "eta_db": self.eta_db,
                "eta_offset_db": float(self.theta[0]), "shadowing_sigma_db": self.sigma_db,
                "param_sd": [float(math.sqrt(max(v, 0.0))) for v in np.diag(self.theta_cov)],
                "reports": self.reports, "bins": len(self._si_bins) + len(self._link_bins),
                "rejected_bins": self.rejected_bins,
                "rejected_vehicle_si": sorted([list(v) for v in self.rejected_vehicles]),
                "cap_risk": self.cfg.cap_risk}

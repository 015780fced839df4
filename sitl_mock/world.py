"""The mock's true radio world: the propagation the vehicles really fly in, hidden from the controller.

One job: say what power a receiver gets from a transmitter anywhere (mission ENU metres), for the
mock's cap monitor, its radio reports and its true max flow. The law is the paper's (Sec. II:
``PL(d) = 10 alpha log10 d + eta``, A2A between two aerial nodes, A2G for any link touching a ground
node, reciprocal), written here and not taken from the controller's model, so that a world given by
``WORLD.toml`` can differ from what the mission tells the planner: other exponents, another
reference loss, and a spatially correlated, reciprocal log-normal shadowing field. Without a world
file the world is the mission's own channel (no shadowing), which is what the mock judged before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controller.core.errors import InputError
from controller.core.toml_file import read_toml
from sitl_mock.truth_kernels import a2g_gains

__all__ = ["FEATURES", "ChannelTruth", "ReportConfig", "ShadowField", "World", "load_world", "parse_world"]

#: random Fourier features of the shadowing field (its variance is sigma^2 within a few per cent)
FEATURES = 256
#: a world file is small; anything larger is not one
MAX_WORLD_BYTES = 64 * 1024
_CHANNEL_KEYS = ("alpha_a2a", "alpha_a2g", "eta_offset_db", "shadowing_sigma_db", "shadowing_decorrelation_m", "seed")
_REPORT_KEYS = ("rate_hz", "noise_sigma_db", "step_db", "floor_dbm", "enabled")


@dataclass(frozen=True)
class ChannelTruth:
    """The true channel's parameters (``None``: as the mission says).

    ``eta_offset_db`` is the true reference loss minus the mission's (dB); the shadowing field has
    standard deviation ``shadowing_sigma_db`` (dB) and correlation ``exp(-(d / D)^2)`` (``1/e`` at
    ``d = D = shadowing_decorrelation_m``) when one end of a link moves by ``d`` (m).
    """

    alpha_a2a: float | None = None
    alpha_a2g: float | None = None
    eta_offset_db: float = 0.0
    shadowing_sigma_db: float = 0.0
    shadowing_decorrelation_m: float = 50.0
    seed: int = 0


@dataclass(frozen=True)
class ReportConfig:
    """How each mock relay reports what its radio hears (docs/RADIO_REPORTS.md).

    ``rate_hz`` reports of every heard node per simulated second, Gaussian measurement noise of
    ``noise_sigma_db`` (dB) then quantization to ``step_db`` steps, nothing below ``floor_dbm``.
    """

    rate_hz: float = 1.0
    noise_sigma_db: float = 1.0
    step_db: float = 1.0
    floor_dbm: float = -120.0
    enabled: bool = True


class ShadowField:
    """A reciprocal, spatially correlated Gaussian field ``s(a, b)`` in dB over link end pairs.

    ``s(a, b) = sigma (F(a, b) + F(b, a)) / sqrt(2)``, ``F`` a sum of :data:`FEATURES` random Fourier
    features of the 6-D squared-exponential kernel with length ``l = D / sqrt(2)`` (``D`` the
    decorrelation distance), so ``s(a, b) = s(b, a)`` exactly and, moving one end by ``d`` with the
    other fixed far away, the correlation is ``exp(-d^2 / D^2)``. Seeded: the same seed, the same field.
    """

    def __init__(self, sigma_db: float, decorrelation_m: float, seed: int, features: int = FEATURES) -> None:
        self.sigma_db = float(sigma_db)
        rng = np.random.default_rng([int(seed), 0x5EED])
        length_m = float(decorrelation_m) / math.sqrt(2.0)
        self.omega = rng.normal(0.0, 1.0 / length_m, size=(features, 6))
        self.phase = rng.uniform(0.0, 2.0 * math.pi, size=features)
        self.amp = math.sqrt(2.0 / features)

    def _f(self, a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
        arg = a @ self.omega[:, :3].T + b @ self.omega[:, 3:].T + self.phase
        return self.amp * np.cos(arg).sum(axis=-1)

    def db(self, a_m: ArrayLike, b_m: ArrayLike) -> NDArray[np.float64]:
        """``s(a, b)`` (dB) for ends ``a_m``, ``b_m`` (``(..., 3)`` mission ENU m, broadcast)."""
        a = np.asarray(a_m, dtype=float)
        b = np.asarray(b_m, dtype=float)
        a, b = np.broadcast_arrays(a, b)
        if self.sigma_db == 0.0:
            return np.zeros(a.shape[:-1])
        return self.sigma_db * (self._f(a, b) + self._f(b, a)) / math.sqrt(2.0)


def _smooth_step(y: NDArray[np.float64], zeta: float, kappa: float, y0: float) -> NDArray[np.float64]:
    """The paper's ``u(y) = zeta e^(-kappa y - ln y0) / (1 + e^(-kappa y - ln y0))`` (eq:smooth_step)."""
    t = -kappa * y - math.log(y0)
    return zeta * 0.5 * (1.0 + np.tanh(0.5 * t))


@dataclass
class World:
    """The true channel of one mission's area (see the module docstring).

    Parameters
    ----------
    mission:
        The mission (BS, UE, SI positions in mission ENU m, powers, safety term, bandwidth).
    channel, reports:
        The world's truth and its relays' report settings.
    """

    mission: Any
    channel: ChannelTruth = field(default_factory=ChannelTruth)
    reports: ReportConfig = field(default_factory=ReportConfig)

    def __post_init__(self) -> None:
        m, c = self.mission, self.channel
        self.alpha_a2a = float(m.radio.alpha_a2a if c.alpha_a2a is None else c.alpha_a2a)
        self.alpha_a2g = float(m.radio.alpha_a2g if c.alpha_a2g is None else c.alpha_a2g)
        self.eta_db = float(m.radio.eta_db) + float(c.eta_offset_db)
        self.shadow = ShadowField(c.shadowing_sigma_db, c.shadowing_decorrelation_m, c.seed)
        self.bs_m = np.asarray(m.bs_m, dtype=float)
        self.ue_m = np.asarray(m.ue_m, dtype=float)
        self.ue_aerial = bool(m.ue_aerial)
        self.si_m = np.ascontiguousarray(np.asarray(m.interference.si_m, dtype=float).reshape(-1, 3))
        self.si_power_w = np.asarray(m.interference.si_power_w, dtype=float).reshape(-1)

    @property
    def is_mission(self) -> bool:
        """True when this world is exactly the mission's channel."""
        c = self.channel
        r = self.mission.radio
        return (self.alpha_a2a == float(r.alpha_a2a) and self.alpha_a2g == float(r.alpha_a2g)
                and c.eta_offset_db == 0.0 and c.shadowing_sigma_db == 0.0)

    def describe(self) -> dict[str, Any]:
        """The world's parameters (the result JSON's ``true_world``)."""
        c = self.channel
        return {"alpha_a2a": self.alpha_a2a, "alpha_a2g": self.alpha_a2g, "eta_db": self.eta_db,
                "eta_offset_db": c.eta_offset_db, "shadowing_sigma_db": c.shadowing_sigma_db,
                "shadowing_decorrelation_m": c.shadowing_decorrelation_m, "seed": c.seed,
                "reports_hz": self.reports.rate_hz if self.reports.enabled else 0.0}

    # ------------------------------------------------------------------ the law
    def gain(self, a_m: ArrayLike, b_m: ArrayLike, aerial_link: ArrayLike) -> NDArray[np.float64]:
        """Power gain ``|h|^2`` (linear) between ends ``a_m`` and ``b_m`` (``(..., 3)`` mission ENU m);
        ``aerial_link`` says where both ends are aerial (A2A) rather than one on the ground (A2G)."""
        a = np.asarray(a_m, dtype=float)
        b = np.asarray(b_m, dtype=float)
        diff = a - b
        d = np.sqrt(np.einsum("...k,...k->...", diff, diff))
        alpha = np.where(np.asarray(aerial_link, dtype=bool), self.alpha_a2a, self.alpha_a2g)
        loss_db = 10.0 * alpha * np.log10(d) + self.eta_db - self.shadow.db(a, b)
        return np.asarray(10.0 ** (-loss_db / 10.0), dtype=float)

    def si_gain(self, uav_m: ArrayLike) -> NDArray[np.float64]:
        """``(N, M)`` true gains UAV ``i`` <-> SI ``m`` (A2G: the SIs are on the ground)."""
        uav = np.asarray(uav_m, dtype=float).reshape(-1, 3)
        if self.shadow.sigma_db == 0.0:  # the cap monitor's every tick: one compiled loop
            return a2g_gains(np.ascontiguousarray(uav), self.si_m, self.alpha_a2g, self.eta_db)
        with np.errstate(divide="ignore"):
            return self.gain(uav[:, None, :], self.si_m[None, :, :], False)

    def node_positions(self, uav_m: ArrayLike) -> NDArray[np.float64]:
        """``(N+2, 3)`` BS, UAVs (chain order), UE, mission ENU m."""
        uav = np.asarray(uav_m, dtype=float).reshape(-1, 3)
        return np.vstack([self.bs_m, uav, self.ue_m])

    def node_aerial(self, n_uav: int) -> NDArray[np.bool_]:
        aerial = np.ones(n_uav + 2, dtype=bool)
        aerial[0] = False
        aerial[-1] = self.ue_aerial
        return aerial

    # ------------------------------------------------------------------ the true flow
    def true_max_flow_bps(self, uav_m: ArrayLike, p_w: ArrayLike) -> float:
        """BS -> UE max flow (bit/s) of UAVs at ``uav_m`` (mission ENU m, chain order) at powers ``p_w`` (W).

        The paper's TDMA network (eq:sir with its safety term, eq:edge) on this world's gains: the
        least chain hop on the line, the max flow over all pairs on the mesh.
        """
        from controller.model.maxflow import mesh_edge_max_flow_bps

        m = self.mission
        nodes = self.node_positions(uav_m)
        n = nodes.shape[0]
        p = np.concatenate([[m.radio.bs_power_w], np.asarray(p_w, dtype=float).reshape(-1), [m.radio.ue_power_w]])
        aerial = self.node_aerial(n - 2)
        with np.errstate(divide="ignore"):
            g = self.gain(nodes[:, None, :], nodes[None, :, :], aerial[:, None] & aerial[None, :])
            si = self.gain(nodes[:, None, :], self.si_m[None, :, :], False)
        np.fill_diagonal(g, 0.0)
        interference_w = si @ self.si_power_w if self.si_m.size else np.zeros(n)
        st = m.safety_term
        diff = nodes[:, None, :] - nodes[None, :, :]
        d = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        u = st.chi_w * _smooth_step(d / st.r_int_m, st.zeta, st.kappa, st.y0)
        np.fill_diagonal(u, 0.0)
        total_u = u.sum(axis=1)
        # SIR_{i->j}: the receiver's safety sum without the transmitter's own term
        den = interference_w[None, :] + total_u[None, :] - u.T
        sir = p[:, None] * g / np.maximum(den, 1e-30)
        half_b = 0.5 * float(m.radio.bandwidth_hz)
        rate = half_b * (np.log2(1.0 + sir) + np.log2(1.0 + sir.T))
        if m.graph.topology == "line":
            return float(min(rate[k, k + 1] for k in range(n - 1)))
        iu, ju = np.triu_indices(n, k=1)
        return float(mesh_edge_max_flow_bps(rate[iu, ju], np.column_stack([iu, ju]).astype(np.intp), n))

    # ------------------------------------------------------------------ reports
    def received_dbm(self, rx_m: ArrayLike, tx_m: ArrayLike, tx_w: ArrayLike,
                     aerial_link: ArrayLike) -> NDArray[np.float64]:
        """True received power (dBm) at ``rx_m`` from transmitters at ``tx_m`` (mission ENU m) of ``tx_w`` W."""
        with np.errstate(divide="ignore"):
            p_w = np.asarray(tx_w, dtype=float) * self.gain(rx_m, tx_m, aerial_link)
            return np.asarray(10.0 * np.log10(p_w) + 30.0)


def _number(table: dict[str, Any], key: str, section: str, source: str, low: float, high: float) -> float | None:
    if key not in table:
        return None
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not low <= v <= high:
        raise InputError(f"{source}: {section}.{key}", v, f"a number in [{low:g}, {high:g}]")
    return float(v)


def parse_world(data: dict[str, Any], mission: Any, source: str = "world") -> World:
    """A :class:`World` from a parsed WORLD.toml (``[channel]``, ``[reports]``); bad input raises InputError."""
    for section in data:
        if section not in ("channel", "reports"):
            raise InputError(f"{source}: [{section}]", section, "[channel] or [reports]")
    ch = data.get("channel", {})
    rep = data.get("reports", {})
    for section, table, keys in (("channel", ch, _CHANNEL_KEYS), ("reports", rep, _REPORT_KEYS)):
        if not isinstance(table, dict):
            raise InputError(f"{source}: {section}", table, "a table")
        for key in table:
            if key not in keys:
                raise InputError(f"{source}: {section}.{key}", table[key], "one of " + ", ".join(keys))
    truth = ChannelTruth()
    values: dict[str, Any] = {}
    for key, lo, hi in (("alpha_a2a", 1.0, 6.0), ("alpha_a2g", 1.0, 6.0), ("eta_offset_db", -60.0, 60.0),
                        ("shadowing_sigma_db", 0.0, 20.0), ("shadowing_decorrelation_m", 0.1, 1e5)):
        x = _number(ch, key, "channel", source, lo, hi)
        if x is not None:
            values[key] = x
    if "seed" in ch:
        s = ch["seed"]
        if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s < 2**63:
            raise InputError(f"{source}: channel.seed", s, "an integer in [0, 2^63)")
        values["seed"] = int(s)
    truth = replace(truth, **values)
    rvalues: dict[str, Any] = {}
    for key, lo, hi in (("rate_hz", 0.01, 50.0), ("noise_sigma_db", 0.0, 20.0), ("step_db", 0.0, 10.0),
                        ("floor_dbm", -200.0, 0.0)):
        x = _number(rep, key, "reports", source, lo, hi)
        if x is not None:
            rvalues[key] = x
    if "enabled" in rep:
        if not isinstance(rep["enabled"], bool):
            raise InputError(f"{source}: reports.enabled", rep["enabled"], "true or false")
        rvalues["enabled"] = rep["enabled"]
    return World(mission, truth, replace(ReportConfig(), **rvalues))


def load_world(path: str | Path, mission: Any) -> World:
    """Read and validate a WORLD.toml for ``mission``; raise :class:`InputError` on the first bad value."""
    return parse_world(read_toml(path, "--world", MAX_WORLD_BYTES), mission, str(path))

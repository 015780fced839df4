"""The mission's model and method: ``[radio]``, ``[safety_term]``, ``[graph]`` and ``[planner]``.

The radio keys are the paper's Table I in SI units at the edges' spelling (dBm, Hz); the
:class:`RadioConfig` converts to watts once. Part of the one mission schema
(:mod:`controller.model.mission`).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, get_args

from pydantic import ValidationInfo, model_validator
from pydantic.dataclasses import dataclass

from controller.core.units import dbm_to_w
from controller.model.mission_schema import (
    MAX_EXTENT_M,
    MAX_UAVS,
    SECTION,
    SEED,
    Bool,
    Expect,
    Int,
    Num,
    OneOf,
    context,
    key,
    rule,
)

__all__ = ["LOOKAHEAD_ENDS", "PLANE_MODES", "STEP_RULES", "GraphConfig", "PlannerConfig", "RadioConfig",
           "SafetyTermConfig"]

C_M_S = 299_792_458.0  # the speed of light
PlaneMode = Literal["3d", "xy", "xz", "yz"]
StepRule = Literal["paper", "lookahead"]  # Algorithm 1 as written, or planned ahead (controller.optim.planner)
LookaheadEnd = Literal["last", "best"]  # where the lookahead rule's flights end (controller.optim.lookahead)
PLANE_MODES, STEP_RULES, LOOKAHEAD_ENDS = get_args(PlaneMode), get_args(StepRule), get_args(LookaheadEnd)
REUSE = ("an integer in [2, N + 1] (with K = 1 every relay would transmit and receive in the same slot: half-duplex "
         "forbids it)")


@dataclass(frozen=True, config=SECTION)
class RadioConfig:
    """Radio and propagation settings (paper Sec. II, Table I)."""
    carrier_hz: Num = key(2.0e9, "carrier frequency `f_c`", ge=1e6, le=1e12)
    bandwidth_hz: Num = key(10.0e3, "bandwidth `B` of `eq:edge`", ge=1.0, le=1e10)
    alpha_a2a: Num = key(2.05, "path-loss exponent `alpha_1` between two aerial nodes", gt=0.0, le=10.0)
    alpha_a2g: Num = key(2.32, "path-loss exponent `alpha_2` of links touching a ground node", gt=0.0, le=10.0)
    reference_loss: Annotated[str, OneOf(Literal["free_space", "none"])] = key(
        "free_space", "path loss `eta` at 1 m (see below)")
    p_max_dbm: Num = key(20.0, "UAV transmit power cap `P_max`", ge=-60.0, le=60.0)
    p_min_dbm: Num = key(-30.0, "lowest setting of the relay radio, < `p_max_dbm` (see below)", ge=-100.0, le=60.0)
    bs_power_dbm: Num = key(20.0, "BS transmit power (fixed, not optimized)", ge=-60.0, le=60.0)
    ue_power_dbm: Num = key(20.0, "UE transmit power (fixed, not optimized)", ge=-60.0, le=60.0)
    fading: Annotated[str, OneOf(Literal["none", "rayleigh"])] = key("none", "small-scale fading (see below)")
    fading_seed: Int = key(0, "seed of the Rayleigh draws", ge=0, le=SEED)
    airtime: Annotated[str, OneOf(Literal["ignored", "shared"])] = key(
        "ignored", "whether a hop rate counts its share of the frame (see below)")
    schedule: Annotated[str, OneOf(Literal["tdma", "reuse"])] = key(
        "tdma", "one transmission per slot, or spatial reuse (see below)")
    reuse_hops: Annotated[Int, Expect(REUSE)] = key(2, 'reuse distance `K`, only with `schedule = "reuse"`', ge=2,
                                                    le=MAX_UAVS + 1)
    estimation: Annotated[str, OneOf(Literal["on", "off"])] = key(
        "on", "learn the channel from the relays' radio reports (see below)")
    cap_risk: Num = key(0.001, "chance a learned UAV-SI gain exceeds the bound a cap uses (see below)",
                        ge=1e-9, le=0.5)
    shadowing_decorrelation_m: Num = key(20.0, "shadowing decorrelation distance the estimator assumes",
                                         ge=1.0, le=1e5)
    listen_s: Num = key(60.0, "after convergence, a learning flight holds and listens this long, vehicle s "
                        "(see below)", ge=0.0, le=86400.0)

    @model_validator(mode="wrap")
    @classmethod
    def _rules(cls, data: Any, handler: Any) -> RadioConfig:
        r: RadioConfig = handler(data)
        if isinstance(data, dict) and "reuse_hops" in data and r.schedule != "reuse":
            raise rule("radio.reuse_hops", r.reuse_hops, 'used only with radio.schedule = "reuse"')
        if r.p_min_dbm >= r.p_max_dbm:
            raise rule("radio.p_min_dbm", r.p_min_dbm, f"a number < radio.p_max_dbm ({r.p_max_dbm:g})")
        return r

    @property
    def eta_db(self) -> float:  # path loss at 1 m, dB (A2A and A2G alike, as in the paper)
        return 0.0 if self.reference_loss == "none" else 20.0 * math.log10(4.0 * math.pi * self.carrier_hz / C_M_S)

    @property
    def p_max_w(self) -> float:
        return float(dbm_to_w(self.p_max_dbm))

    @property
    def p_min_w(self) -> float:
        return float(dbm_to_w(self.p_min_dbm))

    @property
    def bs_power_w(self) -> float:
        return float(dbm_to_w(self.bs_power_dbm))

    @property
    def ue_power_w(self) -> float:
        return float(dbm_to_w(self.ue_power_dbm))


@dataclass(frozen=True, config=SECTION)
class SafetyTermConfig:
    """The smoothed-step safety term of ``eq:sir``: ``chi * sum_k u(d_jk / r_int)``, ``chi`` in watts."""
    chi_w: Num = key(1.0, "weight `chi` of the safety term, **watts** (it adds to interference)", ge=0.0, le=1e6)
    zeta: Num = key(1.0, "height `zeta` of the smoothed step", ge=0.0, le=1e6)
    kappa: Num = key(10.0, "steepness `kappa`", gt=0.0, le=1e6)
    y0: Num = key(1e-3, "offset `y0` (`u(0) = zeta / (1 + y0)`)", gt=0.0, le=1.0)
    r_int_m: Num = key(5.0, "interference radius `r_int`", gt=0.0, le=MAX_EXTENT_M)



@dataclass(frozen=True, config=SECTION)
class GraphConfig:
    """Topology and Laplacian variant (``"weighted"``: the matrix the paper's gradient fits)."""
    topology: Annotated[str, OneOf(Literal["line", "mesh"])] = key(
        "line", "the paper's line graph (BS, UAV chain, UE) or all node pairs")
    laplacian: Annotated[str, OneOf(Literal["weighted", "normalized"])] = key(
        "weighted", "the Laplacian's normalization (see below)")
    endpoint_weight: Num = key(1.0, "node weight `w` of the BS and the UE", ge=1e-9, le=1e9)
    uav_weight: Num = key(0.01, 'node weight `w` of every UAV ("small non-zero", Sec. IV-A)', ge=1e-9, le=1e9)

    @model_validator(mode="after")
    def _rules(self, info: ValidationInfo) -> GraphConfig:
        if not (ctx := context(info)):
            return self
        radio, n = ctx["radio"], len(ctx["uavs"].initial_m)
        why = 'with graph.topology = "mesh" (the slot plan schedules the chain\'s hops)'
        if self.topology != "line" and radio.schedule != "tdma":
            raise rule("radio.schedule", radio.schedule, f'radio.schedule = "tdma" {why}')
        if self.topology != "line" and radio.airtime != "ignored":
            raise rule("radio.airtime", radio.airtime, f'radio.airtime = "ignored" {why}')
        if radio.schedule == "reuse" and radio.reuse_hops > n + 1:
            raise rule("radio.reuse_hops", radio.reuse_hops, f"at most N + 1 = {n + 1} (the chain's hop count; "
                       "K = N + 1 is TDMA)")
        return self


@dataclass(frozen=True, config=SECTION)
class PlannerConfig:
    """Algorithm 1 settings. ``mode`` restricts motion to 3D or one plane (xy, xz, yz)."""
    objective: Annotated[str, OneOf(Literal["flow", "lambda2", "softmin"])] = key(
        "flow", "the max flow itself, `lambda_2` (the paper) or a softmin of rates (see below)")
    mode: Annotated[str, OneOf(PlaneMode)] = key(
        "3d", "move in 3D or only within one plane (the other coordinate stays fixed)")
    max_step_m: Num = key(5.0, "largest move of any UAV per iteration (see below)", gt=0.0, le=MAX_EXTENT_M)
    max_iterations: Int = key(200, "iteration cap (see below)", ge=1, le=1_000_000)
    epsilon_bps: Num = key(1.0, "stop when the max flow changes by at most this twice in a row", ge=0.0, le=1e12)
    min_power_stage: Bool = key(True, "after the max-min allocation, the optimal one of least total power (see below)")
    softmin_temperature_bps: Num = key(1000.0, "temperature `T` of the softmin objective, bit/s", gt=0.0, le=1e12)
    step_rule: Annotated[str, OneOf(StepRule)] = key(
        "lookahead", "how many model iterations one flown iteration takes (see below)")
    lookahead_end: Annotated[str, OneOf(LookaheadEnd)] = key(
        "last", 'where the `"lookahead"` rule\'s flights end (see below)')



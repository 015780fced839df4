"""The mission's places: ``[mission]`` (the frame's geodetic origin), ``[nodes]``, ``[safety]``,
``[interference]`` and ``[uavs]``.

Every position here is in the mission frame, ENU metres about ``[mission.origin]``; the rules
between these tables (a UAV inside the geofence, apart from every other node) are their model
validators. Part of the one mission schema (:mod:`controller.model.mission`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, ValidationInfo, model_validator
from pydantic.dataclasses import dataclass

from controller.model import mission_schema as ms
from controller.model.mission_schema import MAX_UAVS, SECTION, SEED, Expect, Int, Num, OneOf, Str, context, key, rule

__all__ = ["MAX_ALTITUDE_M", "MIN_ALTITUDE_M", "MIN_NODE_DISTANCE_M", "InterferenceTable", "Layout", "MissionTable",
           "NodesTable", "Origin", "SafetyBox", "UavsTable", "si_layout"]

#: Altitudes (z of positions, safety bounds) lie in [MIN_ALTITUDE_M, MAX_ALTITUDE_M], mission ENU m.
MIN_ALTITUDE_M, MAX_ALTITUDE_M = -1_000.0, 10_000.0
#: Least distance between a UAV's initial position and any other node (BS, UE, SI, UAV), metres.
MIN_NODE_DISTANCE_M = 0.1
Vec2 = Annotated[tuple[float, float], ms.Vector(2)]
Vec3 = Annotated[tuple[float, ...], ms.Vector(3)]
Points = Annotated[tuple[tuple[float, ...], ...], ms.PointList()]
SI_POWER, I_TH = ms.PerSi(-100.0, 90.0), ms.PerSi(-200.0, 90.0, allow_inf=True)


@dataclass(frozen=True, config=SECTION)
class Origin:
    """``[mission.origin]``: the geodetic origin of the mission ENU frame."""
    lat_deg: Num = Field(ge=-90.0, le=90.0, description="WGS84 latitude, degrees")
    lon_deg: Num = Field(ge=-180.0, le=180.0, description="WGS84 longitude, degrees")
    alt_m: Num = key(0.0, "altitude of the origin, metres above mean sea level", ge=-500.0, le=9000.0)


@dataclass(frozen=True, config=SECTION, kw_only=True)
class MissionTable:
    """``[mission]``."""
    name: Str = key("mission", "label used in logs and result files")
    origin: Origin = Field(description="the geodetic origin of the mission ENU frame")



@dataclass(frozen=True, config=SECTION)
class NodesTable:
    """``[nodes]``: the chain's ends (mission ENU, m)."""
    bs_m: Vec3 = Field(description="BS position `[x, y, z]` (mission ENU, m); the BS is a ground node")
    ue_m: Vec3 = Field(description="UE position `[x, y, z]` (mission ENU, m)")
    ue_kind: Annotated[str, OneOf(Literal["aerial", "ground"])] = key(
        "aerial", "A2A or A2G exponent on the UE's links to UAVs")


@dataclass(frozen=True, config=SECTION)
class SafetyBox:
    """Where the relays may be: altitude bounds and geofence box (mission ENU, m), separation, speed."""
    geofence_min_m: Vec2 = key((-100.0, -150.0), "south-west corner `[x, y]` of the xy geofence box")
    geofence_max_m: Vec2 = key((300.0, 150.0), "north-east corner `[x, y]`, each > the min")
    altitude_min_m: Num = key(5.0, "lowest allowed `z` (mission ENU, m)", ge=MIN_ALTITUDE_M, le=MAX_ALTITUDE_M)
    altitude_max_m: Num = key(120.0, "highest allowed `z`, > `altitude_min_m`", ge=MIN_ALTITUDE_M, le=MAX_ALTITUDE_M)
    min_separation_m: Num = key(2.0, "least distance between two UAVs, or a UAV and the BS or UE", ge=0.0, le=1e3)
    max_speed_m_s: Num = key(10.0, "flight speed (see below)", gt=0.0, le=100.0)

    @model_validator(mode="after")
    def _rules(self) -> SafetyBox:
        if self.altitude_max_m <= self.altitude_min_m:
            raise rule("safety.altitude_max_m", self.altitude_max_m, f"a number > safety.altitude_min_m "
                       f"({self.altitude_min_m:g})")
        for axis, low, high in zip("xy", self.geofence_min_m, self.geofence_max_m, strict=True):
            if high <= low:
                raise rule("safety.geofence_max_m", list(self.geofence_max_m), f"{axis} > geofence_min_m {axis} "
                           f"({low:g})")
        return self


@dataclass(frozen=True, config=SECTION)
class Layout:
    """``[interference.layout]``: a seeded uniform SI layout in an xy box at one altitude (Sec. V)."""
    count: Int = Field(ge=0, le=10_000, description="number of SIs `M`")
    x_range_m: Vec2 = Field(description="x range `[low, high]` of the box, low <= high")
    y_range_m: Vec2 = Field(description="y range `[low, high]` of the box, low <= high")
    seed: Int = key(0, "seed of the layout (`numpy.random.default_rng`)", ge=0, le=SEED)
    altitude_m: Num = key(20.0, "SI altitude `h^SI`", ge=MIN_ALTITUDE_M, le=MAX_ALTITUDE_M)

    @model_validator(mode="after")
    def _rules(self) -> Layout:
        for name, (low, high) in (("x_range_m", self.x_range_m), ("y_range_m", self.y_range_m)):
            if high < low:
                raise rule(f"interference.layout.{name}", [low, high], "[low, high] with low <= high")
        return self


@dataclass(frozen=True, config=SECTION)
class InterferenceTable:
    """``[interference]``: the co-existing network's SIs, as positions or as a seeded layout."""
    si_m: Points | None = key(None, "SI positions (mission ENU, m); `[]`: no SI",
                              shown="required unless `layout` or `sites`")
    layout: Layout | None = key(None, "seeded uniform layout in an xy box at one altitude (Sec. V)")
    si_power_dbm: Annotated[Any, SI_POWER] = key(30.0, "SI transmit power `P^J`")
    i_th_dbm: Annotated[Any, I_TH] = key(-30.0, "interference cap `I_th` at each SI; `inf`: none (see below)")

    @model_validator(mode="before")
    @classmethod
    def _either(cls, data: Any) -> Any:
        if isinstance(data, dict) and "si_m" in data and "layout" in data:
            raise rule("interference.layout", data["layout"], "either interference.si_m or interference.layout, "
                       "not both")
        return data

    @model_validator(mode="after")
    def _rules(self, info: ValidationInfo) -> InterferenceTable:
        if self.si_m is None and self.layout is None:
            raise rule("interference.si_m", "<missing>", "a value (the key is required)")
        m, p_max = self.positions().shape[0], context(info)["radio"].p_max_dbm
        for name, v, check in (("si_power_dbm", self.si_power_dbm, SI_POWER), ("i_th_dbm", self.i_th_dbm, I_TH)):
            if isinstance(v, list) and len(v) != m:
                raise rule(f"interference.{name}", v, f"one number, or a list of {m} (one per SI)")
            for i, x in enumerate(v if isinstance(v, list) else ()):
                check.item(x, f"interference.{name}[{i}]")
        for k, th in enumerate(np.broadcast_to(self.i_th_dbm, (m,))):
            if math.isfinite(th) and th >= p_max:
                raise rule("interference.i_th_dbm" + (f"[{k}]" if isinstance(self.i_th_dbm, list) else ""), float(th),
                           f"a cap below radio.p_max_dbm ({p_max:g}) or inf: a UAV can never put more than its own "
                           "power into an SI, so this cap never binds")
        return self

    def positions(self) -> NDArray[np.float64]:
        """The SI positions, listed or laid out (mission ENU, m), shape (M, 3)."""
        if (lay := self.layout) is not None:
            return si_layout(lay.count, lay.seed, lay.x_range_m, lay.y_range_m, lay.altitude_m)
        return np.array(self.si_m, dtype=float).reshape(-1, 3)


@dataclass(frozen=True, config=SECTION)
class UavsTable:
    """``[uavs]``: the relays in chain order (UAV 1 next to the BS) and their MAVLink system ids."""
    initial_m: Points = Field(description="initial UAV positions (mission ENU, m) in chain order (see below)")
    count: Int | None = key(None, "the number of `initial_m` points (each UAV needs its own MAVLink system id)",
                            shown="number of `initial_m` points", ge=1, le=MAX_UAVS)
    sysids: Annotated[Any, Expect("a list of `count` distinct integers in [1, 255]")] = key(
        None, "MAVLink system id of each UAV, in chain order", shown="`[1, 2, ..., N]`")

    @property
    def ids(self) -> Any:
        return self.sysids if self.sysids is not None else list(range(1, len(self.initial_m) + 1))

    @model_validator(mode="after")
    def _rules(self, info: ValidationInfo) -> UavsTable:
        n, ids, ctx = len(self.initial_m), self.ids, context(info)
        if n == 0 and self.count is None:
            raise rule("uavs.initial_m", [], "at least one [x, y, z] point in metres (one per UAV)")
        if self.count is not None and self.count != n:
            raise rule("uavs.initial_m", f"{n} points", f"{self.count} points (uavs.count)")
        if not isinstance(ids, list) or len(ids) != n or any(type(x) is not int or not 0 < x < 256 for x in ids):
            raise rule("uavs.sysids", ids, f"a list of {n} integers in [1, 255]")
        if dup := sorted({x for x in ids if ids.count(x) > 1}):
            raise rule("uavs.sysids", ids, f"distinct system ids (duplicated: {dup[0]})")
        box, bs, ue, si_m = ctx["safety"], ctx["nodes"].bs_m, ctx["nodes"].ue_m, ctx["interference"].positions()
        uav = np.array(self.initial_m, dtype=float).reshape(-1, 3)
        for k, p in enumerate(uav):
            where, low, high = f"uavs.initial_m[{k}]", box.altitude_min_m, box.altitude_max_m
            if not low <= p[2] <= high:
                raise rule(where, p.tolist(), f"z within safety altitude bounds [{low:g}, {high:g}] m")
            if not all(lo <= x <= hi for lo, x, hi in zip(box.geofence_min_m, p[:2], box.geofence_max_m, strict=True)):
                raise rule(where, p.tolist(), "x, y inside the safety geofence box")
            # a node on top of another has an infinite path gain: the model has no rate there
            others = [("nodes.bs_m", bs), ("nodes.ue_m", ue), *((f"uavs.initial_m[{j}]", uav[j]) for j in range(k)),
                      *((f"SI {j} (interference)", q) for j, q in enumerate(si_m))]
            for label, q in others:
                if float(np.linalg.norm(p - np.asarray(q))) < MIN_NODE_DISTANCE_M:
                    raise rule(where, p.tolist(), f"a point at least {MIN_NODE_DISTANCE_M:g} m from {label} "
                               f"{np.asarray(q).tolist()}")
        return self



def si_layout(count: int, seed: int, x_range_m: Sequence[float] | NDArray[np.float64],
              y_range_m: Sequence[float] | NDArray[np.float64], altitude_m: float) -> NDArray[np.float64]:
    """Seeded uniform SI layout in the xy box at a fixed altitude (mission ENU, m), as in Sec. V."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform([x_range_m[0], y_range_m[0]], [x_range_m[1], y_range_m[1]], size=(count, 2))
    return np.column_stack([xy, np.full(count, float(altitude_m))])


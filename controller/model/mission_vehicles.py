"""The mission's vehicles: ``[vehicles]`` (links, the careful GCS's timeouts and policies, the
embedded mock's ``mock_*`` keys) and ``[signing]``.

How ``skyrelay run`` talks MAVLink to the relays; no key here changes the model or the plan. Part of
the one mission schema (:mod:`controller.model.mission`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator
from pydantic.dataclasses import dataclass

from controller.model.mission_places import MAX_ALTITUDE_M
from controller.model.mission_schema import (
    SECTION,
    Bool,
    Check,
    Expect,
    Int,
    Num,
    OneOf,
    Str,
    context,
    fail,
    key,
    listlike,
    rule,
)

__all__ = ["LINK_SCHEMES", "LinkUrl", "MockConfig", "SigningConfig", "StationList", "VehicleLink", "VehiclesConfig"]

#: Network link schemes of a vehicle URL (pymavlink's spelling; the MAVSDK backend maps them).
LINK_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")
LINKS, KEY_FILE = "a list of {url = ..., sysid = ...} tables", "a path to a key file"
PARAM = "a parameter name of 1 to 16 characters A-Z, 0-9 and _ (as ArduPilot names them)"


class StationList(Check):
    """Known ground stations: system ids (any component) or ``[sysid, compid]`` pairs; a bad one by index."""

    expected = "a list of system ids in [1, 255] or [sysid, compid] pairs (compid in [0, 255])"

    def check(self, v: Any) -> tuple[tuple[int, int | None], ...]:
        if not listlike(v):
            raise fail(self.expected)
        def whole(x: Any, low: int) -> bool:
            return isinstance(x, int) and not isinstance(x, bool) and low <= x <= 255

        out: list[tuple[int, int | None]] = []
        for k, item in enumerate(v):
            sysid, compid = (item[0], item[1]) if listlike(item) and len(item) == 2 else (item, None)
            if (listlike(item) and len(item) != 2) or not whole(sysid, 1) or not (compid is None
                                                                                  or whole(compid, 0)):
                raise fail(self.expected, sub=f"[{k}]", value=item)
            out.append((int(sysid), None if compid is None else int(compid)))
        return tuple(out)


class LinkUrl(Check):
    """A vehicle link URL as the backends open it: ``scheme:host:port`` or a serial device."""

    expected = ("udpin:HOST:PORT, udpout:HOST:PORT, udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT "
                "(PORT 1..65535) or a serial device such as /dev/ttyUSB0:57600")

    def check(self, url: Any) -> str:
        if not isinstance(url, str):
            raise fail("a string")
        if url.startswith("/") or url.upper().startswith("COM"):
            device, sep, baud = url.replace(",", ":").rpartition(":")
            ok = not sep or (baud.isdigit() and 0 < int(baud) <= 10_000_000 and bool(device))
        else:
            p = url.split(":")
            ok = (len(p) == 3 and p[0] in LINK_SCHEMES and bool(p[1]) and not any(c.isspace() for c in p[1])
                  and p[2].isdigit() and 1 <= int(p[2]) <= 65535)
        if not ok:
            raise fail(self.expected)
        return url


@dataclass(frozen=True, config=SECTION)
class VehicleLink:
    """One vehicle's MAVLink connection: a pymavlink-style URL and the system id expected on it."""
    url: Annotated[str, LinkUrl()]
    sysid: Int = Field(ge=1, le=255)


@dataclass(frozen=True, config=SECTION)
class VehiclesConfig:
    """How ``skyrelay run`` talks to the vehicles. With no ``links`` the embedded mock swarm flies."""
    links: Annotated[tuple[VehicleLink, ...], Expect(LINKS)] = key((), "one per UAV (see below)", shown="`[]`")
    power_param: Annotated[Str, Expect(PARAM)] = key("RLY_TX_PWR_DBM", "parameter setting a relay radio's power, dBm",
                                                     pattern=r"^[A-Z0-9_]{1,16}$")
    power_param_component: Int = key(1, "MAVLink component id that owns `power_param`", ge=0, le=255)
    heartbeat_timeout_s: Num = key(5.0, "a vehicle silent this long is lost", ge=0.01, le=3600.0)
    ack_timeout_s: Num = key(1.0, "wait for a command or parameter acknowledgement", ge=0.001, le=60.0)
    retries: Int = key(5, "resends before a command fails (see below)", ge=0, le=100)
    arm_timeout_s: Num = key(60.0, "give up arming after this long", ge=0.01, le=3600.0)
    takeoff_altitude_m: Num = key(10.0, "takeoff height before the mission starts", gt=0.0, le=MAX_ALTITUDE_M)
    control_period_s: Num = key(2.0, "one planner iteration per period", ge=0.01, le=3600.0)
    arrival_tolerance_m: Num = key(0.5, "a vehicle this close to its setpoint has arrived (see below)", gt=0.0, le=1e3)
    power_deadband_db: Num = key(0.5, "power decreases smaller than this are not sent (see below)", ge=0.0, le=100.0)
    power_raise_deadband_db: Num = key(0.05, "the same for increases, where the plan sets the power", ge=0.0, le=100.0)
    end_action: Annotated[str, OneOf(Literal["land", "rtl", "hold"])] = key(
        "land", "what the vehicles do when the mission ends")
    loss_policy: Annotated[str, OneOf(Literal["replan", "abort"])] = key(
        "replan", "on a lost or unhealthy vehicle (see below)")
    other_gcs: Annotated[str, OneOf(Literal["refuse", "continue", "abort"])] = key(
        "refuse", "on another ground station (see below)")
    other_gcs_listen_s: Num = key(3.0, "listening for another station before arming (see below)", ge=0.0, le=3600.0)
    allowed_gcs: Annotated[tuple[tuple[int, int | None], ...], StationList()] = key(
        (), "known stations (a safety pilot's): recorded, never refused (see below)", shown="`[]`")
    connect_timeout_s: Num = key(60.0, "wait for each vehicle's first HEARTBEAT (see below)", ge=0.01, le=3600.0)
    ekf_timeout_s: Num = key(60.0, "wait for a position estimate (see below)", ge=0.01, le=3600.0)
    adopt_wait_s: Num = key(120.0, "wait for a vehicle landing in LAND or RTL (see below)", ge=0.0, le=3600.0)
    take_over: Bool = key(False, "take vehicles flying in LAND, RTL or a pilot mode into GUIDED (see below)")
    rejoin_after_mode_change: Bool = key(False, "a vehicle that left GUIDED may rejoin (see below)")
    rearm_on_reattach: Bool = key(False, "re-arm and launch a lost vehicle that comes back disarmed")
    gcs_failsafe: Annotated[str, OneOf(Literal["warn", "require", "ignore"])] = key(
        "warn", "when a vehicle's `FS_GCS_ENABLE` is 0 (see below)")
    gcs_sysid: Int = key(255, "this controller's MAVLink system id (see below)", ge=1, le=255)
    gcs_compid: Int = key(190, "this controller's MAVLink component id (see below)", ge=0, le=255)

    @model_validator(mode="after")
    def _rules(self, info: ValidationInfo) -> VehiclesConfig:
        if self.links and (uavs := context(info).get("uavs")) is not None:
            if len(self.links) != len(uavs.initial_m):
                raise rule("vehicles.links", f"{len(self.links)} links", f"one link per UAV ({len(uavs.initial_m)})")
            if sorted(ids := [lk.sysid for lk in self.links]) != sorted(uavs.ids):
                raise rule("vehicles.links", ids, f"the system ids of uavs.sysids {list(uavs.ids)}")
        if (uavs := context(info).get("uavs")) is not None and self.gcs_sysid in uavs.ids:
            raise rule("vehicles.gcs_sysid", self.gcs_sysid, f"a system id none of uavs.sysids {list(uavs.ids)} has "
                       "(the ground station and a vehicle would be one MAVLink system)")
        return self


@dataclass(frozen=True, config=SECTION)
class MockConfig:
    """The embedded mock swarm's settings: the ``mock_*`` keys of ``[vehicles]``, read by the flight layer."""
    base_port: Int = key(14560, "first UDP port of the mock swarm, <= 65535 - `uavs.count`", ge=1024, le=65535)
    speedup: Num = key(10.0, "time speed-up of the mock swarm", ge=0.1, le=1000.0)
    ekf_warmup_s: Num = key(2.0, "simulated EKF warm-up before a mock vehicle can arm", ge=0.0, le=3600.0)

    @model_validator(mode="after")
    def _rules(self, info: ValidationInfo) -> MockConfig:
        uavs = context(info).get("uavs")
        if uavs is not None and self.base_port > (top := 65535 - len(uavs.initial_m)):
            raise rule("vehicles.mock_base_port", self.base_port, f"an integer in [1024, {top}]")
        return self


@dataclass(frozen=True, config=SECTION)
class SigningConfig:
    """MAVLink 2 signing: one key for every link, or one per vehicle derived from a master secret."""
    key_file: Annotated[Path | None, Expect(KEY_FILE)] = key(None, "key or passphrase file (see below)",
                                                             shown="none (no signing)")
    link_id: Int = key(0, "signing link id", ge=0, le=255)
    keys: Annotated[str, OneOf(Literal["shared", "per_vehicle"])] = key(
        "shared", "one key for every link, or one per vehicle (see below)")

    @field_validator("key_file", mode="before")
    @classmethod
    def _path(cls, v: Any, info: ValidationInfo) -> Any:
        if v is not None and not isinstance(v, Path) and (not isinstance(v, str) or not v):
            raise rule("signing.key_file", v, KEY_FILE)
        base = context(info).get("base_dir")
        return base / v if isinstance(v, str) and base is not None and not Path(v).is_absolute() else v

    @model_validator(mode="after")
    def _rules(self, info: ValidationInfo) -> SigningConfig:
        links = context(info)["vehicles"].links if "vehicles" in context(info) else ()
        if self.keys == "per_vehicle" and links and len({lk.url for lk in links}) != len(links):
            raise rule("signing.keys", self.keys, 'one link URL per vehicle in vehicles.links (a link signs with one '
                       'key), or "shared"')
        return self

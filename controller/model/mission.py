"""The mission file: a TOML description of one relay mission, validated into a :class:`Mission`.

Every key is defined once: one field of a section (a frozen pydantic dataclass) with its type,
default, ``Field`` bounds or ``Literal`` choices and description, the sections by topic in
:mod:`~controller.model.mission_places` (where things are), :mod:`~controller.model.mission_radio`
(the model and the method) and :mod:`~controller.model.mission_vehicles` (how the vehicles are flown);
this module reads the file, validates its tables in order and builds the :class:`Mission`. To add
a key, add the field (with :func:`~controller.model.mission_schema.key`) and run ``python -m
controller.model.mission_doc --write``, which regenerates the tables of ``docs/MISSION_FORMAT.md``
(a test fails while they differ). Rules between keys are model validators; earlier tables reach
them as the validation context. The first bad value stops the load with one line naming file,
dotted key, value and expectation; unknown keys are errors, so a typo never silently falls back to
a default.

Units follow the key names (``_m`` metres, ``_dbm`` dBm, ``_s`` seconds); the :class:`Mission`
converts dBm to W once (``p_max_w`` and friends). Positions (``nodes.bs_m``, ``uavs.initial_m``, ...)
are in the mission frame: ENU metres about the geodetic point ``[mission.origin]``.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import TypeAdapter, ValidationError

from controller.core.errors import InputError
from controller.core.files import MAX_MISSION_BYTES
from controller.core.frames import GeoOrigin
from controller.core.toml_file import read_toml
from controller.core.units import dbm_to_w
from controller.model import mission_schema as ms
from controller.model.geodetic_input import resolve_geodetic  # lat/lon positions and sites files -> ENU
from controller.model.mission_places import (
    InterferenceTable,
    MissionTable,
    NodesTable,
    SafetyBox,
    UavsTable,
    si_layout,
)
from controller.model.mission_radio import (
    LOOKAHEAD_ENDS,
    PLANE_MODES,
    STEP_RULES,
    GraphConfig,
    PlannerConfig,
    RadioConfig,
    SafetyTermConfig,
)
from controller.model.mission_vehicles import MockConfig, SigningConfig, VehicleLink, VehiclesConfig

__all__ = ["LOOKAHEAD_ENDS", "PLANE_MODES", "SECTIONS", "STEP_RULES", "GraphConfig", "InterferenceConfig", "Mission",
           "MockConfig", "PlannerConfig", "RadioConfig", "SafetyBox", "SafetyTermConfig", "SigningConfig",
           "VehicleLink", "VehiclesConfig", "load_mission", "parse_mission", "si_layout"]


@dataclasses.dataclass(frozen=True)
class InterferenceConfig:
    """The co-existing network: SI positions (mission ENU, m), powers and caps (``inf``: no cap)."""

    si_m: NDArray[np.float64]
    si_power_dbm: NDArray[np.float64]
    i_th_dbm: NDArray[np.float64]

    @property
    def count(self) -> int:
        return int(self.si_m.shape[0])

    @property
    def si_power_w(self) -> NDArray[np.float64]:
        return np.asarray(dbm_to_w(self.si_power_dbm), dtype=float).reshape(-1)

    @property
    def i_th_w(self) -> NDArray[np.float64]:
        """Interference caps in W; ``inf`` where an SI has no cap."""
        return np.asarray(dbm_to_w(self.i_th_dbm), dtype=float).reshape(-1)


@dataclasses.dataclass(frozen=True)
class Mission:
    """A validated mission. Positions are mission-frame ENU metres about ``origin``."""

    name: str
    origin: GeoOrigin
    radio: RadioConfig
    safety_term: SafetyTermConfig
    bs_m: NDArray[np.float64]
    ue_m: NDArray[np.float64]
    ue_aerial: bool
    interference: InterferenceConfig
    uav_initial_m: NDArray[np.float64]
    uav_sysids: tuple[int, ...]
    graph: GraphConfig = dataclasses.field(default_factory=GraphConfig)
    planner: PlannerConfig = dataclasses.field(default_factory=PlannerConfig)
    safety: SafetyBox = dataclasses.field(default_factory=SafetyBox)
    vehicles: VehiclesConfig = dataclasses.field(default_factory=VehiclesConfig)
    signing: SigningConfig = dataclasses.field(default_factory=SigningConfig)
    source: str = "<mission>"
    mock: MockConfig = dataclasses.field(default_factory=MockConfig)

    @property
    def n_uav(self) -> int:
        return int(self.uav_initial_m.shape[0])

    def replace(self, **changes: Any) -> Mission:
        """A copy with some fields changed (``dataclasses.replace``), for sweeps and tests."""
        return dataclasses.replace(self, **changes)


#: The file's tables in validation order: (table, section, required, key prefix of the section's keys).
SECTIONS: tuple[tuple[str, Any, bool, str], ...] = (
    ("mission", MissionTable, True, ""), ("radio", RadioConfig, False, ""),
    ("safety_term", SafetyTermConfig, False, ""), ("nodes", NodesTable, True, ""), ("safety", SafetyBox, False, ""),
    ("interference", InterferenceTable, True, ""), ("uavs", UavsTable, True, ""), ("graph", GraphConfig, False, ""),
    ("planner", PlannerConfig, False, ""), ("vehicles", VehiclesConfig, False, ""),
    ("vehicles", MockConfig, False, "mock_"), ("signing", SigningConfig, False, ""))


@functools.cache
def _adapter(cls: type) -> TypeAdapter[Any]:
    return TypeAdapter(cls)


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission TOML file; raise :class:`InputError` on the first bad value.

    The file must be a regular UTF-8 file of at most :data:`~controller.core.files.MAX_MISSION_BYTES`,
    nested at most :data:`~controller.core.toml_file.MAX_TOML_NESTING` deep.
    """
    data = resolve_geodetic(read_toml(path, "mission file", MAX_MISSION_BYTES), str(path), base_dir=Path(path).parent)
    return parse_mission(data, source=str(path), base_dir=Path(path).parent)


def parse_mission(data: dict[str, Any], source: str = "<mission>", base_dir: Path | None = None) -> Mission:
    """Validate an already-parsed TOML document (a dict) into a :class:`Mission`, table by table."""
    if not isinstance(data, dict):
        raise InputError(f"{source}: ", data, "a table")
    got: dict[str, Any] = {"base_dir": base_dir}
    for table, cls, required, prefix in SECTIONS:
        if required and table not in data:
            raise InputError(f"{source}: {table}", "<missing>", "a value (the key is required)")
        raw = data.get(table, {})
        if isinstance(raw, dict):  # [vehicles] holds the mock's keys too: each section reads its own
            others = tuple(p for t, _, _, p in SECTIONS if t == table and p)
            raw = {k[len(prefix):]: v for k, v in raw.items() if (k.startswith(prefix) if prefix else
                                                                  not k.startswith(others))}
        try:
            got[prefix.rstrip("_") or table] = _adapter(cls).validate_python(raw, context=got)
        except ValidationError as exc:
            raise ms.input_error(exc, cls, source, table, prefix) from None
    if extra := sorted(set(data) - {s[0] for s in SECTIONS}):
        raise InputError(f"{source}: {extra[0]}", data[extra[0]], "no such key here (check the spelling)")
    nodes, inter, uavs, o = got["nodes"], got["interference"], got["uavs"], got["mission"].origin
    si_m = inter.positions()

    def per_si(v: Any) -> NDArray[np.float64]:
        return np.broadcast_to(np.asarray(v, dtype=float), si_m.shape[:1]).copy()
    return Mission(
        name=got["mission"].name, origin=GeoOrigin(o.lat_deg, o.lon_deg, o.alt_m), radio=got["radio"],
        safety_term=got["safety_term"], bs_m=np.asarray(nodes.bs_m, dtype=float),
        ue_m=np.asarray(nodes.ue_m, dtype=float), ue_aerial=nodes.ue_kind == "aerial",
        interference=InterferenceConfig(si_m, per_si(inter.si_power_dbm), per_si(inter.i_th_dbm)),
        uav_initial_m=np.array(uavs.initial_m, dtype=float).reshape(-1, 3), uav_sysids=tuple(uavs.ids),
        graph=got["graph"], planner=got["planner"], safety=got["safety"], vehicles=got["vehicles"],
        signing=got["signing"], source=source, mock=got["mock"])

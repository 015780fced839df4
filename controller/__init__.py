"""skyrelay ground control: interference-aware UAV relay swarms.

The package is split by topic (see ``docs/ARCHITECTURE.md``):

- :mod:`controller.units`    dBm/W and dB/linear conversions (the only place they live).
- :mod:`controller.errors`   the one-line user-input error type and its exit code.
- :mod:`controller.mission`  the TOML mission file: schema, validation, the :class:`Mission` object.
- :mod:`controller.frames`   mission ENU <-> WGS84 <-> MAVLink local NED / global frames.

Positions inside the package are always in the mission frame: ENU metres whose origin is the
geodetic point given in the mission (``[mission.origin]``).
"""

__version__ = "0.1.0"

"""The bottom layer: units, frames and the one user-input error type. Imports nothing of skyrelay.

- :mod:`controller.core.units`   dBm/W and dB/linear conversions (the only place they live).
- :mod:`controller.core.frames`  mission ENU <-> WGS84 <-> MAVLink global and NED frames.
- :mod:`controller.core.errors`  :class:`InputError` (field, value, expected) and the exit codes.
"""

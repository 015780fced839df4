"""MAVLink link backends for ``skyrelay run``: one small interface, two implementations.

See :mod:`controller.links.base` for the interface; ``pymavlink`` is the default backend,
``mavsdk`` the alternative (MAVSDK 4.x native binding).
"""

from controller.links.base import (
                                   BACKENDS,
                                   Identity,
                                   LinkBackend,
                                   LinkError,
                                   LinkEvent,
                                   MissionAbort,
                                   Telemetry,
                                   make_backend,
)

__all__ = ["BACKENDS", "Identity", "LinkBackend", "LinkError", "LinkEvent", "MissionAbort", "Telemetry",
           "make_backend"]

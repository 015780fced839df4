"""sitl_mock: N mock ArduCopter vehicles speaking MAVLink 2 over UDP, on one event loop.

Public API: :class:`MockSwarm` (``start()`` / ``stop()`` in-process, or ``run()`` in the calling
thread) and :func:`find_free_port_range`. The ``skyrelay mock`` command is :mod:`sitl_mock.cli`.
The names are imported lazily so that ``skyrelay --help`` does not load pymavlink and numpy.
"""

from __future__ import annotations

from typing import Any

__all__ = ["DEFAULT_HOME", "MockSwarm", "find_free_port_range"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from sitl_mock import swarm

        return getattr(swarm, name)
    raise AttributeError(f"module 'sitl_mock' has no attribute {name!r}")

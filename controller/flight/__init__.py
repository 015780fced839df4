"""The flight layer: the closed control loop over MAVLink links.

Uses every layer below it (core, model, optim, record, links). Only
:mod:`controller.flight.embedded` imports :mod:`sitl_mock`, to start the in-process mock swarm.

- :mod:`controller.flight.mission_loop`  :class:`MissionLoop`: pre-flight, the iterations, the end.
- :mod:`controller.flight.observers`     the per-iteration record and the console and flight-log observers.
- :mod:`controller.flight.embedded`      the embedded mock swarm when a mission has no links.
"""

"""The flight layer: the closed control loop over MAVLink links.

Uses every layer below it (core, model, optim, record, links). Only
:mod:`controller.flight.embedded` imports :mod:`sitl_mock`, to start the in-process mock swarm.

- :mod:`controller.flight.mission_loop`  :class:`MissionLoop`: the iterations, from pre-flight to the end.
- :mod:`controller.flight.preflight`     connect, first contact, telemetry, arming, take-off, initial powers.
- :mod:`controller.flight.fleet`         which vehicles are in the chain: losses, re-attachment, rejoining.
- :mod:`controller.flight.guard`         per-vehicle operations guarded by the vehicle's heartbeat; waits.
- :mod:`controller.flight.ending`        the end action, the safe stop and the result JSON.
- :mod:`controller.flight.observers`     the per-iteration record and the console and flight-log observers.
- :mod:`controller.flight.embedded`      the embedded mock swarm when a mission has no links.
"""

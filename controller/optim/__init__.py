"""The optimization layer: Algorithm 1's two steps on the model.

Uses :mod:`controller.core` and :mod:`controller.model`.

- :mod:`controller.optim.power`      max-min power under the interference caps, then least total power.
- :mod:`controller.optim.chain_ipm`  the least-power stage on the chain by an interior-point method.
- :mod:`controller.optim.safety`     the safety box: altitude, geofence, separation; setpoint clipping.
- :mod:`controller.optim.planner`    one iteration of Algorithm 1 (:meth:`Planner.step`) and a run to convergence.
"""

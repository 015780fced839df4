"""When the flown iterations stop: the convergence rule of Algorithm 1 on flown iterations.

One job: :class:`Convergence` applies :meth:`controller.optim.planner.Planner.run`'s rule to what
was flown: the max flow changes by at most ``planner.epsilon_bps`` on two consecutive iterations,
or the planner's step was rejected outright (``step_m == 0``); a re-planned chain starts afresh.
An iteration in which a vehicle held (its power decrease unconfirmed) did not fly the plan: it
neither counts towards convergence nor ends the mission. A planner still flying its vehicles to a
chosen placement (``FlowPlanner.en_route``) has not stalled when its plan repeats. A flight that
learns its channel then listens: it flies ``listen_iterations`` more iterations at the converged
placement (``radio.listen_s``), because every report heard there narrows the chance-constraint
margin its caps keep and the powers rise with it. The listen has no early end: the estimate
tightens in steps, and a flow flat for eight control periods rose again after them (docs/RESULTS.md).
"""

from __future__ import annotations

import math

__all__ = ["Convergence"]


class Convergence:
    """The convergence test over one flight's iterations, fed one iteration at a time."""

    def __init__(self, epsilon_bps: float, listen_iterations: int = 0) -> None:
        self.epsilon_bps = float(epsilon_bps)
        self.listen_iterations = max(int(listen_iterations), 0)
        #: iterations of the listen still to fly (None: not listening)
        self.listening: int | None = None
        self.previous_flow_bps = -math.inf
        self.previous_chain: tuple[int, ...] = ()
        #: consecutive iterations whose flow changed by at most epsilon on the same chain
        self.stalled = 0
        #: the convergence rule has held once (a listen may follow)
        self.converged = False


    def update(self, chain: tuple[int, ...], max_flow_bps: float, step_m: float, *, held: bool,
               en_route: bool, learning: bool = False) -> bool:
        """Take one flown iteration (its chain of system ids, the plan's max flow in bit/s, the
        planner's step in m; ``learning``: the caps use a learned channel); whether the flight ends
        with it (converged, and done listening if it learns)."""
        if self.listening is not None:
            self.listening -= 1
            return self.listening <= 0
        if self._rule_holds(chain, max_flow_bps, step_m, held=held, en_route=en_route):
            self.converged = True
            if learning and self.listen_iterations:
                self.listening = self.listen_iterations
                return False
            return True
        return False

    def _rule_holds(self, chain: tuple[int, ...], max_flow_bps: float, step_m: float, *, held: bool,
                   en_route: bool) -> bool:
        same_chain = chain == self.previous_chain
        if not held and not en_route and same_chain and abs(max_flow_bps - self.previous_flow_bps) <= self.epsilon_bps:
            self.stalled += 1
        else:
            self.stalled = 0
        if not held and (self.stalled >= 2 or (float(step_m) == 0.0 and same_chain)):
            return True
        self.previous_flow_bps, self.previous_chain = max_flow_bps, chain
        return False

"""When a flight stops iterating: the flown convergence rule a user relies on to end a mission.

- two consecutive iterations on the same chain whose flow changes by at most ``epsilon_bps`` end it;
- a step the planner rejected outright (``step_m == 0``) on the same chain ends it at once;
- an iteration in which a vehicle held neither counts nor ends it, and a re-planned chain starts afresh;
- a planner still flying to a chosen placement (``en_route``) does not stall on a repeated plan;
- a flight that learns its channel listens after converging: it flies its listen iterations on,
  whatever the flow does meanwhile, and then ends.
"""

from __future__ import annotations

from controller.flight.convergence import Convergence

CHAIN = (1, 2, 3)


def _feed(rule: Convergence, flows: list[float], *, chain: tuple[int, ...] = CHAIN, step_m: float = 5.0,
          held: bool = False, en_route: bool = False, learning: bool = False) -> list[bool]:
    return [rule.update(chain, f, step_m, held=held, en_route=en_route, learning=learning) for f in flows]


def test_two_small_changes_in_a_row_converge_and_one_does_not():
    rule = Convergence(epsilon_bps=1.0)
    assert _feed(rule, [100.0, 100.5, 150.0, 150.9]) == [False, False, False, False]
    assert _feed(rule, [151.5]) == [True]


def test_a_rejected_step_on_the_same_chain_converges_at_once():
    rule = Convergence(epsilon_bps=1.0)
    assert _feed(rule, [100.0]) == [False]
    assert _feed(rule, [200.0], step_m=0.0) == [True]
    # the first iteration has no previous chain: a zero step there does not end the flight
    assert _feed(Convergence(epsilon_bps=1.0), [100.0], step_m=0.0) == [False]


def test_a_held_iteration_neither_counts_nor_ends_the_flight():
    rule = Convergence(epsilon_bps=1.0)
    assert _feed(rule, [100.0, 100.2]) == [False, False]
    assert _feed(rule, [100.3], held=True) == [False]
    assert _feed(rule, [100.4], held=True, step_m=0.0) == [False]
    assert rule.stalled == 0
    assert _feed(rule, [100.5, 100.6]) == [False, True]


def test_a_replanned_chain_starts_afresh():
    rule = Convergence(epsilon_bps=1.0)
    assert _feed(rule, [100.0, 100.1]) == [False, False]
    assert _feed(rule, [100.2], chain=(1, 3)) == [False]
    assert _feed(rule, [100.2], chain=(1, 3), step_m=0.0) == [True]


def test_a_planner_en_route_does_not_stall_on_a_repeated_plan():
    rule = Convergence(epsilon_bps=1.0)
    assert _feed(rule, [100.0, 100.0, 100.0, 100.0], en_route=True) == [False] * 4
    assert _feed(rule, [100.0], step_m=0.0) == [True]


def test_a_learning_flight_listens_for_its_listen_iterations_then_ends():
    rule = Convergence(epsilon_bps=1.0, listen_iterations=12)
    # converged at the third iteration; then flat (a step of the estimate comes later), then rising
    assert _feed(rule, [100.0, 100.2, 100.4], learning=True) == [False] * 3
    assert rule.listening == 12 and rule.converged  # an iteration cap from here on ends a converged flight
    listen = [100.4] * 6 + [100.4 + 5.0 * k for k in range(1, 6)]
    assert _feed(rule, listen, learning=True) == [False] * 11
    assert _feed(rule, [130.0], learning=True) == [True]  # the twelfth: listen_iterations flown
    # a held iteration or a new chain during the listen does not restart it
    rule = Convergence(epsilon_bps=1.0, listen_iterations=2)
    assert _feed(rule, [100.0, 100.2, 100.4], learning=True) == [False] * 3
    assert _feed(rule, [50.0], chain=(1, 3), held=True, learning=True) == [False]
    assert _feed(rule, [50.0], chain=(1, 3), learning=True) == [True]


def test_no_listen_without_a_learned_channel_or_with_listen_zero():
    rule = Convergence(epsilon_bps=1.0, listen_iterations=30)
    assert _feed(rule, [100.0, 100.2]) == [False, False] and not rule.converged
    assert _feed(rule, [100.4]) == [True] and rule.converged
    assert _feed(Convergence(epsilon_bps=1.0), [100.0, 100.2, 100.4], learning=True) == [False, False, True]

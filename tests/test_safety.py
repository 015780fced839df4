"""The separation projection's compiled pre-check changes nothing it decides (controller.optim.safety)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.model.mission import SafetyBox
from controller.optim import safety


@pytest.mark.parametrize("seed", range(6))
def test_the_clear_scan_gives_what_the_pair_search_gives(monkeypatch: pytest.MonkeyPatch, seed: int) -> None:
    """Positions with pairs just inside, at and just outside the separation (mission ENU m): the
    projection with the compiled all-pairs pre-check returns exactly the positions and push events
    of the pair search alone, and the pre-check really answers both ways over these cases."""
    rng = np.random.default_rng(seed)
    box = SafetyBox(min_separation_m=2.0)
    fixed = np.array([[0.0, 0.0, 15.0], [200.0, 0.0, 25.0]])
    cases = []
    for rel in (-1e-6, -1e-12, 0.0, 1e-12, 1e-6, 0.5):
        p = np.column_stack([np.linspace(20.0, 180.0, 8), rng.uniform(-5, 5, 8), rng.uniform(20, 40, 8)])
        u = rng.standard_normal(3)
        p[3] = p[2] + 2.0 * (1.0 + rel) * u / np.linalg.norm(u)  # one pair at the threshold
        cases.append(p)
    cases.append(np.vstack([fixed[0] + [1.0, 0.0, 0.5], cases[0][1:]]))  # too close to the BS
    answers = set()
    for p in cases:
        fast, fast_events = safety.separate(p, box, fixed)
        answers.add(bool(safety._clear_of(safety.clip_to_box(p, box), fixed, 4.0 * (1.0 + safety._CLEAR_MARGIN))))
        with monkeypatch.context() as mp:
            mp.setattr(safety, "CLEAR_SCAN_MAX_NODES", 0)
            slow, slow_events = safety.separate(p, box, fixed)
        np.testing.assert_array_equal(fast, slow)
        assert fast_events == slow_events
    assert answers == {True, False}

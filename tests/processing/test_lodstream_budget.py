"""Point budgets fitted from measured frames (processing/lodstream/budget.py)."""

from __future__ import annotations

import numpy as np
import pytest

from processing.errors import InvalidParameterError
from processing.lodstream.budget import RenderCost


def frames(fixed: float, per_point: float, counts, noise: float = 0.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [(n, fixed + per_point * n + rng.normal(0.0, noise)) for n in counts]


def test_the_fit_recovers_a_fixed_and_a_per_point_cost():
    cost = RenderCost()
    for n, s in frames(0.045, 0.4e-6, [0, 300_000, 70_000, 50_000, 120_000]):
        cost.observe(n, s)
    fixed, per_point = cost.model()
    assert fixed == pytest.approx(0.045, abs=1e-3)
    assert per_point == pytest.approx(0.4e-6, rel=0.02)
    # 70 ms of which 45 are fixed: 25 ms of points at 0.4 us.
    assert cost.budget(0.07, high=6_000_000) == pytest.approx(62_500, rel=0.05)


def test_a_fast_renderer_gets_the_upper_limit_and_a_slow_one_the_floor():
    fast = RenderCost()
    for n, s in frames(0.004, 1e-9, [1_000_000, 2_000_000]):
        fast.observe(n, s)
    assert fast.budget(0.07, high=2_000_000) == 2_000_000
    slow = RenderCost()
    for n, s in frames(0.2, 1e-6, [100_000, 300_000]):
        slow.observe(n, s)
    assert slow.budget(0.07, high=2_000_000, low=50_000) == 50_000


def test_one_count_only_takes_the_whole_frame_as_proportional():
    cost = RenderCost()
    cost.observe(100_000, 0.1)
    assert cost.model() == (0.0, pytest.approx(1e-6))
    assert cost.budget(0.05, high=10**7) == 50_000


def test_no_frame_with_points_gives_the_previous_budget_and_steps_are_at_most_two_fold():
    cost = RenderCost()
    cost.observe(0, 0.04)
    assert cost.model() is None
    assert cost.budget(0.07, high=2_000_000) == 2_000_000
    assert cost.budget(0.07, high=2_000_000, previous=300_000) == 300_000
    cost.observe(1_000_000, 1.0)
    assert cost.budget(0.07, high=2_000_000, previous=300_000) == 150_000


def test_unusable_frames_are_ignored_and_bad_settings_refused():
    cost = RenderCost(samples=3)
    for bad in (float("nan"), 0.0, -1.0):
        cost.observe(1000, bad)
    assert len(cost) == 0
    for n in (1, 2, 3, 4):
        cost.observe(1000 * n, 0.001 * n)
    assert len(cost) == 3  # the oldest frame went
    with pytest.raises(InvalidParameterError):
        RenderCost(samples=1)

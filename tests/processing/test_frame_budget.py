"""Adaptive point budgets from measured frame times (processing.lod.frame_budget)."""

from __future__ import annotations

from processing.lod import MIN_FRAME_BUDGET, STILL_BUDGET, frame_budget


def test_the_budget_scales_the_measured_frame_to_the_target_time():
    # 1M points a second: 70 ms is 70k points, 30 ms is raised to the floor.
    assert frame_budget(300_000, 0.3, 0.07) == 70_000
    assert frame_budget(300_000, 0.3, 0.03) == MIN_FRAME_BUDGET
    assert frame_budget(1_000_000, 0.1, 0.07) == 700_000
    assert frame_budget(1_000_000, 0.001, 1.0) == STILL_BUDGET  # never above the ceiling


def test_the_fixed_part_of_a_frame_is_not_scaled():
    # An empty frame takes 20 ms: 300k points took 300 - 20 ms, 70 ms leaves 50 ms for points.
    assert frame_budget(300_000, 0.3, 0.07, fixed_s=0.02) == int(300_000 * 0.05 / 0.28)
    # A target below the fixed part: the floor.
    assert frame_budget(300_000, 0.3, 0.03, fixed_s=0.04) == MIN_FRAME_BUDGET


def test_one_slow_or_fast_frame_moves_the_budget_at_most_twofold():
    assert frame_budget(1_000_000, 1.0, 0.07, previous=800_000) == 400_000
    assert frame_budget(1_000_000, 0.01, 0.07, previous=800_000) == 1_600_000


def test_without_a_measurement_the_budget_stays():
    assert frame_budget(0, 0.0, 0.07, previous=250_000) == 250_000
    assert frame_budget(500_000, 0.0, 0.07) == STILL_BUDGET

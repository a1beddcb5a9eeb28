"""A gas source that stands still (config/source_obstacles.yaml with target_speed 0): its
plume at a node accumulates by less than the noise of one step, and the track start, which
asked for a one-step rise of 3 sd, took it up only when noise happened to give one."""

from __future__ import annotations

from pathlib import Path

from mstrack_world.reference_sim import simulate
from mstrack_world.scenario import load_scenario

CONFIG = Path(__file__).resolve().parents[2] / "config" / "source_obstacles.yaml"


def test_a_standing_source_is_tracked():
    """Seed 2. Before: a track on 12 of the 100 steps (9 of the 90 after the burn-in),
    source_error_m 14.0 m. Now: a track on 92 steps (89 of 90) and 6.4 m, the estimate
    drifting off and back on a still source (the filter's speed prior, left alone). The
    bounds lie between the two: held on most steps (80 %), within 10 m."""
    scenario = load_scenario(CONFIG, {"target_speed": 0.0, "seed": 2})
    summary, _ = simulate(scenario)
    assert summary["source_tracked_after_burn_in"] >= 0.8, summary
    assert summary["source_error_m"] <= 10.0, summary

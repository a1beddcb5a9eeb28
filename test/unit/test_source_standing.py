"""A gas source that stands still (config/source_obstacles.yaml with target_speed 0): its
plume at a node accumulates by less than the noise of one step, and the track start, which
asked for a one-step rise of 3 sd, took it up only when noise happened to give one."""

from __future__ import annotations

from pathlib import Path

from mstrack_world.reference_sim import simulate
from mstrack_world.scenario import load_scenario

CONFIG = Path(__file__).resolve().parents[2] / "config" / "source_obstacles.yaml"


def test_a_standing_source_is_tracked():
    """Seed 2. Before the slow-rise start: a track on 12 of the 100 steps (9 of the 90
    after the burn-in), source_error_m 14.0 m. With it: a track on 92 steps (89 of 90) and
    6.4 m, the estimate drifting off and back on a still source, whose constant-velocity
    hypotheses all gained speed (1-3 m/s) from the process noise. With the still model of
    the source filter (`still_switch` 0.05, which the scenario leaves at 0: README): held
    on 90 of 90 steps, 0.39 m. The bounds lie between: held on 90 %, within 2 m."""
    scenario = load_scenario(CONFIG, {"target_speed": 0.0, "still_switch": 0.05, "seed": 2})
    summary, _ = simulate(scenario)
    assert summary["source_tracked_after_burn_in"] >= 0.9, summary
    assert summary["source_error_m"] <= 2.0, summary

"""The summary of a gas-source run: the PCRLB of `core/evaluation.py` is a bound for
amplitude sensors (eq. 9) and a point target; a source's nodes read the gas density, so
the summary must not report that bound (nor a ratio to it) for them."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

from mstrack_world.reference_sim import simulate
from mstrack_world.run_record import RunRecorder
from mstrack_world.scenario import load_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_tracker import lone_narrow_track  # noqa: E402

CONFIG = Path(__file__).resolve().parents[2] / "config" / "source_obstacles.yaml"


def test_a_source_run_reports_no_amplitude_sensor_bound():
    scenario = load_scenario(CONFIG, {"steps": 6, "source_particles": 200})
    summary, arrays = simulate(scenario)
    for key in ("pcrlb_rmse_m", "rmse_over_pcrlb", "pcrlb_cv_rmse_m"):
        assert summary[key] is None, key
    assert np.isnan(arrays["pcrlb"]).all() and np.isnan(arrays["pcrlb_cv"]).all()


def test_a_source_run_within_its_burn_in_has_no_tracked_fraction():
    """No step after the burn-in: source_tracked_after_burn_in is null like source_error_m
    (it said 0.0, as if the source had been lost on every such step)."""
    scenario = load_scenario(CONFIG, {"steps": 3, "source_particles": 200})
    summary, _ = simulate(scenario)
    assert summary["source_burn_in_steps"] == 10
    assert summary["source_error_m"] is None
    assert summary["source_tracked_after_burn_in"] is None


def test_every_key_of_a_sim_summary_is_in_the_readme_s_metrics_table():
    """README "Metrics" is where summary.json's keys are defined; `source_burn_in_steps`,
    in every source run's summary, was in none of its rows."""
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    table = readme.partition("\n## Metrics\n")[2].partition("\n`DIR/run.npz`")[0]
    documented = {
        key for row in table.splitlines() if row.startswith("| `")
        for key in re.findall(r"`([a-z_]+)`", row.split(" | ")[0])
    }  # fmt: skip
    points = load_scenario(CONFIG.with_name("point_obstacles.yaml"), {"steps": 3})
    sources = load_scenario(CONFIG, {"steps": 3, "source_particles": 200})
    keys = {key for scenario in (points, sources) for key in simulate(scenario)[0]}
    assert keys - documented == set()


def test_the_recorder_takes_the_network_estimate_by_the_scenario_s_rule():
    """`network_estimate: consensus` reaches the record: of three tracks near (50, 50) and a
    narrower one alone at (90, 50), the recorded estimate and its covariance are those of
    the narrowest of the three, where the default records the lone one."""
    state = lone_narrow_track()
    mean, cov = state.mean, state.cov
    recorded = {}
    for rule in ("narrowest", "consensus"):
        scenario = load_scenario(CONFIG, {"network_estimate": rule})
        recorder = RunRecorder.for_scenario(scenario, 4)
        recorder.add(0.0, np.zeros(4), mean[:, :2], np.zeros((4, 2)), state, np.ones(4, bool))
        recorded[rule] = recorder.arrays()
    assert recorded["narrowest"]["best_node"][0] == 3
    assert recorded["consensus"]["best_node"][0] == 1
    np.testing.assert_array_equal(recorded["consensus"]["estimate_state"][0], mean[1])
    np.testing.assert_array_equal(recorded["consensus"]["estimate_cov"][0], cov[1])


def test_a_run_s_summary_names_its_network_estimate_rule():
    """summary.json says which rule chose the estimate it scores."""
    for rule in ("narrowest", "consensus"):
        overrides = {"steps": 3, "source_particles": 200, "network_estimate": rule}
        assert simulate(load_scenario(CONFIG, overrides))[0]["network_estimate"] == rule

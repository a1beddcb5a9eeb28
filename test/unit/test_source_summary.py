"""The summary of a gas-source run: the PCRLB of `core/evaluation.py` is a bound for
amplitude sensors (eq. 9) and a point target; a source's nodes read the gas density, so
the summary must not report that bound (nor a ratio to it) for them."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from mstrack_world.reference_sim import simulate
from mstrack_world.scenario import load_scenario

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

"""The one-line summary `mstrack sim` and `mstrack run` print after a run: the figures of its
target kind."""

from __future__ import annotations

import json
import math

from mstrack_world.cli import _print_summary


def _printed(tmp_path, capsys, summary: dict) -> str:
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    _print_summary(tmp_path)
    return capsys.readouterr().out.splitlines()[0]


def test_a_sim_summary_shows_its_measures_rounded_and_nothing_of_a_ros_run(tmp_path, capsys):
    line = _printed(
        tmp_path, capsys, {"rmse_m": 0.98213735, "rmse_over_pcrlb": 1.7912, "steps_per_s": 226.5}
    )
    assert line == "rmse_m=0.9821  rmse_over_pcrlb=1.791  steps_per_s=226.5"


def test_a_run_summary_shows_failures_always_and_absences_when_there_are_any(tmp_path, capsys):
    run = {"rmse_m": 1.0, "failed_nodes": [], "absent_at_start": [], "joined_late": []}
    assert _printed(tmp_path, capsys, run) == "rmse_m=1  failed_nodes=[]"
    run.update(failed_nodes=[4], absent_at_start=[3], joined_late=[3])
    line = _printed(tmp_path, capsys, run)
    assert line == "rmse_m=1  failed_nodes=[4]  absent_at_start=[3]  joined_late=[3]"
    run.update(rejoined_nodes=[4])
    line = _printed(tmp_path, capsys, run)
    assert line.endswith("joined_late=[3]  rejoined_nodes=[4]"), line


def test_a_real_time_run_that_overran_its_period_says_so_and_the_period_it_needed(tmp_path, capsys):
    run = {"failed_nodes": [], "step_period_s": 0.2, "behind_real_time_s": 0.0}
    (tmp_path / "summary.json").write_text(json.dumps({**run, "overrun_steps": 0}))
    _print_summary(tmp_path)
    assert capsys.readouterr().err == ""  # kept its period: nothing to say
    run.update(overrun_steps=60, behind_real_time_s=6.17)
    run.update(least_period_9_in_10_s=0.1383, least_period_all_s=0.1644, step_period_s=0.01)
    (tmp_path / "summary.json").write_text(json.dumps(run))
    _print_summary(tmp_path)
    assert capsys.readouterr().err == (
        "mstrack run: real time not kept: 60 steps overran step_period_s 0.01 s and the run "
        "fell 6.17 s behind (those steps waited for the nodes as in lockstep: no node counted "
        "failed for it); its steps needed up to 0.1644 s (9 in 10 of them 0.1383 s): allowed: "
        "--set step_period_s=0.1644 or more on this machine as loaded now, or 0 (lockstep)\n"
    )


def test_a_source_run_shows_the_source_figures_and_not_the_point_targets(tmp_path, capsys):
    """A source run (summary with source_error_m): source_error_m and visible, not the
    point-target PCRLB, NEES and coverage; collisions with obstacles; rejoined nodes."""
    run = {
        "rmse_m": 2.8,
        "rmse_over_pcrlb": 7.13,
        "nees_mean": 2.45,
        "mean_det_p": 26.1,
        "coverage": 0.79,
        "connected": 1.0,
        "source_error_m": 0.8597,
        "visible": 0.7857,
        "min_clearance_m": 10.3,
        "collisions": 0,
        "failed_nodes": [2],
        "rejoined_nodes": [2],
        "joined_late": [],
    }
    assert _printed(tmp_path, capsys, run) == (
        "source_error_m=0.8597  visible=0.7857  mean_det_p=26.1  connected=1  collisions=0  "
        "failed_nodes=[2]  rejoined_nodes=[2]"
    )
    run.update(source_error_m=None, rejoined_nodes=[])  # never tracked after the burn-in
    line = _printed(tmp_path, capsys, run)
    assert line == "visible=0.7857  mean_det_p=26.1  connected=1  collisions=0  failed_nodes=[2]"


def test_a_run_without_any_estimate_is_neither_inside_nor_outside_the_nees_band(tmp_path):
    """No step with an estimate has no NEES mean: `nees_inside` said false, as if the
    filter were inconsistent; it is null."""
    from mstrack_world.reference_sim import simulate
    from mstrack_world.scenario import load_scenario

    summary, _ = simulate(load_scenario("config/point_target.yaml", {"nodes": 3, "steps": 5}))
    assert summary["tracked"] == 0.0 and math.isnan(summary["nees_mean"])
    assert summary["nees_inside"] is None
    summary, _ = simulate(load_scenario("config/point_target.yaml", {"steps": 5}))
    assert summary["tracked"] > 0 and isinstance(summary["nees_inside"], bool)

"""`make results` helpers: the study's batched runs come back in order with the numbers of
each run alone, the many-seed check's statistics, and bad arguments."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from mstrack_node.core.tracker import POLICIES
from mstrack_world.reference_sim import simulate
from mstrack_world.results import (
    SPEED_PRIOR_POLICIES,
    _cell_average_table,
    _nearest_table,
    _speed_prior_table,
    _study_map,
    _study_record,
    cell_average_study,
    check_study_seeds,
    main,
    nearest_node_bins,
    nees_by_nearest_node,
    speed_prior_study,
    wide_seed_check,
)
from mstrack_world.scenario import ScenarioError, load_scenario
from mstrack_world.sweep import SWEEPS, speed_values

CONFIG = str(Path(__file__).resolve().parents[2] / "config" / "point_target.yaml")


def test_study_map_gives_each_case_and_seed_in_order():
    cases = [({"steps": 8}, range(1, 4)), ({"steps": 6, "policy": "static"}, range(7, 9))]
    records = _study_map(CONFIG, cases, jobs=2)
    expected = [
        _study_record(sc, *simulate(sc))
        for sc in (
            load_scenario(CONFIG, {**o, "seed": seed}) for o, seeds in cases for seed in seeds
        )
    ]
    assert len(records) == 5
    for got, want in zip(records, expected, strict=True):
        assert got["e2"] == want["e2"] and got["nees"] == want["nees"]
        assert got["summary"] == want["summary"]


def test_wide_seed_check_reports_the_runs_it_made():
    out = wide_seed_check(CONFIG, 5, 3, jobs=1)
    ratios = [simulate(load_scenario(CONFIG, {"seed": s}))[0]["rmse_over_pcrlb"] for s in (5, 6, 7)]
    assert out["seeds"] == [5, 7]
    assert out["rmse_over_pcrlb_mean"] == pytest.approx(np.mean(ratios))
    assert out["rmse_over_pcrlb_median"] == pytest.approx(np.median(ratios))
    assert out["rmse_over_pcrlb_se"] == pytest.approx(np.std(ratios, ddof=1) / np.sqrt(3))
    assert out["runs_ratio_above_2"] == sum(r > 2 for r in ratios)


@pytest.mark.parametrize("args", [["--wide-seeds", "1"], ["--seeds", "1"]])
def test_results_refuses_fewer_than_two_seeds(args, tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        main([*args, "--docs", str(tmp_path)])
    assert stop.value.code == 2
    assert "at least 2" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def _records(rng: np.random.Generator, runs: int) -> list[dict]:
    """Study records of random NEES values and nearest-node distances, in every bin."""
    out = []
    for _ in range(runs):
        n = int(rng.integers(5, 40))
        out.append(
            {
                "nees": rng.chisquare(4, n).tolist(),
                "nees_position": rng.chisquare(2, n).tolist(),
                "nees_velocity": rng.chisquare(2, n).tolist(),
                "nearest_node_m": rng.uniform(0.0, 30.0, n).tolist(),
            }
        )
    return out


def test_nearest_node_bins_match_a_step_by_step_count():
    rs = _records(np.random.default_rng(3), 6)
    rs[0]["nearest_node_m"][0] = 2.0  # an edge belongs to the bin it starts
    out = nearest_node_bins(rs)
    steps = [(x, d) for r in rs for x, d in zip(r["nees"], r["nearest_node_m"], strict=True)]
    total = sum(x for x, _ in steps)
    assert out["steps"] == len(steps)
    assert out["nees_pooled_mean"] == pytest.approx(total / len(steps))
    pos = [x for r in rs for x in r["nees_position"]]
    assert out["nees_position_pooled_mean"] == pytest.approx(sum(pos) / len(pos))
    edges = [0.0, 2.0, 4.0, 7.0, 12.0, None]
    assert [b["nearest_node_m"] for b in out["bins"]] == [
        list(e) for e in zip(edges[:-1], edges[1:], strict=True)
    ]
    for b in out["bins"]:
        lo, hi = b["nearest_node_m"]
        inside = [x for x, d in steps if lo <= d and (hi is None or d < hi)]
        assert b["step_share"] == pytest.approx(len(inside) / len(steps))
        assert b["nees_pooled_mean"] == pytest.approx(sum(inside) / len(inside))
        assert b["nees_sum_share"] == pytest.approx(sum(inside) / total)
    assert sum(b["step_share"] for b in out["bins"]) == pytest.approx(1.0)


def test_nearest_node_bins_leave_out_empty_bins():
    rs = _records(np.random.default_rng(4), 2)
    for r in rs:
        r["nearest_node_m"] = [3.0] * len(r["nees"])
    out = nearest_node_bins(rs)
    assert [b["nearest_node_m"] for b in out["bins"]] == [[2.0, 4.0]]
    assert out["bins"][0]["step_share"] == 1.0 and out["bins"][0]["nees_sum_share"] == 1.0


def test_study_record_splits_nees_and_finds_the_nearest_node():
    sc = load_scenario(CONFIG, {"steps": 30, "seed": 3, "target_speed": 0.3})
    s, a = simulate(sc)
    k0 = int(np.flatnonzero(np.isfinite(a["estimate"]).all(axis=1))[0])
    a["alive"][k0, np.argmin(np.linalg.norm(a["nodes"][k0] - a["target"][k0], axis=1))] = False
    rec = _study_record(sc, s, a)  # the nearest node of step k0 counted as dead
    has = np.flatnonzero(np.isfinite(a["estimate"]).all(axis=1))
    assert len(rec["nees_position"]) == len(rec["nees_velocity"]) == has.size > 0
    for j, k in enumerate(has):
        e = np.r_[a["target"][k], a["target_velocity"][k]] - a["estimate_state"][k]
        p = a["estimate_cov"][k]
        assert rec["nees_position"][j] == pytest.approx(e[:2] @ np.linalg.inv(p[:2, :2]) @ e[:2])
        assert rec["nees_velocity"][j] == pytest.approx(e[2:] @ np.linalg.inv(p[2:, 2:]) @ e[2:])
        nodes = a["nodes"][k][a["alive"][k]]
        assert rec["nearest_node_m"][j] == pytest.approx(
            min(np.hypot(*(q - a["target"][k])) for q in nodes)
        )


def test_nees_by_nearest_node_covers_every_speed_of_the_speed_sweep(tmp_path):
    config = tmp_path / "short.yaml"
    config.write_text(Path(CONFIG).read_text().replace("steps: 200", "steps: 15"))
    out = nees_by_nearest_node(str(config), 2, jobs=1)
    assert [r["speed_ratio"] for r in out] == [0.1, 0.316, 1.0, 3.16, 10.0]
    for r, speed in zip(out, (0.3, 0.948, 3.0, 9.48, 30.0), strict=True):
        runs = [
            simulate(load_scenario(str(config), {"seed": s, "target_speed": speed})) for s in (1, 2)
        ]
        x = np.concatenate([a["nees"][np.isfinite(a["nees"])] for _, a in runs])
        assert r["steps"] == x.size and r["nees_pooled_mean"] == pytest.approx(x.mean())
        assert r["seeds"] == [1, 2]


def test_nearest_table_names_each_bin_with_its_figures():
    row = {
        "speed_ratio": 0.316,
        "seeds": [1, 2],
        **nearest_node_bins(
            [
                {
                    "nees": [1.0, 3.0, 8.0, 4.0],
                    "nees_position": [1.0] * 4,
                    "nees_velocity": [2.0] * 4,
                    "nearest_node_m": [3.0, 3.5, 13.0, 20.0],
                }
            ]
        ),
    }
    line = _nearest_table([row]).splitlines()[-1]
    assert line.startswith("| 0.316 | 4 | 4.00 / 3.50 | 1.00 | 2.00 | ")
    assert line.endswith("| 2-4 m: 50%, 2.0, 25%; 12 m and beyond: 50%, 6.0, 75% |")


def test_speed_prior_study_runs_each_speed_and_policy_with_both_priors(tmp_path):
    """Every speed of the speed sweep and every policy of the study, once with the sweep's
    own prior (the same runs as the sweep's: no override) and once with the prior's sd
    carried along (5 m/s at the scenario's 5 m/s: sd = target speed)."""
    config = tmp_path / "short.yaml"
    config.write_text(Path(CONFIG).read_text().replace("steps: 200", "steps: 12"))
    out = speed_prior_study(str(config), 2, jobs=1)
    speeds = [v.overrides["target_speed"] for v in speed_values(load_scenario(str(config)))]
    assert speeds == pytest.approx([0.3, 0.948, 3.0, 9.48, 30.0])
    assert [(r["speed_ratio"], r["policy"], r["speed_prior_sd"]) for r in out] == [
        (ratio, policy, sd)
        for ratio, speed in zip((0.1, 0.316, 1.0, 3.16, 10.0), speeds, strict=True)
        for policy in SPEED_PRIOR_POLICIES
        for sd in (5.0, speed)
    ]
    assert [r["as_in_the_sweep"] for r in out] == [True, False] * 15
    for r in out[:2]:  # ratio 0.1, paper: the sweep's run and the one with sd 0.3
        o = {"target_speed": speeds[0], "policy": "paper"}
        if not r["as_in_the_sweep"]:
            o["speed_prior_sd"] = speeds[0]
        runs = [simulate(load_scenario(str(config), {**o, "seed": s}))[0] for s in (1, 2)]
        assert r["rmse_m_mean"] == pytest.approx(np.mean([s["rmse_m"] for s in runs]))
        assert r["seeds"] == [1, 2]
    assert out[0]["rmse_m_mean"] != out[1]["rmse_m_mean"]


def test_speed_prior_table_marks_the_sweeps_prior():
    row = {
        "speed_ratio": 10.0,
        "policy": "paper",
        "speed_prior_sd": 5.0,
        "as_in_the_sweep": True,
        "rmse_m_mean": 4.5,
        "rmse_over_pcrlb_mean": 1.25,
        "rmse_over_pcrlb_ci": [1.2, 1.3],
        "nees_pooled_mean": 136.6,
        "nees_band_ess": [3.9, 4.1],
        "nees_pooled_seed_bootstrap": [50.0, 200.0],
        "nees_velocity_pooled_mean": 33.0,
        "coverage_mean": 0.95,
    }
    line = _speed_prior_table([row, {**row, "as_in_the_sweep": False, "speed_prior_sd": 30.0}])
    first, second = line.splitlines()[-2:]
    assert first == (
        "| 10 | paper | 5 (the sweep's) | 4.500 | 1.250 (1.200-1.300) | 136.60 | 3.90-4.10 "
        "| no | 33.00 | 0.950 |"
    )
    assert second.startswith("| 10 | paper | 30 | ")


def test_speed_prior_study_of_a_standing_target_has_the_sweeps_prior_only(tmp_path):
    """A scenario whose target stands still has no prior-to-speed ratio to carry along:
    each speed and policy is run once, with the sweep's prior, instead of failing."""
    text = Path(CONFIG).read_text().replace("steps: 200", "steps: 4")
    config = tmp_path / "standing.yaml"
    config.write_text(text.replace("target_speed: 5.0", "target_speed: 0.0"))
    assert load_scenario(str(config)).world["target_speed"] == 0.0
    out = speed_prior_study(str(config), 2, jobs=1)
    assert len(out) == 5 * len(SPEED_PRIOR_POLICIES)
    assert all(r["as_in_the_sweep"] and r["speed_prior_sd"] == 5.0 for r in out)


def test_cell_average_study_runs_each_speed_and_policy_with_each_average(tmp_path):
    """Every speed of the speed sweep and policy of the study, with the scenario's cell
    average (the sweep's runs: per_sensor) and with the joint one, each the runs it says."""
    config = tmp_path / "short.yaml"
    config.write_text(Path(CONFIG).read_text().replace("steps: 200", "steps: 12"))
    out = cell_average_study(str(config), 2, jobs=1)
    assert [(r["speed_ratio"], r["policy"], r["cell_average"]) for r in out] == [
        (ratio, policy, how)
        for ratio in (0.1, 0.316, 1.0, 3.16, 10.0)
        for policy in SPEED_PRIOR_POLICIES
        for how in ("per_sensor", "joint")
    ]
    assert [r["as_in_the_sweep"] for r in out] == [True, False] * 15
    speed = speed_values(load_scenario(str(config)))[0].overrides["target_speed"]
    for r in out[:2]:  # ratio 0.1, paper
        o = {"target_speed": speed, "policy": "paper", "cell_average": r["cell_average"]}
        runs = [simulate(load_scenario(str(config), {**o, "seed": s})) for s in (1, 2)]
        assert r["rmse_m_mean"] == pytest.approx(np.mean([s["rmse_m"] for s, _ in runs]))
        steps = np.concatenate([a["nees"][np.isfinite(a["estimate"]).all(axis=1)] for _, a in runs])
        assert r["nees_median"] == pytest.approx(np.median(steps))
    assert out[0]["rmse_m_mean"] != out[1]["rmse_m_mean"]


def test_cell_average_table_marks_the_sweeps_average():
    row = {
        "speed_ratio": 0.316,
        "policy": "greedy",
        "cell_average": "per_sensor",
        "as_in_the_sweep": True,
        "rmse_m_mean": 0.666,
        "rmse_over_pcrlb_mean": 3.866,
        "rmse_over_pcrlb_ci": [3.1, 4.6],
        "nees_pooled_mean": 4542.3,
        "nees_median": 196.4,
        "nees_band_ess": [3.9, 4.1],
        "nees_pooled_seed_bootstrap": [900.0, 9000.0],
        "coverage_mean": 1.0,
    }
    lines = _cell_average_table([row, {**row, "as_in_the_sweep": False, "cell_average": "joint"}])
    first, second = lines.splitlines()[-2:]
    assert first == (
        "| 0.316 | greedy | per_sensor (the sweep's) | 0.666 | 3.866 (3.100-4.600) | 4542.30 "
        "| 3.90-4.10 | no | 196.40 | 1.000 |"
    )
    assert second.startswith("| 0.316 | greedy | joint | 0.666 | ")


def test_readme_counts_the_runs_of_make_results_in_its_committed_files():
    """README's Performance row says how many runs `make results` makes: the sweeps' runs
    (runs.csv) and each study's rows times the seeds they were run on, as committed under
    docs/results (the consistency study's rows are of seeds 1-20, like the sweeps')."""
    root = Path(__file__).resolve().parents[2]
    res = root / "docs" / "results"
    runs = sum(len(list(csv.DictReader(open(res / k / "runs.csv")))) for k in SWEEPS)
    seeds = 20
    assert runs == len(SWEEPS) * 5 * len(POLICIES) * seeds
    runs += len(json.loads((res / "consistency.json").read_text())) * seeds
    for name in (
        "process_noise_scan",
        "nees_by_nearest_node",
        "speed_prior_study",
        "cell_average_study",
    ):
        rows = json.loads((res / f"{name}.json").read_text())
        runs += sum(r["seeds"][1] - r["seeds"][0] + 1 for r in rows)
    wide = json.loads((res / "wide_seed_check.json").read_text())
    runs += wide["seeds"][1] - wide["seeds"][0] + 1
    assert f"cell-average study: {runs:,} runs" in (root / "README.md").read_text()


@pytest.mark.parametrize(
    ("args", "free", "said"),
    [
        # seeds 1..2N and 2N+1..2N+W: 2N + W at most 2**31 - 1
        (["--seeds", "1073741800"], None, "up to 2147483800, beyond the largest seed a run "),
        (["--seeds", "1073741800"], None, "(world.seed); allowed: 2 x --seeds + --wide-seeds "),
        (["--wide-seeds", "2147483640"], None, "--seeds 20 --wide-seeds 2147483640: its runs' "),
        # 30 cases x 100 seeds at 256 x 200 steps + 4096 bytes a run: 165,888,000 bytes
        (["--seeds", "100"], 160_000_000, "--seeds 100: 3000 runs (the largest study's 30 "),
        (["--seeds", "100"], 160_000_000, "available now; allowed: at most 96 here"),
    ],
)
def test_results_refuses_seeds_beyond_the_seed_range_or_the_memory(
    args, free, said, tmp_path, monkeypatch, capsys
):
    """`make results SEEDS=N` ran the sweeps for hours before a study that cannot hold its
    runs (30 N records of about 54 KB) or takes seeds beyond 2**31 - 1 failed; both are
    refused before any run now, with exit 2."""
    monkeypatch.setattr("mstrack_world.sweep.available_memory", lambda: free)
    monkeypatch.setattr("mstrack_world.results.sweep", None)  # nothing may run
    with pytest.raises(SystemExit) as stop:
        main([*args, "--docs", str(tmp_path)])
    assert stop.value.code == 2
    assert said in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_the_largest_study_counted_is_the_largest_study_run(monkeypatch):
    """check_study_seeds counts 30 cases a seed, at 55,296 bytes a run of 200 steps: the
    committed studies' largest (the cell-average and speed-prior studies' rows)."""
    res = Path(__file__).resolve().parents[2] / "docs" / "results"
    names = ("consistency", "process_noise_scan", "speed_prior_study", "cell_average_study")
    assert max(len(json.loads((res / f"{n}.json").read_text())) for n in names) == 30
    monkeypatch.setattr("mstrack_world.sweep.available_memory", lambda: 30 * 55_296)
    check_study_seeds(CONFIG, 1, 2)
    monkeypatch.setattr("mstrack_world.sweep.available_memory", lambda: 30 * 55_296 - 1)
    with pytest.raises(ScenarioError, match=r"--seeds 1: 30 runs \(the largest study's 30 "):
        check_study_seeds(CONFIG, 1, 2)

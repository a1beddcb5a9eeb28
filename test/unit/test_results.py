"""`make results` helpers: the study's batched runs come back in order with the numbers of
each run alone, the many-seed check's statistics, and bad arguments."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mstrack_world.reference_sim import simulate
from mstrack_world.results import _study_map, _study_record, main, wide_seed_check
from mstrack_world.scenario import load_scenario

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

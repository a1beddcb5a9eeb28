"""`make results`: regenerate every figure and table of docs/RESULTS.md.

Runs the three sweeps (Fig. 3-5) for all policies, and the consistency study on the
scenario itself (seeds 1..N per policy, and the paper policy with other filter settings):
the mean `rmse_over_pcrlb` with its 95% t interval, the pooled NEES against its bands, and
the diagnostics that locate the gap to the bound; a scan of the white-noise part of the
process noise on seeds 1..N and N+1..2N; the paper policy on 200 further seeds; the NEES
by the nearest node's distance at the speed sweep's speeds; the speed sweep with the
velocity prior carried along with the target speed; and the speed sweep with each cell
average of the grid update. Writes docs/results/<kind>/ (sweep.csv, runs.csv,
sweep.png), docs/results/consistency.json, process_noise_scan.json, wide_seed_check.json,
nees_by_nearest_node.json, speed_prior_study.json and cell_average_study.json, and
replaces the part of docs/RESULTS.md between the GENERATED markers with the tables.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from mstrack_node.core.estimation import CELL_AVERAGES
from mstrack_node.core.tracker import POLICIES
from mstrack_world.core.evaluation import (
    effective_sample_size,
    nees,
    nees_band,
    pooled_mean_interval,
    step_interval,
)
from mstrack_world.scenario import Scenario, ScenarioError, load_scenario
from mstrack_world.sweep import (
    LARGEST_SEED,
    SWEEPS,
    Task,
    check_seed_memory,
    check_seed_range,
    execute,
    mean_ci,
    speed_values,
    sweep,
)

START = "<!-- GENERATED:START (make results) -->"
END = "<!-- GENERATED:END -->"
# the paper policy with another filter besides the scenario's: the grid update that also
# uses the sensing ranges (information the PCRLB does not count), the grid update that
# averages the amplitudes over a cell jointly (`cell_average` joint), the paper's linearised
# update (eq. 12, iterated 3 times) at the white-noise part the earlier filter used, the
# same iterated 10 times, and the paper's isotropic W alone at the accel_psd it needed
FILTER_VARIANTS = (
    ("paper, grid update with the sensing ranges", {"grid_ranges": True}),
    ("paper, grid update with the joint cell average", {"cell_average": "joint"}),
    (
        "paper, iekf update (eq. 12), accel_psd 0.05",
        {"measurement_update": "iekf", "accel_psd": 0.05},
    ),
    (
        "paper, iekf update, 10 iterations, accel_psd 0.05",
        {"measurement_update": "iekf", "iekf_iterations": 10, "accel_psd": 0.05},
    ),
    ("paper, isotropic W (accel_psd 3, turn_sd 0)", {"accel_psd": 3.0, "turn_sd": 0.0}),
)
# the scenario itself (paper policy) on many seeds no choice was made on: 2N+1 .. 2N+200
WIDE_SEEDS = 200
# the white-noise part of W from the scenario's 0 up, on seeds 1..N and on N+1..2N
PROCESS_NOISE_SCAN = (0.0, 0.001, 0.003, 0.005, 0.01, 0.02, 0.05)
# bin edges (m) of the distance from the target to its nearest node, for the NEES by bin
NEAREST_NODE_BINS_M = (0.0, 2.0, 4.0, 7.0, 12.0, float("inf"))
# the policies of the speed-prior study: the three that the fast-target claim compares
SPEED_PRIOR_POLICIES = ("paper", "static", "greedy")
# what a study holds of each run until it is tabulated (`_study_record`): 8 lists of a
# float a step (32 bytes each in a list) and the summary's figures (measured: 54,169 bytes
# for 200 steps of config/point_target.yaml)
STUDY_BYTES_PER_STEP = 8 * 32
STUDY_BYTES_PER_RUN = 4096


def check_study_seeds(config: str, seeds: int, wide_seeds: int) -> None:
    """ScenarioError unless the studies' seeds (1..2N, then 2N+1..2N+W) stay within the
    seed range and the runs of the largest study (and of the many-seed check) fit into
    the memory available."""
    base = load_scenario(config)
    record = STUDY_BYTES_PER_STEP * base.world["steps"] + STUDY_BYTES_PER_RUN
    arms = len(speed_values(base)) * len(SPEED_PRIOR_POLICIES) * max(2, len(CELL_AVERAGES))
    per_seed = max(len(POLICIES) + len(FILTER_VARIANTS), 2 * len(PROCESS_NOISE_SCAN), arms)
    both = f"--seeds {seeds} --wide-seeds {wide_seeds}"
    check_seed_range(
        f"--seeds {seeds}" if 2 * seeds > LARGEST_SEED - 2 else both,
        2 * seeds + wide_seeds,
        f"2 x --seeds + --wide-seeds at most {LARGEST_SEED}",
    )
    check_seed_memory(
        f"--seeds {seeds}",
        per_seed * seeds,
        per_seed,
        record,
        f"the largest study's {per_seed} cases x {seeds} seed{'s' * (seeds != 1)}, of {both}",
    )
    check_seed_memory(
        f"--wide-seeds {wide_seeds}", wide_seeds, 1, record, f"the many-seed check of {both}"
    )


def _study_runs(tasks: list[Task]) -> list[tuple[int, dict[str, Any]]]:
    """Runs of the consistency study stepped side by side, each with its index."""
    from mstrack_world.reference_sim import simulate_batch

    scenarios = [load_scenario(t.config, {**t.overrides, "seed": t.seed}) for t in tasks]
    runs = simulate_batch(scenarios)
    return [
        (t.index, _study_record(sc, s, a))
        for t, sc, (s, a) in zip(tasks, scenarios, runs, strict=True)
    ]


def _study_map(config: str, cases: list[tuple[dict[str, Any], range]], jobs: int) -> list:
    """The study records of every (overrides, seeds) case, in order, on `jobs` workers."""
    runs = [(case, o, seed) for case, (o, seeds) in enumerate(cases) for seed in seeds]
    tasks = [
        Task(i, config, o, case, str(o.get("policy", "paper")), seed)
        for i, (case, o, seed) in enumerate(runs)
    ]
    return execute(tasks, jobs, progress=False, run=_study_runs)


def _study_record(sc: Scenario, s: dict[str, Any], a: dict[str, np.ndarray]) -> dict[str, Any]:
    """One run's summary figures and per-step diagnostics for the consistency study."""
    t, est = a["target"], a["estimate"]
    has = np.isfinite(est).all(axis=1)
    e2 = ((est - t) ** 2).sum(axis=1)
    bound = np.trace(a["pcrlb"], axis1=1, axis2=2)
    d = np.linalg.norm(a["nodes"] - t[:, None], axis=2)
    in_range = d <= sc.shared["sensing_radius"]
    full = np.zeros(t.shape[0], bool)
    for k in np.flatnonzero(has):
        b = a["best_node"][k]
        near = np.linalg.norm(a["nodes"][k] - a["nodes"][k, b], axis=1) <= sc.shared["comm_radius"]
        full[k] = bool(np.all(near[in_range[k]]))
    node_e2 = np.where(a["active"], ((a["node_estimate"] - t[:, None]) ** 2).sum(axis=2), np.inf)
    error = a["estimate_state"] - np.concatenate([t, a["target_velocity"]], axis=1)
    cov = a["estimate_cov"]
    nearest = np.where(a["alive"], d, np.inf).min(axis=1)
    return {
        "summary": {
            k: s[k]
            for k in (
                "rmse_over_pcrlb",
                "rmse_m",
                "pcrlb_rmse_m",
                "nees_mean",
                "nees_inside",
                "coverage",
                "connected",
                "mean_det_p",
            )
        },
        "e2": e2[has].tolist(),
        "bound": bound[has].tolist(),
        "full": full[has].tolist(),
        "oracle": node_e2.min(axis=1)[has].tolist(),
        "nees": a["nees"][has].tolist(),
        "nees_position": nees(error[:, :2], cov[:, :2, :2])[has].tolist(),
        "nees_velocity": nees(error[:, 2:], cov[:, 2:, 2:])[has].tolist(),
        "nearest_node_m": nearest[has].tolist(),
    }


def _bound_and_nees(rs: list[dict[str, Any]]) -> tuple[dict[str, Any], float]:
    """Over a set of study runs: mean rmse_over_pcrlb with its interval, the pooled NEES,
    its ESS band and seed bootstrap; and the summed effective sample size."""
    nees_runs = [np.array(r["nees"]) for r in rs]
    pooled = float(np.concatenate(nees_runs).mean())
    ess = sum(effective_sample_size(v) for v in nees_runs)
    ratio = mean_ci(r["summary"]["rmse_over_pcrlb"] for r in rs)
    return {
        "rmse_over_pcrlb_mean": ratio[0],
        "rmse_over_pcrlb_ci": [ratio[1], ratio[2]],
        "nees_pooled_mean": pooled,
        "nees_band_ess": list(nees_band(ess)),
        "nees_pooled_seed_bootstrap": list(pooled_mean_interval(nees_runs)),
    }, ess


def consistency_study(config: str, seeds: int, jobs: int) -> list[dict[str, Any]]:
    """Per policy (and the paper policy with other filters): the N-seed statistics."""
    variants: list[tuple[str, dict[str, Any]]] = [(p, {"policy": p}) for p in POLICIES]
    variants += list(FILTER_VARIANTS)
    runs = _study_map(config, [(o, range(1, seeds + 1)) for _, o in variants], jobs)
    lo_step, hi_step = step_interval()
    out = []
    for v, (name, _) in enumerate(variants):
        rs = runs[v * seeds : (v + 1) * seeds]
        cat = {
            k: np.concatenate([np.array(r[k], float) for r in rs])
            for k in ("e2", "bound", "full", "oracle", "nees")
        }
        shared, ess = _bound_and_nees(rs)
        x = cat["nees"]
        top = cat["e2"] > np.quantile(cat["e2"], 0.99)
        full = cat["full"] > 0
        lag1 = [
            np.corrcoef(np.array(r["nees"])[:-1], np.array(r["nees"])[1:])[0, 1]
            for r in rs
            if len(r["nees"]) > 3
        ]
        out.append(
            {
                "variant": name,
                **shared,
                "rmse_m_mean": mean_ci(r["summary"]["rmse_m"] for r in rs)[0],
                "pcrlb_rmse_m_mean": mean_ci(r["summary"]["pcrlb_rmse_m"] for r in rs)[0],
                "coverage_mean": mean_ci(r["summary"]["coverage"] for r in rs)[0],
                "connected_mean": mean_ci(r["summary"]["connected"] for r in rs)[0],
                "runs_nees_inside": sum(1 for r in rs if r["summary"]["nees_inside"]),
                "nees_median": float(np.median(x)),
                "nees_q99": float(np.quantile(x, 0.99)),
                "nees_lag1_autocorrelation": float(np.mean(lag1)),
                "nees_ess": float(ess),
                "nees_band_iid": list(nees_band(x.size)),
                "nees_step_inside": float(np.mean((x >= lo_step) & (x <= hi_step))),
                "nees_top1_share": float(np.sort(x)[-max(1, x.size // 100) :].sum() / x.sum()),
                "err_top1_share": float(cat["e2"][top].sum() / cat["e2"].sum()),
                "ratio_without_top1": float(
                    np.sqrt(cat["e2"][~top].mean() / cat["bound"][~top].mean())
                ),
                "full_neighbourhood_fraction": float(full.mean()),
                "ratio_full": float(np.sqrt(cat["e2"][full].mean() / cat["bound"][full].mean())),
                "ratio_partial": float(
                    np.sqrt(cat["e2"][~full].mean() / cat["bound"][~full].mean())
                )
                if (~full).any()
                else float("nan"),
                "ratio_oracle_node": float(np.sqrt(cat["oracle"].mean() / cat["bound"].mean())),
            }
        )
    return out


def process_noise_scan(config: str, seeds: int, jobs: int) -> list[dict[str, Any]]:
    """The paper policy at each accel_psd of PROCESS_NOISE_SCAN on seeds 1..N and on
    N+1..2N: mean rmse_over_pcrlb, pooled NEES with its ESS band and seed bootstrap."""
    sets = ((1, seeds), (seeds + 1, 2 * seeds))
    cases = list(product(PROCESS_NOISE_SCAN, sets))
    runs = _study_map(
        config, [({"accel_psd": q}, range(lo, hi + 1)) for q, (lo, hi) in cases], jobs
    )
    out = []
    for i, (q, (lo, hi)) in enumerate(cases):
        rs = runs[i * seeds : (i + 1) * seeds]
        shared, _ = _bound_and_nees(rs)
        band, x = shared["nees_band_ess"], np.concatenate([r["nees"] for r in rs])
        out.append(
            {
                "accel_psd": q,
                "seeds": [lo, hi],
                **shared,
                "nees_inside": bool(band[0] <= shared["nees_pooled_mean"] <= band[1]),
                "nees_q99": float(np.quantile(x, 0.99)),
                "min_coverage": float(min(r["summary"]["coverage"] for r in rs)),
            }
        )
    return out


def wide_seed_check(config: str, first: int, count: int, jobs: int) -> dict[str, Any]:
    """The scenario (paper policy) on seeds first..first+count-1: how the N-seed figures
    compare with many seeds, with the mean ratio's standard error and its median."""
    rs = _study_map(config, [({}, range(first, first + count))], jobs)
    shared, _ = _bound_and_nees(rs)
    ratios = np.array([r["summary"]["rmse_over_pcrlb"] for r in rs])
    x = np.concatenate([r["nees"] for r in rs])
    return {
        "seeds": [first, first + count - 1],
        **shared,
        "rmse_over_pcrlb_se": float(ratios.std(ddof=1) / np.sqrt(ratios.size)),
        "rmse_over_pcrlb_median": float(np.median(ratios)),
        "runs_ratio_above_2": int(np.sum(ratios > 2.0)),
        "nees_median": float(np.median(x)),
        "nees_q99": float(np.quantile(x, 0.99)),
    }


def nees_by_nearest_node(config: str, seeds: int, jobs: int) -> list[dict[str, Any]]:
    """The paper policy at each target speed of the speed sweep (Fig. 4) on seeds 1..N: the
    pooled NEES with its position and velocity parts (2 dof each), and per bin of the
    distance from the target to its nearest node (`NEAREST_NODE_BINS_M`) the share of the
    steps, the pooled NEES there and its share of the NEES summed over all steps."""
    values = speed_values(load_scenario(config))
    runs = _study_map(config, [(v.overrides, range(1, seeds + 1)) for v in values], jobs)
    out = []
    for i, v in enumerate(values):
        rs = runs[i * seeds : (i + 1) * seeds]
        out.append({"speed_ratio": v.x, "seeds": [1, seeds], **nearest_node_bins(rs)})
    return out


def speed_prior_study(config: str, seeds: int, jobs: int) -> list[dict[str, Any]]:
    """The speed sweep's target speeds (Fig. 4) for SPEED_PRIOR_POLICIES on seeds 1..N, with
    the filter's prior on a new track's velocity as the sweep has it (the scenario's
    `speed_prior_sd` at every speed) and carried along with the target speed (sd = target
    speed x the scenario's ratio of the two, 5 / 5 m/s; left out when the scenario's target
    stands still): `_speed_arms_study`'s figures."""
    base = load_scenario(config)
    prior, speed = base.shared["speed_prior_sd"], base.world["target_speed"]

    def arms(target_speed: float) -> list[tuple[dict[str, Any], dict[str, Any]]]:
        # a scenario whose target stands still gives no ratio to carry: the sweep's arm only
        carried = (target_speed * (prior / speed),) if speed > 0 else ()
        return [
            ({"speed_prior_sd": sd, "as_in_the_sweep": sd == prior}, {"speed_prior_sd": sd})
            for sd in dict.fromkeys((prior, *carried))
        ]

    return _speed_arms_study(config, seeds, jobs, arms)


def cell_average_study(config: str, seeds: int, jobs: int) -> list[dict[str, Any]]:
    """The speed sweep's target speeds for SPEED_PRIOR_POLICIES on seeds 1..N with each of
    the grid update's cell averages (`cell_average`; the scenario's is the sweep's):
    `_speed_arms_study`'s figures and the runs' median NEES."""
    own = load_scenario(config).shared["cell_average"]

    def arms(_: float) -> list[tuple[dict[str, Any], dict[str, Any]]]:
        return [
            ({"cell_average": c, "as_in_the_sweep": c == own}, {"cell_average": c})
            for c in CELL_AVERAGES
        ]

    return _speed_arms_study(config, seeds, jobs, arms, with_median=True)


def _speed_arms_study(
    config: str,
    seeds: int,
    jobs: int,
    arms: Callable[[float], list[tuple[dict[str, Any], dict[str, Any]]]],
    with_median: bool = False,
) -> list[dict[str, Any]]:
    """Every speed of the speed sweep and policy of SPEED_PRIOR_POLICIES, run on seeds 1..N
    in each arm that `arms(target_speed)` gives (the row's labels, the scenario overrides):
    mean RMSE, rmse/PCRLB, pooled NEES with its band, coverage, the pooled NEES's velocity
    part (2 dof) and, `with_median`, the median of the steps' NEES."""
    cases = []
    for v, policy in product(speed_values(load_scenario(config)), SPEED_PRIOR_POLICIES):
        for labels, extra in arms(v.overrides["target_speed"]):
            cases.append((v.x, policy, labels, {**v.overrides, "policy": policy, **extra}))
    runs = _study_map(config, [(o, range(1, seeds + 1)) for *_, o in cases], jobs)
    out = []
    for i, (ratio, policy, labels, _) in enumerate(cases):
        rs = runs[i * seeds : (i + 1) * seeds]
        shared, _ = _bound_and_nees(rs)
        bins = nearest_node_bins(rs)
        row = {
            "speed_ratio": ratio,
            "policy": policy,
            **labels,
            "seeds": [1, seeds],
            **shared,
            "rmse_m_mean": mean_ci(r["summary"]["rmse_m"] for r in rs)[0],
            "coverage_mean": mean_ci(r["summary"]["coverage"] for r in rs)[0],
            "nees_velocity_pooled_mean": bins["nees_velocity_pooled_mean"],
        }
        if with_median:
            row["nees_median"] = bins["nees_median"]
        out.append(row)
    return out


def nearest_node_bins(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """Pooled NEES (whole, position, velocity) of study records and its split by the
    nearest node's distance (`NEAREST_NODE_BINS_M`); bins without steps are left out."""
    cat = {
        k: np.concatenate([np.array(r[k], float) for r in rs])
        for k in ("nees", "nees_position", "nees_velocity", "nearest_node_m")
    }
    x, near = cat["nees"], cat["nearest_node_m"]
    bins = []
    for lo, hi in zip(NEAREST_NODE_BINS_M[:-1], NEAREST_NODE_BINS_M[1:], strict=True):
        inside = (near >= lo) & (near < hi)
        if inside.any():
            bins.append(
                {
                    "nearest_node_m": [lo, hi if np.isfinite(hi) else None],  # JSON: no inf
                    "step_share": float(inside.mean()),
                    "nees_pooled_mean": float(x[inside].mean()),
                    "nees_sum_share": float(x[inside].sum() / x.sum()),
                }
            )
    return {
        "steps": int(x.size),
        "nees_pooled_mean": float(x.mean()),
        "nees_median": float(np.median(x)),
        "nees_position_pooled_mean": float(cat["nees_position"].mean()),
        "nees_velocity_pooled_mean": float(cat["nees_velocity"].mean()),
        "bins": bins,
    }


def _markdown(header: str, rows: list[list[str]]) -> str:
    """A Markdown table of the header (its cells joined by " | ") and the rows' cells."""
    cells = header.split(" | ")
    lines = ["| " + " | ".join(cells) + " |", "|" + " --- |" * len(cells)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows]) + "\n"


def _bound_and_nees_cells(r: dict[str, Any]) -> list[str]:
    """Cells of a study row: rmse/PCRLB with its interval, pooled NEES, ESS band, whether
    inside, and the seed bootstrap of the pooled NEES."""
    lo, hi = r["rmse_over_pcrlb_ci"]
    b, bs = r["nees_band_ess"], r["nees_pooled_seed_bootstrap"]
    inside = b[0] <= r["nees_pooled_mean"] <= b[1]
    return [
        f"{r['rmse_over_pcrlb_mean']:.3f} ({lo:.3f}-{hi:.3f})",
        f"{r['nees_pooled_mean']:.2f}",
        f"{b[0]:.2f}-{b[1]:.2f}",
        "yes" if inside else "no",
        f"{bs[0]:.2f}-{bs[1]:.2f}",
    ]


def _scan_table(rows: list[dict[str, Any]]) -> str:
    header = (
        "accel_psd | seeds | rmse/PCRLB (95% CI) | NEES pooled mean | NEES band "
        "(ESS) | inside | pooled NEES, seed bootstrap 95% | NEES q99 | min "
        "coverage"
    )
    cells = [
        [f"{r['accel_psd']:g}", f"{r['seeds'][0]}-{r['seeds'][1]}", *_bound_and_nees_cells(r)]
        + [f"{r['nees_q99']:.1f}", f"{r['min_coverage']:.2f}"]
        for r in rows
    ]
    return _markdown(header, cells)


def _wide_table(r: dict[str, Any]) -> str:
    header = (
        "seeds | rmse/PCRLB mean (95% CI) | standard error | median | runs above 2 | "
        "NEES pooled mean | NEES band (ESS) | inside | pooled NEES, seed bootstrap 95% | "
        "NEES median / q99"
    )
    ratio, pooled, band, inside, bootstrap = _bound_and_nees_cells(r)
    cells = [f"{r['seeds'][0]}-{r['seeds'][1]}", ratio, f"{r['rmse_over_pcrlb_se']:.3f}"]
    cells += [f"{r['rmse_over_pcrlb_median']:.3f}", str(r["runs_ratio_above_2"])]
    cells += [pooled, band, inside, bootstrap, f"{r['nees_median']:.2f} / {r['nees_q99']:.1f}"]
    return _markdown(header, [cells])


def _nearest_table(rows: list[dict[str, Any]]) -> str:
    header = (
        "speed ratio | steps | NEES pooled mean / median | position part (2 dof) | "
        "velocity part (2 dof) | by the nearest node's distance: share of steps, pooled "
        "NEES, share of the NEES sum"
    )
    cells = [
        [f"{r['speed_ratio']:g}", str(r["steps"])]
        + [f"{r['nees_pooled_mean']:.2f} / {r['nees_median']:.2f}"]
        + [f"{r['nees_position_pooled_mean']:.2f}", f"{r['nees_velocity_pooled_mean']:.2f}"]
        + ["; ".join(_bin_text(b) for b in r["bins"])]
        for r in rows
    ]
    return _markdown(header, cells)


def _speed_prior_table(rows: list[dict[str, Any]]) -> str:
    return _speed_arms_table(
        rows,
        ("speed_prior_sd (m/s)", lambda r: f"{r['speed_prior_sd']:g}"),
        ("velocity part (2 dof)", lambda r: f"{r['nees_velocity_pooled_mean']:.2f}"),
    )


def _cell_average_table(rows: list[dict[str, Any]]) -> str:
    return _speed_arms_table(
        rows,
        ("cell average", lambda r: r["cell_average"]),
        ("NEES median", lambda r: f"{r['nees_median']:.2f}"),
    )


def _speed_arms_table(
    rows: list[dict[str, Any]],
    arm: tuple[str, Callable[[dict[str, Any]], str]],
    extra: tuple[str, Callable[[dict[str, Any]], str]],
) -> str:
    """A `_speed_arms_study` table: the arm's column (header, cell text; the sweep's own
    arm marked) after the policy, and one more column before the coverage."""
    header = (
        f"speed ratio | policy | {arm[0]} | rmse m | rmse/PCRLB (95% CI) | NEES pooled mean "
        f"| NEES band (ESS) | inside | {extra[0]} | coverage"
    )
    cells = []
    for r in rows:
        ratio, pooled, band, inside, _ = _bound_and_nees_cells(r)
        label = arm[1](r) + (" (the sweep's)" if r["as_in_the_sweep"] else "")
        cells.append(
            [f"{r['speed_ratio']:g}", r["policy"], label, f"{r['rmse_m_mean']:.3f}", ratio]
            + [pooled, band, inside, extra[1](r), f"{r['coverage_mean']:.3f}"]
        )
    return _markdown(header, cells)


def _bin_text(b: dict[str, Any]) -> str:
    """One bin of the nearest-node study: its distances, step share, NEES, NEES share."""
    lo, hi = b["nearest_node_m"]
    where = f"{lo:g}-{hi:g} m" if hi is not None else f"{lo:g} m and beyond"
    return f"{where}: {b['step_share']:.0%}, {b['nees_pooled_mean']:.1f}, {b['nees_sum_share']:.0%}"


def _table(rows: list[dict[str, Any]]) -> str:
    header = (
        "variant | rmse/PCRLB (95% CI) | rmse m | PCRLB m | NEES pooled mean | "
        "NEES band (ESS) | pooled NEES, seed bootstrap 95% | NEES median / q99 "
        "| steps in per-step 95% | runs inside | coverage | connected"
    )
    cells = []
    for r in rows:
        ratio, pooled, band, _, bootstrap = _bound_and_nees_cells(r)
        cells.append(
            [r["variant"], ratio, f"{r['rmse_m_mean']:.3f}", f"{r['pcrlb_rmse_m_mean']:.3f}"]
            + [pooled, band, bootstrap, f"{r['nees_median']:.2f} / {r['nees_q99']:.1f}"]
            + [f"{r['nees_step_inside']:.3f}", f"{r['runs_nees_inside']}"]
            + [f"{r['coverage_mean']:.3f}", f"{r['connected_mean']:.3f}"]
        )
    diag_header = (
        "variant | NEES lag-1 autocorr. | share of NEES sum in top 1 % | share "
        "of squared error in top 1 % | rmse/PCRLB without them | steps with "
        "every in-range sensor one hop from the best node | rmse/PCRLB there / "
        "elsewhere | rmse/PCRLB with the best node chosen by an oracle"
    )
    diag = [
        [
            r["variant"],
            f"{r['nees_lag1_autocorrelation']:.3f}",
            f"{r['nees_top1_share']:.3f}",
            f"{r['err_top1_share']:.3f}",
            f"{r['ratio_without_top1']:.3f}",
            f"{r['full_neighbourhood_fraction']:.3f}",
            f"{r['ratio_full']:.3f} / {r['ratio_partial']:.3f}",
            f"{r['ratio_oracle_node']:.3f}",
        ]
        for r in rows
    ]
    return _markdown(header, cells) + "\n" + _markdown(diag_header, diag)


def _sweep_table(kind: str, out: Path) -> str:
    import csv

    rows = list(csv.DictReader(open(out / "sweep.csv")))
    keys = (
        "active_nodes_mean",
        "distance_m",
        "mean_det_p",
        "rmse_m",
        "rmse_over_pcrlb",
        "coverage",
        "connected",
    )
    cells = []
    for r in rows:
        row = [f"{float(r['x']):.4g}", r["policy"]]
        for k in keys:
            m, lo, hi = float(r[f"{k}_mean"]), float(r[f"{k}_lo"]), float(r[f"{k}_hi"])
            row.append(f"{m:.3g} ({lo:.3g}-{hi:.3g})")
        cells.append(row)
    return _markdown(" | ".join([SWEEPS[kind][0], "policy", *keys]), cells)


def main(argv: list[str] | None = None) -> int:
    """Entry point of `python -m mstrack_world.results` (`make results`)."""
    ap = argparse.ArgumentParser(prog="mstrack-results", description=__doc__)
    ap.add_argument("--config", default="config/point_target.yaml")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument(
        "--wide-seeds",
        type=int,
        default=WIDE_SEEDS,
        help="seeds of the many-seed check, the ones after the scan's 2N (at least 2)",
    )
    ap.add_argument("--docs", type=Path, default=Path("docs"))
    ap.add_argument(
        "--reuse-sweeps",
        action="store_true",
        help="do not rerun the sweeps: tabulate the sweep.csv files already in DOCS/results",
    )
    args = ap.parse_args(argv)
    if args.seeds < 2 or args.wide_seeds < 2:
        ap.error(f"--seeds {args.seeds} --wide-seeds {args.wide_seeds}: both must be at least 2")
    try:
        check_study_seeds(args.config, args.seeds, args.wide_seeds)
    except ScenarioError as exc:
        ap.error(str(exc))
    start = time.monotonic()
    res = args.docs / "results"
    res.mkdir(parents=True, exist_ok=True)
    timings = {}
    common = (args.config, args.seeds, args.jobs)
    for kind in SWEEPS:
        if args.reuse_sweeps:
            if not (res / kind / "sweep.csv").exists():
                print(f"mstrack-results: --reuse-sweeps but {res / kind}/sweep.csv is missing; "
                      "run without --reuse-sweeps", file=sys.stderr)  # fmt: skip
                return 2
            continue
        t0 = time.monotonic()
        sweep(kind, args.config, args.seeds, list(POLICIES), res / kind, args.jobs)
        timings[kind] = time.monotonic() - t0
    studies: dict[str, Any] = {}
    for name, label, run in (
        ("consistency", "consistency", lambda: consistency_study(*common)),
        ("process_noise_scan", "process-noise scan", lambda: process_noise_scan(*common)),
        (
            "wide_seed_check",
            "wide-seed check",
            lambda: wide_seed_check(args.config, 2 * args.seeds + 1, args.wide_seeds, args.jobs),
        ),
        ("nees_by_nearest_node", "nearest-node study", lambda: nees_by_nearest_node(*common)),
        ("speed_prior_study", "speed-prior study", lambda: speed_prior_study(*common)),
        ("cell_average_study", "cell-average study", lambda: cell_average_study(*common)),
    ):
        t0 = time.monotonic()
        studies[name] = run()
        timings[label] = time.monotonic() - t0
        (res / f"{name}.json").write_text(json.dumps(studies[name], indent=2) + "\n")
    total = time.monotonic() - start
    load = os.getloadavg()
    text = [
        f"Generated by `make results` ({args.seeds} seeds, {args.jobs} workers, "
        f"{os.cpu_count()} cores, load average {load[0]:.1f} at the end) in {total:.0f} s "
        f"(" + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()) + ").\n",
        f"### Consistency and the bound on `{args.config}`, seeds 1-{args.seeds}\n",
        _table(studies["consistency"]),
        f"\n### Process-noise scan: `paper` at other accel_psd, seeds 1-{args.seeds} and "
        f"{args.seeds + 1}-{2 * args.seeds}\n",
        _scan_table(studies["process_noise_scan"]),
        f"\n### The scenario on {args.wide_seeds} more seeds (`paper`, seeds "
        f"{studies['wide_seed_check']['seeds'][0]}-{studies['wide_seed_check']['seeds'][1]})\n",
        _wide_table(studies["wide_seed_check"]),
        f"\n### NEES by the distance from the target to its nearest node (`paper`, the speed "
        f"sweep's speeds, seeds 1-{args.seeds})\n",
        _nearest_table(studies["nees_by_nearest_node"]),
        f"\n### The speed sweep with the velocity prior carried along (seeds 1-{args.seeds})\n",
        _speed_prior_table(studies["speed_prior_study"]),
        f"\n### The speed sweep with each cell average of the grid update (seeds 1-{args.seeds})\n",
        _cell_average_table(studies["cell_average_study"]),
    ]
    reused = " (reused from an earlier `make results`: --reuse-sweeps)" if args.reuse_sweeps else ""
    for kind in SWEEPS:
        text += [
            f"\n### Sweep `{kind}` ({SWEEPS[kind][0]}){reused}\n",
            f"![{kind}](results/{kind}/sweep.png)\n",
            _sweep_table(kind, res / kind),
        ]
    doc = args.docs / "RESULTS.md"
    body = doc.read_text() if doc.exists() else f"# Results\n\n{START}\n{END}\n"
    if START not in body or END not in body:
        body = body.rstrip() + f"\n\n{START}\n{END}\n"
    pre, rest = body.split(START, 1)
    _, post = rest.split(END, 1)
    doc.write_text(pre + START + "\n" + "\n".join(text) + "\n" + END + post)
    print(
        f"make results: {total:.0f} s ({', '.join(f'{k} {v:.0f} s' for k, v in timings.items())})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

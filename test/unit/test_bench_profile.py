"""The bench's stage breakdown: shares of cumulative time and the rate without a stage."""

import cProfile
import pstats

from mstrack_world import bench

clock = [0.0]  # the profiler's clock: only the functions below advance it


def fuse_measurements() -> None:  # named like the stage it stands for
    clock[0] += 0.03


def best_step() -> None:
    clock[0] += 0.01


def _one_step() -> None:
    fuse_measurements()
    best_step()


def test_stage_shares_and_ceilings_follow_the_profile() -> None:
    profile = cProfile.Profile(lambda: clock[0])
    profile.enable()
    _one_step()
    profile.disable()
    lines = bench.profile_stages(pstats.Stats(profile), 1000.0)
    assert lines == [  # absent stages are left out
        "measurement update (fuse_measurements) 75% of the time: without it at most "
        "4,000 node-steps/s",
        "motion planner (best_step) 25% of the time: without it at most 1,333 node-steps/s",
    ]


def test_grid_work_counts_the_terms_and_puts_grid_loglik_back() -> None:
    """A short run of the grid-work section: it counts terms (the 100-node scene updates
    on some steps), derives its ceiling from them, and leaves the core as it found it."""
    from mstrack_node.core import estimation

    real = estimation.grid_loglik
    work = bench.bench_grid_work(steps=4)
    assert estimation.grid_loglik is real
    assert work["terms_per_node_step"] > 0 and work["largest_call_terms"] > 0
    per_term = min(work["numpy_ns_per_term_in_run"], work["numpy_ns_per_term_batched"])
    ceiling = 1e9 / (work["terms_per_node_step"] * per_term)
    assert abs(work["ceiling_node_steps_per_s"] - ceiling) <= 1e-3 * ceiling
    assert work["ns_per_term_for_target"] == round(1e3 / work["terms_per_node_step"], 2)


def test_crowd_runs_the_density_sweeps_densest_scene_under_all_active() -> None:
    """A short crowd section: every run has the densest scene's node count, and the rate
    is the node-steps of the batch over its stepping time."""
    from mstrack_world.scenario import load_scenario
    from mstrack_world.sweep import density_values

    densest = density_values(load_scenario(bench.CONFIG))[-1].overrides
    crowd = bench.bench_crowd(seeds=2, steps=3)
    assert crowd["nodes_per_run"] == densest["nodes"] == 100
    assert crowd["policy"] == "all-active" and crowd["seeds"] == 2 and crowd["steps"] == 3
    node_steps, wall = 2 * 3 * crowd["nodes_per_run"], crowd["wall_s"]  # wall to 1 ms
    assert node_steps / (wall + 6e-4) <= crowd["node_steps_per_s"] <= node_steps / (wall - 6e-4)
    assert crowd["cores"] >= 1

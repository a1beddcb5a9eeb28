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

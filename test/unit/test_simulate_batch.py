"""`reference_sim.simulate_batch`: runs stepped side by side have exactly the numbers they
have alone; what cannot share a batch is refused or stepped on its own."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mstrack_node.core.tracker import Neighbours, neighbours_from_reports
from mstrack_world.reference_sim import simulate, simulate_batch
from mstrack_world.scenario import load_scenario
from mstrack_world.sweep import Task, task_batches

CONFIGS = Path(__file__).resolve().parents[2] / "config"
TIMING = ("wall_s", "steps_per_s", "sim_batch")


def _assert_same_run(alone: tuple[dict, dict], batched: tuple[dict, dict], size: int) -> None:
    (s1, a1), (s2, a2) = alone, batched
    assert a1.keys() == a2.keys()
    for key in a1:
        np.testing.assert_array_equal(a1[key], a2[key], err_msg=key, strict=True)
    assert s1.keys() - {"sim_batch"} == s2.keys() - {"sim_batch"}
    for key in s1.keys() - set(TIMING):
        same_nan = isinstance(s1[key], float) and np.isnan(s1[key]) and np.isnan(s2[key])
        assert s1[key] == s2[key] or same_nan, key
    assert s2["sim_batch"] == size and "sim_batch" not in s1


def test_a_batch_of_point_target_runs_gives_each_run_its_own_numbers():
    """Three runs with other seeds, lengths, sensing noise and node counts (the world's
    choices; the nodes' parameters are shared), one of them with the lossy radio."""
    path = str(CONFIGS / "point_target.yaml")
    scenarios = [
        load_scenario(path, {"seed": 1, "steps": 30}),
        load_scenario(path, {"seed": 2, "steps": 18, "noise_var": 0.3, "nodes": 16}),
        load_scenario(path, {"seed": 3, "steps": 24, "drop_probability": 0.3}),
    ]
    batched = simulate_batch(scenarios)
    assert [a["t"].shape[0] for _, a in batched] == [30, 18, 24]
    for scenario, run in zip(scenarios, batched, strict=True):
        _assert_same_run(simulate(scenario), run, 3)


def test_a_batch_with_obstacles_and_the_fisher_planner_gives_each_run_its_own_numbers():
    scenarios = [
        load_scenario(str(CONFIGS / "point_obstacles.yaml"), {"seed": s, "steps": 25})
        for s in (1, 2)
    ]
    for scenario, run in zip(scenarios, simulate_batch(scenarios), strict=True):
        _assert_same_run(simulate(scenario), run, 2)
    path = str(CONFIGS / "point_target.yaml")
    fisher = [load_scenario(path, {"seed": s, "steps": 15, "policy": "fisher"}) for s in (4, 5)]
    for scenario, run in zip(fisher, simulate_batch(fisher), strict=True):
        _assert_same_run(simulate(scenario), run, 2)


def test_runs_with_other_node_parameters_cannot_share_a_batch():
    path = str(CONFIGS / "point_target.yaml")
    scenarios = [load_scenario(path, {"seed": 1}), load_scenario(path, {"max_speed": 2.0})]
    with pytest.raises(ValueError, match="other node parameters.*Scenario.tracker"):
        simulate_batch(scenarios)
    assert simulate_batch([]) == []


def test_neighbours_concatenate_pads_as_the_reports_do():
    """Concatenating a one-neighbour and a three-neighbour batch gives the narrow one the
    padding neighbours_from_reports gives it when a wider row shares its batch."""
    from mstrack_msgs_py.records import ReportColumns as C
    from mstrack_msgs_py.records import empty_reports

    reports = empty_reports(4)
    reports[:, C.ID] = np.arange(4)
    reports[:, [C.X, C.Y]] = [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [10.0, 10.0]]
    reports[:, C.NOISE_VAR] = 0.1
    pos = reports[:, [C.X, C.Y]]
    ids = reports[:, C.ID]
    wide = neighbours_from_reports(ids[[0, 1]], pos[[0, 1]], reports, 12.0)
    one = neighbours_from_reports(ids[[0]], pos[[0]], reports, 12.0)
    three = neighbours_from_reports(ids[[1]], pos[[1]], reports, 12.0)
    assert one.mask.shape[1] == 1 and three.mask.shape[1] == 3
    joined = Neighbours.concatenate([one, three])
    for name in Neighbours.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(joined, name), getattr(wide, name), err_msg=name)


def test_task_batches_keep_one_value_and_policy_and_share_the_work():
    """Three values (16, 25 and 9 nodes) x two policies x ten seeds: batches of one value
    and policy, sized by the worker count, the costliest (runs x nodes^2) first."""
    path = str(CONFIGS / "point_target.yaml")
    nodes = (16, 25, 9)
    tasks = [
        Task(i, path, {"nodes": nodes[value]}, value, policy, seed)
        for i, (value, policy, seed) in enumerate(
            (v, p, s) for v in range(3) for p in ("paper", "static") for s in range(1, 11)
        )
    ]
    for jobs, size in ((1, 10), (2, 8), (8, 2)):
        batches = task_batches(tasks, jobs, largest=15)
        assert max(len(b) for b in batches) == size
        assert sorted(t.index for b in batches for t in b) == list(range(len(tasks)))
        for b in batches:
            assert len({(t.value, t.policy) for t in b}) == 1
        cost = [len(b) * nodes[b[0].value] ** 2 for b in batches]
        assert cost == sorted(cost, reverse=True) and nodes[batches[0][0].value] == 25


@pytest.mark.parametrize("config", ["point_obstacles.yaml", "source_obstacles.yaml"])
def test_task_batches_run_obstacle_and_source_scenarios_one_by_one(config):
    tasks = [Task(i, str(CONFIGS / config), {}, 0, "paper", i + 1) for i in range(6)]
    assert [len(b) for b in task_batches(tasks, 1)] == [1] * 6

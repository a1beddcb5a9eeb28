"""Integration: the world's pacing with sensor nodes in one process. In real time
(`step_period_s` > 0) no step starts before its slot and the numbers are the lockstep's
when every node answers in time. In both modes a node that stops answering is left out and
one that answers again, however late, is waited for again, at most LATE_READMISSIONS
times in a row."""

from __future__ import annotations

import time

import numpy as np
import pytest
from helpers_in_process import (
    nodes_in_process,
    report_msg,
    spin_until_done,
)

from mstrack_world.reference_sim import simulate
from mstrack_world.scenario import ScenarioError, check_consistency, load_scenario
from mstrack_world.world_node import LATE_READMISSIONS

pytestmark = pytest.mark.integration

CONFIG = "config/point_target.yaml"
# in lockstep a silent node would hold every step up for this long: only the period ends it
LOCKSTEP_DEADLINE_S = 600.0


def _scenario(nodes: int, steps: int, period: float, deadline: float = LOCKSTEP_DEADLINE_S):
    return load_scenario(
        CONFIG,
        {"nodes": nodes, "steps": steps, "step_period_s": period, "step_deadline_s": deadline},
    )


def _spin_until(executor, done, guard: float) -> None:
    """Spin until `done()` or the steady-clock time `guard`."""
    while not done() and time.monotonic() < guard:
        executor.spin_once(timeout_sec=0.05)


def _started_steps(world) -> list[tuple[int, float]]:
    """Wrap the world's step start to note (step, steady time) of every start."""
    starts: list[tuple[int, float]] = []
    begin = world._begin_step

    def noting() -> None:
        starts.append((world.step, time.monotonic()))
        begin()

    world._begin_step = noting
    return starts


def test_real_time_steps_never_start_early_and_match_the_reference_simulator():
    nodes, steps, period = 9, 8, 1.0  # half a period is room for a loaded machine's pauses
    with nodes_in_process(_scenario(nodes, steps, period), nodes) as (world, _, executor, _):
        starts = _started_steps(world)
        assert spin_until_done(executor, world.done, guard_s=120.0), "the world did not finish"
        arrays = world.recorder.arrays()
        failed, origin = sorted(world.failed), world.pace_origin
    assert failed == [], "every node answers a 9-node step well within 0.5 s (half the period)"
    assert [k for k, _ in starts] == list(range(steps + 1))  # the steps and the final round
    # each step k >= 1 starts at or after its slot, origin + k periods, origin one period
    # before step 1 (1 ms for the clocks' grain); step 0 has the lockstep's deadline
    early = [
        (k, round(origin + k * period - t, 4))
        for k, t in starts
        if k >= 1 and t < origin + k * period - 1e-3
    ]
    assert early == [], f"steps started before their slots (step, seconds early): {early}"
    _, reference = simulate(_scenario(nodes, steps, period))
    assert arrays["active"].any(), "the target must be tracked for the comparison to mean something"
    np.testing.assert_array_equal(arrays["active"], reference["active"])
    for key in ("nodes", "moves", "node_estimate", "estimate", "det_p"):
        np.testing.assert_allclose(arrays[key], reference[key], rtol=0, atol=1e-9, err_msg=key)


@pytest.mark.parametrize(
    ("period", "deadline"),
    [(1.0, LOCKSTEP_DEADLINE_S), (0.0, 1.0)],
    ids=["real time, half a period", "lockstep, the deadline"],
)
def test_a_node_that_stops_answering_is_left_behind_and_taken_back(period, deadline):
    # the answering nodes must never be late: half a period or a deadline of 0.5-1 s
    # leaves room for a loaded machine's pauses (0.15-0.3 s did not always)
    nodes, steps = 4, 20
    scenario = _scenario(nodes, steps, period, deadline)
    with nodes_in_process(scenario, nodes, max_nodes=nodes) as (world, sensors, executor, _):
        guard = time.monotonic() + 120.0
        _spin_until(executor, lambda: world.step >= 4, guard)
        executor.remove_node(sensors[3])  # node 3 stops answering for 6 steps
        _spin_until(executor, lambda: world.step >= 10, guard)
        paused_until = world.step
        executor.add_node(sensors[3])
        assert spin_until_done(executor, world.done, guard_s=120.0), "the world did not finish"
        arrays = world.recorder.arrays()
        failed, rejoined = sorted(world.failed), sorted(world.rejoined)
    assert paused_until >= 10, "the world waited for the silent node"
    # the resumed node's first reports are late (its backlog first) and never win the race
    # with the others' on this executor: only the late report takes it back
    assert failed == [3] and rejoined == [3]
    alive = arrays["alive"]
    assert alive.shape == (steps, nodes)
    assert alive[:, :3].all(), "the nodes that answered were never left out"
    assert not alive[5:10, 3].any(), "node 3 is left out while it is silent"
    assert alive[-5:, 3].all(), "node 3 takes part again once it answers"


def _node_1_silent_from_step_3(world, sensors, executor, guard_s: float) -> float:
    """Spin to step 3, then take node 1 off the executor (it answers no more but for what
    the test sends for it); the steady-clock guard of the test."""
    guard = time.monotonic() + guard_s
    _spin_until(executor, lambda: world.step >= 3, guard)
    executor.remove_node(sensors[1])
    return guard


def test_a_node_late_every_step_is_taken_back_only_late_readmissions_times_in_a_row():
    nodes = 2
    scenario = _scenario(nodes, 40, 0.0, deadline=1.0)  # node 0 is never late
    with nodes_in_process(scenario, nodes, max_nodes=nodes) as (world, sensors, executor, _):
        guard = _node_1_silent_from_step_3(world, sensors, executor, 120.0)
        taken_back = []
        for _ in range(LATE_READMISSIONS + 2):
            # the next step that closes without node 1: its report of it comes after the close
            step = world.step
            _spin_until(executor, lambda s=step: world.step > s and world.phase == "cmds", guard)
            assert 1 in world.failed and 1 not in world.reports
            world._on_uplink(report_msg(1, world.step, world.world.positions[1]))
            taken_back.append(bool(world.ready[1]))
        late = world.dropped["report after its step's reports closed"]
    assert taken_back == [True] * LATE_READMISSIONS + [False, False]
    assert late == LATE_READMISSIONS + 2, "every late report is still counted"


def test_a_period_too_short_for_a_round_of_messages_is_refused():
    with pytest.raises(ScenarioError, match=r"step_period_s: 0\.001 s .* at least 0\.01 s"):
        check_consistency(load_scenario(CONFIG, {"step_period_s": 0.001}))


def test_in_real_time_a_late_report_while_the_step_waits_for_its_slot_takes_the_node_back():
    # the step's controls are all in long before the next slot: a report of that step which
    # comes after them is still late for the step (not of another step) and takes the node back
    nodes, period = 2, 0.4
    scenario = _scenario(nodes, 40, period)
    with nodes_in_process(scenario, nodes, max_nodes=nodes) as (world, sensors, executor, _):
        guard = _node_1_silent_from_step_3(world, sensors, executor, 60.0)
        _spin_until(executor, lambda: 1 in world.failed and world.phase == "paced", guard)
        assert world.phase == "paced" and not world.ready[1]
        ended = world.step - 1  # the step just done; the next waits for its slot
        world._on_uplink(report_msg(1, ended, world.pending[2][1]))
        taken_back, dropped = bool(world.ready[1]), dict(world.dropped)
    assert taken_back, "the late report of the step just done takes node 1 back"
    assert dropped == {"report after its step's reports closed": 1}


def test_a_late_report_of_the_final_round_takes_nobody_back():
    # after the final round there is no step to wait for the node in: it did not rejoin
    nodes = 2
    scenario = _scenario(nodes, 4, 0.0, deadline=1.0)
    with nodes_in_process(scenario, nodes, max_nodes=nodes) as (world, sensors, executor, _):
        guard = _node_1_silent_from_step_3(world, sensors, executor, 60.0)
        _spin_until(executor, lambda: world.phase in ("draining", "done"), guard)
        assert world.step == 4 and 1 in world.failed
        world._on_uplink(report_msg(1, world.step, world.world.positions[1]))
        rejoined, dropped = sorted(world.rejoined), dict(world.dropped)
    assert rejoined == []
    assert dropped == {"report after its step's reports closed": 1}


def test_a_period_too_short_for_the_rounds_is_overrun_with_no_node_failed(capfd):
    """Sensor nodes that take 40 ms to answer an observation (a loaded machine) and a period
    of 20 ms: no report could come within half a period, and every healthy node was counted
    failed. The steps overrun their period instead (the lockstep's deadline), no node fails,
    and the summary says how many steps overran and the least period they needed."""
    nodes, steps, period, answer_s = 3, 6, 0.02, 0.04
    scenario = _scenario(nodes, steps, period, deadline=5.0)
    with nodes_in_process(scenario, nodes, max_nodes=nodes) as (world, sensors, executor, _):
        for sensor in sensors:
            answer = sensor.obs_sub.callback

            def slow(msg, answer=answer) -> None:
                time.sleep(answer_s)
                answer(msg)

            sensor.obs_sub.callback = slow
        assert spin_until_done(executor, world.done, guard_s=120.0), "the world did not finish"
        failed = sorted(world.failed)
        assert failed == [], "a node slow by the machine's load, not dead, was counted failed"
        figures = world._real_time_figures()
    assert figures["overrun_steps"] == steps - 1  # step 0 has the lockstep's deadline anyway
    assert figures["least_period_all_s"] >= 2 * answer_s  # reports by half the period
    err = capfd.readouterr().err
    assert "real time not kept: 5 of the 5 steps after step 0 overran step_period_s 0.02 s" in err

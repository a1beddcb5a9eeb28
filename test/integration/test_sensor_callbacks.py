"""Integration: one sensor node's callbacks fed forged messages directly (no DDS timing):
an observation of a future step that the world's clock vouches for still has to respect the
speed limit, and a neighbour's estimate that no filter can take is dropped and counted
without touching the node's track."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
import rclpy
from helpers_in_process import sensor_node
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.time import Time

from mstrack_msgs_py import wire
from mstrack_msgs_py.records import ObservationColumns as Obs
from mstrack_msgs_py.records import ReportColumns as Rep
from mstrack_node.core.tracker import compose_reports
from mstrack_world.scenario import load_scenario

pytestmark = pytest.mark.integration

HOME = (10.0, 10.0)


def _lone_node(**extra) -> Iterator:
    """Sensor node 0 of point_target.yaml on its own context, on simulated time, its reports
    sent nowhere; destroyed afterwards."""
    scenario = load_scenario("config/point_target.yaml")
    context = Context()
    rclpy.init(context=context)
    n = sensor_node(scenario, context, 0, max_nodes=25, **extra)
    try:
        n.set_parameters([Parameter("use_sim_time", value=True)])
        n.uplink.publish = lambda msg: None
        # the world's parameters, which are the node's own: it takes the world's observations
        n._on_world_parameters(wire.world_parameters_msg(n.shared, "/world", Time().to_msg()))
        yield n
    finally:
        n.destroy_node()
        rclpy.shutdown(context=context)


node = pytest.fixture(name="node")(_lone_node)
scanning_node = lone_node = contextmanager(_lone_node)


def _observation(step: int, xy=HOME, detected: float = 1.0) -> np.ndarray:
    row = np.zeros(Obs.WIDTH)
    columns = [Obs.STEP, Obs.X, Obs.Y, Obs.DETECTED, Obs.Z, Obs.NOISE_VAR]
    row[columns] = (step, *xy, detected, 5.0, 0.1)
    return row


def _take_step(node, step: int, neighbours: list[np.ndarray] = ()) -> None:
    """The world's clock and observation of `step`, then the bundle with the node's report."""
    node.get_clock().set_ros_time_override(Time(seconds=step * node.params.dt))
    node._on_observation(wire.observation_msg(_observation(step)))
    own = compose_reports(node.ids, node.pending[None, :], node.state)
    node._on_downlink(wire.reports_msg(np.vstack([own, *neighbours])))


def test_a_clock_vouched_future_observation_must_respect_the_speed_limit(node):
    _take_step(node, 0)
    node.get_clock().set_ros_time_override(Time(seconds=1 * node.params.dt))
    node._on_observation(wire.observation_msg(_observation(2, (60.0, 10.0))))  # 50 m away
    assert node.dropped["observation jumps beyond the speed limit"] == 1
    for k in (1, 2, 3):
        _take_step(node, k)
    assert node.steps_done == 4 and node.last_step == 3
    # a step the node missed widens the reach: two steps of max_speed are fine
    reach = 2 * node.params.max_speed * node.params.dt
    node.get_clock().set_ros_time_override(Time(seconds=5 * node.params.dt))
    node._on_observation(wire.observation_msg(_observation(5, (HOME[0] + 0.9 * reach, HOME[1]))))
    assert node.last_step == 5 and sum(node.dropped.values()) == 1


@pytest.mark.parametrize(
    "cov",
    [np.zeros((4, 4)), -np.eye(4), 1e300 * np.eye(4), 1e-300 * np.eye(4), np.diag([1, -1, 1, 1.0])],
    ids=["zero", "negative", "huge", "tiny", "indefinite"],
)
def test_a_neighbour_estimate_no_filter_can_take_is_dropped(node, cov):
    forged = compose_reports(np.array([1]), _observation(0, (35.0, 10.0))[None, :], node.state)[0]
    forged[Rep.ACTIVE] = 1.0
    forged[Rep.MEAN] = [20.0, 12.0, 0.0, 0.0]
    forged[Rep.COV] = np.asarray(cov, float).reshape(-1)
    _take_step(node, 0, [forged])
    assert node.dropped["invalid report rows"] == 1
    _take_step(node, 1)
    assert node.steps_done == 2
    assert np.isfinite(node.state.mean).all() and np.isfinite(node.state.cov).all()


@pytest.mark.parametrize(
    ("z", "noise_var", "update"),
    [(1e300, 0.1, "grid"), (-1e160, 0.1, "grid"), (1e20, 1e-300, "iekf")],
    ids=["huge", "huge-negative", "tiny-variance"],
)
def test_a_neighbour_measurement_no_filter_can_take_is_dropped(z, noise_var, update):
    """An active neighbour's detection with a measurement beyond what a filter's arithmetic
    takes is dropped and counted: it used to turn the node's track into NaN for good, and
    the node's own reports were invalid from then on."""
    with lone_node(measurement_update=update) as n:
        for k in range(3):
            _take_step(n, k)
        forged = compose_reports(np.array([1]), _observation(3, (12.0, 10.0))[None, :], n.state)
        forged[0, [Rep.Z, Rep.NOISE_VAR, Rep.ACTIVE]] = z, noise_var, 1.0
        forged[0, Rep.MEAN] = [15.0, 12.0, 0.0, 0.0]
        forged[0, Rep.COV] = np.eye(4).reshape(-1)
        with np.errstate(all="ignore"):  # the old code's overflow is not what is tested
            _take_step(n, 3, [forged[0]])
            for k in range(4, 8):
                _take_step(n, k)
        assert n.dropped["invalid report rows"] == 1
        assert n.steps_done == 8
        assert np.isfinite(n.state.mean).all() and np.isfinite(n.state.cov).all()


def test_an_observation_with_a_measurement_no_filter_can_take_is_dropped(node):
    """The node's own observation meets the bounds of the reports it turns into."""
    _take_step(node, 0)
    node.get_clock().set_ros_time_override(Time(seconds=1 * node.params.dt))
    for z, noise_var in ((1e300, 0.1), (5.0, 1e-300), (5.0, 1e300)):
        row = _observation(1)
        row[[Obs.Z, Obs.NOISE_VAR]] = z, noise_var
        node._on_observation(wire.observation_msg(row))
    assert node.dropped["invalid observation"] == 3 and node.pending is None
    _take_step(node, 1)
    assert node.steps_done == 2


def test_scans_of_far_future_steps_and_second_scans_are_dropped():
    """A node with a range sensor keeps at most one scan a step, and none of a step beyond
    the next one (a flood of future-stamped scans used to be held forever)."""
    with scanning_node(range_sensor=True) as n:
        beams = 64
        da = float(np.float32(2 * np.pi / beams))

        def scan(step: int, r: float = 5.0):
            return wire.scan_msg(0, step, n.params.dt, np.full(beams, r), -np.pi, da, 10.0)

        n._on_scan(scan(0))
        _take_step(n, 0)
        assert n.steps_done == 1 and not n.scans
        n.get_clock().set_ros_time_override(Time(seconds=1 * n.params.dt))
        n._on_scan(scan(1))
        n._on_scan(scan(1, 2.0))
        for k in range(3, 2003):
            n._on_scan(scan(k))
        assert n.dropped["duplicate scan"] == 1 and n.dropped["scan of a future step"] == 2000
        assert list(n.scans) == [1] and n.scans[1].ranges[0, 0] == 5.0
        _take_step(n, 1)
        assert n.steps_done == 2


def test_diagnostics_are_stamped_with_the_nodes_clock(node):
    """Tools that list diagnostics (rqt_robot_monitor, Foxglove) order them by stamp."""
    sent = []
    node.diagnostics.publish = sent.append
    node.get_clock().set_ros_time_override(Time(seconds=7.0))
    node._publish_diagnostics(final=True)
    (msg,) = sent
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (7, 0)


def test_a_scan_from_inside_an_obstacle_keeps_its_exits_and_forged_ones_are_dropped():
    """The exits ride in the intensities (WIRE.md): kept with the scan for the node core;
    intensities of the wrong length make the scan malformed."""
    with scanning_node(range_sensor=True) as n:
        beams = 64
        da = float(np.float32(2 * np.pi / beams))
        exits = np.linspace(0.5, 2.0, beams)
        forged = wire.scan_msg(0, 0, n.params.dt, np.zeros(beams), -np.pi, da, 10.0, exits[:9])
        n._on_scan(forged)
        assert n.dropped["malformed scan"] == 1 and not n.scans
        n._on_scan(wire.scan_msg(0, 0, n.params.dt, np.zeros(beams), -np.pi, da, 10.0, exits))
        np.testing.assert_array_equal(n.scans[0].exits[0], exits.astype(np.float32))
        n._on_scan(wire.scan_msg(0, 1, n.params.dt, np.full(beams, 5.0), -np.pi, da, 10.0))
        assert n.scans[1].exits is None


def test_world_parameters_that_differ_stop_the_node_taking_observations_until_they_agree(node):
    """A world whose shared parameters are not the node's is declined (observations dropped
    and counted); a malformed parameters message changes nothing; a world started again with
    the node's parameters is taken part in."""
    _take_step(node, 0)
    other = {**node.shared, "sensing_radius": 20.0}
    node._on_world_parameters(wire.world_parameters_msg(other, "/world", Time().to_msg()))
    assert node.world_differences == [("sensing_radius", 25.0, 20.0)]
    node.get_clock().set_ros_time_override(Time(seconds=1 * node.params.dt))
    node._on_observation(wire.observation_msg(_observation(1)))
    assert node.last_step == 0  # not taken
    assert node.dropped["observation of a world with other parameters"] == 1
    malformed = wire.world_parameters_msg(node.shared, "/world", Time().to_msg())
    malformed.new_parameters.append(malformed.new_parameters[1])
    node._on_world_parameters(malformed)
    assert node.dropped["malformed world parameters"] == 1 and node.world_differences
    node._on_world_parameters(wire.world_parameters_msg(node.shared, "/world", Time().to_msg()))
    assert node.world_differences == []
    _take_step(node, 1)
    assert node.steps_done == 2

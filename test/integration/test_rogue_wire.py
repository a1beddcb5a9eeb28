"""Integration: a rogue publisher on every topic of the run; the world and the sensor nodes
drop and count its messages, collect the counts in the summary, and the run is exactly the
reference simulator's (nothing crashed, nothing moved because of the rogue)."""

from __future__ import annotations

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TwistStamped
from helpers_in_process import sensor_node, shut_down, spin_until_all_done, world_node
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64MultiArray

from mstrack_msgs_py import wire
from mstrack_msgs_py.records import ObservationColumns as Obs
from mstrack_msgs_py.records import ReportColumns as Rep
from mstrack_msgs_py.records import empty_reports
from mstrack_node.sensor_node import spin_until
from mstrack_world.reference_sim import simulate
from mstrack_world.scenario import load_scenario

pytestmark = pytest.mark.integration

NODES = 9
STEPS = 30
# ten nodes share one executor with the rogue: the config's 2 s deadline is for one node a
# process, and a node left out of a step on a loaded machine changes the arrays compared
OVERRIDES = {"nodes": NODES, "steps": STEPS, "step_deadline_s": 30.0}


def _observation(step: float, x: float = 35.0, y: float = 35.0) -> Float64MultiArray:
    row = np.zeros(Obs.WIDTH)
    row[[Obs.STEP, Obs.X, Obs.Y, Obs.NOISE_VAR]] = step, x, y, 0.1
    return wire.observation_msg(row)


def _report(
    node_id: float, step: float, x: float = 35.0, y: float = 35.0, z: float = 0.0
) -> Float64MultiArray:
    row = empty_reports(1)
    row[0, [Rep.ID, Rep.STEP, Rep.X, Rep.Y, Rep.Z, Rep.NOISE_VAR]] = node_id, step, x, y, z, 0.1
    return wire.reports_msg(row)


def _cmd(step: int, frame: str = wire.FIXED_FRAME, vx: float = 1.0) -> TwistStamped:
    msg = wire.cmd_msg(max(step, 0), 1.0, np.array([vx, 0.0]))
    msg.header.frame_id = frame
    return msg


# kind -> (topic kind, message factory of the current step k, who counts, expected reason)
ROGUES = {
    "nan_observation": ("obs", lambda k: _observation(k + 1, np.nan, 1.0), "sensor", "non-finite"),
    "inf_observation": ("obs", lambda k: _observation(k + 1, np.inf, 1.0), "sensor", "non-finite"),
    "observation_outside_field": ("obs", lambda k: _observation(k + 1, 500.0), "sensor", "outside"),
    "stale_observation": ("obs", lambda k: _observation(0), "sensor", "stale observation"),
    "future_observation": ("obs", lambda k: _observation(k + 1000), "sensor", "future step"),
    "huge_observation": (
        "obs",
        lambda k: wire.rows_to_msg(np.zeros((5000, Obs.WIDTH)), "x"),
        "sensor",
        "malformed observation",
    ),
    "nan_downlink": (
        "down",
        lambda k: wire.reports_msg(np.full((3, Rep.WIDTH), np.nan)),
        "sensor",
        "invalid report rows",
    ),
    "unknown_id_downlink": ("down", lambda k: _report(50, k), "sensor", "unknown node id"),
    "stale_downlink": ("down", lambda k: _report(1, k - 3), "sensor", "another step"),
    "huge_downlink": (
        "down",
        lambda k: wire.reports_msg(empty_reports(20_000)),
        "sensor",
        "malformed downlink",
    ),
    "nan_uplink": ("up", lambda k: _report(2, k, np.nan, 1.0), "world", "invalid report"),
    "huge_measurement_uplink": ("up", lambda k: _report(2, k, z=1e300), "world", "invalid report"),
    "unknown_id_uplink": ("up", lambda k: _report(99, k), "world", "unknown node id"),
    "future_uplink": ("up", lambda k: _report(2, k + 7), "world", "another step"),
    "forged_position_uplink": ("up", lambda k: _report(2, k, 1.0, 1.0), "world", "differs"),
    "wrong_frame_cmd": ("cmd", lambda k: _cmd(k, frame="odom"), "world", "invalid control"),
    "nan_cmd": ("cmd", lambda k: _cmd(k, vx=np.inf), "world", "invalid control"),
    "stale_cmd": ("cmd", lambda k: _cmd(k - 4), "world", "another step"),
    "future_cmd": ("cmd", lambda k: _cmd(k + 4), "world", "another step"),
    "bad_diagnostics": (
        "diag",
        lambda k: DiagnosticArray(
            status=[DiagnosticStatus(hardware_id="77", values=[KeyValue(key="x", value="-1")])]
        ),
        "world",
        "malformed diagnostics",
    ),
}


def _run_with_rogue(kind: str):
    topic_kind, make, _, _ = ROGUES[kind]
    scenario = load_scenario("config/point_target.yaml", OVERRIDES)
    context = Context()
    rclpy.init(context=context)
    executor = None
    try:
        world = world_node(scenario, context)
        sensors = [sensor_node(scenario, context, i, max_nodes=NODES) for i in range(NODES)]
        rogue = rclpy.create_node("rogue", context=context)
        clock = {"k": -1}
        topic, msg_type = {
            "obs": (wire.observation_topic(4), Float64MultiArray),
            "down": (wire.DOWNLINK_TOPIC, Float64MultiArray),
            "up": (wire.UPLINK_TOPIC, Float64MultiArray),
            "cmd": (wire.cmd_topic(3), TwistStamped),
            "diag": (wire.DIAGNOSTICS_TOPIC, DiagnosticArray),
        }[topic_kind]
        qos = wire.UPLINK_QOS if topic_kind in ("up", "diag") else wire.LOCKSTEP_QOS
        pub = rogue.create_publisher(msg_type, topic, qos)

        def strike() -> None:
            # A forged observation that a node has not yet had one of cannot be told from
            # the world's (no authentication on the wire): the rogue starts with step 2.
            if clock["k"] >= 2:
                pub.publish(make(clock["k"]))

        def on_clock(msg: ClockMsg) -> None:
            clock["k"] = wire.time_to_step(msg.clock, 1.0)
            strike()  # right after /clock: in the middle of the step's report phase

        rogue.create_subscription(ClockMsg, wire.CLOCK_TOPIC, on_clock, 10)
        # 10 a second besides the strike after every /clock: a faster flood can push a real
        # message out of a 10-deep history when the one executor lags (WIRE.md, "Not
        # covered"), which test_lockstep_executors.py met on a slow machine
        rogue.create_timer(0.1, strike)
        executor = EventsExecutor(context=context)
        for node in (world, *sensors, rogue):
            executor.add_node(node)
        spin_until(executor, world.done, context=context)
        assert world.done.done(), "the world did not finish"
        # until the end-of-run message has reached every sensor (asserted below)
        spin_until_all_done(executor, [s.done for s in sensors], 30.0)
        finished = [s.done.done() for s in sensors]
        sensor_drops = {s.node_id: dict(s.dropped) for s in sensors}
        arrays = world.recorder.arrays()
        collected = world.sensor_drop_totals()
        world_drops = dict(world.dropped)
        return arrays, finished, sensor_drops, collected, world_drops
    finally:
        shut_down(executor)  # a failed test's nodes too: see shut_down
        rclpy.shutdown(context=context)


@pytest.fixture(scope="module")
def reference():
    return simulate(load_scenario("config/point_target.yaml", OVERRIDES))[1]


@pytest.mark.parametrize("kind", sorted(ROGUES))
def test_rogue_messages_are_dropped_counted_and_change_nothing(kind, reference):
    """Each kind of rogue message is dropped and counted by its receiver (the sensor nodes'
    counts reach the world through /mstrack/diagnostics), and the run equals `mstrack sim`."""
    _, _, who, reason = ROGUES[kind]
    arrays, finished, sensor_drops, collected, world_drops = _run_with_rogue(kind)
    assert all(finished), "every sensor node hears the end of the run"
    if who == "sensor":
        own = {k: v for d in sensor_drops.values() for k, v in d.items() if reason in k}
        assert own, f"no sensor node counted '{reason}': {sensor_drops}"
        assert any(reason in k and v > 0 for k, v in collected.items()), collected
    else:
        assert any(reason in k for k in world_drops), world_drops
    np.testing.assert_array_equal(arrays["active"], reference["active"])
    for key in ("nodes", "moves", "node_estimate"):
        np.testing.assert_allclose(arrays[key], reference[key], rtol=0, atol=1e-9, err_msg=key)

"""The sensor node: one mobile sensor of the network as an rclpy node.

It hears its own observation from the world and the radio downlink, keeps only reports
from nodes within r_c, runs the core's `node_step` with a batch of one, and publishes its
report (radio uplink) and its control input. Topics and fields: mstrack_msgs_py/WIRE.md.
"""

from __future__ import annotations

import os
import sys
from collections import Counter

import numpy as np
import rclpy
from geometry_msgs.msg import TwistStamped
from rclpy.clock import Clock, ClockType
from rclpy.context import Context
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import Float64MultiArray

from mstrack_msgs_py import wire
from mstrack_msgs_py.records import ObservationColumns as Obs
from mstrack_msgs_py.records import ReportColumns as Rep
from mstrack_msgs_py.records import validate_reports
from mstrack_node.core.tracker import NodeState, compose_reports, neighbours_from_reports, node_step
from mstrack_node.parameters import SHARED_PARAMETERS, ParamSpec, tracker_params
from mstrack_node.ros_parameters import ParameterError, declare_parameters

NODE_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "node_id", int, -1, 0, 100_000, "this node's id; its topics are /mstrack/sensor_<id>/..."
    ),
    ParamSpec("max_nodes", int, 10_000, 1, 1_000_000, "largest radio bundle accepted (rows)"),
    ParamSpec(
        "exit_at_end",
        bool,
        True,
        description="shut down when the world announces the end of the run",
    ),
    ParamSpec(
        "hello_period_s", float, 0.2, 0.01, 10.0, "wall-clock period of the ready announcement (s)"
    ),
)


class SensorNode(Node):
    """One sensor node; see the module docstring."""

    def __init__(self, node_id: int | None = None, **kwargs) -> None:
        """`node_id` names the node before its parameters are read; the `node_id` parameter,
        when given, takes precedence (as with `ros2 run ... -p node_id:=N`)."""
        fallback = node_id if node_id is not None else _node_id_from_argv(sys.argv)
        super().__init__(wire.sensor_node_name(max(fallback, 0)), **kwargs)
        shared = declare_parameters(self, SHARED_PARAMETERS)
        own = declare_parameters(self, NODE_PARAMETERS)
        self.node_id = int(own["node_id"]) if own["node_id"] >= 0 else fallback
        if self.node_id < 0:
            raise ParameterError(
                "parameter 'node_id' is required; allowed: an integer in [0, 100000]"
            )
        self.params = tracker_params(shared)
        self.max_nodes = int(own["max_nodes"])
        self.exit_at_end = bool(own["exit_at_end"])
        self.ids = np.array([float(self.node_id)])
        self.state = NodeState.initial(1)
        self.pending: np.ndarray | None = None  # observation row waiting for its downlink
        self.last_step = -1
        self.done = Future()  # completed when the world announces the end of the run
        self.dropped: Counter[str] = Counter()
        self.steps_done = 0

        self.uplink = self.create_publisher(Float64MultiArray, wire.UPLINK_TOPIC, wire.UPLINK_QOS)
        self.cmd = self.create_publisher(
            TwistStamped, wire.cmd_topic(self.node_id), wire.LOCKSTEP_QOS
        )
        self.create_subscription(
            Float64MultiArray,
            wire.observation_topic(self.node_id),
            self._on_observation,
            wire.LOCKSTEP_QOS,
        )
        self.create_subscription(
            Float64MultiArray, wire.DOWNLINK_TOPIC, self._on_downlink, wire.LOCKSTEP_QOS
        )
        self._hello = self.create_timer(
            own["hello_period_s"], self._say_hello, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )

    def _drop(self, reason: str, detail: str = "") -> None:
        self.dropped[reason] += 1
        self.get_logger().warn(
            f"dropped a message ({reason}{': ' + detail if detail else ''}); "
            f"dropped so far: {dict(self.dropped)}",
            throttle_duration_sec=5.0,
        )

    def _say_hello(self) -> None:
        """Announce readiness until the first observation arrives."""
        if self.last_step >= 0:
            self._hello.cancel()
            return
        row = compose_reports(self.ids, np.zeros((1, Obs.WIDTH)), self.state)
        row[0, Rep.STEP] = wire.HELLO_STEP
        row[0, Rep.NOISE_VAR] = 1.0
        self.uplink.publish(wire.reports_msg(row))

    def _on_observation(self, msg: Float64MultiArray) -> None:
        try:
            row = wire.observation_from_msg(msg)
        except wire.WireError as exc:
            self._drop("malformed observation", str(exc))
            return
        if not np.all(np.isfinite(row)):
            self._drop("non-finite observation")
            return
        step = row[Obs.STEP]
        if step == wire.END_OF_RUN_STEP:
            if self.exit_at_end and not self.done.done():
                self.done.set_result(self.steps_done)
            return
        if (
            step != np.floor(step)
            or step <= self.last_step
            or row[Obs.DETECTED] not in (0.0, 1.0)
            or row[Obs.NOISE_VAR] <= 0
        ):
            self._drop("stale or invalid observation", f"step {step}, last {self.last_step}")
            return
        self.last_step = int(step)
        self.pending = row
        self.uplink.publish(wire.reports_msg(compose_reports(self.ids, row[None, :], self.state)))

    def _on_downlink(self, msg: Float64MultiArray) -> None:
        if self.pending is None:
            return  # a bundle for a step this node did not observe
        try:
            rows = wire.reports_from_msg(msg, self.max_nodes)
        except wire.WireError as exc:
            self._drop("malformed downlink", str(exc))
            return
        rows, bad = validate_reports(rows, self.max_nodes)
        if bad:
            self._drop("invalid report rows", f"{bad} rows")
        step = self.pending[Obs.STEP]
        rows = rows[rows[:, Rep.STEP] == step]
        if not np.any(rows[:, Rep.ID] == self.node_id):
            return  # not this step's bundle (stale or future): wait for the right one
        obs = self.pending[None, :]
        self.pending = None
        nbrs = neighbours_from_reports(
            self.ids, obs[:, Obs.X : Obs.Y + 1], rows, self.params.comm_radius
        )
        self.state, u = node_step(self.params, self.ids, obs, self.state, nbrs)
        self.cmd.publish(wire.cmd_msg(int(step), self.params.dt, u[0]))
        self.steps_done += 1


def _node_id_from_argv(argv: list[str]) -> int:
    """node_id from `-p node_id:=N` on the command line, so that the node can be named."""
    for arg in argv:
        if arg.startswith("node_id:="):
            try:
                return int(arg.split(":=", 1)[1])
            except ValueError:
                break
    return -1


def main(args: list[str] | None = None) -> int:
    """Entry point of `ros2 run mstrack_node sensor_node`."""
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = SensorNode()
        executor = make_executor()
        executor.add_node(node)
        spin_until(executor, node.done)
    except ParameterError as exc:
        print(f"sensor_node: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


def spin_until(executor: Executor, future: Future, context: Context | None = None) -> None:
    """Spin until `future` completes or the context shuts down (SIGINT, SIGTERM).

    In slices of 0.5 s: rclpy 7.1.6's EventsExecutor.spin_until_future_complete without a
    timeout blocks without running any callback.
    """
    while not future.done() and rclpy.ok(context=context):
        executor.spin_until_future_complete(future, timeout_sec=0.5)


def make_executor() -> Executor:
    """The executor of a node process: the EventsExecutor (several times the throughput of
    the SingleThreadedExecutor), or the latter with MSTRACK_EXECUTOR=single."""
    if os.environ.get("MSTRACK_EXECUTOR", "events") == "single":
        return SingleThreadedExecutor()
    from rclpy.experimental import EventsExecutor

    return EventsExecutor()


if __name__ == "__main__":
    sys.exit(main())

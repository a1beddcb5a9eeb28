"""The world node: simulates target, sensing and kinematics, publishes /clock, plays the
radio channel, and runs the lockstep (mstrack_msgs_py/WIRE.md).

Each step k: publish /clock and every node's observation; wait for the reports of all live
nodes (or the deadline) and publish them as one downlink bundle; wait for their control
inputs (or the deadline); with policy `fisher`, replace the active nodes' controls by the
centralized plan computed from the step's reports (core/planner.py); integrate and step
again. A node that misses a deadline is no
longer waited for until it reports again, so a dead node never stalls the world.
"""

from __future__ import annotations

import sys
import time
from collections import Counter

import numpy as np
import rclpy
from geometry_msgs.msg import TwistStamped
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64MultiArray

from mstrack_msgs_py import wire
from mstrack_msgs_py.records import ObservationColumns as Obs
from mstrack_msgs_py.records import ReportColumns as Rep
from mstrack_msgs_py.records import validate_reports
from mstrack_node.core.tracker import NodeState
from mstrack_node.parameters import SHARED_PARAMETERS, ParamSpec
from mstrack_node.ros_parameters import ParameterError, declare_parameters
from mstrack_node.sensor_node import make_executor, spin_until
from mstrack_world.core.planner import apply_plan, fisher_plan
from mstrack_world.core.scene import Scene
from mstrack_world.core.world import World
from mstrack_world.run_record import RunRecorder, summarize, write_run
from mstrack_world.scenario import WORLD_PARAMETERS, Scenario, ScenarioError, check_consistency
from mstrack_world.visualization import WorldVisualization

WORLD_NODE_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "output_dir", str, "", description="where summary.json and run.npz go; empty: nowhere"
    ),
    ParamSpec("scenario_name", str, "", description="scenario path recorded in summary.json"),
    ParamSpec("progress", bool, False, description="print 'progress k K' lines on stdout"),
    ParamSpec(
        "visualization",
        bool,
        True,
        description="publish markers, the estimate and the target each step (WIRE.md)",
    ),
    ParamSpec(
        "visualization_per_node",
        bool,
        False,
        description="also publish every active node's estimate on its own topic",
    ),
    ParamSpec(
        "observers",
        int,
        0,
        0,
        16,
        "passive subscribers (recorder, Foxglove bridge) that must subscribe to every topic "
        "of the run before step 0",
    ),
)


class WorldNode(Node):
    """The world; see the module docstring."""

    def __init__(self, **kwargs) -> None:
        super().__init__(wire.WORLD_NODE_NAME, **kwargs)
        shared = declare_parameters(self, SHARED_PARAMETERS)
        world = declare_parameters(self, WORLD_PARAMETERS)
        own = declare_parameters(self, WORLD_NODE_PARAMETERS)
        self.scenario = Scenario(path=own["scenario_name"], shared=shared, world=world)
        try:
            check_consistency(self.scenario)
        except ScenarioError as exc:
            raise ParameterError(str(exc)) from None
        self.tracker = self.scenario.tracker
        self.output_dir = own["output_dir"]
        self.progress = own["progress"]
        self.observers = int(own["observers"])
        self.dt = float(shared["dt"])
        self.steps = int(world["steps"])
        self.deadline_s = float(world["step_deadline_s"])
        self.startup_timeout_s = float(world["startup_timeout_s"])
        self.world = World(self.scenario.world_params, self.scenario.initial_positions())
        self.n = self.world.positions.shape[0]
        self.recorder = RunRecorder(self.n)
        self.done = Future()
        self.dropped: Counter[str] = Counter()
        self.ready = np.zeros(self.n, bool)  # said hello (or reported) since it last missed a step
        self.live = np.zeros(self.n, bool)
        self.failed: set[int] = set()
        self.step = 0
        self.phase = "startup"
        self.phase_deadline = time.monotonic() + self.startup_timeout_s
        self.reports: dict[int, np.ndarray] = {}
        self.controls: dict[int, np.ndarray] = {}
        self.pending: tuple | None = None  # step k-1 waiting for the reports of step k
        self.wall_start = 0.0

        self.clock_pub = self.create_publisher(ClockMsg, wire.CLOCK_TOPIC, 10)
        self.downlink = self.create_publisher(
            Float64MultiArray, wire.DOWNLINK_TOPIC, wire.LOCKSTEP_QOS
        )
        self.obs_pubs = [
            self.create_publisher(Float64MultiArray, wire.observation_topic(i), wire.LOCKSTEP_QOS)
            for i in range(self.n)
        ]
        self.create_subscription(
            Float64MultiArray, wire.UPLINK_TOPIC, self._on_uplink, wire.UPLINK_QOS
        )
        self.cmd_subs = [
            self.create_subscription(
                TwistStamped,
                wire.cmd_topic(i),
                lambda msg, i=i: self._on_cmd(i, msg),
                wire.LOCKSTEP_QOS,
            )
            for i in range(self.n)
        ]
        self.viz = (
            WorldVisualization(self, self.n, own["visualization_per_node"])
            if own["visualization"]
            else None
        )
        self.create_timer(0.01, self._on_tick, clock=Clock(clock_type=ClockType.STEADY_TIME))

    # ----------------------------------------------------------------- inputs
    def _drop(self, reason: str) -> None:
        self.dropped[reason] += 1
        self.get_logger().warn(
            f"dropped a message ({reason}); so far: {dict(self.dropped)}", throttle_duration_sec=5.0
        )

    def _on_uplink(self, msg: Float64MultiArray) -> None:
        try:
            rows = wire.reports_from_msg(msg, 1)
        except wire.WireError as exc:
            self._drop(f"malformed report: {exc}")
            return
        rows, bad = validate_reports(rows, 1)
        if bad or rows.shape[0] != 1:
            self._drop("invalid report")
            return
        row = rows[0]
        i = int(row[Rep.ID])
        if i >= self.n:
            self._drop(f"report from unknown node id {i}")
            return
        if row[Rep.STEP] == wire.HELLO_STEP:
            self.ready[i] = True
            return
        if self.phase in ("reports", "final") and row[Rep.STEP] == self.step:
            self.reports[i] = row
            self.ready[i] = True
            if all(j in self.reports for j in np.flatnonzero(self.live)):
                self._close_reports()
        elif row[Rep.STEP] != self.step:
            self._drop("report of another step")

    def _on_cmd(self, i: int, msg: TwistStamped) -> None:
        try:
            step, u = wire.cmd_from_msg(msg, self.dt)
        except wire.WireError as exc:
            self._drop(f"control of node {i}: {exc}")
            return
        if self.phase != "cmds" or step != self.step or i not in self.reports:
            self._drop("control of another step")
            return
        self.controls[i] = u
        if all(j in self.controls for j in self.reports):
            self._finish_step()

    def _on_tick(self) -> None:
        now = time.monotonic()
        if self.phase == "startup":
            if self._all_connected():
                self._start()
            elif now > self.phase_deadline:
                if not self.ready.any():
                    self.get_logger().error("no sensor node came up before startup_timeout_s")
                    self._end()
                    return
                self.get_logger().warn(
                    f"starting without nodes {np.flatnonzero(~self.ready).tolist()}"
                )
                self._start()
        elif self.phase in ("reports", "final") and now > self.phase_deadline:
            self._close_reports()
        elif self.phase == "cmds" and now > self.phase_deadline:
            self._finish_step()

    def _all_connected(self) -> bool:
        if not self.ready.all() or self.downlink.get_subscription_count() < self.n:
            return False
        connected = all(p.get_subscription_count() > 0 for p in self.obs_pubs) and all(
            s.get_publisher_count() > 0 for s in self.cmd_subs
        )
        return connected and self._observers_connected()

    def _observers_connected(self) -> bool:
        """Every topic of the run has its `observers` extra subscribers."""
        if not self.observers:
            return True
        o = self.observers
        own = [(wire.UPLINK_TOPIC, 1), (wire.DOWNLINK_TOPIC, self.n), (wire.CLOCK_TOPIC, self.n)]
        own += [(wire.observation_topic(i), 1) for i in range(self.n)]
        own += [(wire.cmd_topic(i), 1) for i in range(self.n)]
        own += [(t, 0) for t in (self.viz.topics if self.viz else [])]
        return all(self.count_subscribers(t) >= base + o for t, base in own)

    # ----------------------------------------------------------------- lockstep
    def _start(self) -> None:
        self.wall_start = time.perf_counter()
        self.get_logger().info(
            f"all {int(self.ready.sum())} of {self.n} nodes ready: starting {self.steps} steps"
        )
        self._begin_step()

    def _begin_step(self) -> None:
        self.live = self.ready.copy()
        self.reports, self.controls = {}, {}
        self.clock_pub.publish(ClockMsg(clock=wire.step_time(self.step, self.dt)))
        obs = self.world.observe()
        for i in range(self.n):
            self.obs_pubs[i].publish(wire.observation_msg(obs[i]))
        self.phase = "final" if self.step >= self.steps else "reports"
        self.phase_deadline = time.monotonic() + self.deadline_s

    def _close_reports(self) -> None:
        missing = [int(j) for j in np.flatnonzero(self.live) if int(j) not in self.reports]
        self._mark_failed(missing)
        self._record_previous()
        if self.phase == "final":
            self._end()
            return
        rows = np.array([self.reports[j] for j in sorted(self.reports)]).reshape(-1, Rep.WIDTH)
        self.downlink.publish(wire.reports_msg(rows))
        self.phase = "cmds"
        self.phase_deadline = time.monotonic() + self.deadline_s
        if not self.reports:
            self._finish_step()

    def _finish_step(self) -> None:
        self._mark_failed([j for j in self.reports if j not in self.controls])
        u = np.zeros((self.n, 2))
        for j, uj in self.controls.items():
            u[j] = uj
        if self.tracker.motion_policy == "fisher" and self.reports:
            # the centralized reference: the world overrides the active nodes' controls
            rows = np.array([self.reports[j] for j in sorted(self.reports)])
            u = apply_plan(np.arange(self.n), u, *fisher_plan(self.tracker, rows))
        alive = np.zeros(self.n, bool)
        alive[list(self.reports)] = True
        positions, target = self.world.positions.copy(), self.world.target_state
        moves = self.world.advance(u)
        self.pending = (self.step * self.dt, target, positions, moves, alive)
        self.step += 1
        if self.progress:
            print(f"progress {self.step} {self.steps}", flush=True)
        self._begin_step()

    def _mark_failed(self, ids: list[int]) -> None:
        for j in ids:
            if j not in self.failed:
                self.get_logger().warn(
                    f"node {j} missed the deadline of step {self.step}; no longer waited for"
                )
            self.failed.add(j)
            self.ready[j] = False

    def _record_previous(self) -> None:
        """Record step k-1: its reports of step k carry the posteriors of step k-1."""
        if self.pending is None:
            return
        t, target, positions, moves, alive = self.pending
        state = NodeState.initial(self.n)
        for j, row in self.reports.items():
            if alive[j] and row[Rep.ACTIVE] > 0:
                state.has_estimate[j] = True
                state.mean[j] = row[Rep.MEAN]
                state.cov[j] = row[Rep.COV].reshape(4, 4)
        self.recorder.add(t, target, positions, moves, state, alive)
        self.pending = None
        if self.viz is not None:
            self.viz.publish(
                Scene(
                    step=int(round(t / self.dt)),
                    t=t,
                    nodes=positions,
                    alive=alive,
                    active=state.has_estimate,
                    node_mean=state.mean[:, :2],
                    node_cov=state.cov[:, :2, :2],
                    target=target,
                    target_path=np.array(self.recorder.rows["target"]),
                    best=self.recorder.rows["best_node"][-1].item(),
                    comm_radius=self.scenario.shared["comm_radius"],
                    sensing_radius=self.scenario.shared["sensing_radius"],
                ),
                wire.step_time(int(round(t / self.dt)), self.dt),
            )

    def _end(self) -> None:
        self.phase = "done"
        end = np.zeros(Obs.WIDTH)
        end[Obs.STEP] = wire.END_OF_RUN_STEP
        end[Obs.NOISE_VAR] = 1.0
        for p in self.obs_pubs:
            p.publish(wire.observation_msg(end))
        self.write_outputs()
        if not self.done.done():
            self.done.set_result(self.step)

    def write_outputs(self) -> None:
        """Write summary.json and run.npz of what has been recorded so far."""
        if not self.output_dir or not self.recorder.rows:
            return
        arrays = self.recorder.arrays()
        wall = time.perf_counter() - self.wall_start if self.wall_start else 0.0
        summary = summarize(
            arrays,
            self.scenario,
            "ros",
            wall,
            extra={
                "failed_nodes": sorted(self.failed),
                "dropped_messages": dict(self.dropped),
                "complete": self.phase == "done" and len(arrays["t"]) == self.steps,
            },
        )
        write_run(self.output_dir, summary, arrays)


def main(args: list[str] | None = None) -> int:
    """Entry point of `ros2 run mstrack_world world_node`."""
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = WorldNode()
        executor = make_executor()
        executor.add_node(node)
        spin_until(executor, node.done)
    except ParameterError as exc:
        print(f"world_node: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        if node is not None:
            node.get_logger().info("interrupted: writing what has been recorded")
            node.write_outputs()
        code = 130
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())

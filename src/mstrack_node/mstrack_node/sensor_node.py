"""The sensor node: one mobile sensor of the network as an rclpy node.

It hears its own observation from the world and the radio downlink, keeps only reports
from nodes within r_c, runs the core's `node_step` with a batch of one, and publishes its
report (radio uplink) and its control input. Topics and fields: mstrack_msgs_py/WIRE.md.
"""

from __future__ import annotations

from mstrack_node.start_interrupt import quiet_interrupt_while_starting

with quiet_interrupt_while_starting("sensor_node", 0):
    import argparse
    import dataclasses
    import faulthandler
    import os
    import sys
    import time
    from collections import Counter

    import numpy as np
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import TwistStamped
    from rcl_interfaces.msg import ParameterEvent
    from rclpy.clock import Clock, ClockType
    from rclpy.context import Context
    from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.task import Future
    from sensor_msgs.msg import LaserScan
    from std_msgs.msg import Float64MultiArray

    from mstrack_msgs_py import wire
    from mstrack_msgs_py.records import ObservationColumns as Obs
    from mstrack_msgs_py.records import ReportColumns as Rep
    from mstrack_msgs_py.records import valid_measurements, validate_reports
    from mstrack_node.core.tracker import (
        NodeState,
        Scans,
        compose_reports,
        neighbours_from_reports,
        node_step,
    )
    from mstrack_node.parameters import (
        SHARED_PARAMETERS,
        ParamSpec,
        parameter_differences,
        tracker_params,
        void_shared_parameter,
    )
    from mstrack_node.radio import LossyReceiver, capped_params
    from mstrack_node.ros_parameters import (
        ParameterError,
        declare_parameters,
        refuse_unknown_parameters,
        shadowed_command_line_parameters,
    )
    from mstrack_node.stop_signal import (
        TEARDOWN_LIMIT_S,
        StopRequest,
        add_stop_with_parent_argument,
        followed_parent,
        parent_alive,
        run_stopped_by_signals,
    )

POSITION_TOLERANCE_M = 1e-6  # rounding allowed beyond the field box and the speed limit
LINGER_S = 0.3  # a node keeps spinning this long after the end of the run
# hellos a node sends after its first observation while no bundle has included it: each
# puts it back in the world's wait set, so one too slow to ever be in time costs at most
# this many deadlines
LATE_HELLOS = 5
WORLD_WATCH_PERIOD_S = 0.5  # how often a node checks that its world is still there
# a world that is up (its downlink matched) without this node's observation topic this
# long: the node says so (node_id not among the world's nodes?) instead of waiting silently
NOT_IN_WORLD_WARN_S = 10.0
# with --stop-with-parent (mstrack run's): once the launcher has gone (SIGKILLed, it cannot
# stop anything) a node with no world matched this long ends, as at the end of a run; one
# that came up after its world had ended, or missed the end, otherwise waited for ever
ORPHAN_WORLDLESS_S = 10.0

NODE_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "node_id",
        int,
        -1,
        -1,
        100_000,
        "this node's id, required (-1: not given); its topics are /mstrack/sensor_<id>/...",
    ),
    ParamSpec(
        "max_nodes",
        int,
        10_000,
        1,
        1_000_000,
        "ids below this are known nodes; a larger radio bundle or id is dropped",
    ),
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


class HeldFor:
    """How long a condition has held (steady clock): `seconds()` starts the count at its
    first call since `clear()` and returns the time since."""

    def __init__(self) -> None:
        self.start: float | None = None

    def seconds(self) -> float:
        now = time.monotonic()
        if self.start is None:
            self.start = now
        return now - self.start

    def clear(self) -> None:
        self.start = None


class SensorNode(Node):
    """One sensor node; see the module docstring."""

    def __init__(self, node_id: int | None = None, parent_pid: int | None = None, **kwargs) -> None:
        """`node_id` names the node before its parameters are read; the `node_id` parameter,
        when given, takes precedence (as with `ros2 run ... -p node_id:=N`). With
        `parent_pid` (--stop-with-parent) the node ends once that process has gone and no
        world has been up for ORPHAN_WORLDLESS_S."""
        fallback = node_id if node_id is not None else _node_id_from_argv(sys.argv)
        name = wire.sensor_node_name(max(fallback, 0))
        # a -p that the parameter file's own section of this node would override wins
        overrides = shadowed_command_line_parameters(sys.argv, name)
        overrides += kwargs.pop("parameter_overrides", None) or []
        super().__init__(name, parameter_overrides=overrides, **kwargs)
        shared = declare_parameters(self, SHARED_PARAMETERS)
        own = declare_parameters(self, NODE_PARAMETERS)
        refuse_unknown_parameters(self, sys.argv)
        void = void_shared_parameter(shared)
        if void is not None:
            raise ParameterError(f"parameter '{void[0]}': {void[1]}")
        self.node_id = int(own["node_id"]) if own["node_id"] >= 0 else fallback
        if self.node_id < 0:
            raise ParameterError(
                "parameter 'node_id' is required; allowed: an integer in [0, 100000]"
            )
        self.shared = shared
        self.params = tracker_params(shared)
        self.range_sensor = bool(shared["range_sensor"])
        self.scans: dict[int, Scans] = {}  # scans by step, until their step is done
        self.reported = False  # the report of the pending observation has gone out
        self.max_nodes = int(own["max_nodes"])
        self.exit_at_end = bool(own["exit_at_end"])
        self.ids = np.array([float(self.node_id)])
        self.state = NodeState.initial(1)
        self.pending: np.ndarray | None = None  # observation row waiting for its downlink
        self.last_step = -1
        self.late_hellos = 0  # hellos sent after the first observation (LATE_HELLOS)
        self.done = Future()  # completed when the world announces the end of the run
        self.parent_pid = parent_pid
        self._worldless = HeldFor()  # orphaned and no world matched
        self.dropped: Counter[str] = Counter()
        self.steps_done = 0
        self.last_xy: np.ndarray | None = None
        self.radio = LossyReceiver(
            node_id=self.node_id,
            probability=float(shared["drop_probability"]),
            seed=int(shared["drop_seed"]),
            comm_radius=self.params.comm_radius,
            max_step=self.params.max_speed * self.params.dt,
        )
        self._diag_sent: tuple[int, int] = (-1, -1)
        # GIDs of the observation writers there were when this node took the world's first
        # observation (the world's among them); empty before, and after the world has gone
        self.world_writers: set[bytes] = set()
        self._unobserved = HeldFor()  # world up, own observations unmatched
        # the shared parameters in which the world's latest parameters message differs from
        # this node's (name, here, world); None before any: the node says hello only when []
        self.world_differences: list[tuple[str, object, object]] | None = None
        self.world_name = ""  # the node that sent that message
        self._unparametrised = HeldFor()  # world up, no parameters from it

        self.uplink = self.create_publisher(Float64MultiArray, wire.UPLINK_TOPIC, wire.UPLINK_QOS)
        self.diagnostics = self.create_publisher(
            DiagnosticArray, wire.DIAGNOSTICS_TOPIC, wire.UPLINK_QOS
        )
        self.cmd = self.create_publisher(
            TwistStamped, wire.cmd_topic(self.node_id), wire.LOCKSTEP_QOS
        )
        self.obs_sub = self.create_subscription(
            Float64MultiArray,
            wire.observation_topic(self.node_id),
            self._on_observation,
            wire.LOCKSTEP_QOS,
        )
        self.downlink_sub = self.create_subscription(
            Float64MultiArray, wire.DOWNLINK_TOPIC, self._on_downlink, wire.LOCKSTEP_QOS
        )
        if self.range_sensor:
            self.create_subscription(
                LaserScan, wire.scan_topic(self.node_id), self._on_scan, wire.LOCKSTEP_QOS
            )
        self.create_subscription(
            ParameterEvent,
            wire.WORLD_PARAMETERS_TOPIC,
            self._on_world_parameters,
            wire.LATCHED_QOS,
        )
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._hello = self.create_timer(own["hello_period_s"], self._say_hello, clock=steady)
        self.create_timer(WORLD_WATCH_PERIOD_S, self._watch_world, clock=steady)

    def _observation_writers(self) -> set[bytes]:
        """GIDs of the world's writers matched on this node's observation topic: those of
        a node that also publishes the downlink. Another writer there (a `ros2 topic pub`
        left running, a rogue) would otherwise count as the world, and keep a node whose
        world has gone from starting afresh for as long as it runs."""
        worlds = {
            (info.node_name, info.node_namespace)
            for info in self.get_publishers_info_by_topic(self.downlink_sub.topic_name)
        }
        return {
            bytes(info.endpoint_gid)
            for info in self.get_publishers_info_by_topic(self.obs_sub.topic_name)
            if (info.node_name, info.node_namespace) in worlds
        }

    def _watch_world(self) -> None:
        """Start afresh once the world this node took part in has gone (its observation
        writer unmatched: the world process ended or was killed): fresh state and radio, no
        step taken, hellos again, so that a world started again (by hand) finds the node
        ready. Before, the node stopped saying hello after its first bundle for good, kept its
        last step (the new world's step 0 would have been stale), and a new world waited
        startup_timeout_s for nodes that were running all along. The writers are told apart
        by their GIDs: a world that was killed stays matched until its lease ends (20 s), by
        when a new one may well be matched too."""
        self._end_if_orphaned()
        if not self.world_writers or self.world_writers & self._observation_writers():
            return
        self.world_writers = set()
        if self.last_step < 0 and self.steps_done == 0:
            return
        self.get_logger().warn(
            f"the world has gone (after step {self.last_step}): waiting for a world to "
            "start again, with a fresh state"
        )
        self._start_afresh()

    def _end_if_orphaned(self) -> None:
        """With `parent_pid`: end as at the end of a run once that process (mstrack run) has
        gone and no world has been matched for ORPHAN_WORLDLESS_S. While a world is up the
        node takes part to its end, as after any SIGKILL of the launcher."""
        if parent_alive(self.parent_pid) or self.done.done():
            return
        if self.downlink_sub.get_publisher_count() > 0:
            self._worldless.clear()
            return
        if self._worldless.seconds() >= ORPHAN_WORLDLESS_S:
            self.get_logger().warn(
                f"mstrack run (pid {self.parent_pid}) has gone and no world has been up for "
                f"{ORPHAN_WORLDLESS_S:g} s: ending"
            )
            self.done.set_result(self.steps_done)

    def _start_afresh(self) -> None:
        """Fresh state and radio, no step taken, hellos again: ready for the next world."""
        self.state = NodeState.initial(1)
        self.pending = None
        self.reported = False
        self.scans = {}
        self.last_step = -1
        self.last_xy = None
        self.steps_done = 0
        self.late_hellos = 0
        self.dropped.clear()
        self._diag_sent = (-1, -1)
        self.radio = dataclasses.replace(self.radio, last_heard={}, dropped=0)
        self._hello.reset()

    def _drop(self, reason: str, detail: str = "") -> None:
        self.dropped[reason] += 1
        self.get_logger().warn(
            f"dropped a message ({reason}{': ' + detail if detail else ''}); "
            f"dropped so far: {dict(self.dropped)}",
            throttle_duration_sec=5.0,
        )

    def _drop_unless_joining(self, reason: str, detail: str = "") -> None:
        """`_drop`, or, before this node's first step in a bundle, skip uncounted: a node that
        comes up mid-run lags the world by a few steps, and what it skips for that is not an
        invalid message (an observation its clock cannot vouch for yet, the others' bundles)."""
        if self.steps_done > 0:
            self._drop(reason, detail)
            return
        self.get_logger().info(
            f"skipped a message while joining ({reason}{': ' + detail if detail else ''})",
            throttle_duration_sec=5.0,
        )

    def _say_hello(self) -> None:
        """Announce readiness until a bundle has included this node's report: a node that
        comes up while the run goes on can have its first observation before it has said
        hello, and the world bundles the reports of the nodes it waits for as soon as they are
        in; without a hello such a node's reports could come too late every step. At most
        LATE_HELLOS after the first observation."""
        if self.steps_done > 0 or self.late_hellos >= LATE_HELLOS:
            if self.steps_done == 0:
                self.get_logger().warn(
                    f"no bundle has included this node after {LATE_HELLOS} hellos since its "
                    "first observation: it stops saying hello (too slow for the deadline?)"
                )
            self._hello.cancel()
            return
        # Only once this side has matched the world: the world starts when every node said
        # hello, and a message sent before the reader matched the writer is lost (volatile).
        observed = self.obs_sub.get_publisher_count() > 0
        world_up = self.downlink_sub.get_publisher_count() > 0
        self._warn_unless_observed(observed, world_up)
        if not observed or not world_up or self.cmd.get_subscription_count() == 0:
            return
        if not self._world_parameters_agree():
            return
        if self.last_step >= 0:
            self.late_hellos += 1
        row = compose_reports(self.ids, np.zeros((1, Obs.WIDTH)), self.state)
        row[0, Rep.STEP] = wire.HELLO_STEP
        row[0, Rep.NOISE_VAR] = 1.0
        self.uplink.publish(wire.reports_msg(row))

    def _on_world_parameters(self, msg: ParameterEvent) -> None:
        """The world's shared parameters (latched): this node takes part in the world only if
        they are its own (`parameter_differences`); a node started with another parameter
        file, or another -p, would otherwise run another algorithm than the world assumes
        and than `mstrack sim` reproduces."""
        try:
            values = wire.world_parameters_from_msg(msg)
        except wire.WireError as exc:
            self._drop("malformed world parameters", str(exc))
            return
        before = self.world_differences
        self.world_differences = parameter_differences(self.shared, values)
        self.world_name = msg.node
        if self.world_differences:
            self._log_declined()
        elif before:
            self.get_logger().info(
                f"the parameters of world {self.world_name} are this node's: it takes part"
            )

    def _log_declined(self) -> None:
        """The error that this node declines its world, and why: at once, then at most every
        NOT_IN_WORLD_WARN_S (one call site, so one throttle)."""
        self.get_logger().error(self._declined_text(), throttle_duration_sec=NOT_IN_WORLD_WARN_S)

    def _declined_text(self) -> str:
        def text(value: object) -> str:
            if isinstance(value, float):
                return f"{value:g}"
            if isinstance(value, list | tuple):
                return "[" + ", ".join(f"{float(v):g}" for v in value) + "]"
            return str(value)

        differences = "; ".join(
            f"{name} is {text(here)} here and {text(there)} in the world"
            for name, here, there in self.world_differences or []
        )
        return (
            f"world {self.world_name} runs with other shared parameters than this node "
            f"({differences}): this node does not take part in it (no hello, its observations "
            "are dropped); start every node with the world's parameter file and -p overrides"
        )

    def _world_parameters_agree(self) -> bool:
        """Whether this node has the world's parameters and they are its own; says why not
        (an error every NOT_IN_WORLD_WARN_S while they differ, a warning when the world has
        sent none for that long)."""
        if self.world_differences == []:
            self._unparametrised.clear()
            return True
        if self.world_differences:
            self._log_declined()
            return False
        waited = self._unparametrised.seconds()
        if waited >= NOT_IN_WORLD_WARN_S:
            self.get_logger().warn(
                f"a world is running but has not sent its parameters on "
                f"{wire.WORLD_PARAMETERS_TOPIC} for {waited:.0f} s "
                "(a world of another mstrack version?): this node waits for them before it "
                "says hello",
                throttle_duration_sec=NOT_IN_WORLD_WARN_S,
            )
        return False

    def _warn_unless_observed(self, observed: bool, world_up: bool) -> None:
        """Say so when a world has been up (`world_up`: its downlink matched) for
        NOT_IN_WORLD_WARN_S but nothing publishes this node's observations: most often a
        node_id that is not one of the world's nodes, which used to wait silently for ever."""
        if observed or not world_up:
            self._unobserved.clear()
            return
        waited = self._unobserved.seconds()
        if waited < NOT_IN_WORLD_WARN_S:
            return
        topic = self.obs_sub.topic_name
        names = (name for name, _ in self.get_topic_names_and_types())  # this reader's too
        ids = [
            i
            for i in wire.observed_node_ids(names)
            if self.count_publishers(wire.observation_topic(i)) > 0
        ]
        if self.node_id in ids:
            why = "the topic exists but has not matched this node yet (discovery, or QoS)"
        elif ids:
            why = (
                f"node_id {self.node_id} is not one of the world's nodes, which are "
                f"{wire.id_ranges(ids)}: give this node one of those ids, or the world's "
                "scenario more nodes"
            )
        else:
            why = "no observation topic of any node exists yet"
        self.get_logger().warn(
            f"a world is running (the downlink is matched) but nothing has published {topic} "
            f"for {waited:.0f} s: {why}",
            throttle_duration_sec=NOT_IN_WORLD_WARN_S,
        )

    def _publish_diagnostics(self, final: bool = False) -> None:
        """This node's drop counts (WIRE.md, "Diagnostics"), when they changed, and always
        at the end of the run (`final`)."""
        now = (sum(self.dropped.values()), self.radio.dropped)
        if now == self._diag_sent and not final:
            return
        self._diag_sent = now
        self.diagnostics.publish(
            wire.diagnostics_msg(
                self.node_id,
                dict(self.dropped),
                self.radio.dropped,
                self.get_name(),
                final,
                self.get_clock().now().to_msg(),
            )
        )

    def _in_field(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        f, tol = self.params.field, POSITION_TOLERANCE_M
        return (x >= f[0] - tol) & (x <= f[2] + tol) & (y >= f[1] - tol) & (y <= f[3] + tol)

    def _clock_step(self) -> int:
        return int(round(self.get_clock().now().nanoseconds * 1e-9 / self.params.dt))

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
            self.world_writers = set()  # a world that ends as planned has not "gone"
            self._publish_diagnostics(final=True)
            if self.exit_at_end:
                if not self.done.done():
                    self.done.set_result(self.steps_done)
            elif self.last_step >= 0:  # it took part (steps_done > 0 implies it)
                # staying up: the next world's step 0 must not be taken for a stale step
                self.get_logger().info(
                    f"the run has ended (after step {self.last_step}): waiting for the next "
                    "world, with a fresh state"
                )
                self._start_afresh()
            return
        if self.world_differences:
            self._drop("observation of a world with other parameters", f"step {step}")
            self._publish_diagnostics()  # the world's summary counts them by node
            return
        if self.world_differences is None:
            self.get_logger().info(
                f"skipped the observation of step {step:g}: the world's parameters have not "
                "come yet",
                throttle_duration_sec=5.0,
            )
            return
        if (
            step != np.floor(step)
            or step < 0
            or row[Obs.DETECTED] not in (0.0, 1.0)
            or not valid_measurements(row[Obs.Z], row[Obs.NOISE_VAR])
        ):
            self._drop("invalid observation", f"step {step}")
            return
        if not self._in_field(row[Obs.X], row[Obs.Y]):
            self._drop("observation outside the field", f"({row[Obs.X]}, {row[Obs.Y]})")
            return
        if step <= self.last_step:
            self._drop("stale observation", f"step {step}, last {self.last_step}")
            return
        xy = row[Obs.X : Obs.Y + 1].copy()
        if step > self.last_step + 1 and step not in (self._clock_step(), self._clock_step() + 1):
            # a node in step takes k+1 after k; a later step only if the world's clock says so
            detail = f"step {step}, last {self.last_step}"
            self._drop_unless_joining("observation of a future step", detail)
            return
        if self.last_step >= 0:
            # the world moves a node at most max_speed * dt a step (a node left behind by
            # steps it missed was not moved in them: the bound only grows with the gap)
            assert self.last_xy is not None
            jump = float(np.hypot(*(xy - self.last_xy)))
            reach = self.params.max_speed * self.params.dt * (step - self.last_step)
            if jump > reach + POSITION_TOLERANCE_M:
                self._drop("observation jumps beyond the speed limit", f"{jump:.3g} m")
                return
        self.last_step = int(step)
        self.last_xy = xy
        if not self.world_writers:
            self.world_writers = self._observation_writers()
        self.pending = row
        self._publish_diagnostics()
        self.reported = False
        self._report_when_ready()

    def _on_scan(self, msg: LaserScan) -> None:
        try:
            step, ranges, a0, da, rmax = wire.scan_from_msg(msg, self.node_id, self.params.dt)
            exits = wire.scan_exits_from_msg(msg, ranges.size)
        except wire.WireError as exc:
            self._drop("malformed scan", str(exc))
            return
        if step < self.last_step:
            self._drop("stale scan", f"step {step}, last {self.last_step}")
            return
        if step > max(self.last_step, self._clock_step()) + 1:
            self._drop_unless_joining("scan of a future step", f"step {step}")
            return
        if step in self.scans:
            self._drop("duplicate scan", f"step {step}")
            return
        self.scans[step] = Scans(
            ranges[None, :], a0, da, rmax, None if exits is None else exits[None, :]
        )
        self._report_when_ready()

    def _report_when_ready(self) -> None:
        """Report the pending observation once its scan (if the node has a range sensor) is
        in: the downlink that follows then always finds both."""
        if self.pending is None or self.reported:
            return
        if self.range_sensor and int(self.pending[Obs.STEP]) not in self.scans:
            return
        self.reported = True
        row = self.pending
        self.uplink.publish(wire.reports_msg(compose_reports(self.ids, row[None, :], self.state)))

    def _on_downlink(self, msg: Float64MultiArray) -> None:
        try:
            rows = wire.reports_from_msg(msg, self.max_nodes)
        except wire.WireError as exc:
            self._drop("malformed downlink", str(exc))
            return
        rows, bad = validate_reports(rows, self.max_nodes)
        if bad:
            self._drop("invalid report rows", f"{bad} rows")
        unknown = rows[:, Rep.ID] >= self.max_nodes
        if unknown.any():
            self._drop("reports from unknown node ids", f"{int(unknown.sum())} rows")
            rows = rows[~unknown]
        outside = ~self._in_field(rows[:, Rep.X], rows[:, Rep.Y])
        if outside.any():
            self._drop("reports outside the field", f"{int(outside.sum())} rows")
            rows = rows[~outside]
        if self.pending is None:
            if rows.shape[0]:
                detail = f"step {rows[0, Rep.STEP]}"
                self._drop_unless_joining("bundle of a step this node is not in", detail)
            return
        step = self.pending[Obs.STEP]
        other = rows[:, Rep.STEP] != step
        if other.any():
            self._drop_unless_joining("reports of another step", f"{int(other.sum())} rows")
            rows = rows[~other]
        ids, first = np.unique(rows[:, Rep.ID], return_index=True)
        if ids.size < rows.shape[0]:
            self._drop("duplicate reports", f"{rows.shape[0] - ids.size} rows")
            rows = rows[np.sort(first)]
        mine = rows[:, Rep.ID] == self.node_id
        if not mine.any():
            return  # a bundle without this node's report: it missed the deadline; wait
        if not np.array_equal(rows[mine][0, Rep.X : Rep.Y + 1], self.pending[Obs.X : Obs.Y + 1]):
            self._drop("bundle with a forged report of this node")
            return
        if not self.reported:
            return  # cannot happen: the world bundles only reports that were sent
        obs = self.pending[None, :]
        self.pending = None
        scans = self.scans.pop(int(step), None) if self.range_sensor else None
        self.scans = {k: v for k, v in self.scans.items() if k > step}
        kept, cap = self.radio.receive(int(step), obs[0, Obs.X : Obs.Y + 1], rows)
        nbrs = neighbours_from_reports(
            self.ids, obs[:, Obs.X : Obs.Y + 1], kept, self.params.comm_radius
        )
        params = capped_params(self.params, cap)
        self.state, u = node_step(params, self.ids, obs, self.state, nbrs, scans)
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
    """Entry point of `ros2 run mstrack_node sensor_node`.

    `--group FIRST:COUNT` (before `--ros-args`) runs sensor nodes FIRST .. FIRST+COUNT-1 in
    this one process, on one executor and one DDS participant (`mstrack run
    --nodes-per-process`); without it the process is one node named by `-p node_id:=N`.
    """
    argv = sys.argv if args is None else args
    # a stop signal only sets a flag that the spin loop checks twice a second: raised as
    # KeyboardInterrupt it could land in a callback, which rclpy logs as a fatal exception
    return run_stopped_by_signals(
        "sensor_node", argv, lambda stop: _serve(argv, stop), interrupt=False
    )


def _serve(argv: list[str], stop: StopRequest) -> int:
    """Run the sensor node(s) of `argv` until the end of the run or a stop; the exit code."""
    nodes: list[SensorNode] = []
    code = 0
    try:
        group, parent = _process_arguments(rclpy.utilities.remove_ros_args(argv)[1:])
        if group is None:
            nodes.append(SensorNode(parent_pid=parent))
        else:
            nodes.extend(
                SensorNode(
                    node_id=i,
                    parent_pid=parent,
                    parameter_overrides=[Parameter("node_id", value=i)],
                )
                for i in group
            )
        executor = make_executor()
        for node in nodes:
            executor.add_node(node)
        spin_until_all(executor, [n.done for n in nodes], stop)
        linger(executor, LINGER_S)  # the last diagnostics reach the world before we go
    except ParameterError as exc:
        print(f"sensor_node: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        stop.interrupt = False
        faulthandler.dump_traceback_later(TEARDOWN_LIMIT_S, exit=True)
        for node in nodes:
            node.destroy_node()
    return code


def _process_arguments(argv: list[str]) -> tuple[range | None, int | None]:
    """The ids of `--group FIRST:COUNT` (or None) and the pid of `--stop-with-parent [PID]`
    (mstrack run's: end once it has gone and no world is up; or None); ParameterError names
    what is wrong."""
    parser = argparse.ArgumentParser(prog="sensor_node", add_help=False)
    parser.add_argument("--group", action="append", default=[])
    add_stop_with_parent_argument(parser)
    known, rest = parser.parse_known_args(argv)
    if rest:
        raise ParameterError(f"unknown arguments {rest}; allowed: --group FIRST:COUNT")
    if len(known.group) > 1:  # the last one used to win silently
        raise ParameterError(
            f"--group given {len(known.group)} times ({', '.join(known.group)}); allowed: "
            "one --group FIRST:COUNT a process (another process for another group)"
        )
    group = known.group[0] if known.group else None
    return _group_ids(group), followed_parent(known.stop_with_parent)


def _group_ids(text: str | None) -> range | None:
    """The ids of `--group` `text` (FIRST:COUNT), or None without one."""
    if text is None:
        return None
    first, sep, count = text.partition(":")
    try:
        lo, n = int(first), int(count)
    except ValueError:
        lo, n = -1, -1
    if not sep or lo < 0 or n < 1:
        raise ParameterError(
            f"--group {text!r}; allowed: FIRST:COUNT with FIRST >= 0 and COUNT >= 1"
        )
    return range(lo, lo + n)


def linger(executor: Executor, seconds: float) -> None:
    """Keep serving callbacks (and DDS acknowledgements) for `seconds`."""
    end = time.monotonic() + seconds
    while rclpy.ok() and time.monotonic() < end:
        executor.spin_once(timeout_sec=max(0.0, min(0.05, end - time.monotonic())))


def spin_until_all(
    executor: Executor, futures: list[Future], stop: StopRequest | None = None
) -> None:
    """Spin until every future completes or the context shuts down."""
    for future in futures:
        spin_until(executor, future, stop=stop)


def spin_until(
    executor: Executor,
    future: Future,
    context: Context | None = None,
    stop: StopRequest | None = None,
) -> None:
    """Spin until `future` completes or the context shuts down (SIGINT, SIGTERM).

    In slices of 0.5 s: rclpy 7.1.6's EventsExecutor.spin_until_future_complete without a
    timeout blocks without running any callback. With `stop` (the process's StopRequest), a
    stop request ends the spin as a KeyboardInterrupt, also one that lands while rclpy
    converts an event.
    """
    while not future.done() and rclpy.ok(context=context) and not (stop and stop.requested):
        try:
            executor.spin_until_future_complete(future, timeout_sec=0.5)
        except RuntimeError:
            # rclpy 7.1.6's EventsExecutor can fail to convert a pending event when SIGINT
            # shuts the context down in the middle of a slice; that is a shutdown, not an error
            if not rclpy.ok(context=context):
                return
            # pybind11 reports the KeyboardInterrupt of our own stop signal raised during that
            # conversion as this RuntimeError (seen once in CI: the world then wrote nothing)
            if stop is not None and stop.requested:
                raise KeyboardInterrupt from None
            raise
    if stop is not None and stop.requested and not future.done():
        raise KeyboardInterrupt  # a stop request that only set the flag ends the spin alike


def make_executor() -> Executor:
    """The executor of a node process: the EventsExecutor (several times the throughput of
    the SingleThreadedExecutor), or the latter with MSTRACK_EXECUTOR=single."""
    if os.environ.get("MSTRACK_EXECUTOR", "events") == "single":
        return SingleThreadedExecutor()
    from rclpy.experimental import EventsExecutor

    return EventsExecutor()


if __name__ == "__main__":
    sys.exit(main())

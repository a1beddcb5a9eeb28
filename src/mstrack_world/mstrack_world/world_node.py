"""The world node: simulates target, sensing and kinematics, publishes /clock, plays the
radio channel, and runs the lockstep (mstrack_msgs_py/WIRE.md).

Each step k: publish /clock and every node's observation; wait for the reports of all live
nodes (or the deadline) and publish them as one downlink bundle; wait for their control
inputs (or the deadline); with policy `fisher`, replace the active nodes' controls by the
centralized plan computed from the step's reports (core/planner.py); integrate and step
again. A node that misses a deadline is no
longer waited for until it reports again, so a dead node never stalls the world.

With `step_period_s` > 0 the world runs in real time instead: step k >= 1 is due k - 1
periods after step 1 began (a steady-clock timer); step 0, the first round of messages
between the processes, keeps the lockstep's deadline. A step's reports close half a
period after it began and its controls one period after, or earlier once every live node
has answered; the next step then waits for its slot, or starts at once if that has
passed. The nodes are the same; only the world's pacing differs. A phase whose share of the
period, counted from when the world opens it, is shorter than the slowest round of answers
so far (a period too short for the machine, or a world already late) cannot be answered in
time by anyone: it gets the lockstep's deadline instead, so that the run falls behind real
time rather than counting healthy nodes failed (`overrun_steps`, said at the end with the
least period the steps needed).
"""

from __future__ import annotations

from mstrack_node.start_interrupt import quiet_interrupt_while_starting

with quiet_interrupt_while_starting("world_node", 0):
    import faulthandler
    import os
    import queue
    import sys
    import threading
    import time
    from collections import Counter, deque
    from pathlib import Path

    import numpy as np
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import TwistStamped
    from rcl_interfaces.msg import ParameterEvent
    from rclpy.clock import Clock, ClockType
    from rclpy.duration import Duration
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rclpy.task import Future
    from rosgraph_msgs.msg import Clock as ClockMsg
    from sensor_msgs.msg import LaserScan
    from std_msgs.msg import Float64MultiArray

    from mstrack_msgs_py import wire
    from mstrack_msgs_py.records import ObservationColumns as Obs
    from mstrack_msgs_py.records import ReportColumns as Rep
    from mstrack_msgs_py.records import validate_reports
    from mstrack_node.core.tracker import NodeState
    from mstrack_node.parameters import SHARED_PARAMETERS, ParamSpec
    from mstrack_node.ros_parameters import (
        ParameterError,
        command_line_sources,
        declare_parameters,
        parameter_files,
        refuse_unknown_parameters,
        shadowed_command_line_parameters,
    )
    from mstrack_node.sensor_node import TEARDOWN_LIMIT_S, make_executor, spin_until
    from mstrack_node.stop_signal import StopRequest, run_stopped_by_signals
    from mstrack_world.core.planner import apply_plan, fisher_plan
    from mstrack_world.core.scene import Scene, obstacle_segments
    from mstrack_world.core.world import World
    from mstrack_world.reference_sim import node_exits, planner_clearance, world_scans
    from mstrack_world.run_record import (
        LOGS_FOLDER,
        RUN_FILES,
        RecordLostError,
        RunRecorder,
        recorded_run_files,
        remove_earlier_run_files,
        summarize,
        unwritable_reason,
        virtual_record,
        write_run_or_rescue,
    )
    from mstrack_world.scenario import (
        WORLD_PARAMETERS,
        Scenario,
        ScenarioError,
        check_consistency,
        check_layout_sources,
    )
    from mstrack_world.visualization import WorldVisualization

WORLD_NODE_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "output_dir", str, "", description="where summary.json and run.npz go; empty: nowhere"
    ),
    ParamSpec(
        "overwrite",
        bool,
        False,
        description="replace the run output_dir holds; false: such an output_dir is refused",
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
    ParamSpec(
        "absences_on_stdin",
        bool,
        False,
        description="read 'absent ID' lines on stdin (mstrack run writes one for each node "
        "whose process has ended), and 'rejoin ID' lines (one for each node whose process "
        "it starts again: in lockstep the world holds its next step until that node is "
        "connected, up to startup_timeout_s): before the start the world starts without an "
        "absent node instead of waiting startup_timeout_s for it; at the end it does not wait "
        "for it to acknowledge the end of the run",
    ),
)


# times in a row a node no longer waited for is waited for again after a late report
# (_readmit_late): one too slow to ever be in time costs at most this many deadlines
LATE_READMISSIONS = 5
SLOT_GRAIN_S = 1e-3  # real time: a slot timer's call this early still starts its step
DRAIN_S = 5.0  # longest wait for the sensor nodes' final diagnostics (and for every node's
# acknowledgement of the end of the run) at the end of a run


class WorldNode(Node):
    """The world; see the module docstring."""

    def __init__(self, argv: list[str] | None = None, **kwargs) -> None:
        """`argv`: the process's command line, whose `-p` assignments win over the parameter
        file's `world:` section (see `shadowed_command_line_parameters`)."""
        overrides = shadowed_command_line_parameters(argv or [], wire.WORLD_NODE_NAME)
        overrides += kwargs.pop("parameter_overrides", None) or []
        super().__init__(wire.WORLD_NODE_NAME, parameter_overrides=overrides, **kwargs)
        shared = declare_parameters(self, SHARED_PARAMETERS)
        world = declare_parameters(self, WORLD_PARAMETERS)
        own = declare_parameters(self, WORLD_NODE_PARAMETERS)
        refuse_unknown_parameters(self, argv or [])
        self.scenario = Scenario(path=own["scenario_name"], shared=shared, world=world)
        try:  # a grid setting with layout positions: refused where it is given
            check_layout_sources(world, command_line_sources(argv or [], wire.WORLD_NODE_NAME))
            check_consistency(self.scenario)
        except ScenarioError as exc:
            raise ParameterError(str(exc)) from None
        self.tracker = self.scenario.tracker
        self.output_dir = own["output_dir"]
        self.overwrite = bool(own["overwrite"])
        self.parameter_files = [Path(p) for p in parameter_files(argv or [])]
        self.write_failed = False  # the record went elsewhere (write_outputs): exit code 1
        held = recorded_run_files(self.output_dir) if self.output_dir else []
        if held and not own["overwrite"]:  # nothing recorded is replaced unless asked for
            raise ParameterError(
                f"parameter 'output_dir': {self.output_dir} already holds a run "
                f"({', '.join(held)}); allowed: a folder without one, or -p overwrite:=true"
            )
        # checked now: at the end of the run the record would be lost with a traceback
        problem = unwritable_reason(self.output_dir) if self.output_dir else None
        if problem:
            raise ParameterError(
                f"parameter 'output_dir': cannot write into {self.output_dir} ({problem}); "
                "allowed: a folder this user can create or write, or empty for no output"
            )
        self.progress = own["progress"]
        self.observers = int(own["observers"])
        self.dt = float(shared["dt"])
        self.steps = int(world["steps"])
        self.deadline_s = float(world["step_deadline_s"])
        self.min_deadline_s = min(float(world["min_step_deadline_s"]), self.deadline_s)
        self.adaptive = bool(world["adaptive_deadline"])
        self.period = float(world["step_period_s"])  # 0: lockstep
        self.pace_timer = None  # real time: fires at each step's slot
        self.pace_origin = 0.0  # real time: steady-clock time of step 0's slot
        self.step_began = 0.0  # steady-clock time the current step began
        self.behind_real_time_s = 0.0  # real time: the latest start after a step's slot
        self.lenient_steps: set[int] = set()  # real time: a phase had the lockstep's deadline
        self.overrun_steps: set[int] = set()  # real time: lenient, and ended after its period
        self.step_needs_s: list[float] = []  # real time: what each fully answered step needed
        self.reports_in_s: float | None = None  # this step's reports, after it began
        self.phase_times: deque[float] = deque(maxlen=50)
        self.phase_start = 0.0
        self.startup_timeout_s = float(world["startup_timeout_s"])
        self.world = World(self.scenario.world_params, self.scenario.initial_positions())
        self.n = self.world.positions.shape[0]
        self.recorder = RunRecorder.for_scenario(self.scenario, self.n)
        self.done = Future()
        self.dropped: Counter[str] = Counter()
        self.ready = np.zeros(self.n, bool)  # said hello (or reported) since it last missed a step
        self.live = np.zeros(self.n, bool)
        self.failed: set[int] = set()
        self.absent_at_start: list[int] = []  # not come up when the world started
        self.ended_before_start = np.zeros(self.n, bool)  # its process ended: not waited for
        self.process_ended: set[int] = set()  # since the start, until heard from again
        self.joined_late: set[int] = set()  # absent at the start, heard from afterwards
        self.catching_up: set[int] = set()  # came up after the start, not yet in a bundle
        self.absences: queue.SimpleQueue[str] = queue.SimpleQueue()
        # lockstep: nodes whose process the launcher started again ('rejoin ID'), and when
        # it said so: the next step is held until each is connected (_holding_for_rejoins)
        self.rejoins_awaited: dict[int, float] = {}
        if own["absences_on_stdin"]:
            threading.Thread(target=self._read_absences, daemon=True).start()
        self.rejoined: set[int] = set()
        self.late_readmissions: Counter[int] = Counter()  # in a row, see _readmit_late
        self.reported_twice: set[int] = set()  # told once: two processes with that id?
        self.sensor_drops: dict[int, dict[str, int]] = {}
        self.final_diagnostics: set[int] = set()
        self.last_reporters: set[int] = set()
        self.step = 0
        self.started = False  # step 0 began: false when no node came up or every one ended
        self.phase = "startup"
        self.phase_deadline = time.monotonic() + self.startup_timeout_s
        self.reports: dict[int, np.ndarray] = {}
        self.controls: dict[int, np.ndarray] = {}
        self.pending: tuple | None = None  # step k-1 waiting for the reports of step k
        self.wall_start = 0.0
        self.wall_end = 0.0  # when the last step was done (the drain after it is not counted)

        self.clock_pub = self.create_publisher(ClockMsg, wire.CLOCK_TOPIC, 10)
        self.downlink = self.create_publisher(
            Float64MultiArray, wire.DOWNLINK_TOPIC, wire.LOCKSTEP_QOS
        )
        self.obs_pubs = [
            self.create_publisher(Float64MultiArray, wire.observation_topic(i), wire.LOCKSTEP_QOS)
            for i in range(self.n)
        ]
        self.tracker = self.scenario.tracker
        self.scan_pubs = (
            [
                self.create_publisher(LaserScan, wire.scan_topic(i), wire.LOCKSTEP_QOS)
                for i in range(self.n)
            ]
            if self.world.has_obstacles
            else []
        )
        self.virtual = np.zeros((self.n, 0, 2))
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
        self.create_subscription(
            DiagnosticArray, wire.DIAGNOSTICS_TOPIC, self._on_diagnostics, wire.UPLINK_QOS
        )
        # latched: every sensor node, also one that comes up later, compares its own shared
        # parameters with these before it says hello
        self.parameters_pub = self.create_publisher(
            ParameterEvent, wire.WORLD_PARAMETERS_TOPIC, wire.LATCHED_QOS
        )
        self.parameters_pub.publish(
            wire.world_parameters_msg(
                shared, self.get_fully_qualified_name(), self.get_clock().now().to_msg()
            )
        )
        self.viz = (
            WorldVisualization(self, self.n, own["visualization_per_node"])
            if own["visualization"]
            else None
        )
        self.create_timer(0.01, self._on_tick, clock=Clock(clock_type=ClockType.STEADY_TIME))

    # ----------------------------------------------------------------- inputs
    def _drop(self, reason: str, detail: str = "") -> None:
        """Count a dropped message under `reason`, one of a fixed set (what a sender controls,
        ids, sizes, names, goes in `detail`, which is only logged)."""
        self.dropped[reason] += 1
        self.get_logger().warn(
            f"dropped a message ({reason}{': ' + detail if detail else ''}); "
            f"so far: {dict(self.dropped)}",
            throttle_duration_sec=5.0,
        )

    def _on_uplink(self, msg: Float64MultiArray) -> None:
        try:
            rows = wire.reports_from_msg(msg, 1)
        except wire.WireError as exc:
            self._drop("malformed report", str(exc))
            return
        rows, bad = validate_reports(rows, 1)
        if bad or rows.shape[0] != 1:
            self._drop("invalid report")
            return
        row = rows[0]
        i = int(row[Rep.ID])
        if i >= self.n:
            self._drop("report from an unknown node id", f"id {i}, ids are 0-{self.n - 1}")
            return
        if row[Rep.STEP] == wire.HELLO_STEP and self.phase in ("draining", "done"):
            return  # a node that stays up after the end says hello for the next world
        self.process_ended.discard(i)  # a process started again
        if i in self.absent_at_start and i not in self.joined_late:
            self.get_logger().info(f"node {i}, absent at the start, comes up at step {self.step}")
            self.joined_late.add(i)
        if row[Rep.STEP] == wire.HELLO_STEP:
            self.ended_before_start[i] = False
            if self.phase != "startup":
                self.catching_up.add(i)
            if i in self.failed and not self.ready[i] and self.phase != "startup":
                nxt = self.step + (not self._between_steps())
                self.get_logger().info(f"node {i} said hello again: it rejoins at step {nxt}")
                self.rejoined.add(i)
            self.ready[i] = True
            return
        # the step the nodes have the observation of: while the next step waits (for its slot
        # in real time, for a node started again in lockstep), still the one just done
        current = self.step - 1 if self._between_steps() else self.step
        if self.phase in ("reports", "final") and row[Rep.STEP] == self.step:
            if not np.array_equal(row[Rep.X : Rep.Y + 1], self.world.positions[i]):
                self._drop("report position differs from the world's")
                return
            if i in self.reports:
                self._drop_duplicate_report(i)
                return
            if i in self.failed and not self.ready[i]:
                self.get_logger().info(f"node {i} reports again at step {self.step}")
                self.rejoined.add(i)
            self.reports[i] = row
            self.ready[i] = True
            self.late_readmissions[i] = 0
            if all(j in self.reports for j in np.flatnonzero(self.live)):
                self._close_reports()
        elif row[Rep.STEP] == current and i in self.reports:
            self._drop_duplicate_report(i)
        elif row[Rep.STEP] <= self.step and i in self.catching_up:
            self.get_logger().info(
                f"node {i} catches up: its report of step {int(row[Rep.STEP])} is late "
                f"(step {self.step}); skipped",
                throttle_duration_sec=5.0,
            )
        elif row[Rep.STEP] == current:
            self._drop("report after its step's reports closed", f"node {i}, step {current}")
            self._readmit_late(i, row)
        elif row[Rep.STEP] < current and i in self.failed and not self.ready[i]:
            # a node left behind, not heard from since (a stalled process that goes on, or a
            # restarted one whose first report beats its hello): late, not of another step
            detail = f"node {i}, step {int(row[Rep.STEP])} (now {current})"
            self._drop("report after its step's reports closed", detail)
        else:
            self._drop("report of another step")

    def _between_steps(self) -> bool:
        """Whether a step is done and the next (self.step) waits to begin: for its slot in
        real time ("paced"), for a node started again in lockstep ("rejoining")."""
        return self.phase in ("paced", "rejoining")

    def _drop_duplicate_report(self, i: int) -> None:
        """Count a second report of node `i` in one step, and say once per node what most
        likely sent it: a node reports once a step, so two processes run with its node_id
        (started by hand twice), and the world takes whichever report comes first."""
        self._drop("duplicate report", f"node {i}, step {self.step}")
        if i in self.reported_twice:
            return
        self.reported_twice.add(i)
        self.get_logger().warn(
            f"node {i} reported twice in step {self.step}: are two sensor processes running "
            f"with node_id {i}? The world takes the first report of each step; stop one of "
            "them, or give it an id of its own"
        )

    def _readmit_late(self, i: int, row: np.ndarray) -> None:
        """Wait again, from the next step, for a node no longer waited for whose report of
        this step came after the reports closed: it is alive (a stalled process that goes
        on, a link that is back), and the reports close once the nodes waited for are in,
        so without this its report could come too late every step. A node late this way
        LATE_READMISSIONS times in a row is not taken back so until it is in time."""
        if i not in self.failed or self.ready[i] or self.late_readmissions[i] >= LATE_READMISSIONS:
            return
        if self.phase in ("draining", "done"):  # the final round is over: no next step
            return
        done = self._between_steps()  # the step is done: the world has moved its nodes
        began = self.pending[2] if done and self.pending is not None else self.world.positions
        if not np.array_equal(row[Rep.X : Rep.Y + 1], began[i]):
            return
        step = int(row[Rep.STEP])
        self.late_readmissions[i] += 1
        self.get_logger().info(
            f"node {i} answers again (late for step {step}): waited for from step {step + 1}"
        )
        self.rejoined.add(i)
        self.ready[i] = True

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        try:
            statuses = wire.diagnostics_from_msg(msg, self.n)
        except wire.WireError as exc:
            self._drop("malformed diagnostics", str(exc))
            return
        for i, counts in statuses:
            final = counts.pop(wire.FINAL_KEY, 0) == 1
            old, new = _invalid(self.sensor_drops.get(i, {})), _invalid(counts)
            if new > old:
                self.get_logger().warn(
                    f"node {i} dropped {new - old} more invalid messages: {counts}",
                    throttle_duration_sec=5.0,
                )
            self.sensor_drops[i] = counts
            if self.phase == "draining" and final:
                self.final_diagnostics.add(i)
                if self._drained():
                    self._finish_end()

    def _on_cmd(self, i: int, msg: TwistStamped) -> None:
        try:
            step, u = wire.cmd_from_msg(msg, self.dt)
        except wire.WireError as exc:
            self._drop("invalid control", f"node {i}: {exc}")
            return
        if self.phase != "cmds" or step != self.step or i not in self.reports:
            self._drop("control of another step")
            return
        if i in self.controls:
            self._drop("duplicate control", f"node {i}, step {step}")
            return
        self.controls[i] = u
        if all(j in self.controls for j in self.reports):
            self._finish_step()

    def _read_absences(self) -> None:
        for line in sys.stdin:
            self.absences.put(line)

    def _take_absences(self) -> None:
        """Mark the nodes whose process the launcher says has ended: before the start they
        are not waited for; after it the end of the run does not wait for them (in a step
        each is waited for one deadline, as any node that stops answering). In lockstep a
        node whose process the launcher started again is awaited before the next step
        (`rejoins_awaited`). A malformed line is dropped and logged."""
        while True:
            try:
                line = self.absences.get_nowait()
            except queue.Empty:
                return
            parts = line.split()
            if len(parts) != 2 or parts[0] not in ("absent", "rejoin") or not parts[1].isdigit():
                want = "'absent ID' or 'rejoin ID'"
                self._drop("malformed absence line", f"{line.strip()[:80]!r}, want {want}")
                continue
            i = int(parts[1])
            if i >= self.n:
                self._drop("absence of an unknown node id", f"id {i}, ids are 0-{self.n - 1}")
            elif parts[0] == "rejoin":
                if not self.period and self.phase not in ("startup", "draining", "done"):
                    self.rejoins_awaited[i] = time.monotonic()
            elif self.phase == "startup":
                self.ended_before_start[i] = True
                self.ready[i] = False
                self.get_logger().warn(
                    f"node {i}'s process ended before the start: not waiting for it"
                )
            else:
                # a killed process's reader stays matched until its lease ends (20 s): the
                # end of the run need not wait for it to acknowledge
                self.process_ended.add(i)
                self.rejoins_awaited.pop(i, None)
                self.get_logger().info(f"node {i}'s process ended (step {self.step})")

    def _holding_for_rejoins(self) -> bool:
        """Lockstep: whether the next step waits for a node whose process was started again
        and is not yet connected, for at most startup_timeout_s after the launcher said so
        (a process takes seconds to come up, and a fast run was over before it did: the
        rejoin came to nothing). Nodes connected or given up on are no longer awaited."""
        now = time.monotonic()
        for i, since in list(self.rejoins_awaited.items()):
            if self.ready[i] and self._node_connected(i):
                del self.rejoins_awaited[i]
                self.get_logger().info(
                    f"node {i}, started again, is up after {now - since:.3g} s: it takes "
                    f"part from step {self.step}"
                )
            elif now - since > self.startup_timeout_s:
                del self.rejoins_awaited[i]
                self.get_logger().warn(
                    f"node {i}, started again, was not up within startup_timeout_s "
                    f"({self.startup_timeout_s:g} s): going on without it"
                )
        return bool(self.rejoins_awaited) and self.step < self.steps

    def _print_progress(self) -> None:
        """`progress k K` on stdout for mstrack run; if nobody reads it any more (mstrack run
        killed), stop printing and go on: the run ends as planned, the record is written and
        the sensor nodes hear the end (a BrokenPipeError here used to kill the world and
        leave every sensor process waiting for ever)."""
        try:
            print(f"progress {self.step} {self.steps}", flush=True)
        except OSError as exc:  # BrokenPipeError, or the pipe's reader is gone otherwise
            self.progress = False
            devnull = os.open(os.devnull, os.O_WRONLY)  # nor fail at exit, flushing stdout
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
            self.get_logger().warn(
                f"cannot print progress any more ({exc.strerror}): mstrack run is gone? "
                "The run goes on to its end"
            )

    def _on_tick(self) -> None:
        now = time.monotonic()
        self._take_absences()
        if self.phase == "startup":
            if self.ended_before_start.all():
                self.get_logger().error("every sensor node's process ended before the start")
                self._end()
            elif self._all_connected():
                self._start()
            elif now > self.phase_deadline:
                if not self.ready.any():
                    self.get_logger().error("no sensor node came up before startup_timeout_s")
                    self._end()
                    return
                self._start()
        elif self.phase in ("reports", "final") and now > self.phase_deadline:
            self._close_reports(timed_out=True)
        elif self.phase == "cmds" and now > self.phase_deadline:
            self._finish_step(timed_out=True)
        elif self.phase == "paced" and now >= self._slot(self.step):
            self._begin_step()  # the slot timer's own call is late
        elif self.phase == "rejoining" and not self._holding_for_rejoins():
            self._begin_step()
        elif self.phase == "draining" and self._drained():
            self._finish_end()
        elif self.phase == "draining" and now > self.phase_deadline:
            late = sorted(self.last_reporters - self.final_diagnostics)
            if late:
                self.get_logger().warn(
                    f"no final diagnostics from nodes {late} within {DRAIN_S:g} s: "
                    "their last drop counts may be missing from summary.json"
                )
            unacked = self._end_unacknowledged()
            if unacked:
                self.get_logger().warn(
                    f"nodes {unacked} neither acknowledged the end of the run nor left within "
                    f"{DRAIN_S:g} s (dead, cut off or stalled): a live one may not stop by itself"
                )
            self._finish_end()

    def _deadline(self) -> float:
        """The wall-clock deadline of the next phase (s): `step_deadline_s`, or with
        `adaptive_deadline` 20 x the slowest of the last 50 completed phases, at least
        `min_step_deadline_s`, once 10 phases completed with every live node answering."""
        if not self.adaptive or len(self.phase_times) < 10:
            return self.deadline_s
        return min(self.deadline_s, max(self.min_deadline_s, 20.0 * max(self.phase_times)))

    def _open_phase(self) -> None:
        """Set the deadline of the phase that begins now: in real time reports by half the
        period, controls by its end, unless that leaves less than the slowest fully answered
        phase so far took (then the lockstep's deadline: the step may overrun its period)."""
        self.phase_start = time.monotonic()
        self.phase_deadline = self.phase_start + self._deadline()
        if self.period and self.step > 0:
            share = 1.0 if self.phase == "cmds" else 0.5
            paced = self.step_began + share * self.period
            if not self.phase_times or paced - self.phase_start >= max(self.phase_times):
                self.phase_deadline = paced
            elif self.step not in self.lenient_steps:
                self.lenient_steps.add(self.step)
                self.get_logger().info(
                    f"step {self.step}: {paced - self.phase_start:.3g} s left for the "
                    f"{self.phase}, a round took up to {max(self.phase_times):.3g} s: it has "
                    "the lockstep's deadline",
                    throttle_duration_sec=5.0,
                )

    def _slot(self, step: int) -> float:
        """Real time: the steady-clock time at which `step` (>= 1) is due to start."""
        return self.pace_origin + step * self.period

    def _on_slot(self) -> None:
        """Real time: a slot has come; start the step waiting for it. A step still under way
        keeps its deadlines and the next starts as it ends (_finish_step); a call that comes
        late, after its step has begun, is for a slot already served, and one before the
        slot (beyond the clocks' grain) is left to the tick."""
        if self.phase == "paced" and time.monotonic() >= self._slot(self.step) - SLOT_GRAIN_S:
            self._begin_step()

    def _phase_done(self, timed_out: bool) -> None:
        if not timed_out:
            self.phase_times.append(time.monotonic() - self.phase_start)

    def _all_connected(self) -> bool:
        """Every node whose process has not ended has said hello and is matched."""
        waited = np.flatnonzero(~self.ended_before_start)
        if not self.ready[waited].all() or self.downlink.get_subscription_count() < waited.size:
            return False
        connected = all(self._node_connected(i) for i in waited)
        return connected and self._observers_connected()

    def _node_connected(self, i: int) -> bool:
        """Node `i`'s observation (and scan) reader and its control writer are matched."""
        scan = self.scan_pubs[i] if self.scan_pubs else None
        return (
            self.obs_pubs[i].get_subscription_count() > 0
            and (scan is None or scan.get_subscription_count() > 0)
            and self.cmd_subs[i].get_publisher_count() > 0
        )

    def _observers_connected(self) -> bool:
        """Every topic of the run has its `observers` extra subscribers."""
        if not self.observers:
            return True
        o = self.observers
        waited = ~self.ended_before_start  # a node whose process ended subscribes to nothing
        m = int(waited.sum())
        own = [(wire.UPLINK_TOPIC, 1), (wire.DOWNLINK_TOPIC, m), (wire.CLOCK_TOPIC, m)]
        own += [(wire.observation_topic(i), int(waited[i])) for i in range(self.n)]
        own += [(wire.cmd_topic(i), 1) for i in range(self.n)]
        own += [(wire.scan_topic(i), int(waited[i])) for i in range(len(self.scan_pubs))]
        own += [(t, 0) for t in (self.viz.topics if self.viz else [])]
        return all(self.count_subscribers(t) >= base + o for t, base in own)

    # ----------------------------------------------------------------- lockstep
    def _start(self) -> None:
        self.started = True
        self.wall_start = time.perf_counter()
        self.absent_at_start = np.flatnonzero(~self.ready).tolist()
        self.catching_up = set(self.absent_at_start)
        if self.absent_at_start:
            ended = np.flatnonzero(self.ended_before_start).tolist()
            late = [i for i in self.absent_at_start if i not in ended]
            why = [f"processes ended: {ended}"] if ended else []
            why += [f"not up within startup_timeout_s: {late}"] if late else []
            self.get_logger().warn(
                f"starting without nodes {self.absent_at_start} ({'; '.join(why)})"
            )
        self.get_logger().info(
            f"{int(self.ready.sum())} of {self.n} nodes ready: starting {self.steps} steps"
        )
        self._begin_step()

    def _begin_step(self) -> None:
        self.step_began = time.monotonic()
        if self.period and self.step > 0:
            late = self.step_began - self._slot(self.step)
            self.behind_real_time_s = max(self.behind_real_time_s, late)
        self.live = self.ready.copy()
        self.reports, self.controls = {}, {}
        self.clock_pub.publish(ClockMsg(clock=wire.step_time(self.step, self.dt)))
        obs = self.world.observe()
        scans = world_scans(self.world)
        if scans is not None:
            ranges = scans.ranges.astype(np.float32)
            for i in range(self.n):
                self.scan_pubs[i].publish(
                    wire.scan_msg(
                        i,
                        self.step,
                        self.dt,
                        ranges[i],
                        scans.angle_min,
                        scans.angle_increment,
                        scans.range_max,
                        node_exits(scans, i),
                    )
                )
        self.virtual = virtual_record(self.tracker, self.world.positions, scans)
        if self.world.plume is not None and self.step % self.scenario.world["density_every"] == 0:
            if self.step < self.steps:
                self.recorder.add_density(self.step, self.world.plume.rho)
        for i in range(self.n):
            self.obs_pubs[i].publish(wire.observation_msg(obs[i]))
        self.phase = "final" if self.step >= self.steps else "reports"
        self._open_phase()

    def _close_reports(self, timed_out: bool = False) -> None:
        self._phase_done(timed_out)
        self.reports_in_s = None if timed_out else time.monotonic() - self.step_began
        self.last_reporters = set(self.reports)
        self.catching_up -= self.last_reporters
        missing = [int(j) for j in np.flatnonzero(self.live) if int(j) not in self.reports]
        self._mark_failed(missing)
        self._record_previous()
        if self.phase == "final":
            self._end()
            return
        rows = np.array([self.reports[j] for j in sorted(self.reports)]).reshape(-1, Rep.WIDTH)
        self.downlink.publish(wire.reports_msg(rows))
        self.phase = "cmds"
        self._open_phase()
        if not self.reports:
            self._finish_step()

    def _finish_step(self, timed_out: bool = False) -> None:
        self._phase_done(timed_out)
        took = time.monotonic() - self.step_began
        if self.step in self.lenient_steps and took > self.period:
            self.overrun_steps.add(self.step)
        if self.period and self.step > 0 and not timed_out and self.reports_in_s is not None:
            # reports by half the period, controls by its end
            self.step_needs_s.append(max(2.0 * self.reports_in_s, took))
        self._mark_failed([j for j in self.reports if j not in self.controls])
        u = np.zeros((self.n, 2))
        for j, uj in self.controls.items():
            u[j] = uj
        if self.tracker.motion_policy == "fisher" and self.reports:
            # the centralized reference: the world overrides the active nodes' controls
            rows = np.array([self.reports[j] for j in sorted(self.reports)])
            clearance = planner_clearance(self.world)
            rule = (self.recorder.estimate_rule, self.recorder.consensus_radius)
            plan = fisher_plan(self.tracker, rows, clearance, *rule)
            u = apply_plan(np.arange(self.n), u, *plan)
        alive = np.zeros(self.n, bool)
        alive[list(self.reports)] = True
        positions, target = self.world.positions.copy(), self.world.target_state
        outlines = (  # where the obstacles stand in this step, before the world moves them
            obstacle_segments(
                self.world.obstacles.disks, [v for _, v in self.world.obstacles.polygons]
            )
            if self.viz is not None
            else np.zeros((0, 2, 2))
        )
        before = self.world.collisions
        moves = self.world.advance(u, alive)  # a dead node's frozen place is no collision
        extras = {
            "virtual": self.virtual,
            "clearance": self.world.last_clearance.copy(),
            "collisions": np.int64(self.world.collisions - before),
        }
        self.pending = (self.step * self.dt, target, positions, moves, alive, extras, outlines)
        self.step += 1
        if self.progress:
            self._print_progress()
        if self.period:
            now = time.monotonic()
            if self.step == 1:  # the schedule starts with step 1, now
                self.pace_origin = now - self.period
                self.pace_timer = self.create_timer(
                    self.period, self._on_slot, clock=Clock(clock_type=ClockType.STEADY_TIME)
                )
            elif now < self._slot(self.step):
                self.phase = "paced"  # the next step waits for its slot (_on_slot)
                return
        elif self._holding_for_rejoins():
            self.phase = "rejoining"  # the next step waits for them (_on_tick)
            return
        self._begin_step()

    def _mark_failed(self, ids: list[int]) -> None:
        for j in ids:
            self.get_logger().warn(
                f"node {j} missed the deadline of step {self.step} "
                f"({self.phase_deadline - self.phase_start:.3g} s); no longer waited for"
            )
            self.failed.add(j)
            self.ready[j] = False

    def _record_previous(self) -> None:
        """Record step k-1: its reports of step k carry the posteriors of step k-1."""
        if self.pending is None:
            return
        t, target, positions, moves, alive, extras, outlines = self.pending
        state = NodeState.initial(self.n)
        for j, row in self.reports.items():
            if alive[j] and row[Rep.ACTIVE] > 0:
                state.has_estimate[j] = True
                state.mean[j] = row[Rep.MEAN]
                state.cov[j] = row[Rep.COV].reshape(4, 4)
        self.recorder.add(t, target, positions, moves, state, alive, extras)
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
                    target=target[:2],  # the world's target state is [x, y, vx, vy]
                    target_path=np.array(self.recorder.rows["target"]),
                    best=self.recorder.rows["best_node"][-1].item(),
                    comm_radius=self.scenario.shared["comm_radius"],
                    sensing_radius=self.scenario.shared["sensing_radius"],
                    obstacles=outlines,
                    virtual_nodes=_finite_rows(extras["virtual"].reshape(-1, 2)),
                ),
                wire.step_time(int(round(t / self.dt)), self.dt),
            )

    def _end(self) -> None:
        """Announce the end of the run, then wait (at most DRAIN_S) for the last diagnostics of
        every node of the last round before writing the outputs."""
        self.phase = "draining"
        self.wall_end = time.perf_counter()
        if self.pace_timer is not None:
            self.pace_timer.cancel()
        self.phase_deadline = time.monotonic() + DRAIN_S
        end = np.zeros(Obs.WIDTH)
        end[Obs.STEP] = wire.END_OF_RUN_STEP
        end[Obs.NOISE_VAR] = 1.0
        for p in self.obs_pubs:
            p.publish(wire.observation_msg(end))

    def _end_unacknowledged(self) -> list[int]:
        """Nodes whose observation reader is matched but has not acknowledged every sample,
        the end of the run included. A node the world stopped waiting for (it missed a
        deadline: a slow or stalled process) may still be running; the world must not leave
        before the end reached it, or it never stops: the end is a volatile sample that
        nobody resends once the world's writer is gone. A node whose final diagnostics are
        in has had the end; another reader of its topic (a recorder) is not waited for."""
        now = Duration(seconds=0)
        return [
            i
            for i, p in enumerate(self.obs_pubs)
            if i not in self.final_diagnostics
            and i not in self.process_ended
            and p.get_subscription_count() > 0
            and not p.wait_for_all_acked(now)
        ]

    def _drained(self) -> bool:
        """The final diagnostics of the last round's nodes are in and every node that is
        still matched has acknowledged the end of the run (a node that leaves is unmatched)."""
        waited = self.last_reporters - self.process_ended
        return waited <= self.final_diagnostics and not self._end_unacknowledged()

    def _finish_end(self) -> None:
        if self.phase == "done":
            return
        self.phase = "done"
        self.write_outputs()
        self._say_overruns()
        if self.failed or self.absent_at_start or self.dropped or self.sensor_invalid_total():
            self.get_logger().info(
                f"absent at the start {self.absent_at_start}, failed nodes "
                f"{sorted(self.failed)}, rejoined {sorted(self.rejoined)}; "
                f"the world dropped {dict(self.dropped)}; the sensor nodes dropped "
                f"{self.sensor_drop_totals()}"
            )
        if not self.done.done():
            self.done.set_result(self.step)

    def _real_time_figures(self) -> dict[str, float | int | None]:
        """The summary's real-time figures: how far behind the run fell, how many steps
        overran their period, and the least period that would have kept 9 in 10 and all of
        the fully answered steps in time (None without one)."""
        needs = np.array(self.step_needs_s)
        return {
            "behind_real_time_s": round(self.behind_real_time_s, 4),
            "overrun_steps": len(self.overrun_steps),
            "least_period_9_in_10_s": round(float(np.quantile(needs, 0.9)), 4)
            if needs.size
            else None,
            "least_period_all_s": round(float(needs.max()), 4) if needs.size else None,
        }

    def _say_overruns(self) -> None:
        """Real time: warn that the run fell behind, if a step overran its period."""
        if not self.overrun_steps:
            return
        f = self._real_time_figures()
        least = (
            f"; the fully answered steps needed up to {f['least_period_all_s']:g} s, 9 in 10 "
            f"of them {f['least_period_9_in_10_s']:g} s: a step_period_s of at least that keeps "
            "such a run in time on this machine as loaded now"
            if f["least_period_all_s"] is not None
            else ""
        )
        self.get_logger().warn(
            f"real time not kept: {len(self.overrun_steps)} of the {self.steps - 1} steps "
            "after step 0 overran "
            f"step_period_s {self.period:g} s (a round of answers took longer than its share "
            f"of the period: the lockstep's deadline instead, no node failed for it) and the "
            f"run fell up to {self.behind_real_time_s:.3g} s behind{least}"
        )

    def sensor_drop_totals(self) -> dict[str, int]:
        """Invalid messages the sensor nodes dropped, by reason, summed over nodes."""
        total: Counter[str] = Counter()
        for counts in self.sensor_drops.values():
            total.update({k: v for k, v in counts.items() if k != wire.RADIO_LOST_KEY})
        return dict(sorted(total.items()))

    def sensor_invalid_total(self) -> int:
        """Number of invalid messages all sensor nodes dropped."""
        return sum(self.sensor_drop_totals().values())

    def write_outputs(self) -> None:
        """Write summary.json and run.npz of what has been recorded so far."""
        # a Ctrl-C can land while a step is being added: only whole steps are written
        if not self.output_dir or not self.recorder.trim():
            return
        arrays = self.recorder.arrays()
        end = self.wall_end or time.perf_counter()
        wall = end - self.wall_start if self.wall_start else 0.0
        summary = summarize(
            arrays,
            self.scenario,
            "ros",
            wall,
            extra={
                "absent_at_start": self.absent_at_start,
                "failed_nodes": sorted(self.failed),
                "rejoined_nodes": sorted(self.rejoined),
                "joined_late": sorted(self.joined_late),
                "dropped_messages": dict(self.dropped),
                "sensor_dropped_messages": self.sensor_drop_totals(),
                "sensor_dropped_by_node": {
                    str(i): _invalid(c) for i, c in sorted(self.sensor_drops.items()) if _invalid(c)
                },
                "radio_lost_reports": sum(
                    c.get(wire.RADIO_LOST_KEY, 0) for c in self.sensor_drops.values()
                ),
                "step_deadline_s": round(self._deadline(), 4),
                "step_period_s": self.period,
                **(self._real_time_figures() if self.period else {}),
                # every step recorded: also after a Ctrl-C in the drain that follows
                "complete": len(arrays["t"]) == self.steps,
            },
        )
        try:
            where, why_not = write_run_or_rescue(self.output_dir, summary, arrays)
        except RecordLostError as exc:  # a full disk, its temporary folder's too
            self.write_failed = True
            self.get_logger().error(f"the record of {len(arrays['t'])} steps is lost: {exc}")
            return
        if why_not is None and self.overwrite:
            self.remove_earlier_run_files()
        if why_not is not None:  # nothing recorded is lost, and the exit code is 1
            self.write_failed = True
            self.get_logger().error(
                f"could not write the record into {self.output_dir} ({why_not}): it is in "
                f"{where} instead (summary.json, run.npz)"
            )

    def remove_earlier_run_files(self) -> None:
        """With `overwrite`, once this run's record is written: the files of the earlier
        run output_dir held (its logs/, params.yaml, report pictures) go, but the parameter
        file this world reads and, if its output goes into output_dir's logs/ (a launcher's
        run), those logs. A world started by hand kept them beside its own record."""
        in_use = [*self.parameter_files, *files_written_by(OUTPUT_FDS)]
        logs = (Path(self.output_dir) / LOGS_FOLDER).resolve()
        own_logs = any(p.resolve().parent == logs for p in in_use)
        keep = (*RUN_FILES, LOGS_FOLDER) if own_logs else RUN_FILES
        removed = remove_earlier_run_files(self.output_dir, keep=keep, spare=in_use)
        if removed:
            self.get_logger().info(
                f"overwrite: removed the earlier run's {', '.join(removed)} from {self.output_dir}"
            )


OUTPUT_FDS = (1, 2)  # stdout and stderr: a launcher's logs/world.log


def files_written_by(fds: tuple[int, ...]) -> list[Path]:
    """The files the file descriptors `fds` of this process write to (Linux: /proc); none
    for a terminal, a pipe or where /proc is not there."""
    files = []
    for fd in fds:
        try:
            target = Path(os.readlink(f"/proc/self/fd/{fd}"))
        except OSError:
            continue
        if target.is_file():
            files.append(target)
    return files


def _finite_rows(points: np.ndarray) -> np.ndarray:
    """The rows of (P, 2) `points` that are finite (a virtual-node record is NaN where none)."""
    return points[np.isfinite(points).all(axis=1)]


def _invalid(counts: dict[str, int]) -> int:
    """Invalid messages in a node's drop counts (the lossy radio's losses left out)."""
    return sum(v for k, v in counts.items() if k != wire.RADIO_LOST_KEY)


def main(args: list[str] | None = None) -> int:
    """Entry point of `ros2 run mstrack_world world_node`."""
    argv = sys.argv if args is None else args
    # a stop signal only sets a flag that spin_until checks twice a second: raised as a
    # KeyboardInterrupt it landed in a callback (the 100 Hz tick), which rclpy logged as
    # "[FATAL] Exception in 'timers' callback" with a traceback on every Ctrl-C
    return run_stopped_by_signals(
        "world_node", args, lambda stop: _serve(argv, stop), interrupt=False
    )


def _serve(argv: list[str], stop: StopRequest) -> int:
    """Run the world of the command line `argv` until the end of the run or a stop; the
    exit code."""
    node = None
    code = 0
    try:
        node = WorldNode(argv)
        executor = make_executor()
        executor.add_node(node)
        spin_until(executor, node.done, stop=stop)
        if not node.started or node.write_failed:  # nothing ran; or the record went elsewhere
            code = 1
    except ParameterError as exc:
        print(f"world_node: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        stop.interrupt = False  # a second Ctrl-C does not cut the writing
        if node is not None:
            node.get_logger().info("interrupted: writing what has been recorded")
            node.write_outputs()
        code = 130
    finally:
        stop.interrupt = False
        # whatever there is to write is written: a teardown caught in Fast DDS's deadlock
        # (README "One node by hand") ends with the stacks and code 1, not a held-up run
        faulthandler.dump_traceback_later(TEARDOWN_LIMIT_S, exit=True)
        if node is not None:
            node.destroy_node()
    return code


if __name__ == "__main__":
    sys.exit(main())

"""Shared by the integration tests: the world node and sensor nodes of a scenario, made in
this process on a given rclpy context."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import NamedTuple

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import Executor
from rclpy.experimental import EventsExecutor
from rclpy.parameter import Parameter
from rclpy.task import Future
from std_msgs.msg import Float64MultiArray

from mstrack_msgs_py import wire
from mstrack_msgs_py.records import ReportColumns as Rep
from mstrack_msgs_py.records import empty_reports
from mstrack_node.sensor_node import SensorNode
from mstrack_world.scenario import Scenario
from mstrack_world.world_node import WorldNode


def ros_parameters(values: dict) -> list[Parameter]:
    """Parameter overrides of `values` (rcl takes no empty lists: they are left out)."""
    return [Parameter(k, value=v) for k, v in values.items() if v != []]


def world_node(scenario: Scenario, context: Context) -> WorldNode:
    """The scenario's world node, on wall-clock time."""
    values = {**scenario.world, **scenario.shared, "use_sim_time": False}
    return WorldNode(context=context, parameter_overrides=ros_parameters(values))


def sensor_node(scenario: Scenario, context: Context, node_id: int, **extra) -> SensorNode:
    """Sensor node `node_id` of the scenario, with `extra` parameters."""
    values = {**scenario.shared, "node_id": node_id, **extra}
    return SensorNode(node_id=node_id, context=context, parameter_overrides=ros_parameters(values))


def spin_until_done(executor: Executor, future: Future, guard_s: float) -> bool:
    """Spin until `future` is done or `guard_s` seconds have passed; whether it is done."""
    guard = time.monotonic() + guard_s
    while not future.done() and time.monotonic() < guard:
        executor.spin_once(timeout_sec=0.05)
    return future.done()


def spin_until_all_done(executor: Executor, futures: list[Future], guard_s: float) -> bool:
    """Spin until every one of `futures` is done or `guard_s` seconds have passed; whether
    they all are (a number of spins instead would race with a loaded machine)."""
    guard = time.monotonic() + guard_s
    while not all(f.done() for f in futures) and time.monotonic() < guard:
        executor.spin_once(timeout_sec=0.05)
    return all(f.done() for f in futures)


def shut_down(executor: Executor | None) -> None:
    """Shut the executor down (if made) and destroy its nodes: a node left in this process
    would keep serving its latched (transient-local) viewer topics to later tests in the same
    domain. Shutting the context down is not enough: the nodes of a failed test live on in
    its traceback, which pytest keeps, and stay in the graph. Call it in a `finally`."""
    if executor is None:
        return
    nodes = list(executor.get_nodes())
    executor.shutdown()
    for node in nodes:
        node.destroy_node()


class InProcess(NamedTuple):
    """The nodes `nodes_in_process` made, on their own context and executor."""

    world: WorldNode
    sensors: list[SensorNode]
    executor: EventsExecutor
    context: Context


@contextmanager
def new_context_and_executor() -> Iterator[tuple[Context, EventsExecutor]]:
    """A new rclpy context and an EventsExecutor on it; afterwards, passed or failed, the
    executor's nodes destroyed and the context shut down."""
    context = Context()
    rclpy.init(context=context)
    executor = None
    try:
        executor = EventsExecutor(context=context)
        yield context, executor
    finally:
        shut_down(executor)
        rclpy.shutdown(context=context)


@contextmanager
def nodes_in_process(scenario: Scenario, count: int, **sensor_extra) -> Iterator[InProcess]:
    """The scenario's world and sensor nodes 0..count-1 (with `sensor_extra` parameters) on
    a new context and an EventsExecutor; afterwards, passed or failed, every node destroyed
    (those the test added or took off the executor too) and the context shut down."""
    with new_context_and_executor() as (context, executor):
        sensors: list[SensorNode] = []
        try:
            world = world_node(scenario, context)
            sensors = [sensor_node(scenario, context, i, **sensor_extra) for i in range(count)]
            for node in (world, *sensors):
                executor.add_node(node)
            yield InProcess(world, sensors, executor, context)
        finally:
            for node in sensors:
                if node not in executor.get_nodes():
                    executor.add_node(node)


def report_msg(node_id: int, step: int, position: np.ndarray) -> Float64MultiArray:
    """A well-formed uplink report of `node_id` at `step` and `position`, without estimate."""
    row = empty_reports(1)
    row[0, [Rep.ID, Rep.STEP, Rep.NOISE_VAR]] = node_id, step, 0.1
    row[0, [Rep.X, Rep.Y]] = position
    return wire.reports_msg(row)

"""The wire contract: topic names, QoS profiles, the fixed frame and the conversions between
the project's rows (see `records`) and standard ROS 2 messages. Documented in WIRE.md."""

from __future__ import annotations

import array
import math
from collections.abc import Iterable

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TwistStamped
from rcl_interfaces.msg import Parameter, ParameterEvent, ParameterType, ParameterValue
from rclpy.parameter import parameter_value_to_python
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from mstrack_msgs_py.records import ObservationColumns, ReportColumns

FIXED_FRAME = "map"
CLOCK_TOPIC = "/clock"
UPLINK_TOPIC = "/mstrack/radio/uplink"
DOWNLINK_TOPIC = "/mstrack/radio/downlink"
DIAGNOSTICS_TOPIC = "/mstrack/diagnostics"
WORLD_PARAMETERS_TOPIC = "/mstrack/world_parameters"
MAX_WORLD_PARAMETERS = 256  # a world parameters message with more entries is dropped
WORLD_PARAMETER_TYPES = (  # the types of the shared parameters (ParamSpec.kind)
    ParameterType.PARAMETER_BOOL,
    ParameterType.PARAMETER_INTEGER,
    ParameterType.PARAMETER_DOUBLE,
    ParameterType.PARAMETER_STRING,
    ParameterType.PARAMETER_DOUBLE_ARRAY,
)
RADIO_LOST_KEY = "radio_lost"  # diagnostics key: reports lost by the lossy radio (--drop)
FINAL_KEY = "end_of_run"  # diagnostics key: "1" in a node's last diagnostics of the run
MAX_DIAGNOSTIC_VALUES = 64  # a status with more key/value pairs is dropped
MAX_DIAGNOSTIC_KEY_CHARS = 100  # and so is one with a longer key (the keys reach summary.json)
MAX_SCAN_BEAMS = 100_000  # the most beams a range scan may have (scenario `scan_beams`)
WORLD_NODE_NAME = "world"
END_OF_RUN_STEP = -1.0  # an observation with this step tells the node the run is over
HELLO_STEP = -1.0  # a report with this step announces a node that is ready

LOCKSTEP_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
# The world hears every node on one topic: deep enough for a whole step of all nodes.
UPLINK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

# The world's shared parameters, latched: a node that comes up later still gets them.
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)


def sensor_node_name(node_id: int) -> str:
    """ROS node name of sensor `node_id`."""
    return f"sensor_{node_id}"


def observation_topic(node_id: int) -> str:
    """World -> sensor: the node's pose and measurement of the step."""
    return f"/mstrack/{sensor_node_name(node_id)}/observation"


def observed_node_ids(topic_names: Iterable[str]) -> list[int]:
    """The node ids of the observation topics among `topic_names` (`observation_topic`),
    sorted: the nodes a running world has."""
    ids = set()
    for name in topic_names:
        head, sep, tail = name.partition("/mstrack/sensor_")
        number, slash, rest = tail.partition("/")
        if not head and sep and slash and rest == "observation" and number.isdigit():
            ids.add(int(number))
    return sorted(ids)


def id_ranges(ids: list[int]) -> str:
    """Sorted ids as runs: [0, 1, 2, 5] -> "0..2, 5"."""
    runs: list[list[int]] = []
    for i in ids:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(f"{a}..{b}" if b > a else f"{a}" for a, b in runs)


def cmd_topic(node_id: int) -> str:
    """Sensor -> world: the node's control input of the step."""
    return f"/mstrack/{sensor_node_name(node_id)}/cmd_vel"


def scan_topic(node_id: int) -> str:
    """World -> sensor: the node's range scan of the step (sensor_msgs/LaserScan)."""
    return f"/mstrack/{sensor_node_name(node_id)}/scan"


def scan_frame(node_id: int) -> str:
    """Frame of a node's scan: origin at the node, axes parallel to `map` (no rotation)."""
    return f"{sensor_node_name(node_id)}_scan"


def scan_msg(
    node_id: int,
    step: int,
    dt: float,
    ranges: np.ndarray,
    angle_min: float,
    angle_increment: float,
    range_max: float,
    exits: np.ndarray | None = None,
) -> LaserScan:
    """A node's map-aligned range scan as a LaserScan; beams without a return are +inf.
    `exits` (a node inside an obstacle: how far along each beam it leaves the obstacles)
    go into `intensities`, which stay empty otherwise."""
    msg = LaserScan()
    msg.header.stamp = step_time(step, dt)
    msg.header.frame_id = scan_frame(node_id)
    msg.angle_min = float(angle_min)
    msg.angle_increment = float(angle_increment)
    msg.angle_max = float(np.float32(angle_min) + np.float32(angle_increment) * (len(ranges) - 1))
    msg.range_min = 0.0
    msg.range_max = float(range_max)
    data = array.array("f")
    data.frombytes(np.ascontiguousarray(ranges, dtype=np.float32).tobytes())
    msg.ranges = data
    if exits is not None:
        inner = array.array("f")
        inner.frombytes(np.ascontiguousarray(exits, dtype=np.float32).tobytes())
        msg.intensities = inner
    return msg


def _float32_values(raw: array.array | list[float]) -> np.ndarray:
    """A LaserScan's float32 sequence (an array.array from rclpy, or a list) as float64."""
    values = (
        np.frombuffer(raw, dtype=np.float32)
        if isinstance(raw, array.array)
        else np.asarray(raw, np.float32)
    )
    return values.astype(np.float64)


def scan_exits_from_msg(msg: LaserScan, beams: int) -> np.ndarray | None:
    """The exits a scan carries in `intensities` as float64 (None when empty: the node is
    not inside an obstacle); WireError if they break the contract."""
    exits = _float32_values(msg.intensities)
    if exits.size == 0:
        return None
    if exits.size != beams:
        raise WireError(f"{exits.size} intensities for {beams} ranges (want none or one a beam)")
    if np.any(np.isnan(exits)) or np.any(exits < 0):
        raise WireError("NaN or negative intensities (want exit distances >= 0, or +inf)")
    return exits


def scan_from_msg(
    msg: LaserScan, node_id: int, dt: float
) -> tuple[int, np.ndarray, float, float, float]:
    """(step, ranges as float64, angle_min, angle_increment, range_max) of a scan;
    WireError if it breaks the contract."""
    if msg.header.frame_id != scan_frame(node_id):
        raise WireError(f"frame '{msg.header.frame_id}' is not '{scan_frame(node_id)}'")
    ranges = _float32_values(msg.ranges)
    a0, da, rmax = float(msg.angle_min), float(msg.angle_increment), float(msg.range_max)
    if not 0 < ranges.size <= MAX_SCAN_BEAMS:
        raise WireError(f"{ranges.size} ranges (want 1-{MAX_SCAN_BEAMS})")
    if not (np.isfinite(a0) and abs(a0) <= 2.0 * np.pi):
        raise WireError(f"angle_min {a0} (want a finite angle within [-2 pi, 2 pi])")
    # float32(2 pi / n) may round up: a full turn of n beams is allowed a little slack
    if not (np.isfinite(da) and 0 < da and ranges.size * da <= 2.0 * np.pi * (1.0 + 1e-6)):
        raise WireError(f"angle_increment {da} (want > 0 and at most one turn over the beams)")
    if not (np.isfinite(rmax) and rmax > 0):
        raise WireError(f"range_max {rmax} (want finite and > 0)")
    if np.any(np.isnan(ranges)) or np.any(ranges < 0):
        raise WireError("NaN or negative ranges")
    return time_to_step(msg.header.stamp, dt), ranges, a0, da, rmax


def step_time(step: int, dt: float) -> Time:
    """Simulated time of `step` as a builtin_interfaces/Time."""
    ns = int(round(step * dt * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def time_to_step(stamp: Time, dt: float) -> int:
    """The step whose simulated time is `stamp`."""
    return int(round((stamp.sec + stamp.nanosec * 1e-9) / dt))


def rows_to_msg(rows: np.ndarray, label: str) -> Float64MultiArray:
    """A (R, W) float64 array as a Float64MultiArray with dims [rows, `label` columns]."""
    rows = np.ascontiguousarray(rows, dtype=np.float64)
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label="rows", size=rows.shape[0], stride=rows.size),
        MultiArrayDimension(label=label, size=rows.shape[1], stride=rows.shape[1]),
    ]
    data = array.array("d")
    data.frombytes(rows.tobytes())
    msg.data = data
    return msg


class WireError(ValueError):
    """A message that does not follow the contract."""


def msg_to_rows(msg: Float64MultiArray, width: int, max_rows: int) -> np.ndarray:
    """The (R, width) rows of a Float64MultiArray; WireError if its shape is wrong."""
    raw = msg.data
    data = (
        np.frombuffer(raw, dtype=np.float64)
        if isinstance(raw, array.array)
        else np.asarray(raw, float)
    )
    if data.size % width or data.size // width > max_rows:
        raise WireError(f"{data.size} values do not form at most {max_rows} rows of {width}")
    dims = msg.layout.dim
    if len(dims) == 2 and (dims[0].size * dims[1].size != data.size or dims[1].size != width):
        raise WireError(
            f"layout {dims[0].size}x{dims[1].size} does not match "
            f"{data.size} values of width {width}"
        )
    return data.reshape(-1, width)


def observation_msg(row: np.ndarray) -> Float64MultiArray:
    """One node's observation row as a message."""
    return rows_to_msg(row[None, :], "step,x,y,detected,z,noise_var")


def observation_from_msg(msg: Float64MultiArray) -> np.ndarray:
    """The observation row (ObservationColumns.WIDTH,) of a message."""
    return msg_to_rows(msg, ObservationColumns.WIDTH, 1)[0]


REPORT_LABEL = "id,step,x,y,detected,z,noise_var,active,mean[4],cov[16],wake[8]"


def reports_msg(rows: np.ndarray) -> Float64MultiArray:
    """Report rows as a message (uplink: one row; downlink: all rows of a step)."""
    return rows_to_msg(rows.reshape(-1, ReportColumns.WIDTH), REPORT_LABEL)


def reports_from_msg(msg: Float64MultiArray, max_rows: int) -> np.ndarray:
    """The report rows of a message."""
    return msg_to_rows(msg, ReportColumns.WIDTH, max_rows)


def cmd_msg(step: int, dt: float, displacement: np.ndarray) -> TwistStamped:
    """A control input u (m per step) as a velocity u/dt in the fixed frame."""
    msg = TwistStamped()
    msg.header.stamp = step_time(step, dt)
    msg.header.frame_id = FIXED_FRAME
    msg.twist.linear.x = float(displacement[0] / dt)
    msg.twist.linear.y = float(displacement[1] / dt)
    return msg


def cmd_from_msg(msg: TwistStamped, dt: float) -> tuple[int, np.ndarray]:
    """(step, displacement u) of a control message; WireError if it breaks the contract."""
    if msg.header.frame_id != FIXED_FRAME:
        raise WireError(f"frame '{msg.header.frame_id}' is not the fixed frame '{FIXED_FRAME}'")
    u = np.array([msg.twist.linear.x, msg.twist.linear.y]) * dt
    if not np.all(np.isfinite(u)):
        raise WireError("non-finite velocity")
    return time_to_step(msg.header.stamp, dt), u


def world_parameters_msg(
    values: dict[str, bool | int | float | str | list[float]], node: str, stamp: Time
) -> ParameterEvent:
    """The world's shared parameters as a ParameterEvent: every one in `new_parameters`,
    typed, `node` the world's fully qualified name."""
    out = []
    for name, value in values.items():
        v = ParameterValue()
        if isinstance(value, bool):
            v.type, v.bool_value = ParameterType.PARAMETER_BOOL, value
        elif isinstance(value, int):
            v.type, v.integer_value = ParameterType.PARAMETER_INTEGER, value
        elif isinstance(value, float):
            v.type, v.double_value = ParameterType.PARAMETER_DOUBLE, value
        elif isinstance(value, str):
            v.type, v.string_value = ParameterType.PARAMETER_STRING, value
        else:
            v.type = ParameterType.PARAMETER_DOUBLE_ARRAY
            v.double_array_value = [float(x) for x in value]
        out.append(Parameter(name=name, value=v))
    return ParameterEvent(stamp=stamp, node=node, new_parameters=out)


def world_parameters_from_msg(
    msg: ParameterEvent,
) -> dict[str, bool | int | float | str | list[float]]:
    """{name: value} of a world parameters message; WireError if it does not follow the
    contract (more than MAX_WORLD_PARAMETERS, a name twice, a type other than bool,
    integer, double, string or double array, a number that is not finite)."""
    if len(msg.new_parameters) > MAX_WORLD_PARAMETERS:
        raise WireError(f"{len(msg.new_parameters)} parameters (at most {MAX_WORLD_PARAMETERS})")
    values: dict[str, bool | int | float | str | list[float]] = {}
    for param in msg.new_parameters:
        if param.name in values:
            raise WireError(f"parameter {param.name!r} twice")
        if param.value.type not in WORLD_PARAMETER_TYPES:
            raise WireError(f"parameter {param.name!r} has type {param.value.type}")
        value = values[param.name] = parameter_value_to_python(param.value)
        numbers = value if isinstance(value, list) else [] if isinstance(value, str) else [value]
        if not all(math.isfinite(x) for x in numbers):
            raise WireError(f"parameter {param.name!r} is not finite")
    return values


def diagnostics_msg(
    node_id: int,
    dropped: dict[str, int],
    radio_lost: int,
    name: str,
    final: bool = False,
    stamp: Time | None = None,
) -> DiagnosticArray:
    """A sensor node's drop counts: one DiagnosticStatus, hardware_id = the node id, one
    KeyValue per drop reason (value: the count), `radio_lost` (reports the lossy radio
    dropped) and, in the node's last diagnostics of the run, `end_of_run` = 1; the header
    stamped `stamp` (the node's clock: simulated time in a run)."""
    total = sum(dropped.values())
    status = DiagnosticStatus(
        level=DiagnosticStatus.WARN if total else DiagnosticStatus.OK,
        name=name,
        hardware_id=str(node_id),
        message=f"dropped {total} invalid messages, lost {radio_lost} reports",
        values=[KeyValue(key=k, value=str(v)) for k, v in sorted(dropped.items())]
        + [KeyValue(key=RADIO_LOST_KEY, value=str(radio_lost))]
        + ([KeyValue(key=FINAL_KEY, value="1")] if final else []),
    )
    msg = DiagnosticArray(status=[status])
    if stamp is not None:
        msg.header.stamp = stamp
    return msg


def diagnostics_from_msg(msg: DiagnosticArray, max_id: int) -> list[tuple[int, dict[str, int]]]:
    """(node id, {reason: count}) of each status; WireError if any does not follow the
    contract (id not an integer in [0, max_id), a count not a non-negative integer, a key
    longer than MAX_DIAGNOSTIC_KEY_CHARS)."""
    out = []
    if len(msg.status) > max_id:
        raise WireError(f"{len(msg.status)} statuses for {max_id} nodes")
    for status in msg.status:
        try:
            node_id = int(status.hardware_id)
            counts = {kv.key: int(kv.value) for kv in status.values}
        except ValueError:
            raise WireError(f"status {status.name!r} is not a node's drop counts") from None
        if not 0 <= node_id < max_id:
            raise WireError(f"unknown node id {node_id}")
        if len(counts) > MAX_DIAGNOSTIC_VALUES or any(v < 0 for v in counts.values()):
            raise WireError(f"status of node {node_id} has bad counts")
        if any(len(key) > MAX_DIAGNOSTIC_KEY_CHARS for key in counts):
            raise WireError(f"status of node {node_id} has a key of over 100 characters")
        out.append((node_id, counts))
    return out

"""Viewer messages of the wire contract (WIRE.md, "Visualization"): markers built from numpy
arrays of points and segments, and estimates as PoseWithCovarianceStamped, all in the fixed
frame. Only message packages and numpy are imported."""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, PointStamped, PoseWithCovarianceStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker

from mstrack_msgs_py.wire import FIXED_FRAME

MARKERS_TOPIC = "/mstrack/markers"
ESTIMATE_TOPIC = "/mstrack/estimate"
TARGET_TOPIC = "/mstrack/target"
MARKER_Z = 0.0  # everything lies in the plane z = 0

# Viewers may join late and show the last steps: keep them (transient local), reliably.
VIZ_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

RGBA = tuple[float, float, float, float]


def node_estimate_topic(node_id: int) -> str:
    """The estimate of one sensor node (published only with visualization_per_node)."""
    return f"/mstrack/sensor_{node_id}/estimate"


def header(stamp: Time) -> Header:
    """A header in the fixed frame."""
    return Header(stamp=stamp, frame_id=FIXED_FRAME)


def _points(xy: np.ndarray) -> list[Point]:
    xy = np.asarray(xy, float).reshape(-1, 2)
    return [Point(x=x, y=y, z=MARKER_Z) for x, y in xy.tolist()]


def _color(rgba: RGBA) -> ColorRGBA:
    return ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _marker(hdr: Header, ns: str, kind: int, scale: tuple[float, float, float]) -> Marker:
    m = Marker(header=hdr, ns=ns, id=0, type=kind, action=Marker.ADD)
    m.pose.orientation.w = 1.0
    m.scale.x, m.scale.y, m.scale.z = scale
    return m


def segments_marker(hdr: Header, ns: str, segments: np.ndarray, rgba: RGBA, width: float) -> Marker:
    """A LINE_LIST of (S, 2, 2) segments."""
    m = _marker(hdr, ns, Marker.LINE_LIST, (width, 0.0, 0.0))
    m.color = _color(rgba)
    m.points = _points(segments)
    return m


def strip_marker(hdr: Header, ns: str, points: np.ndarray, rgba: RGBA, width: float) -> Marker:
    """A LINE_STRIP through (K, 2) points."""
    m = _marker(hdr, ns, Marker.LINE_STRIP, (width, 0.0, 0.0))
    m.color = _color(rgba)
    m.points = _points(points)
    return m


def spheres_marker(
    hdr: Header, ns: str, points: np.ndarray, colors: list[RGBA] | RGBA, diameter: float
) -> Marker:
    """A SPHERE_LIST at (K, 2) points, one colour for all or one per point."""
    m = _marker(hdr, ns, Marker.SPHERE_LIST, (diameter, diameter, diameter))
    m.points = _points(points)
    if isinstance(colors, list):
        m.color = _color((1.0, 1.0, 1.0, 1.0))
        m.colors = [_color(c) for c in colors]
    else:
        m.color = _color(colors)
    return m


def pose_with_covariance(
    hdr: Header, mean: np.ndarray, cov: np.ndarray
) -> PoseWithCovarianceStamped:
    """An estimate (x, y) with its 2x2 position covariance; the 6x6 covariance holds it in
    its x, y block and zeros elsewhere (z and the orientation are not estimated)."""
    msg = PoseWithCovarianceStamped(header=hdr)
    msg.pose.pose.position.x = float(mean[0])
    msg.pose.pose.position.y = float(mean[1])
    msg.pose.pose.orientation.w = 1.0
    full = np.zeros((6, 6))
    full[:2, :2] = cov[:2, :2]
    msg.pose.covariance = full.reshape(-1).tolist()
    return msg


def point_stamped(hdr: Header, xy: np.ndarray) -> PointStamped:
    """A position in the fixed frame."""
    msg = PointStamped(header=hdr)
    msg.point.x, msg.point.y = float(xy[0]), float(xy[1])
    return msg

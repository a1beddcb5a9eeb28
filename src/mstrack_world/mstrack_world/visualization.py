"""The world's viewer topics (WIRE.md, "Visualization"): one MarkerArray per step, built
layer by layer from a `Scene`, plus the network's estimate and the true target.

Each layer is a function (scene, header) -> markers, listed in `LAYERS`; a new layer
(the plume, say) is one more function there.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
from rclpy.node import Node
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

from mstrack_msgs_py import viz
from mstrack_msgs_py.viz import (
    RGBA,
    segments_marker,
    spheres_marker,
    strip_marker,
)
from mstrack_world.core.scene import (
    ROLE_ACTIVE,
    ROLE_DEAD,
    ROLE_IDLE,
    Scene,
    circle_segments,
    comm_links,
    ellipse_segments,
    rng_edges,
)

ROLE_COLORS: dict[int, RGBA] = {
    ROLE_IDLE: (0.20, 0.40, 0.90, 1.0),
    ROLE_ACTIVE: (1.00, 0.55, 0.00, 1.0),
    ROLE_DEAD: (0.50, 0.50, 0.50, 1.0),
}
SENSING_COLOR: RGBA = (0.20, 0.40, 0.90, 0.25)
LINK_COLOR: RGBA = (0.60, 0.60, 0.60, 0.5)
RNG_COLOR: RGBA = (0.10, 0.65, 0.25, 0.9)
TARGET_COLOR: RGBA = (0.90, 0.10, 0.10, 1.0)
ESTIMATE_COLOR: RGBA = (0.70, 0.10, 0.80, 1.0)
BEST_COLOR: RGBA = (0.0, 0.0, 0.0, 1.0)
OBSTACLE_COLOR: RGBA = (0.35, 0.35, 0.35, 1.0)
VIRTUAL_COLOR: RGBA = (0.90, 0.10, 0.10, 0.8)
VIRTUAL_DIAMETER_M = 1.0
NODE_DIAMETER_M = 3.0
TARGET_DIAMETER_M = 3.0
ESTIMATE_DIAMETER_M = 1.5
MAX_PATH_POINTS = 500  # the target's path marker shows at most this many points

Layer = Callable[[Scene, Header], list[Marker]]


def node_layer(scene: Scene, hdr: Header) -> list[Marker]:
    """Every node as a sphere coloured by role (idle blue, active orange, dead grey)."""
    colors = [ROLE_COLORS[int(r)] for r in scene.roles]
    return [spheres_marker(hdr, "nodes", scene.nodes, colors, NODE_DIAMETER_M)]


def sensing_layer(scene: Scene, hdr: Header) -> list[Marker]:
    """The sensing range of every live node as a circle."""
    segs = circle_segments(scene.nodes[scene.alive], scene.sensing_radius, sides=24)
    return [segments_marker(hdr, "sensing_range", segs, SENSING_COLOR, 0.2)]


def link_layer(scene: Scene, hdr: Header) -> list[Marker]:
    """Communication links: live node pairs within r_c."""
    segs = comm_links(scene.nodes, scene.alive, scene.comm_radius)
    return [segments_marker(hdr, "links", segs, LINK_COLOR, 0.2)]


def rng_layer(scene: Scene, hdr: Header) -> list[Marker]:
    """Edges of the Relative Neighbourhood Graph (the links the network keeps)."""
    segs = rng_edges(scene.nodes, scene.alive, scene.comm_radius)
    return [segments_marker(hdr, "rng", segs, RNG_COLOR, 0.5)]


def path_points(path: np.ndarray, most: int = MAX_PATH_POINTS) -> np.ndarray:
    """At most `most` points of a path, evenly spaced along its steps, first and last kept
    (the strip is sent again every step: a whole path of K steps would cost O(K^2))."""
    if path.shape[0] <= most:
        return path
    return path[np.unique(np.linspace(0, path.shape[0] - 1, most).round().astype(int))]


def target_layer(scene: Scene, hdr: Header) -> list[Marker]:
    """The true target and its path so far."""
    return [
        spheres_marker(hdr, "target", scene.target[None, :], TARGET_COLOR, TARGET_DIAMETER_M),
        strip_marker(hdr, "target_path", path_points(scene.target_path), TARGET_COLOR, 0.4),
    ]


def estimate_layer(scene: Scene, hdr: Header) -> list[Marker]:
    """Each active node's estimate with its 2-sigma covariance ellipse; the best in black."""
    act = scene.active & scene.alive
    means, covs = scene.node_mean[act], scene.node_cov[act]
    markers = [
        spheres_marker(hdr, "estimates", means, ESTIMATE_COLOR, ESTIMATE_DIAMETER_M),
        segments_marker(hdr, "covariance", ellipse_segments(means, covs), ESTIMATE_COLOR, 0.25),
    ]
    best = scene.best
    best_pts = scene.node_mean[best][None, :] if best >= 0 else np.zeros((0, 2))
    markers.append(spheres_marker(hdr, "best_estimate", best_pts, BEST_COLOR, 2.0))
    return markers


def obstacle_layer(scene: Scene, hdr: Header) -> list[Marker]:
    """The obstacles' outlines where they stand in the step (none without obstacles)."""
    return [segments_marker(hdr, "obstacles", scene.obstacles, OBSTACLE_COLOR, 0.4)]


def virtual_layer(scene: Scene, hdr: Header) -> list[Marker]:
    """The virtual nodes every node derived from its range scan in the step (eq. 19)."""
    return [
        spheres_marker(hdr, "virtual_nodes", scene.virtual_nodes, VIRTUAL_COLOR, VIRTUAL_DIAMETER_M)
    ]


LAYERS: tuple[Layer, ...] = (
    obstacle_layer,
    sensing_layer,
    link_layer,
    rng_layer,
    node_layer,
    target_layer,
    estimate_layer,
    virtual_layer,
)


def scene_markers(scene: Scene, hdr: Header, layers: tuple[Layer, ...] = LAYERS) -> MarkerArray:
    """All layers of one step as one MarkerArray (each marker replaces its predecessor)."""
    return MarkerArray(markers=[m for layer in layers for m in layer(scene, hdr)])


class WorldVisualization:
    """The world's viewer publishers: markers, the network's estimate, the true target and,
    optionally, each node's estimate; one message of each per step."""

    def __init__(self, node: Node, node_count: int, per_node: bool) -> None:
        self.markers = node.create_publisher(MarkerArray, viz.MARKERS_TOPIC, viz.VIZ_QOS)
        self.estimate = node.create_publisher(
            PoseWithCovarianceStamped, viz.ESTIMATE_TOPIC, viz.VIZ_QOS
        )
        self.target = node.create_publisher(PointStamped, viz.TARGET_TOPIC, viz.VIZ_QOS)
        self.node_estimates = (
            [
                node.create_publisher(
                    PoseWithCovarianceStamped, viz.node_estimate_topic(i), viz.VIZ_QOS
                )
                for i in range(node_count)
            ]
            if per_node
            else []
        )

    @property
    def topics(self) -> list[str]:
        """Names of the topics published."""
        return [p.topic_name for p in (self.markers, self.estimate, self.target)] + [
            p.topic_name for p in self.node_estimates
        ]

    def publish(self, scene: Scene, stamp: Time) -> None:
        """Publish one step."""
        hdr = viz.header(stamp)
        self.markers.publish(scene_markers(scene, hdr))
        self.target.publish(viz.point_stamped(hdr, scene.target))
        if scene.best >= 0:
            b = scene.best
            self.estimate.publish(
                viz.pose_with_covariance(hdr, scene.node_mean[b], scene.node_cov[b])
            )
        for i, pub in enumerate(self.node_estimates):
            if scene.active[i] and scene.alive[i]:
                pub.publish(viz.pose_with_covariance(hdr, scene.node_mean[i], scene.node_cov[i]))

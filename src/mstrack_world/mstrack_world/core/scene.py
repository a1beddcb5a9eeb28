"""The geometry of what a viewer shows, computed with numpy from one recorded step: node
roles, communication links, RNG edges, sensing-range circles, covariance ellipses, obstacle
outlines and virtual nodes.
Pure numpy (no rclpy); `mstrack_world.visualization` turns it into marker messages and
`mstrack_world.report` into figures."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mstrack_node.core.connectivity import rng_neighbours

ROLE_IDLE, ROLE_ACTIVE, ROLE_DEAD = 0, 1, 2
ELLIPSE_SIGMA = 2.0  # covariance ellipses are drawn at 2 standard deviations


@dataclass(frozen=True)
class Scene:
    """One step as a viewer sees it (everything in the fixed frame, metres)."""

    step: int
    t: float
    nodes: np.ndarray  # (N, 2)
    alive: np.ndarray  # (N,) bool: reported this step
    active: np.ndarray  # (N,) bool: holds a track
    node_mean: np.ndarray  # (N, 2) estimates of active nodes (rows of idle nodes unused)
    node_cov: np.ndarray  # (N, 2, 2)
    target: np.ndarray  # (2,)
    target_path: np.ndarray  # (K, 2) the target's positions so far
    best: int  # index of the node with the best estimate, -1 if none
    comm_radius: float
    sensing_radius: float
    # (S, 2, 2) outline segments of the obstacles as they stood (`obstacle_segments`)
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    virtual_nodes: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (V, 2)

    def __post_init__(self) -> None:
        n = self.nodes.shape[0]
        if self.nodes.shape != (n, 2) or np.shape(self.target) != (2,):
            raise ValueError(
                f"a Scene takes nodes (N, 2) and target (2,) positions; got nodes "
                f"{self.nodes.shape} and target {np.shape(self.target)}"
            )

    @property
    def roles(self) -> np.ndarray:
        """ROLE_IDLE, ROLE_ACTIVE or ROLE_DEAD per node."""
        roles = np.where(self.active, ROLE_ACTIVE, ROLE_IDLE)
        return np.where(self.alive, roles, ROLE_DEAD)


def pairwise_distances(points: np.ndarray) -> np.ndarray:
    """(N, N) Euclidean distances."""
    diff = points[:, None, :] - points[None, :, :]
    return np.sqrt((diff**2).sum(axis=-1))


def comm_links(nodes: np.ndarray, alive: np.ndarray, comm_radius: float) -> np.ndarray:
    """(L, 2, 2) segments between live nodes within the communication radius (i < j)."""
    d = pairwise_distances(nodes)
    ok = (d <= comm_radius) & alive[:, None] & alive[None, :]
    i, j = np.nonzero(np.triu(ok, k=1))
    return np.stack([nodes[i], nodes[j]], axis=1)


def rng_edges(nodes: np.ndarray, alive: np.ndarray, comm_radius: float) -> np.ndarray:
    """(E, 2, 2) edges of the Relative Neighbourhood Graph of the live nodes (i < j),
    computed with the algorithm core's own rule over all nodes at once."""
    n = nodes.shape[0]
    nbr = np.broadcast_to(nodes[None, :, :], (n, n, 2))
    mask = ~np.eye(n, dtype=bool) & alive[:, None] & alive[None, :]
    edges = rng_neighbours(nodes, nbr, mask, comm_radius)
    i, j = np.nonzero(np.triu(edges & edges.T, k=1))
    return np.stack([nodes[i], nodes[j]], axis=1)


def circle_segments(centres: np.ndarray, radius: float, sides: int = 32) -> np.ndarray:
    """(C * sides, 2, 2) segments of circles of `radius` around each centre."""
    a = np.linspace(0.0, 2.0 * np.pi, sides + 1)
    ring = radius * np.stack([np.cos(a), np.sin(a)], axis=-1)  # (sides+1, 2)
    pts = centres[:, None, :] + ring[None, :, :]
    return np.stack([pts[:, :-1], pts[:, 1:]], axis=2).reshape(-1, 2, 2)


def obstacle_segments(
    disks: np.ndarray, polygons: Sequence[np.ndarray], sides: int = 32
) -> np.ndarray:
    """(S, 2, 2) outline segments of disks (D, 3+: cx, cy, r, ...) and of polygons (each
    (M, 2) vertices, closed here)."""
    a = np.linspace(0.0, 2.0 * np.pi, sides + 1)
    unit = np.stack([np.cos(a), np.sin(a)], axis=-1)  # (sides+1, 2)
    rings = disks[:, None, :2] + disks[:, None, 2:3] * unit[None, :, :]  # (D, sides+1, 2)
    parts = [np.stack([rings[:, :-1], rings[:, 1:]], axis=2).reshape(-1, 2, 2)]
    parts += [np.stack([v, np.roll(v, -1, axis=0)], axis=1) for v in polygons]
    return np.concatenate(parts).reshape(-1, 2, 2)


def ellipse_points(
    means: np.ndarray, covs: np.ndarray, sigma: float = ELLIPSE_SIGMA, sides: int = 32
) -> np.ndarray:
    """(A, sides+1, 2) closed outlines of the `sigma` ellipses of 2x2 covariances."""
    if means.shape[0] == 0:
        return np.zeros((0, sides + 1, 2))
    vals, vecs = np.linalg.eigh(0.5 * (covs + np.swapaxes(covs, 1, 2)))
    axes = vecs * (sigma * np.sqrt(np.maximum(vals, 0.0)))[:, None, :]  # (A, 2, 2) columns
    a = np.linspace(0.0, 2.0 * np.pi, sides + 1)
    unit = np.stack([np.cos(a), np.sin(a)], axis=0)  # (2, sides+1)
    return means[:, None, :] + np.swapaxes(axes @ unit, 1, 2)


def ellipse_segments(
    means: np.ndarray, covs: np.ndarray, sigma: float = ELLIPSE_SIGMA, sides: int = 32
) -> np.ndarray:
    """(A * sides, 2, 2) segments of the covariance ellipses."""
    pts = ellipse_points(means, covs, sigma, sides)
    return np.stack([pts[:, :-1], pts[:, 1:]], axis=2).reshape(-1, 2, 2)

"""One-hop neighbours, the Relative Neighbourhood Graph, the connectivity potential U and the
feasible set of a step that keeps every RNG edge within the communication radius.

phi (eq. 4) is chosen here, the paper leaves it open:
    phi(d) = -((d - d0)_+ / (r_c - d0))^2,   d0 = stretch_start * r_c,
zero while an edge is slack and falling quadratically as it stretches towards r_c.
Connectivity itself does not rest on phi: every step keeps node i within r_c/2 of the
midpoint of each RNG edge (i, j) of the previous step, and j does the same, so the edge
stays no longer than r_c whatever both ends do. The RNG contains the Euclidean minimum
spanning tree of the disc graph, so the network stays connected.
"""

from __future__ import annotations

import numpy as np

from mstrack_node.core.linalg import planar_norm

EDGE_MARGIN_M = 1e-6  # keeps rounding from pushing a kept edge past r_c


NEAREST_WITNESSES = 4  # witnesses tried first on every edge: the nearest few block most
FIRST_PASS_MIN_TRIPLES = 4096  # below this many (node, edge, witness) triples: one pass


def rng_neighbours(
    own: np.ndarray, nbr: np.ndarray, mask: np.ndarray, comm_radius: float
) -> np.ndarray:
    """RNG edges from each node (B,2) to its one-hop neighbours nbr (B,M,2) under `mask`.

    Edge (i, j) with d_ij <= r_c is kept unless a witness w among i's neighbours has
    max(d_iw, d_jw) < d_ij. Every possible witness lies within d_ij of i, so the test is
    exact with one-hop information only and both ends agree on it. On large batches the
    NEAREST_WITNESSES nearest neighbours are tried first on every edge, then all of them on
    the edges that survive: the same edges (the same comparisons of the same distances),
    without the (B,M,M) arrays of a crowd of nodes.
    """
    d_own = planar_norm(nbr - own[:, None, :])  # (B,M)
    valid = mask & (d_own <= comm_radius)
    b, m = valid.shape
    if m <= NEAREST_WITNESSES or b * m * m < FIRST_PASS_MIN_TRIPLES:
        return valid & ~_witnessed(d_own, valid, nbr, nbr, d_own)
    near = np.argpartition(np.where(valid, d_own, np.inf), NEAREST_WITNESSES - 1, axis=1)
    near = near[:, :NEAREST_WITNESSES]
    first = _witnessed(
        np.take_along_axis(d_own, near, axis=1),
        np.take_along_axis(valid, near, axis=1),
        np.take_along_axis(nbr, near[..., None], axis=1),
        nbr,
        d_own,
    )
    row, slot = np.nonzero(valid & ~first)
    rest = _witnessed(
        d_own[row],
        valid[row],
        nbr[row],
        nbr[row, slot][:, None],
        d_own[row, slot][:, None],
    )
    out = np.zeros_like(valid)
    out[row, slot] = ~rest[:, 0]
    return out


def _witnessed(
    d_w: np.ndarray, valid_w: np.ndarray, pos_w: np.ndarray, pos_j: np.ndarray, d_j: np.ndarray
) -> np.ndarray:
    """Whether some valid witness (d_iw (B,W), valid (B,W), positions (B,W,2)) blocks each
    edge to j (positions (B,J,2), d_ij (B,J)): max(d_iw, d_jw) < d_ij; (B,J)."""
    d_jw = planar_norm(pos_j[:, :, None, :] - pos_w[:, None, :, :])  # (B,J,W)
    return np.any(
        valid_w[:, None, :] & (np.maximum(d_w[:, None, :], d_jw) < d_j[:, :, None]), axis=2
    )


def phi(d: np.ndarray, comm_radius: float, stretch_start: float) -> np.ndarray:
    """Edge potential phi(d) of eq. (4), documented in the module docstring."""
    d0 = stretch_start * comm_radius
    s = np.maximum(d - d0, 0.0) / (comm_radius - d0)
    return -(s**2)


def phi_derivative(d: np.ndarray, comm_radius: float, stretch_start: float) -> np.ndarray:
    """dphi/dd."""
    d0 = stretch_start * comm_radius
    return -2.0 * np.maximum(d - d0, 0.0) / (comm_radius - d0) ** 2


def node_potential(
    own: np.ndarray, nbr: np.ndarray, edges: np.ndarray, comm_radius: float, stretch_start: float
) -> np.ndarray:
    """Node i's share of U: 2 sum_j phi(||eta_i - eta_j||) over its RNG edges (eq. 4, 21).

    own (B,C,2) candidate positions, nbr (B,M,2), edges (B,M) -> (B,C). The factor 2 is
    eq. (21)'s: each edge appears once in i's and once in j's neighbour sum.
    """
    d = planar_norm(own[:, :, None, :] - nbr[:, None, :, :])  # (B,C,M)
    terms = np.where(edges[:, None, :], phi(d, comm_radius, stretch_start), 0.0)
    total = np.zeros(own.shape[:2])
    for m in range(nbr.shape[1]):
        total = total + terms[:, :, m]
    return 2.0 * total


def node_potential_gradient(
    own: np.ndarray, nbr: np.ndarray, edges: np.ndarray, comm_radius: float, stretch_start: float
) -> np.ndarray:
    """dU/deta_i (eq. 21, without obstacles) at candidate positions own (B,C,2)."""
    diff = own[:, :, None, :] - nbr[:, None, :, :]
    d = planar_norm(diff)
    coef = np.where(edges[:, None, :], phi_derivative(d, comm_radius, stretch_start), 0.0)
    coef = coef / np.maximum(d, 1e-12)
    grad = np.zeros(own.shape)
    for m in range(nbr.shape[1]):
        grad = grad + coef[:, :, m, None] * diff[:, :, m]
    return 2.0 * grad


def network_potential(positions: np.ndarray, comm_radius: float, stretch_start: float) -> float:
    """U of the whole network (eq. 4) with RNG edges recomputed at `positions` (N,2)."""
    n = positions.shape[0]
    total = 0.0
    for i in range(n):
        others = np.delete(positions, i, axis=0)
        edges = rng_neighbours(
            positions[i : i + 1], others[None], np.ones((1, n - 1), bool), comm_radius
        )
        d = np.linalg.norm(others - positions[i], axis=1)
        total += float(np.sum(np.where(edges[0], phi(d, comm_radius, stretch_start), 0.0)))
    return total


def _disc_exit(
    origin: np.ndarray, step: np.ndarray, centre: np.ndarray, radius: np.ndarray
) -> np.ndarray:
    """Largest t in [0, 1] with origin + t*step inside the disc for all of [0, t].

    origin (B,1,2) or (B,C,2), step (B,C,2), centre (B,K,2), radius (B,K) -> (B,C,K).
    An origin outside a disc (an RNG edge already longer than r_c - 2 EDGE_MARGIN_M, e.g. a
    layout spaced exactly r_c) counts as on the boundary of the concentric disc through it:
    the node may move inwards only, so the edge does not grow, but it is not frozen.
    """
    rel = origin[:, :, None, :] - centre[:, None, :, :]  # (B,C,K,2)
    w = step[:, :, None, :]
    aa = (w * w).sum(axis=-1)
    bb = (w * rel).sum(axis=-1)
    cc = np.minimum((rel * rel).sum(axis=-1) - radius[:, None, :] ** 2, 0.0)
    disc = bb * bb - aa * cc
    root = (-bb + np.sqrt(np.maximum(disc, 0.0))) / np.where(aa > 0, aa, 1.0)
    return np.where(aa > 0, np.clip(root, 0.0, 1.0), 1.0)


def feasible_fraction(
    own: np.ndarray,
    steps: np.ndarray,
    nbr: np.ndarray,
    edges: np.ndarray,
    comm_radius: float,
    max_step: float,
    field: tuple[float, float, float, float],
) -> np.ndarray:
    """Fraction t in [0,1] of each candidate step (B,C,2) from own (B,2) that stays feasible.

    The feasible set is convex and contains own: the speed disc ||u|| <= max_step, the
    discs of radius r_c/2 around the midpoints of own's RNG edges, and the field box.
    """
    origin = own[:, None, :]
    t = _disc_exit(origin, steps, own[:, None, :], np.full((own.shape[0], 1), max_step))[..., 0]
    if nbr.shape[1]:
        mid = 0.5 * (own[:, None, :] + nbr)
        radius = np.full(edges.shape, 0.5 * comm_radius - EDGE_MARGIN_M)
        t_edge = _disc_exit(origin, steps, mid, radius)
        t_edge = np.where(edges[:, None, :], t_edge, 1.0)
        t = np.minimum(t, t_edge.min(axis=2))
    lo = np.array(field[:2])
    hi = np.array(field[2:])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(steps > 0, (hi - origin) / steps, np.inf)
        t_lo = np.where(steps < 0, (lo - origin) / steps, np.inf)
    t_box = np.clip(np.minimum(t_hi, t_lo).min(axis=-1), 0.0, 1.0)
    return np.minimum(t, t_box)

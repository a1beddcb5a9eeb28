"""What a node makes of its range scan (paper Section III-B): virtual nodes, the obstacle
term phi' of U, and the obstacle part of the feasible set of a step.

The scan is map-aligned: beam b points at angle angle_min + b * angle_increment in `map`
(mstrack_msgs_py/WIRE.md); a range is inf (or beyond range_max) when the beam hits nothing.

Virtual nodes (eq. 19): the hit points that are local minima of the range along the
circular scan and closer than the safe distance delta_3. A straight edge, a disk or a
convex corner gives one; where the surface bends back towards the node (a concave notch, a
corner seen from inside, two obstacles) each surface piece gives its own, as in Fig. 1.
They appear when the node comes within delta_3 and vanish when it leaves.

phi' (eq. 20-21) is chosen here, the paper leaves it open:
    phi'(d) = -((delta_3 - d)_+ / delta_3)^2,
zero beyond delta_3 and falling quadratically as the node approaches the surface.

The guarantee does not rest on phi': every step keeps the node's path at least `margin`
from every hit point of the scan and its end point at least margin + v_o dt from them,
v_o the fastest obstacle speed, so an obstacle that moves by at most v_o dt in the step
still leaves the node `margin` of room. With beams spaced finer than `margin` at the
reach of a step (checked by the scenario), no surface can pass between the hit points.
A node that an obstacle runs over all the same (it had nowhere to go) reads 0 on every
beam; its scan then also carries where each beam leaves the obstacles (`Scans.exits`), and
the node takes the fastest way out (`motion._way_out`) instead of a step of max J.
"""

from __future__ import annotations

import numpy as np

from mstrack_node.core.linalg import planar_norm


def scan_points(
    own: np.ndarray,
    ranges: np.ndarray,
    angle_min: float,
    angle_increment: float,
    range_max: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Hit points (B,A,2) in map of scans ranges (B,A) taken at own (B,2), and which beams hit."""
    r = np.asarray(ranges, float)
    angles = float(angle_min) + float(angle_increment) * np.arange(r.shape[1])
    hit = np.isfinite(r) & (r <= range_max)
    rr = np.where(hit, r, 0.0)
    pts = own[:, None, :] + rr[..., None] * np.stack([np.cos(angles), np.sin(angles)], -1)[None]
    return pts, hit


def nearby(
    points: np.ndarray, hit: np.ndarray, ranges: np.ndarray, reach: float
) -> tuple[np.ndarray, np.ndarray]:
    """The hit points within `reach` of the node, padded to the batch's largest count and in
    beam order: (B,K,2) and mask (B,K)."""
    keep = hit & (np.where(hit, ranges, np.inf) <= reach)
    width = int(keep.sum(axis=1).max()) if keep.size else 0
    slot = np.argsort(~keep, axis=1, kind="stable")[:, :width]
    mask = np.take_along_axis(keep, slot, axis=1)
    pts = np.take_along_axis(points, slot[..., None], axis=1)
    return np.where(mask[..., None], pts, 0.0), mask


def virtual_nodes(
    points: np.ndarray, hit: np.ndarray, ranges: np.ndarray, safe_distance: float, limit: int
) -> tuple[np.ndarray, np.ndarray]:
    """Virtual nodes (eq. 19) of each scan: hit points within safe_distance that are local
    minima of the range along the circular scan (the first beam of a flat minimum), at most
    `limit`, nearest first (ties by beam). Returns (B,limit,2) and a mask (B,limit)."""
    r = np.where(hit, ranges, np.inf)
    prev, nxt = np.roll(r, 1, axis=1), np.roll(r, -1, axis=1)
    minimum = hit & (r < safe_distance) & (r < prev) & (r <= nxt)
    key = np.where(minimum, r, np.inf)
    slot = np.argsort(key, axis=1, kind="stable")[:, :limit]
    mask = np.take_along_axis(minimum, slot, axis=1)
    pts = np.take_along_axis(points, slot[..., None], axis=1)
    if slot.shape[1] < limit:
        pad = limit - slot.shape[1]
        pts = np.concatenate([pts, np.zeros((pts.shape[0], pad, 2))], axis=1)
        mask = np.concatenate([mask, np.zeros((mask.shape[0], pad), bool)], axis=1)
    return np.where(mask[..., None], pts, 0.0), mask


def phi_obstacle(d: np.ndarray, safe_distance: float) -> np.ndarray:
    """phi'(d) of eq. (20), see the module docstring."""
    s = np.maximum(safe_distance - d, 0.0) / safe_distance
    return -(s**2)


def phi_obstacle_derivative(d: np.ndarray, safe_distance: float) -> np.ndarray:
    """dphi'/dd."""
    return 2.0 * np.maximum(safe_distance - d, 0.0) / safe_distance**2


def obstacle_potential(
    cand: np.ndarray, virtual: np.ndarray, mask: np.ndarray, safe_distance: float
) -> np.ndarray:
    """sum_{m,l} phi'(||eta_i - eta'_{m,l}||) (eq. 20) at candidate positions (B,C,2) -> (B,C)."""
    d = planar_norm(cand[:, :, None, :] - virtual[:, None, :, :])
    terms = np.where(mask[:, None, :], phi_obstacle(d, safe_distance), 0.0)
    total = np.zeros(cand.shape[:2])
    for v in range(virtual.shape[1]):  # fixed order: results do not depend on the batch
        total = total + terms[:, :, v]
    return total


def obstacle_potential_gradient(
    cand: np.ndarray, virtual: np.ndarray, mask: np.ndarray, safe_distance: float
) -> np.ndarray:
    """Gradient of obstacle_potential in eta_i (the phi' part of eq. 21); (B,C,2)."""
    diff = cand[:, :, None, :] - virtual[:, None, :, :]
    d = planar_norm(diff)
    coef = np.where(mask[:, None, :], phi_obstacle_derivative(d, safe_distance), 0.0)
    coef = coef / np.maximum(d, 1e-12)
    grad = np.zeros(cand.shape)
    for v in range(virtual.shape[1]):
        grad = grad + coef[:, :, v, None] * diff[:, :, v]
    return grad


def keepout_fraction(
    own: np.ndarray,
    steps: np.ndarray,
    t_max: np.ndarray,
    points: np.ndarray,
    mask: np.ndarray,
    path_radius: float,
    end_radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Largest t <= t_max (B,C) such that the path own -> own + t*step stays path_radius
    from every point (B,K,2) under mask and its end lies end_radius from them.

    A path disc that already holds own (the node is closer than path_radius, which the
    previous step's end condition rules out unless the scan under-sampled a surface) only
    forbids moving closer. Returns (t, feasible); where no t >= 0 is feasible (the end
    condition fails even at t = 0 and no escape lies along the ray) t is 0 and feasible False.
    """
    rel = own[:, None, None, :] - points[:, None, :, :]  # (B,1,K,2)
    w = steps[:, :, None, :]  # (B,C,1,2)
    aa = (w * w).sum(axis=-1)  # (B,C,1)
    bb = (w * rel).sum(axis=-1)  # (B,C,K)
    dist2 = (rel * rel).sum(axis=-1)  # (B,1,K)
    m = mask[:, None, :]
    safe_aa = np.where(aa > 0, aa, 1.0)
    # the path: first entry into a path disc
    cc = dist2 - path_radius**2
    disc = bb * bb - aa * cc
    enter = np.where(
        cc >= 0,
        np.where((bb < 0) & (disc > 0), (-bb - np.sqrt(np.maximum(disc, 0.0))) / safe_aa, np.inf),
        np.where(bb < 0, 0.0, np.inf),
    )
    enter = np.where(m & (aa > 0), enter, np.inf)
    t = np.minimum(t_max, enter.min(axis=2) if enter.shape[2] else np.inf)
    # the end point: outside every open interval (ta, tb) in which it lies in an end disc
    ce = dist2 - end_radius**2
    disc_e = bb * bb - aa * ce
    root = np.sqrt(np.maximum(disc_e, 0.0))
    moving = aa > 0
    ta = np.where(moving, (-bb - root) / safe_aa, np.where(ce < 0, -np.inf, np.inf))
    tb = np.where(moving, (-bb + root) / safe_aa, np.where(ce < 0, np.inf, -np.inf))
    active = m & ((disc_e > 0) | (~moving & (ce < 0)))
    while True:
        inside = active & (ta < t[..., None]) & (t[..., None] < tb)
        if not inside.any():
            break
        t = np.where(inside.any(axis=2), np.where(inside, ta, np.inf).min(axis=2), t)
    feasible = t >= 0
    return np.where(feasible, t, 0.0), feasible

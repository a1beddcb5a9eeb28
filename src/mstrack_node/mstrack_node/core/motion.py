"""The node's objective J = Q + alpha*U - beta*C (eq. 7) and one constrained step of max J.

C (eq. 5) is read as the kinetic energy of the step, m ||u||^2 / (2 dt^2): the paper prints
the difference of two velocities, which contradicts its own words ("kinetic energy ...
determined by the node velocity during dt").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mstrack_node.core.connectivity import (
    feasible_fraction,
    node_potential,
    node_potential_gradient,
)
from mstrack_node.core.linalg import planar_norm
from mstrack_node.core.obstacles import (
    keepout_fraction,
    obstacle_potential,
    obstacle_potential_gradient,
)
from mstrack_node.core.quality import tracking_quality, tracking_quality_gradient
from mstrack_node.core.source import (
    SourceQualityProblem,
    source_quality,
    source_quality_gradient,
)


def kinetic_energy(step: np.ndarray, dt: float, mass: float) -> np.ndarray:
    """C = m ||u||^2 / (2 dt^2) of displacements u (...,2) (eq. 5, see module docstring)."""
    return 0.5 * mass * (step * step).sum(axis=-1) / dt**2


def kinetic_energy_gradient(step: np.ndarray, dt: float, mass: float) -> np.ndarray:
    """dC/du."""
    return mass * step / dt**2


@dataclass(frozen=True)
class MotionProblem:
    """Everything one step of max J needs, for a batch of B nodes."""

    own: np.ndarray  # (B,2) current position eta_i(k)
    own_var: np.ndarray  # (B,) own measurement noise variance
    target: np.ndarray  # (B,2) predicted target position mu(k+1|k)
    base_info: np.ndarray  # (B,2,2) predicted position information plus neighbours' S
    nbr: np.ndarray  # (B,M,2) neighbour positions
    edges: np.ndarray  # (B,M) RNG edges
    amplitude: float
    comm_radius: float
    stretch_start: float
    alpha: float
    beta: float
    mass: float
    dt: float
    max_step: float  # speed limit times dt
    field: tuple[float, float, float, float]
    cov_pos: np.ndarray | None = None  # (B,2,2) predicted position covariance: own r_eff
    # Q: "point" (eq. 13), "source" (eq. 24, `source` set) or "none" (an evading idle node)
    quality: str = "point"
    source: SourceQualityProblem | None = None
    # obstacles (eq. 19-21): virtual nodes for phi', scan points for the hard constraint
    virtual: np.ndarray | None = None  # (B,V,2)
    virtual_mask: np.ndarray | None = None  # (B,V)
    safe_distance: float = 3.0
    keep_points: np.ndarray | None = None  # (B,K,2)
    keep_mask: np.ndarray | None = None  # (B,K)
    path_radius: float = 0.0
    end_radius: float = 0.0
    # run over by a moving obstacle: which nodes are inside one, where their beams leave it
    inside: np.ndarray | None = None  # (B,)
    exit_points: np.ndarray | None = None  # (B,A,2)
    exit_mask: np.ndarray | None = None  # (B,A)


def _quality(p: MotionProblem, cand: np.ndarray, gradient: bool) -> np.ndarray:
    if p.quality == "none":
        return np.zeros(cand.shape if gradient else cand.shape[:2])
    if p.quality == "source":
        assert p.source is not None
        return (source_quality_gradient if gradient else source_quality)(p.source, cand)
    f = tracking_quality_gradient if gradient else tracking_quality
    return f(p.base_info, p.target, cand, p.own_var, p.amplitude, p.cov_pos)


def objective(problem: MotionProblem, steps: np.ndarray) -> np.ndarray:
    """J for candidate displacements steps (B,C,2) -> (B,C)."""
    p = problem
    cand = p.own[:, None, :] + steps
    q = _quality(p, cand, gradient=False)
    u = node_potential(cand, p.nbr, p.edges, p.comm_radius, p.stretch_start)
    if p.virtual is not None:  # eq. (20): the virtual nodes' phi'
        u = u + obstacle_potential(cand, p.virtual, p.virtual_mask, p.safe_distance)
    c = kinetic_energy(steps, p.dt, p.mass)
    return q + p.alpha * u - p.beta * c


def objective_gradient(problem: MotionProblem, steps: np.ndarray) -> np.ndarray:
    """dJ/du at candidate displacements (B,C,2)."""
    p = problem
    cand = p.own[:, None, :] + steps
    gq = _quality(p, cand, gradient=True)
    gu = node_potential_gradient(cand, p.nbr, p.edges, p.comm_radius, p.stretch_start)
    if p.virtual is not None:  # eq. (21): the virtual nodes' phi'
        gu = gu + obstacle_potential_gradient(cand, p.virtual, p.virtual_mask, p.safe_distance)
    gc = kinetic_energy_gradient(steps, p.dt, p.mass)
    return gq + p.alpha * gu - p.beta * gc


_DIRECTIONS = 16
_LENGTHS = (0.125, 0.25, 0.5, 0.75, 1.0)
_REFINE_ROUNDS = 3


def _unit_directions(count: int, phase: float = 0.0) -> np.ndarray:
    ang = phase + 2.0 * np.pi * np.arange(count) / count
    return np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def _feasible(problem: MotionProblem, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Candidates pulled back along their rays into the feasible set, and whether the
    pulled-back step is feasible at all (only the obstacle end condition can rule out even
    u = 0: a moving obstacle has come within margin + v_o dt)."""
    p = problem
    t = feasible_fraction(p.own, steps, p.nbr, p.edges, p.comm_radius, p.max_step, p.field)
    ok = np.ones(t.shape, bool)
    if p.keep_points is not None:
        t, ok = keepout_fraction(
            p.own, steps, t, p.keep_points, p.keep_mask, p.path_radius, p.end_radius
        )
    return steps * t[..., None], ok


def _escape(problem: MotionProblem, steps: np.ndarray) -> np.ndarray:
    """When no candidate is feasible: the one (within speed, connectivity and field limits,
    and cut short where its path would come within path_radius of a scan point) whose end
    point is farthest from the nearest scan point; (B,2). Beyond the paper: eq. (21)'s hard
    constraint has no feasible step here (a moving obstacle has come too close), so the end
    condition is let go, but not the path's: the farthest end point can lie behind a thin
    wall, and a path through it is one the world cuts short at the wall."""
    p = problem
    t = feasible_fraction(p.own, steps, p.nbr, p.edges, p.comm_radius, p.max_step, p.field)
    t, _ = keepout_fraction(p.own, steps, t, p.keep_points, p.keep_mask, p.path_radius, 0.0)
    cand = steps * t[..., None]
    end = p.own[:, None, None, :] + cand[:, :, None, :]
    d = planar_norm(end - p.keep_points[:, None, :, :])
    d = np.where(p.keep_mask[:, None, :], d, np.inf).min(axis=2)
    pick = np.argmax(d, axis=1)
    return cand[np.arange(cand.shape[0]), pick]


def _way_out(problem: MotionProblem, rows: np.ndarray) -> np.ndarray:
    """The step (R,2) of nodes `rows` inside an obstacle that gets them out fastest within
    the speed, connectivity and field limits: along the beam whose exit (inside the field)
    is nearest among those that leave least of the way after the step, far enough past the
    exit to clear it by the end radius; no step if no beam leaves within range.

    Beyond the paper: eq. (19)-(21) assume the node outside the obstacles, where phi' and
    the keep-out constraint hold it; inside, phi' and the scan (all 0) say nothing."""
    p = problem
    own = p.own[rows]
    exits = p.exit_points[rows]  # (R,A,2)
    rel = exits - own[:, None, :]
    depth = planar_norm(rel)
    unit = rel / np.where(depth > 0, depth, 1.0)[..., None]
    steps = unit * np.minimum(depth + p.end_radius, p.max_step)[..., None]
    t = feasible_fraction(
        own, steps, p.nbr[rows], p.edges[rows], p.comm_radius, p.max_step, p.field
    )
    lo, hi = np.array(p.field[:2]), np.array(p.field[2:])
    usable = p.exit_mask[rows] & np.all((exits >= lo) & (exits <= hi), axis=-1)
    left = np.where(usable, np.maximum(depth - t * planar_norm(steps), 0.0), np.inf)
    # least left inside after the step; among the beams that get out, the nearest exit
    least = left.min(axis=1, keepdims=True)
    pick = np.argmin(np.where(left <= least, depth, np.inf), axis=1)
    r = np.arange(rows.size)
    return np.where(np.isfinite(least), steps[r, pick] * t[r, pick, None], 0.0)


def best_step(problem: MotionProblem) -> np.ndarray:
    """One step of max J under the speed, connectivity and field limits; (B,2).

    J is not concave (Q has a pole at the target), so the step searches: the analytic
    gradient direction and 16 fixed directions at five lengths, every candidate pulled back
    along its ray into the feasible set, then three rounds of a shrinking pattern search
    around the best. The step u = 0 is always a candidate, so J never gets worse than
    standing still, unless an obstacle rules standing still out; a candidate the obstacle
    end condition rules out is never taken, and a node with no feasible candidate at all
    takes the escape step (`_escape`). A node inside an obstacle takes the way out
    (`_way_out`) instead.
    """
    p = problem
    b = p.own.shape[0]
    grad = objective_gradient(p, np.zeros((b, 1, 2)))[:, 0]
    norm = planar_norm(grad)
    gdir = np.where(norm[:, None] > 0, grad / np.where(norm > 0, norm, 1.0)[:, None], 0.0)
    dirs = np.concatenate(
        [gdir[:, None, :], np.broadcast_to(_unit_directions(_DIRECTIONS), (b, _DIRECTIONS, 2))],
        axis=1,
    )
    lengths = np.array(_LENGTHS) * p.max_step
    raw = (dirs[:, :, None, :] * lengths[None, None, :, None]).reshape(b, -1, 2)
    raw = np.concatenate([np.zeros((b, 1, 2)), raw], axis=1)
    steps, ok = _feasible(p, raw)
    value = np.where(ok, objective(p, steps), -np.inf)
    pick = np.argmax(value, axis=1)
    best = steps[np.arange(b), pick]
    best_value = value[np.arange(b), pick]
    radius = p.max_step / 8.0
    ring = _unit_directions(8, phase=np.pi / 8.0)
    for _ in range(_REFINE_ROUNDS):
        trial = best[:, None, :] + radius * ring[None]
        trial, ok = _feasible(p, trial)
        tv = np.where(ok, objective(p, trial), -np.inf)
        k = np.argmax(tv, axis=1)
        better = tv[np.arange(b), k] > best_value
        best = np.where(better[:, None], trial[np.arange(b), k], best)
        best_value = np.where(better, tv[np.arange(b), k], best_value)
        radius *= 0.5
    trapped = ~np.isfinite(best_value)
    if p.keep_points is not None and np.any(trapped):
        best = np.where(trapped[:, None], _escape(p, raw), best)
    if p.inside is not None and np.any(p.inside):  # run over: out first, J does not count
        rows = np.flatnonzero(p.inside)
        best[rows] = _way_out(p, rows)
    return best

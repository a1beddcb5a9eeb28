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
from mstrack_node.core.quality import tracking_quality, tracking_quality_gradient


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


def objective(problem: MotionProblem, steps: np.ndarray) -> np.ndarray:
    """J for candidate displacements steps (B,C,2) -> (B,C)."""
    p = problem
    cand = p.own[:, None, :] + steps
    q = tracking_quality(p.base_info, p.target, cand, p.own_var, p.amplitude, p.cov_pos)
    u = node_potential(cand, p.nbr, p.edges, p.comm_radius, p.stretch_start)
    c = kinetic_energy(steps, p.dt, p.mass)
    return q + p.alpha * u - p.beta * c


def objective_gradient(problem: MotionProblem, steps: np.ndarray) -> np.ndarray:
    """dJ/du at candidate displacements (B,C,2)."""
    p = problem
    cand = p.own[:, None, :] + steps
    gq = tracking_quality_gradient(p.base_info, p.target, cand, p.own_var, p.amplitude, p.cov_pos)
    gu = node_potential_gradient(cand, p.nbr, p.edges, p.comm_radius, p.stretch_start)
    gc = kinetic_energy_gradient(steps, p.dt, p.mass)
    return gq + p.alpha * gu - p.beta * gc


_DIRECTIONS = 16
_LENGTHS = (0.125, 0.25, 0.5, 0.75, 1.0)
_REFINE_ROUNDS = 3


def _unit_directions(count: int, phase: float = 0.0) -> np.ndarray:
    ang = phase + 2.0 * np.pi * np.arange(count) / count
    return np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def _feasible(problem: MotionProblem, steps: np.ndarray) -> np.ndarray:
    p = problem
    t = feasible_fraction(p.own, steps, p.nbr, p.edges, p.comm_radius, p.max_step, p.field)
    return steps * t[..., None]


def best_step(problem: MotionProblem) -> np.ndarray:
    """One step of max J under the speed, connectivity and field limits; (B,2).

    J is not concave (Q has a pole at the target), so the step searches: the analytic
    gradient direction and 16 fixed directions at five lengths, every candidate pulled back
    along its ray into the feasible set, then three rounds of a shrinking pattern search
    around the best. The step u = 0 is always a candidate, so J never gets worse than
    standing still.
    """
    p = problem
    b = p.own.shape[0]
    grad = objective_gradient(p, np.zeros((b, 1, 2)))[:, 0]
    norm = np.sqrt((grad * grad).sum(axis=-1))
    gdir = np.where(norm[:, None] > 0, grad / np.where(norm > 0, norm, 1.0)[:, None], 0.0)
    dirs = np.concatenate(
        [gdir[:, None, :], np.broadcast_to(_unit_directions(_DIRECTIONS), (b, _DIRECTIONS, 2))],
        axis=1,
    )
    lengths = np.array(_LENGTHS) * p.max_step
    steps = (dirs[:, :, None, :] * lengths[None, None, :, None]).reshape(b, -1, 2)
    steps = np.concatenate([np.zeros((b, 1, 2)), _feasible(p, steps)], axis=1)
    value = objective(p, steps)
    pick = np.argmax(value, axis=1)
    best = steps[np.arange(b), pick]
    best_value = value[np.arange(b), pick]
    radius = p.max_step / 8.0
    ring = _unit_directions(8, phase=np.pi / 8.0)
    for _ in range(_REFINE_ROUNDS):
        trial = best[:, None, :] + radius * ring[None]
        trial = _feasible(p, trial)
        tv = objective(p, trial)
        k = np.argmax(tv, axis=1)
        better = tv[np.arange(b), k] > best_value
        best = np.where(better[:, None], trial[np.arange(b), k], best)
        best_value = np.where(better, tv[np.arange(b), k], best_value)
        radius *= 0.5
    return best

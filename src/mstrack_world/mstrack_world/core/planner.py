"""The centralized `fisher` reference policy: the world places the active nodes, jointly and
within their speed limits, to maximize det of the Fisher information of the target position
at the network's predicted estimate.

It is an implementable centralized planner: it uses only what the world hears on the radio
at step k, the nodes' reports (positions, measurements, noise, roles, and the posteriors of
step k-1), never the true target. It takes the network estimate of step k-1 (the world's
`network_estimate` rule), predicts it to k, fuses every report of step k into it with the nodes' own
measurement update (`fuse_measurements`: a centralized update, no one-hop limit), and
predicts to k+1. Both the reference simulator and the ROS world node call
`fisher_plan` with the report rows of step k and override the controls of the nodes it
returns; the sensor nodes still run the paper's roles and filter (policy `fisher` makes
them stand still on their own).

Objective (the information form of eq. 12-13, as in core/quality.py): at the estimate
predicted to step k+1, t, with predicted position covariance P,

    I(eta) = P^-1 + sum_i [||t - eta_i|| <= r_s] h_i h_i^T / r_i,
    r_i = noise_var_i + linearization variance at t under P (what the filter will use),

and det I is maximized over the active nodes' positions by coordinate ascent: each round,
each active node in id order takes the best of a fixed set of candidate steps (the zero
step, its current plan, 16 directions at four lengths) given the others' current plans.
det I never decreases, and the plan is a deterministic function of the reports. The
connectivity constraint is not enforced (the summary's `connected` reports what happens).
With obstacles, a candidate step whose path comes within obstacle_margin + v_o dt of one
(the nodes' own end clearance) is not taken; the planner, being the world's, checks the
true geometry, where the nodes see it through their scans.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mstrack_msgs_py.records import ReportColumns
from mstrack_node.core.estimation import Readings, predict
from mstrack_node.core.linalg import det2, inv2, outer
from mstrack_node.core.sensing import amplitude_jacobian, linearization_variance
from mstrack_node.core.tracker import (
    CONSENSUS_RADIUS_M,
    TrackerParams,
    fuse_measurements,
    network_track,
)

ROUNDS = 3
_DIRECTIONS = 16
_LENGTHS = (0.25, 0.5, 0.75, 1.0)


def _candidate_steps(max_step: float) -> np.ndarray:
    ang = 2.0 * np.pi * np.arange(_DIRECTIONS) / _DIRECTIONS
    dirs = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    steps = (dirs[:, None, :] * (np.array(_LENGTHS) * max_step)[None, :, None]).reshape(-1, 2)
    return np.concatenate([np.zeros((1, 2)), steps])


def sensor_information(
    target: np.ndarray,
    sensors: np.ndarray,
    noise_var: np.ndarray,
    cov_pos: np.ndarray,
    p: TrackerParams,
) -> np.ndarray:
    """h h^T / r_eff (...,2,2) of sensors (...,2) at the predicted target (2,), zero beyond
    the sensing radius."""
    h = amplitude_jacobian(target, sensors, p.amplitude)
    r = noise_var + linearization_variance(target, sensors, cov_pos, p.amplitude)
    seen = np.sqrt(((sensors - target) ** 2).sum(axis=-1)) <= p.sensing_radius
    return np.where(seen[..., None, None], outer(h, h) / r[..., None, None], 0.0)


def fisher_plan(
    p: TrackerParams,
    reports: np.ndarray,
    path_clearance: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    estimate_rule: str = "narrowest",
    consensus_radius: float = CONSENSUS_RADIUS_M,
) -> tuple[np.ndarray, np.ndarray]:
    """The planner's displacements for the report rows (N, ReportColumns.WIDTH) of a step.

    Returns (ids (A,), u (A,2)): the ids of the nodes it moves (the active ones, ascending)
    and their displacements; empty when no node holds a track. `path_clearance(starts,
    ends)` (C,) of C segments, the obstacles' (`ObstacleField.segment_clearance`), keeps
    the steps clear of them; standing still is always allowed. `estimate_rule` and
    `consensus_radius` choose the network estimate (`network_track`), as the world's do.
    """
    c = ReportColumns
    rows = reports[np.argsort(reports[:, c.ID], kind="stable")]
    active = rows[:, c.ACTIVE] > 0
    if not np.any(active):
        return np.zeros(0), np.zeros((0, 2))
    cov_all = rows[:, c.COV].reshape(-1, 4, 4)
    # the network estimate of step k-1
    best = network_track(active, rows[:, c.MEAN], cov_all, estimate_rule, consensus_radius)
    mean, cov = rows[best : best + 1, c.MEAN], cov_all[best : best + 1]
    pos = rows[:, c.X : c.Y + 1]
    var = rows[:, c.NOISE_VAR]
    # k-1 -> k, fused with every detection of step k (centralized), then -> k+1, where the
    # nodes will measure after this move
    mean, cov = predict(mean, cov, p.dt, p.accel_psd, p.field, p.turn_sd)
    det = rows[:, c.DETECTED] > 0
    if np.any(det):
        everyone = np.ones_like(det)
        readings = Readings(pos[None], rows[None, :, c.Z], var[None], det[None], everyone[None])
        mean, cov = fuse_measurements(p, mean, cov, readings)
    mean, cov = predict(mean, cov, p.dt, p.accel_psd, p.field, p.turn_sd)
    target, cov_pos = mean[0, :2], cov[0, :2, :2]
    fixed = inv2(cov_pos) + sensor_information(target, pos[~active], var[~active], cov_pos, p).sum(
        axis=0
    )
    movers = np.flatnonzero(active)
    start = pos[movers]
    plan = start.copy()
    info = sensor_information(target, plan, var[movers], cov_pos, p)  # (A,2,2)
    cand = _candidate_steps(p.max_speed * p.dt)
    lo, hi = np.array(p.field[:2]), np.array(p.field[2:])
    room = p.obstacle_margin + p.obstacle_max_speed * p.dt  # what a path must keep clear
    for _ in range(ROUNDS):
        for a in range(movers.size):
            others = fixed + info.sum(axis=0) - info[a]
            trial = np.clip(start[a] + cand, lo, hi)
            trial = np.concatenate([plan[a : a + 1], trial])
            value = det2(others + sensor_information(target, trial, var[movers[a]], cov_pos, p))
            if path_clearance is not None:
                clear = path_clearance(np.broadcast_to(start[a], trial.shape), trial) > room
                value = np.where(clear | np.all(trial == start[a], axis=1), value, -np.inf)
            pick = int(np.argmax(value))  # ties keep the current plan (index 0)
            plan[a] = trial[pick]
            info[a] = sensor_information(target, plan[a], var[movers[a]], cov_pos, p)
    return rows[movers, c.ID], plan - start


def apply_plan(
    ids: np.ndarray, controls: np.ndarray, plan_ids: np.ndarray, plan_u: np.ndarray
) -> np.ndarray:
    """The controls (N,2) of nodes `ids` (N,) with the planned nodes' rows replaced."""
    out = np.array(controls, dtype=float, copy=True)
    index = {int(i): n for n, i in enumerate(ids)}
    for i, u in zip(plan_ids, plan_u, strict=True):
        n = index.get(int(i))
        if n is not None:
            out[n] = u
    return out

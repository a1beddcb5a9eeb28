"""The simulated world: a bounded field, a target with unknown random motion at constant
speed, node kinematics eta_i(k+1) = eta_i(k) + u_i(k) (eq. 1) under the speed limit, and
each node's noisy amplitude measurement inside its sensing range (eq. 9).

Random draws happen in a fixed order every step (all nodes' noise, then the target's turn),
whether or not a node is alive, so a run is reproducible from its seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mstrack_msgs_py.records import ObservationColumns
from mstrack_node.core.sensing import amplitude


@dataclass(frozen=True)
class WorldParams:
    """What the world simulates; see config/point_target.yaml."""

    field: tuple[float, float, float, float]
    dt: float
    sensing_radius: float
    amplitude: float
    noise_var: float
    max_speed: float
    target_start: tuple[float, float]
    target_speed: float
    target_heading_deg: float
    target_turn_sd: float
    seed: int


class World:
    """State and one-step dynamics of the simulated world."""

    def __init__(self, params: WorldParams, node_positions: np.ndarray) -> None:
        self.params = params
        self.rng = np.random.default_rng(params.seed)
        self.positions = np.array(node_positions, dtype=float)
        self.target = np.array(params.target_start, dtype=float)
        self.heading = np.deg2rad(params.target_heading_deg)
        self.step = 0

    @property
    def target_velocity(self) -> np.ndarray:
        """Current target velocity (m/s)."""
        return self.params.target_speed * np.array([np.cos(self.heading), np.sin(self.heading)])

    @property
    def target_state(self) -> np.ndarray:
        """The target's true state [x, y, vx, vy]."""
        return np.concatenate([self.target, self.target_velocity])

    def observe(self) -> np.ndarray:
        """Observation rows (N, ObservationColumns.WIDTH) of step `step` for every node."""
        p, o = self.params, ObservationColumns
        n = self.positions.shape[0]
        noise = self.rng.normal(0.0, np.sqrt(p.noise_var), size=n)
        d = np.linalg.norm(self.positions - self.target, axis=1)
        detected = d <= p.sensing_radius
        rows = np.zeros((n, o.WIDTH))
        rows[:, o.STEP] = self.step
        rows[:, o.X : o.Y + 1] = self.positions
        rows[:, o.DETECTED] = detected
        rows[:, o.Z] = np.where(
            detected, amplitude(self.target, self.positions, p.amplitude) + noise, 0.0
        )
        rows[:, o.NOISE_VAR] = p.noise_var
        return rows

    def advance(self, controls: np.ndarray) -> np.ndarray:
        """Apply displacements u (N,2), clipped to the speed limit and the field; move the
        target; return the displacements actually applied."""
        p = self.params
        u = np.nan_to_num(np.asarray(controls, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)
        limit = p.max_speed * p.dt
        norm = np.linalg.norm(u, axis=1)
        scale = np.where(norm > limit, limit / np.where(norm > 0, norm, 1.0), 1.0)
        u = u * scale[:, None]
        lo, hi = np.array(p.field[:2]), np.array(p.field[2:])
        new = np.clip(self.positions + u, lo, hi)
        applied = new - self.positions
        self.positions = new
        self._move_target()
        self.step += 1
        return applied

    def _move_target(self) -> None:
        p = self.params
        turn = self.rng.normal(0.0, p.target_turn_sd)
        self.target, self.heading, _ = move_target(
            self.target, self.heading, turn, p.target_speed, p.dt, p.field
        )


def move_target(
    position: np.ndarray,
    heading: float,
    turn: float,
    speed: float,
    dt: float,
    field: tuple[float, float, float, float],
) -> tuple[np.ndarray, float, np.ndarray]:
    """One step of the target's true motion: turn, move at constant speed, reflect.

    The heading turns by `turn`, the target moves dt * speed along the new heading, and a
    position beyond a border is mirrored back with that velocity component reversed.
    Returns (new position (2,), new heading, flip (2,) with -1 on each reflected axis, else
    +1). The one implementation of the motion, used by the world and by the bound of
    core/evaluation.py.
    """
    heading = heading + turn
    vel = speed * np.array([np.cos(heading), np.sin(heading)])
    pos = np.asarray(position, dtype=float) + dt * vel
    flip = np.ones(2)
    for axis in range(2):  # reflect off the field borders
        lo, hi = field[axis], field[axis + 2]
        if pos[axis] < lo:
            pos[axis] = 2 * lo - pos[axis]
            vel[axis] = -vel[axis]
            flip[axis] = -1.0
        elif pos[axis] > hi:
            pos[axis] = 2 * hi - pos[axis]
            vel[axis] = -vel[axis]
            flip[axis] = -1.0
    return pos, float(np.arctan2(vel[1], vel[0])), flip


def grid_layout(
    count: int, spacing: float, origin: tuple[float, float], columns: int
) -> np.ndarray:
    """`count` positions row by row on a square grid of `columns` columns."""
    cols = columns if columns > 0 else int(np.ceil(np.sqrt(count)))
    i = np.arange(count)
    return np.stack(
        [origin[0] + spacing * (i % cols), origin[1] + spacing * (i // cols)], axis=1
    ).astype(float)


def disc_graph_connected(positions: np.ndarray, radius: float) -> bool:
    """Whether the graph with edges of length <= radius over `positions` is connected."""
    n = positions.shape[0]
    if n <= 1:
        return True
    d = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    adj = d <= radius
    seen = np.zeros(n, bool)
    seen[0] = True
    frontier = seen.copy()
    while frontier.any():
        nxt = adj[frontier].any(axis=0) & ~seen
        seen |= nxt
        frontier = nxt
    return bool(seen.all())
